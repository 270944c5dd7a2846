"""The air optimiser: switching programs that take the least supply air per cycle.

A drive is a pair of switching programs (:mod:`plant.program`), one a direction, with their
coordinates.  For a program template on the independent ports (``valve`` 4) the optimiser
chooses the coordinates that minimise the supply air per cycle subject to:

* every stroke arrives, and every impact on either stop stays at or below ``max_impact``;
* no stroke turns back more than ``max_turn_back`` (default 1 mm) before it arrives (one that
  stalls short of its stop and is pushed back arrives softly, late, and is no soft braking);
* the end position is held through the dwell: at its end the piston is on its stop (within
  :data:`HELD_TRAVEL`) and the air presses it there with at least ``hold_margin`` (default 20 %
  of the load, at least 100 N); a bounce off the stop after the arrival comes back as an impact,
  which the impact limit bounds;
* the cycle (both strokes and both dwells) takes at most ``max_cycle_time`` (default
  :data:`CYCLE_TIME_FACTOR` times the cushioned drive's on the same cylinder and dwell);
* robust to the controller's scan: as the tables are (tools.table), each stroke is run with its
  switchings on time and late by the fractions of :data:`LATENESS` of one scan plus the latency
  (each coordinate moved along the travel by the stroke's top speed times that), from rest and
  from the state the cycle leaves; the constraints hold in all of them, the air and the cycle
  time are the worst of them.  Four points of the window: a sample, not a bound over it.
  With ``compensate`` the controller places a timestamped edge at every coordinate's predicted
  crossing (``firmware --compensate``): the strokes are then run switching up to
  :data:`COMPENSATION_RESIDUAL` early and late instead, and the final figures are the
  compensating controller's.

How: a grid over each template's coordinates (:data:`SEARCH`: finer near the stop, where the
knife edge is), sieved on time, what passes run late too; finer grids around the best robust
points (or, while there are none, around the points that miss least); then each cutoff moved
earlier on 1-mm and 62.5-um lattices while the strokes stay robust (:func:`_descend`: the feasible
set is not convex).  The cycle's first stroke, the extend from rest, has coordinates of its own
(the controller's ``--first-extend``: from rest chamber 2 starts at the supply pressure and
ambient temperature, in the cycle from what the retract and the dwell leave, and the cutoff's
knife edge moves by about a millimetre between the two): it is solved from rest alone, the
in-cycle extends from the states the cycle leaves them, the retracts from every state the
extends leave, the two directions in rounds until the rows chosen repeat (a fixed point of the
start states, :data:`STATE_ROUNDS` rounds at most); the Pareto-best candidates of the three
are combined and every combination run over the whole cycle at every lateness.  The chosen drive is finally run under the sampled controller itself (the scan,
the latency), as a lockstep bench runs it: those are the figures reported.  A heuristic search:
it finds what its grids and lattices reach (tests/test_air.py holds it to a 1-mm lattice over the
40 mm before its optimum).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from dbc.errors import ParameterError
from plant import CylinderParams, SampledController, Solver, StrokeOptions, initial_state
from plant.layout import P1, P2, X
from dbc.valves import port_name, port_state
from plant.program import Program, mirror_state, simulate_program, simulate_program_cycle, template
# a piston further than HELD_TRAVEL from its stop at the end of the dwell is not held [m] (the
# bench's report judges the plant's frames by the same figure)
from tools.report import HELD_TRAVEL

__all__ = ["AirSpec", "Drive", "Candidate", "AirResult", "optimize_air", "evaluate", "drive_figures",
           "sampled_binds", "window_binds", "HELD_TRAVEL", "CYCLE_TIME_FACTOR", "SAMPLED_TRIES",
           "WINDOW_ROUNDS", "TURN_BACK_MARGIN", "IMPACT_MARGIN"]

#: the default cycle-time bound over the cushioned drive's cycle
CYCLE_TIME_FACTOR = 1.15
#: the default of AirSpec.max_turn_back [m]
MAX_TURN_BACK = 1e-3
#: the defaults of AirSpec.turn_back_margin and impact_margin: the search holds its drives to
#: these fractions of the turn-back and impact bounds (1: the bounds themselves).  A margin
#: would keep the least-air drive off the bounds' edges, where the whole late window finds what
#: the search's four latenesses did not (the 61.4 % paper-real drive turned back 0.97 mm over
#: 47 latenesses and 1.008 mm at one lateness of 65), but on paper-real there is no drive with
#: one (docs/air.md, 2026-12-25): held to 0.9 of 0.05 m/s, or to 0.9 of 1 mm, the search found
#: none (every cutoff-curve-trap stroke that arrives softly turns back 0.9 to 1 mm first)
TURN_BACK_MARGIN = 1.0
IMPACT_MARGIN = 1.0
#: the default of AirSpec.max_drift [Pa]: the drift still to come, 0.01 bar (tools.air._settle)
MAX_DRIFT = 1e3
#: how far from its coordinate the compensating controller switches at most [m]: the kinematics
#: frame's 10-um position step, the whole-microsecond edge and the acceleration estimate's error
#: (tests/test_program_compensation.py holds every switching of three templates within 20 um at
#: 1 ms scans, at the latencies and offsets it samples: a measurement, not a bound)
COMPENSATION_RESIDUAL = 25e-6


@dataclass(frozen=True)
class AirSpec:
    """What the optimiser holds a drive to (SI units)."""

    cycles: int = 8
    dwell: float = 0.3
    scan_period: float = 1e-3
    latency: float = 0.2e-3
    max_impact: float = 0.05
    max_cycle_time: float | None = None        #: None: CYCLE_TIME_FACTOR x the cushioned cycle
    hold_margin: float | None = None           #: [N]; None: 20 % of the load, at least 100 N
    step: float = 1e-4
    t_max: float = 4.0
    resolution: float = 2e-5                   #: of the bisected coordinate [m]
    grid: int = 10                             #: the search grid's density (10: SEARCH's points; 5 half)
    keep: int = 8                              #: candidates a direction keeps for the pairs
    held_travel: float = HELD_TRAVEL           #: held: at the dwell's end at most this off the stop [m]
    #: a stroke may turn back at most this far before it arrives [m] (one that stalls short of its
    #: stop and is pushed back along its travel arrives late and is no soft arrival)
    max_turn_back: float = MAX_TURN_BACK
    #: the controller compensates (timestamped edges at every coordinate's predicted crossing, as
    #: ``firmware --compensate`` does): each stroke is then held robust to the compensation's
    #: residual, ``residual`` early and late, instead of one scan plus the latency late
    compensate: bool = False
    residual: float = COMPENSATION_RESIDUAL    #: [m]
    #: the drive is periodic: after its last cycle its chambers' pressures are within this of
    #: the periodic state [Pa], as :func:`_settle` estimates it from the last cycles' changes.
    #: A drive whose trapped air still drifts from cycle to cycle is not yet what it runs as (a
    #: drive that met every constraint over three cycles from rest turned its retracts back
    #: 29 mm from the fifth on).  Not checked over one cycle.
    max_drift: float = MAX_DRIFT
    #: over two cycles or more, a drive whose chambers still drift after ``cycles`` is run on,
    #: cycle by cycle, until they are within ``max_drift`` of its periodic state, at most this
    #: many cycles from rest in all; every cycle it runs is held to the constraints, and one not
    #: periodic by then binds as "periodic".  ``cycles``: the drift only estimated, as before.
    #: Measured (docs/air.md): the 43.2 % drive met every constraint over 8 cycles from rest and
    #: reached its periodic state in the 21st, where its retracts turn back 36 mm
    max_cycles: int = 40
    #: the impact the search holds its drives to at its switching errors [m/s] (None:
    #: ``max_impact`` x ``impact_margin``); the answer is held to ``max_impact`` under the sampled controller and,
    #: with a speed rule, over the whole late window (:func:`window_check`).  The optimiser
    #: lowers it itself where the window finds more than the search saw (:data:`WINDOW_ROUNDS`)
    search_impact: float | None = None
    #: the same for the turn back [m] (None: ``max_turn_back`` x ``turn_back_margin``); lowered where the window finds a
    #: turn back over ``max_turn_back``
    search_turn_back: float | None = None
    #: where ``search_impact`` / ``search_turn_back`` is None, the search holds its drives to this
    #: fraction of ``max_impact`` / ``max_turn_back`` (:data:`IMPACT_MARGIN`,
    #: :data:`TURN_BACK_MARGIN`; 1: to the bound itself)
    impact_margin: float = IMPACT_MARGIN
    turn_back_margin: float = TURN_BACK_MARGIN

    def validate(self) -> "AirSpec":
        checks = (("cycles", 1, 20), ("dwell", 0.0, 60.0), ("scan_period", 1e-5, 0.1), ("latency", 0.0, 0.1),
                  ("max_impact", 1e-3, 2.0), ("step", 1e-6, 1e-3), ("t_max", 0.1, 60.0),
                  ("resolution", 1e-7, 1e-3), ("grid", 2, 64), ("held_travel", 0.0, 0.05),
                  ("max_turn_back", 0.0, 1.0), ("max_drift", 0.0, 1e6),
                  ("keep", 1, 64), ("residual", 0.0, 1e-3), ("max_cycles", 1, 200), ("impact_margin", 0.5, 1.0),
                  ("turn_back_margin", 0.5, 1.0))
        for name, lo, hi in checks:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ParameterError(f"{name} must be within {lo:g}..{hi:g}, got {v!r}")
        for name in ("cycles", "grid", "keep", "max_cycles"):
            if not isinstance(getattr(self, name), int):
                raise ParameterError(f"{name} must be a whole number, got {getattr(self, name)!r}")
        for name, lo, bound, unit in (("search_impact", 1e-4, "max_impact", "m/s"),
                                      ("search_turn_back", 0.0, "max_turn_back", "m")):
            v, hi = getattr(self, name), getattr(self, bound)
            if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                      and lo <= v <= hi):
                raise ParameterError(f"{name} must be within {lo:g}..{bound} ({hi:g}) {unit}, got {v!r}")
        if self.max_cycles < self.cycles:
            raise ParameterError(f"max_cycles must be at least cycles ({self.cycles}), got {self.max_cycles!r}")
        if self.max_cycle_time is not None and not (isinstance(self.max_cycle_time, (int, float))
                                                    and math.isfinite(self.max_cycle_time)
                                                    and 0 < self.max_cycle_time <= 600):
            raise ParameterError(f"max_cycle_time must be within 0..600 s, got {self.max_cycle_time!r}")
        if not isinstance(self.compensate, bool):
            raise ParameterError(f"compensate must be true or false, got {self.compensate!r}")
        if self.hold_margin is not None and not (isinstance(self.hold_margin, (int, float))
                                                 and math.isfinite(self.hold_margin) and 0 <= self.hold_margin <= 1e6):
            raise ParameterError(f"hold_margin must be within 0..1e6 N, got {self.hold_margin!r}")
        return self

    @property
    def held_impact(self) -> float:
        """The impact the search holds a drive to [m/s]: ``search_impact``, or ``max_impact`` x
        ``impact_margin``."""
        return self.max_impact * self.impact_margin if self.search_impact is None else self.search_impact

    @property
    def held_turn_back(self) -> float:
        """The turn back the search holds a drive to [m]: ``search_turn_back``, or ``max_turn_back``
        x ``turn_back_margin``."""
        return self.max_turn_back * self.turn_back_margin if self.search_turn_back is None else self.search_turn_back

    @property
    def window(self) -> float:
        """How late a switching may come: one scan plus the latency [s]."""
        return self.scan_period + self.latency

    def shifts(self, vmax: np.ndarray) -> list:
        """The switching errors a robust stroke is run at besides on time, along the travel [m]
        (vmax: each stroke's top speed on time): late by the fractions of :data:`LATENESS` of the
        window at that speed; compensating, ``residual`` early and late and a third of it each way."""
        if self.compensate:
            return [np.full(np.shape(vmax), (2.0 * f - 1.0) * self.residual) for f in LATENESS]
        return [np.nan_to_num(vmax) * self.window * f for f in LATENESS[1:]]

    def margin_for(self, params: CylinderParams) -> float:
        from tools.table.spec import default_hold_margin
        return self.hold_margin if self.hold_margin is not None else default_hold_margin(params.P)

    @property
    def solver(self) -> Solver:
        return Solver(h=self.step, t_max=self.t_max)

    def controller(self) -> SampledController:
        return SampledController(self.scan_period, self.latency, 1e-5, compensate=self.compensate)


@dataclass
class Drive:
    """A drive to run: the cylinder (its valve) and a program with coordinates a direction; the
    cycle's first stroke (the extend from rest) at coordinates of its own, ``first`` (None: the
    extend's)."""

    name: str
    params: CylinderParams
    extend: tuple        #: (Program, coordinates [m]) of the extends after a dwell (in the cycle)
    retract: tuple
    first: object = None  #: the first extend's (from rest) coordinates [m]; None: ``extend``'s

    @property
    def first_coordinates(self) -> np.ndarray:
        return np.ravel(self.extend[1] if self.first is None else self.first)

    def bench_command(self, spec: "AirSpec", cycles: int | None = None) -> str:
        """The ``pneumohil bench`` command that runs this drive as the optimiser's sampled run
        does (lockstep, the scan and the latency, the cycles (``cycles``, default
        ``spec.cycles``: the sampled run's figures' own ``"cycles"`` where it ran on to the
        periodic state) and the dwell, the impact limit; the cylinder's parameters off the
        default; the program written out, its speed rules' curves with it, and the retract's own
        phases where it is not the extend's mirror)."""
        from plant.params import to_user_units
        from tools.programs import programs_text
        text = programs_text(self.extend[0], self.retract[0])
        mm = (lambda c: ",".join(f"{float(v) * 1e3:.12g}" for v in np.ravel(c)))   # noqa: E731
        # the cylinder itself: every parameter off the default, in --param's units (a preset's
        # valve, friction and wall heat; the valve is the 2/2's)
        own, default = to_user_units(self.params), to_user_units(CylinderParams())
        params = "".join(f" --param {k}={float(own[k])!r}" for k in own if k != "valve" and own[k] != default[k])
        cmd = (f'pneumohil bench --param valve=2/2{params} --program "{text}" --extend {mm(self.extend[1])} '
               f"--retract {mm(self.retract[1])}")
        if self.first is not None:
            cmd += f" --first-extend {mm(self.first)}"
        return cmd + (f" --scan-period {spec.scan_period * 1e3:.12g} --latency {spec.latency * 1e3:.12g} "
                      f"--cycles {spec.cycles if cycles is None else cycles} --dwell {spec.dwell * 1e3:.12g} "
                      f"--max-impact {spec.max_impact:.12g}" + (" --compensate" if spec.compensate else ""))

    def describe(self) -> dict:
        mm = (lambda c: [round(float(v) * 1e3, 3) for v in np.ravel(c)])   # noqa: E731
        return {"name": self.name, "valve": int(self.params.valve),
                "extend": {"program": self.extend[0].describe(), "coordinates_mm": mm(self.extend[1]),
                           # the first stroke of a cycle, from rest (the controller's --first-extend)
                           "first_stroke_coordinates_mm": mm(self.first_coordinates)},
                "retract": {"program": self.retract[0].describe(), "coordinates_mm": mm(self.retract[1])}}


def _litres(kg, params: CylinderParams) -> float:
    from plant.simulate import NORMAL_DENSITY_CONDITIONS
    T, p = NORMAL_DENSITY_CONDITIONS
    return float(kg) / (p / (params.R * T)) * 1e3


def _press(y, params: CylinderParams, direction: str) -> np.ndarray:
    """The force the air presses the piston onto its stop with [N] (states y, (n, NSTATE))."""
    f = y[:, P1] * params.F1 - y[:, P2] * params.F2 - params.P
    return f if direction == "extend" else -f


# -- the cycle of many candidates at once ----------------------------------------------------------
def _shift(program: Program, C: np.ndarray, delta: np.ndarray, params: CylinderParams) -> np.ndarray:
    """Coordinates C moved along the travel by delta (n,) [m], inside the stroke."""
    return np.clip(C + program.dsign * delta[:, None], params.x_start, params.x_end)


def _stroke(params, program, C, y0, hold, spec: AirSpec, late: float = 0.0, valve0=None):
    """Strokes of the rows C from the states y0, followed ``hold`` after the arrival: in the event
    mode (switching at the coordinates), or, for a program with a speed rule (decided at the
    scans), under the sampled controller, ``late`` (a fraction of the scan) later than its
    latency; each stroke's valve starts in ``valve0`` (the other direction's hold; None: the
    program's mirror's hold)."""
    if program.has_rules:
        ctl = SampledController(spec.scan_period, spec.latency + late * spec.scan_period, 1e-5,
                                compensate=spec.compensate)
        return simulate_program(params, program, C, y0=y0, solver=spec.solver, options=StrokeOptions(hold=hold),
                                controller=ctl, valve0=valve0)
    return simulate_program(params, program, C, y0=y0, solver=spec.solver, options=StrokeOptions(hold=hold),
                            valve0=valve0)


def _late(spec: AirSpec, program: Program, on) -> list:
    """The switching errors a robust stroke of ``program`` is run at besides on time (``on``: its
    batch on time): coordinates moved along the travel (:meth:`AirSpec.shifts`, event mode), or,
    with a speed rule, the sampled controller's decisions late by :data:`LATENESS`'s fractions
    of a scan beyond its latency ((C-shift None, late) pairs)."""
    if program.has_rules:
        return [(None, f) for f in LATENESS[1:]]
    return [(d, 0.0) for d in spec.shifts(on.max_speed)]


def _chain(params, pe, Ce, pr, Cr, spec: AirSpec, deltas=None, Cf=None, late: float = 0.0, y0=None,
           strokes: int | None = None) -> list[dict]:
    """``spec.cycles`` cycles of n candidates from rest (or ``strokes`` strokes from the states
    ``y0`` (n, NSTATE) an earlier chain's retracts left, the extend first), on time (``deltas``
    None) or late by ``deltas`` (per stroke, (n,) [m]; a program with a speed rule: its decisions
    ``late``, a fraction of a scan): per stroke its figures (arrays over the candidates).  The
    first stroke from rest switches at ``Cf`` (None: ``Ce``)."""
    n = Ce.shape[0]
    y = np.tile(initial_state(params, "extend"), (n, 1)) if y0 is None else y0
    out = []
    for i in range(2 * spec.cycles if strokes is None else strokes):
        prog, C = (pe, Ce if i or Cf is None or y0 is not None else Cf) if i % 2 == 0 else (pr, Cr)
        if deltas is not None and deltas[i] is not None:
            C = _shift(prog, C, deltas[i], params)
        # the valve starts in the hold the stroke before left (from rest: the retract's hold)
        b = _stroke(params, prog, C, y, spec.dwell, spec, late, float((pr if i % 2 == 0 else pe).hold))
        stop = params.x_end if prog.direction == "extend" else params.x_start
        out.append({"reached": b.reached, "impact": np.where(np.isnan(b.max_impact), np.inf, b.max_impact),
                    "air": b.air[:, 0], "window": b.window, "press": _press(b.y_end, params, prog.direction),
                    "back": np.abs(b.y_end[:, X] - stop), "vmax": b.max_speed, "time": b.stroke_time,
                    "turn_back": np.nan_to_num(b.rebound), "y_end": b.y_end[:, [P1, P2]].copy(),
                    "state": b.y_end.copy()})
        y = b.y_end.copy()
    return out


#: the largest contraction a cycle's change is taken at to estimate the drift still to come
#: (:func:`_settle`): a change that shrinks slower is taken to shrink this fast
SETTLE_RATIO = 0.95
#: the cycles of a block whose mean :func:`_settle` compares with the block's before, from twice
#: this many cycles on: a steady drift with the scan's jitter on it fools the cycle-to-cycle ratio
SETTLE_BLOCK = 3


#: the longest period (in cycles) :func:`_settle` takes a drive's periodic state to have: the
#: scan's phase against the cycle can make a drive repeat itself every few cycles, not every one
#: (measured: a drive on the paper's cylinder with wall heat, chamber 2 at 3.4842, 3.4912, 3.4847
#: bar at the ends of three cycles, then the same again, read as 0.13 bar still to come at lag 1)
SETTLE_PERIODS = 3


def _settle(ends: list) -> np.ndarray:
    """How far a drive still is from its periodic state after its last cycle, per row [Pa]:
    ``ends`` the chambers' pressures (n, 2) at the end of each stroke (its dwell included), two a
    cycle.  For a period of k cycles (k = 1 .. :data:`SETTLE_PERIODS`), d_k, the last change at
    lag k (the largest of a chamber's pressure at the end of either stroke against k cycles
    before), shrinks from one k cycles to the next by a ratio r (d_k over the one k cycles
    before, at most :data:`SETTLE_RATIO` ** k; from 3k + 1 cycles on the larger of the last two
    such ratios): the drift still to come is d_k·r/(1 - r), and d_1 itself where there are two
    cycles only (no ratio); 0 for one.  The estimate is the least over the periods k that the
    cycles run allow (k = 1 from 3 cycles, a longer one from 3k + 1): a drive that repeats
    itself every k cycles has nothing to come at lag k, and a drift that shrinks geometrically
    reads the same at every lag.  Two ratios, as one ratio of jittered changes can be small where
    nothing shrinks: a period of three read at lag 1 changes by 700, 650, 50 Pa in turn.  A
    drive whose trapped air does not settle (r near 1 or above) is far from its periodic state
    even where its last change is small: measured, one whose last of 8 cycles changed by
    0.048 bar changed by up to 0.16 bar in its 16th and turned its retracts back 28 mm.  From
    ``2 * SETTLE_BLOCK`` cycles on, the estimate is at least the change of the mean over the last
    :data:`SETTLE_BLOCK` cycles against the mean over the block before
    (each chamber at the end of either stroke): a speed rule's decisions at the scans put a
    jitter on a steady drift, and the ratio of two jittered changes can be small where the
    drift does not shrink at all (measured: a drive drifting by 0.006-0.012 bar a cycle was
    estimated at 0.006 bar from its periodic state in its 11th cycle; in its 24th its retracts
    turned back 19 mm).  The blocks' means are those of whole periods of one and three cycles; a
    drive of period two reads as a third of its swing there."""
    c = len(ends) // 2
    if c < 2:
        return np.zeros(ends[0].shape[0])
    if c < 3:
        return _last_change(ends[:2 * c])

    def ratio(d, prev, cap):
        return np.minimum(np.where(prev > 0, d / np.where(prev > 0, prev, 1.0), np.where(d > 0, cap, 0.0)), cap)
    est = None
    for k in range(1, SETTLE_PERIODS + 1):
        if c < (3 if k == 1 else 3 * k + 1):
            break
        d = _last_change(ends[:2 * c], k)
        prev = _last_change(ends[:2 * (c - k)], k)
        cap = SETTLE_RATIO ** k
        r = ratio(d, prev, cap)
        if c >= 3 * k + 1:      # the larger of its last two ratios (a jitter, or a period read at another lag)
            r = np.maximum(r, ratio(prev, _last_change(ends[:2 * (c - 2 * k)], k), cap))
        e = d * r / (1.0 - r)
        est = e if est is None else np.minimum(est, e)
    k = SETTLE_BLOCK
    if c >= 2 * k:
        y = np.stack(ends[2 * (c - 2 * k):2 * c])            # (4k, n, 2): the last 2k cycles' ends
        y = y.reshape(2, k, 2, *y.shape[1:])                   # block, cycle, stroke, row, chamber
        block = np.abs(y[1].mean(axis=0) - y[0].mean(axis=0)).max(axis=(0, 2))
        est = np.maximum(est, block)
    return est


def _last_change(ends: list, lag: int = 1) -> np.ndarray:
    """The last cycle's change, per row [Pa]: the largest of a chamber's pressure at the end of
    either stroke against ``lag`` cycles before (``ends`` as :func:`_settle` takes them, ``lag``
    + 1 cycles or more)."""
    b = 2 * lag
    return np.maximum(np.abs(ends[-1] - ends[-1 - b]).max(axis=1), np.abs(ends[-2] - ends[-2 - b]).max(axis=1))


def _drift(run: list) -> np.ndarray:
    """:func:`_settle` of a chain (:func:`_chain`), per row [Pa]."""
    return _settle([s["y_end"] for s in run])


@dataclass
class Candidate:
    """A drive's figures over the cycle (the worse of on time and late), and what binds it."""

    extend: np.ndarray
    retract: np.ndarray
    air_kg: float
    cycle_time: float
    max_impact: float
    hold_margin: float
    off_stop: float                          #: the furthest from its stop at a dwell's end [m]
    arrived: bool
    binds: list = field(default_factory=list)
    first: np.ndarray | None = None          #: the first extend's (from rest) row; None: ``extend``
    turn_back: float = 0.0                   #: the largest turn back of a stroke before its arrival [m]
    drift: float = 0.0                       #: the drift still to come after the last cycle [Pa] (_settle)
    cycles: int = 0                          #: cycles from rest it was run (on to its periodic state)
    air_last_kg: float = 0.0                 #: its last cycle's air [kg] (periodic: the air it runs on)

    @property
    def feasible(self) -> bool:
        return not self.binds


def evaluate(params, pe: Program, Ce, pr: Program, Cr, spec: AirSpec, max_cycle_time: float,
             first=None) -> list[Candidate]:
    """n drives (coordinates Ce (n, ke), Cr (n, kr); the first extend, from rest, at ``first``
    (n, ke), None: at Ce) over the cycle, on time and at every switching error of
    :meth:`AirSpec.shifts` (late by fractions of the window times each stroke's top speed on
    time; compensating, within the residual either way): ``spec.cycles`` cycles from rest, then
    each drive that meets the constraints so far and still drifts run on (:func:`_run_on`) until
    it is periodic, at most ``spec.max_cycles`` cycles."""
    Ce, Cr = np.atleast_2d(np.asarray(Ce, float)), np.atleast_2d(np.asarray(Cr, float))
    Cf = None if first is None else np.atleast_2d(np.asarray(first, float))
    if Cf is not None and Cf.shape != Ce.shape:
        raise ParameterError(f"first must be one row of extend coordinates a drive, shape {Ce.shape}, got "
                             f"{Cf.shape}")
    on = _chain(params, pe, Ce, pr, Cr, spec, Cf=Cf)
    if pe.has_rules or pr.has_rules:     # decided at the scans: the decisions late (sampled)
        runs = [on] + [_chain(params, pe, Ce, pr, Cr, spec, Cf=Cf, late=f) for f in LATENESS[1:]]
    else:
        late = [spec.shifts(s["vmax"]) for s in on]       # per stroke, per switching error
        runs = [on] + [_chain(params, pe, Ce, pr, Cr, spec, [d[i] for d in late], Cf=Cf)
                       for i in range(len(late[0]))]
    need = spec.margin_for(params)
    fig = _run_figures(runs, spec)
    if spec.cycles >= 2 and spec.max_cycles > spec.cycles:
        _run_on(params, pe, Ce, pr, Cr, spec, runs, fig, need, max_cycle_time)
    out = []
    for j in range(Ce.shape[0]):
        out.append(Candidate(Ce[j].copy(), Cr[j].copy(), float(fig["air"][j]), float(fig["ct"][j]),
                             float(fig["imp"][j]), float(fig["press"][j] - need), float(fig["back"][j]),
                             bool(fig["arrived"][j]), _binds(fig, j, spec, need, max_cycle_time),
                             None if Cf is None else Cf[j].copy(), float(fig["turn"][j]), float(fig["drift"][j]),
                             int(fig["cycles"][j]), float(fig["air_last"][j])))
    return out


def _run_figures(runs: list, spec: AirSpec) -> dict:
    """Per row (arrays over the candidates), the worst over the chains ``runs`` (on time and
    late) of: arrival, impact, air and time per cycle (their means), holding force, distance off
    the stop, turn back, the drift still to come (:func:`_settle`), the last cycle's air; and the
    cycles run."""
    def worst(key, red=np.maximum, acc=np.max):
        return red.reduce([acc([s[key] for s in run], axis=0) for run in runs])
    n = len(runs[0][0]["air"])
    return {"arrived": np.logical_and.reduce([np.all([s["reached"] for s in run], axis=0) for run in runs]),
            "imp": worst("impact"), "press": worst("press", np.minimum, np.min), "back": worst("back"),
            "turn": worst("turn_back"),
            "air": np.maximum.reduce([np.sum([s["air"] for s in run], axis=0) for run in runs]) / spec.cycles,
            "ct": np.maximum.reduce([np.sum([s["window"] for s in run], axis=0) for run in runs]) / spec.cycles,
            "drift": np.maximum.reduce([_drift(run) for run in runs]),
            "air_last": np.maximum.reduce([run[-1]["air"] + (run[-2]["air"] if len(run) > 1 else 0.0)
                                           for run in runs]),
            "cycles": np.full(n, spec.cycles)}


def _binds(fig: dict, j: int, spec: AirSpec, need: float, max_cycle_time: float) -> list:
    """What row j of :func:`_run_figures`' figures misses of ``spec``'s constraints."""
    binds = []
    if not fig["arrived"][j]:
        binds.append("arrival")
    if not fig["turn"][j] <= spec.held_turn_back:
        binds.append("turn-back")
    if not fig["imp"][j] <= spec.held_impact:
        binds.append("impact")
    if not (fig["press"][j] >= need and fig["back"][j] <= spec.held_travel):
        binds.append("hold")
    if not fig["ct"][j] <= max_cycle_time:
        binds.append("cycle time")
    if not fig["drift"][j] <= spec.max_drift:
        binds.append("periodic")
    return binds


def _runs_on(binds: list, short: bool) -> bool:
    """Whether a drive is run on: it misses the periodic bound alone, or it meets every bound
    after fewer cycles (``short``) than the block means of :func:`_settle` need."""
    return binds == ["periodic"] or (short and not binds)


def _run_on(params, pe: Program, Ce, pr: Program, Cr, spec: AirSpec, runs: list, fig: dict, need: float,
            max_cycle_time: float) -> None:
    """The rows of ``fig`` that meet every constraint but the periodic one after ``spec.cycles``
    cycles, run on cycle by cycle in each chain of ``runs`` (on time and late, as they ran) from
    the states they ended in, until they are periodic (the drift still to come within
    ``spec.max_drift``) or miss a constraint, at most ``spec.max_cycles`` cycles in all; ``fig``
    updated in place (the worst over every cycle run; a later cycle's time is held to the
    bound on its own)."""
    ruled = pe.has_rules or pr.has_rules
    states = [run[-1]["state"].copy() for run in runs]
    keep = 4 * SETTLE_BLOCK          # the ends of the last 2 * SETTLE_BLOCK cycles (_settle)
    hist = [[s["y_end"].copy() for s in run[-keep:]] for run in runs]

    # the block means (_settle) need 2 * SETTLE_BLOCK cycles: a drive is not taken as periodic before
    least = min(2 * SETTLE_BLOCK, spec.max_cycles)

    def going(rows, done):
        return np.array([j for j in rows if _runs_on(_binds(fig, j, spec, need, max_cycle_time), done < least)], int)

    rows = going(range(len(fig["air"])), spec.cycles)
    for c in range(spec.cycles + 1, spec.max_cycles + 1):
        if not len(rows):
            break
        ce, cr = Ce[rows], Cr[rows]
        segs = []
        for k in range(len(runs)):
            if ruled or k == 0:
                seg = _chain(params, pe, ce, pr, cr, spec, late=LATENESS[k] if ruled else 0.0,
                             y0=states[k][rows], strokes=2)
            else:
                seg = _chain(params, pe, ce, pr, cr, spec, [spec.shifts(s["vmax"])[k - 1] for s in segs[0]],
                             y0=states[k][rows], strokes=2)
            segs.append(seg)
            states[k][rows] = seg[-1]["state"]
            for s in seg:
                h = hist[k][-2].copy()
                h[rows] = s["y_end"]
                hist[k].append(h)
            hist[k] = hist[k][-keep:]
        fig["arrived"][rows] &= np.logical_and.reduce([s["reached"] for seg in segs for s in seg])
        for key, src, red in (("imp", "impact", np.maximum), ("press", "press", np.minimum),
                              ("back", "back", np.maximum), ("turn", "turn_back", np.maximum)):
            fig[key][rows] = red.reduce([fig[key][rows]] + [s[src] for seg in segs for s in seg])
        fig["ct"][rows] = np.maximum(fig["ct"][rows],
                                     np.maximum.reduce([seg[0]["window"] + seg[1]["window"] for seg in segs]))
        fig["air_last"][rows] = np.maximum.reduce([seg[0]["air"] + seg[1]["air"] for seg in segs])
        fig["drift"][rows] = np.maximum.reduce([_settle(h)[rows] for h in hist])
        fig["cycles"][rows] = c
        rows = going(rows, c)


# -- one direction's coordinates --------------------------------------------------------------------
#: the fractions of the late window a robust drive is run at (0: on time, 1: one scan plus the
#: latency late): the feasible set is not convex near the knife edge, so the ends alone do not
#: bound the inside
LATENESS = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)


#: where the search looks for each coordinate of a template (fractions of the travel from the
#: stroke's start: from, to, points); the knife edge needs a fine grid near the stop.  A program
#: not named here: each coordinate over the whole travel (:attr:`AirSpec.grid` points).
SEARCH = {
    "4/2": ((0.6, 0.995, 24), (0.7, 1.0, 24)),
    "cutoff": ((0.15, 0.9, 12), (0.5, 1.0, 64)),
    "cutoff-creep": ((0.3, 0.75, 6), (0.7, 0.995, 28), (0.93, 1.0, 8)),
    "cutoff-push": ((0.3, 0.75, 6), (0.7, 0.995, 28), (0.93, 1.0, 8)),
    "cutoff-counter": ((0.3, 0.75, 6), (0.7, 0.995, 28), (0.93, 1.0, 8)),
    "expand": ((0.05, 1.0, 96),),
    "expand-push": ((0.1, 0.95, 24), (0.8, 1.0, 24)),
    "crossover": ((0.0, 0.3, 12), (0.1, 1.0, 48)),
    # the speed rule brakes on its curve wherever it begins: no knife edge to look for
    "cutoff-curve": ((0.3, 0.95, 14), (0.3, 0.98, 14)),
    "cutoff-curve-trap": ((0.3, 0.95, 14), (0.3, 0.98, 14)),
}


def _grid(params, program: Program, spec: AirSpec, around=None, step=None) -> np.ndarray:
    """Candidate coordinate rows, in the order of travel: a grid over :data:`SEARCH`'s ranges
    (each coordinate no earlier than the one before), or a finer one ``around`` a row (``step``
    apart)."""
    k = program.ncoords
    if k == 0:
        return np.zeros((1, 0))
    a, b = params.x_start, params.x_end
    if around is None:
        base = program.name.split("/")[0]
        where = SEARCH.get(base, ((0.0, 1.0, spec.grid),) * k)
        axes = [np.linspace(lo, hi, max(2, round(n * spec.grid / 10))) for lo, hi, n in where]
        u = np.array(np.meshgrid(*axes, indexing="ij")).reshape(k, -1).T
        u = u[np.all(np.diff(u, axis=1) >= 0, axis=1)] if k > 1 else u
        rows = a + (b - a) * u
    else:
        axes = [np.clip(c + step * np.arange(-2, 3), a, b) if program.dsign > 0
                else np.clip((a + b) - c + step * np.arange(-2, 3), a, b) for c in around]
        rows = np.array(np.meshgrid(*axes, indexing="ij")).reshape(k, -1).T
        rows = rows[np.all(np.diff(rows, axis=1) >= 0, axis=1)] if k > 1 else rows
    rows = np.unique(np.round(rows, 9), axis=0)
    return rows if program.dsign > 0 else (a + b) - rows


def _robust(params, program: Program, C: np.ndarray, states: list, spec: AirSpec):
    """Single strokes of rows C from every start state, on time and at every switching error of
    :meth:`AirSpec.shifts`: (arrives at or below the held impact in all of them, the worst air [kg],
    the worst stroke time)."""
    ok, air, time = np.ones(len(C), bool), np.zeros(len(C)), np.zeros(len(C))
    for y0 in states:
        on = _stroke(params, program, C, y0, 0.0, spec)
        for b in [on] + [_stroke(params, program, C if d is None else _shift(program, C, d, params), y0, 0.0,
                                 spec, f) for d, f in _late(spec, program, on)]:
            ok &= b.reached & (np.nan_to_num(b.max_impact, nan=np.inf) <= spec.held_impact)
            air = np.maximum(air, b.air[:, 0])
            time = np.maximum(time, b.stroke_time)
    return ok, air, time


def _violation(params, program, C, states, spec: AirSpec) -> np.ndarray:
    """How far each row's strokes, on time, miss from the worst start state: 0 arrives at or
    below max_impact, else the impact's excess over it (in max_impacts), 10 not arriving."""
    v = np.zeros(len(C))
    for y0 in states:
        b = _stroke(params, program, C, y0, 0.0, spec)
        imp = np.nan_to_num(b.max_impact, nan=np.inf)
        v = np.maximum(v, np.where(b.reached, np.maximum(imp - spec.held_impact, 0.0) / spec.held_impact, 10.0))
    return v


def _direction(params, program: Program, states: list, spec: AirSpec) -> np.ndarray:
    """Coordinates of one direction: the grid sieved on time (:func:`_violation`), what passes
    run late too (:func:`_robust`); then finer grids around the best (the robust ones with the
    least air, or where none is robust yet the rows that miss least); of what is robust from
    every start state the Pareto front of air against stroke time, least air first (at most
    ``keep`` rows)."""
    rows = _grid(params, program, spec)
    found = []
    step = (params.x_end - params.x_start) / 200.0
    for _ in range(3):
        miss = _violation(params, program, rows, states, spec)
        cand = rows[miss == 0.0]
        if len(cand):
            ok, air, time = _robust(params, program, cand, states, spec)
            found += [(a, t, tuple(c)) for a, t, c, o in zip(air, time, cand, ok) if o]
        if step < spec.resolution or program.ncoords == 0:
            break
        if found:
            best = [np.array(c) for _, _, c in sorted(set(found))[:3]]
        else:
            order = np.argsort(miss, kind="stable")
            best = [rows[i] for i in order[:3] if miss[i] < 10.0]
            if not best:
                break
        rows = np.unique(np.concatenate([_grid(params, program, spec, c, step) for c in best]), axis=0)
        step /= 4.0
    for c in [np.array(c) for _, _, c in sorted(set(found))[:3]]:
        found += _descend(params, program, c, states, spec)
    front = []
    for a, t, c in sorted(set(found), key=lambda f: (f[1], f[0])):   # by time: keep each that saves air
        if not front or a < front[-1][0] - 1e-12:
            front.append((a, t, c))
    front.sort(key=lambda f: f[0])
    return np.array([f[2] for f in front[:spec.keep]]) if front else np.zeros((0, program.ncoords))


#: the descent's lattices: offsets of the first coordinate against the travel [m], one round each
DESCENT = (np.arange(1, 49) * 1e-3, np.arange(1, 17) * 62.5e-6)


def _descend(params, program: Program, c: np.ndarray, states: list, spec: AirSpec) -> list:
    """From a robust row, the first coordinate (where the supply is cut off: the air) moved
    earlier on :data:`DESCENT`'s lattices while the strokes stay robust and take less air (the
    feasible set is not convex: each round tries its whole lattice and keeps the earliest that
    passes).  Returns the robust rows found, as _direction's (air, time, row)."""
    if program.ncoords == 0:
        return []
    out = []
    for offsets in DESCENT:
        rows = np.repeat(c[None, :], len(offsets), axis=0)
        rows[:, 0] = np.clip(c[0] - program.dsign * offsets, params.x_start, params.x_end)
        if program.ncoords > 1:       # the order of travel kept: a later coordinate no earlier
            rows[:, 1:] = np.maximum(rows[:, 1:] * program.dsign, rows[:, :1] * program.dsign) * program.dsign
        ok, air, time = _robust(params, program, rows, states, spec)
        good = [(a, t, tuple(r)) for a, t, r, o in zip(air, time, rows, ok) if o]
        out += good
        if good:
            c = np.array(min(good, key=lambda g: g[0])[2])
    return out


# -- the drive over its cycle, as the bench runs it ---------------------------------------------------
def drive_figures(cycle, params: CylinderParams, spec: AirSpec, cycles: int | None = None) -> dict:
    """The figures of a sampled cycle (plant.CycleResult) of ``cycles`` cycles (default
    ``spec.cycles``): air and cycle time per cycle (the means over the first ``spec.cycles``; a
    later cycle's time counts on its own, and the last cycle's air is given too), impacts, the
    holding force's margin, the travel back during the dwells, the drift and the cycle from rest
    by which the drive is periodic (:func:`_settle` within ``spec.max_drift``)."""
    ss = cycle.strokes
    n = len(ss)
    want = spec.cycles if cycles is None else cycles
    held = min(spec.cycles, want)
    air = sum(s.air_supply for s in ss[:2 * held])
    press = [float(_press(s.final_state[None, :], params, s.direction)[0]) for s in ss]
    imp = [s.max_impact for s in ss if np.isfinite(s.max_impact)]
    # the chambers' pressures at each stroke's end, for the drift (two cycles or more, all run)
    ends = [s.final_state[None, [P1, P2]] for s in ss] if n >= 4 and n == 2 * want else []
    ct = sum(s.window for s in ss[:2 * held]) / held
    ct = max([ct] + [ss[i].window + ss[i + 1].window for i in range(2 * held, n - 1, 2)])
    # the first cycle from which the estimate stays within the bound to the last (None: over it there)
    periodic = None
    for c in range(n // 2, 1, -1) if ends else ():
        if _settle(ends[:2 * c])[0] > spec.max_drift:
            break
        periodic = c
    return {"all_arrived": n == 2 * want and all(s.reached for s in ss),
            "cycles": want,
            "air_supply_kg_per_cycle": round(air / held, 8),
            "air_supply_nl_per_cycle": round(_litres(air / held, params), 3),
            # the last cycle's (periodic: what the drive runs on)
            "last_cycle_air_supply_nl": round(_litres(sum(s.air_supply for s in ss[-2:]), params), 3) if n else None,
            "cycle_time_s": round(ct, 4),
            "stroke_time_s": {d: (round(float(np.mean(v)), 4) if (v := [s.stroke_time for s in ss if s.direction == d])
                                  else None) for d in ("extend", "retract")},       # None: no such stroke ran
            "max_impact_m_s": {d: (round(float(max(v)), 4) if (v := [s.max_impact for s in ss if s.direction == d
                                                                   and np.isfinite(s.max_impact)]) else None)
                               for d in ("extend", "retract")},
            "largest_impact_m_s": round(float(max(imp)), 4) if imp else None,
            "hold_force_n": round(min(press), 1) if press else None,
            "hold_margin_n": round(min(press) - spec.margin_for(params), 1) if press else None,
            "travel_back_mm": round(max(s.travel_back for s in ss) * 1e3, 4) if ss else None,
            # the largest turn back of a stroke before its arrival
            "turn_back_mm": round(max(s.rebound for s in ss) * 1e3, 4) if ss else None,
            # how far the last cycle's chambers end from the cycle before's [bar], and how far the
            # drive still is from its periodic state (tools.air._settle) (None: one cycle, or not
            # every stroke ran); the first cycle from rest by which it is within max_drift
            "cycle_drift_bar": round(float(_last_change(ends)[0]) / 1e5, 7) if ends else None,
            "drift_to_periodic_bar": round(float(_settle(ends)[0]) / 1e5, 7) if ends else None,
            "periodic_from_cycle": periodic,
            "impacts": int(sum(s.impacts for s in ss))}


def _sampled_cycle(drive: Drive, spec: AirSpec, cycles: int, controller=None):
    return simulate_program_cycle(drive.params, drive.extend, drive.retract, cycles=cycles, dwell=spec.dwell,
                                  settle=spec.dwell, solver=spec.solver,
                                  controller=spec.controller() if controller is None else controller,
                                  first=None if drive.first is None else list(np.ravel(drive.first)))


def run_drive(drive: Drive, spec: AirSpec, cycles: int | None = None):
    """A drive over ``spec.cycles`` cycles under the sampled controller (the scan, the latency),
    as a lockstep bench runs it: (plant.CycleResult, its figures).  Where it meets the
    constraints there (the cycle time aside) but still drifts, or ran fewer than the
    ``2 * SETTLE_BLOCK`` cycles the estimate needs (two cycles or more), it is run again from
    rest over all of ``spec.max_cycles`` cycles (the optimiser's run-on stops where the drive is
    periodic: this checks the cycles after too); ``cycles``: that many, as given."""
    n = spec.cycles if cycles is None else cycles
    c = _sampled_cycle(drive, spec, n)
    f = drive_figures(c, drive.params, spec, n)
    if cycles is None and spec.cycles >= 2 and spec.max_cycles > spec.cycles \
            and _runs_on(sampled_binds(f, spec, math.inf), spec.cycles < 2 * SETTLE_BLOCK):
        c = _sampled_cycle(drive, spec, spec.max_cycles)
        f = drive_figures(c, drive.params, spec, spec.max_cycles)
    return c, f


#: the latenesses window_check runs on a grid over the whole window (0..1 of a scan beyond the
#: latency), before its searches: measured on paper-real, a drive that met every constraint at 17
#: turned back 1.025 mm (the bound 1 mm) in its 4th cycle at 0.467-0.47 of a scan late
WINDOW_POINTS = 33


def window_check(drive: Drive, spec: AirSpec, points: int = WINDOW_POINTS, budget: int = 10,
                 cycles: int | None = None) -> dict:
    """A drive with a speed rule run as a lockstep bench runs it (``cycles`` cycles from rest,
    default ``spec.cycles``) with the controller's decisions late by fractions ``f`` of a scan
    beyond its latency, over the whole window ``0 <= f <= 1``: a grid of ``points``, then for each
    of the impact and the turn back a bounded search (``scipy.optimize.minimize_scalar``,
    ``budget`` runs) for its largest between the grid's worst point and its neighbours.  The
    optimiser holds its drives at :data:`LATENESS`'s four fractions only; this looks between
    them (still a search, not a bound).  Returns the worst figures over every run (the largest
    impact and where, the largest turn back and where, the least holding margin, the longest
    cycle, the most air, the largest drift of the last cycle), whether every stroke arrived, and
    the runs made."""
    from scipy.optimize import minimize_scalar
    if not (isinstance(points, int) and points >= 2 and isinstance(budget, int) and budget >= 0):
        raise ParameterError(f"points must be an integer >= 2 and budget >= 0, got {points!r}, {budget!r}")
    n = spec.cycles if cycles is None else cycles
    runs = {}

    def run(f: float) -> dict:
        f = min(max(float(f), 0.0), 1.0)
        if f not in runs:
            ctl = SampledController(spec.scan_period, spec.latency + f * spec.scan_period, 1e-5,
                                    compensate=spec.compensate)
            runs[f] = drive_figures(_sampled_cycle(drive, spec, n, ctl), drive.params, spec, n)
        return runs[f]

    def arrived(r: dict) -> bool:
        return r["all_arrived"] and r["largest_impact_m_s"] is not None

    def impact(f: float) -> float:
        r = run(f)
        return r["largest_impact_m_s"] if arrived(r) else np.inf

    def turn(f: float) -> float:
        r = run(f)
        return r["turn_back_mm"] if arrived(r) and r["turn_back_mm"] is not None else np.inf

    grid = np.linspace(0.0, 1.0, points)
    for measure in (impact, turn):
        worst = int(np.argmax([measure(f) for f in grid]))
        if budget and np.isfinite(measure(grid[worst])):
            lo, hi = grid[max(worst - 1, 0)], grid[min(worst + 1, points - 1)]
            minimize_scalar(lambda f: -measure(f), bounds=(lo, hi), method="bounded",
                            options={"maxiter": budget, "xatol": 1e-3})
    figs = list(runs.values())
    at = max(runs, key=impact)
    tat = max(runs, key=turn)
    return {"runs": len(runs), "cycles": n, "all_arrived": all(r["all_arrived"] for r in figs),
            "largest_impact_m_s": impact(at), "worst_lateness_scans": float(at),
            "turn_back_mm": max(r["turn_back_mm"] or 0.0 for r in figs),
            "worst_turn_back_lateness_scans": float(tat),
            "hold_margin_n": min((r["hold_margin_n"] if r["hold_margin_n"] is not None else -np.inf) for r in figs),
            "cycle_time_s": max(r["cycle_time_s"] for r in figs),
            "air_supply_nl_per_cycle": max(r["air_supply_nl_per_cycle"] for r in figs),
            # (None: one cycle, or no run whose strokes all ran: nothing to compare)
            "cycle_drift_bar": max((r["cycle_drift_bar"] for r in figs if r["cycle_drift_bar"] is not None),
                                   default=None),
            "drift_to_periodic_bar": max((r["drift_to_periodic_bar"] for r in figs
                                          if r["drift_to_periodic_bar"] is not None), default=None),
            # the latest cycle by which a run is periodic (None: one of them is not, over its cycles)
            "periodic_from_cycle": None if any(r["periodic_from_cycle"] is None for r in figs)
            else max(r["periodic_from_cycle"] for r in figs)}


@dataclass
class AirResult:
    """What :func:`optimize_air` found."""

    spec: AirSpec
    max_cycle_time: float
    best: Drive | None
    robust: Candidate | None                 #: the best drive's figures on time and late
    figures: dict | None                     #: ... and under the sampled controller
    baseline: dict                           #: {"cushioned": figures, "4/2": figures}
    templates: dict                          #: template -> its best air [NL] or why none
    front: list                              #: [(cycle time [s], least air [NL])], the trade-off
    evaluated: int = 0                       #: drives run over the whole cycle
    #: the impact the search held its drives to at its switching errors [m/s] (the last window
    #: round's: :data:`WINDOW_ROUNDS`); None: ``spec``'s held impact
    search_impact: float | None = None
    search_turn_back: float | None = None    #: ... and the turn back [m]

    @property
    def air_saved(self) -> float | None:
        """The fraction of the cushioned drive's air the best drive saves (sampled figures)."""
        if self.figures is None:
            return None
        return 1.0 - self.figures["air_supply_kg_per_cycle"] / self.baseline["cushioned"]["air_supply_kg_per_cycle"]

    def as_dict(self) -> dict:
        saved = self.air_saved
        return {"objective": "air", "max_impact_m_s": self.spec.max_impact, "compensate": self.spec.compensate,
                "max_cycle_time_s": round(self.max_cycle_time, 4),
                "hold_margin_required_n": round(self.spec.margin_for(self.best.params if self.best else
                                                                     CylinderParams()), 1),
                "best": None if self.best is None else self.best.describe() | {"figures": self.figures},
                "air_saved_percent": None if saved is None else round(100.0 * saved, 2),
                "search_impact_m_s": round(self.search_impact if self.search_impact is not None
                                           else self.spec.held_impact, 6),
                "search_turn_back_mm": round(1e3 * (self.search_turn_back if self.search_turn_back is not None
                                                    else self.spec.held_turn_back), 4),
                "baseline": self.baseline, "templates": self.templates,
                "front": [{"cycle_time_s": round(t, 4), "air_supply_nl_per_cycle": round(a, 3)} for t, a in self.front],
                "evaluations": self.evaluated}


def _baseline(params: CylinderParams, spec: AirSpec, c=None) -> dict:
    """The cushioned drive and the paper's 4/2 braking on the same cylinder, cycle and controller
    (tools.compare, or its Comparison ``c`` made already), as figures."""
    from tools.compare import compare
    p = params.replace(valve=0) if params.valve == 4 else params
    cushion = None
    if p.lc1 > 0 or p.lc2 > 0:       # the 4/2 braking runs without them, the cushioned drive with them
        cushion = (max(p.lc1, p.lc2), p.fc2 if p.lc2 > 0 else p.fc1)
        p = p.replace(lc1=0.0, lc2=0.0)
    if c is None:
        c = compare(p, cycles=spec.cycles, dwell=spec.dwell, scan_period=spec.scan_period, latency=spec.latency,
                    cushion=cushion)
    out = {}
    for key, cyc in (("4/2", c.cycles[0]), ("cushioned", c.cycles[1])):
        f = c.braking if key == "4/2" else c.cushioned
        f = dict(f)
        f["air_supply_kg_per_cycle"] = float(f["air_supply_kg_per_cycle"])
        imp = [v for v in f["max_impact_m_s"].values() if v is not None]
        f["largest_impact_m_s"] = max(imp) if imp else None
        f["air_saved_percent"] = 0.0 if key == "cushioned" else round(100.0 * c.air_saved, 2)
        out[key] = f
    return out


def _after(params, program, C, y0, spec: AirSpec) -> np.ndarray:
    """The state a stroke (one row of C) and its dwell leave."""
    (y,) = _stroke(params, program, C[None, :], y0, spec.dwell, spec).y_end
    return y.copy()


#: the holding states the optimiser tries (written for the extend stroke's end, mirrored for the
#: retract stroke's): the air chamber 1 traps, chamber 1 at the supply, both chambers vented
#: (the load alone holds)
HOLDS = ("CE", "SE", "EE")
#: the (extend, retract) holds tried by default: on trapped air or the supply at the extend
#: stroke's end (against the load), on trapped air or vented at the retract stroke's end (where
#: the load helps)
HOLD_PAIRS = (("CE", "CE"), ("CE", "EE"), ("SE", "CE"), ("SE", "EE"))
#: the holds a speed-rule template is tried with by default: trapped air at both ends (each of
#: its variants, a pair of holds and a curve, takes minutes over the periodic cycle; a supply
#: hold refills chamber 1 at every arrival, a vented one gives up the air the next stroke starts on)
RULE_HOLD_PAIRS = (("CE", "CE"),)


def _cycle_states(pp, pe: Program, f, e, pr: Program, r, spec: AirSpec) -> tuple[list, list]:
    """The states each direction's strokes start from over ``spec.cycles`` cycles from rest, the
    first extend with the row f, the later ones with e, the retracts with r: (the later extends'
    starts (cycles 2..), every retract's start)."""
    y = initial_state(pp, "extend")
    se, sr = [], []
    for i in range(spec.cycles):
        if i:
            se.append(y)
        y = _after(pp, pe, f if i == 0 else e, y, spec)
        sr.append(y)
        y = _after(pp, pr, r, y, spec)
    return se, sr


#: at most this many rounds of solving each direction from the states the other's chosen rows
#: leave in the cycle, until the rows chosen repeat (then the start states do too: a fixed
#: point); a braking on trapped air moves its knife edge by a millimetre between the state at
#: rest and the cycle's
STATE_ROUNDS = 4
#: the first stroke's (from rest) candidates combined with the in-cycle ones (the best in air)
FIRST_KEEP = 3


def _template_drives(pp, variant, spec: AirSpec, bound: float):
    """One template's candidate drives (``variant``: (template, extend hold, retract hold)): the
    first extend solved from rest alone (its own coordinates), the retract from the state it
    leaves; then, over more than one cycle, in rounds until the rows chosen repeat (at most
    :data:`STATE_ROUNDS`), the in-cycle extends from every state the cycle starts them from (the
    first round from the second extend's start alone: the later ones depend on the in-cycle row,
    not chosen yet) and the retracts from every state the extends leave; then every combination
    over the whole cycle.  Returns (candidates, why none or None, the rounds and whether they reached a fixed
    point)."""
    name, he, hr = variant
    pe, pr = template(name, "extend", he), template(name, "retract", hr)
    rest = initial_state(pp, "extend")
    F = _direction(pp, pe, [rest], spec)
    if not len(F):
        return [], (f"no extend stroke from rest arrives at or below {spec.held_impact:g} m/s at every "
                    "switching error"), None
    R = _direction(pp, pr, [_after(pp, pe, F[0], rest, spec)], spec)
    if not len(R):
        return [], (f"no retract stroke arrives at or below {spec.held_impact:g} m/s at every switching "
                    "error"), None
    E, rounds, fixed = F, 0, spec.cycles == 1
    chosen = None
    while spec.cycles > 1 and rounds < STATE_ROUNDS:
        rounds += 1
        se, _sr = _cycle_states(pp, pe, F[0], E[0], pr, R[0], spec)
        # the first round from the second extend's start alone (it depends on the first extend and
        # the retract chosen only; the later ones on the in-cycle extend, not chosen yet), then
        # from every in-cycle start
        E = _direction(pp, pe, se[:1] if rounds == 1 else se, spec)
        if not len(E):
            return [], (f"no extend stroke after a dwell arrives at or below {spec.held_impact:g} m/s from every "
                        "state the cycle starts it from (the first, from rest, has its own coordinates)"), \
                (rounds, False)
        _se, sr = _cycle_states(pp, pe, F[0], E[0], pr, R[0], spec)
        R = _direction(pp, pr, sr, spec)
        if not len(R):
            return [], (f"no retract stroke arrives at or below {spec.held_impact:g} m/s from every state the "
                        "extends leave"), (rounds, False)
        now = (tuple(E[0]), tuple(R[0]))
        if now == chosen:
            fixed = True
            break
        chosen = now
    Fk = F[:FIRST_KEEP]
    i_f, i_e, i_r = (a.ravel() for a in np.meshgrid(np.arange(len(Fk)), np.arange(len(E)), np.arange(len(R)),
                                                   indexing="ij"))
    cands = evaluate(pp, pe, E[i_e], pr, R[i_r], spec, bound, first=Fk[i_f])
    return [((pe, pr), c) for c in cands], None, (rounds, fixed)


# -- programs with a speed rule: a search over the whole cycle ---------------------------------------
#: the braking curves a speed-rule template is searched with: (speed at the stop as a fraction of
#: max_impact, deceleration [m/s^2], lead [s]); each its own variant.  Without a lead no drive of
#: the paper's cylinder kept its impacts within 0.05 m/s (measured 2026-12-24, docs/air.md): the
#: rule braked on chamber 2's pressure as it lagged the command by some 10 ms
CURVES = ((0.3, 0.7, 0.02), (0.6, 0.7, 0.02))
#: rows (whole drives) a round of the search runs, and its rounds
CURVE_ROWS = 64
CURVE_ROUNDS = 4
#: the descent after the rounds: each coordinate moved either way by a step [m] from the first
#: to the last (halved when no move helps), at most this many batches of moves
CURVE_STEPS = (8e-3, 0.25e-3)
CURVE_DESCENT = 24


def _miss(c: Candidate, spec: AirSpec, bound: float, need: float) -> float:
    """How far a drive misses the constraints (0: it meets them all): the impact's excess in
    max_impacts, the cycle time's in bounds, the holding force's deficit in margins, 10 for a
    stroke that does not arrive."""
    return (0.0 if c.arrived else 10.0) + max(0.0, c.max_impact - spec.held_impact) / spec.held_impact \
        + max(0.0, c.cycle_time - bound) / bound + max(0.0, -c.hold_margin) / max(need, 1.0) \
        + max(0.0, c.off_stop - spec.held_travel) / 1e-3 + max(0.0, c.turn_back - spec.held_turn_back) / 1e-3 \
        + max(0.0, c.drift - spec.max_drift) / max(spec.max_drift, 1e3)


def _curve_drives(pp, variant, spec: AirSpec, bound: float):
    """A speed-rule template's candidate drives (``variant``: (template, extend hold, retract hold,
    curve)): rounds of :data:`CURVE_ROWS` whole drives (both directions' coordinates, a Sobol
    sample of :data:`SEARCH`'s ranges, then of a box a quarter as wide about the best: the
    feasible drive of least air, or where there is none yet the one that misses least), each run
    over the cycle on time and late by :data:`LATENESS` (:func:`evaluate`: the sampled controller,
    as the rule is decided at the scans).  The speed rule makes the arrival a matter of the curve,
    not of a knife edge in the coordinates: no per-direction bisection.  From the best feasible
    drive of the rounds, :func:`_curve_descend` moves the coordinates while that takes less air.
    Returns (candidates, why none or None, None)."""
    from scipy.stats import qmc
    name, he, hr, curve = variant
    cv = (curve[0] * spec.max_impact,) + tuple(curve[1:])
    pe, pr = template(name, "extend", he, curve=cv), template(name, "retract", hr, curve=cv)
    a, b = pp.x_start, pp.x_end
    where = SEARCH.get(name, ((0.0, 1.0, 0),) * pe.ncoords)
    lo = np.array([w[0] for w in where] * 2)
    hi = np.array([w[1] for w in where] * 2)
    need = spec.margin_for(pp)
    k = pe.ncoords
    out, best = [], None
    for rnd in range(CURVE_ROUNDS):
        u = qmc.Sobol(2 * k, seed=rnd).random(CURVE_ROWS)
        u = lo + (hi - lo) * u
        ue, ur = np.sort(u[:, :k], axis=1), np.sort(u[:, k:], axis=1)   # each in the order of travel
        Ce = a + (b - a) * ue
        Cr = b - (b - a) * ur
        cands = evaluate(pp, pe, Ce, pr, Cr, spec, bound)
        out += cands
        ok = [c for c in out if c.feasible]
        best = min(ok, key=lambda c: c.air_kg) if ok else min(out, key=lambda c: _miss(c, spec, bound, need))
        centre = np.concatenate([(best.extend - a) / (b - a), (b - best.retract) / (b - a)])
        width = (hi - lo) / 4.0
        lo, hi = np.clip(centre - width / 2, 0.0, 1.0), np.clip(centre + width / 2, 0.0, 1.0)
    if best is not None and best.feasible:
        out += _curve_descend(pp, pe, pr, best, spec, bound)
    return [((pe, pr), c) for c in out], None, None


def _curve_descend(pp, pe: Program, pr: Program, best: Candidate, spec: AirSpec, bound: float) -> list:
    """A pattern search from a feasible drive: every coordinate of either direction moved by a
    step either way (the rows that keep each direction's coordinates in the order of travel
    within the stroke), run as :func:`evaluate` runs them; the feasible move of least air is
    taken while it takes less air than the drive, else the step is halved, from
    ``CURVE_STEPS[0]`` down to ``CURVE_STEPS[1]``, at most :data:`CURVE_DESCENT` batches.  Returns
    every drive it ran (the feasible ones among them no worse than ``best``'s air, the last
    one taken the least)."""
    a, b = pp.x_start, pp.x_end
    k = pe.ncoords
    cur, step, out = best, CURVE_STEPS[0], []
    for _ in range(CURVE_DESCENT):
        if step < CURVE_STEPS[1] * (1 - 1e-9):
            break
        x = np.concatenate([cur.extend, cur.retract])
        rows = []
        for i in range(2 * k):
            for sgn in (-1.0, 1.0):
                z = x.copy()
                z[i] += sgn * step
                e, r = z[:k], z[k:]
                if a < e.min() and e.max() < b and a < r.min() and r.max() < b and \
                        np.all(np.diff(e) >= 0) and np.all(np.diff(r) <= 0):
                    rows.append(z)
        if not rows:
            break
        Z = np.array(rows)
        cands = evaluate(pp, pe, Z[:, :k], pr, Z[:, k:], spec, bound)
        out += cands
        ok = [c for c in cands if c.feasible and c.air_kg < cur.air_kg]
        if ok:
            cur = min(ok, key=lambda c: c.air_kg)
        else:
            step /= 2.0
    return out


def optimize_air(params: CylinderParams, spec: AirSpec = AirSpec(), templates=None, crossover: float | None = 0.0,
                 holds=None, progress=None, comparison=None) -> AirResult:
    """The drive on independent ports (``params`` with valve 4; another valve: the same cylinder
    with 2/2 valves of its lines' areas) that takes the least supply air per cycle under
    ``spec``'s constraints, among ``templates`` (default: every template the valves allow; the
    cross-over ones with ``crossover`` [m²] > 0 or the cylinder's own cross-over valve; None: the
    valves without a cross-over, whatever the cylinder has).  A directional valve's cylinder is
    taken with 2/2 valves of its lines' areas and no spool travel (t_open 0)."""
    spec = spec.validate()
    params.validate()
    pp = params if params.valve == 4 else params.replace(valve=4, t_open=0.0)   # (a 2/2 valve has no spool)
    if crossover is None:             # no cross-over valve: the topology without one
        pp = pp.replace(fx=0.0, Cx=0.0)
    elif crossover:
        if pp.crossover:
            raise ParameterError("crossover: the cylinder has its own cross-over valve (fx or Cx); give one or the other")
        pp = pp.replace(fx=float(crossover))
    pp = pp.validate()
    names = list(dict.fromkeys(templates)) if templates else default_templates(pp)
    if holds is not None:
        holds = list(dict.fromkeys(port_name(port_state(h, "hold")) for h in holds))
    for t in names:                  # unknown, or a cross-over without the valve: by name, before any work
        for he, hr in _hold_pairs(holds):
            template(t, "extend", he).check_cylinder(pp)
            template(t, "retract", hr).check_cylinder(pp)
    base = _baseline(params, spec, comparison)
    bound = spec.max_cycle_time or CYCLE_TIME_FACTOR * base["cushioned"]["cycle_time_s"]
    # a stroke longer than the whole cycle's bound cannot be part of a feasible cycle: stalled
    # strokes (which run to t_max) end there
    spec = replace(spec, t_max=min(spec.t_max, max(bound - 2 * spec.dwell, 0.5)))
    everything, why, found = [], {}, {}
    variants = {_variant_key(v, spec): v for v in _variants(names, holds)}
    for key, variant in variants.items():
        found[key] = _search_variant(pp, variant, spec, bound, key, why, progress)
        everything += found[key]
    front = _front(everything, pp)
    if not any(c.feasible for _, c in everything):
        return AirResult(spec, bound, None, None, None, base, why, front, len(everything), spec.held_impact,
                         spec.held_turn_back)
    # the least air whose run under the sampled controller (the scan, the latency: what the bench
    # runs) meets the constraints too: the search's strokes are the event mode's, at sampled
    # lateness; a drive they pass may still fail there (a sampled stroke that runs out of t_max in
    # its dwell, say), and is then not the answer
    # A drive with a speed rule decides at the scans: the search held it at LATENESS's four
    # latenesses only, and between them the knife edge can be crossed (measured on paper-real:
    # 0.060 m/s at 0.94 of a scan late, a drive held within 0.05 m/s at all four); it is then run
    # over the whole window too (window_check: a grid and a search between its points, over
    # max_cycles from rest where the drive runs on), and refused where a constraint fails there.
    # Where every drive tried fails the window on its impact, the templates they came from are
    # searched again with the impact the search holds them to lowered by the window's excess
    # (WINDOW_ROUNDS rounds): the drives of least air sit on the edge of what the search holds
    failed, tried = [], []
    feasible = [(k, t, c) for k, tc in found.items() for t, c in tc if c.feasible]
    search = spec
    for rnd in range(WINDOW_ROUNDS + 1):
        answer, over = _first_held(pp, feasible, spec, bound, tried, failed)
        if answer is not None:
            drive, c, fig = answer
            return AirResult(spec, bound, drive, c, fig, base, why, _front(everything, pp), len(everything),
                             search.held_impact, search.held_turn_back)
        if rnd == WINDOW_ROUNDS or not over:
            break
        imp = max(v[0] for v in over.values())
        turn = max(v[1] for v in over.values())
        search = replace(search, search_impact=max(search.held_impact * min(spec.max_impact / imp, 1.0)
                                                   * (WINDOW_SHRINK if imp > spec.max_impact else 1.0), 1e-4),
                         search_turn_back=search.held_turn_back * min(spec.max_turn_back / max(turn, 1e-12), 1.0)
                         * (WINDOW_SHRINK if turn > spec.max_turn_back else 1.0))
        # the other variants' drives not tried yet stay in the pool; those of the variants searched
        # again give way to what their tighter search finds
        feasible = [x for x in feasible if x[0] not in over and _drive_key(x[1], x[2]) not in tried]
        for key in over:
            again = f"{key}, held to {search.held_impact:.4g} m/s" + \
                (f" and a turn back of {search.held_turn_back * 1e3:.4g} mm"
                 if search.held_turn_back < spec.max_turn_back else "") + f" in the search (window round {rnd + 1})"
            cands = _search_variant(pp, variants[key], search, bound, again, why, progress)
            everything += cands
            feasible += [(key, t, c) for t, c in cands if c.feasible]
        if not feasible:
            break
    why["sampled run"] = {"none": f"the {len(failed)} drive(s) of least air the search passed fail under the "
                                  f"sampled controller: " + "; ".join(failed)}
    return AirResult(spec, bound, None, None, None, base, why, _front(everything, pp), len(everything),
                     search.held_impact, search.held_turn_back)


def _variant_key(variant, spec: AirSpec) -> str:
    """A variant's name in the optimiser's ``templates`` figures."""
    ruled = _ruled(variant[0])
    return f"{variant[0]} (hold {variant[1]} / {port_name(mirror_state(port_state(variant[2])))}" + \
        (f", curve {variant[3][0] * spec.max_impact:g} m/s, {variant[3][1]:g} m/s^2"
         + (f", lead {variant[3][2] * 1e3:g} ms" if len(variant[3]) > 2 and variant[3][2] else "") + ")"
         if ruled else ")")


def _search_variant(pp, variant, spec: AirSpec, bound: float, key: str, why: dict, progress) -> list:
    """One variant's search (a speed rule's: :func:`_curve_drives`, else :func:`_template_drives`):
    its candidates; what it found (its least air, or why none) written to ``why[key]``."""
    cands, reason, rounds = (_curve_drives if _ruled(variant[0]) else _template_drives)(pp, variant, spec, bound)
    ok = [c for _, c in cands if c.feasible]
    why[key] = {"air_supply_nl_per_cycle": round(_litres(min(c.air_kg for c in ok), pp), 3)} if ok else \
        {"none": reason or "no drive of its strokes meets " + _worst_binding([c for _, c in cands])}
    if rounds is not None:       # the rounds of start states, and whether they reached a fixed point
        why[key].update(state_rounds=rounds[0], fixed_point=rounds[1])
    if progress is not None:
        progress(key)
    return cands


def _first_held(pp, feasible: list, spec: AirSpec, bound: float, tried: list, failed: list):
    """The drive of least air among ``feasible`` ((variant key, programs, candidate)) that meets
    ``spec``'s constraints under the sampled controller, a speed rule's over the whole window
    too, at most :data:`SAMPLED_TRIES` not ``tried`` before (``tried`` and ``failed``, the
    failures in words, extended): ((drive, candidate, sampled figures) or None, {variant key: (the
    largest impact [m/s], the largest turn back [m]) the window found} of the tries the window
    refused on their impact or turn back)."""
    over, n = {}, 0
    for vkey, (pe, pr), c in sorted(feasible, key=lambda t: t[2].air_kg):
        key = _drive_key((pe, pr), c)
        if key in tried:             # (the descent can reach one drive twice)
            continue
        if n == SAMPLED_TRIES:
            break
        n += 1
        tried.append(key)
        drive = Drive(pe.name, pp, (pe, c.extend), (pr, c.retract), c.first)
        _, fig = run_drive(drive, spec)
        binds = sampled_binds(fig, spec, bound)
        if not binds and (pe.has_rules or pr.has_rules):
            w = window_check(drive, spec, cycles=spec.max_cycles if spec.cycles >= 2 else spec.cycles)
            binds = ["window: " + b for b in window_binds(w, spec, bound)]
            if binds:
                binds[-1] += f" (the largest impact {w['largest_impact_m_s']:.4f} m/s, " \
                             f"{w['worst_lateness_scans']:.3f} scan late, over {w['cycles']} cycles)"
            # (what the window found beyond the search: its impact and turn back, where either binds)
            if any(b.startswith(("window: impact", "window: turn-back")) for b in binds) and \
                    np.isfinite(w["largest_impact_m_s"]):
                was = over.get(vkey, (0.0, 0.0))
                over[vkey] = (max(was[0], float(w["largest_impact_m_s"])), max(was[1], w["turn_back_mm"] * 1e-3))
        if not binds:
            return (drive, c, fig), over
        d = drive.describe()
        failed.append(f"{pe.name} {d['extend']['coordinates_mm']} / {d['retract']['coordinates_mm']} mm: "
                      f"{', '.join(binds)}")
    return None, over


def _drive_key(programs: tuple, c: Candidate) -> tuple:
    """What makes a drive the one tried before: its programs and coordinates."""
    pe, pr = programs
    return pe, pr, tuple(c.extend), tuple(c.retract), None if c.first is None else tuple(c.first)


#: how many times the optimiser searches a speed-rule template again with the impact it holds its
#: drives to lowered, where every drive it tried failed the whole window on its impact; and the
#: margin on the window's excess each time (the new bound: the old times max_impact over the
#: largest impact the window found, times this)
WINDOW_ROUNDS = 2
WINDOW_SHRINK = 0.97


#: how many of the search's feasible drives, least air first, are run under the sampled
#: controller (a speed rule's over the whole late window) for one that meets the constraints there too
SAMPLED_TRIES = 8


def window_binds(w: dict, spec: AirSpec, bound: float) -> list:
    """What a :func:`window_check`'s figures miss of ``spec``'s constraints, in the words of
    :func:`sampled_binds`; [] where the drive meets them all at every lateness it ran (a run
    whose strokes did not all arrive binds as arrival, not as an infinite impact)."""
    return sampled_binds(dict(w, largest_impact_m_s=w["largest_impact_m_s"] if w["all_arrived"] else None),
                         spec, bound)


def sampled_binds(fig: dict, spec: AirSpec, bound: float) -> list:
    """What a drive's sampled run (:func:`drive_figures`) misses of ``spec``'s constraints, in the
    words of :class:`Candidate`'s ``binds``; [] where it meets them all."""
    out = []
    if not fig["all_arrived"]:
        out.append("arrival")
    if fig["turn_back_mm"] is None or fig["turn_back_mm"] > spec.max_turn_back * 1e3 + 1e-9:
        out.append("turn-back")
    if fig["largest_impact_m_s"] is not None and fig["largest_impact_m_s"] > spec.max_impact:
        out.append("impact")
    if fig["hold_margin_n"] is None or fig["hold_margin_n"] < 0:      # pressed on its stop at the end
        out.append("hold")
    if fig["cycle_time_s"] > bound:
        out.append("cycle time")
    if fig["drift_to_periodic_bar"] is not None and fig["drift_to_periodic_bar"] * 1e5 > spec.max_drift * (1 + 1e-6):
        out.append("periodic")
    return out


def default_templates(params: CylinderParams) -> list:
    """The templates tried when none are named: on a cylinder with cushions the ones that let them
    brake (expand: cut off and let the air expand), without the ones that brake on trapped air
    (the speed rule's, the only ones measured to keep 0.05 m/s over eight cycles from rest,
    though not periodic there, docs/air.md; the position-ended cutoff templates by name); the
    cross-over where the cylinder has the valve."""
    cushioned = params.lc1 > 0 or params.lc2 > 0
    names = ["expand", "expand-push"] if cushioned else ["cutoff-curve-trap", "cutoff-curve"]
    return names + (["crossover"] if params.crossover else [])


def _variants(names, holds):
    """(template, extend hold, retract hold) to try: each template with each pair of ``holds``
    (the retract's written as for the extend stroke and mirrored; default :data:`HOLD_PAIRS`, a
    template with a speed rule :data:`RULE_HOLD_PAIRS`); a template with a speed rule also with
    each of :data:`CURVES` (a fourth entry)."""
    out = []
    for t in names:
        ruled = _ruled(t)
        pairs = list(RULE_HOLD_PAIRS) if ruled and holds is None else _hold_pairs(holds)
        out += [(t, a, b) + ((c,) if ruled else ()) for a, b in pairs for c in (CURVES if ruled else (None,))]
    return out


def _ruled(name: str) -> bool:
    """A template with a speed rule in either direction's program (searched over whole drives)."""
    return template(name).has_rules or template(name, "retract").has_rules


def _hold_pairs(holds) -> list:
    """(extend, retract) holds: every pair of ``holds``, or :data:`HOLD_PAIRS`."""
    return list(HOLD_PAIRS) if holds is None else [(a, b) for a in holds for b in holds]


def _worst_binding(cands) -> str:
    """The constraint that binds most often among candidates (for the message)."""
    from collections import Counter
    n = Counter(b for c in cands for b in c.binds)
    return ", ".join(f"{k} ({v} of {len(cands)})" for k, v in n.most_common()) or "nothing"


def _front(everything, pp) -> list:
    """The trade-off: for each cycle time bound from the fastest drive that meets every other
    constraint up, the least air [NL per cycle]."""
    pts = sorted((c.cycle_time, c.air_kg) for _, c in everything if set(c.binds) <= {"cycle time"})
    out, best = [], math.inf
    for t, a in pts:
        if a < best - 1e-12:
            best = a
            out.append((t, _litres(a, pp)))
    return out
