"""Forged udp_multicast datagrams: what python-can's ``pack_message`` would send, and worse.

Sent with a plain socket to the test's own private group and port (interface-local, hop limit 0),
never anywhere else.
"""
import socket
import struct

import msgpack


def packed(**fields) -> bytes:
    """A datagram as python-can packs a can.Message, with any field overridden (any type)."""
    d = {"timestamp": 0.0, "arbitration_id": 0x555, "is_extended_id": False, "is_remote_frame": False,
         "is_error_frame": False, "channel": None, "dlc": None, "data": b"", "is_fd": False,
         "bitrate_switch": False, "error_state_indicator": False}
    d.update(fields)
    if d["dlc"] is None and isinstance(d["data"], (bytes, bytearray)):
        d["dlc"] = len(d["data"])
    return msgpack.packb(d, use_bin_type=True)


#: (name, datagram): each one is no classic CAN frame; python-can's recv raises on most of them,
#: the rest unpack into nonsense (a float id, an FD frame, a flag that is a string)
MALFORMED = [
    ("extended id >= 2**29", packed(arbitration_id=0x2000_0000, is_extended_id=True, data=b"\0\0\0")),
    ("standard id >= 0x800", packed(arbitration_id=0x800, data=b"\0\0\0")),
    ("DLC disagrees with the data", packed(arbitration_id=0x100, dlc=8, data=b"\x01\x01\x00")),
    ("negative id", packed(arbitration_id=-1, data=b"")),
    ("not msgpack", b"\xc1\xc1\xc1"),
    ("empty datagram", b""),
    ("truncated msgpack", packed(arbitration_id=0x110, data=bytes(7))[:-3]),
    ("msgpack int", msgpack.packb(5)),
    ("msgpack list", msgpack.packb([1, 2, 3])),
    ("unknown field", packed(bogus=1)),
    ("map with int keys", msgpack.packb({1: 2})),
    ("data is a string", packed(data="abc", dlc=3)),
    ("float id", packed(arbitration_id=272.0, data=bytes(7))),
    ("bool id", packed(arbitration_id=True, data=b"")),
    ("flag is a string", packed(arbitration_id=0x100, data=b"\x01\x01\x00", is_extended_id="no")),
    ("float DLC on the valve id", packed(arbitration_id=0x100, data=b"\x01\x01\x00", dlc=3.0)),
    ("CAN FD frame", packed(arbitration_id=0x100, data=bytes(12), dlc=12, is_fd=True)),
    ("channel with a newline", packed(arbitration_id=0x555, data=b"", channel="can0\n(0.0) can0 100#000000")),
    ("nested 60000 deep", b"\x91" * 60_000 + b"\xc0"),
    ("larger than the receive buffer", packed(arbitration_id=0x555, data=bytes(5000), dlc=8)),
]


class Forger:
    """A raw IPv6 UDP socket that sends datagrams to one private bus (its group and port)."""

    def __init__(self, cfg):
        assert cfg.channel.startswith("ff11:"), cfg.channel   # interface-local only
        self.dest = (cfg.channel, cfg.port)
        self.sock = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, struct.pack("@I", 0))

    def send(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.dest)

    def close(self):
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def junk_pool(n: int = 2000, seed: int = 1):
    """Datagrams of no use to anyone: half well-formed junk frames (unknown ids, our ids with a
    wrong DLC, extended ids, error and remote frames), half malformed datagrams.  Never a frame
    of one of our messages with its right length (that would be a spoofed frame, not junk)."""
    import random
    import dbc
    rng = random.Random(seed)
    ours = {m.frame_id: m.length for m in dbc.database().messages}   # the contract's own lengths
    out = []
    for i in range(n):
        if i % 2:
            out.append(MALFORMED[rng.randrange(len(MALFORMED) - 2)][1])   # not the two largest
            continue
        kind = rng.randrange(5)
        if kind == 0:
            fid = rng.choice([x for x in range(0x7FF) if x not in ours and x not in (0x7E0, 0x7E8)][:400])
            out.append(packed(arbitration_id=fid, data=bytes(rng.randrange(256) for _ in range(rng.randrange(9)))))
        elif kind == 1:
            fid = rng.choice(sorted(ours))
            n_bad = rng.choice([k for k in range(9) if k != ours[fid]])
            out.append(packed(arbitration_id=fid, data=bytes(rng.randrange(256) for _ in range(n_bad))))
        elif kind == 2:
            out.append(packed(arbitration_id=rng.choice(sorted(ours)), is_extended_id=True,
                              data=bytes(ours[0x100])))
        elif kind == 3:
            out.append(packed(arbitration_id=0x100, is_error_frame=True, data=b""))
        else:
            out.append(packed(arbitration_id=0x110, is_remote_frame=True, dlc=7, data=b""))
    return out


def flood(channel: str, port: int, rate: float, seconds: float, max_datagrams: int, stop=None) -> tuple[int, float]:
    """Send the junk pool at ``rate`` datagrams/s (in 1 ms bursts, catching up when late) for at
    most ``seconds`` and at most ``max_datagrams`` (or until ``stop`` is set); returns (sent,
    seconds).  Stops by itself."""
    import time
    from dbc import BusConfig
    pool = junk_pool()
    sent = 0
    t0 = time.monotonic()
    with Forger(BusConfig(channel=channel, port=port)) as f:
        k = 0
        while sent < max_datagrams and time.monotonic() - t0 < seconds and not (stop and stop.is_set()):
            k += 1
            for _ in range(min(int(k * rate / 1000) - sent, max_datagrams - sent)):   # the rate, not whole kHz
                f.send(pool[sent % len(pool)])
                sent += 1
            delay = t0 + k * 1e-3 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    return sent, time.monotonic() - t0


def run_flooded(sc, rate: float, seconds: float = 200.0, max_datagrams: int = 4_000_000):
    """``run_bench(sc)`` with this module flooding the scenario's bus at ``rate`` datagrams/s in a
    process of its own (on 1 s before the nodes start, stopped after the run, bounded by
    ``seconds`` and ``max_datagrams``): (report, wall seconds of the run, the rate really sent)."""
    import json
    import os
    import sys
    import time
    from tools.bench import run_bench
    from tools.processes import NodeProcess
    here = os.path.abspath(__file__)
    flooder = NodeProcess([sys.executable, here, sc.bus.channel, str(sc.bus.port), f"{rate:g}", f"{seconds:g}",
                           str(max_datagrams)], "flooder")
    with flooder:
        time.sleep(1.0)                      # the flood is on before the nodes start
        t0 = time.monotonic()
        rep = run_bench(sc).report
        took = time.monotonic() - t0
        flooder.stop()
    offered = json.loads(flooder.stdout.strip().splitlines()[-1])
    return rep, took, offered["sent"] / offered["seconds"]


if __name__ == "__main__":   # python forge.py CHANNEL PORT RATE SECONDS MAX: a bounded flood
    import json
    import sys
    sys.path.insert(0, __import__("os").path.dirname(__import__("os").path.dirname(__import__("os").path.abspath(__file__))))
    from dbc.nodecli import die_with_parent
    die_with_parent()
    import signal
    import threading
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    ch, port, rate, secs, cap = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
    n, t = flood(ch, port, rate, secs, cap, stop)
    print(json.dumps({"sent": n, "seconds": t}), flush=True)
