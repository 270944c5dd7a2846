"""Open a python-can bus from interface/channel options, with a host-local default.

The embedded default is python-can's ``udp_multicast`` interface on an interface-local IPv6
group (ff11::/16) with ``hop_limit=0``, so that no frame ever leaves the host.  python-can's own
default groups are site-scoped and are never used.  ``--interface socketcan --channel vcan0``
passes straight through to :class:`can.Bus` and is the real thing on Linux.
"""
from __future__ import annotations

import ipaddress
import os
import socket
from dataclasses import dataclass, field

import can

__all__ = ["DEFAULT_GROUP", "DEFAULT_PORT", "BusConfig", "open_bus", "private_bus_config", "add_bus_options",
           "bus_config_from_args", "poll_spin_from_args"]

DEFAULT_GROUP = "ff11::7068:696c"   # interface-local scope ("phil")
DEFAULT_PORT = 47368


@dataclass(frozen=True)
class BusConfig:
    """Options passed through to ``can.Bus``; None means the embedded default."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    port: int | None = None
    extra: dict = field(default_factory=dict)

    def kwargs(self) -> dict:
        iface = self.interface or "udp_multicast"
        kw = dict(self.extra)
        kw["interface"] = iface
        if iface == "udp_multicast":
            group = self.channel or DEFAULT_GROUP
            addr = ipaddress.ip_address(group)
            if not (addr.version == 6 and addr.is_multicast and (int(addr) >> 112) & 0xF == 1):
                raise ValueError(f"udp_multicast channel {group!r} must be an interface-local IPv6 "
                                 "multicast group (ff11::/16) so that frames never leave the host")
            kw.update(channel=group, port=self.port or DEFAULT_PORT, hop_limit=0, fd=False)
        else:
            if self.channel is None:
                raise ValueError(f"interface {iface!r} needs a channel (e.g. --channel vcan0)")
            kw["channel"] = self.channel
            if self.bitrate is not None:
                kw["bitrate"] = self.bitrate
        return kw


RECEIVE_BUFFER = 4 << 20


def open_bus(config: BusConfig | None = None, **overrides) -> can.BusABC:
    """A python-can bus for ``config`` (the caller shuts it down; it is a context manager),
    with its socket's receive buffer enlarged (see :func:`enlarge_receive_buffer`)."""
    config = config or BusConfig()
    if overrides:
        config = BusConfig(**{**config.__dict__, **overrides})
    bus = can.Bus(**config.kwargs())
    enlarge_receive_buffer(bus)
    return bus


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


def add_bus_options(parser, poll_spin_default: str = "1000") -> None:
    """--interface/--channel/--bitrate/--port/--bus-config, passed through to ``can.Bus``."""
    g = parser.add_argument_group("CAN bus (default: host-local udp_multicast on ff11::/16)")
    g.add_argument("--interface", help="python-can interface, e.g. socketcan (default udp_multicast)")
    g.add_argument("--channel", help="e.g. vcan0; for udp_multicast an ff11:: group")
    g.add_argument("--bitrate", type=int, help="bit/s, for interfaces that take one")
    g.add_argument("--port", type=int, help="udp_multicast port")
    g.add_argument("--bus-config", metavar="FILE.toml", help="TOML with a [bus] table of the same keys")
    g.add_argument("--poll-spin", type=float, metavar="US",
                   help="where a node waits for a frame in its own thread (lockstep): read the bus "
                        f"without blocking for this long before blocking (default {poll_spin_default}; "
                        "0 = block at once; costs CPU, saves the wake-up latency)")


DEFAULT_POLL_SPIN_US = 1000.0


def poll_spin_from_args(args) -> float:
    """--poll-spin in seconds (default 1 ms), checked (0..100 ms)."""
    us = getattr(args, "poll_spin", None)
    us = DEFAULT_POLL_SPIN_US if us is None else us
    if not 0.0 <= us <= 100_000.0:
        raise ValueError(f"--poll-spin must be within 0..100000 us, got {us:g}")
    return us * 1e-6


def bus_config_from_args(args) -> BusConfig:
    values = {}
    if getattr(args, "bus_config", None):
        try:
            import tomllib
        except ModuleNotFoundError:  # pragma: no cover
            import tomli as tomllib
        with open(args.bus_config, "rb") as f:
            table = tomllib.load(f).get("bus", {})
        unknown = set(table) - {"interface", "channel", "bitrate", "port"}
        if unknown:
            raise ValueError(f"{args.bus_config}: unknown [bus] keys: {', '.join(sorted(unknown))}")
        values.update(table)
    for k in ("interface", "channel", "bitrate", "port"):
        v = getattr(args, k, None)
        if v is not None:
            values[k] = v
    cfg = BusConfig(**values)
    cfg.kwargs()  # validate before anything starts
    return cfg
