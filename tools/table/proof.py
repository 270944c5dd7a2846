"""The proof that a table is safe between its nodes and the promise it makes: the controller's
own lookup simulated at every cell's centre and random points (:func:`prove_table`), the cells
lowered where it fails, the falsification's searches (:func:`falsify_table`, :mod:`tools.falsify`)
and the refusal of a table whose promise is above the limit (see the package docstring)."""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.table import CoordinateTable, TableError, late_window
from plant import CylinderParams
from plant.layout import X
from plant.model import initial_state
from tools import cliff
from tools.report import HELD_TRAVEL    # a held end: at the hold's end at most this off its stop [m]
from tools.cliff import Braking
from tools.robust import UncertaintySet

from .bound import BoundedGrid
from .engine import RunnerStrokes, StrokeRunner
from .image import _on_the_image_grid, image_params
from .program import program_view
from .spec import GridSpec

__all__ = ["ProofResult", "prove_table", "falsify_table", "FALSIFY_PER_CELL"]


#: a cell whose proof fails is lowered by its deficit plus this [m]
CORRECTION_EXTRA = 5e-6


#: the falsification's budget where the spec gives none: strokes a cell
FALSIFY_PER_CELL = 1000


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
    #: a table of programs: the least holding force beyond the load over each whole cell
    #: (cells..., 2: extend, retract) [N], :func:`hold_bound`; None where the proof has none
    hold_bound: np.ndarray | None = None
    #: a table of programs: the most supply air a stroke on time over each whole cell (cells...,
    #: 2) [NL], the same bound from above
    air_bound: np.ndarray | None = None
    #: rounds of the cycle the proof ran (the first from rest; 1: strokes from rest only) and the
    #: last round's drift of the start states ({"pressure_pa", "temperature_k"}; None: one round)
    cycle_rounds: int = 1
    cycle_drift: dict | None = None

    @property
    def cycle_converged(self) -> bool:
        """The cycle's start states reached their periodic state within CYCLE_DP and CYCLE_DT
        (True where the proof's strokes start from rest only)."""
        return self.cycle_drift is None or _settled(self.cycle_drift)

    @property
    def safe(self) -> bool:
        return not self.failures

    def cycle_text(self) -> str:
        """The cycle the proof ran, for people ('' where its strokes start from rest only)."""
        d = self.cycle_drift
        if d is None:
            return ""
        if self.cycle_converged:
            return f"; the cycle over {self.cycle_rounds} rounds (the first from rest), settled"
        return (f"; the cycle over {self.cycle_rounds} rounds (the first from rest) NOT SETTLED: the last round's "
                f"start states moved {d['pressure_pa']:.0f} Pa, {d['temperature_k']:.3f} K (later cycles are not "
                "simulated)")

    def summary(self) -> str:
        return self._summary() + self.cycle_text()

    def _summary(self) -> str:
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
        out = {"points": self.points, "checks": self.checks, "seed": self.seed,
               "points_per_cell": self.points_per_cell, "safe": self.safe,
               "worst_clearance_mm": round(self.worst_clearance * 1e3, 4), "cycle_rounds": self.cycle_rounds}
        if self.cycle_drift is not None:
            d = self.cycle_drift
            out["cycle_drift"] = {"pressure_pa": round(d["pressure_pa"], 1),
                                  "temperature_k": round(d["temperature_k"], 3),
                                  "pressure_left_pa": _round_or_none(d["pressure_left_pa"], 1),
                                  "temperature_left_k": _round_or_none(d["temperature_left_k"], 3),
                                  "converged": self.cycle_converged}
        return out

    def promise(self) -> dict:
        """The table's promise: the largest figures over its nodes and the proof's points."""
        return {"v_on_time_max_m_s": round(self.v_on_time_max, 4), "v_late_max_m_s": round(self.v_late_max, 4),
                "max_impact_m_s": round(self.impact_max, 4)}


#: the proof's cycle runs rounds (the first from rest) until its start states are within these of
#: the cycle's periodic state in every chamber's pressure [Pa] and temperature [K] (a program's
#: trapped air, and the adiabatic model's cooling, drift from cycle to cycle: 0.47 K from the second
#: round to the third on a 400 mm, 350 kg, 0.6 MPa 4/2 cylinder, its on-time velocity 0.4 mm/s
#: higher), at most CYCLE_ROUNDS rounds.  The distance to the periodic state is estimated from the
#: last two rounds' drifts as a geometric tail (drift x r / (1 - r), r their ratio); after the
#: first round in the cycle, with one drift known, the drift itself must be within a quarter of
#: the tolerance
CYCLE_DP = 100.0
CYCLE_DT = 0.1
CYCLE_ROUNDS = 6


def _cycle_drift(a: np.ndarray, b: np.ndarray, before: dict | None = None) -> dict:
    """How far the start states ``b`` are from ``a``: the largest change of a chamber's pressure
    [Pa] and temperature [K] over the points (rows with a stroke that did not arrive: nan, left
    out), and the estimated distance left to the periodic state of each (``before``: the previous
    round's drift; none: 4 times the drift, the quarter-tolerance rule)."""
    from plant.layout import P1, P2, T1, T2
    d = np.abs(np.asarray(b, dtype=float) - np.asarray(a, dtype=float))
    out = {"pressure_pa": float(np.nanmax(d[:, [P1, P2]], initial=0.0)),
           "temperature_k": float(np.nanmax(d[:, [T1, T2]], initial=0.0))}
    for k in ("pressure_pa", "temperature_k"):
        now = out[k]
        if before is None:
            left = 4.0 * now
        else:
            r = now / before[k] if before[k] > 0 else (0.0 if now == 0 else math.inf)
            left = max(now, now * r / (1.0 - r)) if r < 1.0 else math.inf
        out[k.replace("_", "_left_", 1)] = left
    return out


def _settled(drift: dict) -> bool:
    """The cycle's start states are within CYCLE_DP and CYCLE_DT of their periodic state (by
    :func:`_cycle_drift`'s estimate)."""
    return drift["pressure_left_pa"] <= CYCLE_DP and drift["temperature_left_k"] <= CYCLE_DT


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


def _image_runner(table, runner, engine) -> StrokeRunner:
    """The runner of an image's strokes: the one given, if it runs the image's kernel, else a new
    one for the image."""
    own = StrokeRunner.for_image(table, engine if runner is None else None)
    return own if runner is None else runner.check(own.method, own.rtol, engine, "the image", own.rule)


def prove_table(table: CoordinateTable, *, base: CylinderParams | None = None, points_per_cell: int = 10,
                seed: int = 1, clearance: float | None = None, progress=None, runner: StrokeRunner | None = None,
                engine=None, screen: bool = False, points=None) -> ProofResult:
    """Simulate the controller's own lookup between the table's nodes (see the package docstring).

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
    result's ``per_point`` holds each point's figures.

    ``runner``: the :class:`tools.table.StrokeRunner` the strokes run with (its kernel, engine,
    memo and stroke count: the generator's, say); None: one made for the image
    (:meth:`StrokeRunner.for_image`, with ``engine``), with a memo of its own (a stroke asked
    twice runs once).  A table of programs is proved as its 4/2 view (:func:`tools.table.program.program_view`:
    each direction's braking coordinate and braking end, the other coordinates by its rule)."""
    table = program_view(table)
    runner = _image_runner(table, runner, engine)
    return _prove(table, runner.strokes(progress), base, points_per_cell, seed, clearance, screen, points)


def falsify_table(table: CoordinateTable, *, budget: int, proof: "ProofResult | None" = None,
                  base: CylinderParams | None = None, seed: int | None = None, progress=None, engine=None,
                  runner: StrokeRunner | None = None):
    """The falsification (:mod:`tools.falsify`) of any image: in every cell, searches for the
    cylinder with the least margin to its cliff and the one with the largest impact, with the
    controller's own lookup, scan and latency and the image's cycle (and every plant of its
    uncertainty set), ``budget`` strokes in all; started at ``proof``'s worst points of each cell
    where a proof of the image is given.  ``runner``: as :func:`prove_table`'s."""
    table = program_view(table)
    if seed is None:
        seed = int((table.metadata.get("proof") or {}).get("seed", 1))
    spec = GridSpec((1.0,), (1.0,), (1.0,), seed=seed)
    runner = _image_runner(table, runner, engine)
    return _falsify(table, proof, spec, {"base": base, "progress": progress, "runner": runner}, budget)


def _prove(table, st: RunnerStrokes, base, points_per_cell, seed, clearance, screen=False,
           points=None) -> ProofResult:
    t0 = time.perf_counter()
    n0, h0 = st.count, st.runner.hits
    pt = _ProofPoints.of(table, st, base, (points_per_cell, seed, points), clearance, screen)
    tally = _Tally.start(pt)
    # the cycle's start states in order, each from the strokes of the one before it (with the
    # looked-up coordinates themselves): from rest, then rounds in the cycle until a round's
    # start states are its successor's (the cycle's periodic state), at most CYCLE_ROUNDS
    rounds, drift = 1, None
    if pt.dwell is None:
        for direction in ("extend", "retract"):
            tally.add(pt, direction, "rest", None, pt.strokes(direction, None, False))
    else:
        y0 = np.array([initial_state(p, "extend") for p in pt.params])
        for direction, name in (("extend", "rest"), ("retract", "after the first extend")):
            got = pt.strokes(direction, y0, True)
            tally.add(pt, direction, name, y0, got)
            y0 = got["lead"]["y_end"]
        before = None
        while rounds < CYCLE_ROUNDS:
            rounds += 1
            start, name = y0, "in the cycle" if rounds == 2 else f"in the cycle, round {rounds}"
            for direction in ("extend", "retract"):
                got = pt.strokes(direction, y0, True)
                tally.add(pt, direction, name, y0, got)
                y0 = got["lead"]["y_end"]
            drift = _cycle_drift(start, y0, before)
            if _settled(drift):
                break
            before = drift
    res = tally.result(pt, seed, points_per_cell, points is not None)
    res.cycle_rounds, res.cycle_drift = rounds, drift
    res.strokes = (st.count - n0) - (st.runner.hits - h0)
    res.asked = st.count - n0          # the memo's answers too: the same whatever the memo holds
    res.seconds = time.perf_counter() - t0
    return res


@dataclass
class _ProofPoints:
    """One proof's points and what their strokes need: the points ``q`` (N, 3) (a robust
    table's every plant at every point, plant-major rows), their cells and cylinders, the
    looked-up braking distances ``u`` and braking ends ``x2`` per direction (``u_end``: a braking
    start never past its braking end), which rows are the nodes, and the image's cycle."""

    st: RunnerStrokes
    q: np.ndarray
    cells: list
    params: list
    nv: int
    dirs: dict
    u: dict
    x2: dict
    u_end: dict
    nn: int                 #: nodes (0: the falsification's points)
    at_node: np.ndarray
    clearance: float
    period: float           #: the late window
    dwell: float | None
    hold: float
    screen: bool
    rho: float              #: air at ISO 8778 normal conditions [kg/m^3]
    grid_shape: tuple       #: the image's nodes (nL, nm, np)
    axes: tuple = ()        #: the image's axes (stroke, mass, supply) [SI]

    @classmethod
    def of(cls, table, st, base, which, clearance, screen) -> "_ProofPoints":
        """``which``: (points per cell, seed, the points given or None)."""
        points_per_cell, seed, points = which
        meta = table.metadata
        if base is None:
            base = image_params(table)
        clearance = float(meta.get("cliff_clearance", 0.05e-3)) if clearance is None else clearance
        cyc = meta.get("cycle", {"from_rest": True, "dwell_s": None})
        dwell = None if cyc.get("from_rest", True) else float(cyc.get("dwell_s") or 0.0)
        hold = max(dwell or 0.0, float(meta.get("settle", 0.5)))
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
        return cls(st, q, cells, params, nv, dirs, u, x2, u_end, nn, at_node, clearance, late_window(meta), dwell,
                   hold, bool(screen), 100e3 / (base.R * 293.15), table.entries.shape[:3],
                   (table.stroke, table.mass, table.pressure))

    def late_masks(self, direction: str) -> list | None:
        """A table of programs' lateness corners: which of the direction's program coordinates
        switch late, every combination but all on time (a sampled controller sees each
        coordinate in a scan of its own, so each is late on its own: the cutoff late with the
        braking end on time, and so on).  A 4/2 table's whose braking end lies before the end of
        the stroke: its braking start's and its braking end's (each late on its own and both:
        a late braking end brakes longer); None for the other 4/2 tables (their late stroke moves
        the braking start, the only coordinate a stroke switches at before its arrival)."""
        rule = self.st.runner.rule
        if rule is None:
            d = self.dirs[direction]
            if not np.any(np.abs(self.x2[direction] - d.end) > 1e-9):
                return None
            k = 2
        else:
            k = rule.program(direction).ncoords
        return [np.array(m, dtype=float) for m in itertools.product((0.0, 1.0), repeat=k) if any(m)]

    def side_by_side(self, direction, y0, cols):
        """Strokes of one start state side by side (one cylinder from one state: the kernel
        shares their start), a column each: (braking distances, hold, latch, arrival only,
        impacts only: None for the nodes' in full (their air is the table's air bill), the other
        points' for their impacts[, the program coordinates' lateness (n, ncoords) [m]]) ->
        {column name: results}."""
        out = {}
        shifts = [c[6] if len(c) > 6 else None for c in cols]
        nc = next((s.shape[1] for s in shifts if s is not None), 0)
        for rows, imp in ((np.flatnonzero(self.at_node), False), (np.flatnonzero(~self.at_node), True)):
            if rows.size == 0:
                continue
            shift = None if not nc else \
                np.stack([np.zeros((rows.size, nc)) if s is None else s[rows] for s in shifts], axis=1)
            r = self.st.run(self.dirs[direction].take(rows), np.stack([c[1][rows] for c in cols], axis=1),
                            None if y0 is None else y0[rows], hold=[c[2] for c in cols],
                            x2=self.x2[direction][rows], latch=[c[3] for c in cols],
                            arrival_only=[c[4] for c in cols],
                            impacts_only=[imp if c[5] is None else c[5] for c in cols], shift=shift)
            for key, v in r.items():
                out.setdefault(key, np.empty((len(self.params),) + v.shape[1:], dtype=v.dtype))[rows] = v
        return {c[0]: {key: v[:, j] for key, v in out.items()} for j, c in enumerate(cols)}

    def strokes(self, direction, y0, lead):
        """A start state's strokes: near the cliff (does it still arrive?), with ``lead`` the
        stroke and dwell that lead to the cycle's next start state, and unless screening on time
        and late.  The late window is the on-time stroke's top speed times the period; the stroke
        to the next state is the same stroke up to its arrival (the same top speed, and after
        the screening rounds a memo's answer), so where there is one the late strokes join the
        others' batch."""
        uu, period, hold, u_end = self.u[direction], self.period, self.hold, self.u_end[direction]
        masks = self.late_masks(direction)
        cols = [("near", uu + self.clearance, 0.0, 0.0, True, False)]
        if lead:
            cols.append(("lead", uu, self.dwell, period, False, False))
        # the corners whose coordinates after the braking coordinate (the braking end) are on
        # time: each coordinate up to the braking coordinate late by the stroke's top speed
        # times the late window (the speed there is no more)
        b = None if masks is None else self.brake_index(direction)
        first = [] if masks is None else [j for j, m in enumerate(masks) if not m[b + 1:].any()]

        def late_cols(vmax):
            if masks is None:
                return [("late", np.maximum(uu - vmax * period, u_end), hold, period, False, True)]
            return [(f"late {j}", uu, hold, period, False, True, (vmax * period)[:, None] * masks[j][None, :])
                    for j in first]
        if not self.screen:
            # a table of programs: every point's hold in full (its holding force is bounded over
            # the cells, hold_bound); else the nodes' only (the air bill), the rest for impacts
            cols.append(("on", uu, hold, period, False, False if self.st.runner.rule is not None else None))
            if lead:
                cols += late_cols(self.side_by_side(direction, y0, cols[1:2])["lead"]["vmax"])
        out = self.side_by_side(direction, y0, cols)
        if not self.screen and not lead:
            out.update(self.side_by_side(direction, y0, late_cols(out["on"]["vmax"])))
        if masks is not None and not self.screen:
            # each corner's shift; those with the braking end late by its own speed in the stroke
            # whose earlier coordinates are as in that corner (the sampled controller sees the
            # braking end cross at that speed), which the strokes above ran
            window = {j: _corner_window(masks[j], b, out, period, first, masks) for j in range(len(masks))}
            after = [(f"late {j}", uu, hold, period, False, True, window[j]) for j in range(len(masks))
                     if j not in first]
            if after:
                out.update(self.side_by_side(direction, y0, after))
            out["late"] = _worst_corner([out.pop(f"late {j}") for j in range(len(masks))], masks, window)
        return out

    def brake_index(self, direction: str) -> int:
        """The braking coordinate's index among the direction's coordinates (a table of
        programs'; the 4/2's braking start is its first)."""
        rule = self.st.runner.rule
        return 0 if rule is None else rule.program(direction).brake - 1

    def nodes(self, a):
        """At the nodes, the worst over the plants of the set."""
        return np.fmax.reduce(np.asarray(a).reshape(self.nv, -1)[:, :self.nn], axis=0)


def _corner_window(mask, brake: int, out: dict, period: float, first: list, masks: list) -> np.ndarray:
    """A lateness corner's shift (n, ncoords) [m]: each coordinate up to the braking coordinate
    ``brake`` its mask times the on-time stroke's top speed times the late window; each after it
    its mask times its own crossing speed in the corner whose earlier coordinates are this one's
    (those after on time: the on-time stroke where none is late) times the late window."""
    vmax = out["on"]["vmax"]
    pre = np.array(mask, dtype=float)
    pre[brake + 1:] = 0.0
    if not pre.any():
        vsw = out["on"]["vswitch"]
    else:
        j = next(i for i in first if np.array_equal(masks[i], pre))
        vsw = out[f"late {j}"]["vswitch"]
    vsw = np.nan_to_num(np.asarray(vsw, dtype=float), nan=0.0)
    w = np.empty((len(vmax), len(mask)))
    w[:, :brake + 1] = (vmax * period)[:, None]
    w[:, brake + 1:] = (vsw * period)[:, None]
    return w * np.asarray(mask, dtype=float)[None, :]


def _worst_corner(parts: list, masks: list, window: dict) -> dict:
    """The lateness corners' strokes as one late stroke: it arrives where every corner arrives
    without turning back, its velocity and impact the largest; ``fails`` (corners, n) which
    corners do not arrive, ``shifts`` (corners, n, ncoords) [m] each corner's lateness
    (``window``), which a failing corner's deficit search runs."""
    oks = np.array([p["ok"] for p in parts])
    return {"ok": oks.all(axis=0),
            "v": np.fmax.reduce([np.where(p["ok"], p["v"], np.nan) for p in parts]),
            "impact": np.maximum.reduce([p["impact"] for p in parts]),
            "vmax": np.maximum.reduce([p["vmax"] for p in parts]),
            "fails": ~oks, "shifts": np.array([window[j] for j in range(len(masks))])}


def _late_text(mask, program=None) -> str:
    """Which coordinates of a lateness corner are late, for people: each by its number and, for a
    program of the independent ports, the switching it makes ('coordinates 1 (SE>CE), 3 (CC>CE)
    of 3 late')."""
    from dbc.valves import port_name

    def name(i):
        if program is None or not getattr(program, "ports", False):
            return str(i + 1)
        return f"{i + 1} ({port_name(program.states[i])}>{port_name(program.states[i + 1])})"
    late = [name(i) for i, v in enumerate(mask) if v]
    return f"coordinate{'s' if len(late) > 1 else ''} {', '.join(late)} of {len(mask)} late"


@dataclass
class _Tally:
    """What a proof has found so far: its failures and checks, the largest figures, the nodes'
    figures (``fig``) and every point's own (every plant's row): ``pp_near`` the arrival velocity
    braking the clearance nearer the cliff (-1 where it does not arrive: the falsification's
    margin), ``pp_imp`` the largest impact on time or late (inf where a stroke does not arrive)."""

    fig: dict
    pp_near: np.ndarray
    pp_imp: np.ndarray
    pp_hold: np.ndarray       #: each point's holding force beyond the load, the least over its starts [N]
    pp_air: np.ndarray         #: each point's supply air a stroke on time, the most over its starts [NL]
    failures: list = field(default_factory=list)
    checks: int = 0
    v_on_max: float = 0.0
    v_late_max: float = 0.0
    imp_max: float = 0.0
    worst: float = math.inf

    @classmethod
    def start(cls, pt: _ProofPoints) -> "_Tally":
        n = len(pt.params)
        fig = {k: np.zeros((pt.nn, 2)) for k in ("v_on_time", "v_late", "impact", "air")}
        fig["hold"] = np.full((pt.nn, 2), np.inf)
        return cls(fig, np.full((n, 2), np.inf), np.zeros((n, 2)), np.full((n, 2), np.inf), np.zeros((n, 2)))

    def add(self, pt: _ProofPoints, direction: str, name: str, start, got: dict) -> None:
        """A start state's strokes (:meth:`_ProofPoints.strokes`): their figures, and where a
        point is not safe, how far its cliff is (the deficit its cell must be lowered by)."""
        di = 0 if direction == "extend" else 1
        near, on, late = got["near"], got.get("on"), got.get("late")
        safe = near["ok"]
        n = len(pt.params)
        self.checks += n
        self.pp_near[:, di] = np.minimum(self.pp_near[:, di], np.where(near["ok"], np.nan_to_num(near["v"], nan=-1.0),
                                                                       -1.0))
        corners = None
        if on is not None:
            self.checks += 2 * n
            safe = safe & on["ok"]
            if "fails" in late:        # a table of programs: every lateness corner arrives
                self.checks += n * (len(pt.late_masks(direction)) - 1)
                # a point near the cliff on time is lowered for that; one that arrives on time and
                # near it but not with some corner's lateness, for the deepest of those corners' cliffs
                corners = (late["fails"] & (near["ok"] & on["ok"])[None, :], late["shifts"])
                safe = safe & late["ok"]
            self._figures(pt, di, on, late, safe)
        bad = np.flatnonzero(~safe)
        # how far each point is from its cliff: a lower bound where safe (the clearance);
        # at the unsafe ones, the cliff itself (the deficit that the cell must be lowered by)
        if bad.size:
            self._failures(pt, (direction, name, di), bad, start, corners)
        if np.any(safe):
            self.worst = min(self.worst, pt.clearance)

    def _figures(self, pt: _ProofPoints, di: int, on: dict, late: dict, safe) -> None:
        fig, nodes = self.fig, pt.nodes
        self.v_on_max = max(self.v_on_max, float(np.nanmax(np.where(on["ok"], on["v"], np.nan), initial=0.0)))
        self.v_late_max = max(self.v_late_max, float(np.nanmax(np.where(late["ok"], late["v"], np.nan), initial=0.0)))
        self.imp_max = max(self.imp_max, float(np.max(np.where(safe, np.maximum(on["impact"], late["impact"]), 0.0),
                                                      initial=0.0)))
        fig["v_on_time"][:, di] = np.fmax(fig["v_on_time"][:, di], nodes(np.where(on["ok"], on["v"], np.nan)))
        fig["v_late"][:, di] = np.fmax(fig["v_late"][:, di], nodes(np.where(late["ok"], late["v"], np.nan)))
        fig["impact"][:, di] = np.maximum(fig["impact"][:, di], nodes(np.maximum(on["impact"], late["impact"])))
        # the air bill: supply air of the stroke on time and its window [NL], the larger start
        fig["air"][:, di] = np.maximum(fig["air"][:, di], nodes(on["air"] / pt.rho * 1e3))
        # the net force pressing the piston onto its stop at the hold's end [N]: the air's less the
        # load at the extended end, with it at the retracted one (the smallest over the start
        # states); a stroke that does not arrive, or whose piston is more than HELD_TRAVEL off its
        # stop there (a hold that drives it away, say), holds nothing
        y = on["y_end"]
        F1, F2, P = (np.array([getattr(p, a) for p in pt.params]) for a in ("F1", "F2", "P"))
        stop = np.array([p.x_end if di == 0 else p.x_start for p in pt.params])
        press = (y[:, 0] * F1 - y[:, 2] * F2 - P) * (1.0 if di == 0 else -1.0)
        on_stop = np.abs(y[:, X] - stop) <= HELD_TRAVEL
        press = np.where(on["ok"] & on_stop & np.isfinite(press), press, -np.inf)
        fig["hold"][:, di] = np.minimum(fig["hold"][:, di], -pt.nodes(-press))
        self.pp_hold[:, di] = np.minimum(self.pp_hold[:, di], press)
        self.pp_air[:, di] = np.fmax(self.pp_air[:, di], np.where(on["ok"], on["air"] / pt.rho * 1e3, np.inf))
        self.pp_imp[:, di] = np.maximum(self.pp_imp[:, di],
                                        np.where(safe, np.maximum(on["impact"], late["impact"]), np.inf))

    def _failures(self, pt: _ProofPoints, where: tuple, bad, start, corners=None) -> None:
        """``where``: (direction, the start state's name, direction index).  ``corners``: a table
        of programs' (fails (corners, n), shifts (corners, n, ncoords)): a bad point that arrives
        on time and near the cliff failed at the corners it fails, and its deficit is the deepest
        of their cliffs (each searched with its corner's lateness); the others' is on time."""
        direction, state, di = where
        q, cells = pt.q, pt.cells

        def deficits(rows, shift):
            return _deficits(pt.st, pt.dirs[direction].take(rows), pt.u[direction][rows],
                             None if start is None else start[rows], pt.x2[direction][rows], pt.clearance,
                             [cells[i] for i in rows], pt.u_end[direction][rows], shift)
        late_only = np.zeros(len(bad), dtype=bool) if corners is None else corners[0][:, bad].any(axis=0)
        w_crit, exact = np.full(len(bad), np.inf), np.ones(len(bad), dtype=bool)
        names = [state] * len(bad)
        if np.any(~late_only):
            w_crit[~late_only], exact[~late_only] = deficits(bad[~late_only], None)
        masks, program = pt.late_masks(direction), pt.st.runner.rule and pt.st.runner.rule.program(direction)
        for j in range(0 if corners is None else len(masks)):
            at = np.flatnonzero(late_only & corners[0][j, bad])
            if at.size:
                w, ex = deficits(bad[at], corners[1][j, bad[at]])
                for a, wj, ej in zip(at, w, ex):
                    if wj < w_crit[a]:
                        w_crit[a], exact[a], names[a] = wj, ej, f"{state}, {_late_text(masks[j], program)}"
        for i, name, wc, ex in zip(bad, names, w_crit, exact):
            self.failures.append({"L": float(q[i, 0]), "m": float(q[i, 1]), "p": float(q[i, 2]),
                                  "direction": direction, "direction_index": di, "state": name,
                                  "plant": int(i // (len(pt.params) // pt.nv)),
                                  "cell": cells[i], "deficit_m": float(pt.clearance - wc), "clearance_m": float(wc),
                                  "exact": bool(ex)})
            self.worst = min(self.worst, float(wc))

    def result(self, pt: _ProofPoints, seed: int, points_per_cell: int, given: bool) -> ProofResult:
        """The proof's result (``given``: the falsification's points, no node figures)."""
        screen, nv = pt.screen, pt.nv
        res = ProofResult(points=len(pt.params), checks=self.checks,
                          worst_clearance=self.worst if math.isfinite(self.worst) else pt.clearance,
                          failures=self.failures, v_on_time_max=self.v_on_max, v_late_max=self.v_late_max,
                          impact_max=self.imp_max, seed=seed, points_per_cell=points_per_cell,
                          node_figures={} if given else
                          {k: v.reshape(pt.grid_shape + (2,)) for k, v in self.fig.items()},
                          screen=bool(screen))
        n1 = len(pt.params) // nv     # each point's worst over the plants of the set
        res.per_point = {"near_v": self.pp_near.reshape(nv, n1, 2).min(axis=0), "q": pt.q[:n1],
                         "impact": np.nan if screen else self.pp_imp.reshape(nv, n1, 2).max(axis=0)}
        if pt.st.runner.rule is not None and not screen and not given:
            res.per_point["hold"] = self.pp_hold.reshape(nv, n1, 2).min(axis=0)
            res.per_point["air"] = self.pp_air.reshape(nv, n1, 2).max(axis=0)
            res.hold_bound = hold_bound(pt, res.node_figures["hold"], res.per_point["hold"])
            res.air_bound = -hold_bound(pt, -res.node_figures["air"], -res.per_point["air"])
        if screen:      # nothing measured but the clearance: no figure claims a value
            res.v_on_time_max = res.v_late_max = res.impact_max = math.nan
            res.node_figures = {k: np.full_like(v, np.nan) for k, v in res.node_figures.items()}
        return res


#: the safety factor on the holding force's departure from its interpolation between the
#: nodes, found at the proof's points (:func:`hold_bound`)
HOLD_SAFETY = 2.0


def hold_bound(pt: "_ProofPoints", node_hold: np.ndarray, point_hold: np.ndarray) -> np.ndarray:
    """The least holding force beyond the load over each whole cell (cells..., 2) [N] (of any
    figure given at the nodes and the proof's points; the most, of its negative: the air), bounded
    as the cliff is (tools.guarantee): the force is smooth in the stroke, the mass and the
    supply where every stroke arrives, and over a cell it is its trilinear interpolation between
    the corners (whose least is the least corner) plus a departure, which the proof's points
    (the cell's centre and its random points) sample.  The bound is the least of the corners and
    of the points, less :data:`HOLD_SAFETY` times the largest departure found; -inf where a
    stroke did not arrive.  Its assumption (stated in the image): the departure nowhere exceeds
    HOLD_SAFETY times the largest at the points."""
    axes = [np.asarray(a, dtype=float) for a in pt.axes]
    shape = tuple(max(len(a) - 1, 1) for a in axes)
    out = np.full(shape + (2,), np.inf)
    dev = np.zeros(shape + (2,))
    n1 = len(point_hold)
    for i in range(n1):
        (i0, i1), (j0, j1), (k0, k1) = pt.cells[i]
        c = (min(i0, shape[0] - 1), min(j0, shape[1] - 1), min(k0, shape[2] - 1))     # a node: one of its cells

        def w(a, at):          # the trilinear weight of corner index ``at`` along axis a
            lo, hi = pt.cells[i][a]
            if hi == lo:
                return 1.0
            f = (pt.q[i, a] - axes[a][lo]) / (axes[a][hi] - axes[a][lo])
            return f if at == hi else 1.0 - f
        for d in range(2):
            corners = [(node_hold[ii, jj, kk, d], w(0, ii) * w(1, jj) * w(2, kk))
                       for ii in {i0, i1} for jj in {j0, j1} for kk in {k0, k1}]
            interp = sum(v * wt for v, wt in corners) / sum(wt for _, wt in corners)
            out[c + (d,)] = min(out[c + (d,)], point_hold[i, d], min(v for v, _ in corners))
            if np.isfinite(point_hold[i, d]) and np.isfinite(interp):
                dev[c + (d,)] = max(dev[c + (d,)], abs(point_hold[i, d] - interp))
    return out - HOLD_SAFETY * dev


#: the deficit search's first round: distances below the looked-up braking start plus the
#: clearance, from this [m] growing geometrically to the whole braking distance
DEFICIT_FIRST = 5e-6


DEFICIT_RESOLUTION = 1e-6


def _deficits(st: RunnerStrokes, d: Braking, u, y0, x2, clearance: float, cells: list, u_floor=None, shift=None):
    """Where the cliff lies at proof points that failed: w (n,), the cliff's braking distance
    less the looked-up one (the point's clearance: the cell must come down by clearance - w),
    and which of them are exact.  Only each cell's largest deficit is wanted (it lowers the
    cell's nodes): a point whose cliff is known to lie above its cell's smallest stops there
    (its w a lower bound: ``exact`` False), the cell's own to DEFICIT_RESOLUTION.  A first round
    at geometric steps below the clearance (deficits are micrometres to millimetres), then
    k-section.  ``shift`` (n, ncoords) [m]: a table of programs' points whose program coordinates
    are late that much (a lateness corner the point failed at: its cliff is that corner's)."""
    n = len(d)
    shift = None if shift is None or not np.any(shift) else np.asarray(shift, dtype=float)

    def ok_(W, rows):   # does it still arrive braking w further than the lookup?
        floor = 0.0 if u_floor is None else np.asarray(u_floor)[rows, None]
        return st.run(d.take(rows), np.maximum(u[rows, None] + W, floor), None if y0 is None else y0[rows], 0.0,
                      x2=x2[rows], arrival_only=True, shift=None if shift is None else shift[rows, None, :])["ok"]
    W = cliff.below(u + clearance, DEFICIT_FIRST) - u[:, None]     # ascending, from u = 0 to the clearance
    lo, hi = cliff.first_false(ok_(W, np.arange(n)), W, -u, clearance)
    ids = {c: j for j, c in enumerate(dict.fromkeys(map(str, cells)))}
    groups = np.array([ids[str(c)] for c in cells])
    lo, hi = cliff.bisect(ok_, lo, hi, DEFICIT_RESOLUTION, st.runner.k_section, groups, "min")
    return lo, hi - lo <= DEFICIT_RESOLUTION


def _lower_cells(table: CoordinateTable, proof: "ProofResult") -> None:
    """Lower the braking distance at the nodes of every cell where the proof failed, by that
    cell's largest deficit (a smaller braking distance is on the safe side of the cliff)."""
    low = np.zeros(table.entries.shape[:3] + (2,))
    for f in proof.failures:
        cell = [ax[0] for ax in f["cell"]], [ax[1] for ax in f["cell"]]
        for i in {cell[0][0], cell[1][0]}:
            for j in {cell[0][1], cell[1][1]}:
                for k in {cell[0][2], cell[1][2]}:
                    di = f["direction_index"]
                    low[i, j, k, di] = max(low[i, j, k, di], f["deficit_m"] + CORRECTION_EXTRA)
    e = table.entries
    e[..., 0] = np.minimum(e[..., 0] + low[..., 0], e[..., 1])        # extend: later = closer to the end
    e[..., 2] = np.maximum(e[..., 2] - low[..., 1], e[..., 3])        # retract: closer to x01
    _on_the_image_grid(e)
    table.validate()


#: corrections of a table's cells before the generator gives up: the 4/2's, and a table of
#: programs' (a correction of one direction's coordinates moves the other's start states, and each
#: corner of the coordinates' lateness has a cliff of its own: they take more rounds to settle)
CORRECTIONS = 3
PROGRAM_CORRECTIONS = 8


def _proof_rounds(table, out, kw) -> "ProofResult":
    """Rounds that only screen for cells to lower (the strokes near the cliff and those of the
    cycle), then the whole proof, which answers those from the memo; cells it finds unsafe are
    lowered and screened again."""
    corrections = CORRECTIONS if table.metadata.get("program_rule") is None and \
        getattr(table, "rule", None) is None else PROGRAM_CORRECTIONS
    for rounds in range(corrections + 1):
        proof = prove_table(table, screen=True, **kw)
        if proof.safe:
            proof = prove_table(table, **kw)
            if proof.safe:
                return proof
        if rounds == corrections:
            raise TableError(f"the table is not safe between its nodes after {corrections} corrections: "
                             f"{proof.summary()}")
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
                                                                    if k in ("base", "progress", "runner")})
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


def _promise(proof, grid: BoundedGrid, fz) -> dict:
    """The table's promise: the largest figures over its nodes and the proof's points, and every
    impact bounded over every cell (the bound, and anything the falsification found above it)."""
    pr = proof.promise()
    worst = max([pr["max_impact_m_s"], max(float(np.max(b.impact)) for b in grid.bounds.values())]
                + ([fz.worst_impact()] if fz is not None and math.isfinite(fz.worst_impact()) else []))
    pr["max_impact_m_s"] = round(math.ceil(worst * 1e4) / 1e4, 4)
    return pr


def cell_text(axes, c) -> str:
    """A cell of ``axes`` (index pairs per axis, tools.falsify.cells_of) for people:
    'L 350..400 mm, m 300 kg, pm 0.5..0.6 MPa'."""
    return ", ".join(f"{n} {axes[k][c[k][0]] * f:g}" + (f"..{axes[k][c[k][1]] * f:g}" if c[k][1] != c[k][0] else "")
                     + f" {u}" for k, (n, f, u) in enumerate((("L", 1e3, "mm"), ("m", 1, "kg"), ("pm", 1e-6, "MPa"))))


def _round_or_none(v: float, digits: int):
    return round(v, digits) if math.isfinite(v) else None


def _points_above(limit: float, proof, fz) -> list:
    """(impact, text) of the proof's points and the falsification's finds above ``limit``, the
    largest first."""
    rows = []
    if proof is not None and isinstance(proof.per_point.get("impact"), np.ndarray):
        q, imp = proof.per_point["q"], proof.per_point["impact"]
        for i, d in zip(*np.nonzero(imp > limit)):
            rows.append((float(imp[i, d]), ("extend", "retract")[d], q[i], "the proof"))
    if fz is not None:
        for c, d in zip(*np.nonzero(fz.max_impact > limit)):
            rows.append((float(fz.max_impact[c, d]), ("extend", "retract")[d], fz.max_impact_q[c, d],
                         "the falsification"))
    rows.sort(key=lambda r: -r[0])
    seen = set()
    rows = [r for r in rows if (r[1], tuple(np.round(r[2], 9))) not in seen
            and not seen.add((r[1], tuple(np.round(r[2], 9))))]
    return [(v, f"{d} at L {q[0] * 1e3:.1f} mm, m {q[1]:.1f} kg, pm {q[2] * 1e-6:.3f} MPa ({who}): "
                + ("it does not arrive" if not math.isfinite(v) else f"{v:.3f} m/s"))
            for v, d, q, who in rows]


def _keep_the_limit(table, spec: GridSpec, grid: BoundedGrid, proof=None, fz=None) -> None:
    """Refuse a table whose promise is above ``spec.max_impact``, naming its cells and how much
    finer the grid must be there (or that no grid can: the cell hits hard at the clearance), and
    the points of the proof (``proof``) and of the falsification (``fz``) above it where the
    bound's cells are not (a lateness corner of a program's coordinates, a later round of the
    cycle: what the cell bound does not simulate)."""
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
                   else f"about {finer_factor(e, room):.2f}x finer there")
            box = cell_text(axes, c)
            bad.append((float(cb.impact[idx]), f"{direction} {box}: up to {cb.impact[idx]:.3f} m/s ({how})"))
    bad.sort(reverse=True)
    found = _points_above(spec.max_impact, proof, fz) if not bad else []
    shown = "; ".join(t for _, t in (bad or found)[:8]) + (f"; and {len(bad or found) - 8} more"
                                                         if len(bad or found) > 8 else "")
    program = spec.program is not None
    if bad:
        where = f"in {len(bad)} cell(s): {shown}"
    elif found:
        where = (f"at {len(found)} point(s) that the cell bound does not cover (its strokes "
                 + ("move a program's coordinates late together and " if program else "")
                 + "run the cycle's first two rounds; the proof's "
                 + ("run each coordinate late on its own and " if program else "")
                 + f"run the cycle to its periodic state): {shown}")
    else:       # only the promise's rounding up to 0.1 mm/s puts it above the limit
        where = ("by its largest figure (of the bound, the proof and the falsification) rounded up to the promise's "
                 "0.1 mm/s: no cell and no point is above the limit itself (give --max-impact in whole 0.1 mm/s)")
    raise PromiseError(f"the table would promise impacts up to {promise:.4f} m/s, above --max-impact "
                       f"{spec.max_impact:g} m/s, {where}"
                       + (f" (the refinement stopped: {grid.stopped})" if grid.stopped else ""))

