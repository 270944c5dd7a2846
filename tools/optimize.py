"""Braking coordinates: the paper's three methods and a sharper one-dimensional search.

Methods (the registry :data:`METHODS`):

* ``nelder-mead`` – scipy's simplex over (x1, x2), as in the paper;
* ``grid`` – the exhaustive surface of final velocity over (x1, x2) (paper Fig. 6) with the
  zone summary of its Table 1;
* ``critical`` – braking to the end of the stroke (x2 at the end, paper Fig. 7): the critical
  braking start below which the piston no longer arrives without reversing, located by
  bracketing and batched bisection to 0.01 mm, and the braking start that gives a requested
  final velocity with no rebound: the table generator's search (:mod:`tools.cliff`) for one
  cylinder.

Everything is in SI; all strokes of a search run batched through :func:`simulate_strokes`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import plant
from plant import CylinderParams, ParameterError

__all__ = [
    "METHODS",
    "NelderMeadResult",
    "GridResult",
    "CriticalResult",
    "nelder_mead",
    "grid_surface",
    "critical_braking",
    "PAPER_ZONES",
]

#: Final-velocity bands of the paper's Table 1 [m/s], zone 1 (worst) to zone 4 (best).
PAPER_ZONES = ((0.5, 0.9), (0.35, 0.5), (0.2, 0.35), (0.01, 0.2))


def _coords(params: CylinderParams, direction: str, x1, x2=None):
    """Default braking end: the end of the stroke in the direction of travel."""
    if x2 is None:
        x2 = params.x_end if direction == "extend" else params.x_start
    return x1, x2


@dataclass
class NelderMeadResult:
    x1: float
    x2: float
    final_velocity: float
    rebound: float
    stroke_time: float
    nfev: int
    converged: bool
    message: str
    history: list = field(default_factory=list, repr=False)


def nelder_mead(params: CylinderParams, direction: str = "extend", x0=(0.355, 0.385), *,
                h: float = 1e-4, t_max: float = 5.0, maxiter: int = 200, xatol: float = 1e-5,
                fatol: float = 1e-5, progress: Callable[[int], None] | None = None) -> NelderMeadResult:
    """Minimise the final velocity over (x1, x2) with scipy's Nelder–Mead, as the paper did.

    Infeasible points (x1 after x2, outside the stroke) and strokes that do not reach the end
    get a penalty above any real final velocity, so the simplex walks back.
    """
    params.validate()
    params.validate_coordinates(direction, *x0)
    history = []

    def f(z):
        a, b = float(z[0]), float(z[1])
        try:
            params.validate_coordinates(direction, a, b)
        except ParameterError:
            return 10.0
        r = plant.simulate_strokes(params, a, b, direction, solver=plant.Solver(h=h, t_max=t_max))
        v = float(r.final_velocity[0])
        val = v if r.reached[0] else 10.0
        history.append((a, b, val))
        if progress:
            progress(1)
        return val

    from scipy.optimize import minimize   # here: the other methods (and --help) need no scipy
    res = minimize(f, np.asarray(x0, dtype=float), method="Nelder-Mead",
                   options={"maxiter": maxiter, "xatol": xatol, "fatol": fatol,
                            "initial_simplex": _simplex(params, direction, x0)})
    a, b = float(res.x[0]), float(res.x[1])
    final = plant.simulate_strokes(params, a, b, direction, solver=plant.Solver(h=h, t_max=t_max))
    return NelderMeadResult(a, b, float(final.final_velocity[0]), float(final.rebound[0]),
                            float(final.stroke_time[0]), int(res.nfev), bool(res.success),
                            str(res.message), history)


def _simplex(params, direction, x0):
    d = 0.02 * (params.x_end - params.x_start)
    sgn = 1.0 if direction == "extend" else -1.0
    a, b = x0
    return np.array([[a, b], [a - sgn * d, b], [a, b + sgn * d * 0.5]])


@dataclass
class GridResult:
    x1: np.ndarray           # (n1,) braking starts [m]
    x2: np.ndarray           # (n2,) braking ends [m]
    final_velocity: np.ndarray  # (n1, n2) [m/s]; nan where infeasible or not reached
    rebound: np.ndarray      # (n1, n2) [m]
    reached: np.ndarray      # (n1, n2) bool
    feasible: np.ndarray     # (n1, n2) bool
    stroke: float            # travel length used for the ratios [m]

    def best(self):
        v = np.where(self.reached, self.final_velocity, np.inf)
        i, j = np.unravel_index(np.argmin(v), v.shape)
        return float(self.x1[i]), float(self.x2[j]), float(v[i, j])

    def zones(self, bands=PAPER_ZONES):
        """Table 1: per final-velocity band, the ranges of x1/L and x2/L in percent."""
        L = self.stroke
        rows = []
        X1, X2 = np.meshgrid(self.x1, self.x2, indexing="ij")
        for k, (lo, hi) in enumerate(bands, 1):
            m = self.reached & (self.final_velocity >= lo) & (self.final_velocity < hi)
            if not np.any(m):
                rows.append({"zone": k, "v_min_m_s": lo, "v_max_m_s": hi, "points": 0,
                             "x1_over_L_percent": None, "x2_over_L_percent": None})
                continue
            rows.append({
                "zone": k, "v_min_m_s": lo, "v_max_m_s": hi, "points": int(m.sum()),
                "x1_over_L_percent": (float(X1[m].min() / L * 100), float(X1[m].max() / L * 100)),
                "x2_over_L_percent": (float(X2[m].min() / L * 100), float(X2[m].max() / L * 100)),
            })
        return rows


def grid_surface(params: CylinderParams, x1_values, x2_values, direction: str = "extend", *,
                 h: float = 1e-4, t_max: float = 4.0,
                 progress: Callable[[int], None] | None = None) -> GridResult:
    """Final velocity over every feasible (x1, x2) pair; infeasible pairs are nan."""
    params.validate()
    x1v = np.asarray(x1_values, dtype=float)
    x2v = np.asarray(x2_values, dtype=float)
    for name, arr in (("x1", x1v), ("x2", x2v)):
        if arr.ndim != 1 or arr.size == 0:
            raise ParameterError(f"{name} grid must be a non-empty 1-D sequence")
        lo, hi = params.x_start, params.x_end
        if np.any(arr < lo - 1e-12) or np.any(arr > hi + 1e-12):
            raise ParameterError(f"{name} grid leaves the stroke [{lo * 1e3:.2f}, {hi * 1e3:.2f}] mm")
    X1, X2 = np.meshgrid(x1v, x2v, indexing="ij")
    feas = X1 <= X2 if direction == "extend" else X1 >= X2
    V = np.full(X1.shape, np.nan)
    RB = np.full(X1.shape, np.nan)
    RE = np.zeros(X1.shape, dtype=bool)
    if np.any(feas):
        b = plant.simulate_strokes(params, X1[feas], X2[feas], direction, solver=plant.Solver(h=h, t_max=t_max),
                                   progress=progress)
        V[feas] = np.where(b.reached, b.final_velocity, np.nan)
        RB[feas] = b.rebound
        RE[feas] = b.reached
    return GridResult(x1v, x2v, V, RB, RE, feas, params.x_end - params.x_start)


@dataclass
class CriticalResult:
    direction: str
    x_critical: float        #: smallest braking start that still arrives without reversing [m]
    x1: float                #: braking start for the requested final velocity [m]
    x2: float                #: braking end (the end of the stroke) [m]
    target_velocity: float
    final_velocity: float
    rebound: float
    stroke_time: float
    resolution: float
    strokes: int
    curve: tuple = field(default=(), repr=False)  #: (x1 samples, final velocity, ok) of the scan

    @property
    def margin(self) -> float:
        """Distance from the chosen braking start to the cliff [m]."""
        return abs(self.x1 - self.x_critical)


def critical_braking(params: CylinderParams, direction: str = "extend", *,
                     target_velocity: float = 0.03, resolution: float = 1e-5,
                     h: float = 1e-4, t_max: float = 5.0, scan_points: int = 64, k: int = 16,
                     progress: Callable[[int], None] | None = None) -> CriticalResult:
    """One-dimensional search with braking to the end of the stroke (paper Fig. 7), from rest:
    the table generator's cliff search (:func:`tools.cliff.search`) for one cylinder, its scan
    over the whole stroke (``scan_points``), k-section by ``k`` points a round, the cliff to
    ``resolution`` and the target to a tenth of it.  ``curve``: every stroke the search ran."""
    params.validate()
    if direction not in ("extend", "retract"):
        raise ParameterError(f"direction must be extend or retract, got {direction!r}")
    if not (math.isfinite(target_velocity) and target_velocity > 0):
        raise ParameterError(f"target velocity must be > 0 m/s, got {target_velocity!r}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ParameterError(f"resolution must be > 0 m, got {resolution!r}")
    for name, v, lo in (("scan_points", scan_points, 3), ("k", k, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= 10_000:
            raise ParameterError(f"{name} must be a whole number in {lo}..10000, got {v!r}")
    from tools import cliff

    def simulate(P, X1, X2, direction_, Y0, opts, k_):   # rk4: every stroke in full
        return plant.simulate_strokes(P, X1, X2, direction_, solver=plant.Solver(h=h, t_max=t_max),
                                      options=opts.but(turn_back=0.0, impacts_only=False), y0=Y0)

    st = cliff.Strokes(simulate, progress)
    d = cliff.Braking([params], direction)
    c = cliff.search(d, st, target_velocity=target_velocity, resolution=resolution, k=k,
                     settings=cliff.SearchSettings(scan_fraction=1.0, scan_points=scan_points,
                                                   target_resolution=resolution / 10, trace=True))
    fin = plant.simulate_strokes(params, d.x1(c.u_target), d.far, direction, solver=plant.Solver(h=h, t_max=t_max))
    u, ok, v = c.samples[0]
    u, first = np.unique(u, return_index=True)      # each braking start once, in order
    return CriticalResult(direction, float(d.x1(c.u_crit)[0]), float(d.x1(c.u_target)[0]), float(d.far[0]),
                          float(target_velocity), float(fin.final_velocity[0]), float(fin.rebound[0]),
                          float(fin.stroke_time[0]), float(resolution), st.count + 1,
                          (d.x1(u), v[first], ok[first]))


#: name -> callable; the CLI looks methods up here.
METHODS = {
    "nelder-mead": nelder_mead,
    "grid": grid_surface,
    "critical": critical_braking,
}
