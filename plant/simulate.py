"""The stroke simulator: event-accurate RK4 and the sampled-controller mode, batched.

Usage::

    from plant import CylinderParams, simulate_stroke
    r = simulate_stroke(CylinderParams(), x1=0.355, x2=0.385)
    r.final_velocity, r.rebound, r.stroke_time

Coordinates and positions are in metres, times in seconds (SI inside, always).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from . import _kernels as K
from .integrate import TABLEAUS, get_tableau
from .layout import AIR, NQ, NSTATE, V, X
from .model import initial_state
from .options import ADAPTIVE_METHODS, DEFAULT_SOLVER, NO_OPTIONS, Solver, StrokeOptions  # noqa: F401
from .params import CylinderParams, ParameterError

__all__ = [
    "DIRECTIONS",
    "SampledController",
    "Trajectory",
    "StrokeResult",
    "StrokeBatch",
    "CycleResult",
    "simulate_stroke",
    "simulate_strokes",
    "simulate_cycle",
    "NORMAL_DENSITY_CONDITIONS",
]

#: Control map of the paper's Fig. 1, per direction: valve signal Y in the phases
#: (acceleration, braking, positioning).
CONTROL_MAP = {"extend": (0, 1, 0), "retract": (1, 0, 1)}
DIRECTIONS = tuple(CONTROL_MAP)

#: Normal litres are counted at the ISO 8778 reference atmosphere (20 °C, 100 kPa).
NORMAL_DENSITY_CONDITIONS = (293.15, 100e3)


@dataclass(frozen=True)
class SampledController:
    """A controller that decides only at scan instants.

    period: scan period [s]; delay: from the scan start until the valve sees the decision [s];
    position_resolution: the controller sees x rounded to this [m] (0: exact), e.g. the
    resolution of the position signal on the bus.
    """

    period: float
    delay: float = 0.0
    position_resolution: float = 0.0
    #: dead-time compensation as the controller node's --compensate does it: it reads x and v at
    #: the wire's resolution (position_resolution is then the DBC's), predicts each crossing and
    #: places a timestamped edge early by ``latency`` (default: ``delay``) and the valve's dead
    #: time as its data sheet gives it (``tau_on``/``tau_off``, default: the cylinder's)
    compensate: bool = False
    latency: float | None = None
    tau_on: float | None = None
    tau_off: float | None = None

    def comp_vector(self, params) -> np.ndarray:
        """The kernel's ``comp`` argument for a cylinder."""
        if not self.compensate:
            return np.zeros(K.NCOMP)
        return np.array([1.0, self.delay if self.latency is None else self.latency,
                         params.tau_on if self.tau_on is None else self.tau_on,
                         params.tau_off if self.tau_off is None else self.tau_off, float(params.valve)])

    def __post_init__(self):
        self.validate()          # (frozen, and dataclasses.replace runs this too: an instance is always valid)

    def validate(self) -> "SampledController":
        for name in ("period", "delay", "position_resolution"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float)):
                raise ParameterError(f"{name} must be a number [s or m], got {v!r}")
        if not (math.isfinite(self.period) and 1e-5 <= self.period <= 1.0):
            raise ParameterError(f"scan period must be within 0.01..1000 ms, got {self.period!r} s")
        if not (math.isfinite(self.delay) and 0 <= self.delay <= 1000 * self.period):
            raise ParameterError(f"delay must be in [0, 1000 periods], got {self.delay!r} s")
        if not (math.isfinite(self.position_resolution) and 0 <= self.position_resolution <= 1e-2):
            raise ParameterError(f"position_resolution must be within 0..10 mm, got {self.position_resolution!r} m")
        if not isinstance(self.compensate, bool):
            raise ParameterError(f"compensate must be true or false, got {self.compensate!r}")
        for name in ("latency", "tau_on", "tau_off"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool)
                                      and math.isfinite(v) and 0 <= v <= 0.2):
                raise ParameterError(f"{name} must be within 0..200 ms, got {v!r} s")
        return self


@dataclass
class Trajectory:
    """Recorded samples: time [s], state rows (see :mod:`plant.model`), valve signal."""

    t: np.ndarray
    y: np.ndarray  # (NSTATE, n)
    Y: np.ndarray

    def __getattr__(self, name):
        from .model import STATE_NAMES
        if name in STATE_NAMES:
            return self.y[STATE_NAMES.index(name)]
        raise AttributeError(name)

    @staticmethod
    def concatenate(parts: Sequence["Trajectory"], offsets: Sequence[float]) -> "Trajectory":
        return Trajectory(
            np.concatenate([p.t + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.y for p in parts], axis=1),
            np.concatenate([p.Y for p in parts]),
        )


def _normal_litres(mass_kg, params: CylinderParams):
    T, p = NORMAL_DENSITY_CONDITIONS
    rho = p / (params.R * T)
    return np.asarray(mass_kg) / rho * 1e3


@dataclass
class StrokeResult:
    """Metrics of one stroke (docs/model.md, 'What is measured on a stroke'), SI units."""

    direction: str
    x1: float
    x2: float
    reached: bool
    final_velocity: float       #: |v| at the end of the stroke [m/s] (nan if not reached)
    rebound: float              #: largest reverse travel during the stroke [m]
    stroke_time: float          #: from the stroke command to the end (or the time limit) [s]
    motion_start_time: float    #: when the piston left its stop [s] (nan if it never did)
    braking_start_time: float   #: first entry into the braking phase [s] (nan if never)
    braking_start_position: float  #: piston position at that instant [m]
    max_speed: float            #: largest |v| [m/s]
    air_supply: float           #: mass taken from the supply [kg]
    air_returned: float         #: mass pushed back into the supply [kg]
    air_vented: float           #: mass vented to the atmosphere [kg]
    air_drawn: float            #: mass drawn in from the atmosphere [kg]
    final_state: np.ndarray
    final_valve: int
    steps: int
    events: int
    impacts: int = 0            #: impacts on either stop until the end of the stroke's window
    max_impact: float = math.nan  #: the largest of them [m/s] (nan: none)
    travel_back: float = 0.0    #: largest travel back from the cap after the arrival [m]
    window: float = math.nan    #: from the stroke's start to the end of its window [s]
    params: CylinderParams = field(repr=False, default_factory=CylinderParams)
    trajectory: Trajectory | None = field(repr=False, default=None)

    @property
    def air_supply_nl(self) -> float:
        """Supply air in normal litres (ISO 8778: 20 °C, 100 kPa)."""
        return float(_normal_litres(self.air_supply, self.params))

    @property
    def air_vented_nl(self) -> float:
        return float(_normal_litres(self.air_vented, self.params))

    @property
    def air_returned_nl(self) -> float:
        return float(_normal_litres(self.air_returned, self.params))

    def to_dict(self, units: str = "si") -> dict:
        """Plain numbers for JSON; ``units='user'`` gives mm, m/s, s and normal litres."""
        mm = 1e3 if units == "user" else 1.0
        suffix = "_mm" if units == "user" else "_m"
        d = {
            "direction": self.direction,
            "x1" + suffix: self.x1 * mm,
            "x2" + suffix: self.x2 * mm,
            "reached": bool(self.reached),
            "final_velocity_m_s": _num(self.final_velocity),
            "rebound" + suffix: _num(self.rebound * mm),
            "stroke_time_s": _num(self.stroke_time),
            "motion_start_time_s": _num(self.motion_start_time),
            "braking_start_time_s": _num(self.braking_start_time),
            "braking_start_position" + suffix: _num(self.braking_start_position * mm),
            "max_speed_m_s": _num(self.max_speed),
            "air_supply_kg": self.air_supply,
            "air_returned_kg": self.air_returned,
            "air_vented_kg": self.air_vented,
            "air_drawn_kg": self.air_drawn,
            "air_supply_nl": self.air_supply_nl,
            "air_returned_nl": self.air_returned_nl,
            "air_vented_nl": self.air_vented_nl,
            "impacts": self.impacts,
            "max_impact_m_s": _num(self.max_impact),
            "travel_back" + suffix: self.travel_back * mm,
            "window_s": _num(self.window),
            "steps": self.steps,
            "events": self.events,
        }
        return d


def _num(v):
    v = float(v)
    return None if math.isnan(v) else v


@dataclass
class StrokeBatch:
    """Metrics of N strokes as arrays (one entry per stroke)."""

    direction: str
    x1: np.ndarray
    x2: np.ndarray
    metrics: np.ndarray        # (N, NMET)
    y0: np.ndarray             # (N, NSTATE)
    y_end: np.ndarray          # (N, NSTATE)
    params: list               # CylinderParams per stroke (shared objects)
    program: object = None     # the plant.program.Program the strokes ran (None: the 4/2's x1, x2)
    coords: np.ndarray | None = None   # (N, ncoords) its coordinates [m]

    def __len__(self) -> int:
        return self.metrics.shape[0]

    @property
    def reached(self) -> np.ndarray:
        return self.metrics[:, K.M_REACHED] > 0.5

    @property
    def final_velocity(self) -> np.ndarray:
        return self.metrics[:, K.M_VFINAL]

    @property
    def rebound(self) -> np.ndarray:
        return self.metrics[:, K.M_REBOUND]

    @property
    def stroke_time(self) -> np.ndarray:
        return self.metrics[:, K.M_TEND]

    @property
    def impacts(self) -> np.ndarray:
        """Impacts on either stop until the end of each stroke's window."""
        return self.metrics[:, K.M_NIMPACT].astype(np.int64)

    @property
    def max_impact(self) -> np.ndarray:
        """The largest impact velocity on either stop until the end of each window [m/s]."""
        v = self.metrics[:, K.M_IMPMAX].copy()
        v[(self.metrics[:, K.M_NIMPACT] < 0.5) & ~self.reached] = np.nan
        return v

    @property
    def travel_back(self) -> np.ndarray:
        """Largest travel back from the cap after the arrival [m]."""
        return self.metrics[:, K.M_BACK]

    @property
    def max_speed(self) -> np.ndarray:
        """The largest |v| of each stroke up to its arrival [m/s]."""
        return self.metrics[:, K.M_VMAX]

    @property
    def window(self) -> np.ndarray:
        """From each stroke's start to the end of its window (the arrival and the hold) [s]."""
        return self.metrics[:, K.M_TWINDOW]

    @property
    def braking_start_time(self) -> np.ndarray:
        t = self.metrics[:, K.M_TBRAKE].copy()
        t[t < 0] = np.nan
        return t

    @property
    def braking_start_position(self) -> np.ndarray:
        return self.metrics[:, K.M_XBRAKE]

    @property
    def switch_speed_after_braking(self) -> np.ndarray:
        """The largest |v| at a switching forward beyond the braking start [m/s]: the braking
        end's, which a sampled controller switches late by this speed times its window (a
        braking end at the stop: the arrival's; a braking start at or past the braking end, an
        empty braking phase: the speed the piston crosses the braking end with all the same; 0
        where the stroke crosses none, as one that turns back before it; nan under a sampled
        controller, which simulates its own lateness)."""
        return self.metrics[:, K.M_VSWITCH]

    @property
    def air(self) -> np.ndarray:
        """(N, 4): supply, returned, vented, drawn [kg]."""
        return self.y_end[:, AIR] - self.y0[:, AIR]

    def __getitem__(self, i: int) -> StrokeResult:
        m = self.metrics[i]
        air = self.air[i]
        t_motion = m[K.M_TMOTION]
        t_brake = m[K.M_TBRAKE]
        return StrokeResult(
            direction=self.direction,
            x1=float(self.x1[i]),
            x2=float(self.x2[i]),
            reached=bool(m[K.M_REACHED] > 0.5),
            final_velocity=float(m[K.M_VFINAL]),
            rebound=float(m[K.M_REBOUND]),
            stroke_time=float(m[K.M_TEND]),
            motion_start_time=float(t_motion) if t_motion >= 0 else math.nan,
            braking_start_time=float(t_brake) if t_brake >= 0 else math.nan,
            braking_start_position=float(m[K.M_XBRAKE]),
            max_speed=float(m[K.M_VMAX]),
            air_supply=float(air[0]),
            air_returned=float(air[1]),
            air_vented=float(air[2]),
            air_drawn=float(air[3]),
            final_state=self.y_end[i].copy(),
            final_valve=int(round(m[K.M_VALVE])),
            steps=int(m[K.M_STEPS]),
            events=int(m[K.M_EVENTS]),
            impacts=int(m[K.M_NIMPACT]),
            max_impact=float(m[K.M_IMPMAX]) if m[K.M_NIMPACT] > 0.5 or m[K.M_REACHED] > 0.5 else math.nan,
            travel_back=float(m[K.M_BACK]),
            window=float(m[K.M_TWINDOW]),
            params=self.params[i],
        )


@dataclass
class CycleResult:
    strokes: list
    trajectory: Trajectory | None
    stroke_offsets: list  # start time of each stroke within the cycle [s]


def _switching(direction: str, params_rows: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """Surfaces (ascending), control map per region, terminal and braking region (the 4/2's
    program, :func:`plant.program.four_two`)."""
    from .program import four_two
    surf, ymap, term, brake, dsign = four_two(direction).maps(params_rows, np.stack([x1, x2], axis=1))
    return surf, ymap, term, brake, dsign, dsign


def _sampled_maps(extend, retract):
    """Valve signal per region, terminal and braking region, and the speed rules per region, for
    both directions' programs (extend, retract), as :func:`plant._kernels.cycle_sampled` takes
    them."""
    maps = [p.maps(np.zeros((1, NQ)), np.zeros((1, p.ncoords))) for p in (extend, retract)]
    return (np.array([m[1] for m in maps], dtype=np.float64), np.array([m[2] for m in maps], dtype=np.int64),
            np.array([m[3] for m in maps], dtype=np.int64),
            np.ascontiguousarray(np.stack([extend.rule_map(), retract.rule_map()])))


def _pair(program):
    """(extend, retract) programs: ``program`` for its direction, its mirror for the other."""
    return (program, program.mirror()) if program.direction == "extend" else (program.mirror(), program)


def _as_param_list(params) -> list:
    if isinstance(params, CylinderParams):
        return [params]
    params = list(params)
    for p in params:
        if not isinstance(p, CylinderParams):
            raise TypeError(f"params must be CylinderParams, got {type(p).__name__}")
    return params


def simulate_strokes(
    params: CylinderParams | Sequence[CylinderParams],
    x1,
    x2,
    direction: str = "extend",
    *,
    solver: Solver = DEFAULT_SOLVER,
    options: StrokeOptions = NO_OPTIONS,
    y0=None,
    controller: SampledController | None = None,
    valve0=None,
    progress: Callable[[int], None] | None = None,
) -> StrokeBatch:
    """Simulate N strokes at once; params, x1, x2 (m) and y0 broadcast against each other.

    Without ``controller`` every switching crossing is located inside the integration step (the
    continuous control map).  With a :class:`SampledController`, decisions are taken only at scan
    instants.  ``valve0`` is the valve signal before the first decision reaches the valve
    (sampled mode; default: the positioning signal of the other direction).  ``solver``
    (:class:`plant.options.Solver`) is how the strokes are integrated: RK4 with a fixed step by
    default, or an adaptive pair (``Solver("dopri5", rtol=1e-8)``, event mode only).  Arrival ends
    a stroke; ``options`` (:class:`plant.options.StrokeOptions`) says what follows it (the hold and
    the latch) and how a stroke may end early (turn_back, impacts_only: adaptive methods).
    ``progress`` is called with the number of strokes finished after each chunk.
    """
    _check_direction(direction)
    _check_values(solver=(solver, Solver), options=(options, StrokeOptions))
    _check_run(controller, options, progress)
    if solver.adaptive:
        if controller is not None:
            raise ParameterError(f"method {solver.method!r} runs the event mode only (no sampled controller): use a "
                                 f"fixed-step method ({', '.join(TABLEAUS)}) with a controller")
        return _simulate_adaptive(params, x1, x2, direction, solver, options, y0=y0, valve0=valve0,
                                  progress=progress)
    plist, Q, x1, x2, Y0 = _prepare(params, x1, x2, direction, y0)
    from .program import four_two
    return _run_fixed(plist, Q, Y0, four_two(direction), np.stack([x1, x2], axis=1), solver, options, controller,
                      valve0, progress)


def _run_fixed(plist, Q, Y0, program, C, solver: Solver, options: StrokeOptions, controller, valve0, progress):
    """A fixed-step batch of ``program`` strokes with coordinates C (n, ncoords), checked: the
    event, timed-valve or sampled driver in chunks; the 4/2's strokes of one cylinder share
    their work."""
    direction = program.direction
    tab = get_tableau(solver.method)
    n = Q.shape[0]
    options.arrays(n)          # each option one value or one a stroke
    one = options.for_fixed_step(solver.method)
    opt = one.rows(n)
    if controller is not None and controller.compensate and (controller.tau_on is None or controller.tau_off is None) \
            and len({(p.tau_on, p.tau_off, p.valve) for p in plist}) > 1:
        raise ParameterError("a compensating controller over cylinders with different valves: give its tau_on and "
                             "tau_off (what it is told), or simulate them apart")
    _check_compensation(controller, program)
    surf, ymap, term, brake, dsign = program.maps(Q, C)
    maps = _Maps(direction, ymap, term, brake, dsign, program)
    v0 = _valve0s(program, valve0, n)
    W = _Work.start(Y0)
    uniq = {p: p for p in plist}.values()     # by value: equal parameter sets are one cylinder
    timed = any(p.valve_timed for p in uniq)
    # (a timed valve's state and the cushions' edges are not in the shared phases' bookkeeping)
    # (nor friction's breakaway events: the shared prefix does not locate them)
    if controller is None and n >= 16 and not timed and program.name == "4/2" and not program.ports \
            and not any(p.lc1 > 0 or p.lc2 > 0 or p.friction for p in uniq):
        done = _share(plist, Q, C[:, 0].copy(), C[:, 1].copy(), maps, solver, one, tab, W)
        if progress is not None and done:
            progress(done)
    run = np.flatnonzero(W.todo)
    for a in range(0, run.size, solver.chunk):
        sl = run[a:a + solver.chunk]
        contiguous = sl.size == 0 or sl[-1] - sl[0] == sl.size - 1
        part = slice(int(sl[0]), int(sl[-1]) + 1) if contiguous else sl
        yw, met = W.Y[part], W.MET[part]
        driver = "sampled" if controller is not None else "timed" if timed else "event"
        _fixed_chunk(driver, part, (Q, surf, maps, v0), (solver, opt, tab), controller, (yw, met, W), plist[0])
        if not contiguous:   # fancy indexing ran on copies
            W.Y[part], W.MET[part] = yw, met
        if progress is not None:
            progress(sl.size)
    ends = _first_last(program, C, plist)
    return StrokeBatch(direction, *ends, W.MET, Y0, W.Y, plist, program=program, coords=C)


def _first_last(program, C, plist):
    """A batch's x1 and x2: the first and last coordinates (a program without any: its stop)."""
    if C.shape[1]:
        return C[:, 0].copy(), C[:, -1].copy()
    stop = np.array([p.x_end if program.direction == "extend" else p.x_start for p in plist], dtype=np.float64)
    return stop, stop.copy()


def _check_compensation(controller, program) -> None:
    """The compensating controller predicts every crossing of a program on the independent ports,
    and the two of a directional valve's three-phase program (the 4/2's)."""
    if controller is not None and controller.compensate and not program.ports and program.ncoords != 2:
        raise ParameterError(f"compensate: on a directional valve the compensating controller runs the 4/2's three "
                             f"phases (its two crossings); program {program.name or program.describe()!r} runs with "
                             "compensate=False")


def _check_rules(program, controller) -> None:
    """A speed rule is decided at the controller's scans, from the kinematics frame's position
    and velocity: a program with one runs under a sampled controller only."""
    if controller is None and program.has_rules:
        raise ParameterError(f"program {program.name or program.describe()!r} has a speed rule, decided at the "
                             "controller's scans: simulate it with a sampled controller (controller="
                             "SampledController(...)); the event mode switches at positions only")


def _simulate_program(params, program, coords, *, solver: Solver, options: StrokeOptions, y0, controller, valve0,
                      progress, tuning: "AdaptiveTuning | None" = None) -> StrokeBatch:
    """:func:`plant.program.simulate_program`: checked, then the fixed-step drivers or the
    adaptive one (``tuning``: its knobs a test compares; None: a program's, every stroke alone)."""
    _check_values(solver=(solver, Solver), options=(options, StrokeOptions))
    _check_run(controller, options, progress)
    plist = _as_param_list(params)
    for p in {p: p for p in plist}.values():
        p.validate()
        program.check_cylinder(p)
    _check_rules(program, controller)
    C = program.rows(_numbers("coords", coords, 2))
    if program.ncoords:
        first, last = C[:, 0], C[:, -1]
    else:             # one phase to the stop: no coordinate (the stop stands in for the checks)
        stop = np.array([p.x_end if program.direction == "extend" else p.x_start for p in plist])
        first = last = stop if stop.size > 1 else np.full(C.shape[0] or 1, stop[0])
        C = np.zeros((first.size, 0))
    plist, Q, _, _, Y0 = _prepare(plist, first, last, program.direction, y0, check=False)
    C = program.coordinates(Q, C)
    if solver.adaptive:
        if controller is not None:
            raise ParameterError(f"method {solver.method!r} runs the event mode only (no sampled controller): use a "
                                 f"fixed-step method ({', '.join(TABLEAUS)}) with a controller")
        return _adaptive_run(plist, Q, Y0, program, C, solver, options, valve0, progress,
                             AdaptiveTuning(share=False) if tuning is None else tuning)
    return _run_fixed(plist, Q, Y0, program, C, solver, options, controller, valve0, progress)


def _program_cycle(params, extend, retract, *, cycles, dwell, settle, solver: Solver, controller, record,
                   first=None):
    """:func:`plant.program.simulate_program_cycle`, checked."""
    from .program import Program
    _check_values(solver=(solver, Solver), params=(params, CylinderParams))
    _check_flag("record", record)
    if controller is not None and not isinstance(controller, SampledController):
        raise ParameterError(f"controller must be a plant.SampledController or None, got {controller!r}")
    params.validate()
    Q = params.to_vector()[None, :]
    for name, pair in (("extend", extend), ("retract", retract)):
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and isinstance(pair[0], Program)):
            raise ParameterError(f"{name} must be (Program, coordinates), got {pair!r}")
        if pair[0].direction != name:
            raise ParameterError(f"the {name} program is written for {pair[0].direction!r}")
        pair[0].check_cylinder(params)
        _check_rules(pair[0], controller)
        pair[0].coordinates(Q, pair[1])
    if first is not None:            # the first stroke's own coordinates (the extend from rest)
        if not (isinstance(first, (list, tuple, np.ndarray)) and np.ndim(np.asarray(first, dtype=object)) == 1) \
                or any(isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating))
                       for v in first):
            raise ParameterError(f"first (the first stroke's coordinates, from rest) must be one row of positions "
                                 f"[m], got {first!r}")
        try:
            extend[0].coordinates(Q, first)
        except ParameterError as e:
            raise ParameterError(f"first (the first stroke's coordinates, from rest): {e}") from None
    if isinstance(cycles, bool) or not isinstance(cycles, int) or not 1 <= cycles <= 10_000:
        raise ParameterError(f"cycles must be a whole number in 1..10000, got {cycles!r}")
    for name, v in (("dwell", dwell), ("settle", settle)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 <= v <= 600):
            raise ParameterError(f"{name} must be within 0..600 s, got {v!r}")
    y = initial_state(params, "extend")
    plan = [tuple(extend), tuple(retract)] * cycles
    if first is not None:
        plan[0] = (extend[0], first)
    if controller is not None:
        scans = int(round(dwell / controller.period))
        return _run_sampled(params, y, plan, scans, controller, float(retract[0].hold), solver, settle, record)
    if record:
        raise ParameterError("record: a program's cycle records under a sampled controller only (give one, or "
                             "record=False)")
    strokes, offsets, t = [], [], 0.0
    for i, (prog, c) in enumerate(plan):
        hold = dwell if i + 1 < len(plan) else settle
        # the valve starts in the hold the stroke before left (from rest: the retract's, as the
        # sampled cycle's); the program's mirror's hold is another where the retract is its own
        before = (retract if i % 2 == 0 else extend)[0].hold
        r = _simulate_program(params, prog, c, solver=solver, options=StrokeOptions(hold=hold), y0=y,
                              controller=None, valve0=float(before), progress=None)[0]
        strokes.append(r)
        offsets.append(t)
        if not r.reached:
            break
        t += r.window
        y = r.final_state.copy()
    return CycleResult(strokes, None, offsets)


def _fixed_chunk(driver, part, batch, how, controller, out, first_params) -> None:
    """One chunk ``part`` of a fixed-step batch through its driver (``"event"``, ``"timed"`` or
    ``"sampled"``): ``batch = (Q, surf, maps, v0)``, ``how = (solver, the options' rows, tableau)``, the
    results into ``out = (Y, MET, work)`` (the chunk's rows of the states and metrics)."""
    Q, surf, maps, v0 = batch
    solver, opt, tab = how
    yw, met, W = out
    if driver == "timed":
        K.batch_timed(yw, Q[part], surf[part], maps.ymap, maps.term_region, maps.brake_region, maps.dsign, solver.h,
                      solver.t_max, opt[part], v0[part].copy(), tab.A, tab.b, met)
    elif driver == "event":
        K.batch_event(yw, Q[part], surf[part], maps.ymap, maps.term_region, maps.brake_region, maps.dsign, solver.h,
                      solver.t_max, opt[part], tab.A, tab.b, met, W.T0[part], W.TRK0[part], W.RS0[part])
    else:
        d = DIRECTIONS.index(maps.direction)
        surf2 = np.zeros((yw.shape[0], 2, surf.shape[1]))
        surf2[:, d] = surf[part]
        ym2, term2, brake2, rule2 = _sampled_maps(*_pair(maps.program))
        K.batch_sampled(yw, Q[part], surf2, ym2, term2, brake2, rule2, d, opt[part],
                        controller.period, controller.delay, controller.position_resolution,
                        v0[part].copy(), solver.h, solver.t_max, tab.A, tab.b, met, yw,
                        controller.comp_vector(first_params))


@dataclass(frozen=True)
class _Maps:
    """A direction's control map as the kernels take it."""

    direction: str
    ymap: np.ndarray
    term_region: int
    brake_region: int
    dsign: float
    program: object = None     #: the plant.program.Program it is the map of


@dataclass
class _Work:
    """A batch's working state: the states, metrics and resume records the drivers fill, and which
    strokes still need a run of their own."""

    Y: np.ndarray
    MET: np.ndarray
    T0: np.ndarray
    TRK0: np.ndarray
    RS0: np.ndarray
    todo: np.ndarray

    @classmethod
    def start(cls, Y0) -> "_Work":
        n = Y0.shape[0]
        return cls(Y0.copy(), np.zeros((n, K.NMET)), np.zeros(n), np.zeros((n, K.NTRACK)),
                   np.zeros((n, K.NRESUME)), np.ones(n, dtype=bool))


def _check_direction(direction) -> None:
    if not isinstance(direction, str) or direction not in CONTROL_MAP:
        raise ParameterError(f"direction must be one of {DIRECTIONS}, got {direction!r}")


def _check_run(controller, options, progress) -> None:
    """The controller a SampledController (or None), no latch with one (its own scan is its
    latch: the event mode's option), the progress callable (or None)."""
    if controller is not None and not isinstance(controller, SampledController):
        raise ParameterError(f"controller must be a plant.SampledController or None, got {controller!r}")
    if controller is not None and np.any(np.asarray(options.latch) != 0.0):
        raise ParameterError("latch is the event mode's (a controller switching at scan instants sees the arrival "
                             "at its next scan by itself): give it without a controller, or 0")
    if progress is not None and not callable(progress):
        raise ParameterError(f"progress must be a callable or None, got {progress!r}")


def _check_values(**given) -> None:
    """Each keyword's value an instance of its class, or a ParameterError naming it."""
    for name, (v, cls) in given.items():
        if not isinstance(v, cls):
            raise ParameterError(f"{name} must be a {cls.__module__}.{cls.__name__}, got {v!r}")


def _valve0s(program, valve0, n) -> np.ndarray:
    """The valve signal before each stroke's first decision (default: the hold of the program of
    the other direction): a spool position 0..1, or a state code of the independent ports, one
    value or one a stroke (``program`` a direction: the 4/2's)."""
    from .program import Program, four_two
    if not isinstance(program, Program):
        program = four_two(program)
    if valve0 is None:
        return np.full(n, float(program.mirror().hold))
    if isinstance(valve0, (bool, np.bool_)):
        raise ParameterError(f"valve0 must be a number (a spool position or a port state code), got {valve0!r}")
    v = _numbers("valve0", valve0, 1).reshape(-1)
    if program.ports:
        from dbc.valves import port_state
        ok = v.size in (1, n) and np.all(v == np.round(v))
        if ok:
            for c in np.unique(v):
                port_state(int(c), "valve0")
    else:
        ok = v.size in (1, n) and np.all((v >= 0.0) & (v <= 1.0))
    if not ok:
        what = "a state code of the independent ports" if program.ports else "within 0..1 (the valve's position)"
        raise ParameterError(f"valve0 must be {what}, one value or one for each of the {n} strokes, got {valve0!r}")
    return np.broadcast_to(v, (n,)).copy()


def _numbers(name, v, ndim_max) -> np.ndarray:
    """``v`` as a float array of at most ``ndim_max`` dimensions, finite, or a ParameterError."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be numbers, got {v!r}") from None
    if isinstance(v, (str, bytes)) or a.ndim > ndim_max or not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} must be finite numbers (at most {ndim_max}-d), got {v!r}")
    return a


def _positions(name, v) -> np.ndarray:
    """A coordinate: one position [m] or one a stroke."""
    return _numbers(name, v, 32).reshape(-1)


def _share(plist, Q, x1, x2, maps, solver, one, tab, W) -> int:
    """Strokes of one cylinder (equal parameters, whichever objects hold them) from one starting
    state share work: the acceleration prefix, then the braking branches.  Returns how many
    strokes were finished without a run of their own."""
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(plist):
        groups.setdefault((p, W.Y[i].tobytes()), []).append(i)
    shared = [np.asarray(idx) for idx in groups.values() if len(idx) >= 4]
    for sel in shared:
        _share_prefix(plist[sel[0]], W.Y[sel[0]].copy(), x1, x2, sel, maps, solver, tab, W)
    return _share_branches(shared, Q, x1, x2, maps, solver, one, tab, W)


def _prepare(params, x1, x2, direction, y0, check: bool = True):
    """Parameters, coordinates and start states of a batch, broadcast and checked:
    (plist, Q, x1, x2, Y0) with n rows each."""
    plist = _as_param_list(params)
    for p in {p: p for p in plist}.values():
        p.validate()
    x1, x2 = _positions("x1", x1), _positions("x2", x2)
    y0_arr = None if y0 is None else _numbers("y0", y0, 2)
    if y0_arr is not None and (y0_arr.ndim == 0 or y0_arr.shape[-1] != NSTATE):
        raise ParameterError(f"y0 must have {NSTATE} entries per stroke, got shape {y0_arr.shape}")
    sizes = {"x1": x1.size, "x2": x2.size, "params": len(plist)} | ({} if y0_arr is None or y0_arr.ndim == 1
                                                                    else {"y0": y0_arr.shape[0]})
    if 0 in sizes.values():
        raise ParameterError("no strokes: x1, x2 and params each need one value at least, got "
                             + ", ".join(f"{k} {v}" for k, v in sizes.items()))
    n = max(sizes.values())
    if any(v not in (1, n) for v in sizes.values()):
        raise ParameterError("x1, x2, params and y0 take one value or one a stroke: got "
                             + ", ".join(f"{k} {v}" for k, v in sizes.items()))
    if len(plist) == 1:
        plist = plist * n
    vec = {p: None for p in plist}          # by value: each cylinder's vector made once
    for p in vec:
        vec[p] = p.to_vector()
    Q = np.array([vec[p] for p in plist]).reshape(n, NQ)
    x1 = np.broadcast_to(x1.reshape(-1), (n,)).copy()
    x2 = np.broadcast_to(x2.reshape(-1), (n,)).copy()
    if check:          # (a program checks its own coordinates)
        _validate_coordinates(direction, Q, x1, x2)
    if y0_arr is None:
        uniq = {p: initial_state(p, direction) for p in vec}
        Y0 = np.array([uniq[p] for p in plist]).reshape(n, NSTATE)
    else:
        if y0_arr.shape[-1] != NSTATE:
            raise ParameterError(f"y0 must have {NSTATE} entries per stroke, got shape {y0_arr.shape}")
        Y0 = np.ascontiguousarray(np.broadcast_to(y0_arr, (n, NSTATE))).copy()
        _validate_states(Y0, Q)
    return plist, Q, x1, x2, Y0


@dataclass(frozen=True)
class AdaptiveTuning:
    """The adaptive kernel's knobs a test compares: ``hold_band``, the equilibrium band of the hold
    after the arrival (default ``plant._adaptive.HOLD_EQUILIBRIUM``; a test compares it with the
    stroke's tight one); ``hold_held`` False: no chamber held at its reservoir in the hold
    (plant._adaptive.hold_chambers); ``stroke_held`` False: none held in the stroke either
    (plant._adaptive.stroke_held); ``share`` False: every stroke runs alone."""

    hold_band: float | None = None
    hold_held: bool = True
    stroke_held: bool = True
    share: bool = True


def _simulate_adaptive(params, x1, x2, direction, solver: Solver, options: StrokeOptions, *, y0=None, valve0=None,
                       progress=None, tuning: AdaptiveTuning = AdaptiveTuning()) -> StrokeBatch:
    """:func:`simulate_strokes` with an adaptive method (plant._adaptive), one kernel for every
    valve.  Strokes of one cylinder (by value) from one start state share their steps up to
    where their switching surfaces part (``tuning.share``; the same bits either way: the kernel's
    comment)."""
    from .program import four_two
    plist, Q, x1, x2, Y0 = _prepare(params, x1, x2, direction, y0)
    return _adaptive_run(plist, Q, Y0, four_two(direction), np.stack([x1, x2], axis=1), solver, options, valve0,
                         progress, tuning)


def _adaptive_run(plist, Q, Y0, program, C, solver: Solver, options: StrokeOptions, valve0, progress,
                  tuning: AdaptiveTuning) -> StrokeBatch:
    from . import _adaptive as AD
    tab, E = AD.METHODS[solver.method]
    n = Q.shape[0]
    surf, ymap, term_region, brake_region, dsign = program.maps(Q, C)
    v0 = _valve0s(program, valve0, n)
    timed = np.array([p.valve_timed for p in plist], dtype=np.bool_).reshape(n)
    OPT = options.rows(n)
    x1 = C[:, 0] if C.shape[1] else np.zeros(n)
    gstart, gidx = _stroke_groups(plist, Y0, v0, x1, dsign, tuning.share)
    MET = np.zeros((n, K.NMET))
    Yw = Y0.copy()
    band = AD.HOLD_EQUILIBRIUM if tuning.hold_band is None else float(tuning.hold_band)
    g0 = 0
    while g0 < gstart.size - 1:
        g1 = int(np.searchsorted(gstart, gstart[g0] + solver.chunk, side="left"))
        g1 = min(max(g1, g0 + 1), gstart.size - 1)
        AD.batch_adaptive(Yw, Q, surf, ymap, term_region, brake_region, dsign, solver.rtol, solver.t_max, OPT, v0,
                          timed, tab.A, tab.b, E, MET, band, bool(tuning.hold_held), gstart[g0:g1 + 1], gidx,
                          bool(tuning.stroke_held))
        if progress is not None:
            progress(int(gstart[g1] - gstart[g0]))
        g0 = g1
    return StrokeBatch(program.direction, *_first_last(program, C, plist), MET, Y0, Yw, plist, program=program,
                       coords=C)


def _stroke_groups(plist, Y0, v0, x1, dsign, share):
    """The adaptive kernel's groups: (GSTART, GIDX), the strokes of one cylinder (by value), start
    state and first valve position together, the one that switches last (furthest along its
    direction) first: it leads, and the others part from it one by one.  Groups in order of
    their first stroke; ``share`` False: every stroke alone."""
    n = len(plist)
    if not share or n < 2:
        return np.arange(n + 1, dtype=np.int64), np.arange(n, dtype=np.int64)
    groups: dict = {}
    for i, p in enumerate(plist):
        groups.setdefault((p, Y0[i].tobytes(), float(v0[i])), []).append(i)
    gidx, gstart = [], [0]
    for idx in groups.values():
        lead = max(idx, key=lambda i: (dsign * x1[i], -i))
        gidx.append(lead)
        gidx.extend(i for i in idx if i != lead)
        gstart.append(len(gidx))
    return np.asarray(gstart, dtype=np.int64), np.asarray(gidx, dtype=np.int64)


def _default_valve0(direction: str) -> float:
    """The valve before a stroke: the positioning signal of the other direction."""
    return CONTROL_MAP["retract" if direction == "extend" else "extend"][2]


def _brake_nonempty(direction, x1, x2):
    return x2 > x1 if direction == "extend" else x2 < x1


def _share_prefix(params, y0, x1, x2, sel, maps: _Maps, solver: Solver, tab, W: _Work):
    """Strokes of one cylinder (one parameter object, one starting state ``y0``) are identical until their braking start:
    integrate that acceleration phase once and start each stroke ``sel`` at its own x1 (the same
    numbers, steps and events included; less work)."""
    uniq, inverse = np.unique(x1[sel], return_inverse=True)
    dsign = maps.dsign
    order = uniq if dsign > 0 else uniq[::-1]
    m = order.shape[0]
    OUT = np.zeros((m, NSTATE))
    TOUT = np.zeros(m)
    TRK = np.zeros((m, K.NTRACK))
    RS = np.zeros((m, K.NRESUME))
    OK = np.zeros(m, dtype=np.bool_)
    yacc = float(maps.ymap[0] if dsign > 0 else maps.ymap[3])
    K.prefix_states(y0.copy(), params.to_vector(), yacc, order, dsign, maps.brake_region,
                    solver.h, solver.t_max, tab.A, tab.b, OUT, TOUT, TRK, RS, OK)
    if dsign < 0:
        OUT, TOUT, TRK, RS, OK = OUT[::-1], TOUT[::-1], TRK[::-1], RS[::-1], OK[::-1]
    use = OK[inverse]
    idx, src = sel[use], inverse[use]
    W.Y[idx] = OUT[src]
    W.T0[idx] = TOUT[src]
    W.TRK0[idx] = TRK[src]
    W.RS0[idx] = RS[src]
    # the braking start time, where this stroke has a braking region at all
    brake = (W.RS0[idx, K.RS_ON] == 1.0) & _brake_nonempty(maps.direction, x1[idx], x2[idx])
    W.RS0[idx[brake], K.RS_TBRAKE] = W.T0[idx[brake]]
    W.RS0[idx[brake], K.RS_XBRAKE] = x1[idx[brake]]


def _share_branches(groups, Q, x1, x2, maps: _Maps, solver: Solver, one: StrokeOptions, tab, W: _Work) -> int:
    """Strokes of one cylinder with the same braking start are identical until the first time
    the piston reaches their braking end.  Run one parent per such family, braking to the end
    of the stroke, that hands each member its state there; members whose braking end the
    parent never reaches (the piston turns back and oscillates, say) are the parent, so they
    take its results without a run.  Returns how many strokes were finished that way."""
    direction = maps.direction
    fams = []
    for sel in groups:
        q = Q[sel[0]]
        x_lo, x_hi = q[10], q[12] - q[10]
        a, b = x1[sel], x2[sel]
        inside = ((b > a) & (b < x_hi)) if direction == "extend" else ((b < a) & (b > x_lo))
        if not np.any(inside):
            continue
        for u in np.unique(a[inside]):
            members = sel[inside & (a == u)]
            if members.size < 2:
                continue
            end = sel[(a == u) & (b == (x_hi if direction == "extend" else x_lo))]
            ws = np.unique(x2[members])
            if direction != "extend":
                ws = ws[::-1]
            surf = [u, x_hi, x_hi] if direction == "extend" else [x_lo, x_lo, u]
            fams.append((members, end, ws, surf))
    if not fams:
        return 0
    P = len(fams)
    mw = max(f[2].size for f in fams)
    tmpl = np.array([f[0][0] for f in fams])
    Yp = W.Y[tmpl].copy()
    METp = np.zeros((P, K.NMET))
    NW = np.array([f[2].size for f in fams], dtype=np.int64)
    WATCH = np.zeros((P, mw))
    for i, f in enumerate(fams):
        WATCH[i, :f[2].size] = f[2]
    WY = np.zeros((P, mw, NSTATE))
    WT = np.zeros((P, mw))
    WTRK = np.zeros((P, mw, K.NTRACK))
    WRS = np.zeros((P, mw, K.NRESUME))
    K.batch_branches(Yp, Q[tmpl], np.array([f[3] for f in fams], dtype=np.float64), maps.ymap, maps.term_region,
                     maps.brake_region, maps.dsign, solver.h, solver.t_max, one.rows(P), tab.A, tab.b, METp,
                     W.T0[tmpl].copy(), W.TRK0[tmpl].copy(), W.RS0[tmpl].copy(), NW, WATCH, WY, WT, WTRK, WRS)
    done = 0
    for i, (members, end, ws, _) in enumerate(fams):
        j = np.searchsorted(ws, x2[members]) if direction == "extend" \
            else ws.size - 1 - np.searchsorted(ws[::-1], x2[members])
        hit = WRS[i, j, K.RS_ON] == 1.0
        go = members[hit]
        W.Y[go], W.T0[go], W.TRK0[go], W.RS0[go] = WY[i, j[hit]], WT[i, j[hit]], WTRK[i, j[hit]], WRS[i, j[hit]]
        same = np.concatenate([members[~hit], end])
        W.MET[same] = METp[i]
        W.Y[same] = Yp[i]
        W.todo[same] = False
        done += same.size
    return done


def _validate_coordinates(direction, Q, x1, x2):
    x_lo = Q[:, 10]
    x_hi = Q[:, 12] - Q[:, 10]
    tol = 1e-12
    bad = ~np.isfinite(x1) | ~np.isfinite(x2) | (x1 < x_lo - tol) | (x1 > x_hi + tol) \
        | (x2 < x_lo - tol) | (x2 > x_hi + tol)
    bad |= (x1 > x2) if direction == "extend" else (x1 < x2)
    if np.any(bad):
        i = int(np.argmax(bad))
        p = CylinderParams(*Q[i, :15])   # the paper's fields lead the vector
        p.validate_coordinates(direction, float(x1[i]), float(x2[i]))
        raise ParameterError(f"{direction} coordinates of stroke {i} are invalid")  # pragma: no cover


def _validate_states(Y0, Q):
    x_lo = Q[:, 10]
    x_hi = Q[:, 12] - Q[:, 10]
    names = ("p1", "T1", "p2", "T2")
    for j, name in enumerate(names):
        col = Y0[:, j]
        if np.any(~np.isfinite(col) | (col <= 0)):
            raise ParameterError(f"initial {name} must be finite and > 0")
    x = Y0[:, X]
    if np.any(~np.isfinite(x) | (x < x_lo - 1e-12) | (x > x_hi + 1e-12)):
        raise ParameterError("initial position x is outside the stroke")
    if np.any(~np.isfinite(Y0[:, V]) | (np.abs(Y0[:, V]) > 100.0)):
        raise ParameterError("initial velocity v must be finite and within 100 m/s")
    if np.any(~np.isfinite(Y0[:, V + 1:])):
        raise ParameterError("initial air counts (y0[6:]) must be finite")


def simulate_stroke(
    params: CylinderParams = CylinderParams(),
    x1: float = 0.355,
    x2: float = 0.385,
    direction: str = "extend",
    *,
    solver: Solver = DEFAULT_SOLVER,
    options: StrokeOptions = NO_OPTIONS,
    y0=None,
    controller: SampledController | None = None,
    valve0=None,
    record: bool = True,
) -> StrokeResult:
    """Simulate one stroke (one cylinder, one x1, one x2; :func:`simulate_strokes` takes many);
    with ``record`` the result carries every step in ``trajectory`` (a fixed-step method only:
    an adaptive solver needs ``record=False``).

    Arrival ends the stroke; for ``options.hold`` seconds after it the positioning signal is held
    and every impact on either stop is counted (``impacts``, ``max_impact``, ``travel_back``)."""
    _check_one_stroke(params, x1, x2, record)
    if not record:
        return simulate_strokes(params, x1, x2, direction, solver=solver, options=options, y0=y0,
                                controller=controller, valve0=valve0)[0]
    _check_direction(direction)
    _check_run(controller, options, None)
    _check_values(solver=(solver, Solver), options=(options, StrokeOptions))
    if solver.adaptive:
        raise ParameterError(f"a recorded stroke runs a fixed-step method ({', '.join(TABLEAUS)}), not "
                             f"{solver.method!r}: record=False for the adaptive one")
    options.arrays(1)
    one = options.for_fixed_step(solver.method)
    tab = get_tableau(solver.method)
    params.validate()
    Q = params.to_vector()[None, :]
    x1a = np.array([float(x1)])
    x2a = np.array([float(x2)])
    _validate_coordinates(direction, Q, x1a, x2a)
    y_start = initial_state(params, direction) if y0 is None else np.asarray(y0, dtype=np.float64).copy()
    if y0 is not None:
        _validate_states(y_start[None, :], Q)
    y = y_start.copy()
    if controller is not None:
        c = _run_sampled(params, y, [(direction, x1, x2)], 0, controller,
                         float(_default_valve0(direction) if valve0 is None else valve0), solver, one.hold, True)
        return c.strokes[0]
    h, t_max = solver.h, solver.t_max
    surf, ymap, term_region, brake_region, dsign, _ = _switching(direction, Q, x1a, x2a)
    met = np.zeros(K.NMET)
    nrec = 2 * int(t_max / h) + 2 * int(one.hold / h) + 1000  # a row per step and per located crossing
    rec = np.empty((nrec, K.RECW))
    if params.valve_timed:
        K.stroke_timed(y, Q[0], np.ascontiguousarray(surf[0]), ymap, term_region, brake_region, dsign, h,
                       t_max, one.hold, one.latch, float(_default_valve0(direction) if valve0 is None else valve0),
                       tab.A, tab.b, rec, met)
    else:
        K.stroke_event(y, Q[0], np.ascontiguousarray(surf[0]), ymap, term_region, brake_region,
                       dsign, h, t_max, one.hold, one.latch, tab.A, tab.b, rec, met, 0.0, np.zeros(K.NTRACK),
                       np.zeros(K.NRESUME), *K.no_watch())
    n = int(met[K.M_NREC])
    traj = Trajectory(rec[:n, 0].copy(), rec[:n, 1:1 + NSTATE].T.copy(), rec[:n, NSTATE + 1].copy())
    r = StrokeBatch(direction, x1a, x2a, met[None, :], y_start[None, :], y[None, :], [params])[0]
    r.trajectory = traj
    return r


def _check_one_stroke(params, x1, x2, record) -> None:
    """simulate_stroke's one cylinder, one x1 and one x2 (numbers), ``record`` True or False."""
    if not isinstance(params, CylinderParams):
        raise ParameterError(f"params must be one plant.CylinderParams (simulate_strokes takes several), got "
                             f"{type(params).__name__}")
    for name, v in (("x1", x1), ("x2", x2)):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v):
            raise ParameterError(f"{name} must be finite, one position [m] (simulate_strokes takes several), "
                                 f"got {v!r}")
    _check_flag("record", record)


def _check_flag(name, v) -> None:
    if not isinstance(v, (bool, np.bool_)):
        raise ParameterError(f"{name} must be True or False, got {v!r}")


def _padded(pr, c: np.ndarray, k: int):
    """(program, coordinates) with ``k`` phases: the first phase repeated in front, over nothing
    (at its first coordinate; a program without any: at the stop it runs to)."""
    from dataclasses import replace as _replace
    extra = k - len(pr.states)
    if extra <= 0:
        return pr, c
    if not pr.ports:
        raise ParameterError("the programs of a cycle on a directional valve must have as many phases each")
    if not c.size:
        raise ParameterError("a program of one phase cannot run in a cycle with programs of more (no coordinate to "
                             "repeat)")
    rules = () if not pr.rules else (pr.rules[0],) * extra + tuple(pr.rules)
    padded = _replace(pr, states=(pr.states[0],) * extra + tuple(pr.states), brake=pr.brake + extra, rules=rules)
    return padded, np.concatenate([np.repeat(c[:1], extra), c])


def _run_sampled(params, y, strokes, dwell_scans, controller, valve0, solver: Solver, hold, record):
    """Strokes in turn under a sampled controller on one scan grid: the controller program of the
    controller node, run by :func:`plant._kernels.cycle_sampled`.  ``strokes`` are (direction, x1,
    x2) of the 4/2 or (Program, coordinates); the first two give the two directions' maps."""
    from .program import Program, four_two
    if solver.adaptive:
        raise ParameterError(f"method {solver.method!r} runs the event mode only (no sampled controller): use a "
                             f"fixed-step method ({', '.join(TABLEAUS)}) with a controller")
    plan = [(st[0], np.asarray(st[1], dtype=np.float64).reshape(-1)) if isinstance(st[0], Program)
            else (four_two(st[0]), np.array([float(st[1]), float(st[2])])) for st in strokes]
    tab = get_tableau(solver.method)
    h, t_max = solver.h, solver.t_max
    Q = params.to_vector()[None, :]
    given = plan
    # the kernel's map holds as many phases a direction: a program with fewer runs its first phase
    # again over nothing (its first coordinate repeated), the same valve signal at every position
    k = max(len(pr.states) for pr, _ in plan)
    plan = [_padded(pr, c, k) for pr, c in plan]
    for pr, _ in plan:
        _check_compensation(controller, pr)
    surf2 = np.zeros((1, 2, k))
    maps2 = {}
    # each direction's surfaces: those of its strokes after the first (a cycle's first stroke,
    # from rest, may have coordinates of its own: surf0), or the first's where there are none
    for pr, c in plan[:3]:
        d = DIRECTIONS.index(pr.direction)
        surf2[0, d] = pr.maps(Q, pr.coordinates(Q, c))[0][0]
        maps2[d] = pr
    surf0 = plan[0][0].maps(Q, plan[0][0].coordinates(Q, plan[0][1]))[0][0]
    ymap, term, brake, rule = _sampled_maps(maps2.get(0) or maps2[1].mirror(), maps2.get(1) or maps2[0].mirror())
    ns = len(plan)
    met = np.zeros((ns, K.NMET))
    y0s = np.zeros((ns, NSTATE))
    yends = np.zeros((ns, NSTATE))
    if record:
        per = math.ceil(controller.period / h - 1e-9) * (2 if controller.delay > 0 else 1)
        span = ns * t_max + hold + (ns - 1) * dwell_scans * controller.period
        rec = np.empty((int((span / controller.period + 2) * per) + 1000, K.RECW))
    else:
        rec = np.empty((0, K.RECW))
    first = DIRECTIONS.index(plan[0][0].direction)
    done = K.cycle_sampled(y, Q[0], surf2[0], surf0, ymap, term, brake, rule, first, ns, int(dwell_scans), hold,
                           controller.period, controller.delay, controller.position_resolution, valve0, h,
                           t_max, tab.A, tab.b, rec, met, y0s, yends, controller.comp_vector(params))
    nrec = int(met[done - 1, K.M_NREC])
    traj = None
    if record:
        traj = Trajectory(rec[:nrec, 0].copy(), rec[:nrec, 1:1 + NSTATE].T.copy(), rec[:nrec, NSTATE + 1].copy())
    out, offsets, t = [], [], 0.0
    for i in range(done):
        pr, c = given[i]
        r = StrokeBatch(pr.direction, c[:1].copy(), c[-1:].copy(), met[i:i + 1], y0s[i:i + 1], yends[i:i + 1],
                        [params], program=pr, coords=c[None, :])[0]
        if traj is not None:
            lo, hi = t, t + r.window
            sel = (traj.t >= lo - 1e-12) & (traj.t <= hi + 1e-12)
            r.trajectory = Trajectory(traj.t[sel] - lo, traj.y[:, sel], traj.Y[sel])
        out.append(r)
        offsets.append(t)
        t += r.window
    return CycleResult(out, traj, offsets)


def simulate_cycle(
    params: CylinderParams = CylinderParams(),
    extend: tuple[float, float] = (0.355, 0.385),
    retract: tuple[float, float] | None = None,
    *,
    cycles: int = 1,
    dwell: float = 0.5,
    settle: float = 0.5,
    solver: Solver = DEFAULT_SOLVER,
    controller: SampledController | None = None,
    record: bool = True,
) -> CycleResult:
    """Extend, dwell, retract, dwell, ... ``cycles`` times; each stroke starts from the state the
    previous one ended in.  ``retract`` defaults to the mirror image of ``extend``.

    Arrival ends a stroke: through the dwell after it (``settle`` seconds after the last one)
    the positioning signal is held, and every impact on either stop until the next stroke
    begins belongs to the stroke.  With a :class:`SampledController` the whole cycle runs on one
    scan grid with the controller node's program (the dwell counted in scans, as the controller
    counts it), so that a lockstep bench run equals it bit for bit.  ``solver`` as
    :func:`simulate_strokes` takes it: an adaptive method without a controller and with
    ``record=False`` only."""
    _check_values(solver=(solver, Solver), params=(params, CylinderParams))
    _check_flag("record", record)
    if controller is not None and not isinstance(controller, SampledController):
        raise ParameterError(f"controller must be a plant.SampledController or None, got {controller!r}")
    for name, pair in (("extend", extend), ("retract", retract)):
        if pair is not None and not (isinstance(pair, (tuple, list)) and len(pair) == 2 and all(
                isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                for v in pair)):
            raise ParameterError(f"{name} must be a pair (x1, x2) of positions [m], got {pair!r}")
    params.validate()
    if isinstance(cycles, bool) or not isinstance(cycles, int) or not 1 <= cycles <= 10_000:
        raise ParameterError(f"cycles must be a whole number in 1..10000, got {cycles!r}")
    for name, v in (("dwell", dwell), ("settle", settle)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 <= v <= 600):
            raise ParameterError(f"{name} must be within 0..600 s, got {v!r}")
    if retract is None:
        retract = (params.x_start + params.x_end - extend[0], params.x_start + params.x_end - extend[1])
    params.validate_coordinates("extend", *extend)
    params.validate_coordinates("retract", *retract)
    StrokeOptions(hold=settle)
    y = initial_state(params, "extend")
    plan = [("extend", *extend), ("retract", *retract)] * cycles
    if controller is not None:
        scans = int(round(dwell / controller.period))
        return _run_sampled(params, y, plan, scans, controller, 1.0, solver, settle, record)
    strokes, parts, offsets = [], [], []
    t = 0.0
    for i, (direction, a, b) in enumerate(plan):
        hold = dwell if i + 1 < len(plan) else settle
        r = simulate_stroke(params, a, b, direction, solver=solver, options=StrokeOptions(hold=hold), y0=y,
                            record=record)
        strokes.append(r)
        offsets.append(t)
        if record:
            parts.append(r.trajectory)
        if not r.reached:
            break
        t += r.window
        y = r.final_state.copy()
    traj = Trajectory.concatenate(parts, offsets) if record else None
    return CycleResult(strokes, traj, offsets)
