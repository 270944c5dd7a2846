"""The switching-coordinate table: generation over a grid of cylinders, the proof that the
controller's lookup is safe between the grid's nodes, the generalised relation, and the files
people and flash tools read (Intel HEX, raw binary, CSV, JSON).

**What an entry is.**  For every grid point and both directions the braking start (braking to
the end of the stroke) is found from the braking distance u (from the end the stroke runs to):

* u_crit, the cliff of docs/model.md: the largest braking distance with which the piston still
  arrives without turning back (it stops short, turns back and hits hard beyond it);
* u_target, the braking distance that gives the target final velocity (just below u_crit);
* the entry u = min(u_target + delta, u_crit - clearance), delta the travel of one scan period
  plus the transport latency at the braking speed: the margin moves the braking start earlier
  so that a controller switching late by up to delta lands near the target, but never closer
  to the cliff than ``cliff_clearance``.  At the paper's cylinder the target lies only
  0.03-0.14 mm above the cliff and delta is 0.4-0.7 mm, so the clearance decides: **switching
  one scan plus the latency late arrives at up to about 0.12 m/s, not at the target**.  The
  table states both figures per entry (on time and at the latest switching) and the largest
  impact of either, including the impacts after the arrival; closing that window is the
  timestamped valve output's job, not the table's.

**Cycles.**  An entry holds for the cycle the table is generated for (``GridSpec.dwell``: the
dwell between strokes, or None for strokes from rest): the braking distance must be safe from
every state a stroke of that cycle starts in (the first extend from rest, the later ones from the
state the retract and the dwell leave; the retract after each of those), so u_crit is the
smallest and u_target the largest over those states.

**Between the nodes.**  The controller interpolates the braking distances trilinearly (see
``firmware_sim.table.CoordinateTable.lookup``).  The cliff is not linear in stroke, mass and
pressure, and no simple transform makes it so (interpolating u, u/L, log u, sqrt u or u/sqrt(m)
all miss the cliff by up to 0.2-0.7 mm on a 50 mm x 50 kg grid), so safety between the nodes is
shown by simulation and enforced by construction: :func:`prove_table` looks up the controller's
own coordinates at every cell's centre and at ``proof_points`` random points per cell and
simulates each of them, from each starting state of the cycle, with the braking start moved a
further ``cliff_clearance`` towards the cliff (it must still arrive without turning back), on
time and at the latest switching.  Where a point fails, the cliff there is located and the
cell's eight nodes are lowered by the deficit (biasing the cell towards its safe side: a
smaller braking distance is always on the safe side of the cliff), and the proof runs again;
no image is written unless every point is safe.  The rounds that look for cells to lower
*screen* (``prove_table(screen=True)``: only the strokes near the cliff and those that lead
from one start state of the cycle to the next); the whole proof runs once they pass, answering
those strokes from the generator's memo.  ``pneumohil table verify --simulate`` repeats
the proof on any image.

**Robust tables.**  With ``GridSpec.uncertainty`` (:class:`tools.robust.UncertaintySet`) every
grid point stands for all the plants of the set (its corners, centre and samples), simulated side
by side in the same batches (plant-major): an entry takes the smallest cliff, the largest target
and the largest late travel over all of them and all the cycle's start states, its figures are
the worst over them, and the proof simulates every point for every plant.  The image records the
set, and :func:`prove_table` reads it back from there.

The whole grid runs batched: every bisection round is one batch over all grid points; with an
engine (:mod:`tools.distribute`) each round is cut into tasks that run here or on a cluster.
"""
from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import math
import time
from dataclasses import dataclass, field

import logging

import numpy as np

from dbc.options import read_input, write_files
from firmware_sim.table import FIG1_MAP, FLASH_ADDRESS, CoordinateTable, TableError, late_window, pack, unpack
from plant import CylinderParams, ParameterError, simulate_strokes
from plant.layout import NMET, NSTATE
from plant.model import initial_state
from plant.simulate import ADAPTIVE_METHODS, StrokeBatch, options_per_stroke
from tools import cliff
from tools.cliff import Braking, Strokes
from tools.guarantee import DEPTHS, LATE_FACTOR, SAFETY, cell_bound, corners_and_midpoints, edge_midpoints, splits
from tools.robust import UncertaintySet

__all__ = ["GridSpec", "TableResult", "generate_table", "prove_table", "falsify_table", "ProofResult", "fit_relation",
           "write_outputs", "read_image", "load_image", "coordinates_for", "GENERATOR"]

log = logging.getLogger(__name__)

GENERATOR = "pneumohil table 2"
#: a cell whose proof fails is lowered by its deficit plus this [m]
CORRECTION_EXTRA = 5e-6

#: the late window of a table made for the compensating controller [s]: its edge is placed at
#: the crossing it predicts from the wire's position (0.01 mm) and velocity, to the microsecond,
#: so it is late by the prediction's error only (tens of microseconds at 0.6 m/s), covered here
#: with a margin; early by less than the clearance's travel, which the proof and the search
#: check (braking the clearance nearer the cliff).  The Monte Carlo of
#: benchmarks/bench_table.py runs the compensating controller itself against the promise.
COMPENSATED_WINDOW = 0.1e-3


@dataclass(frozen=True)
class GridSpec:
    stroke: tuple          #: [m]
    mass: tuple            #: [kg]
    pressure: tuple        #: [Pa]
    load: float = 700.0    #: [N]
    target_velocity: float = 0.03    #: [m/s]
    scan_period: float = 1e-3        #: [s]
    latency: float = 0.2e-3          #: from the scan start to the valve [s]
    cliff_clearance: float = 0.05e-3  #: never closer to the critical braking start than this [m]
    resolution: float = 1e-5         #: of the critical braking start [m]
    #: the operating cycle: the dwell between strokes [s], or None for strokes from rest
    dwell: float | None = 0.3
    #: impacts are counted for this long after an arrival (at least), where no next stroke
    #: begins sooner [s]
    settle: float = 0.5
    proof_points: int = 10           #: random proof points per cell (besides its centre)
    seed: int = 1                    #: of the proof points
    #: a robust table: every entry holds for every plant of this set (tools.robust); None: the
    #: nominal cylinder only
    uncertainty: UncertaintySet | None = None
    #: the stroke kernel: "rk4" (fixed step h = 0.1 ms, the library's default) or "dopri5" (adaptive,
    #: to ``rtol``; ``table generate``'s default: the default grid in 39 s, not 10 minutes)
    method: str = "rk4"
    rtol: float = 1e-8
    #: the promise's limit: no image is made whose every impact is not bounded by this [m/s]
    max_impact: float = 0.15
    #: the bound over each cell (tools.guarantee): the safety factor on the curvature of the
    #: cliff found at the cells' edge midpoints
    safety: float = SAFETY
    #: rounds that split the cells whose bound is above max_impact, and the most nodes they may make
    refine: int = 4
    max_points: int = 1000
    #: strokes of the falsification's searches (tools.falsify); None: FALSIFY_PER_CELL a cell
    budget: int | None = None
    #: made for the compensating controller (timestamped edges, ``firmware --compensate``): it
    #: switches at the predicted crossing, so the late window is COMPENSATED_WINDOW, not one scan
    #: plus the latency; the controller takes such a table only with its compensation on
    compensate: bool = False

    @property
    def late_window(self) -> float:
        """How late after the piston crosses a coordinate the valve may switch [s]: one scan plus
        the latency, or for a compensating controller its residual :data:`COMPENSATED_WINDOW`."""
        return COMPENSATED_WINDOW if self.compensate else self.scan_period + self.latency

    def validate(self) -> "GridSpec":
        for name in ("stroke", "mass", "pressure"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ParameterError(f"{name} grid must be one or more positive values")
            if np.any(np.diff(a) <= 0):
                raise ParameterError(f"{name} grid must be strictly increasing")
        for name in ("target_velocity", "scan_period", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("latency", "cliff_clearance", "settle"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} must be finite and >= 0, got {v!r}")
        if self.dwell is not None and (isinstance(self.dwell, bool) or not (isinstance(self.dwell, (int, float))
                                                                            and math.isfinite(self.dwell)
                                                                            and 0 <= self.dwell <= 60)):
            raise ParameterError(f"dwell must be within 0..60 s (or None: from rest), got {self.dwell!r}")
        if isinstance(self.proof_points, bool) or not (isinstance(self.proof_points, int)
                                                       and 0 <= self.proof_points <= 1000):
            raise ParameterError(f"proof_points must be a whole number in 0..1000, got {self.proof_points!r}")
        if self.method not in ("rk4", "dopri5"):
            raise ParameterError(f"method must be rk4 or dopri5, got {self.method!r}")
        if isinstance(self.rtol, bool) or not (isinstance(self.rtol, (int, float)) and 1e-12 <= self.rtol <= 1e-3):
            raise ParameterError(f"rtol must be within 1e-12..1e-3, got {self.rtol!r}")
        if isinstance(self.max_impact, bool) or not (isinstance(self.max_impact, (int, float))
                                                     and 0 < self.max_impact <= 10):
            raise ParameterError(f"max_impact must be within 0..10 m/s (exclusive of 0), got {self.max_impact!r}")
        if isinstance(self.safety, bool) or not (isinstance(self.safety, (int, float)) and 1 <= self.safety <= 100):
            raise ParameterError(f"safety must be a factor within 1..100, got {self.safety!r}")
        for name, hi in (("refine", 20), ("max_points", 100_000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and 0 <= v <= hi):
                raise ParameterError(f"{name} must be a whole number in 0..{hi}, got {v!r}")
        if not isinstance(self.compensate, bool):
            raise ParameterError(f"compensate must be true or false, got {self.compensate!r}")
        if self.budget is not None and (isinstance(self.budget, bool) or not (isinstance(self.budget, int)
                                                                             and 0 <= self.budget <= 10 ** 8)):
            raise ParameterError(f"budget must be a whole number of strokes in 0..1e8, got {self.budget!r}")
        if self.uncertainty is not None:
            self.uncertainty.validate()
        for p in self.cylinders():
            p.validate()
        return self

    def cylinders(self, base: CylinderParams = CylinderParams()) -> list:
        return [base.replace(L=float(L), m=float(m), pm=float(p), P=float(self.load))
                for L in self.stroke for m in self.mass for p in self.pressure]

    @property
    def shape(self):
        return (len(self.stroke), len(self.mass), len(self.pressure))

    @property
    def cycle(self) -> dict:
        """What the image records of the operating cycle."""
        return {"from_rest": self.dwell is None, "dwell_s": self.dwell}


@dataclass
class TableResult:
    table: CoordinateTable
    spec: GridSpec
    x_critical: np.ndarray     # (nL, nm, np, 2) [m], extend and retract
    x_target: np.ndarray       # (nL, nm, np, 2) [m]: braking start for the target velocity
    v_on_time: np.ndarray      # (nL, nm, np, 2) [m/s]: final velocity switching at the table value
    v_worst: np.ndarray        # (nL, nm, np, 2) [m/s]: switching one scan + latency late
    impact_max: np.ndarray = None  # (nL, nm, np, 2) [m/s]: largest impact, on time or late, after arrival too
    proof: "ProofResult | None" = None
    corrections: int = 0       #: proof rounds that lowered cells
    fit: dict = field(default_factory=dict)
    strokes: int = 0
    seconds: float = 0.0
    proof_seconds: float = 0.0
    grid: "BoundedGrid | None" = None         #: what the bound over the cells settled on
    falsification: object = None              #: tools.falsify.Falsification of the image made


class _Context:
    """How the strokes of the table being made run: the engine (None: one call here, today's
    path) and the kernel (tools.distribute)."""
    engine = None
    method = "rk4"
    rtol = 1e-8
    active = False
    #: strokes already run while this table is made, by value (None: no memo)
    memo = None
    #: strokes answered from the memo
    hits = 0
    #: the exact cliffs found while this table is made: (direction, cylinder, start state,
    #: resolution) -> (u_crit, u_bad); a later search of the same stroke starts there
    cliffs = None


_CTX = _Context()

#: batches of at most this many strokes per row go through the memo: the strokes of a cycle's
#: states, of the entries on time and late, and of the proof, which a correction round, the
#: whole proof after the screening rounds and the cycle's second round ask again (the
#: k-section's strokes, hardly ever asked twice, pass through it only in rounds this small)
MEMO_K = 4


@contextlib.contextmanager
def _running(engine, method, rtol, memo=None):
    saved = (_CTX.engine, _CTX.method, _CTX.rtol, _CTX.active, _CTX.memo, _CTX.hits, _CTX.cliffs)
    _CTX.engine, _CTX.method, _CTX.rtol, _CTX.active, _CTX.memo, _CTX.hits = engine, method, rtol, True, memo, 0
    _CTX.cliffs = None if memo is None else {}
    try:
        yield
    finally:
        _CTX.engine, _CTX.method, _CTX.rtol, _CTX.active, _CTX.memo, _CTX.hits, _CTX.cliffs = saved


def _strokes(P, X1, X2, direction, Y0, hold, latch, k, turn_back=0.0, impacts_only=False):
    """One round's strokes (k per cylinder, cylinder after cylinder) where the context says
    (``turn_back``, ``impacts_only``: the adaptive kernel's savings; the fixed-step one runs
    every stroke in full; hold, latch, turn_back, impacts_only one value or one a stroke).  A
    stroke asked again (the same cylinder, start state, coordinates and options: every stroke is
    its own computation, whatever batch it is in) is answered from the memo."""
    n = len(P)
    if _CTX.method not in ADAPTIVE_METHODS:
        turn_back, impacts_only = 0.0, False
    memo = _CTX.memo
    if memo is None or k > MEMO_K:
        return _run_strokes(P, X1, X2, direction, Y0, hold, latch, k, turn_back, impacts_only)
    H, La, Tb, Io = options_per_stroke(n, hold, latch, turn_back, impacts_only)
    keys = [(P[i], float(X1[i]), float(X2[i]), None if Y0 is None else Y0[i].tobytes(), direction, float(H[i]),
             float(La[i]), float(Tb[i]), bool(Io[i])) for i in range(n)]
    todo = [i for i, key in enumerate(keys) if key not in memo]
    _CTX.hits += n - len(todo)
    if todo:
        t = np.asarray(todo)
        hh, ll, tt, ii = _one_or_many(H[t], La[t], Tb[t], Io[t])
        b = _run_strokes([P[i] for i in todo], X1[t], X2[t], direction, None if Y0 is None else Y0[t], hh, ll, 1, tt,
                         ii)
        for j, i in enumerate(todo):
            memo[keys[i]] = (b.metrics[j], b.y0[j], b.y_end[j])
    rows = [memo[key] for key in keys]
    met, y0, y_end = (np.array([r[c] for r in rows]) for c in range(3))
    return StrokeBatch(direction, np.asarray(X1, dtype=float), np.asarray(X2, dtype=float), met, y0, y_end, list(P))


def _one_or_many(hold, latch, turn_back, impacts_only):
    """Per-stroke options as one value where they are all the same (every kernel takes that),
    as arrays otherwise (the adaptive kernel's)."""
    out = []
    for a in (hold, latch, turn_back, impacts_only):
        a = np.asarray(a)
        out.append(a.dtype.type(a[0]).item() if a.size and np.all(a == a[0]) else a)
    return out[0], out[1], out[2], out[3]


def _k_section():
    """Points a k-section round: as few as keep K's rounds where the kernel shares the strokes'
    common start (the adaptive one: a round costs one start and every point's own end), K for
    the fixed-step kernel (which shares the start only in batches of 16 strokes or more)."""
    return None if _CTX.method in ADAPTIVE_METHODS else cliff.K


def _run_strokes(P, X1, X2, direction, Y0, hold, latch, k, turn_back, impacts_only):
    per = any(np.ndim(v) > 0 for v in (hold, latch, turn_back, impacts_only))
    if per and _CTX.method not in ADAPTIVE_METHODS:
        # the fixed-step kernel takes one set of options a batch: a batch for each set
        n = len(P)
        opts = np.stack(options_per_stroke(n, hold, latch, turn_back, impacts_only), axis=1).astype(float)
        sets, which = np.unique(opts, axis=0, return_inverse=True)
        met, y0, y_end = np.empty((n, NMET)), np.empty((n, NSTATE)), np.empty((n, NSTATE))
        for j, (h, la, tb, io) in enumerate(sets):
            rows = np.flatnonzero(which.reshape(-1) == j)
            b = _run_strokes([P[i] for i in rows], X1[rows], X2[rows], direction, None if Y0 is None else Y0[rows],
                             float(h), float(la), 1, float(tb), bool(io))
            met[rows], y0[rows], y_end[rows] = b.metrics, b.y0, b.y_end
        return StrokeBatch(direction, X1, X2, met, y0, y_end, P)
    if _CTX.engine is None:
        return simulate_strokes(P, X1, X2, direction, t_max=5.0, y0=Y0, hold=hold, latch=latch, method=_CTX.method,
                                rtol=_CTX.rtol, turn_back=turn_back, impacts_only=impacts_only)
    from tools.distribute import gather_batch, split_tasks

    def part(v, a, b):      # one value, or the task's slice of one a stroke
        return v[a * k:b * k] if np.ndim(v) > 0 else v
    tasks = [(P[a * k:b * k], X1[a * k:b * k], X2[a * k:b * k], direction,
              None if Y0 is None else Y0[a * k:b * k], part(hold, a, b), part(latch, a, b), _CTX.method, _CTX.rtol,
              part(turn_back, a, b), part(impacts_only, a, b))
             for a, b in split_tasks(k, len(P) // k, _CTX.method)]
    met, y0, y_end = gather_batch(_CTX.engine.map(tasks))
    return StrokeBatch(direction, X1, X2, met, y0, y_end, P)


def _over_plants(a, nv, reduce):
    """Reduce (nv * n,) plant-major values over the nv plants of each cylinder and repeat the
    result for every plant again (nv = 1: the values themselves)."""
    a = np.asarray(a)
    return np.tile(reduce(a.reshape(nv, -1), axis=0), nv)


def _states_after(st: Strokes, d: Braking, u, y0, dwell, latch):
    """The state a stroke of braking distance u from y0 (None: rest) and the dwell after it
    leave: where the next stroke of the cycle starts."""
    return st.run(d, u[:, None], y0, dwell, latch=latch)["y_end"][:, 0]


def _cliffs(st: Strokes, d: Braking, spec: GridSpec, y0, nv: int, memo: dict, target: bool = True, prior=None):
    """:func:`tools.cliff.search` for every row of d from y0, the nv plants of each cylinder as
    one group (plant-major rows); the same search (direction and start states) is made once.
    A row whose exact cliff an earlier search of the same stroke found starts there; one with a
    ``prior`` (lo, hi) bracket (an edge's midpoint: around the chord of its ends' cliffs) starts
    from it where its two strokes confirm it (lo arrives, hi turns back), else it is scanned."""
    key = (d.direction, None if y0 is None else np.asarray(y0, dtype=float).tobytes(), target)
    if key not in memo:
        groups = np.arange(len(d)) % (len(d) // nv) if nv > 1 else None
        rows = _cliff_keys(d, y0, spec)
        known = _CTX.cliffs
        got = [known.get(r) if known is not None else None for r in rows]
        kb = (np.array([np.nan if g is None else g[0] for g in got]), np.array([np.nan if g is None else g[1]
                                                                               for g in got]))
        if prior is not None:
            lo, hi = (np.asarray(v, dtype=float) for v in prior)
            ask = np.flatnonzero(np.isnan(kb[0]) & np.isfinite(lo) & np.isfinite(hi) & (hi > lo))
            if ask.size:
                r = st.run(d.take(ask), np.stack([lo[ask], hi[ask]], axis=1), None if y0 is None else y0[ask],
                           arrival_only=True)
                good = ask[r["ok"][:, 0] & ~r["ok"][:, 1]]
                kb[0][good], kb[1][good] = lo[good], hi[good]
        c = cliff.search(d, st, target_velocity=spec.target_velocity, resolution=spec.resolution, y0=y0,
                         groups=groups, k=_k_section(), target=target, known=kb)
        if known is not None:      # the exact cliffs, for a later search of the same strokes
            for r, a, b in zip(rows, c.u_crit, c.u_bad):
                if b - a <= spec.resolution:
                    known[r] = (float(a), float(b))
        memo[key] = c
    return memo[key]


def _cliff_keys(d: Braking, y0, spec: GridSpec) -> list:
    """What makes a row's cliff the same in another search: the cylinder, the direction, its
    start state, the cliff's resolution."""
    ys = [None] * len(d) if y0 is None else [row.tobytes() for row in np.asarray(y0, dtype=float)]
    return [(d.direction, p, y, spec.resolution) for p, y in zip(d.params, ys)]


def _entries(st: Strokes, d: Braking, spec: GridSpec, states, nv=1, memo=None, full: bool = True, priors=None):
    """Table braking distances for one direction, safe from every start state in ``states``
    (each (n, NSTATE) or None for rest) and, for a robust table, for every one of the ``nv``
    plants of each cylinder (d's rows plant-major); velocities on time and late, largest
    impact (the worst over the plants).  ``full`` False: the cliff only (what the bound needs of
    the edges' midpoints: no target, no figures; the entry the clearance below the cliff).
    ``priors``: {(direction, start state index): (lo, hi)} brackets to try before a cliff's
    scan (:func:`_cliffs`)."""
    memo = {} if memo is None else memo
    parts = [_cliffs(st, d, spec, y0, nv, memo, full, None if priors is None else priors.get((d.direction, s)))
             for s, y0 in enumerate(states)]
    each = [c.u_crit for c in parts]
    if not full:
        u_crit = _over_plants(np.min([c.u_crit for c in parts], axis=0), nv, np.min)
        delta = _over_plants(np.max([c.vmax for c in parts], axis=0), nv, np.max) * (spec.late_window)
        nan = np.full(len(d), np.nan)
        return {"u_each": each, "u_crit": u_crit, "u_target": u_crit, "u": np.maximum(u_crit - spec.cliff_clearance, 0.0),
                "delta": delta, "v_on_time": nan, "v_worst": nan, "impact": nan}
    u_crit = _over_plants(np.min([c.u_crit for c in parts], axis=0), nv, np.min)
    u_target = _over_plants(np.max([c.u_target for c in parts], axis=0), nv, np.max)
    delta = _over_plants(np.max([c.vmax for c in parts], axis=0), nv, np.max) * (spec.late_window)
    u_table = np.maximum(np.minimum(u_target + delta, u_crit - spec.cliff_clearance), 0.0)
    hold = max(spec.dwell or 0.0, spec.settle)
    v_on = np.zeros(len(d))
    v_late = np.zeros(len(d))
    imp = np.zeros(len(d))
    for y0 in states:
        r = st.run(d, np.stack([u_table, np.maximum(u_table - delta, 0.0)], axis=1), y0, hold,
                   latch=spec.late_window, impacts_only=True)
        v_on = np.fmax(v_on, np.where(r["ok"][:, 0], r["v"][:, 0], np.nan))
        v_late = np.fmax(v_late, np.where(r["ok"][:, 1], r["v"][:, 1], np.nan))
        imp = np.maximum(imp, r["impact"].max(axis=1))
    v_on, v_late = _over_plants(v_on, nv, np.fmax.reduce), _over_plants(v_late, nv, np.fmax.reduce)
    imp = _over_plants(imp, nv, np.max)
    return {"u_each": each, "u_crit": u_crit, "u_target": u_target, "u": u_table, "delta": delta,
            "v_on_time": v_on, "v_worst": v_late, "impact": imp}


def _cycle_entries(st: Strokes, params, spec: GridSpec, nv=1, full: bool = True, priors=None):
    """Both directions' entries for the spec's operating cycle (``nv`` plants per cylinder,
    plant-major: one entry for all of them; ``full`` False: the cliffs only, :func:`_entries`)."""
    ext, ret = Braking(params, "extend"), Braking(params, "retract")
    memo = {}
    _entries_ = functools.partial(_entries, full=full, priors=priors)
    if spec.dwell is None:
        e, r = _entries_(st, ext, spec, [None], nv, memo), _entries_(st, ret, spec, [None], nv, memo)
        e["states"], r["states"] = [None], [None]
        return e, r
    rest = np.array([initial_state(p, "extend") for p in params])
    # round 0: the first extend from rest, and the retract after it
    e0 = _entries_(st, ext, spec, [rest], nv, memo)
    lat = spec.late_window
    r1 = _states_after(st, ext, e0["u"], rest, spec.dwell, lat)
    q0 = _entries_(st, ret, spec, [r1], nv, memo)
    s_e = _states_after(st, ret, q0["u"], r1, spec.dwell, lat)
    # round 1: extends from rest (the search of round 0) and from the cycle's state, retracts after each
    e1 = _entries_(st, ext, spec, [rest, s_e], nv, memo)
    r1 = _states_after(st, ext, e1["u"], rest, spec.dwell, lat)
    r2 = _states_after(st, ext, e1["u"], s_e, spec.dwell, lat)
    q1 = _entries_(st, ret, spec, [r1, r2], nv, memo)
    e1["states"], q1["states"] = [rest, s_e], [r1, r2]     # where the strokes start (plant-major rows)
    return e1, q1


def _metadata(spec: GridSpec, base: CylinderParams) -> dict:
    return {"generator": GENERATOR,
            "params": {k: v for k, v in base.to_dict().items() if k not in ("L", "m", "pm", "P")} | {"P": spec.load},
            "target_velocity": spec.target_velocity, "scan_period": spec.scan_period, "latency": spec.latency,
            "cliff_clearance": spec.cliff_clearance, "cycle": spec.cycle, "settle": spec.settle,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())} | _robust_meta(spec) | (
        {"compensated": True, "late_window": spec.late_window} if spec.compensate else {})


def _robust_meta(spec: GridSpec) -> dict:
    """What a robust table or one made with another kernel records besides (nothing for the
    default: its image stays as it was)."""
    out = {}
    if spec.uncertainty is not None:
        out["uncertainty"] = spec.uncertainty.to_dict()
    if spec.method != "rk4":
        out["kernel"] = {"method": spec.method, "rtol": spec.rtol}
    return out


def generate_table(spec: GridSpec, base: CylinderParams = CylinderParams(), sequence: int = 1,
                   progress=None, prove: bool = True, engine=None) -> TableResult:
    """Entries for every grid point, then (``prove``) the proof between the nodes, lowering the
    cells where it fails; raises :class:`TableError` if a cell cannot be made safe.

    ``engine`` (tools.distribute) runs the strokes: None runs them here, in one batch a round
    (a robust table: in the tasks that a cluster would run, so that the image is the same)."""
    spec.validate()
    if spec.uncertainty is not None:
        spec.uncertainty.validate(base)
        if engine is None:
            from tools.distribute import InlineEngine
            engine = InlineEngine()
    with _running(engine, spec.method, spec.rtol, memo={}):
        return _generate(spec, base, sequence, progress, prove)


#: the falsification's budget where the spec gives none: strokes a cell
FALSIFY_PER_CELL = 1000


@dataclass
class BoundedGrid:
    """The grid the bound settled on and what it found (tools.guarantee), per direction."""

    axes: list
    u: dict                 #: direction -> (nodes...) braking distances of the entries [m]
    bounds: dict            #: direction -> tools.guarantee.CellBound (with its impact bound)
    rounds: int = 0         #: refinement rounds
    points: int = 0         #: cylinders whose cliff the bound searched (nodes and midpoints)
    stopped: str = ""       #: why the refinement stopped short, if it did


def _key(q) -> tuple:
    return tuple(round(float(v), 9) for v in q)


#: a midpoint's prior bracket: the chord of its ends' cliffs, widened by half their difference
#: and this [m] on either side
PRIOR_WIDTH = 1e-3


def _cylinder_data(st: Strokes, spec: GridSpec, base: CylinderParams, keys, memo: dict, full: bool = True,
                   ends: dict | None = None) -> None:
    """The cycle's entries of every cylinder of ``keys`` not in ``memo``, one batch:
    memo[key][direction] = {u_crit, u_target, delta, v_on_time, v_worst, impact, states, plants}
    (the worst over the plants of a robust table's set; states and plants one row a plant).
    ``full`` False: the cliffs only (the edges' midpoints); a node needs the whole entry.
    ``ends``: {key: (key a, key b)}, the nodes of a midpoint's edge (in the memo): its cliff
    searches start from a bracket around their chord."""
    todo = list(dict.fromkeys(k for k in keys if k not in memo or (full and not memo[k]["full"])))
    if not todo:
        return
    params = [base.replace(L=L, m=m, pm=p, P=float(spec.load)) for L, m, p in todo]
    unc = spec.uncertainty
    nv = 1 if unc is None else unc.count()
    plants = unc.plants(params) if unc is not None else params
    e, r = _cycle_entries(st, plants, spec, nv, full, _priors(todo, nv, memo, ends))
    n = len(todo)
    for j, key in enumerate(todo):
        rows = j + n * np.arange(nv)
        memo[key] = {"full": full} | {d: {**{k: float(v[j]) for k, v in x.items() if k not in ("states", "u_each")},
                         "states": [None if y is None else np.asarray(y)[rows] for y in x["states"]],
                         "u_each": [np.asarray(u)[rows] for u in x["u_each"]],
                         "plants": [plants[i] for i in rows]}
                     for d, x in (("extend", e), ("retract", r))}


def _priors(todo: list, nv: int, memo: dict, ends: dict | None):
    """The prior brackets of the cliffs of ``todo`` (plant-major rows, nan where a cylinder has
    no ends in the memo): {(direction, start state index): (lo, hi)}."""
    if not ends:
        return None
    out = {}
    for d in ("extend", "retract"):
        for s in range(2):
            lo, hi = np.full((nv, len(todo)), np.nan), np.full((nv, len(todo)), np.nan)
            for j, key in enumerate(todo):
                ab = ends.get(key)
                if ab is None or any(k not in memo or len(memo[k][d].get("u_each", ())) <= s for k in ab):
                    continue
                ua, ub = memo[ab[0]][d]["u_each"][s], memo[ab[1]][d]["u_each"][s]
                mid, half = (ua + ub) / 2, np.abs(ua - ub) / 2 + PRIOR_WIDTH
                lo[:, j], hi[:, j] = np.maximum(mid - half, 0.0), mid + half
            out[(d, s)] = (lo.reshape(-1), hi.reshape(-1))
    return out


def _grid_keys(axes) -> list:
    return [_key(q) for q in np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)]


def _impacts_at_depths(st: Strokes, spec: GridSpec, memo: dict, keys: list, direction: str, depths: np.ndarray):
    """The largest impact of strokes braking ``depths`` (n, DEPTHS) below each cylinder's own
    cliff, from every start state of its cycle, the worst over its plants: (n, DEPTHS)."""
    rows = [memo[k][direction] for k in keys]
    nv = len(rows[0]["plants"])
    P = [p for r in rows for p in r["plants"]]
    U = np.maximum(np.repeat(np.array([r["u_crit"] for r in rows])[:, None] - depths, nv, axis=0), 0.0)
    hold = max(spec.dwell or 0.0, spec.settle)
    out = np.zeros((len(rows) * nv, depths.shape[1]))
    for s in range(len(rows[0]["states"])):
        y0 = None if rows[0]["states"][s] is None else np.concatenate([r["states"][s] for r in rows])
        res = st.run(Braking(P, direction), U, y0, hold, latch=spec.late_window, impacts_only=True)
        out = np.maximum(out, res["impact"])
    return out.reshape(len(rows), nv, -1).max(axis=1)


def _depths(clearance: float, late: np.ndarray, deepest: np.ndarray) -> np.ndarray:
    """The depths below its own cliff at which a point's impacts bound its cells' (n, DEPTHS):
    the clearance, the clearance and the late window (where a table with no interpolation error
    would switch late), then evenly on to the deepest braking of the lookup late."""
    rest = np.linspace(0, 1, DEPTHS - 1)[None, 1:]
    second = clearance + late
    return np.concatenate([np.full((len(late), 1), clearance), second[:, None],
                           second[:, None] + (deepest - second)[:, None] * rest], axis=1)


def _bound_grid(st: Strokes, spec: GridSpec, axes, memo: dict, base: CylinderParams, u_given=None) -> dict:
    """The bound of every cell of ``axes`` for both directions (the cliffs of the nodes and of
    the edges' midpoints searched where the memo has none), the entries' braking distances
    (lowered by it; ``u_given`` {direction: (nodes...)}: the entries as they are, after the
    proof's corrections) and the impact bound of every cell."""
    shape = tuple(len(a) for a in axes)
    nodes = _grid_keys(axes)
    mids = edge_midpoints(axes)
    mid_keys = [None if m is None else [_key(q) for q in m.reshape(-1, 3)] for m in mids]
    _cylinder_data(st, spec, base, nodes, memo)
    ends = {}
    for i, (mk, m) in enumerate(zip(mid_keys, mids)):
        if mk is None:
            continue
        for flat, idx in enumerate(np.ndindex(m.shape[:3])):
            hi = list(idx)
            hi[i] += 1
            ends[mk[flat]] = (nodes[int(np.ravel_multi_index(idx, shape))],
                              nodes[int(np.ravel_multi_index(tuple(hi), shape))])
    _cylinder_data(st, spec, base, [k for mk in mid_keys if mk for k in mk], memo, full=False, ends=ends)
    out = {}
    for direction in ("extend", "retract"):
        val = lambda keys, f: np.array([memo[k][direction][f] for k in keys])  # noqa: E731
        g = val(nodes, "u_crit").reshape(shape)
        g_mid = [None if mk is None else val(mk, "u_crit").reshape(m.shape[:3]) for mk, m in zip(mid_keys, mids)]
        cb = cell_bound(axes, g, g_mid, spec.safety)
        u = np.maximum(np.minimum(val(nodes, "u_target").reshape(shape) + val(nodes, "delta").reshape(shape),
                                  g - spec.cliff_clearance - cb.node_lowering), 0.0)
        if u_given is not None:
            u = u_given[direction]
        delta_n = val(nodes, "delta").reshape(shape)
        delta_m = [None if mk is None else val(mk, "delta").reshape(m.shape[:3]) for mk, m in zip(mid_keys, mids)]
        cs = cb.e_plus.shape
        d_on, d_late = np.zeros(cs), np.zeros(cs)
        # each point's depth: the deepest of the cells it belongs to
        dn = np.zeros(shape)
        dm = [None if m is None else np.zeros(m.shape[:3]) for m in mids]
        cell_pts = {}
        for c in np.ndindex(cs):
            corners, cmids = corners_and_midpoints(axes, c)
            d_on[c] = max(g[k] - u[k] for k in corners) + cb.e_minus[c]
            late = max([delta_n[k] for k in corners] + [delta_m[i][k] for i, k in cmids]) * LATE_FACTOR
            d_late[c] = d_on[c] + late
            for k in corners:
                dn[k] = max(dn[k], d_late[c])
            for i, k in cmids:
                dm[i][k] = max(dm[i][k], d_late[c])
            cell_pts[c] = (corners, cmids)
        keys = nodes + [k for mk in mid_keys if mk for k in mk]
        D = np.concatenate([dn.reshape(-1)] + [d.reshape(-1) for d in dm if d is not None])
        late = val(keys, "delta") * LATE_FACTOR
        imp = _impacts_at_depths(st, spec, memo, keys, direction,
                                 _depths(spec.cliff_clearance, late, np.maximum(D, spec.cliff_clearance + late)))
        where = {k: j for j, k in enumerate(keys)}
        node_grid = np.arange(len(nodes)).reshape(shape)
        mid_grid = []
        off = len(nodes)
        for mk, m in zip(mid_keys, mids):
            if mk is None:
                mid_grid.append(None)
                continue
            mid_grid.append(off + np.arange(len(mk)).reshape(m.shape[:3]))
            off += len(mk)
        bound, floor = np.zeros(cs), np.zeros(cs)
        for c, (corners, cmids) in cell_pts.items():
            idx = [node_grid[k] for k in corners] + [mid_grid[i][k] for i, k in cmids]
            bound[c] = float(np.max(imp[idx]))
            floor[c] = float(np.max(imp[idx, :2]))     # the best any grid could do: no interpolation error
        cb.d_on, cb.d_late, cb.impact, cb.impact_floor = d_on, d_late, bound, floor
        cb.extra = {"points": len(where)}
        out[direction] = (u, cb)
    return out


def _nodes_keep_the_limit(st: Strokes, spec: GridSpec, axes, memo: dict, base: CylinderParams) -> None:
    """Refuse at once (before the edges' midpoints are searched) a grid with a node that hits
    harder than ``spec.max_impact`` at its own entry, on time or one scan plus the latency late:
    no table keeps the limit there, however fine."""
    from dbc.errors import PromiseError
    nodes = _grid_keys(axes)
    _cylinder_data(st, spec, base, nodes, memo)
    bad = sorted(((max(memo[k][d]["impact"] for d in ("extend", "retract")), k) for k in nodes
                  if max(memo[k][d]["impact"] for d in ("extend", "retract")) > spec.max_impact), reverse=True)
    if not bad:
        return
    shown = "; ".join(f"L {k[0] * 1e3:g} mm, m {k[1]:g} kg, pm {k[2] * 1e-6:g} MPa: {v:.3f} m/s" for v, k in bad[:6])
    raise PromiseError(f"{len(bad)} of {len(nodes)} grid points hit harder than --max-impact {spec.max_impact:g} m/s "
                       f"at their own entries (braking the clearance from the cliff, switching on time or one scan "
                       f"plus the latency late), so no table keeps the limit there however fine its grid: {shown}"
                       + ("; ..." if len(bad) > 6 else "") + ". Leave them out of the grid (lighter masses and "
                       "shorter strokes hit harder" + (", and one entry for every plant of an uncertainty set "
                                                      "makes its light plants hit harder" if spec.uncertainty else "")
                       + "), or name a higher --max-impact")


def _size(axes) -> int:
    return int(np.prod([len(a) for a in axes]))


def _nodes_needed(axes, got: dict, spec: GridSpec) -> float:
    """About how many nodes a grid needs whose cells keep ``spec.max_impact``: each cell above
    it finer by :func:`tools.guarantee.finer_factor` along the axes that make its error (the
    impact taken as linear in the depth from the cell's floor to its bound)."""
    from tools.guarantee import finer_factor
    shape = [len(a) for a in axes]
    cs = got["extend"][1].impact.shape
    f = np.ones(cs)
    for _, cb in got.values():
        for c in np.ndindex(cs):
            if cb.impact[c] <= spec.max_impact or cb.impact_floor[c] > spec.max_impact:
                continue
            e = float(cb.e_plus[c] + cb.e_minus[c])
            share = (spec.max_impact - cb.impact_floor[c]) / max(cb.impact[c] - cb.impact_floor[c], 1e-12)
            f[c] = max(f[c], finer_factor(e, e * share))
    if not np.all(np.isfinite(f)):
        return math.inf
    total = 1.0
    for i in range(3):
        if shape[i] < 2:
            continue
        other = tuple(k for k in range(3) if k != i)
        total *= 1 + float(np.sum(np.ceil(f.max(axis=other) - 1e-9)))
    return total


def _plain_grid(st: Strokes, spec: GridSpec, base: CylinderParams, memo: dict) -> BoundedGrid:
    """The spec's grid, its entries the clearance from each node's own cliff: no bound, no
    refinement (``generate_table(prove=False)``: what the generator made before the bound,
    which the proof and the falsification must be able to refuse)."""
    axes = [np.asarray(a, dtype=float) for a in (spec.stroke, spec.mass, spec.pressure)]
    nodes = _grid_keys(axes)
    _cylinder_data(st, spec, base, nodes, memo)
    shape = tuple(len(a) for a in axes)
    u = {d: np.array([memo[k][d]["u"] for k in nodes]).reshape(shape) for d in ("extend", "retract")}
    return BoundedGrid(axes, u, {}, 0, len(memo), "")


def _refined_grid(st: Strokes, spec: GridSpec, base: CylinderParams, memo: dict) -> BoundedGrid:
    """Split the cells whose impact bound is above the limit until none is, nothing more can be
    gained, or the grid is as large as ``spec.max_points`` allows (tools.guarantee)."""
    axes = [np.asarray(a, dtype=float) for a in (spec.stroke, spec.mass, spec.pressure)]
    _nodes_keep_the_limit(st, spec, axes, memo, base)
    stopped = ""
    for rnd in range(spec.refine + 1):
        got = _bound_grid(st, spec, axes, memo, base)
        over = np.zeros(got["extend"][1].impact.shape, dtype=bool)
        contrib = np.zeros(over.shape + (3,))
        for direction in ("extend", "retract"):
            cb = got[direction][1]
            o = (cb.impact > spec.max_impact) & (cb.impact_floor <= spec.max_impact)
            over |= o
            contrib += np.where(o[..., None], cb.contrib, 0.0)
        log.info("bound round %d: grid %s, %d cliffs searched, %d of %d cells above %.3f m/s (bound up to %.3f, "
                 "floor up to %.3f)", rnd, "x".join(str(len(a)) for a in axes), len(memo), int(over.sum()), over.size,
                 spec.max_impact, max(float(np.max(got[d][1].impact)) for d in got),
                 max(float(np.max(got[d][1].impact_floor)) for d in got))
        if not over.any():
            break
        if any(np.any(got[d][1].impact_floor > spec.max_impact) for d in got):
            stopped = ("a cell hits harder than the limit braking only the clearance from its cliff: no grid "
                       "keeps it there")
            break
        # (an estimate for the message: the bound falls faster than the square of the width
        # where the floor is sampled more finely, so it runs high)
        need = _nodes_needed(axes, got, spec)
        guess = (f"; a grid of about {need:.0f} nodes might keep {spec.max_impact:g} m/s here"
                 if math.isfinite(need) else "")
        new = splits(axes, over, contrib)
        if not new:
            break
        if rnd == spec.refine:
            stopped = f"after {spec.refine} refinement rounds ({_size(axes)} nodes){guess}"
            break
        trial = [sorted(set(a.tolist()) | {v for i, v in new if i == k}) for k, a in enumerate(axes)]
        if int(np.prod([len(a) for a in trial])) > spec.max_points:
            stopped = f"the next split would make more than {spec.max_points} nodes (--max-points){guess}"
            break
        axes = [np.asarray(a, dtype=float) for a in trial]
    return BoundedGrid(axes, {d: got[d][0] for d in got}, {d: got[d][1] for d in got}, rnd,
                       len(memo), stopped)


def _generate(spec, base, sequence, progress, prove) -> TableResult:
    t0 = time.perf_counter()
    st = Strokes(_strokes, progress)
    counter = st.counter
    memo = {}
    grid = _refined_grid(st, spec, base, memo) if prove else _plain_grid(st, spec, base, memo)
    axes = grid.axes
    shape = tuple(len(a) for a in axes)
    keys = _grid_keys(axes)
    params = [base.replace(L=L, m=m, pm=p, P=float(spec.load)) for L, m, p in keys]
    ext, ret = Braking(params, "extend"), Braking(params, "retract")
    u_e, u_r = grid.u["extend"].reshape(-1), grid.u["retract"].reshape(-1)
    entries = _on_the_image_grid(np.stack([ext.x1(u_e), ext.far, ret.x1(u_r), ret.far],
                                          axis=1).reshape(shape + (4,)))
    fig = lambda d, f: np.array([memo[k][d][f] for k in keys])  # noqa: E731
    both = lambda f: np.stack([fig("extend", f), fig("retract", f)], axis=1).reshape(shape + (2,))  # noqa: E731
    meta = _metadata(spec, base)
    xc = np.stack([ext.x1(fig("extend", "u_crit")), ret.x1(fig("retract", "u_crit"))], axis=1).reshape(shape + (2,))
    xt = np.stack([ext.x1(fig("extend", "u_target")), ret.x1(fig("retract", "u_target"))],
                  axis=1).reshape(shape + (2,))
    v_on, v_w, imp = both("v_on_time"), both("v_worst"), both("impact")
    meta["entries"] = _entry_meta(v_on, v_w, imp)
    table = CoordinateTable(axes[0].copy(), axes[1].copy(), axes[2].copy(), entries, FIG1_MAP, sequence,
                            meta).validate()
    out = TableResult(table, spec, xc, xt, v_on, v_w, imp, strokes=counter[0] - _CTX.hits)
    out.grid = grid
    if prove and grid.stopped:      # the limit cannot be kept: refused before the proof's minutes
        table.metadata["promise"] = {"max_impact_m_s": round(max(float(np.max(b.impact))
                                                                 for b in grid.bounds.values()), 4)}
        _keep_the_limit(table, spec, grid)
    t1 = time.perf_counter()
    if prove:
        # the proof's cylinder is the grid's: its load too (the grid varies L, m and pm)
        kw = dict(base=base.replace(P=spec.load), points_per_cell=spec.proof_points, seed=spec.seed,
                  progress=progress, counter=counter)
        for rounds in range(4):
            proof = _proof_rounds(table, out, kw)
            fz = _falsify(table, proof, spec, kw)
            if not fz.failures:
                break
            if rounds == 3:
                raise TableError(f"the falsification still finds cylinders that turn back after 3 corrections: "
                                 f"{_failure_text(fz.failures)}")
            _lower_cells(table, ProofResult(0, 0, 0.0, fz.failures, 0.0, 0.0, 0.0, 0, 0))
            out.corrections += 1
        out.proof, out.falsification = proof, fz
        # the bound again, with the entries as they now are (the corrections brake later)
        actual = {"extend": Braking(params, "extend").u(table.entries[..., 0].reshape(-1)).reshape(shape),
                  "retract": Braking(params, "retract").u(table.entries[..., 2].reshape(-1)).reshape(shape)}
        bound = _bound_grid(st, spec, axes, memo, base, u_given=actual)
        grid.bounds = {d: bound[d][1] for d in bound}
        # the figures of the entries as they stand after the corrections
        out.v_on_time, out.v_worst = proof.node_figures["v_on_time"], proof.node_figures["v_late"]
        out.impact_max = proof.node_figures["impact"]
        table.metadata["entries"] = _entry_meta(out.v_on_time, out.v_worst, out.impact_max)
        table.metadata["entries"]["air_supply_nl"] = [round(float(v), 3) for v in
                                                      proof.node_figures["air"].reshape(-1)]
        table.metadata["proof"] = proof.metadata()
        table.metadata["guarantee"] = _guarantee_meta(spec, grid, fz)
        table.metadata["promise"] = _promise(proof, grid, fz)
        out.proof_seconds = time.perf_counter() - t1
        _keep_the_limit(table, spec, grid)
    out.strokes = counter[0] - _CTX.hits      # strokes simulated (the memo's answers aside)
    out.fit = fit_relation(table)
    out.seconds = time.perf_counter() - t0
    return out


def _proof_rounds(table, out, kw) -> "ProofResult":
    """Rounds that only screen for cells to lower (the strokes near the cliff and those of the
    cycle), then the whole proof, which answers those from the memo; cells it finds unsafe are
    lowered and screened again."""
    for rounds in range(4):
        proof = prove_table(table, screen=True, **kw)
        if proof.safe:
            proof = prove_table(table, **kw)
            if proof.safe:
                return proof
        if rounds == 3:
            raise TableError(f"the table is not safe between its nodes after 3 corrections: {proof.summary()}")
        _lower_cells(table, proof)
        out.corrections += 1
    return proof


def _falsify(table, proof, spec: GridSpec, kw, budget=None):
    """The falsification (tools.falsify) of every cell of ``table``, its searches started at the
    proof's worst points of each cell."""
    from tools.falsify import cells_of, falsify
    axes = [np.asarray(table.stroke), np.asarray(table.mass), np.asarray(table.pressure)]
    cells = cells_of(axes)
    if budget is None:
        budget = spec.budget if spec.budget is not None else FALSIFY_PER_CELL * len(cells)

    def evaluate(q, cc, screen):
        return prove_table(table, points=(q, cc), screen=screen, **{k: v for k, v in kw.items()
                                                                    if k in ("base", "progress", "counter")})
    return falsify(axes, evaluate, budget=budget, seed=spec.seed, seeds=_worst_points(axes, proof))


def _worst_points(axes, proof) -> dict:
    """The proof's worst points of each cell as starts of its searches: {cell index: [(unit
    point, objective, direction index)]}, the least arrival velocity near the cliff and the largest
    impact of each direction."""
    from tools.falsify import cells_of
    pp = proof.per_point if proof is not None else {}
    if not pp or "q" not in pp:
        return {}
    index = {c: i for i, c in enumerate(cells_of(axes))}
    out = {}
    q = pp["q"]
    imp = pp["impact"] if isinstance(pp["impact"], np.ndarray) else None
    best = {}
    for j in range(len(q)):
        # which cell: the one whose box holds the point (nodes belong to a cell too)
        c = tuple(_interval(a, v) for a, v in zip(axes, q[j]))
        ci = index.get(c)
        if ci is None:
            continue
        for di in (0, 1):
            for obj, val in (("margin", pp["near_v"][j, di]), ("impact", -imp[j, di] if imp is not None else None)):
                if val is None or not np.isfinite(val):
                    continue
                k = (ci, obj, di)
                if k not in best or val < best[k][0]:
                    best[k] = (val, j)
    for (ci, obj, di), (_, j) in best.items():
        lo, hi = _cell_box(axes, ci)
        u = np.where(hi > lo, (q[j] - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0)
        out.setdefault(ci, []).append((u, obj, di))
    return out


def _interval(a, v) -> tuple:
    a = np.asarray(a)
    if len(a) < 2:
        return (0, 0)
    i = int(np.clip(np.searchsorted(a, v, side="right") - 1, 0, len(a) - 2))
    return (i, i + 1)


def _cell_box(axes, ci) -> tuple:
    from tools.falsify import cells_of
    c = cells_of(axes)[ci]
    return (np.array([axes[k][c[k][0]] for k in range(3)]), np.array([axes[k][c[k][1]] for k in range(3)]))


def _failure_text(failures) -> str:
    f = max(failures, key=lambda f: f["deficit_m"])
    return (f"{len(failures)} checks; worst at L={f['L'] * 1e3:.2f} mm, m={f['m']:.2f} kg, pm={f['p'] * 1e-6:.4f} MPa "
            f"({f['direction']}, start {f['state']}), {f['deficit_m'] * 1e3:.3f} mm to make up")


def _guarantee_meta(spec: GridSpec, grid: BoundedGrid, fz) -> dict:
    """What the image says of its bound over every cell: the method, its assumptions, its figures."""
    cells = grid.bounds["extend"].impact.size
    return {"method": "cell bound: trilinear interpolation error from the cliff's curvature",
            "assumptions": [f"within a cell the cliff's curvature along each axis lies within {spec.safety:g} times "
                            "the extremes found at the midpoints of the cell's edges along that axis",
                            "at a given depth below the cliff the impact is largest at the cell's corners or "
                            f"edge midpoints (simulated at {DEPTHS} depths from the clearance to the deepest "
                            "braking of the lookup, late by the largest late window times "
                            f"{LATE_FACTOR:g})",
                            "the plant is the model of the image's params (and its uncertainty set)"]
            + ([f"the controller compensates (timestamped edges): it switches at most {spec.late_window * 1e3:g} ms "
                "after the crossing and earlier by less than the clearance's travel"] if spec.compensate else []),
            "safety_factor": spec.safety, "cells": int(cells), "refinement_rounds": int(grid.rounds),
            "cliffs_searched": int(grid.points),
            "interpolation_error_mm": round(1e3 * max(float(np.max(b.e_plus + b.e_minus)) for b in grid.bounds.values()),
                                            4),
            "max_depth_late_mm": round(1e3 * max(float(np.max(b.d_late)) for b in grid.bounds.values()), 4),
            "bound_max_impact_m_s": round(max(float(np.max(b.impact)) for b in grid.bounds.values()), 4),
            "cell_impact_m_s": [round(float(v), 4) for v in
                                np.stack([grid.bounds["extend"].impact, grid.bounds["retract"].impact],
                                         axis=-1).reshape(-1)],
            "max_impact_limit_m_s": spec.max_impact,
            "falsification": fz.metadata()}


def _promise(proof, grid: BoundedGrid, fz) -> dict:
    """The table's promise: the largest figures over its nodes and the proof's points, and every
    impact bounded over every cell (the bound, and anything the falsification found above it)."""
    pr = proof.promise()
    worst = max([pr["max_impact_m_s"], max(float(np.max(b.impact)) for b in grid.bounds.values())]
                + ([fz.worst_impact()] if fz is not None and math.isfinite(fz.worst_impact()) else []))
    pr["max_impact_m_s"] = round(math.ceil(worst * 1e4) / 1e4, 4)
    return pr


def _keep_the_limit(table, spec: GridSpec, grid: BoundedGrid) -> None:
    """Refuse a table whose promise is above ``spec.max_impact``, naming its cells and how much
    finer the grid must be there (or that no grid can: the cell hits hard at the clearance)."""
    from dbc.errors import PromiseError
    from tools.falsify import cells_of
    from tools.guarantee import finer_factor
    promise = table.metadata["promise"]["max_impact_m_s"]
    if promise <= spec.max_impact:
        return
    axes = grid.axes
    cells = cells_of(axes)
    bad = []
    for direction, cb in grid.bounds.items():
        for flat in np.flatnonzero(cb.impact.reshape(-1) > spec.max_impact):
            c = cells[flat]
            idx = np.unravel_index(flat, cb.impact.shape)
            e = float(cb.e_plus[idx] + cb.e_minus[idx])
            room = max(0.0, e * (spec.max_impact - cb.impact_floor[idx]) / max(cb.impact[idx] - cb.impact_floor[idx],
                                                                             1e-9))
            how = ("no finer grid helps: it hits at {:.3f} m/s braking only the clearance from its cliff"
                   .format(cb.impact_floor[idx]) if cb.impact_floor[idx] > spec.max_impact
                   else f"about {finer_factor(e, room):.1f}x finer there")
            box = ", ".join(f"{n} {axes[k][c[k][0]] * f:g}" + (f"..{axes[k][c[k][1]] * f:g}" if c[k][1] != c[k][0]
                                                                  else "") + f" {u}"
                            for k, (n, f, u) in enumerate((("L", 1e3, "mm"), ("m", 1, "kg"), ("pm", 1e-6, "MPa"))))
            bad.append((float(cb.impact[idx]), f"{direction} {box}: up to {cb.impact[idx]:.3f} m/s ({how})"))
    bad.sort(reverse=True)
    shown = "; ".join(t for _, t in bad[:8]) + (f"; and {len(bad) - 8} more" if len(bad) > 8 else "")
    raise PromiseError(f"the table would promise impacts up to {promise:.3f} m/s, above --max-impact "
                       f"{spec.max_impact:g} m/s, in {len(bad)} cell(s): {shown}"
                       + (f" (the refinement stopped: {grid.stopped})" if grid.stopped else ""))


def _entry_meta(v_on, v_late, imp) -> dict:
    """Per-entry velocities for the image's metadata (C order over the grid, extend then retract)."""
    def q(a):
        return [None if not np.isfinite(v) else round(float(v), 4) for v in np.asarray(a).reshape(-1)]
    return {"v_on_time_m_s": q(v_on), "v_late_m_s": q(v_late), "max_impact_m_s": q(imp)}


def _lower_cells(table: CoordinateTable, proof: "ProofResult") -> None:
    """Lower the braking distance at the nodes of every cell where the proof failed, by that
    cell's largest deficit (a smaller braking distance is on the safe side of the cliff)."""
    x01 = table.x01
    x_end = np.asarray(table.stroke)[:, None, None] - x01
    low = np.zeros(table.entries.shape[:3] + (2,))
    for f in proof.failures:
        cell = [ax[0] for ax in f["cell"]], [ax[1] for ax in f["cell"]]
        for i in {cell[0][0], cell[1][0]}:
            for j in {cell[0][1], cell[1][1]}:
                for k in {cell[0][2], cell[1][2]}:
                    di = f["direction_index"]
                    low[i, j, k, di] = max(low[i, j, k, di], f["deficit_m"] + CORRECTION_EXTRA)
    e = table.entries
    e[..., 0] = np.minimum(e[..., 0] + low[..., 0], x_end)            # extend: later = closer to the end
    e[..., 2] = np.maximum(e[..., 2] - low[..., 1], x01)              # retract: closer to x01
    _on_the_image_grid(e)
    table.validate()


#: the image's resolution of a coordinate [m]: firmware_sim.table stores micrometres
IMAGE_RESOLUTION = 1e-6


def _on_the_image_grid(e: np.ndarray) -> np.ndarray:
    """The braking starts (in place) on the image's micrometre grid, each rounded towards its end
    (braking later: the safe side of the cliff): the table the proof passes is then the image
    that is written and flashed.  (The image rounded to
    the nearest micrometre after the proof: an entry clamped to the clearance went 0.4 um towards
    the cliff, and ``table verify --simulate`` refused the generator's own image.)"""
    q = e / IMAGE_RESOLUTION
    # never past the braking end (kept as it is: the end of the stroke, which the searches'
    # braking distances are measured from)
    e[..., 0] = np.minimum(np.ceil(q[..., 0] - 1e-6), np.floor(q[..., 1] + 1e-6)) * IMAGE_RESOLUTION  # extend: later = larger x
    e[..., 2] = np.maximum(np.floor(q[..., 2] + 1e-6), np.ceil(q[..., 3] - 1e-6)) * IMAGE_RESOLUTION  # retract: later = smaller x
    return e


@dataclass
class ProofResult:
    """What :func:`prove_table` found at its points (SI)."""

    points: int
    checks: int
    worst_clearance: float          #: smallest distance of a lookup from its cliff found [m] (lower bound)
    failures: list                  #: points where the lookup plus the clearance crossed the cliff
    v_on_time_max: float
    v_late_max: float
    impact_max: float
    seed: int
    points_per_cell: int
    #: at the nodes: final velocity on time, at the latest switching, largest impact (after the
    #: arrival too), each the worst over the cycle's start states; (nL, nm, np, 2) [m/s]
    node_figures: dict = field(default_factory=dict)
    strokes: int = 0
    seconds: float = 0.0
    #: a screening proof (prove_table's ``screen``): clearance to the cliff only, no figures
    screen: bool = False
    #: strokes asked, the memo's answers included (``strokes``: those simulated)
    asked: int = 0
    #: each point's figures, extend and retract (N, 2): ``near_v`` the arrival velocity braking the
    #: clearance nearer the cliff (-1: it does not arrive), ``impact`` the largest impact on time or
    #: late (inf: a stroke does not arrive; nan when screening); ``q`` the points (N, 3) [SI]
    per_point: dict = field(default_factory=dict)

    @property
    def safe(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        if self.safe and self.screen:
            return (f"{self.points} points clear of the cliff by at least {self.worst_clearance * 1e3:.3f} mm "
                    "(screened: no velocities, no impacts)")
        if self.safe:
            return (f"{self.points} points x {self.checks // max(self.points, 1)} checks safe; clearance to the cliff "
                    f"at least {self.worst_clearance * 1e3:.3f} mm; final velocity on time <= "
                    f"{self.v_on_time_max:.4f} m/s, at the latest switching <= {self.v_late_max:.4f} m/s, every "
                    f"impact <= {self.impact_max:.4f} m/s")
        f = max(self.failures, key=lambda f: f["deficit_m"])
        bad = len({(f["L"], f["m"], f["p"], f["plant"]) for f in self.failures})
        return (f"{bad} of {self.points} points unsafe ({len(self.failures)} of {self.checks} checks); worst at "
                f"L={f['L'] * 1e3:.2f} mm, m={f['m']:.2f} kg, pm={f['p'] * 1e-6:.4f} MPa ({f['direction']}, start "
                f"{f['state']}): the lookup must brake {f['deficit_m'] * 1e3:.3f} mm later to keep its clearance "
                + (f"(it is {-f['clearance_m'] * 1e3:.3f} mm past the cliff)" if f["clearance_m"] < 0 else
                   f"(it is {f['clearance_m'] * 1e3:.3f} mm from the cliff)"))

    def metadata(self) -> dict:
        return {"points": self.points, "checks": self.checks, "seed": self.seed,
                "points_per_cell": self.points_per_cell, "safe": self.safe,
                "worst_clearance_mm": round(self.worst_clearance * 1e3, 4)}

    def promise(self) -> dict:
        """The table's promise: the largest figures over its nodes and the proof's points."""
        return {"v_on_time_max_m_s": round(self.v_on_time_max, 4), "v_late_max_m_s": round(self.v_late_max, 4),
                "max_impact_m_s": round(self.impact_max, 4)}


def _proof_points(table: CoordinateTable, per_cell: int, seed: int):
    """The nodes (C order), then cell centres plus ``per_cell`` random points in every cell:
    (q (N, 3), the cell of each point as index pairs per axis)."""
    rng = np.random.default_rng(seed)
    axes = [np.asarray(table.stroke), np.asarray(table.mass), np.asarray(table.pressure)]
    spans = [[(i, i + 1) for i in range(len(a) - 1)] or [(0, 0)] for a in axes]
    pts = [np.array([(L, m, p) for L in axes[0] for m in axes[1] for p in axes[2]])]
    cells = [((i, i), (j, j), (k, k)) for i in range(len(axes[0])) for j in range(len(axes[1]))
             for k in range(len(axes[2]))]
    for ci in spans[0]:
        for cj in spans[1]:
            for ck in spans[2]:
                lo = np.array([axes[0][ci[0]], axes[1][cj[0]], axes[2][ck[0]]])
                hi = np.array([axes[0][ci[1]], axes[1][cj[1]], axes[2][ck[1]]])
                f = np.vstack([np.full(3, 0.5), rng.random((per_cell, 3))])
                pts.append(lo + (hi - lo) * f)
                cells += [(ci, cj, ck)] * f.shape[0]
    return np.vstack(pts), cells


def prove_table(table: CoordinateTable, *, base: CylinderParams | None = None, points_per_cell: int = 10,
                seed: int = 1, clearance: float | None = None, progress=None, counter=None,
                engine=None, screen: bool = False, points=None) -> ProofResult:
    """Simulate the controller's own lookup between the table's nodes (see the module docstring).

    The cylinder, the cycle, the scan period, the latency, the clearance, the uncertainty set
    (a robust table: every point is simulated for every plant of the set) and the kernel come
    from the image's metadata (``base``/``clearance`` override them).  A point fails where its
    braking start moved a further ``clearance`` towards the cliff turns back (or where the
    lookup itself does); the failures carry the deficit.

    ``screen``: only the strokes near the cliff and those that lead from one start state of the
    cycle to the next (the generator's rounds that find the cells to lower; its last round is
    the whole proof, whose strokes near the cliff it answers from its memo): no figures, and
    ``safe`` says only that every point is clear of the cliff by the clearance.

    ``points``: (q (N, 3) in SI, the cell of each point) instead of the nodes, centres and random
    points (the falsification's candidates, :mod:`tools.falsify`): no node figures then, and the
    result's ``per_point`` holds each point's figures."""
    if _CTX.active:
        return _prove(table, base, points_per_cell, seed, clearance, progress, counter, screen, points)
    with _image_running(table, engine):   # a stroke asked twice runs once
        return _prove(table, base, points_per_cell, seed, clearance, progress, counter, screen, points)


def _image_running(table: CoordinateTable, engine=None):
    """The context the strokes of an image's proof run in: its kernel, an engine for a robust
    image, a memo (a stroke asked twice runs once)."""
    meta = table.metadata
    kern = meta.get("kernel") if isinstance(meta.get("kernel"), dict) else {}
    method, rtol = kern.get("method", "rk4"), kern.get("rtol", 1e-8)
    if method not in ("rk4", "dopri5"):
        raise TableError(f"the image's kernel.method {method!r} is not one of rk4, dopri5")
    if isinstance(rtol, bool) or not isinstance(rtol, (int, float)) or not 1e-12 <= rtol <= 1e-3:
        raise TableError(f"the image's kernel.rtol {rtol!r} is not a number within 1e-12..1e-3")
    if engine is None and isinstance(meta.get("uncertainty"), dict):
        from tools.distribute import InlineEngine
        engine = InlineEngine()
    return _running(engine, method, float(rtol), memo={})


def falsify_table(table: CoordinateTable, *, budget: int, proof: "ProofResult | None" = None,
                  base: CylinderParams | None = None, seed: int | None = None, progress=None, engine=None):
    """The falsification (:mod:`tools.falsify`) of any image: in every cell, searches for the
    cylinder with the least margin to its cliff and the one with the largest impact, with the
    controller's own lookup, scan and latency and the image's cycle (and every plant of its
    uncertainty set), ``budget`` strokes in all; started at ``proof``'s worst points of each cell
    where a proof of the image is given."""
    if seed is None:
        seed = int((table.metadata.get("proof") or {}).get("seed", 1))
    spec = GridSpec((1.0,), (1.0,), (1.0,), seed=seed)
    kw = {"base": base, "progress": progress, "counter": None}
    if _CTX.active:
        return _falsify(table, proof, spec, kw, budget)
    with _image_running(table, engine):
        return _falsify(table, proof, spec, kw, budget)


def _prove(table, base, points_per_cell, seed, clearance, progress, counter, screen=False,
           points=None) -> ProofResult:
    t0 = time.perf_counter()
    meta = table.metadata
    if base is None:
        base = CylinderParams().replace(**{k: float(v) for k, v in meta.get("params", {}).items()
                                           if k in CylinderParams.__dataclass_fields__})
    clearance = float(meta.get("cliff_clearance", 0.05e-3)) if clearance is None else clearance
    period = late_window(meta)
    cyc = meta.get("cycle", {"from_rest": True, "dwell_s": None})
    dwell = None if cyc.get("from_rest", True) else float(cyc.get("dwell_s") or 0.0)
    hold = max(dwell or 0.0, float(meta.get("settle", 0.5)))
    st = Strokes(_strokes, progress, counter)
    n0, h0 = st.count, _CTX.hits
    q, cells = _proof_points(table, points_per_cell, seed) if points is None else points
    q = np.asarray(q, dtype=float).reshape(-1, 3)
    params = [base.replace(L=float(L), m=float(m), pm=float(p)) for L, m, p in q]
    coords = np.array([table.lookup(L, m, p) for L, m, p in q])
    nv = 1
    if isinstance(meta.get("uncertainty"), dict):     # a robust table: every plant at every point
        unc = UncertaintySet.from_dict(meta["uncertainty"], where="the image's uncertainty set").validate(base)
        nv = unc.count()
        params = unc.plants(params)
        q, coords, cells = np.tile(q, (nv, 1)), np.tile(coords, (nv, 1)), cells * nv
    dirs = {"extend": Braking(params, "extend"), "retract": Braking(params, "retract")}
    u = {"extend": dirs["extend"].u(coords[:, 0]), "retract": dirs["retract"].u(coords[:, 2])}
    x2 = {"extend": coords[:, 1], "retract": coords[:, 3]}
    # a braking start never past its braking end (an image may brake to a point before the end:
    # its late strokes then brake over nothing, not past x2)
    u_end = {d: np.maximum(dirs[d].u(x2[d]), 0.0) for d in dirs}

    nn = int(np.prod(table.entries.shape[:3])) if points is None else 0
    at_node = np.arange(len(params)) % (len(params) // nv) < nn

    def side_by_side(direction, y0, cols):
        """Strokes of one start state side by side (one cylinder from one state: the kernel
        shares their start), a column each: (braking distances, hold, latch, arrival only,
        impacts only: None for the nodes' in full (their air is the table's air bill), the other
        points' for their impacts) -> {column name: results}."""
        out = {}
        for rows, imp in ((np.flatnonzero(at_node), False), (np.flatnonzero(~at_node), True)):
            if rows.size == 0:
                continue
            r = st.run(dirs[direction].take(rows), np.stack([c[1][rows] for c in cols], axis=1),
                       None if y0 is None else y0[rows], hold=[c[2] for c in cols], x2=x2[direction][rows],
                       latch=[c[3] for c in cols], arrival_only=[c[4] for c in cols],
                       impacts_only=[imp if c[5] is None else c[5] for c in cols])
            for key, v in r.items():
                out.setdefault(key, np.empty((len(params),) + v.shape[1:], dtype=v.dtype))[rows] = v
        return {c[0]: {key: v[:, j] for key, v in out.items()} for j, c in enumerate(cols)}

    def strokes(direction, y0, lead):
        """A start state's strokes: near the cliff (does it still arrive?), with ``lead`` the
        stroke and dwell that lead to the cycle's next start state, and unless screening on time
        and late.  The late window is the on-time stroke's top speed times the period; the stroke
        to the next state is the same stroke up to its arrival (the same top speed, and after
        the screening rounds a memo's answer), so where there is one the late strokes join the
        others' batch."""
        uu = u[direction]
        cols = [("near", uu + clearance, 0.0, 0.0, True, False)]
        if lead:
            cols.append(("lead", uu, dwell, period, False, False))
        if not screen:
            cols.append(("on", uu, hold, period, False, None))
            if lead:
                vmax = side_by_side(direction, y0, cols[1:2])["lead"]["vmax"]
                cols.append(("late", np.maximum(uu - vmax * period, u_end[direction]), hold, period, False, True))
        out = side_by_side(direction, y0, cols)
        if not screen and not lead:
            late = np.maximum(uu - out["on"]["vmax"] * period, u_end[direction])
            out["late"] = side_by_side(direction, y0, [("late", late, hold, period, False, True)])["late"]
        return out

    # the cycle's start states in order, each from the strokes of the one before it (with the
    # looked-up coordinates themselves)
    if dwell is None:
        order = [("extend", "rest", False), ("retract", "rest", False)]
    else:
        order = [("extend", "rest", True), ("retract", "after the first extend", True),
                 ("extend", "in the cycle", True), ("retract", "in the cycle", False)]
    y0 = None if dwell is None else np.array([initial_state(p, "extend") for p in params])
    failures, checks = [], 0
    v_on_max = v_late_max = imp_max = 0.0
    worst = math.inf
    fig = {k: np.zeros((nn, 2)) for k in ("v_on_time", "v_late", "impact", "air")}
    # every point's own figures (every plant's row): the arrival velocity braking the clearance
    # nearer the cliff (-1 where it does not arrive: the falsification's margin), the largest
    # impact on time or late (inf where a stroke does not arrive)
    pp_near = np.full((len(params), 2), np.inf)
    pp_imp = np.zeros((len(params), 2))

    def nodes(a):   # at the nodes, the worst over the plants of the set
        return np.fmax.reduce(np.asarray(a).reshape(nv, -1)[:, :nn], axis=0)
    rho = 100e3 / (base.R * 293.15)           # ISO 8778 normal conditions
    for direction, name, lead in order:
        di = 0 if direction == "extend" else 1
        start = y0
        uu = u[direction]
        got = strokes(direction, start, lead)
        near, on, late = got["near"], got.get("on"), got.get("late")
        safe = near["ok"]
        checks += len(params)
        pp_near[:, di] = np.minimum(pp_near[:, di], np.where(near["ok"], np.nan_to_num(near["v"], nan=-1.0), -1.0))
        if on is not None:
            checks += 2 * len(params)
            safe = safe & on["ok"]
            v_on_max = max(v_on_max, float(np.nanmax(np.where(on["ok"], on["v"], np.nan), initial=0.0)))
            v_late_max = max(v_late_max, float(np.nanmax(np.where(late["ok"], late["v"], np.nan), initial=0.0)))
            imp_max = max(imp_max, float(np.max(np.where(safe, np.maximum(on["impact"], late["impact"]), 0.0),
                                                initial=0.0)))
            fig["v_on_time"][:, di] = np.fmax(fig["v_on_time"][:, di], nodes(np.where(on["ok"], on["v"], np.nan)))
            fig["v_late"][:, di] = np.fmax(fig["v_late"][:, di], nodes(np.where(late["ok"], late["v"], np.nan)))
            fig["impact"][:, di] = np.maximum(fig["impact"][:, di], nodes(np.maximum(on["impact"], late["impact"])))
            # the air bill: supply air of the stroke on time and its window [NL], the larger start
            fig["air"][:, di] = np.maximum(fig["air"][:, di], nodes(on["air"] / rho * 1e3))
            pp_imp[:, di] = np.maximum(pp_imp[:, di], np.where(safe, np.maximum(on["impact"], late["impact"]), np.inf))
        bad = np.flatnonzero(~safe)
        # how far each point is from its cliff: a lower bound where safe (the clearance);
        # at the unsafe ones, the cliff itself (the deficit that the cell must be lowered by)
        if bad.size:
            w_crit, exact = _deficits(st, dirs[direction].take(bad), uu[bad], None if start is None else start[bad],
                                      x2[direction][bad], clearance, [cells[i] for i in bad], u_end[direction][bad])
            for i, wc, ex in zip(bad, w_crit, exact):
                failures.append({"L": float(q[i, 0]), "m": float(q[i, 1]), "p": float(q[i, 2]),
                                 "direction": direction, "direction_index": di, "state": name,
                                 "plant": int(i // (len(params) // nv)),
                                 "cell": cells[i], "deficit_m": float(clearance - wc), "clearance_m": float(wc),
                                 "exact": bool(ex)})
                worst = min(worst, float(wc))
        if np.any(safe):
            worst = min(worst, clearance)
        if lead:
            y0 = got["lead"]["y_end"]
    res = ProofResult(points=len(params), checks=checks, worst_clearance=worst if math.isfinite(worst) else clearance,
                      failures=failures, v_on_time_max=v_on_max, v_late_max=v_late_max, impact_max=imp_max, seed=seed,
                      points_per_cell=points_per_cell,
                      node_figures={} if points is not None else
                      {k: v.reshape(table.entries.shape[:3] + (2,)) for k, v in fig.items()},
                      screen=bool(screen))
    n1 = len(params) // nv     # each point's worst over the plants of the set
    res.per_point = {"near_v": pp_near.reshape(nv, n1, 2).min(axis=0), "q": q[:n1],
                     "impact": np.nan if screen else pp_imp.reshape(nv, n1, 2).max(axis=0)}
    if screen:      # nothing measured but the clearance: no figure claims a value
        res.v_on_time_max = res.v_late_max = res.impact_max = math.nan
        res.node_figures = {k: np.full_like(v, np.nan) for k, v in res.node_figures.items()}
    res.strokes = (st.count - n0) - (_CTX.hits - h0)
    res.asked = st.count - n0          # the memo's answers too: the same whatever the memo holds
    res.seconds = time.perf_counter() - t0
    return res


#: the deficit search's first round: distances below the looked-up braking start plus the
#: clearance, from this [m] growing geometrically to the whole braking distance
DEFICIT_FIRST = 5e-6
DEFICIT_RESOLUTION = 1e-6


def _deficits(st: Strokes, d: Braking, u, y0, x2, clearance: float, cells: list, u_floor=None):
    """Where the cliff lies at proof points that failed: w (n,), the cliff's braking distance
    less the looked-up one (the point's clearance: the cell must come down by clearance - w),
    and which of them are exact.  Only each cell's largest deficit is wanted (it lowers the
    cell's nodes): a point whose cliff is known to lie above its cell's smallest stops there
    (its w a lower bound: ``exact`` False), the cell's own to DEFICIT_RESOLUTION.  A first round
    at geometric steps below the clearance (deficits are micrometres to millimetres), then
    k-section."""
    n = len(d)

    def ok_(W, rows):   # does it still arrive braking w further than the lookup?
        floor = 0.0 if u_floor is None else np.asarray(u_floor)[rows, None]
        return st.run(d.take(rows), np.maximum(u[rows, None] + W, floor), None if y0 is None else y0[rows], 0.0,
                      x2=x2[rows], arrival_only=True)["ok"]
    W = cliff.below(u + clearance, DEFICIT_FIRST) - u[:, None]     # ascending, from u = 0 to the clearance
    lo, hi = cliff.first_false(ok_(W, np.arange(n)), W, -u, clearance)
    ids = {c: j for j, c in enumerate(dict.fromkeys(map(str, cells)))}
    groups = np.array([ids[str(c)] for c in cells])
    lo, hi = cliff.bisect(ok_, lo, hi, DEFICIT_RESOLUTION, _k_section(), groups, "min")
    return lo, hi - lo <= DEFICIT_RESOLUTION


def coordinates_for(params: CylinderParams, *, scan_period: float = 1e-3, latency: float = 0.0,
                    dwell: float | None = 0.3, target_velocity: float = 0.03,
                    cliff_clearance: float = 0.05e-3) -> tuple[tuple, tuple, dict]:
    """The table generator's rule for one cylinder: ((extend x1, x2), (retract x1, x2)) [m] and
    the figures of the entry (velocities on time, at the latest switching, largest impact).

    Remembered by value for the life of the process (the 64 latest): a program that runs the
    bench again and again on one cylinder (a sweep over scan periods, faults or buses; the
    tests) searches its cliff once per set of arguments, not once per run."""
    spec = GridSpec((params.L,), (params.m,), (params.pm,), load=params.P, target_velocity=target_velocity,
                    scan_period=scan_period, latency=latency, cliff_clearance=cliff_clearance, dwell=dwell)
    e, r, info = _coordinates_for(params, spec.validate())   # refused by name, never remembered
    return e, r, {k: list(v) for k, v in info}


@functools.lru_cache(maxsize=64)
def _coordinates_for(params, spec):
    """:func:`coordinates_for` of a validated one-cylinder spec (both frozen: the memo's key);
    the figures as pairs of tuples, which no caller can change."""
    cyl = [params]
    e, r = _cycle_entries(Strokes(_strokes), cyl, spec)
    ext, ret = Braking(cyl, "extend"), Braking(cyl, "retract")
    info = {"v_on_time_m_s": [float(e["v_on_time"][0]), float(r["v_on_time"][0])],
            "v_late_m_s": [float(e["v_worst"][0]), float(r["v_worst"][0])],
            "max_impact_m_s": [float(e["impact"][0]), float(r["impact"][0])],
            "critical_mm": [float(ext.x1(e["u_crit"])[0] * 1e3), float(ret.x1(r["u_crit"])[0] * 1e3)]}
    return ((float(ext.x1(e["u"])[0]), float(ext.far[0])), (float(ret.x1(r["u"])[0]), float(ret.far[0])),
            tuple((k, tuple(v)) for k, v in info.items()))


FEATURES = ("1", "L", "m", "p", "L*m", "L^2", "m^2")


def _features(L, m, p):
    return np.stack([np.ones_like(L), L, m, p, L * m, L * L, m * m], axis=-1)


def fit_relation(table: CoordinateTable) -> dict:
    """x1/L of the extend stroke as a quadratic in L [m], m [kg], p [MPa]; coefficients and error."""
    L, M, P = np.meshgrid(table.stroke, table.mass, table.pressure * 1e-6, indexing="ij")
    y = (table.entries[..., 0] / table.stroke[:, None, None]).reshape(-1)
    X = _features(L.reshape(-1), M.reshape(-1), P.reshape(-1))
    used = [i for i in range(X.shape[1]) if np.ptp(X[:, i]) > 0 or i == 0]
    # keep the system well posed on small grids: no more terms than points
    used = used[:max(1, min(len(used), len(y)))]
    coef, *_ = np.linalg.lstsq(X[:, used], y, rcond=None)
    pred = X[:, used] @ coef
    err = pred - y
    return {"target": "extend x1/L", "units": "L in m, m in kg, p in MPa",
            "terms": [FEATURES[i] for i in used], "coefficients": [float(c) for c in coef],
            "rms_error": float(np.sqrt(np.mean(err ** 2))), "max_error": float(np.max(np.abs(err))),
            "points": int(len(y))}


ENTRY_FIGURES = (("v_on_time_m_s", "on time"), ("v_late_m_s", "at the latest switching"),
                 ("max_impact_m_s", "largest impact"), ("air_supply_nl", "supply air of the stroke and its dwell"))


def table_rows(table: CoordinateTable) -> list[dict]:
    """One row per grid point, in user units, with the entry's figures where the image has them
    (final velocity on time and at the latest switching, largest impact; extend and retract)."""
    figs = table.metadata.get("entries") if isinstance(table.metadata.get("entries"), dict) else {}
    rows = []
    n = 0
    for i, L in enumerate(table.stroke):
        for j, m in enumerate(table.mass):
            for k, p in enumerate(table.pressure):
                e = table.entries[i, j, k]
                row = {"stroke_mm": round(L * 1e3, 3), "mass_kg": round(m, 3), "pressure_mpa": round(p * 1e-6, 6),
                       "extend_x1_mm": round(e[0] * 1e3, 3), "extend_x2_mm": round(e[1] * 1e3, 3),
                       "retract_x1_mm": round(e[2] * 1e3, 3), "retract_x2_mm": round(e[3] * 1e3, 3),
                       "extend_x1_over_L": round(e[0] / L, 6)}
                for key, _ in ENTRY_FIGURES:
                    vals = figs.get(key)
                    ok = isinstance(vals, list) and len(vals) >= 2 * (n + 1)
                    row["extend_" + key] = vals[2 * n] if ok else None
                    row["retract_" + key] = vals[2 * n + 1] if ok else None
                rows.append(row)
                n += 1
    return rows


def write_outputs(result: TableResult, stem: str) -> dict:
    """stem.bin (raw image), stem.hex (Intel HEX at FLASH_ADDRESS), stem.csv, stem.json: all four
    or none (:func:`dbc.options.write_files`)."""
    import bincopy
    image = pack(result.table)
    paths = {"bin": stem + ".bin", "hex": stem + ".hex", "csv": stem + ".csv", "json": stem + ".json"}
    bf = bincopy.BinFile()
    bf.add_binary(image, address=FLASH_ADDRESS)
    rows = table_rows(result.table)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    doc = {"sequence": result.table.sequence, "flash_address": f"0x{FLASH_ADDRESS:08X}",
           "image_bytes": len(image), "metadata": result.table.metadata, "fit": result.fit,
           "entries": rows, "x_critical_mm": np.round(result.x_critical * 1e3, 3).tolist(),
           "proof": None if result.proof is None else {"summary": result.proof.summary(),
                                                       **result.proof.metadata()},
           "seconds": round(result.seconds, 2), "proof_seconds": round(result.proof_seconds, 2)}
    # serialised whole before the file is opened; a value JSON cannot hold (NaN) is null
    text = json.dumps(_json_safe(doc), indent=1, allow_nan=False, default=lambda o: None)
    # the four files as one set: all of them or none (an old set stays whole on a full disk)
    write_files({paths["bin"]: image, paths["hex"]: bf.as_ihex(), paths["csv"]: buf.getvalue(),
                 paths["json"]: text}, "--out")
    return paths


def _json_safe(o):
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def read_image(path: str, option: str = "table") -> bytes:
    """The raw image from a .bin or an Intel HEX file (.hex/.ihex) written at FLASH_ADDRESS, read
    under the file rules (:func:`dbc.options.read_input`: a regular file, bounded)."""
    raw = read_input(path, option)
    if path.lower().endswith((".hex", ".ihex")):
        import bincopy
        bf = bincopy.BinFile()
        try:
            bf.add_ihex(raw.decode("ascii"))
        except Exception as e:
            raise TableError(f"{path}: not a valid Intel HEX file: {e}") from None
        if bf.minimum_address is None:
            raise TableError(f"{path}: the Intel HEX file holds no data")
        if bf.minimum_address != FLASH_ADDRESS:
            raise TableError(f"{path}: image starts at 0x{bf.minimum_address:08X}, expected 0x{FLASH_ADDRESS:08X}")
        from firmware_sim.table import MAX_IMAGE
        span = bf.maximum_address - bf.minimum_address
        if span > MAX_IMAGE:          # a sparse file: a few records far apart would fill memory
            raise TableError(f"{path}: the Intel HEX file spans {span} bytes from 0x{FLASH_ADDRESS:08X}, more than "
                             f"an image's {MAX_IMAGE}")
        return bytes(bf.as_binary())
    return raw


def load_image(path: str, option: str = "table") -> tuple[bytes, CoordinateTable]:
    """The raw image of ``path`` (:func:`read_image`) and the table it holds, checked as the
    controller checks it; a refusal names the file."""
    image = read_image(path, option)
    try:
        return image, unpack(image)
    except TableError as e:
        raise type(e)(f"{path}: {e}") from None
