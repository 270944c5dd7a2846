"""The bound over each whole cell of a switching-coordinate table: what the controller's lookup
can do anywhere between the nodes, not only at the points a proof simulated.

**What is bounded.**  The controller interpolates the braking distance u (from the end its stroke
runs to) trilinearly between the nodes (``firmware_sim.table.CoordinateTable.lookup``).  The
cliff g(q) = u_crit at a cylinder q = (L, m, pm) (the smallest over the cycle's start states and
the plants of a robust table's set) is not linear, and the piston stalls and comes back hard
wherever the lookup brakes beyond it.  Write I for trilinear interpolation over a cell with
widths h_i.  Since I is a product of one-dimensional linear interpolations, each of which is
monotone and reproduces constants,

    I g - g  <=  sum_i (h_i^2 / 8) max_cell (d2g/dq_i2)^+      (the interpolant above the cliff)
    g - I g  <=  sum_i (h_i^2 / 8) max_cell (-d2g/dq_i2)^+     (below it: braking later, harder)

(the mixed derivatives cost nothing: bilinear terms are reproduced exactly).  Along an edge of
the cell, (h^2/8) g'' is the chord's distance above the cliff at the edge's midpoint, d = (g(a) +
g(b))/2 - g(mid), exactly where g is quadratic.  **The estimate** (the assumption this bound
rests on, stated in the image): within a cell the curvature along each axis lies within
``safety`` times the largest and the smallest found at the midpoints of the cell's four edges
along that axis, so that

    E+ = safety * sum_i max(0, max_edges d_i),   E- = safety * sum_i max(0, -min_edges d_i).

**What follows.**  Every node's braking distance is lowered by the largest E+ of the cells
around it (on top of the clearance): then, anywhere in a cell, I u <= I g - clearance - E+ <=
g - clearance: the lookup never brakes nearer the cliff than the clearance.  The price is depth:
the lookup brakes at most D_on = max over the corners (g - u) + E- below the cliff, and a
controller switching one scan plus the latency late at most D_late = D_on + the late window
(the top speed times scan + latency, its largest value at the cell's points times
:data:`LATE_FACTOR`) below it.  **The impact bound** of a cell is the largest impact of strokes
braking at depths from the clearance to D_late below their own cliff (:data:`DEPTHS` of them),
from every start state of the cycle, at every corner and edge midpoint of the cell (a second
assumption, also stated: at a given depth below the cliff the impact is largest at those
points); the falsification (:mod:`tools.falsify`) searches every cell for a cylinder that
breaks either assumption.

**Refinement.**  A cell whose impact bound is above the limit is split in two along the axis
that contributes most to its E (a new value on that axis: the grid stays a tensor grid, the
image's axes need not be uniform), and the bound is made again, until every cell keeps the
limit, nothing more can be gained (the cell hits hard even at the clearance, with no
interpolation error: a cylinder this open-loop method cannot brake softly), or the grid has
``max_points`` nodes.  The new nodes are the old edge midpoints along that axis: their cliffs
are known already.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SAFETY", "LATE_FACTOR", "DEPTHS", "CellBound", "edge_midpoints", "cell_bound", "splits"]

#: the default safety factor on the curvature found at the edges' midpoints
SAFETY = 2.0
#: the late window's bound: its largest value at a cell's points times this
LATE_FACTOR = 1.1
#: depths at which a point's impact is simulated: the clearance, the clearance plus the late
#: window, then evenly on to D_late
DEPTHS = 4


def _cells_shape(axes) -> tuple:
    return tuple(max(len(a) - 1, 1) for a in axes)


def _span(n: int, a: int) -> list:
    """The node indices of cell ``a`` along an axis of n nodes (one node: the cell is that node)."""
    return [a, a + 1] if n > 1 else [0]


def edge_midpoints(axes) -> list:
    """For each axis i, the midpoints of every edge along it: an array (shape of the grid with
    n_i - 1 along i, 3) of cylinders (L, m, pm) [SI]; None for an axis of one value."""
    out = []
    for i, a in enumerate(axes):
        a = np.asarray(a, dtype=float)
        if len(a) < 2:
            out.append(None)
            continue
        ax = [np.asarray(b, dtype=float) for b in axes]
        ax[i] = (a[:-1] + a[1:]) / 2
        out.append(np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1))
    return out


@dataclass
class CellBound:
    """The bound of one direction over every cell (arrays of the cells' shape, SI)."""

    e_plus: np.ndarray            #: the interpolant's largest excess above the cliff [m]
    e_minus: np.ndarray           #: its largest shortfall below it [m]
    contrib: np.ndarray           #: (cells..., 3): each axis' share of e_plus + e_minus [m]
    node_lowering: np.ndarray     #: (nodes...): the largest e_plus of the cells around each node [m]
    d_on: np.ndarray = None       #: the lookup's deepest braking below the cliff [m]
    d_late: np.ndarray = None     #: that, switching one scan plus the latency late [m]
    impact: np.ndarray = None     #: the impact bound [m/s]
    impact_floor: np.ndarray = None   #: the impact braking only the clearance below the cliff [m/s]
    extra: dict = field(default_factory=dict)


def cell_bound(axes, g_node: np.ndarray, g_mid: list, safety: float = SAFETY) -> CellBound:
    """E+ and E- of every cell from the cliff at the nodes (grid shape) and at the edges'
    midpoints (:func:`edge_midpoints`' shapes, None for an axis of one value), and the
    lowering of every node."""
    shape = tuple(len(a) for a in axes)
    cs = _cells_shape(axes)
    dev = [None] * 3
    for i, gm in enumerate(g_mid):
        if gm is None:
            continue
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[i], hi[i] = slice(0, -1), slice(1, None)
        dev[i] = (g_node[tuple(lo)] + g_node[tuple(hi)]) / 2 - gm
    e_plus, e_minus = np.zeros(cs), np.zeros(cs)
    contrib = np.zeros(cs + (3,))
    for c in itertools.product(*(range(n) for n in cs)):
        spans = [_span(shape[k], c[k]) for k in range(3)]
        for i, d in enumerate(dev):
            if d is None:
                continue
            idx = [spans[k] for k in range(3)]
            idx[i] = [c[i]]
            vals = d[np.ix_(*idx)]
            up, down = max(0.0, float(vals.max())), max(0.0, float(-vals.min()))
            e_plus[c] += safety * up
            e_minus[c] += safety * down
            contrib[c + (i,)] = safety * (up + down)
    lower = np.zeros(shape)
    for c in itertools.product(*(range(n) for n in cs)):
        spans = [_span(shape[k], c[k]) for k in range(3)]
        for node in itertools.product(*spans):
            lower[node] = max(lower[node], e_plus[c])
    return CellBound(e_plus, e_minus, contrib, lower)


def corners_and_midpoints(axes, c) -> tuple[list, list]:
    """The cell ``c``'s corners (node indices) and its edges' midpoints ((axis, index) into
    :func:`edge_midpoints`' arrays)."""
    shape = tuple(len(a) for a in axes)
    spans = [_span(shape[k], c[k]) for k in range(3)]
    corners = list(itertools.product(*spans))
    mids = []
    for i in range(3):
        if shape[i] < 2:
            continue
        idx = [spans[k] for k in range(3)]
        idx[i] = [c[i]]
        mids += [(i, m) for m in itertools.product(*idx)]
    return corners, mids


def splits(axes, over: np.ndarray, contrib: np.ndarray) -> list:
    """The new axis values that split every cell in ``over`` (a boolean array of the cells'
    shape) along the axis that contributes most to its interpolation error: [(axis, value)]."""
    shape = tuple(len(a) for a in axes)
    out = set()
    for c in zip(*np.nonzero(over)):
        share = np.array(contrib[c])
        share[[k for k in range(3) if shape[k] < 2]] = -1.0
        i = int(np.argmax(share))
        if share[i] <= 0:
            continue
        a = axes[i]
        out.add((i, float((a[c[i]] + a[c[i] + 1]) / 2)))
    return sorted(out)


def finer_factor(e_total: float, allowed: float) -> float:
    """How much finer a cell must be (the factor on its widths) for its interpolation error
    e_total to fall to ``allowed`` (the error falls with the square of the width)."""
    if not e_total > allowed:
        return 1.0
    if not allowed > 0:
        return math.inf
    return math.sqrt(e_total / allowed)
