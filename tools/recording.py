"""The bench's recording: its ears on the bus, what it may write, and who else was talking.

* :class:`Recorder` reads the bench's bus through :func:`dbc.recv_frame` in a thread of its own
  and hands every frame to its listeners (the live tap, python-can's log writer); a malformed
  datagram is counted by its reason, never the end of the recording.
* :func:`check_log_path` refuses, before a run, a log python-can could not write.
* :func:`foreign_frames` names the frames in a recording that neither the bench, the controller
  nor the plant sent, as far as the frames show it (CAN has no sender authentication).
"""
from __future__ import annotations

import json
import logging
import os
import threading
from collections import Counter

import dbc
from dbc.bus import recv_frame
from dbc.errors import ParameterError

__all__ = ["Recorder", "check_log_path", "foreign_frames", "in_sequence", "sequence_window", "LOG_SUFFIXES",
           "read_json"]

log = logging.getLogger(__name__)


class Recorder:
    """The bench's ears: reads its bus in a thread of its own through :func:`dbc.recv_frame` and
    hands each frame to the listeners (the live tap, the log writer).  A malformed datagram is
    counted by its reason and dropped, never the end of the recording; anything else that stops
    the thread is kept in :attr:`error` for the bench loop to see at once."""

    MAX_REASONS = 32

    def __init__(self, bus, listeners):
        self.bus = bus
        self.listeners = listeners
        self.malformed: Counter = Counter()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-recorder", daemon=True)

    def start(self) -> "Recorder":
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame, why = recv_frame(self.bus, 0.05)
                if why is not None:
                    m = self.malformed
                    m[why if why in m or len(m) < self.MAX_REASONS else "other"] += 1
                    continue
                if frame is None:
                    continue
                frame.channel = None     # one bus, one channel (a log writer prints the name)
                for listener in self.listeners:
                    listener.on_message_received(frame)
        except BaseException as e:
            if not self._stop.is_set():
                self.error = e
                log.exception("the recorder failed")

    def stop(self) -> None:
        """Stop the thread, then every listener (the log writer flushes and closes); safe twice."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for listener in self.listeners:
            try:
                listener.stop()
            except Exception:  # pragma: no cover - a writer that cannot close
                log.exception("stopping %r", listener)
        self.listeners = []


def read_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


#: the log formats a recording may take: suffix -> the module that must import for it
LOG_SUFFIXES = {"asc": None, "blf": None, "log": None, "csv": None, "db": None, "trc": None, "txt": None,
                "mf4": "asammdf"}


def check_log_path(path: str) -> str:
    """Refuse, before the run, a recording python-can could not write (a format it does not know
    or lacks the package for, a missing or read-only directory): the run would be lost."""
    from dbc.options import check_output
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in LOG_SUFFIXES:
        raise ParameterError(f"--log {path}: python-can writes no .{ext or '(none)'} log "
                             f"(use {', '.join('.' + s for s in LOG_SUFFIXES if LOG_SUFFIXES[s] is None)})")
    need = LOG_SUFFIXES[ext]
    if need:
        import importlib.util
        if importlib.util.find_spec(need) is None:
            raise ParameterError(f"--log {path}: a .{ext} log needs the {need} package, which is not installed")
    return check_output(path, "--log")


COMMAND_NAMES = {1: "EXTEND", 2: "RETRACT", 3: "CYCLES", 4: "STOP", 5: "RESET", 6: "MASS"}
STATE_NAMES = ("STOP", "RUN", "FAULT")
MAX_FOREIGN = 20


#: frames looked at after a jump to tell a restarted sender from a foreign frame
LOOKAHEAD = 4


def sequence_window(clock: str, mod: int) -> int:
    """How far a counter may step before it is a jump: a recorder under load may miss a frame."""
    return 8 if clock == "lockstep" else (64 if mod > 256 else 16)


def in_sequence(seq: list, field: str, mod: int, window: int):
    """Walk a counter's frames ``seq`` [(t, values, data)]: yield (index, verdict) with verdict
    None (in sequence), "out of sequence" (it jumps away while the next frame goes on from where
    the sequence was), "counter jump" (a jump the next frames follow: a restarted sender), or
    "same counter, other content"."""
    cur = data_cur = None
    for i, (t, v, data) in enumerate(seq):
        c = int(v[field])
        if cur is None:
            cur, data_cur = c, data
            yield i, None
            continue
        d = (c - cur) % mod
        if d == 0:
            yield i, (None if data == data_cur else "same counter, other content")
            continue
        if d <= window:
            cur, data_cur = c, data
            yield i, None
            continue
        # a jump that the frames after it follow is a restarted sender; one that they do not
        # follow (they go on from where the sequence was, or are other foreign frames) is not
        ahead = [int(f[1][field]) for f in seq[i + 1:i + 1 + LOOKAHEAD]]
        new = sum(1 for n in ahead if (n - c) % mod <= window)
        old = sum(1 for n in ahead if (n - cur) % mod <= window + LOOKAHEAD)
        if ahead and new <= old:
            yield i, "out of sequence"
        else:
            cur, data_cur = c, data
            yield i, "counter jump"


def foreign_frames(frames: list, own: list, clock: str, plant_report: dict | None = None) -> dict:
    """Frames that someone other than the bench, the controller and the plant put on the bus,
    as far as the recording shows them (CAN has no sender authentication):

    * a ControllerCommand the bench did not send (it knows what it sent), with what the
      controller's state did within half a second;
    * a ValveCommand or PlantKinematics out of sequence: a counter (ScanCounter, Seq) that jumps
      away from the sequence while the next frame goes on from where the sequence was (a real
      jump - a restarted controller - is followed by frames that continue from it, and is
      listed as a jump);
    * two consecutive frames with the same counter and different content.

    Returns {"count": n, "by_kind": {...}, "frames": [the first MAX_FOREIGN], "effect": text}."""
    found = _Foreign(frames[0].timestamp if frames else 0.0)
    status, series = _status_and_series(frames)
    _commands_not_sent(frames, own, status, found)
    for name, field in (("ValveCommand", "ScanCounter"), ("PlantKinematics", "Seq")):
        _out_of_sequence(series[name], name, field, clock, found)
    effect = None
    if plant_report and plant_report.get("stats"):
        ps = plant_report["stats"]
        effect = (f"the plant ignored {ps.get('out_of_sequence', 0)} out-of-sequence valve frame(s) "
                  f"and followed {ps.get('resyncs', 0)} new sequence(s)")
    return {"count": sum(found.kinds.values()), "by_kind": dict(found.kinds), "frames": found.items,
            **({"plant": effect} if effect else {})}


class _Foreign:
    """The foreign frames found: counted by kind, the first MAX_FOREIGN kept."""

    def __init__(self, t_first: float):
        self.t_first = t_first
        self.items: list[dict] = []
        self.kinds: Counter = Counter()

    def note(self, kind, t, message, what, effect=None) -> None:
        self.kinds[kind] += 1
        if len(self.items) < MAX_FOREIGN:
            self.items.append({"kind": kind, "t_s": round(t - self.t_first, 4), "message": message, "what": what,
                               **({"effect": effect} if effect else {})})


def _status_and_series(frames: list):
    """([(t, controller state)], {"ValveCommand": [(t, values, data)], "PlantKinematics": [...]})."""
    status = []
    series = {"ValveCommand": [], "PlantKinematics": []}
    for f in frames:
        if f.is_extended_id:
            continue
        try:
            name, v = dbc.decode_message(f)
        except dbc.DecodeError:
            continue
        if name == "ControllerStatus":
            status.append((f.timestamp, v["State"]))
        elif name in series:
            series[name].append((f.timestamp, v, bytes(f.data)))
    return status, series


def _commands_not_sent(frames: list, own: list, status: list, found: _Foreign) -> None:
    """Every ControllerCommand the bench did not send (``own``), with what the controller's state
    did within half a second of it."""
    left = Counter(own)
    cmd_id = dbc.message("ControllerCommand").frame_id
    for f in frames:
        if f.arbitration_id != cmd_id or f.is_extended_id:
            continue
        key = (f.arbitration_id, bytes(f.data))
        if left[key] > 0:
            left[key] -= 1
            continue
        try:
            v = dbc.decode("ControllerCommand", f.data)
        except dbc.DecodeError:
            continue   # counted as malformed in the wire section
        before = [s for t, s in status if t <= f.timestamp]
        after = [s for t, s in status if f.timestamp < t <= f.timestamp + 0.5]
        was = before[-1] if before else None
        changed = next((s for s in after if s != was), None)
        effect = (f"the controller went from {STATE_NAMES[was]} to {STATE_NAMES[changed]}"
                  if changed is not None and was is not None else "no change of the controller's state seen")
        found.note("command not sent by the bench", f.timestamp, "ControllerCommand",
                   f"{COMMAND_NAMES.get(int(v['Command']), v['Command'])} (CommandSeq {int(v['CommandSeq'])})", effect)


def _out_of_sequence(seq: list, name: str, field: str, clock: str, found: _Foreign) -> None:
    """The frames of one counter's series ``seq`` [(t, values, data)] that are not in its sequence."""
    mod = dbc.face.modulus(name, field)
    cur = None
    for i, verdict in in_sequence(seq, field, mod, sequence_window(clock, mod)):
        t, v, _ = seq[i]
        c = int(v[field])
        if verdict == "same counter, other content":
            found.note(verdict, t, name, f"{field} {c} again with other signals")
        elif verdict == "out of sequence":
            off = (c - cur) % mod
            off = off if off < mod // 2 else off - mod
            found.note(verdict, t, name, f"{field} {c}, {abs(off)} {'ahead of' if off > 0 else 'behind'} "
                                         f"the sequence at {cur}")
        elif verdict == "counter jump":
            found.note(verdict, t, name, f"{field} jumped from {cur} to {c} and went on from there")
        if verdict in (None, "counter jump"):
            cur = c
