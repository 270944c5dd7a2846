"""The control program: the control map of the paper's Fig. 1, and stroke sequencing.

Pure logic on the process image: it never sees a clock or a bus.  Positions are in metres.
While a stroke is under way the phase is a function of the *current* position (docs/model.md): a
piston that rebounds below the braking start is in acceleration again.  Arrival (the stroke's
end switch seen) ends the stroke: from then on the positioning signal is held until the next
stroke begins (after the dwell in a cycle, or the next command).

``plant.simulate``'s sampled mode runs the same program scan by scan
(``plant._kernels.cycle_sampled``), so that a lockstep bench run equals the simulation bit for bit;
``tests/test_bench.py`` holds the two together.

A switching program (:class:`PhasePlan`, one per direction: a valve state per phase, the
coordinates where the phases but the last end, the state held after the arrival) runs the same
way: the phase is the region of the current position among the coordinates (a coordinate
belongs to the phase after it, as ``plant._track.region_of`` counts), and the arrival holds the
program's hold state.  A phase may have a speed rule (:class:`dbc.valves.SpeedRule`): at each of
its scans the rule's state while the kinematics frame's velocity is above the braking curve to
the stroke's stop, the phase's own state otherwise.  Without a plan the program is the paper's
4/2 control map above.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum

from dbc.errors import ParameterError
from dbc.face import modulus as _modulus
from dbc.valves import PORTS, SpeedRule, parse_phase, phase_text, port_mirror, port_name, port_state

from .compensation import Compensation, predict_crossing


#: the kinematics frame's alive counter wraps at this (the DBC's)
_SEQ_MOD = _modulus("PlantKinematics", "Seq")

__all__ = ["Direction", "Phase", "Coordinates", "InputImage", "OutputImage", "ControlProgram",
           "CONTROL_MAP", "phase_of", "PhasePlan", "parse_program", "program_plans"]


class Direction(IntEnum):
    NONE = 0
    EXTEND = 1
    RETRACT = 2


class Phase(IntEnum):
    IDLE = 0
    ACCELERATION = 1
    BRAKING = 2
    POSITIONING = 3


#: Fig. 1: valve signal Y per direction and phase.
CONTROL_MAP = {
    Direction.EXTEND: {Phase.ACCELERATION: 0, Phase.BRAKING: 1, Phase.POSITIONING: 0},
    Direction.RETRACT: {Phase.ACCELERATION: 1, Phase.BRAKING: 0, Phase.POSITIONING: 1},
}


@dataclass(frozen=True)
class Coordinates:
    """Braking start x1 and end x2 of each direction [m] (retract: x1 >= x2, met as x falls)."""

    extend_x1: float
    extend_x2: float
    retract_x1: float
    retract_x2: float

    def validate(self) -> "Coordinates":
        vals = (self.extend_x1, self.extend_x2, self.retract_x1, self.retract_x2)
        if any(v != v or v < 0 or v > 2.0 for v in vals):
            raise ValueError(f"coordinates must be finite and within 0..2 m, got {vals}")
        if self.extend_x1 > self.extend_x2:
            raise ValueError(f"extend braking start {self.extend_x1 * 1e3:.3f} mm is after its end "
                             f"{self.extend_x2 * 1e3:.3f} mm")
        if self.retract_x1 < self.retract_x2:
            raise ValueError(f"retract braking start {self.retract_x1 * 1e3:.3f} mm is below its end "
                             f"{self.retract_x2 * 1e3:.3f} mm")
        return self


def phase_of(direction: Direction, x: float, c: Coordinates) -> Phase:
    """The phase at position x [m]: a function of the current position only.

    A coordinate belongs to the region above it (x == x1 brakes on the way out; on the way
    back x == retract x2 still brakes), the same convention as the simulator's regions, so
    that a lockstep bench run and the sampled simulation decide identically.
    """
    if direction == Direction.EXTEND:
        if x < c.extend_x1:
            return Phase.ACCELERATION
        return Phase.BRAKING if x < c.extend_x2 else Phase.POSITIONING
    if direction == Direction.RETRACT:
        if x >= c.retract_x1:
            return Phase.ACCELERATION
        return Phase.BRAKING if x >= c.retract_x2 else Phase.POSITIONING
    return Phase.IDLE


#: a program has this many phases at most (as plant.program.Program)
MAX_PHASES = 8


@dataclass(frozen=True)
class ProgramSpec:
    """A switching program as it is written, for the extend stroke (the retract stroke is its
    mirror, chambers swapped, unless ``retract`` gives the retract's own): the independent-port
    state of each phase, the state held after the arrival, the braking phase (its start is the
    reported braking start)."""

    name: str
    states: tuple
    hold: int
    brake: int = 1
    #: a speed rule (dbc.valves.SpeedRule) or None per phase; (): none
    rules: tuple = ()
    #: the retract stroke's own program (a ProgramSpec without a name, written for the retract
    #: stroke in its order of travel: its states as the valves take them); None: the mirror
    retract: "ProgramSpec | None" = None

    def _phases(self) -> str:
        rules = self.rules or (None,) * len(self.states)
        phases = ",".join(("*" if i == self.brake else "") + phase_text(s, r)
                          for i, (s, r) in enumerate(zip(self.states, rules)))
        return f"{phases}/{port_name(self.hold)}"

    def text(self) -> str:
        """The ``--program`` text of this program (:func:`parse_program` reads it back)."""
        body = self._phases() + ("" if self.retract is None else "|" + self.retract._phases())
        return f"{self.name}={body}" if self.name else body

    @property
    def counts(self) -> tuple:
        """The coordinates a stroke takes: (extend, retract), one fewer than each one's phases."""
        return (len(self.states) - 1, len(self.states if self.retract is None else self.retract.states) - 1)

    @property
    def all_rules(self) -> tuple:
        """The speed rules of both directions' phases (None where a phase has none)."""
        return tuple(self.rules) + (() if self.retract is None else tuple(self.retract.rules))


def parse_program(text: str, option: str = "--program") -> ProgramSpec:
    """``[NAME=]P1,P2,...,Pk/HOLD``: the phases of the extend stroke in the order of travel, each
    an independent-port state (SE, CE, CC, CCX, ... or a code 0..31), the braking phase marked
    ``*`` (default the second), then ``/`` and the state held after the arrival, e.g.
    ``cutoff=SE,CE,*CC/CE``; a phase may carry a speed rule, ``CE>CS@0.03:1.5``
    (:func:`dbc.valves.parse_phase`).  The retract stroke runs its mirror, or, after a ``|``,
    its own phases written the same way for the retract stroke (in its order of travel, its
    states as the valves take them: ``SE,CE,*CE>CS@0.03:1.5/CE|ES,EC,*EC>CC@0.03:1.5/EC``).  A
    ParameterError naming ``option`` and what is wrong otherwise."""
    if not isinstance(text, str) or not text.strip():
        raise ParameterError(f"{option} must be [NAME=]P1,...,Pk/HOLD (e.g. cutoff=SE,CE,*CC/CE), got {text!r}")
    head, bar, tail = text.strip().partition("|")
    name, _, body = head.rpartition("=") if "=" in head else ("", "", head)
    if "=" in tail:
        raise ParameterError(f"{option} {text!r}: the name goes before the extend's phases (NAME=...|...), the "
                             "retract's own phases after the | have none")
    parts = [body] + ([tail] if bar else [])
    if "|" in tail:
        raise ParameterError(f"{option} {text!r}: the extend's phases, and after one | the retract's own; "
                             f"got {text.count('|') + 1} parts")
    ext = _parse_phases(parts[0], text, option, "")
    # (the retract's own phases may be more or fewer than the extend's: each direction takes its
    # own coordinates, one fewer than its phases)
    ret = None if len(parts) == 1 else _parse_phases(parts[1], text, option, "retract ")
    return replace(ext, name=name.strip(), retract=ret)


def _parse_phases(body: str, text: str, option: str, which: str) -> ProgramSpec:
    """One direction's ``P1,...,Pk/HOLD`` of a program's text (``which``: how messages name it)."""
    phases, slash, hold = body.rpartition("/")
    if not slash or not phases.strip() or not hold.strip():
        raise ParameterError(f"{option} {text!r}: give the {which}phases, then / and the state held after the "
                             "arrival (e.g. cutoff=SE,CE,*CC/CE)")
    items = [t.strip() for t in phases.split(",")]
    if not 1 <= len(items) <= MAX_PHASES:
        raise ParameterError(f"{option} {text!r}: a program has 1..{MAX_PHASES} {which}phases, got {len(items)}")
    marked = [i for i, t in enumerate(items) if t.startswith("*")]
    if len(marked) > 1:
        raise ParameterError(f"{option} {text!r}: one {which}braking phase (*), got {len(marked)}")
    brake = marked[0] if marked else (1 if len(items) > 1 else 0)

    def phase(t, what):
        t = t.lstrip("*").strip()
        return parse_phase(t, f"{option} {which}{what}")
    phases = [phase(t, f"phase {i + 1}") for i, t in enumerate(items)]
    hold_state, hold_rule = phase(hold, "hold")
    if hold_rule is not None:
        raise ParameterError(f"{option} {text!r}: the {which}hold after the arrival has no speed rule")
    rules = tuple(r for _, r in phases)
    return ProgramSpec("", tuple(c for c, _ in phases), hold_state, brake,
                       rules if any(r is not None for r in rules) else ())


@dataclass(frozen=True)
class PhasePlan:
    """One direction's switching program as the controller runs it: the valve state of each
    phase in the order of travel (independent-port codes), the coordinates where the phases but
    the last end [m] (in the order met: ascending extending, descending retracting), the state
    held after the arrival, the braking phase."""

    direction: Direction
    states: tuple
    coords: tuple
    hold: int
    brake: int = 1
    name: str = ""
    #: the extend stroke a command begins (from rest: EXTEND, or the first stroke of RUN_CYCLES)
    #: switches at these coordinates [m] instead of ``coords`` (the strokes begun after a dwell);
    #: None: at ``coords``.  The extend's plan only.
    first_coords: tuple | None = None
    #: a speed rule (SpeedRule) or None per phase; (): none
    rules: tuple = ()
    #: the position of the stroke's stop [m], where a speed rule's braking curve ends (needed
    #: with rules)
    stop: float | None = None

    def validate(self) -> "PhasePlan":
        what = f"program {self.name!r}" if self.name else "the program"
        opt = "--extend" if self.direction == Direction.EXTEND else "--retract"
        self._check_coords(self.coords, opt, what)
        if self.first_coords is not None:
            if self.direction != Direction.EXTEND:
                raise ParameterError(f"{what}: first-stroke coordinates are the extend's (the stroke a command "
                                     "begins from rest), not the retract's")
            self._check_coords(self.first_coords, "--first-extend", what)
        if not 0 <= self.brake < len(self.states):
            raise ParameterError(f"{what}: the braking phase {self.brake} is not one of its {len(self.states)}")
        if self.rules:
            if len(self.rules) != len(self.states) or not all(r is None or isinstance(r, SpeedRule)
                                                              for r in self.rules):
                raise ParameterError(f"{what}: one speed rule (or None) for each of its {len(self.states)} phases")
            if self.stop is None or isinstance(self.stop, bool) or not isinstance(self.stop, (int, float)) \
                    or not (self.stop == self.stop and 0.0 <= self.stop <= 2.0):
                raise ParameterError(f"{what}: a speed rule brakes on a curve that ends at the stroke's stop: give "
                                     f"the stop's position (--stroke and --x01), got {self.stop!r}")
        return self

    def _check_coords(self, coords, opt: str, what: str) -> None:
        if not isinstance(coords, tuple):
            raise ParameterError(f"{opt} coordinates must be a tuple of positions [m], got {coords!r}")
        if len(coords) != len(self.states) - 1:
            raise ParameterError(f"{what} has {len(self.states)} phases: it takes {len(self.states) - 1} "
                                 f"coordinate(s) a stroke, {opt} gives {len(coords)}")
        for v in coords:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v == v and 0.0 <= v <= 2.0):
                raise ParameterError(f"{opt} coordinates must be finite and within 0..2000 mm, got {v!r} m")
        ds = 1.0 if self.direction == Direction.EXTEND else -1.0
        for a, b in zip(coords, coords[1:]):
            if ds * (b - a) < 0:
                raise ParameterError(f"{opt} coordinates {', '.join(f'{c * 1e3:g}' for c in coords)} mm are not "
                                     f"in the order of travel ({'ascending' if ds > 0 else 'descending'})")

    def first_stroke(self) -> "PhasePlan":
        """The plan of the stroke a command begins: its own coordinates where it has them."""
        if self.first_coords is None:
            return self
        return PhasePlan(self.direction, self.states, self.first_coords, self.hold, self.brake, self.name,
                         rules=self.rules, stop=self.stop)

    def phase_at(self, x: float) -> int:
        """The phase at position x [m]: how many coordinates the piston has reached (a coordinate
        belongs to the phase after it; retracting, x == a coordinate has not passed it), the
        regions of plant._track.region_of."""
        if self.direction == Direction.EXTEND:
            return sum(1 for c in self.coords if c <= x)
        return sum(1 for c in self.coords if x < c)

    def state_at(self, i: int, image: "InputImage", accel: float = 0.0) -> int:
        """Phase i's state at a scan: its speed rule's state while the piston is faster along its
        travel than the rule's braking curve to the stop (with the rule's lead, at the
        acceleration estimate ``accel`` [m/s^2]; ``plant._sampled._rule_signal``, the same
        decision), else its own."""
        r = self.rules[i] if self.rules else None
        if r is None:
            return self.states[i]
        ds = 1.0 if self.direction == Direction.EXTEND else -1.0
        return r.state if r.fires(ds, image.position, image.velocity, accel, self.stop) else self.states[i]

    def describe(self) -> str:
        rules = self.rules or (None,) * len(self.states)
        return " -> ".join(phase_text(s, r) for s, r in zip(self.states, rules)) + f", hold {port_name(self.hold)}"


def program_plans(spec: ProgramSpec, extend: tuple, retract: tuple, first: tuple | None = None,
                  stops: tuple | None = None) -> dict:
    """{Direction: PhasePlan} of a program written for the extend stroke and its mirror (or the
    retract's own, ``spec.retract``), with each
    direction's coordinates [m] (``first``: the extend stroke's a command begins, from rest;
    None: ``extend``'s), checked (ParameterError naming the option).  ``stops``: the positions
    of the retracted and the extended stop [m], where the speed rules' curves end (needed with
    rules)."""
    lo, hi = (None, None) if stops is None else stops
    if stops is not None and not (isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and lo < hi):
        raise ParameterError(f"stops must be (the retracted stop, the extended stop) [m], the first below the "
                             f"second, got {stops!r}")
    ext = PhasePlan(Direction.EXTEND, tuple(spec.states), tuple(extend), spec.hold, spec.brake, spec.name,
                    None if first is None else tuple(first), tuple(spec.rules), hi)
    if spec.retract is None:     # the mirror: chambers swapped
        ret = PhasePlan(Direction.RETRACT, tuple(port_mirror(s) for s in spec.states), tuple(retract),
                        port_mirror(spec.hold), spec.brake, spec.name, None,
                        tuple(None if r is None else r.mirror() for r in spec.rules), lo)
    else:
        r = spec.retract
        ret = PhasePlan(Direction.RETRACT, tuple(r.states), tuple(retract), r.hold, r.brake, spec.name, None,
                        tuple(r.rules), lo)
    return {Direction.EXTEND: ext.validate(), Direction.RETRACT: ret.validate()}


@dataclass
class InputImage:
    """Snapshot of the inputs at the start of a scan."""

    position: float = 0.0          #: [m]
    velocity: float = 0.0          #: [m/s]
    end_retracted: bool = False
    end_extended: bool = False
    kinematics_age: float = float("inf")  #: since the newest kinematics frame arrived [s]
    seq: int = -1
    valid: bool = False            #: a kinematics frame has ever arrived


@dataclass
class OutputImage:
    valve: int = 0                 #: the valve position wanted: 0 extend (chamber 1 to supply), 1 retract
    direction: Direction = Direction.NONE
    phase: Phase = Phase.IDLE
    #: every solenoid off: the valve's own rest state (a 4/2 its spring position = extend, a
    #: 5/2 holds, a 5/3 centres), whatever ``valve`` says
    deenergised: bool = False
    #: when ``valve`` takes effect after the scan [s] (a timestamped edge; 0: at once); until
    #: then the previous output holds
    edge: float = 0.0
    #: ``valve`` is an independent-port state code (dbc.valves.port_state), not a position
    ports: bool = False
    #: the switching program's phase (0.. in the order of travel; -1: none, or the 4/2 map)
    step: int = -1


#: rescue thresholds: a velocity against the stroke beyond this is a turn-back [m/s]; slower
#: than STALL_VELOCITY for STALL_TIME while braking is a stall
RESCUE_VELOCITY = 5e-3
STALL_VELOCITY = 1e-3
STALL_TIME = 0.05


@dataclass
class ControlProgram:
    """Holds the coordinates and the sequence (direction, cycles left, dwell)."""

    coordinates: Coordinates | None
    dwell_scans: int = 0
    direction: Direction = Direction.NONE
    cycles_left: int = 0            #: whole extend+retract cycles still to run (0: single stroke)
    strokes_done: int = 0
    _dwell_left: int = field(default=0, repr=False)
    _arrived: bool = field(default=False, repr=False)
    #: the valve output held while no stroke runs; 1 at power-up: the cylinder rests retracted,
    #: held by the energised valve (docs/model.md's initial state p1 = pa, p2 = pm)
    hold_valve: int = 1
    #: dead-time compensation (None: switch at the scan that sees the coordinate crossed)
    compensation: Compensation | None = None
    period: float = 1e-3            #: the scan period [s], for the acceleration estimate and the edges
    #: the time between two kinematics frames [s]; None: one per scan (lockstep; the simulator)
    seq_interval: float | None = None
    #: learning from stroke to stroke (firmware_sim.learning.Learner), or None
    learner: object = None
    #: a stroke that turns back before it arrives (it braked too early) or stalls while braking
    #: is driven on to its cap (positioning) instead of being accelerated again from below the
    #: braking start into a hard impact; on with compensation or learning
    rescue: bool = False
    _rescued: bool = field(default=False, repr=False)
    _step_out: int = field(default=0, repr=False)   #: the program phase of the output (compensating)
    _moving: bool = field(default=False, repr=False)
    _still: int = field(default=0, repr=False)
    _v_prev: float = field(default=math.nan, repr=False)
    _seq_prev: int = field(default=-1, repr=False)
    _accel: float = field(default=0.0, repr=False)
    #: a switching program ({Direction: PhasePlan}) in place of the 4/2 control map (its valve
    #: outputs are independent-port states); None: the paper's 4/2
    plans: dict | None = None

    def __post_init__(self):
        #: the plan of the extend stroke a command begins (its own coordinates), if it has them
        self._first_plan = None
        #: the stroke under way was begun by a command (from rest), not after a cycle's dwell
        self._commanded = False
        #: the end the piston last arrived at (at power-up it rests retracted): where it rests
        #: when a table of another kind is applied between strokes (use_plans)
        self._last_end = Direction.RETRACT
        #: the 4/2 map's rescue as made (use_plans turns it off for a program, on again after)
        self._rescue_4_2 = self.rescue
        if self.plans is not None:
            self._first_plan = self.plans[Direction.EXTEND].first_stroke()
            if self.learner is not None or self.rescue:
                raise ParameterError("learning and the rescue run the 4/2 program only (its two crossings)")
            if self.compensation is not None and self.compensation.valve_type != PORTS:
                raise ParameterError(f"a switching program runs on the independent ports: its compensation takes "
                                     f"valve type {PORTS}, got {self.compensation.valve_type}")
            # at power-up the cylinder rests retracted, held as the retract stroke's program holds it
            self.hold_valve = self.plans[Direction.RETRACT].hold
        elif self.coordinates is None:
            raise ParameterError("the 4/2 control map needs its coordinates")

    def use_plans(self, plans: dict | None) -> None:
        """Run ``plans`` ({Direction: PhasePlan}, a flashed table of programs) from the next
        stroke on, or (None) the 4/2 map with :attr:`coordinates`; asked between strokes.  Where
        the kind changes, the output held at rest becomes the new program's hold at the end the
        piston rests at (extended after an extend, else retracted)."""
        if plans is not None:
            if self.learner is not None:
                raise ParameterError("learning and the rescue run the 4/2 program only (its two crossings)")
            if self.compensation is not None and self.compensation.valve_type != PORTS:
                raise ParameterError(f"a switching program runs on the independent ports: its compensation takes "
                                     f"valve type {PORTS}, got {self.compensation.valve_type}")
        elif self.coordinates is None:
            raise ParameterError("the 4/2 control map needs its coordinates")
        end = self._last_end
        if (plans is None) != (self.plans is None):
            self.hold_valve = CONTROL_MAP[end][Phase.POSITIONING] if plans is None else plans[end].hold
        self.plans = plans
        self._first_plan = None if plans is None else plans[Direction.EXTEND].first_stroke()
        # the rescue is the 4/2's: off while a program runs, as it was made again with the 4/2
        self.rescue = False if plans is not None else self._rescue_4_2

    def idle_output(self) -> OutputImage:
        """What the outputs hold while no stroke runs (STOP, or no direction)."""
        return OutputImage(self.hold_valve, Direction.NONE, Phase.IDLE, ports=self.plans is not None)

    def command(self, direction: Direction, cycles: int = 0) -> None:
        """Start one stroke in ``direction`` (cycles = 0) or ``cycles`` extend/retract cycles."""
        self._close_stroke()
        self.direction = Direction(direction)
        self.cycles_left = max(0, int(cycles))
        self._dwell_left = 0
        self._arrived = False
        self._begin_stroke(from_rest=True)

    def stop(self) -> None:
        self._close_stroke()
        self.direction = Direction.NONE
        self.cycles_left = 0
        self._dwell_left = 0

    @property
    def busy(self) -> bool:
        """A stroke is under way (the piston may be moving)."""
        return self.direction != Direction.NONE and not self._arrived

    # -- learning hooks ----------------------------------------------------------------------
    def _begin_stroke(self, from_rest: bool = False) -> None:
        """A stroke begins: by a command (from rest) or when a cycle's dwell is over."""
        self._rescued = self._moving = False
        self._still = 0
        self._step_out = 0
        self._commanded = from_rest
        if self.learner is not None and self.direction != Direction.NONE:
            self.learner.begin(self.direction, from_rest)

    def _close_stroke(self) -> None:
        if self.learner is not None:
            self.learner.close()

    def coordinates_of(self, d: Direction) -> tuple[float, float]:
        """(x1, x2) of direction d now: the table's, or what the learner made of them."""
        c = self.coordinates
        x1, x2 = (c.extend_x1, c.extend_x2) if d == Direction.EXTEND else (c.retract_x1, c.retract_x2)
        if self.learner is not None:
            return self.learner.coordinates(d, x1, x2)
        return x1, x2

    def _estimate(self, image: InputImage) -> float:
        """The acceleration from the velocity of the last two kinematics frames [m/s²], over the
        time between them (their alive counters apart, times the frame interval)."""
        if image.valid and image.seq != self._seq_prev:
            if self._v_prev == self._v_prev:
                if self.seq_interval is None:
                    self._accel = (image.velocity - self._v_prev) / self.period
                else:
                    n = (image.seq - self._seq_prev) % _SEQ_MOD or 1
                    self._accel = (image.velocity - self._v_prev) / (n * self.seq_interval)
            self._v_prev = image.velocity
            self._seq_prev = image.seq
        return self._accel

    def _compensated(self, d: Direction, image: InputImage, x1: float, x2: float) -> tuple[Phase, float]:
        """The phase at the end of the coming scan's effect window and the instant of its edge:
        each coordinate's crossing predicted and the edge placed its lead time earlier."""
        comp = self.compensation
        a = self._accel
        ds = 1.0 if d == Direction.EXTEND else -1.0
        y_acc = CONTROL_MAP[d][Phase.ACCELERATION]
        y_brk = CONTROL_MAP[d][Phase.BRAKING]
        lead_b = comp.lead(float(y_acc), float(y_brk))
        lead_p = comp.lead(float(y_brk), float(y_acc))
        t1 = predict_crossing(image.position, image.velocity, a, x1, ds, lead_b + self.period)
        t2 = predict_crossing(image.position, image.velocity, a, x2, ds, lead_p + self.period)
        e1 = t1 - lead_b
        e2 = t2 - lead_p
        if 0.0 < e1 < self.period and e2 < self.period and self.hold_valve == y_acc:
            return Phase.BRAKING, e1     # both edges in this scan: braking first, ended next scan
        if e2 < self.period:
            return Phase.POSITIONING, max(0.0, e2)
        if e1 < self.period:
            return Phase.BRAKING, max(0.0, e1)
        return Phase.ACCELERATION, 0.0

    def _watch(self, d: Direction, image: InputImage) -> None:
        """Rescue: a turn-back (against the stroke by more than RESCUE_VELOCITY after it was
        moving) or a stall in braking (still for STALL_TIME) drives the piston on to its cap."""
        w = (1.0 if d == Direction.EXTEND else -1.0) * image.velocity
        if w > 10 * RESCUE_VELOCITY:
            self._moving = True
        if not self._moving:
            return
        if w < -RESCUE_VELOCITY:
            self._rescue(d, "turn-back")
        elif abs(w) < STALL_VELOCITY and self.hold_valve == CONTROL_MAP[d][Phase.BRAKING]:
            self._still += 1
            if self._still * self.period >= STALL_TIME:
                self._rescue(d, "stall")
        else:
            self._still = 0

    def _rescue(self, d: Direction, why: str) -> None:
        self._rescued = True
        if self.learner is not None:
            self.learner.rescued(d, why)

    def run(self, image: InputImage) -> OutputImage:
        d = self.direction
        self._estimate(image)
        if d == Direction.NONE:
            return self.idle_output()
        at_end = image.end_extended if d == Direction.EXTEND else image.end_retracted
        if self.learner is not None:
            self.learner.sample(d, image, at_end)
        if at_end and not self._arrived:
            self._arrived = True
            self._last_end = d
            self.strokes_done += 1
            if self.cycles_left > 0:
                if d == Direction.RETRACT:
                    self.cycles_left -= 1
                if self.cycles_left > 0:
                    self._dwell_left = max(1, self.dwell_scans)
        if self._dwell_left > 0:
            self._dwell_left -= 1
            if self._dwell_left == 0:
                self._close_stroke()
                d = self.direction = Direction.RETRACT if d == Direction.EXTEND else Direction.EXTEND
                self._arrived = False
                self._begin_stroke(from_rest=False)
        # arrival ends the stroke (docs/model.md): the positioning signal is held until the next
        # stroke begins, whatever the position; a piston pushed back off the cap is pressed
        # back against it instead of being braked, driven back and accelerated again
        if self.plans is not None:
            plan = self._first_plan if self._commanded and d == Direction.EXTEND else self.plans[d]
            return self._run_plan(plan, d, image)
        edge = 0.0
        if self.rescue and not self._arrived and not self._rescued:
            self._watch(d, image)
        if self._arrived or self._rescued:
            phase = Phase.POSITIONING
        else:
            x1, x2 = self.coordinates_of(d)
            if self.compensation is None:
                phase = phase_of(d, image.position, _as_coordinates(d, x1, x2, self.coordinates))
            else:
                phase, edge = self._compensated(d, image, x1, x2)
        y = CONTROL_MAP[d][phase]
        if y == self.hold_valve:
            edge = 0.0
        self.hold_valve = y
        return OutputImage(y, d, phase, edge=edge)


    def _run_plan(self, plan: PhasePlan, d: Direction, image: InputImage) -> OutputImage:
        """A switching program's scan: the phase of the position, or the hold after the arrival
        (plant._sampled.cycle_sampled's regions, decision for decision)."""
        edge = 0.0
        if self._arrived:
            y, phase, i = plan.hold, Phase.POSITIONING, len(plan.states)
        else:
            if self.compensation is None:
                i = plan.phase_at(image.position)
            else:
                i, edge = self._compensated_plan(plan, image)
                self._step_out = i
            y, phase = plan.state_at(i, image, self._accel), Phase.ACCELERATION if i < plan.brake else Phase.BRAKING
        if y == self.hold_valve:
            edge = 0.0
        self.hold_valve = y
        return OutputImage(y, d, phase, ports=True, step=i, edge=edge)

    def _compensated_plan(self, plan: PhasePlan, image: InputImage) -> tuple[int, float]:
        """The phase a compensating controller decides for the coming scan of a switching program
        and its edge: each coordinate's crossing predicted and its edge placed the transition's
        lead earlier; of the transitions due within the scan (a prefix of the coordinates), the
        first still ahead of the output whose edge is not late yet is sent, else the last at its
        edge (at once if late).  ``plant._sampled._compensated_ports``, decision for decision."""
        comp = self.compensation
        ds = 1.0 if plan.direction == Direction.EXTEND else -1.0
        last, e_last = -1, 0.0
        for j, c in enumerate(plan.coords):
            lead = comp.lead(plan.states[j], plan.states[j + 1])
            e = predict_crossing(image.position, image.velocity, self._accel, c, ds, lead + self.period) - lead
            if not e < self.period:
                break
            if last >= 0 and e_last > 0.0 and self._step_out <= last:
                return last + 1, e_last
            last, e_last = j, e
        if last < 0:
            return 0, 0.0
        return last + 1, max(0.0, e_last)


def _as_coordinates(d: Direction, x1: float, x2: float, c: Coordinates) -> Coordinates:
    if d == Direction.EXTEND:
        return c if (x1, x2) == (c.extend_x1, c.extend_x2) else Coordinates(x1, x2, c.retract_x1, c.retract_x2)
    return c if (x1, x2) == (c.retract_x1, c.retract_x2) else Coordinates(c.extend_x1, c.extend_x2, x1, x2)
