"""The cliff search: one batched search for the critical braking start, for one cylinder or many.

Braking to the end of the stroke, the braking distance u (measured from the end the stroke runs
to: u = 0 is no braking at all) has a *cliff* (docs/model.md): the largest u with which the piston
still arrives without turning back.  Beyond it the piston stops short, turns back and hits
hard.  :func:`search` finds, for every row of a batch (cylinders, start states, plants of an
uncertainty set):

* ``u_crit``: the cliff, to ``resolution`` (the largest u found that still arrives);
* ``u_target``: the largest u that still arrives at or above the target final velocity (the
  velocity falls as u grows towards the cliff; where even the cliff arrives faster than the
  target, u_target is the cliff);
* ``vmax``: the largest velocity of the stroke braking at u_target.

It is one search for every caller: the table generator (:mod:`tools.table`, the whole grid in
one batch a round, every plant of a robust table's set side by side) and ``pneumohil optimize
--method critical`` (:func:`tools.optimize.critical_braking`, a batch of one).

**How.**  A coarse scan of u over the last ``scan_fraction`` of the travel (widened to 60 % where
the cliff is not there), then k-section (``k`` points a round, every round one batch over all
the rows still open) of the bracket around the first stroke that fails; the target, which lies
a little below the cliff (tenths of a millimetre to millimetres), by a first round at geometric
steps below the cliff (from the target's resolution to no braking at all), then k-section of
the bracket around its first stroke that is too slow.  Rows that have reached the resolution
stop; so do the rows of a *group* (the
plants of one cylinder: ``groups``) that can no longer decide the group's result (a row whose
bracket lies wholly above the group's smallest cliff bracket is not its cliff; one wholly below
its largest target bracket is not its target): the group's smallest cliff and largest target
are the same numbers as with every row refined, for a fraction of the strokes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from plant import CylinderParams, ParameterError
from plant.layout import M_VMAX, M_VSWITCH

__all__ = ["NO_REBOUND", "Braking", "Strokes", "Cliff", "SearchSettings", "search", "bisect", "rounds_k", "below",
           "first_false"]

#: Below this reverse travel before the arrival [m] a stroke counts as arriving without turning back.
NO_REBOUND = 1e-6
#: the cliff lies in the last 15 % of the travel for the paper's ranges: the first scan's share
SCAN_FRACTION = 0.2
SCAN_POINTS = 24
#: where the first scan finds no cliff: the share of the travel scanned next
WIDE_FRACTION = 0.6
#: points a k-section round
K = 15


class Braking:
    """Braking distance u <-> braking start x1 for one direction of many cylinders, braking to
    ``end_offset`` [m] before the end of the stroke (0: to the end; the braking end x2, where the
    valve returns to driving: ``end``)."""

    def __init__(self, params: list, direction: str, end_offset: float = 0.0):
        self.params = list(params)
        self.direction = direction
        self.ext = direction == "extend"
        self.end_offset = float(end_offset)
        self.far = np.array([p.x_end if self.ext else p.x_start for p in params], dtype=float)
        self.travel = np.array([p.x_end - p.x_start for p in params], dtype=float)
        self.sgn = -1.0 if self.ext else 1.0   # x1 = far + sgn * u
        self.lo = np.array([p.x_start for p in params], dtype=float)
        self.hi = np.array([p.x_end for p in params], dtype=float)
        #: the braking end x2 [m]
        self.end = self.far + self.sgn * self.end_offset

    def __len__(self) -> int:
        return len(self.params)

    def x1(self, u):
        return np.clip(self.far + self.sgn * np.asarray(u), self.lo, self.hi)

    def u(self, x1):
        return (np.asarray(x1) - self.far) * self.sgn

    def take(self, rows) -> "Braking":
        """The rows ``rows`` (indices) as a batch of their own."""
        return Braking([self.params[i] for i in np.asarray(rows, dtype=int)], self.direction, self.end_offset)


class Strokes:
    """Runs the strokes of a search and counts them.

    ``simulate(P, X1, X2, direction, Y0, options, k)`` simulates k strokes of each of the
    cylinders (P, X1, X2, Y0 flattened cylinder after cylinder; Y0 None: from rest) with the
    :class:`plant.StrokeOptions` ``options`` (one value or one a stroke) and returns a
    :class:`plant.simulate.StrokeBatch`; its ``turn_back`` > 0 [m] and ``impacts_only`` allow it to
    stop a stroke that has travelled back that far before arriving and to end a hold once the
    piston is pinned on its stop (savings where the kernel has them, the same answers either
    way); ``progress(n)`` is told of every batch."""

    def __init__(self, simulate: Callable, progress: Callable[[int], None] | None = None, counter=None):
        self.simulate = simulate
        self.progress = progress
        self.counter = counter if counter is not None else [0]

    @property
    def count(self) -> int:
        return self.counter[0]

    def run(self, d: Braking, U, y0=None, hold=0.0, x2=None, latch=0.0,
            arrival_only=False, impacts_only=False, shift=None) -> dict:
        """Strokes of braking distances U (n, k) for the n rows of d (start states y0 (n, NSTATE)
        or None: from rest), braking to d's braking end (or to ``x2`` (n,)); a braking start
        past the braking end brakes over nothing (x1 = x2).  -> dict of (n, k) arrays:
        ok (arrives without turning back), v (final velocity, nan where it does not arrive),
        impact (largest impact, inf where it does not arrive), vmax, y_end, air, vswitch (the largest
        speed at a switching after the braking start: the braking end's).

        ``arrival_only``: only ``ok`` is asked of the strokes that are not ok (a stroke that has
        turned back by :data:`NO_REBOUND` may stop there: its v, impact and y_end are then those
        of a stroke that did not arrive); ``ok`` and everything of the ok strokes are unchanged.
        ``impacts_only``: of the hold only its impacts are asked (y_end and air may be nan).
        ``hold``, ``latch``, ``arrival_only``, ``impacts_only``: one value, or one for each of the k
        columns (a proof point's strokes on time, late and near the cliff side by side: a kernel
        that shares their common start runs them as one).  ``shift`` (n, k, ncoords) [m]: a table
        of programs' strokes with each coordinate of the program moved that far later in the
        direction of travel (the controller's lateness, coordinate by coordinate; None: none, and
        only then is a simulate that does not run programs given it)."""
        from plant import StrokeOptions         # (plant.options loads numba: not at import)
        U = np.asarray(U, dtype=float)
        n, k = U.shape
        P = [p for p in d.params for _ in range(k)]
        X2 = np.repeat(d.end if x2 is None else np.asarray(x2, dtype=float), k)
        X1 = np.clip(d.far[:, None] + d.sgn * U, d.lo[:, None], d.hi[:, None]).reshape(-1)
        X1 = np.minimum(X1, X2) if d.ext else np.maximum(X1, X2)
        Y0 = None if y0 is None else np.repeat(np.asarray(y0, dtype=float), k, axis=0)
        if any(np.ndim(v) > 0 for v in (hold, latch, arrival_only, impacts_only)):
            def cols(v, dt):
                return np.tile(np.broadcast_to(np.asarray(v, dtype=dt).reshape(-1), (k,)), n)
            h, la = cols(hold, float), cols(latch, float)
            tb, io = np.where(cols(arrival_only, bool), NO_REBOUND, 0.0), cols(impacts_only, bool)
            opts = StrokeOptions(h, np.minimum(la, h), tb, io)
        else:
            opts = StrokeOptions(hold, min(latch, hold), NO_REBOUND if arrival_only else 0.0, impacts_only)
        if shift is None:
            b = self.simulate(P, X1, X2, d.direction, Y0, opts, k)
        else:
            sh = np.broadcast_to(np.asarray(shift, dtype=float), (n, k, np.shape(shift)[-1]))
            b = self.simulate(P, X1, X2, d.direction, Y0, opts, k, shift=sh.reshape(n * k, -1))
        self.counter[0] += len(b)
        if self.progress:
            self.progress(len(b))
        ok = (b.reached & (b.rebound < NO_REBOUND)).reshape(n, k)
        v = np.where(b.reached, b.final_velocity, np.nan).reshape(n, k)
        imp = np.where(b.reached, b.max_impact, np.inf).reshape(n, k)
        vmax = b.metrics[:, M_VMAX].reshape(n, k)
        return {"ok": ok, "v": v, "impact": imp, "vmax": vmax, "y_end": b.y_end.reshape(n, k, -1),
                "air": b.air[:, 0].reshape(n, k), "vswitch": b.metrics[:, M_VSWITCH].reshape(n, k)}


def _group_reduce(values, groups, ngroups, ufunc, fill):
    out = np.full(ngroups, fill)
    ufunc.at(out, groups, values)
    return out[groups]


def rounds_k(lo, hi, resolution: float, k: int = K) -> int:
    """The fewest points a round that close every bracket to ``resolution`` in as many rounds
    as ``k`` points would: the work of a k-section round grows with its points, the number of
    rounds (each a batch: a barrier on a cluster) with the log of its reduction."""
    if not (isinstance(resolution, (int, float)) and math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be finite and > 0, got {resolution!r}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a whole number >= 1, got {k!r}")
    w = np.asarray(hi, dtype=float) - np.asarray(lo, dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError("brackets must be finite")
    ratio = float(np.max(w, initial=0.0)) / resolution
    if not ratio > 1.0:
        return 1
    n = math.ceil(math.log(ratio) / math.log(k + 1) - 1e-12)
    return int(min(k, max(1, math.ceil(ratio ** (1.0 / n) - 1e-9) - 1)))


def bisect(pred, lo, hi, resolution: float, k: int | None = K, groups=None, keep: str | None = None):
    """Largest u in [lo, hi] with pred True, for each row (pred(lo) True, pred(hi) False, pred
    monotone: True below a threshold), to ``resolution``: -> (lo, hi), the final brackets.

    ``pred(U, rows)`` takes the (len(rows), k) distances of the rows ``rows`` and returns their
    booleans (``k`` None: :func:`rounds_k` of the brackets, K's rounds with fewer points).  A
    row stops once its bracket is within ``resolution``.  With ``groups`` (a group number per
    row) and ``keep`` ("min": only each group's smallest threshold is wanted, "max": its
    largest), a row also stops once it cannot be that one."""
    lo = np.array(lo, dtype=float, copy=True)
    hi = np.array(hi, dtype=float, copy=True)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("bisect: every bracket must be finite")
    if not (isinstance(resolution, (int, float)) and math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"bisect: resolution must be finite and > 0, got {resolution!r}")
    if k is not None and (isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1):
        raise ValueError(f"bisect: k must be a whole number >= 1 or None, got {k!r}")
    if k is None:
        k = rounds_k(lo, hi, resolution)
    f = np.linspace(0, 1, k + 2)[1:-1]
    ng = int(groups.max()) + 1 if groups is not None and len(groups) else 0
    while True:
        live = hi - lo > resolution
        if groups is not None and keep == "min":
            live &= lo < _group_reduce(hi, groups, ng, np.minimum, np.inf)
        elif groups is not None and keep == "max":
            live &= hi > _group_reduce(lo, groups, ng, np.maximum, -np.inf)
        rows = np.flatnonzero(live)
        if rows.size == 0:
            return lo, hi
        Uk = lo[rows, None] + (hi - lo)[rows, None] * f[None, :]
        okk = np.asarray(pred(Uk, rows), dtype=bool)
        bad = np.where(~okk, np.arange(k)[None, :], k).min(axis=1)
        r = np.arange(rows.size)
        lo[rows] = np.where(bad > 0, Uk[r, np.maximum(bad - 1, 0)], lo[rows])
        hi[rows] = np.where(bad < k, Uk[r, np.minimum(bad, k - 1)], hi[rows])


def below(top, first: float, k: int = K):
    """k braking distances ascending from 0 to ``top`` (n,), the rest at geometric steps below
    top from ``first`` on (the first round of a search for a threshold that lies a little below
    top, by an amount not known to a decade): (n, k)."""
    top = np.asarray(top, dtype=float).reshape(-1)
    if not (first > 0 and math.isfinite(first)) or k < 3:
        raise ValueError(f"below: first must be finite and > 0 and k >= 3, got first={first!r}, k={k!r}")
    span = np.log(np.maximum(top, 2 * first) / first) / (k - 2)
    U = np.maximum(top[:, None] - first * np.exp(span[:, None] * np.arange(k - 2, -1, -1)[None, :]), 0.0)
    U[:, 0] = 0.0
    return np.concatenate([U[:, :k - 1], top[:, None]], axis=1)


def first_false(ok, U, lo_default, hi_default):
    """The bracket around the first False of each row of ok (n, k) at U (n, k), from below:
    (the last True before it, or lo_default; that first False, or hi_default)."""
    k = U.shape[1]
    bad = np.where(~ok, np.arange(k)[None, :], k).min(axis=1)
    r = np.arange(U.shape[0])
    return (np.where(bad > 0, U[r, np.maximum(bad - 1, 0)], lo_default),
            np.where(bad < k, U[r, np.minimum(bad, k - 1)], hi_default))


@dataclass
class Cliff:
    """What :func:`search` found, per row (SI: braking distances [m], velocities [m/s])."""

    u_crit: np.ndarray
    u_target: np.ndarray
    vmax: np.ndarray
    #: every stroke the search ran, per row, when asked (``trace``): (u, ok, v) arrays
    samples: list | None = None
    #: the smallest braking distance found that does not arrive (the cliff's bracket: u_crit..u_bad)
    u_bad: np.ndarray | None = None


#: the words of the refusal of a cylinder that does not arrive even unbraked (tools.table's
#: generator adds what a table of programs can change to it)
NO_ARRIVAL = "does not arrive even without braking"


def _describe(p: CylinderParams) -> str:
    return f"L={p.L * 1e3:g} mm, m={p.m:g} kg, pm={p.pm * 1e-6:g} MPa"


@dataclass(frozen=True)
class SearchSettings:
    """How :func:`search` scans and what it keeps besides its results: the first scan over the
    last ``scan_fraction`` of the travel at ``scan_points`` points, the target's resolution
    (None: the cliff's), and ``trace``: every stroke's (u, ok, v) per row (one cylinder's curve,
    as ``optimize --plot`` draws it)."""

    scan_fraction: float = SCAN_FRACTION
    scan_points: int = SCAN_POINTS
    target_resolution: float | None = None
    trace: bool = False


def search(d: Braking, strokes: Strokes, *, target_velocity: float, resolution: float = 1e-5,
           y0=None, k: int | None = K, groups=None, target: bool = True, known=None,
           settings: SearchSettings = SearchSettings()) -> Cliff:
    """The cliff, the target's braking distance and the top speed there, for every row of d
    (start states y0 (n, NSTATE) or None: from rest).  ``groups``: a group number per row (the
    plants of one cylinder): only each group's smallest cliff and largest target are then exact
    (the module docstring).  ``k``: points a k-section round (None: as few as close the brackets
    in K's rounds, :func:`rounds_k`: a kernel that shares the strokes' common start pays for
    every point's own end, not for the round).  ``target`` False: the cliff only (u_target is
    then the cliff, vmax that stroke's).  ``known``: (lo, hi) arrays, a bracket of each row's
    cliff from an earlier search of the same stroke (nan where there is none): those rows skip
    the scan and start the k-section there.  ``settings``: the scan, the target's resolution and
    the trace (:class:`SearchSettings`)."""
    n = len(d)
    trace = settings.trace
    target_resolution = resolution if settings.target_resolution is None else settings.target_resolution
    ys = None if y0 is None else np.asarray(y0, dtype=float)
    log = [[] for _ in range(n)] if trace else None

    def run(rows, U, hold=0.0):
        rows = np.asarray(rows, dtype=int)
        full = rows.size == n and np.array_equal(rows, np.arange(n))
        r = strokes.run(d if full else d.take(rows), U, ys if ys is None or full else ys[rows], hold,
                        arrival_only=not trace)
        if log is not None:
            for j, i in enumerate(rows):
                log[i].append((np.asarray(U[j]), r["ok"][j], r["v"][j]))
        return r

    everyone = np.arange(n)
    # 1. a coarse scan of u from 0 (no braking) over the last part of the stroke, for the rows
    # whose cliff is not known already (``known``: a bracket from an earlier search)
    have = np.zeros(n, dtype=bool) if known is None else (np.isfinite(known[0]) & np.isfinite(known[1]))
    lo, hi = np.empty(n), np.empty(n)
    lo[have], hi[have] = (np.asarray(known[0])[have], np.asarray(known[1])[have]) if have.any() else ((), ())
    todo = np.flatnonzero(~have)
    if todo.size:
        lo[todo], hi[todo] = _scan(d, todo, run, settings.scan_fraction, settings.scan_points)
    # 2. the cliff: the largest braking distance that still arrives without turning back
    u_crit, u_bad = bisect(lambda Uk, rows: run(rows, Uk)["ok"], lo, hi, resolution, k, groups, "min")
    # 3. the target: v falls as u grows towards the cliff and the target lies a little below
    # it (tenths of a millimetre to millimetres): a first round at geometric steps below the
    # cliff, then k-section.  A row whose cliff was left coarse (not its group's smallest) is
    # bracketed by its first failing u.
    exact = u_bad - u_crit <= resolution
    if not target:
        return Cliff(u_crit, u_crit.copy(), run(everyone, u_crit[:, None])["vmax"][:, 0], None, u_bad)
    top = np.where(exact, u_crit, u_bad)
    probe = below(top, target_resolution)
    rr = run(everyone, probe)
    fast = rr["ok"] & (rr["v"] >= target_velocity)          # still arrives at or above the target
    u_target = u_crit.copy()
    sel = np.flatnonzero(~fast[:, -1])                     # the target lies below the (known) cliff
    if sel.size:
        def fast_enough(Uk, rows):   # True below the target's braking distance
            r2 = run(sel[rows], Uk)
            return r2["ok"] & (r2["v"] >= target_velocity)
        tlo, thi = first_false(fast[sel], probe[sel], 0.0, top[sel])
        g = None if groups is None else np.asarray(groups)[sel]
        u_target[sel], _ = bisect(fast_enough, tlo, thi, target_resolution, k, g, "max")
    vmax = run(everyone, u_target[:, None])["vmax"][:, 0]
    samples = None
    if log is not None:
        samples = [tuple(np.concatenate(c) for c in zip(*[(u, o, v) for u, o, v in rows])) for rows in log]
    return Cliff(u_crit, u_target, vmax, samples, u_bad)


def _scan(d: Braking, rows, run, scan_fraction: float, scan_points: int):
    """The coarse scan of the rows ``rows``: the bracket (last ok, first not ok) of each."""
    frac = np.linspace(0.0, scan_fraction, scan_points)
    U = d.travel[rows, None] * frac[None, :]
    ok = run(rows, U)["ok"]
    if np.any(ok.all(axis=1)) and scan_fraction < WIDE_FRACTION:   # not there: look further
        frac = np.linspace(0.0, WIDE_FRACTION, 3 * scan_points)
        U = d.travel[rows, None] * frac[None, :]
        ok = run(rows, U)["ok"]
    if not np.all(ok[:, 0]):
        i = rows[int(np.argmin(ok[:, 0]))]
        raise ParameterError(f"cylinder {_describe(d.params[i])} {NO_ARRIVAL}: "
                             "check pressure, load and mass")
    S = U.shape[1]
    first_bad = np.where(~ok, np.arange(S)[None, :], S).min(axis=1)
    if np.any(first_bad == S):
        i = rows[int(np.argmax(first_bad == S))]
        raise ParameterError(f"cylinder {_describe(d.params[i])}: every braking start within the last "
                             f"{max(scan_fraction, WIDE_FRACTION) * 100:g} % of the stroke arrives without "
                             "turning back: no cliff there")
    r = np.arange(len(rows))
    return U[r, first_bad - 1], U[r, first_bad]
