"""Open a python-can bus from interface/channel options, with a host-local default.

The embedded default is python-can's ``udp_multicast`` interface on an interface-local IPv6
group (ff11::/16) with ``hop_limit=0``, so that no frame ever leaves the host.  python-can's own
default groups are site-scoped and are never used.  ``--interface socketcan --channel vcan0``
passes straight through to :class:`can.Bus` and is the real thing on Linux.

:func:`recv_frame` is the one receive path: every reader of a bus (the nodes' :class:`Network`,
the bench's recorder, the fault relay) gets a frame through it, and a datagram that python-can
cannot unpack (an id out of range, a DLC that disagrees with the data, not msgpack at all) or
that unpacks into nonsense (a float id, an FD frame on this classic-CAN contract) comes back as a
*malformed frame* with its reason, to be counted and dropped, instead of an exception that ends
the receiving thread.
"""
from __future__ import annotations

import ipaddress
import logging
import os
import socket
from dataclasses import dataclass, field

import can
from can.util import cast_from_string

from .errors import BusError, ParameterError
from .options import arg_number, arg_whole, load_toml, nonempty, whole

__all__ = ["DEFAULT_GROUP", "DEFAULT_PORT", "BusConfig", "open_bus", "private_bus_config", "add_bus_options", "python_can_config",
           "bus_config_from_args", "poll_spin_from_args", "recv_frame", "frame_fault", "BITRATE_RANGE",
           "validate_bus_table"]

DEFAULT_GROUP = "ff11::7068:696c"   # interface-local scope ("phil")
DEFAULT_PORT = 47368

log = logging.getLogger(__name__)

#: the BusConfig fields; every other key of a [bus] table or --bus-kwargs goes to can.Bus as it is
BUS_FIELDS = ("interface", "channel", "bitrate", "port")


@dataclass(frozen=True)
class BusConfig:
    """Options passed through to ``can.Bus``; None means the embedded default."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    port: int | None = None
    extra: dict = field(default_factory=dict)   #: any further can.Bus keyword (--bus-kwargs, [bus])
    source: str = "the embedded default"        #: where the configuration came from, for the log

    def describe(self) -> str:
        """The bus as it will be opened, in one line (for the log and the report)."""
        kw = self.kwargs()
        parts = [f"{k}={kw[k]}" for k in ("interface", "channel", "port", "bitrate") if k in kw]
        parts += [f"{k}={v}" for k, v in sorted(kw.items()) if k not in ("interface", "channel", "port", "bitrate",
                                                                        "hop_limit", "fd")]
        return ", ".join(parts) + f" ({self.source})"

    def kwargs(self) -> dict:
        iface = self.interface or "udp_multicast"
        fixed = sorted(set(self.extra) & set(BUS_FIELDS + ("hop_limit", "fd")))
        if fixed:
            raise ParameterError(f"bus keyword(s) {', '.join(fixed)} cannot be given as extra keywords: interface, "
                                 "channel, bitrate and port have their own options, and the embedded bus's hop_limit "
                                 "and fd are fixed (frames never leave the host)")
        for name in ("interface", "channel"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v.strip()):
                raise ParameterError(f"bus {name} must be a name, got {v!r} (leave it out for the default)")
        known = bus_keywords(iface)
        unknown = sorted(set(self.extra) - known) if known is not None else []
        if unknown:
            raise ParameterError(f"bus keyword(s) {', '.join(unknown)} unknown to python-can's {iface} interface "
                                 f"(it takes {', '.join(sorted(known - set(BUS_FIELDS) - {'hop_limit', 'fd'}))})")
        kw = dict(self.extra)
        kw["interface"] = iface
        if iface == "udp_multicast":
            group = self.channel or DEFAULT_GROUP
            try:
                addr = ipaddress.ip_address(group)
            except ValueError:
                addr = None
            if addr is None or not (addr.version == 6 and addr.is_multicast and (int(addr) >> 112) & 0xF == 1):
                raise ParameterError(f"udp_multicast channel {group!r} must be an interface-local IPv6 "
                                     "multicast group (ff11::/16) so that frames never leave the host")
            # fd=True only so that python-can hands an FD frame over instead of dropping it
            # silently: recv_frame counts it as malformed (this contract is classic CAN)
            kw.update(channel=group, port=self.port or DEFAULT_PORT, hop_limit=0, fd=True)
        else:
            if self.channel is None:
                raise ParameterError(f"interface {iface!r} needs a channel (e.g. --channel vcan0)")
            kw["channel"] = self.channel
            if self.bitrate is not None:
                kw["bitrate"] = self.bitrate
        return kw


#: keywords ``can.Bus`` itself takes for any interface (python-can's configuration and BusABC)
GENERIC_BUS_KEYWORDS = frozenset({"interface", "channel", "bitrate", "data_bitrate", "timing", "fd", "can_filters",
                                  "receive_own_messages", "state", "port"})


def bus_keywords(interface: str) -> frozenset | None:
    """The keywords python-can's ``interface`` takes (the named parameters of its bus class and
    of the classes it builds on, and :data:`GENERIC_BUS_KEYWORDS`); None when the interface is a
    plug-in or its class cannot be imported here (then ``can.Bus`` judges)."""
    import importlib
    import inspect
    from can.interfaces import BACKENDS
    if interface not in BACKENDS:
        return None
    module, cls_name = BACKENDS[interface]
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except Exception:
        return None
    names = set(GENERIC_BUS_KEYWORDS)
    for klass in inspect.getmro(cls):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            params = inspect.signature(init).parameters.values()
        except (TypeError, ValueError):  # pragma: no cover - a C extension
            return None
        names.update(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                     and p.name != "self")
    return frozenset(names)


RECEIVE_BUFFER = 4 << 20


def open_bus(config: BusConfig | None = None, **overrides) -> can.BusABC:
    """A python-can bus for ``config`` (the caller shuts it down; it is a context manager),
    with its socket's receive buffer enlarged (see :func:`enlarge_receive_buffer`)."""
    config = config or BusConfig()
    if overrides:
        config = BusConfig(**{**config.__dict__, **overrides})
    kw = config.kwargs()
    try:
        bus = can.Bus(**kw)
    except (can.CanError, ImportError, OSError, ValueError, TypeError) as e:
        raise BusError(f"cannot open the CAN bus (interface {kw['interface']}, channel {kw.get('channel')}): "
                       f"{str(e).strip() or type(e).__name__}") from e
    enlarge_receive_buffer(bus)
    log.info("bus opened: %s", config.describe())
    return bus


_BOOL_FIELDS = ("is_extended_id", "is_remote_frame", "is_error_frame", "is_fd", "bitrate_switch",
                "error_state_indicator")


def frame_fault(frame) -> str | None:
    """Why a received :class:`can.Message` is not a classic CAN frame (None if it is one).

    python-can checks the ranges of a datagram's fields but assumes their types; a datagram may
    carry any msgpack value in any field.  A frame here has an int id in range for its format,
    bool flags, an int DLC equal to the data length (0..8), no FD, and a channel that is None, an
    int or a short string (a log writer prints it)."""
    fid = frame.arbitration_id
    if type(fid) is not int:
        return f"arbitration id of type {type(fid).__name__}"
    for name in _BOOL_FIELDS:
        if type(getattr(frame, name, False)) is not bool:
            return f"{name} of type {type(getattr(frame, name)).__name__}"
    if frame.is_fd:
        return "CAN FD frame on a classic CAN bus"
    if not 0 <= fid < (1 << 29 if frame.is_extended_id else 1 << 11):
        return f"arbitration id 0x{fid:X} out of range for its format"
    dlc = frame.dlc
    if type(dlc) is not int or not 0 <= dlc <= 8:
        return f"DLC {dlc!r} is not 0..8"
    if not isinstance(frame.data, (bytes, bytearray)):
        return f"data of type {type(frame.data).__name__}"
    if not frame.is_remote_frame and dlc != len(frame.data):
        return f"DLC {dlc} but {len(frame.data)} data bytes"
    ch = frame.channel
    if ch is not None and not (type(ch) is int or (type(ch) is str and len(ch) <= 64 and ch.isprintable()
                                                   and not any(c.isspace() for c in ch))):
        return "channel is not a name"
    return None


def recv_frame(bus: can.BusABC, timeout: float | None, check: bool = True):
    """Receive one frame: ``(frame, None)``, ``(None, reason)`` for a malformed datagram (already
    consumed: the caller counts it and reads on), or ``(None, None)`` on timeout.

    python-can's ``recv`` raises :class:`can.CanOperationError` for a datagram it cannot unpack;
    that is a fact about the datagram, not about the socket, and must never end a receive loop.
    An error whose cause is the socket itself (an :class:`OSError`: the bus went away) is raised
    as :class:`~dbc.errors.BusError`.  ``check=False`` leaves :func:`frame_fault` to the caller
    (:meth:`dbc.Network.inject` applies it to every frame, received or scripted)."""
    try:
        frame = bus.recv(timeout)
    except can.CanOperationError as e:
        cause = e.__cause__
        if isinstance(cause, OSError):
            raise BusError(f"receiving failed: {e}: {cause}") from e
        why = f"{type(cause).__name__}: {cause}" if cause is not None else str(e)
        return None, "undecodable datagram (" + why[:96] + ")"
    if frame is None:
        return None, None
    why = frame_fault(frame) if check else None
    if why is not None:
        return None, why
    return frame, None


def enlarge_receive_buffer(bus: can.BusABC, size: int = RECEIVE_BUFFER) -> int | None:
    """Ask for a receive buffer of ``size`` bytes on the bus's socket (the kernel caps it at
    net.core.rmem_max).  The default (~200 kB) holds a few hundred udp_multicast frames, i.e.
    some 10 ms of a lockstep run: a recorder that is busy for longer loses frames.  Returns
    the size the kernel granted, or None for a bus without a socket (python-can's
    ``fileno()``)."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return None
    if not isinstance(fd, int) or fd < 0:
        return None
    try:
        s = socket.fromfd(fd, socket.AF_INET, socket.SOCK_DGRAM)   # a dup; the options are shared
    except OSError:
        return None
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        return s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        return None
    finally:
        s.close()


def private_bus_config(seed: int | None = None) -> BusConfig:
    """A private host-local bus for one test run: its own group and port (from the PID)."""
    n = (os.getpid() if seed is None else seed) & 0xFFFF
    return BusConfig(channel=f"ff11::7068:{n:x}", port=20000 + (n % 20000))


def _bus_kwarg(text: str):
    """KEY=VALUE of --bus-kwargs, the value cast as python-can's own CLI casts it."""
    key, sep, val = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key.isidentifier():
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key, cast_from_string(val)


def add_bus_options(parser, poll_spin_default: str = "1000") -> None:
    """python-can's bus options (-i/--interface, -c/--channel, -b/--bitrate, --bus-kwargs), plus
    --port for udp_multicast, --bus-config and --poll-spin; passed through to ``can.Bus``."""
    import argparse

    class _Kwargs(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            out = dict(getattr(namespace, self.dest, None) or {})
            for v in values:
                try:
                    k, val = _bus_kwarg(v)
                except ValueError as e:
                    raise argparse.ArgumentError(self, str(e)) from None
                out[k] = val
            setattr(namespace, self.dest, out)

    g = parser.add_argument_group("CAN bus (python-can's options; default: python-can's own configuration if it "
                                  "has one, else host-local udp_multicast on ff11::/16)")
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan")
    g.add_argument("-c", "--channel", help="e.g. vcan0; for udp_multicast an ff11:: group")
    g.add_argument("-b", "--bitrate", type=arg_whole(*BITRATE_RANGE),
                   help=f"bit/s ({BITRATE_RANGE[0]}..{BITRATE_RANGE[1]}), for interfaces that take one")
    g.add_argument("--port", type=arg_whole(1, 65535), help="udp_multicast port")
    g.add_argument("--bus-kwargs", nargs="+", action=_Kwargs, metavar="KEY=VALUE",
                   help="any further can.Bus keyword, as python-can's tools take it (e.g. receive_own_messages=True)")
    g.add_argument("--bus-config", metavar="FILE.toml",
                   help="TOML with a [bus] table: interface, channel, bitrate, port and any can.Bus keyword")
    g.add_argument("--poll-spin", type=arg_number(0.0, 100_000.0, "us"), metavar="US",
                   help="where a node waits for a frame in its own thread (lockstep): read the bus "
                        f"without blocking for this long before blocking (default {poll_spin_default}; "
                        "0 = block at once; costs CPU, saves the wake-up latency)")


DEFAULT_POLL_SPIN_US = 1000.0
#: classic CAN: 10 kbit/s .. 1 Mbit/s
BITRATE_RANGE = (10_000, 1_000_000)


def poll_spin_from_args(args) -> float:
    """--poll-spin in seconds (default 1 ms), checked (0..100 ms)."""
    us = getattr(args, "poll_spin", None)
    us = DEFAULT_POLL_SPIN_US if us is None else us
    if not 0.0 <= us <= 100_000.0:   # also NaN
        raise ParameterError(f"--poll-spin must be within 0..100000 us, got {us:g}")
    return us * 1e-6


def validate_bus_table(table, where: str) -> dict:
    """A ``[bus]`` table from a file: BusConfig's keys checked, every other key a can.Bus keyword
    whose value is a string, a number or a boolean (``extra``); else ParameterError."""
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: [bus] must be a table, got {table!r}")
    out, extra = {}, {}
    for k in ("interface", "channel"):
        if k in table:
            if not isinstance(table[k], str) or not table[k]:
                raise ParameterError(f"{where}: [bus] {k} must be a name, got {table[k]!r}")
            out[k] = table[k]
    if "bitrate" in table:
        out["bitrate"] = whole(f"{where}: [bus] bitrate", table["bitrate"], *BITRATE_RANGE)
    if "port" in table:
        out["port"] = whole(f"{where}: [bus] port", table["port"], 1, 65535)
    for k, v in table.items():
        if k in BUS_FIELDS:
            continue
        if not (isinstance(k, str) and k.isidentifier()):
            raise ParameterError(f"{where}: [bus] key {k!r} is not a can.Bus keyword")
        if k in ("hop_limit", "fd"):
            raise ParameterError(f"{where}: [bus] {k} is fixed by the embedded bus (frames never leave the host)")
        if not isinstance(v, (str, int, float, bool)):
            raise ParameterError(f"{where}: [bus] {k} must be a string, a number or a boolean, got {v!r}")
        extra[k] = v
    if extra:
        out["extra"] = extra
    return out


def python_can_config() -> dict:
    """python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE / CAN_CONFIG
    and its config files), only what it says itself: {} when it names no interface."""
    from can.util import load_environment_config, load_file_config
    cfg = {**load_file_config(), **load_environment_config()}
    if not cfg.get("interface"):
        return {}
    out, extra = {}, {}
    for k, v in cfg.items():
        if k in ("interface", "channel"):
            out[k] = str(v)
        elif k == "bitrate":
            out[k] = int(v)
        elif k == "port":
            out[k] = int(v)
        else:
            extra[k] = cast_from_string(v) if isinstance(v, str) else v
    if extra:
        out["extra"] = extra
    return out


def bus_config_from_args(args) -> BusConfig:
    """The bus from the options, the --bus-config file, python-can's own configuration when
    neither names anything, else the embedded default; checked before anything starts."""
    values, sources = {}, []
    if getattr(args, "bus_config", None):
        doc = load_toml(args.bus_config, "--bus-config")
        unknown = set(doc) - {"bus"}
        if unknown:
            raise ParameterError(f"--bus-config {args.bus_config}: unknown table(s) {', '.join(sorted(unknown))} "
                                 "(only [bus])")
        values.update(validate_bus_table(doc.get("bus", {}), args.bus_config))
        sources.append(args.bus_config)
    for k in BUS_FIELDS:
        v = getattr(args, k, None)
        if v is not None:
            values[k] = v
            if "options" not in sources:
                sources.append("options")
    kw = getattr(args, "bus_kwargs", None)
    if kw:
        values["extra"] = {**values.get("extra", {}), **kw}
        if "options" not in sources:
            sources.append("options")
    if not values:
        try:
            values = python_can_config()
        except (ValueError, OSError) as e:
            raise ParameterError(f"python-can's configuration cannot be read: {e}") from None
        if values:
            sources.append("python-can's configuration")
    cfg = BusConfig(**values, source=" + ".join(sources) or "the embedded default")
    cfg.kwargs()  # validate before anything starts
    return cfg
