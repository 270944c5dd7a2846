"""The bound over every cell of the grid (:mod:`tools.guarantee`) and the refinement that splits
the cells whose impact bound is above the limit: the grid a table is made on, its entries
lowered by the bound, and what the image says of it."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from plant import CylinderParams
from tools.guarantee import DEPTHS, LATE_FACTOR, cell_bound, corners_and_midpoints, edge_midpoints, splits

from .engine import RunnerStrokes
from .entries import _cylinder_data, _grid_keys, _key
from .spec import GridSpec

log = logging.getLogger("tools.table")


@dataclass
class BoundedGrid:
    """The grid the bound settled on and what it found (tools.guarantee), per direction."""

    axes: list
    u: dict                 #: direction -> (nodes...) braking distances of the entries [m]
    bounds: dict            #: direction -> tools.guarantee.CellBound (with its impact bound)
    rounds: int = 0         #: refinement rounds
    points: int = 0         #: cylinders whose cliff the bound searched (nodes and midpoints)
    stopped: str = ""       #: why the refinement stopped short, if it did


def _impacts_at_depths(st: RunnerStrokes, spec: GridSpec, memo: dict, keys: list, direction: str, depths: np.ndarray):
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
        res = st.run(spec.braking(P, direction), U, y0, hold, latch=spec.late_window, impacts_only=True)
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


def _bound_grid(st: RunnerStrokes, spec: GridSpec, axes, memo: dict, base: CylinderParams, u_given=None) -> dict:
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


def _nodes_keep_the_limit(st: RunnerStrokes, spec: GridSpec, axes, memo: dict, base: CylinderParams) -> None:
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
    def which(k):          # the directions that hit (a table of programs: its two templates differ)
        return "/".join(d for d in ("extend", "retract") if memo[k][d]["impact"] > spec.max_impact)
    shown = "; ".join(f"L {k[0] * 1e3:g} mm, m {k[1]:g} kg, pm {k[2] * 1e-6:g} MPa: {v:.3f} m/s ({which(k)})"
                      for v, k in bad[:6])
    gap = ""
    if spec.program is not None and spec.rule.gap[0] and any("extend" in which(k) for _, k in bad):
        gap = f"a smaller --gap than {spec.rule.gap[0][0]:g} (the cutoff later, for more air), "
    raise PromiseError(f"{len(bad)} of {len(nodes)} grid points hit harder than --max-impact {spec.max_impact:g} m/s "
                       f"at their own entries (braking the clearance from the cliff, switching on time or one scan "
                       f"plus the latency late), so no table keeps the limit there however fine its grid: {shown}"
                       + ("; ..." if len(bad) > 6 else "") + ". Leave them out of the grid (lighter masses and "
                       "shorter strokes hit harder" + (", and one entry for every plant of an uncertainty set "
                                                      "makes its light plants hit harder" if spec.uncertainty else "")
                       + "), " + ("brake to a point before the end (--braking-end 0.75: the braking air then does not "
                                  "push the piston back off its stop after the arrival, docs/tables.md), "
                                  if not spec.braking_end else "") + gap
                       + "or name a higher --max-impact")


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


def _plain_grid(st: RunnerStrokes, spec: GridSpec, base: CylinderParams, memo: dict) -> BoundedGrid:
    """The spec's grid, its entries the clearance from each node's own cliff: no bound, no
    refinement (``generate_table(prove=False)``: what the generator made before the bound,
    which the proof and the falsification must be able to refuse)."""
    axes = [np.asarray(a, dtype=float) for a in (spec.stroke, spec.mass, spec.pressure)]
    nodes = _grid_keys(axes)
    _cylinder_data(st, spec, base, nodes, memo)
    shape = tuple(len(a) for a in axes)
    u = {d: np.array([memo[k][d]["u"] for k in nodes]).reshape(shape) for d in ("extend", "retract")}
    return BoundedGrid(axes, u, {}, 0, len(memo), "")


def _refined_grid(st: RunnerStrokes, spec: GridSpec, base: CylinderParams, memo: dict) -> BoundedGrid:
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

