"""The wire's typed face, derived from the loaded database and nowhere else.

Everything another module needs to know of the wire beyond a signal's name comes from here:
the value tables as :class:`enum.IntEnum` classes (:func:`enum`, and the module-level ones
below), each message's cycle time (:func:`cycle_time`), each signal's range
(:func:`signal_range`), a saturating encode that says which values hit their limit
(:func:`saturate`), wrapping counters (:func:`wrap`, :func:`modulus`) and the bytes of a
byte-aligned signal (:func:`byte_slice`).  ``tests/test_contract.py`` fails if a module outside
``dbc`` spells a frame id, a range limit, a counter modulus or a value-table number itself.
"""
from __future__ import annotations

import functools
import re
from enum import IntEnum

from .contract import message

__all__ = ["enum", "cycle_time", "signal_range", "saturate", "wrap", "modulus", "span", "scale", "edge_microseconds", "byte_slice", "frame_id",
           "Command", "ValveDirection", "ValvePhase", "CtrlState", "ImpactStop", "ControllerState",
           "FaultCodeWire", "LearnState"]


def _member(name: str) -> str:
    """'RunCycles' -> 'RUN_CYCLES', 'STOP' -> 'STOP', 'None' -> 'NONE'."""
    s = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", str(name))
    return re.sub(r"\W", "_", s).upper()


def _signal(message_name: str, signal_name: str):
    msg = message(message_name)
    try:
        return msg, msg.get_signal_by_name(signal_name)
    except KeyError:
        raise KeyError(f"{msg.name} has no signal {signal_name!r}") from None


@functools.lru_cache(maxsize=None)
def enum(message_name: str, signal_name: str) -> type[IntEnum]:
    """The signal's value table (DBC ``VAL_``) as an IntEnum named after it."""
    msg, sig = _signal(message_name, signal_name)
    if not sig.choices:
        raise KeyError(f"{msg.name}.{sig.name} has no value table")
    members = {_member(v): int(k) for k, v in sorted(sig.choices.items())}
    return IntEnum(f"{msg.name}{sig.name}", members)


def frame_id(message_name: str) -> int:
    return message(message_name).frame_id


def cycle_time(message_name: str) -> float | None:
    """GenMsgCycleTime [s]; None for an event message."""
    c = message(message_name).cycle_time
    return c * 1e-3 if c else None


def signal_range(message_name: str, signal_name: str) -> tuple[float, float]:
    """(minimum, maximum) in the signal's unit, as the DBC states them."""
    _, sig = _signal(message_name, signal_name)
    return sig.minimum, sig.maximum


def scale(message_name: str, signal_name: str) -> float:
    """The signal's resolution in its unit."""
    return _signal(message_name, signal_name)[1].scale


def modulus(message_name: str, signal_name: str) -> int:
    """How many values a counter signal takes before it wraps (2 ** its length)."""
    _, sig = _signal(message_name, signal_name)
    return 1 << sig.length


def wrap(message_name: str, signal_name: str, n: int) -> int:
    """A counter modulo its signal (an alive counter, a sequence number)."""
    return int(n) % modulus(message_name, signal_name)


def span(message_name: str, signal_name: str) -> float:
    """The range of a scaled counter before it wraps, in its unit (modulus x scale)."""
    _, sig = _signal(message_name, signal_name)
    return (1 << sig.length) * sig.scale


def saturate(message_name: str, values: dict) -> tuple[dict, list[str]]:
    """The values clamped into each signal's range, and the names of those that hit a limit: an
    encode that saturates by choice, and says so, where ``encode`` refuses."""
    msg = message(message_name)
    out, hit = dict(values), []
    for sig in msg.signals:
        if sig.name not in values:
            continue
        v = values[sig.name]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        lo, hi = sig.minimum, sig.maximum
        if lo is not None and v < lo:
            v, clipped = lo, True
        elif hi is not None and v > hi:
            v, clipped = hi, True
        else:
            clipped = False
        if clipped:
            hit.append(sig.name)
        out[sig.name] = v
    return out, hit


def edge_microseconds(edge: float, period: float) -> int:
    """ValveCommand.EdgeOffset for an edge ``edge`` seconds after the scan: whole microseconds
    (its unit), within the scan period and the signal's range; 0 for none."""
    if not edge > 0.0:
        return 0
    top = min(int(round(period * 1e6)) - 1, int(signal_range("ValveCommand", "EdgeOffset")[1]))
    return max(0, min(int(round(edge * 1e6)), top))


def byte_slice(message_name: str, signal_name: str) -> slice:
    """The bytes a byte-aligned little-endian signal occupies in its frame."""
    _, sig = _signal(message_name, signal_name)
    if sig.byte_order != "little_endian" or sig.start % 8 or sig.length % 8:
        raise ValueError(f"{message_name}.{signal_name} is not byte-aligned")
    return slice(sig.start // 8, (sig.start + sig.length) // 8)


Command = enum("ControllerCommand", "Command")
ValveDirection = enum("ValveCommand", "Direction")
ValvePhase = enum("ValveCommand", "Phase")
CtrlState = enum("ValveCommand", "CtrlState")
ImpactStop = enum("PlantStatus", "ImpactStop")
ControllerState = enum("ControllerStatus", "State")
FaultCodeWire = enum("ControllerStatus", "FaultCode")
LearnState = enum("ControllerLearning", "ExtendLearn")
