"""Learning the braking start from stroke to stroke, and keeping what was learned in flash.

After every stroke the controller measures what it can measure on real hardware with a
position sensor that also reports velocity (``PlantKinematics``): the arrival velocity (the
velocity of the last sample before the end switch closed, carried on to the cap with the
acceleration of the last two samples), whether the piston turned back or stalled before it
arrived (it braked too early: on the wrong side of the cliff, where it stops short; the program's
rescue drives it on to the cap instead of letting it be accelerated again into a hard impact),
and how far it travelled back from the cap after arriving (reported, not used by the law).  It
does not read the plant's impact reports (``PlantStatus``): hardware has no such sensor.  It then
moves the braking start x1 of that direction for the next stroke:

* the first stroke on an untaught cylinder brakes ``start_offset`` later than the table says:
  on the late (safe) side of the cliff for every plant of ``benchmarks/bench_learning.py``'s
  matrix (one factor at a time and three corners); not for every combination inside it (mass
  -10 % with 20 % friction turns back on its first stroke, rescued at under 0.1 m/s).  With a
  robust table (made over an uncertainty set, ``table generate --uncertainty``) the controller
  starts at the table's own braking start instead: late of the cliff for every plant of the set,
  by the table's proof (``tests/test_learning.py`` tries masses inside the set it never saw);
* while the arrival is faster than ``accept``, x1 moves earlier by a damped secant step on
  v²(x1), which is close to linear beside the cliff (the slope measured from the last two
  strokes, bounded), never more than ``max_step``, approaching the cliff from the late side only;
* a step earlier that did not make the arrival softer went past the valley's bottom (or the
  measurement changed): x1 goes halfway back, and never again as early;
* a turn-back marks a floor: x1 steps back later by ``back_step`` and never again comes within
  ``floor_margin`` of the floor;
* an arrival at or below ``accept`` holds x1 (converged) until a stroke arrives faster again.

The braking end x2 is placed ``gap`` before the cap while learning: braking to the cap itself
leaves the piston at the cliff edge with ~0.07 m/s on the paper's cylinder, while a short
positioning zone gives a valley of arrival velocities well below 0.05 m/s beside the cliff.

Corrections are kept per direction and per payload mass (the mass a command set, 0.1 kg
resolution), in a record of their own in the controller's flash directory: two slots written
alternately, each with a sequence number and a CRC, so that a power cut (a SIGKILL) while one is
written leaves the other; a record whose CRC holds but whose contents are absurd is refused.
"""
from __future__ import annotations

import copy
import logging
import math
import os
import struct
import threading
import zlib
from dataclasses import dataclass

from dbc import face as _face
from dbc.face import modulus as _modulus
from dbc.errors import FlashError, ParameterError, PneumohilError
from dbc.options import open_nofollow, read_input

from .program import Direction, InputImage


#: the kinematics frame's alive counter wraps at this (the DBC's)
_SEQ_MOD = _modulus("PlantKinematics", "Seq")

__all__ = ["LearnConfig", "DirectionState", "Learner", "LearnedStore", "RECORD_NAMES", "RecordError", "MODES",
           "encode_record", "decode_record"]

#: learning state of a direction, as ControllerLearning reports it
OFF, CONSERVATIVE, APPROACHING, CONVERGED = (_face.LearnState.OFF, _face.LearnState.CONSERVATIVE,
                                           _face.LearnState.APPROACHING, _face.LearnState.CONVERGED)
MODES = {OFF: "off", CONSERVATIVE: "conservative", APPROACHING: "approaching", CONVERGED: "converged"}


class RecordError(PneumohilError, ValueError):
    """A learned record that must not be used (bad CRC, bad layout, absurd contents)."""


def _finite_in(name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
        raise ParameterError(f"learning {name} must be within {lo:g}..{hi:g}, got {v!r}")


@dataclass(frozen=True)
class LearnConfig:
    """The learning law's constants (SI: m, m/s)."""

    target: float = 0.025         #: arrival velocity aimed at [m/s]
    accept: float = 0.04          #: arrivals at or below this hold x1 [m/s]
    start_offset: float = 5.0e-3   #: the first stroke brakes this much later than the table [m]
    gap: float | None = 0.5e-3    #: x2 this far before the cap while learning (None: the table's x2) [m]
    #: v² grows about linearly with a later braking start beside the cliff: the first guess of
    #: d(v²)/dx1 [m²/s² per m] (the paper's cylinder: about 8) and the bounds of the measured one
    slope: float = 10.0
    slope_min: float = 3.0
    slope_max: float = 60.0
    damping: float = 0.7          #: the fraction of the secant step taken
    max_step: float = 5e-3        #: never more than this per stroke [m]
    back_step: float = 1e-3       #: after a turn-back, this much later [m]
    floor_margin: float = 0.5e-3  #: never again this close to a turn-back [m]
    turn_back: float = 5e-3       #: a velocity against the stroke beyond this is a turn-back [m/s]
    #: a learned braking start keeps at least this fraction of the table's braking zone (from the
    #: table's x1 to the x2 in use): never so late that the piston is not braked
    keep_braking: float = 0.5

    def validate(self) -> "LearnConfig":
        _finite_in("target", self.target, 1e-4, 0.9)
        _finite_in("accept (the velocity learning holds at)", self.accept, self.target, 1.0)
        # the first stroke of an untaught cylinder brakes late, never early
        _finite_in("start offset", self.start_offset, 0.0, LIMIT)
        if self.gap is not None:
            _finite_in("gap", self.gap, 0.0, 0.05)
        _finite_in("slope_min", self.slope_min, 0.1, 1e4)
        _finite_in("slope_max", self.slope_max, self.slope_min, 1e4)
        _finite_in("slope", self.slope, self.slope_min, self.slope_max)
        _finite_in("damping", self.damping, 0.05, 1.0)
        _finite_in("max step", self.max_step, 1e-6, 0.05)
        _finite_in("back step", self.back_step, 1e-6, 0.05)
        _finite_in("floor margin", self.floor_margin, 0.0, 0.05)
        _finite_in("turn-back velocity", self.turn_back, 1e-4, 1.0)
        _finite_in("kept braking zone", self.keep_braking, 0.05, 1.0)
        return self


@dataclass
class DirectionState:
    """What was learned for one direction (and payload mass)."""

    correction: float             #: x1 shift from the table's, along the motion [m] (+ = later)
    mode: int = CONSERVATIVE
    strokes: int = 0
    slope: float = 10.0           #: d(v²)/dx1 [m²/s² per m]
    floor: float = -math.inf      #: the earliest correction still allowed [m] (after turn-backs)
    last_v: float = math.nan      #: the last measured arrival velocity [m/s]
    prev_c: float = math.nan      #: the correction and velocity of the stroke before [m], [m/s]
    prev_v: float = math.nan
    turned_back: int = 0          #: strokes that turned back
    streak: int = 0               #: turn-backs in a row


@dataclass
class _Stroke:
    direction: Direction
    key: tuple                    #: the state it is learned into (mass, direction, from rest)
    moving: bool = False
    turned_back: bool = False
    rescued: str = ""             #: the program drove it on to the cap: "turn-back" or "stall"
    arrived: bool = False
    v_arrival: float = math.nan
    x_arrival: float = math.nan
    back: float = 0.0             #: largest travel back from the arrival position [m]
    samples: int = 0
    x_last: float = math.nan      #: the last sample before arrival: position, velocity along the motion
    w_last: float = math.nan
    w_prev: float = math.nan
    seq_last: int = -1
    seq_prev: int = -1
    x1_used: float = math.nan     #: the braking start the stroke used [m]
    c_used: float = math.nan      #: the correction it amounted to [m] (the learned one, unless held)
    clamped: str | None = None    #: why the learned start was held within Learner.bounds


#: a secant of v² over less than this [m²/s²] is measurement noise, not a slope
SECANT_NOISE = 2e-3
#: corrections and floors a record may hold [m]: beyond, it is refused (CRC-valid nonsense)
LIMIT = 0.02
#: at most this many (mass, direction, start) entries; the one learned from least goes first
MAX_ENTRIES = 256
#: a learned braking start lies at least this far past its stroke's start [m] (an image's rule)
MIN_ACCELERATION = 1e-6


class Learner:
    """The learning law of the module docstring, for a controller's two directions.

    ``x_lo``/``x_hi``: the stroke's ends (x01, L - x01) [m]; ``seq_interval``: the time between
    two kinematics frames [s] (the acceleration estimate of the arrival); ``on_update(learner)``
    is called after every update (the node writes the record to flash there).  Strokes begun by a
    command (from rest) and strokes begun after the dwell of a cycle start from other states and
    are learned apart."""

    def __init__(self, config: LearnConfig = LearnConfig(), x_lo: float = 0.01, x_hi: float = 0.39,
                 states: dict | None = None, on_update=None, seq_interval: float = 1e-3, mass: float = 0.0):
        self.config = config.validate()
        if not (math.isfinite(x_lo) and math.isfinite(x_hi) and x_lo < x_hi):
            raise ParameterError(f"learning needs the stroke's ends, got {x_lo!r}..{x_hi!r} m")
        self.x_lo, self.x_hi = float(x_lo), float(x_hi)
        self.states: dict[tuple, DirectionState] = {}
        for k, st in (states or {}).items():
            # a new session: no secant across a power cycle (the last stroke is long gone)
            st.prev_c = st.prev_v = math.nan
            self.states[k] = st
        self.mass_key = float(mass)   #: the payload mass the corrections are kept for [kg]
        self.seq_interval = float(seq_interval)
        self.on_update = on_update
        self._stroke: _Stroke | None = None
        self._from_rest = True
        self.history: list[dict] = []  #: every update: direction, correction used, measurement, next
        self.clamps: dict[tuple, str | None] = {}   #: per state: why its braking start was last held
        self.evicted = 0

    # -- state --------------------------------------------------------------------------------
    def key(self, d: Direction, from_rest: bool | None = None) -> tuple:
        fr = self._from_rest if from_rest is None else from_rest
        return (round(self.mass_key, 1), int(d), int(bool(fr)))

    def state(self, d: Direction, from_rest: bool | None = None, key: tuple | None = None) -> DirectionState:
        key = key or self.key(d, from_rest)
        st = self.states.get(key)
        if st is None:
            if len(self.states) >= MAX_ENTRIES:       # the record holds MAX_ENTRIES: the least learned goes
                victim = min(self.states, key=lambda k: self.states[k].strokes)
                del self.states[victim]
                self.evicted += 1
            # a start learned for the other start state (from rest / in a cycle) of this direction
            # and mass is a better first guess than the conservative offset, one back step later
            other = self.states.get(key[:2] + (1 - key[2],))
            c0 = self.config.start_offset
            if other is not None and other.strokes > 0 and other.turned_back == 0:
                c0 = min(c0, other.correction + self.config.back_step)
            st = self.states[key] = DirectionState(c0, slope=other.slope if other is not None else self.config.slope)
        return st

    def reset(self) -> None:
        self.states.clear()
        self._stroke = None

    def bounds(self, d: Direction, x1: float, x2: float) -> tuple[float, float]:
        """The earliest and the latest braking start a correction may give direction ``d`` [m],
        from the table's ``x1`` and the braking end ``x2`` in use: inside the stroke, at least
        :data:`MIN_ACCELERATION` past its start (as an image must be: else the piston never gets
        going), and no later than the table's start plus ``1 - config.keep_braking`` of the
        braking zone to ``x2`` (a start at x2 never brakes: a record at its ±LIMIT on a short
        braking zone put extend x1 past the cap and the piston hit unbraked at 0.37 m/s)."""
        keep = self.config.keep_braking
        if d == Direction.EXTEND:
            early = self.x_lo + MIN_ACCELERATION
            late = x1 + (1.0 - keep) * (x2 - x1) if x2 > x1 else x2
            return early, max(min(late, x2, self.x_hi), early)
        early = self.x_hi - MIN_ACCELERATION
        late = x1 - (1.0 - keep) * (x1 - x2) if x1 > x2 else x2
        return early, min(max(late, x2, self.x_lo), early)

    def coordinates(self, d: Direction, x1: float, x2: float) -> tuple[float, float]:
        """(x1, x2) for direction ``d`` from the table's: x2 ``gap`` before the cap, x1 moved by
        the learned correction and held within :meth:`bounds`; a held start is noted (the
        stroke's history entry and :meth:`report` say so)."""
        ds = 1.0 if d == Direction.EXTEND else -1.0
        cap = self.x_hi if ds > 0 else self.x_lo
        if self.config.gap is not None:
            x2 = cap - ds * self.config.gap
        key = self.key(d)
        c = self.state(d).correction
        early, late = self.bounds(d, x1, x2)
        want = x1 + ds * c
        x1_used = min(max(want, early), late) if ds > 0 else max(min(want, early), late)
        note = None
        if x1_used != want:
            note = (f"the learned {c * 1e3:+.3f} mm would brake at {want * 1e3:.3f} mm, "
                    + ("past the latest start that still brakes" if ds * (want - late) > 0 else
                       "before the stroke leaves room to accelerate")
                    + f"; held at {x1_used * 1e3:.3f} mm ({ds * (x1_used - x1) * 1e3:+.3f} mm)")
        self.clamps[key] = note
        s = self._stroke
        if s is not None and s.direction == d:
            s.x1_used, s.c_used, s.clamped = x1_used, ds * (x1_used - x1) if note else c, note
        return x1_used, x2

    # -- measuring ----------------------------------------------------------------------------
    def begin(self, d: Direction, from_rest: bool = False) -> None:
        """A stroke begins: by a command (``from_rest``) or after the dwell of a cycle."""
        self._from_rest = bool(from_rest)
        self._stroke = _Stroke(Direction(d), self.key(d))

    def rescued(self, d: Direction, why: str) -> None:
        """The program drove the stroke on to its cap: it braked too early."""
        if self._stroke is not None and self._stroke.direction == d:
            self._stroke.rescued = why

    def sample(self, d: Direction, image: InputImage, at_end: bool) -> None:
        s = self._stroke
        if s is None or s.direction != d or not image.valid:
            return
        ds = 1.0 if d == Direction.EXTEND else -1.0
        w = ds * image.velocity
        s.samples += 1
        if not s.arrived:
            if at_end:
                s.arrived = True
                s.v_arrival = self._at_cap(s, ds) if s.moving else 0.0
                s.x_arrival = image.position
                return
            if w > 10 * self.config.turn_back:
                s.moving = True
            elif s.moving and w < -self.config.turn_back:
                s.turned_back = True
            if image.seq != s.seq_last:
                s.w_prev, s.seq_prev = s.w_last, s.seq_last
                s.x_last, s.w_last, s.seq_last = image.position, w, image.seq
        else:
            s.back = max(s.back, ds * (s.x_arrival - image.position))

    def _at_cap(self, s: _Stroke, ds: float) -> float:
        """The arrival velocity: the last sample before the end switch closed, carried on to the
        cap with the acceleration of the last two samples (v² = w² + 2·a·gap): at a slow scan the
        last sample is milliseconds before the contact."""
        w = s.w_last
        if w != w:
            return math.nan
        gap = ds * ((self.x_hi if ds > 0 else self.x_lo) - s.x_last)
        if s.w_prev == s.w_prev and s.seq_prev >= 0 and gap > 0:
            n = (s.seq_last - s.seq_prev) % _SEQ_MOD or 1
            a = (w - s.w_prev) / (n * self.seq_interval)
            return math.sqrt(max(0.0, w * w + 2.0 * a * gap))
        return max(w, 0.0)

    def close(self) -> dict | None:
        """The stroke's window ended (the next stroke begins, or a stop): learn from it."""
        s, self._stroke = self._stroke, None
        if s is None or s.samples == 0:
            return None
        if not s.moving or not (s.arrived or s.turned_back or s.rescued) or s.samples < 3:
            # it never moved (already at its cap), or nothing to learn from: in the history (one
            # entry per stroke), not learned from
            st = self.states.get(s.key)
            c = st.correction if st is not None else self.config.start_offset
            entry = {"direction": s.direction.name.lower(), "from_rest": bool(s.key[2]), "mass_kg": s.key[0],
                     "correction_mm": c * 1e3, "arrival_m_s": None, "turned_back": False, "rescued": None,
                     "travel_back_mm": None, "x1_mm": None, "clamped": None, "next_correction_mm": c * 1e3,
                     "mode": "not learned (did not move)"}
            self.history.append(entry)
            return entry
        cfg = self.config
        st = self.state(s.direction, key=s.key)
        # the law learns from the start the stroke used: a held one is where it stands
        c = s.c_used if s.clamped else st.correction
        first = st.strokes == 0
        st.strokes = min(st.strokes + 1, 65535)
        early = s.turned_back or bool(s.rescued)
        entry = {"direction": s.direction.name.lower(), "from_rest": bool(s.key[2]), "mass_kg": s.key[0],
                 "correction_mm": c * 1e3, "arrival_m_s": s.v_arrival, "turned_back": early,
                 "rescued": s.rescued or None, "travel_back_mm": s.back * 1e3,
                 "x1_mm": None if s.x1_used != s.x1_used else s.x1_used * 1e3, "clamped": s.clamped}
        if early:
            st.turned_back += 1
            st.floor = max(st.floor, c + cfg.floor_margin)
            # every turn-back in a row steps twice as far back: a record that was wrong by
            # centimetres is left in a few strokes, not in one per millimetre
            st.streak = min(st.streak + 1, 4)
            st.correction = min(max(c + cfg.back_step * 2 ** (st.streak - 1), st.floor), LIMIT)
            st.mode = APPROACHING
            st.prev_c = st.prev_v = math.nan
        else:
            st.streak = 0
            v = float(s.v_arrival)
            st.last_v = v
            stepped_earlier = st.prev_v == st.prev_v and st.prev_c - c > 1e-6
            if v <= cfg.accept:
                st.mode = CONVERGED
            elif stepped_earlier and v >= st.prev_v:
                # braking earlier did not make it softer: the valley's bottom lies between the
                # two starts (or it was passed, and the cliff is near): halfway back, and never
                # again as early as this one
                st.floor = max(st.floor, c + 0.25 * (st.prev_c - c))
                st.correction = max(0.5 * (c + st.prev_c), st.floor)
                st.prev_c = st.prev_v = math.nan
                st.mode = APPROACHING
            else:
                if stepped_earlier and abs(st.prev_v ** 2 - v ** 2) >= SECANT_NOISE:
                    k = (st.prev_v ** 2 - v ** 2) / (st.prev_c - c)
                    st.slope = min(max(k, cfg.slope_min), cfg.slope_max)
                step = min(cfg.damping * (v * v - cfg.target ** 2) / st.slope, cfg.max_step)
                if st.prev_c == st.prev_c:   # never more than half as far again as the last step
                    step = min(step, max(1.5 * abs(st.prev_c - c), 1e-3))
                new = max(c - step, st.floor, -LIMIT)
                if first:
                    st.prev_c = st.prev_v = math.nan
                else:
                    st.prev_c, st.prev_v = c, v
                st.correction = new
                st.mode = APPROACHING
        entry["next_correction_mm"] = st.correction * 1e3
        entry["mode"] = MODES[st.mode]
        self.history.append(entry)
        if self.on_update is not None:
            self.on_update(self)
        return entry

    def report(self) -> dict:
        out = {}
        for (m, d, fr), st in sorted(self.states.items()):
            key = f"{Direction(d).name.lower()}" + (" from rest" if fr else "") + (f" @{m:g} kg" if m else "")
            out[key] = {"correction_mm": st.correction * 1e3, "mode": MODES[st.mode], "strokes": st.strokes,
                        "slope_m2_s2_per_mm": st.slope * 1e-3,
                        "last_arrival_m_s": None if st.last_v != st.last_v else st.last_v,
                        "turn_backs": st.turned_back, "floor_mm": None if st.floor == -math.inf else st.floor * 1e3,
                        "clamped": self.clamps.get((m, d, fr))}
        return out


# -- the record in flash ----------------------------------------------------------------------
MAGIC = b"PHLR"
VERSION = 1
_HEAD = struct.Struct("<4sHIH")                 # magic, version, sequence, entries
#: mass, direction, from rest, mode, strokes, turn-backs, c, slope, floor, last_v, prev_c, prev_v
_ENTRY = struct.Struct("<dBBBHHdddddd")
_CRC = struct.Struct("<I")


def encode_record(states: dict, sequence: int) -> bytes:
    if len(states) > MAX_ENTRIES:
        raise RecordError(f"{len(states)} entries, a record holds at most {MAX_ENTRIES}")
    body = [_HEAD.pack(MAGIC, VERSION, sequence & 0xFFFFFFFF, len(states))]
    for (m, d, fr), st in sorted(states.items()):
        body.append(_ENTRY.pack(float(m), int(d), int(fr), int(st.mode), int(st.strokes),
                                min(int(st.turned_back), 65535), st.correction, st.slope, st.floor, st.last_v,
                                st.prev_c, st.prev_v))
    data = b"".join(body)
    return data + _CRC.pack(zlib.crc32(data))


def record_length_ok(n: int) -> bool:
    """Whether ``n`` bytes can be a learned record (a header, 0..MAX_ENTRIES entries, a CRC)."""
    body = n - _HEAD.size - _CRC.size
    return body >= 0 and body % _ENTRY.size == 0 and body // _ENTRY.size <= MAX_ENTRIES


def decode_record(data: bytes, config: LearnConfig | None = None) -> tuple[int, dict]:
    """(sequence, states) of a record; RecordError names what is wrong.  Besides the layout and
    the CRC every value must be one the learner could have written (``config``'s slope bounds,
    corrections and floors within ±LIMIT, a floor never above its correction)."""
    if len(data) < _HEAD.size + _CRC.size:
        raise RecordError(f"record of {len(data)} bytes is truncated")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise RecordError("record CRC does not match (written when the power went?)")
    magic, version, seq, n = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise RecordError(f"not a learned record (magic {magic!r})")
    if version != VERSION:
        raise RecordError(f"learned record version {version}, this controller reads {VERSION}")
    if n > MAX_ENTRIES or len(data) != _HEAD.size + n * _ENTRY.size + _CRC.size:
        raise RecordError(f"record holds {n} entries in {len(data)} bytes")
    cfg = config or LearnConfig()
    states = {}
    for i in range(n):
        m, d, fr, mode, strokes, tb, c, slope, floor, last_v, prev_c, prev_v = \
            _ENTRY.unpack_from(data, _HEAD.size + i * _ENTRY.size)
        what = f"entry {i}"
        if not (math.isfinite(m) and 0 <= m <= 10_000):
            raise RecordError(f"{what}: payload mass {m!r} kg")
        if d not in (Direction.EXTEND, Direction.RETRACT) or mode not in MODES or fr not in (0, 1):
            raise RecordError(f"{what}: direction {d} / start {fr} / mode {mode}")
        if not (math.isfinite(c) and abs(c) <= LIMIT + 1e-12):
            raise RecordError(f"{what}: correction {c * 1e3 if math.isfinite(c) else c!r} mm is absurd "
                              f"(limit ±{LIMIT * 1e3:g} mm)")
        if not (math.isfinite(slope) and cfg.slope_min <= slope <= cfg.slope_max):
            raise RecordError(f"{what}: slope {slope!r} m²/s² per m is outside the learner's "
                              f"{cfg.slope_min:g}..{cfg.slope_max:g}")
        if not (floor == -math.inf or (math.isfinite(floor) and abs(floor) <= LIMIT + 1e-12 and floor <= c + 1e-12)):
            raise RecordError(f"{what}: floor {floor!r} m is absurd (beyond ±{LIMIT * 1e3:g} mm or above "
                              f"its correction)")
        for name, v in (("last velocity", last_v), ("previous velocity", prev_v)):
            if v == v and not (0 <= v <= 10.0):
                raise RecordError(f"{what}: {name} {v!r} m/s is absurd")
        if prev_c == prev_c and not abs(prev_c) <= LIMIT + 1e-12:
            raise RecordError(f"{what}: previous correction {prev_c!r} m is absurd")
        key = (round(m, 1), int(d), int(fr))
        if key in states:
            raise RecordError(f"{what}: a second entry for {key}")
        states[key] = DirectionState(c, mode, strokes, slope, floor, last_v, prev_c, prev_v, tb)
    return seq, states


#: the learned record's file name a profile: corrections learned over CANopen hold the RPDO's
#: lateness on the wire (docs/canopen.md), so that a DBC-profile controller with its exact edges
#: would brake earlier with them, nearer the cliff; each profile reads only its own
RECORD_NAMES = {"dbc": "learned", "canopen": "learned-canopen"}


class LearnedStore:
    """The learned record in the flash directory: two slots, the newer valid one counts; a write
    goes to the other slot (written, flushed, fsynced), so that a kill during it leaves the last
    record intact.  I/O errors are :class:`FlashError`."""

    SLOTS = ("a", "b")

    def __init__(self, directory: str, name: str = "learned"):
        self.dir = directory
        #: the record's file name (``NAME_a.rec``, ``NAME_b.rec``): one a profile (:data:`RECORD_NAMES`)
        self.name = name
        try:
            os.makedirs(directory, exist_ok=True)
        except OSError as e:
            raise FlashError(f"flash directory {directory} cannot be created: {e.strerror or e}") from None
        self.sequence = 0
        self.slot: str | None = None
        self.errors: dict[str, str] = {}
        self.write_errors = 0
        self.last_error = ""
        self._cond = threading.Condition()
        self._queued = None
        self._busy = False
        self._writer = None

    def path(self, slot: str) -> str:
        return os.path.join(self.dir, f"{self.name}_{slot}.rec")

    def load(self, config: LearnConfig | None = None) -> dict:
        """The newest valid record's states ({} if none); why a slot was refused is in ``errors``."""
        best = None
        self.errors = {}
        for slot in self.SLOTS:
            if not os.path.lexists(self.path(slot)):
                continue
            try:   # a regular file, never through a symbolic link, never more than a record holds
                data = read_input(self.path(slot), f"learned record slot {slot}",
                                  _HEAD.size + MAX_ENTRIES * _ENTRY.size + _CRC.size, follow=False)
            except ParameterError as e:
                self.errors[slot] = str(e)
                continue
            try:
                seq, states = decode_record(data, config)
            except RecordError as e:
                self.errors[slot] = str(e)
                continue
            if best is None or (seq - best[0]) & 0xFFFFFFFF < 0x80000000:
                best = (seq, slot, states)
        if best is None:
            self.sequence, self.slot = 0, None
            return {}
        self.sequence, self.slot, states = best
        return states

    def save(self, states: dict) -> None:
        slot = "b" if self.slot == "a" else "a"
        data = encode_record(states, self.sequence + 1)
        try:
            fd = open_nofollow(self.path(slot))      # never through a symbolic link
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as e:
            raise FlashError(f"learned record slot {slot} ({self.path(slot)}) cannot be written: "
                             f"{e.strerror or e}") from None
        self.sequence += 1
        self.slot = slot

    def save_later(self, states: dict) -> None:
        """Save a copy of ``states`` in a writer thread (a flash write, fsync included, takes
        milliseconds: never in the scan).  The newest copy wins; :meth:`flush` waits for it."""
        with self._cond:
            self._queued = copy.deepcopy(states)
            if self._writer is None or not self._writer.is_alive():
                self._writer = threading.Thread(target=self._write_loop, name="learned-record", daemon=True)
                self._writer.start()
            self._cond.notify()

    def _write_loop(self) -> None:
        while True:
            with self._cond:
                while self._queued is None:
                    if not self._cond.wait(timeout=1.0):
                        self._writer = None
                        return
                states, self._queued = self._queued, None
                self._busy = True
            try:
                self.save(states)
            except FlashError as e:
                self.write_errors += 1
                self.last_error = str(e)
                logging.getLogger(__name__).error("%s", e)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every queued save is written; False if that took longer than ``timeout``."""
        with self._cond:
            return self._cond.wait_for(lambda: self._queued is None and not self._busy, timeout)

    def erase(self) -> None:
        self.flush()
        for slot in self.SLOTS:
            try:
                os.remove(self.path(slot))
            except FileNotFoundError:
                pass
            except OSError as e:
                raise FlashError(f"learned record slot {slot} cannot be erased: {e.strerror or e}") from None
        self.sequence, self.slot = 0, None
