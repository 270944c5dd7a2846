"""The one class that touches python-can: a bus, a receive thread and the decoded inputs.

Nodes get a :class:`Network` injected and never import ``can`` themselves, so a test can drive
a node with scripted frames (:meth:`Network.inject`) and no bus at all.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import can

from .bus import frame_fault, recv_frame
from .contract import DecodeError, database, decode_message, encode, message
from .errors import NetworkError

__all__ = ["Network", "Received", "NetworkError"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Received:
    name: str
    values: dict
    timestamp: float      #: arrival, time.monotonic() [s]


def _decode_reason(msg: str) -> str:
    """A short kind of a DecodeError ("ValveCommand: wrong DLC"), so that reasons stay few."""
    name, _, rest = msg.partition(":")
    for needle, kind in (("DLC", "wrong DLC"), ("outside", "value out of range"), ("id format", "wrong id format")):
        if needle in rest:
            return f"{name}: {kind}"
    return msg[:80]


class Network:
    """Owns a python-can bus: sends by message name, decodes what arrives.

    * ``latest(name)`` gives the newest :class:`Received` of a message (or None);
    * ``subscribe(name, fn)`` calls ``fn(received)`` from the receive thread;
    * malformed frames of our ids and frames of unknown ids are counted, never raised; so is a
      datagram that is no frame at all (:func:`dbc.bus.recv_frame`), as ``malformed``, with its
      reason in :attr:`malformed_reasons`.
    """

    MAX_REASONS = 32

    def __init__(self, bus: "can.BusABC | None", *, own_names: tuple = ()):
        self.bus = bus
        self._own = set(own_names)      # messages this node sends: ignore their echoes
        self._own_ids = {message(n).frame_id: message(n).length for n in own_names}
        self._latest: dict[str, Received] = {}
        self._subs: dict[str, list[Callable[[Received], None]]] = {}
        self._cond = threading.Condition()
        self.counts = Counter()         # received per name, plus 'malformed', 'unknown'
        self.malformed_reasons = Counter()   #: why frames were malformed (at most MAX_REASONS kinds)
        self.sent = Counter()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._threaded = True
        self._ids = {m.frame_id for m in database().messages}
        self._raw: dict[int, Callable] = {}     # non-DBC ids (diagnostics) handed over as frames
        self._raw_ignore: set[int] = set()
        self.poll_spin = 0.0            #: poll mode: busy-read this long before blocking [s]

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, thread: bool = True) -> "Network":
        """Receive on a background thread, or (``thread=False``) only inside :meth:`poll` and
        :meth:`wait_for`, in the caller's thread: no hand-over between threads, which is what a
        lockstep node wants."""
        self._threaded = thread
        if thread and self.bus is not None and self._thread is None:
            self._thread = threading.Thread(target=self._rx_loop, name="can-rx", daemon=True)
            self._thread.start()
        return self

    def poll(self, timeout: float) -> bool:
        """Receive and process at most one frame, waiting up to ``timeout`` seconds (poll mode).

        With :attr:`poll_spin` > 0 the first part of the wait reads the bus without blocking
        (busy polling) before it blocks for the rest: a blocked process wakes tens of
        microseconds after its frame arrives (milliseconds on a busy VM), a polling one at once.
        """
        if self.bus is None:
            return False
        bus = self.bus
        frame = why = None
        if self.poll_spin > 0.0 and timeout > 0.0:
            t = time.monotonic()
            end = t + min(self.poll_spin, timeout)
            while True:
                frame, why = recv_frame(bus, 0.0, check=False)
                if frame is not None or why is not None:
                    break
                now = time.monotonic()
                if now >= end:
                    timeout -= now - t
                    break
        if frame is None and why is None:
            frame, why = recv_frame(bus, max(0.0, timeout), check=False)
            if frame is None and why is None:
                return False
        if why is not None:
            self._malformed(why)
        else:
            self.inject(frame)
        return True

    def drain(self, max_frames: int = 64) -> int:
        """Process what has already arrived, without waiting (poll mode); returns how many."""
        n = 0
        while n < max_frames and self.poll(0.0):
            n += 1
        return n

    def shutdown(self) -> None:
        """Stop the receive thread and shut the bus down; safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:  # pragma: no cover - already shut down
                pass
            self.bus = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.shutdown()

    def check(self) -> None:
        if self._error is not None:
            raise NetworkError(f"receive thread failed: {self._error!r}") from self._error

    # -- receiving -------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        try:
            bus = self.bus
            while not self._stop.is_set():
                frame, why = recv_frame(bus, 0.05, check=False)
                if frame is not None:
                    self.inject(frame)
                elif why is not None:
                    self._malformed(why)
        except BaseException as e:  # keep it for check(); never die silently
            if not self._stop.is_set():
                self._error = e
                log.exception("receive thread failed")

    def inject(self, frame: "can.Message", now: float | None = None) -> Received | None:
        """Process one frame as if it had arrived (the receive thread calls this)."""
        now = time.monotonic() if now is None else now
        why = frame_fault(frame)
        if why is not None:
            self._malformed(why)
            return None
        fid = frame.arbitration_id
        if fid in self._raw and not frame.is_extended_id:
            with self._cond:
                self.counts["raw"] += 1
            self._raw[fid](frame)
            return None
        if not frame.is_extended_id and (fid in self._raw_ignore or (
                self._own_ids.get(fid) == len(frame.data) and not frame.is_error_frame)):
            # our own frames coming back (the host bus echoes them): not decoded.  A frame of
            # one of our ids with a wrong length is someone else's, and counted as malformed.
            with self._cond:
                self.counts["own"] += 1
            return None
        try:
            name, values = decode_message(frame)
        except DecodeError as e:
            if frame.arbitration_id in self._ids and not frame.is_error_frame:
                self._malformed(_decode_reason(str(e)))
            else:
                with self._cond:
                    self.counts["unknown"] += 1
            return None
        if name in self._own:
            with self._cond:
                self.counts["own"] += 1   # our own frames coming back (some buses echo)
            return None
        r = Received(name, values, now)
        with self._cond:
            self._latest[name] = r
            self.counts[name] += 1
            self._cond.notify_all()
        for fn in self._subs.get(name, ()):
            fn(r)
        return r

    def refuse(self, name: str, why: str) -> None:
        """A frame of ``name`` that decoded but whose content its receiver refuses (it contradicts
        itself or the receiver): counted as malformed, with ``why`` among the reasons, and no
        longer as a frame of ``name`` (each frame is counted once)."""
        with self._cond:
            if self.counts[name] > 0:
                self.counts[name] -= 1
        self._malformed(f"{name}: {why}")

    def _malformed(self, why: str) -> None:
        with self._cond:
            self.counts["malformed"] += 1
            r = self.malformed_reasons
            r[why if why in r or len(r) < self.MAX_REASONS else "other"] += 1

    def latest(self, name: str) -> Received | None:
        with self._cond:
            return self._latest.get(name)

    def subscribe(self, name: str, fn: Callable[[Received], None]) -> None:
        message(name)  # unknown names fail here, not silently later
        self._subs.setdefault(name, []).append(fn)

    def wait_for(self, name: str, predicate: Callable[[Received], bool] = lambda r: True,
                 timeout: float = 1.0) -> Received | None:
        """Block until the newest ``name`` satisfies ``predicate``; None on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            with self._cond:
                r = self._latest.get(name)
                if r is not None and predicate(r):
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                if self._threaded:
                    self._cond.wait(left)
                    continue
            self.poll(left)   # poll mode: receive in this thread

    @property
    def malformed(self) -> int:
        return self.counts["malformed"]

    @property
    def unknown(self) -> int:
        return self.counts["unknown"]

    def subscribe_raw(self, frame_id: int, fn: Callable[["can.Message"], None]) -> None:
        """Hand frames of a non-DBC id (e.g. the UDS request id) to ``fn`` undecoded."""
        self._raw[frame_id] = fn

    def ignore_raw(self, frame_id: int) -> None:
        """Frames of this id are ours (e.g. the UDS response id): count, do not decode."""
        self._raw_ignore.add(frame_id)

    # -- sending ---------------------------------------------------------------------------------
    def send_raw(self, frame_id: int, data: bytes) -> None:
        if self.bus is not None:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        self.sent["raw"] += 1

    def send(self, name: str, signals: dict) -> None:
        msg = message(name)
        frame = can.Message(arbitration_id=msg.frame_id, data=encode(name, signals),
                            is_extended_id=msg.is_extended_frame)
        if self.bus is not None:
            self.bus.send(frame)
        self.sent[name] += 1
