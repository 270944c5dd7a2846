"""A fault-injecting relay between the controller's bus and the plant's bus.

With faults in a scenario the bench puts the two nodes on two private host-local buses and
forwards every frame between them through this relay, which drops, delays, corrupts or freezes
them as the scenario says.  Bounded: it stops with the bench, and its queue never grows past
``max_pending`` frames.

It forwards every frame exactly once and never what it sent itself: on the host bus a socket
hears its own datagrams (multicast loopback), so each frame the relay sends carries the relay's
own channel name (python-can's udp_multicast carries ``Message.channel`` in the datagram) and a
frame coming back with that name is counted as an echo, not forwarded again.  A malformed
datagram is counted and dropped (:func:`dbc.bus.recv_frame`).
"""
from __future__ import annotations

import heapq
import itertools
import os
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import ClassVar

import can

import dbc
from dbc.bus import recv_frame
from dbc.options import number, whole, write_files

__all__ = ["Faults", "Relay"]


@dataclass(frozen=True)
class Faults:
    drop: float = 0.0               #: fraction of frames dropped, each direction [0..1)
    delay: float = 0.0              #: extra latency of every frame [s]
    corrupt: float = 0.0            #: fraction of frames with one byte flipped [0..1)
    freeze_counter_at: float | None = None   #: from then on the alive counters stay frozen [s]
    kill_plant_at: float | None = None       #: SIGKILL the plant then [s]
    kill_controller_at: float | None = None  #: SIGKILL the controller then [s]
    seed: int = 1

    #: the faults that happen at an instant [s]: field -> what happens then (one list for the
    #: checks and for the report of a fault whose instant the run never reached)
    TIMED: ClassVar[dict] = {"freeze_counter_at": "freeze of the alive counters (ScanCounter, Seq)",
                             "kill_plant_at": "kill of the plant", "kill_controller_at": "kill of the controller"}

    def validate(self) -> "Faults":
        for name in ("drop", "corrupt"):
            number(f"faults.{name} (a fraction)", getattr(self, name), 0.0, 1.0, hi_open=True)
        number("faults.delay", self.delay, 0.0, 1.0, "s")
        for name in self.TIMED:
            v = getattr(self, name)
            if v is not None:
                number(f"faults.{name}", v, 0.0, 3600.0, "s")
        whole("faults.seed", self.seed, 0, 2 ** 63 - 1)
        return self

    @property
    def any_on_the_wire(self) -> bool:
        return bool(self.drop or self.delay or self.corrupt or self.freeze_counter_at is not None)

    def describe(self) -> list[str]:
        out = []
        if self.drop:
            out.append(f"drop {self.drop:.0%} of frames")
        if self.delay:
            out.append(f"delay frames by {self.delay * 1e3:g} ms")
        if self.corrupt:
            out.append(f"corrupt {self.corrupt:.0%} of frames")
        if self.freeze_counter_at is not None:
            out.append(f"freeze the alive counters (ScanCounter, Seq) from {self.freeze_counter_at:g} s")
        if self.kill_plant_at is not None:
            out.append(f"kill the plant at {self.kill_plant_at:g} s")
        if self.kill_controller_at is not None:
            out.append(f"kill the controller at {self.kill_controller_at:g} s")
        return out


_relay_ids = itertools.count(1)


class Relay:
    def __init__(self, ctrl_cfg: dbc.BusConfig, plant_cfg: dbc.BusConfig, faults: Faults,
                 max_pending: int = 10_000):
        self.faults = faults
        self.a = dbc.open_bus(ctrl_cfg)
        self.b = dbc.open_bus(plant_cfg)
        self.rng = random.Random(faults.seed)
        self.counts = Counter()
        self.max_pending = max_pending
        self.error: BaseException | None = None
        self._heap = []
        self._tie = itertools.count()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._frozen = {}
        #: the channel name on every frame this relay sends: what comes back with it is our echo
        self.tag = f"pneumohil-relay-{os.getpid()}-{next(_relay_ids)}"
        # the alive counters: the valve ScanCounter (bytes 1-2) and the kinematics Seq (byte 6)
        self._counters = {dbc.face.frame_id("ValveCommand"): dbc.face.byte_slice("ValveCommand", "ScanCounter"),
                          dbc.face.frame_id("PlantKinematics"): dbc.face.byte_slice("PlantKinematics", "Seq")}
        self._threads = [threading.Thread(target=self._pump, args=(self.a, self.b, "to_plant"), daemon=True),
                         threading.Thread(target=self._pump, args=(self.b, self.a, "to_controller"), daemon=True),
                         threading.Thread(target=self._release, daemon=True)]

    def start(self) -> "Relay":
        self._t0 = time.monotonic()
        for t in self._threads:
            t.start()
        return self

    def _mangle(self, frame: can.Message, direction: str) -> can.Message | None:
        f = self.faults
        now = time.monotonic() - self._t0
        if f.drop and self.rng.random() < f.drop:
            self.counts[f"dropped_{direction}"] += 1
            return None
        data = bytearray(frame.data)
        where = self._counters.get(frame.arbitration_id)
        if f.freeze_counter_at is not None and where is not None and now >= f.freeze_counter_at \
                and len(data) >= where.stop:
            frozen = self._frozen.setdefault(frame.arbitration_id, bytes(data[where]))
            data[where] = frozen
            self.counts["frozen"] += 1
        if f.corrupt and data and self.rng.random() < f.corrupt:
            data[self.rng.randrange(len(data))] ^= 1 << self.rng.randrange(8)
            self.counts[f"corrupted_{direction}"] += 1
        return can.Message(arbitration_id=frame.arbitration_id, data=bytes(data),
                           is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
                           is_error_frame=frame.is_error_frame, dlc=frame.dlc, channel=self.tag)

    def _pump(self, src, dst, direction: str) -> None:
        while not self._stop.is_set():
            try:
                frame, why = recv_frame(src, 0.05)
            except Exception as e:   # the bus went away: keep the reason, stop this direction
                self.counts[f"receive_failed_{direction}"] += 1
                self.error = e
                return
            if why is not None:
                self.counts[f"malformed_{direction}"] += 1
                continue
            if frame is None:
                continue
            if frame.channel == self.tag:
                self.counts[f"echo_ignored_{direction}"] += 1   # what we sent, heard back
                continue
            out = self._mangle(frame, direction)
            if out is None:
                continue
            self.counts[f"forwarded_{direction}"] += 1
            if self.faults.delay:
                with self._lock:
                    if len(self._heap) >= self.max_pending:
                        self.counts["overflow"] += 1
                        continue
                    heapq.heappush(self._heap, (time.monotonic() + self.faults.delay, next(self._tie), dst, out))
            else:
                self._send(dst, out)

    def _send(self, dst, frame) -> None:
        try:
            dst.send(frame)
        except can.CanError:
            self.counts["send_failed"] += 1

    def _release(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            due = []
            with self._lock:
                while self._heap and self._heap[0][0] <= now:
                    due.append(heapq.heappop(self._heap))
            for _, _, dst, frame in due:
                self._send(dst, frame)
            time.sleep(0.0002 if self.faults.delay else 0.05)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(2.0)
        for bus in (self.a, self.b):
            try:
                bus.shutdown()
            except Exception:  # pragma: no cover
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def main(argv=None) -> int:
    """``python -m tools.relay``: run a relay as its own process (its own interpreter lock, so
    that forwarding never waits behind the bench's recorder)."""
    import argparse
    import json
    import signal
    from dbc.nodecli import die_with_parent
    from dbc.options import arg_number
    die_with_parent()
    ap = argparse.ArgumentParser(prog="python -m tools.relay")
    ap.add_argument("--controller-bus", required=True, help="JSON of the controller side's BusConfig")
    ap.add_argument("--plant-bus", required=True, help="JSON of the plant side's BusConfig")
    ap.add_argument("--faults", required=True, help="JSON of the Faults")
    ap.add_argument("--stats", help="write the counts here at exit")
    ap.add_argument("--duration", type=arg_number(0.0, 86_400.0, "s", lo_open=True), default=3600.0)
    args = ap.parse_args(argv)
    a = dbc.BusConfig(**json.loads(args.controller_bus))
    b = dbc.BusConfig(**json.loads(args.plant_bus))
    faults = Faults(**json.loads(args.faults)).validate()
    import sys
    sys.setswitchinterval(2e-4)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *x: stop.set())
    relay = Relay(a, b, faults).start()
    try:
        stop.wait(args.duration)
    finally:
        relay.stop()
        if args.stats:
            write_files({args.stats: json.dumps(dict(relay.counts))}, "--stats")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
