"""Explicit Runge–Kutta kernel with in-step location of crossings.

Nothing here knows about pneumatics: the kernels are made for a compiled derivative function
``fun(y, u, q, out)`` (state y, input u, parameter vector q), the method is data (a Butcher
tableau), and the crossing locator works on any component whose time derivative is another
component of the state.  (The kernels are built by factories rather than taking ``fun`` as an
argument because numba cannot cache code that passes compiled functions as values.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["Tableau", "TABLEAUS", "get_tableau", "make_switched_erk_step", "make_crossing_locator",
           "make_level_locator"]


@dataclass(frozen=True)
class Tableau:
    """A Butcher tableau of an explicit method (A strictly lower triangular)."""

    name: str
    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    order: int


def _t(rows):
    return np.array(rows, dtype=np.float64)


RK4 = Tableau("rk4", _t([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1, 0]]),
              _t([1 / 6, 1 / 3, 1 / 3, 1 / 6]), _t([0, 0.5, 0.5, 1]), 4)
RK38 = Tableau("rk38", _t([[0, 0, 0, 0], [1 / 3, 0, 0, 0], [-1 / 3, 1, 0, 0], [1, -1, 1, 0]]),
               _t([1 / 8, 3 / 8, 3 / 8, 1 / 8]), _t([0, 1 / 3, 2 / 3, 1]), 4)
HEUN = Tableau("heun", _t([[0, 0], [1, 0]]), _t([0.5, 0.5]), _t([0, 1]), 2)

#: Registry of methods by name; the classical RK4 of the paper is the default.
TABLEAUS = {t.name: t for t in (RK4, RK38, HEUN)}


def get_tableau(name: str) -> Tableau:
    try:
        return TABLEAUS[name]
    except KeyError:
        raise ValueError(f"unknown integration method {name!r} (known: {', '.join(TABLEAUS)})") from None


# The stage sums of an explicit step.  Each runs over the stages in order for every component, as
# written out one component at a time, but with the components innermost: the components' sums,
# which do not depend on one another, go side by side (contiguous in K) instead of one chain of
# additions after another.  The same operations in the same order for each component: the same
# bits, in ~2/3 of the time.  Inlined into each step function (numba's inline="always").

@njit(cache=True, error_model="numpy", inline="always")
def stage_state(y, A, K, s, h, ytmp):
    """ytmp = y + h * sum_{j<s} A[s, j] * K_j (stage s's state); returns sum_{j<s} A[s, j] (its
    node c_s, summed as the stage's weights are)."""
    n = y.shape[0]
    c = 0.0
    for i in range(n):
        ytmp[i] = y[i]
    for j in range(s):
        a = h * A[s, j]
        c += A[s, j]
        for i in range(n):
            ytmp[i] += a * K[j * n + i]
    return c


@njit(cache=True, error_model="numpy", inline="always")
def step_end(y, b, K, h, ytmp, out):
    """out = y + h * sum_s b[s] * K_s, ytmp the work vector (out may be y)."""
    n = y.shape[0]
    for i in range(n):
        ytmp[i] = 0.0
    for s in range(b.shape[0]):
        bs = b[s]
        for i in range(n):
            ytmp[i] += bs * K[s * n + i]
    for i in range(n):
        out[i] = y[i] + h * ytmp[i]


def make_switched_erk_step(fun_fast, fun_full, fast_applies):
    """Compile one explicit RK step for two derivative functions ``fun(y, u, q, out, off)``
    (each writes dy/dt into ``out[off:off + n]``): ``fun_fast`` (a simpler right-hand side, for
    where ``fast_applies(u, q)``) and ``fun_full``; the choice is made once per step.

    The result is ``erk_step(y, u, q, h, W, out)``: one step of size h from y with input u; the
    work arrays ``W = (A, b, K, ytmp)`` are one value: the tableau (A, b), ``K`` a flat work array
    of stages * n (every stage's derivative afterwards), ``ytmp`` an n work vector.
    (One factory instance each: numba's cache knows a closure by its name, not by what it
    closes over, so one factory must not build two kernels of the same signature.)"""

    @njit(cache=True, error_model="numpy")
    def erk_step_switched(y, u, q, h, W, out):
        A, b, K, ytmp = W
        ns = b.shape[0]
        n = y.shape[0]
        fast = fast_applies(u, q)
        for s in range(ns):
            stage_state(y, A, K, s, h, ytmp)
            if fast:
                fun_fast(ytmp, u, q, K, s * n)
            else:
                fun_full(ytmp, u, q, K, s * n)
        step_end(y, b, K, h, ytmp, out)

    return erk_step_switched


def make_crossing_locator(erk_step):
    """Compile ``locate_crossing(y0, u, q, h, ix, iv, target, W, out)`` for a step
    function made by :func:`make_switched_erk_step`."""

    @njit(cache=True, error_model="numpy")
    def locate_crossing(y0, u, q, h, ix, iv, target, W, out):
        """Find the sub-step s in [0, h] at which component ``ix`` of a step from y0 equals target.

        The caller knows that the full step crosses the target.  Newton's method on s (the
        derivative of y[ix] with respect to s is y[iv]), safeguarded by bisection inside the
        bracket.  On return ``out`` holds the state at the crossing and s is returned.
        """
        x0 = y0[ix]
        sgn = 1.0
        # g(s) = sgn * (x(s) - target) rises from <= 0 at s=0 to >= 0 at s=h
        erk_step(y0, u, q, h, W, out)
        xh = out[ix]
        if xh < x0:
            sgn = -1.0
        g0 = sgn * (x0 - target)
        if g0 >= 0.0:
            for i in range(y0.shape[0]):
                out[i] = y0[i]
            return 0.0
        lo = 0.0
        hi = h
        denom = xh - x0
        s = h * (target - x0) / denom if denom != 0.0 else 0.5 * h
        if not (lo < s < hi):
            s = 0.5 * h
        tol = 1e-13 * (1.0 + abs(target))
        for _ in range(60):
            erk_step(y0, u, q, s, W, out)
            g = sgn * (out[ix] - target)
            if abs(g) <= tol:
                return s
            if g < 0.0:
                lo = s
            else:
                hi = s
            d = sgn * out[iv]
            s_new = s - g / d if d != 0.0 else -1.0
            if not (lo < s_new < hi):
                s_new = 0.5 * (lo + hi)
            s = s_new
            if hi - lo <= 1e-15 * h:
                break
        erk_step(y0, u, q, s, W, out)
        return s

    return locate_crossing


def make_level_locator(erk_step, at_roundoff=False):
    """Compile ``locate_level(y0, u, q, h, ix, level, W, out)`` for a step function
    made by :func:`make_switched_erk_step`: where no state component is the derivative of component ix
    (a pressure, say), so Newton's method is not at hand.  ``at_roundoff``: it also ends once
    the side past the level is within a few ulps of the level (the component can come no
    closer; the bracket otherwise halves a dozen times more, at the roundoff of the step)."""
    near = 8.0 * np.finfo(np.float64).eps if at_roundoff else -1.0

    @njit(cache=True, error_model="numpy")
    def locate_level(y0, u, q, h, ix, level, W, out):
        """The sub-step s in (0, h] at which component ``ix`` of a step from y0 has crossed
        ``level`` (the caller knows the full step crosses it), to 1e-14 h, by false position
        with the Illinois modification.  ``out`` holds the state at s, just past the level, so
        that the next step starts on the new side.  Returns s."""
        g0 = y0[ix] - level
        sg = 1.0 if g0 < 0.0 else -1.0
        lo = 0.0
        hi = h
        glo = sg * g0
        erk_step(y0, u, q, h, W, out)
        ghi = sg * (out[ix] - level)
        side = 0
        gpast = ghi              # the function at hi itself (Illinois halves ghi)
        for _ in range(100):
            if hi - lo <= 1e-14 * h or gpast <= near * abs(level):
                break
            s = lo - glo * (hi - lo) / (ghi - glo) if ghi != glo else 0.5 * (lo + hi)
            if not (lo < s < hi):
                s = 0.5 * (lo + hi)
            erk_step(y0, u, q, s, W, out)
            g = sg * (out[ix] - level)
            if g >= 0.0:
                hi = s
                ghi = g
                gpast = g
                if side == 1:
                    glo *= 0.5
                side = 1
            else:
                lo = s
                glo = g
                if side == -1:
                    ghi *= 0.5
                side = -1
        erk_step(y0, u, q, hi, W, out)
        return hi

    return locate_level
