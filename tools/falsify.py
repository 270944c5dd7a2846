"""Falsification: in every cell of a table, an optimiser searches for the cylinder that breaks it.

As cyber-physical controllers are tested (S-TaLiRo, Breach, the ARCH-COMP falsification track),
a sample proves nothing near a knife edge, but a search that tries to break the promise and fails
is evidence, and one that succeeds is a counter-example.  Every cell of the table (its
continuous box of stroke, mass and supply pressure) gets, for each direction, two searches:

* **the least margin**: minimise the arrival velocity of the stroke that brakes a clearance
  nearer the cliff than the controller's own lookup (the proof's "near" stroke; it falls towards
  the cliff, and -1 where the stroke turns back: a counter-example, the table unsafe there);
* **the largest impact**: maximise the largest impact of the lookup's strokes on time and one
  scan plus the latency late, after the arrival too (a counter-example where it is above the
  table's promise).

Each search is a compass (coordinate pattern) search in the cell's unit cube with several starts
(the worst points an earlier proof found in the cell, then seeded random ones): every iteration
tries a step both ways along one axis (a random one of those not yet tried at this step) and
moves to the better point if it is better; once every axis has been tried without a gain the
step halves, until it is below ``min_step`` of the cell or the budget of strokes is spent.  Every candidate of every search of every cell is one batch, run
with the controller's own lookup, scan and latency, through the table's whole cycle, for every
plant of a robust table's set (``tools.table.prove_table`` with its ``points``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Falsification", "falsify", "cells_of", "DEFAULT_STARTS", "MIN_STEP"]

#: starts of each search (a cell, a direction, an objective)
DEFAULT_STARTS = 2
#: a search stops once its step is below this share of the cell's width
MIN_STEP = 1.0 / 32
#: the first step [share of the cell's width]
FIRST_STEP = 0.25


def cells_of(axes) -> list:
    """Every cell of a grid as index pairs per axis ((i, i + 1), ...); an axis of one value
    gives (0, 0)."""
    spans = [[(i, i + 1) for i in range(len(a) - 1)] or [(0, 0)] for a in axes]
    return [(a, b, c) for a in spans[0] for b in spans[1] for c in spans[2]]


@dataclass
class Falsification:
    """What the searches found, per cell (SI)."""

    cells: list                     #: the cells, as index pairs per axis
    #: (ncells, 2): the least arrival velocity braking the clearance nearer (-1: turned back)
    least_near_v: np.ndarray
    #: (ncells, 2, 3): where it was found
    least_near_q: np.ndarray
    #: (ncells, 2): the largest impact found; (ncells, 2, 3) where
    max_impact: np.ndarray
    max_impact_q: np.ndarray
    failures: list = field(default_factory=list)   #: proof failures (with deficits) at the points found
    strokes: int = 0
    evaluations: int = 0
    iterations: int = 0
    starts: int = DEFAULT_STARTS
    budget: int = 0
    exhausted: bool = False         #: the budget ran out before every search had converged

    @property
    def found_unsafe(self) -> bool:
        return bool(self.failures) or bool(np.any(self.least_near_v < 0))

    def worst_impact(self) -> float:
        a = self.max_impact[np.isfinite(self.max_impact)]
        return float(a.max()) if a.size else math.nan

    def metadata(self) -> dict:
        return {"method": "coordinate pattern search, several starts a cell",
                "starts": self.starts, "strokes": self.strokes, "evaluations": self.evaluations,
                "budget_strokes": self.budget, "converged": not self.exhausted,
                "counter_examples": len({(f["L"], f["m"], f["p"], f["direction"]) for f in self.failures}),
                "least_near_v_m_s": round(float(np.min(self.least_near_v)), 4),
                "max_impact_m_s": None if not math.isfinite(self.worst_impact()) else round(self.worst_impact(), 4)}


def falsify(axes, evaluate, *, budget: int, starts: int = DEFAULT_STARTS, seed: int = 1, seeds=None,
            min_step: float = MIN_STEP) -> Falsification:
    """Search every cell of the grid ``axes`` for its least margin and largest impact.

    ``evaluate(q, cells, screen)`` simulates the points q (N, 3) [SI] of the given cells and
    returns a ``tools.table.ProofResult`` with ``per_point`` (``screen``: only the strokes near
    the cliff, which the margin's searches need) and its ``strokes``.  ``seeds``: optional
    {cell index: [(unit-cube point, objective "margin"/"impact", direction index), ...]} of good
    starts (an earlier proof's worst points); the rest of the ``starts`` are random
    (``seed``).  The budget is in strokes: the searches stop when it is spent."""
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 0:
        raise ValueError(f"budget must be a whole number of strokes >= 0, got {budget!r}")
    if isinstance(starts, bool) or not isinstance(starts, int) or starts < 1:
        raise ValueError(f"starts must be a whole number >= 1, got {starts!r}")
    s = _Searches(axes, evaluate, starts, np.random.default_rng(seed), seeds)
    s.res.budget = budget
    if budget == 0:              # none asked for: no search at all (not even its starts)
        s.res.exhausted = bool(len(s.x))
        return s.res
    s.run(budget, min_step)
    return s.res


class _Searches:
    """Every search of every cell (a cell, a direction, an objective, a start: a *track*), its
    point ``x`` in the cell's unit cube, its objective ``fx`` there and its ``step``."""

    def __init__(self, axes, evaluate, starts: int, rng, seeds):
        axes = [np.asarray(a, dtype=float) for a in axes]
        self.evaluate, self.rng = evaluate, rng
        self.cells = cells = cells_of(axes)
        self.lo = np.array([[axes[k][c[k][0]] for k in range(3)] for c in cells])
        self.hi = np.array([[axes[k][c[k][1]] for k in range(3)] for c in cells])
        self.live_axes = np.array([len(a) > 1 for a in axes])
        nc = len(cells)
        track_cell, track_dir, track_obj, x0 = [], [], [], []
        for ci in range(nc):
            given = (seeds or {}).get(ci, [])
            for di in (0, 1):
                for obj in ("margin", "impact"):
                    mine = [np.asarray(u, dtype=float) for u, o, d in given if o == obj and d == di][:starts]
                    while len(mine) < starts:
                        mine.append(np.full(3, 0.5) if not mine else rng.random(3))
                    for u in mine:
                        track_cell.append(ci)
                        track_dir.append(di)
                        track_obj.append(obj)
                        x0.append(np.where(self.live_axes, np.clip(u, 0.0, 1.0), 0.0))
        self.track_cell, self.track_dir = np.array(track_cell), np.array(track_dir)
        self.is_margin = np.array([o == "margin" for o in track_obj])
        self.x = np.array(x0)
        self.step = np.full(len(self.x), FIRST_STEP)
        self.res = Falsification(cells, np.full((nc, 2), np.inf), np.full((nc, 2, 3), np.nan),
                                 np.full((nc, 2), -np.inf), np.full((nc, 2, 3), np.nan), starts=starts)
        self.seen_failures = set()

    def score(self, rows, U):
        """Evaluate the tracks ``rows`` at unit points U: the objective (smaller is worse for
        the table: the arrival velocity near the cliff, minus the impact)."""
        q = self.lo[self.track_cell[rows]] + (self.hi - self.lo)[self.track_cell[rows]] * U
        f = np.empty(len(rows))
        res = self.res
        for margin in (True, False):
            sel = np.flatnonzero(self.is_margin[rows] == margin)
            if sel.size == 0:
                continue
            r = rows[sel]
            pr = self.evaluate(q[sel], [self.cells[self.track_cell[i]] for i in r], margin)
            # the strokes asked, not those a memo left to simulate: the search (and what the
            # image says of it) is the same whatever the memo holds
            res.strokes += pr.asked or pr.strokes
            res.evaluations += sel.size
            vals = pr.per_point["near_v" if margin else "impact"][np.arange(sel.size), self.track_dir[r]]
            f[sel] = vals if margin else -vals
            self._record(pr, r, q[sel], margin)
        return f

    def _record(self, pr, r, q, margin: bool) -> None:
        """The worst found of each cell and direction, and the proof failures not seen before."""
        res, pp = self.res, pr.per_point
        for j, i in enumerate(r):
            c, di = self.track_cell[i], self.track_dir[i]
            nv_all, imp_all = pp["near_v"][j], pp["impact"][j] if not margin else None
            if nv_all[di] < res.least_near_v[c, di]:
                res.least_near_v[c, di], res.least_near_q[c, di] = nv_all[di], q[j]
            if imp_all is not None and imp_all[di] > res.max_impact[c, di]:
                res.max_impact[c, di], res.max_impact_q[c, di] = imp_all[di], q[j]
        for fl in pr.failures:
            k = (fl["L"], fl["m"], fl["p"], fl["direction"], fl["state"], fl["plant"])
            if k not in self.seen_failures:
                self.seen_failures.add(k)
                res.failures.append(fl)

    def run(self, budget: int, min_step: float) -> None:
        """The compass searches until each has converged or found a counter-example, or the
        budget is spent."""
        res, x = self.res, self.x
        self.fx = self.score(np.arange(len(x)), x) if len(x) else np.empty(0)
        active = np.ones(len(x), dtype=bool)
        live = np.flatnonzero(self.live_axes)
        # the axes tried at the current step without a gain: the step halves once every one has been
        self.tried = np.zeros((len(x), 3), dtype=bool)
        self.tried[:, ~self.live_axes] = True
        out_of_budget = False
        while live.size and res.strokes < budget:
            active &= (self.step >= min_step) & ~(self.is_margin & (self.fx < 0))    # converged, or a counter-example
            rows = np.flatnonzero(active)
            if rows.size == 0:
                break
            # the budget is a budget: a last round that would overrun it takes only the tracks it
            # pays for (each evaluation's strokes as they have gone so far), the worst first
            per_eval = res.strokes / max(res.evaluations, 1)
            fits = int((budget - res.strokes) // max(2 * per_eval, 1e-9))
            if fits < rows.size:
                if fits <= 0:
                    out_of_budget = True
                    break
                rows = rows[np.argsort(self.fx[rows], kind="stable")[:fits]]
            res.iterations += 1
            self._iterate(rows)
        res.exhausted = bool(np.any(active & (self.step >= min_step) & ~(self.is_margin & (self.fx < 0)))) and (
            out_of_budget or res.strokes >= budget)

    def _iterate(self, rows) -> None:
        """One step of the tracks ``rows``: a random axis not yet tried at this step, both ways."""
        x, fx, step, tried, live_axes = self.x, self.fx, self.step, self.tried, self.live_axes
        pick_w = np.where(tried[rows], 0.0, self.rng.random((rows.size, 3)) + 1e-9)
        ax = np.argmax(pick_w, axis=1)
        cand = np.concatenate([x[rows], x[rows]])
        cand[np.arange(rows.size), ax] += step[rows]
        cand[rows.size + np.arange(rows.size), ax] -= step[rows]
        cand = np.clip(cand, 0.0, 1.0)
        fc = self.score(np.concatenate([rows, rows]), cand).reshape(2, -1)
        best = np.argmin(fc, axis=0)
        fbest = fc[best, np.arange(rows.size)]
        better = fbest < fx[rows]
        pick = cand.reshape(2, rows.size, 3)[best, np.arange(rows.size)]
        x[rows[better]], fx[rows[better]] = pick[better], fbest[better]
        tried[rows[better]] = ~live_axes                       # a gain: every axis again at this step
        tried[rows[~better], ax[~better]] = True
        spent = rows[np.all(tried[rows], axis=1)]
        step[spent] *= 0.5
        tried[spent] = ~live_axes
