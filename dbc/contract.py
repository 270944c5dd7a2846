"""The database, loaded once, and strict encode/decode by message name."""
from __future__ import annotations

import functools
import os

import cantools
import can

from .codec import fast_codec
from .errors import DecodeError, EncodeError

__all__ = ["DBC_PATH", "EncodeError", "DecodeError", "database", "message", "encode", "decode",
           "decode_message", "make_message"]

DBC_PATH = os.path.join(os.path.dirname(__file__), "pneumohil.dbc")


@functools.lru_cache(maxsize=None)
def database() -> "cantools.database.can.Database":
    """The project's DBC, parsed once per process (strict: overlapping signals are an error)."""
    return cantools.database.load_file(DBC_PATH, strict=True)


def message(name_or_id):
    db = database()
    try:
        if isinstance(name_or_id, int):
            return db.get_message_by_frame_id(name_or_id)
        return db.get_message_by_name(name_or_id)
    except KeyError:
        raise KeyError(f"no message {name_or_id!r} in {os.path.basename(DBC_PATH)}") from None


@functools.lru_cache(maxsize=None)
def _codec(name_or_id):
    """(message, its fast codec or None), looked up once per name or id."""
    msg = message(name_or_id)
    return msg, fast_codec(msg)


def encode(name: str, signals: dict) -> bytes:
    """Encode by message name; out-of-range or missing signals raise :class:`EncodeError`."""
    try:
        msg, fast = _codec(name)
    except TypeError:  # an unhashable name
        raise KeyError(f"no message {name!r}") from None
    try:
        if fast is not None:
            return fast.encode(signals)
        return bytes(msg.encode(signals, scaling=True, strict=True))
    except (cantools.database.EncodeError, KeyError, ValueError, TypeError, AttributeError) as e:
        raise EncodeError(f"{name}: {e}") from None


def decode(name_or_id, data: bytes, *, choices: bool = False) -> dict:
    """Decode a payload; a wrong length or a value outside its range raises :class:`DecodeError`."""
    try:
        msg, fast = _codec(name_or_id)
    except KeyError as e:
        raise DecodeError(str(e)) from None
    if len(data) != msg.length:
        raise DecodeError(f"{msg.name}: DLC was {len(data)} but it should be {msg.length}")
    if fast is not None and not choices:
        try:
            return fast.decode(data)
        except ValueError as e:
            raise DecodeError(f"{msg.name}: {e}") from None
    try:
        values = msg.decode(bytes(data), decode_choices=choices, scaling=True)
    except Exception as e:  # cantools raises several types here
        raise DecodeError(f"{msg.name}: {e}") from None
    for sig in msg.signals:
        v = values[sig.name]
        if isinstance(v, (int, float)) and ((sig.minimum is not None and v < sig.minimum - 1e-9)
                                            or (sig.maximum is not None and v > sig.maximum + 1e-9)):
            raise DecodeError(f"{msg.name}: {sig.name}={v} outside [{sig.minimum}, {sig.maximum}]")
    return values


def make_message(name: str, signals: dict, timestamp: float = 0.0) -> can.Message:
    msg = message(name)
    return can.Message(arbitration_id=msg.frame_id, data=encode(name, signals),
                       is_extended_id=msg.is_extended_frame, timestamp=timestamp)


def decode_message(frame: can.Message) -> tuple[str, dict]:
    """(message name, values) of a received frame; :class:`DecodeError` for anything not ours."""
    if frame.is_error_frame or frame.is_remote_frame:
        raise DecodeError("error or remote frame")
    try:
        msg, _ = _codec(frame.arbitration_id)
    except KeyError:
        raise DecodeError(f"unknown frame id 0x{frame.arbitration_id:X}") from None
    if frame.is_extended_id != msg.is_extended_frame:
        raise DecodeError(f"{msg.name}: wrong id format")
    return msg.name, decode(msg.frame_id, frame.data)
