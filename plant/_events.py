"""The events of a stroke, one definition each for every driver.  The contact events: the impact
on a stop, a cushion's edge, the breakaway of a piston held by stiction, the stop of a moving one
(friction); each is a test on a step (does the step y -> yn cross it? :func:`into_stop`,
:func:`cushion_edge`, :func:`breaks_away`, :func:`stops_moving`) and, made by
:func:`make_events` for a driver's step function, where it is inside the step and the state
there.  A port's flow reversing: the tests (:func:`reverses`, :func:`near_reversal`); the fixed
step cuts the step there (:func:`plant._fixed.reversal_cut`), the adaptive one locates the
level with its own step (:func:`plant._adaptive.physical_event`).

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._track import note_impact
from .layout import NSTATE, P1, P2, V, X, _A1, _A2, _FR0, _FRC, _FRIC, _FRS, _L, _P, _X01, _XC1, _XC2


#: Steps near a flow reversal: within REFINE_ZONE times a step's pressure change of the
#: reservoir pressure, the step is cut into REFINE_SUB pieces.  The flow function goes like
#: sqrt(1 - sigma) there, and no fixed step integrates that at fourth order; the graded steps
#: bring the final velocity's error at h = 1 ms from 2e-4 to 5e-6 (tests/test_simulate.py).
REFINE_ZONE = 4.0
REFINE_SUB = 8


#: A chamber within this fraction of its reservoir's pressure at both ends of a step is in
#: equilibrium with it: the explicit step then flips about the reservoir pressure by millipascals
#: (the flow function's infinite slope at sigma = 1), and locating or grading those flips would
#: cost ten times the work of the stroke for no change in any result.
EQUILIBRIUM = 1e-5


@njit(cache=True, error_model="numpy")
def _settled(a, b, pr):
    return abs(a - pr) < EQUILIBRIUM * pr and abs(b - pr) < EQUILIBRIUM * pr


@njit(cache=True, error_model="numpy")
def reverses(y, yn, pr1, pr2):
    """True where a chamber pressure crosses its reservoir's in the step y -> yn."""
    return (((y[P1] - pr1) * (yn[P1] - pr1) < 0.0 and not _settled(y[P1], yn[P1], pr1))
            or ((y[P2] - pr2) * (yn[P2] - pr2) < 0.0 and not _settled(y[P2], yn[P2], pr2)))


@njit(cache=True, error_model="numpy")
def near_reversal(y, yn, pr1, pr2):
    """True where the step y -> yn passes close to (or across) a flow reversal."""
    d1 = abs(yn[P1] - y[P1]) * REFINE_ZONE
    d2 = abs(yn[P2] - y[P2]) * REFINE_ZONE
    return (((abs(y[P1] - pr1) < d1 or abs(yn[P1] - pr1) < d1) and not _settled(y[P1], yn[P1], pr1))
            or ((abs(y[P2] - pr2) < d2 or abs(yn[P2] - pr2) < d2) and not _settled(y[P2], yn[P2], pr2)))


@njit(cache=True, error_model="numpy")
def cushion_edge(y, yn, q):
    """The cushion boundary (plant.params lc1, lc2) that the step y -> yn crosses, or nan: the
    exhaust area changes there, so the step must end on it."""
    for xc in (q[_XC1], q[_XC2]):
        if (y[X] - xc) * (yn[X] - xc) < 0.0:
            return xc
    return np.nan


#: a stiction margin below this [N] is the breakaway itself (located already): the next step
#: slips from there instead of locating it again in ever smaller pieces
BREAKAWAY_TOL = 1e-6


@njit(cache=True, error_model="numpy")
def _stiction_margin(y, q):
    """Breakaway level minus the pneumatic force on a piston at rest: > 0 while stiction holds."""
    fpn = y[P1] * q[_A1] - y[P2] * q[_A2] - q[_P]
    return q[_FRS] * (q[_FR0] + q[_FRC] * (y[P1] + y[P2])) - abs(fpn)


@njit(cache=True, error_model="numpy")
def breaks_away(y, yn, q):
    """A piston held by stiction (v = 0 exactly, off its stops) starts to slip in the step."""
    return q[_FRIC] > 0.0 and y[V] == 0.0 and yn[V] != 0.0 and _stiction_margin(y, q) > BREAKAWAY_TOL


@njit(cache=True, error_model="numpy")
def into_stop(yn, q):
    """The step ends beyond a stop, moving into it: an impact inside the step."""
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    return yn[X] > x_hi and yn[V] > 0.0 or yn[X] < x_lo and yn[V] < 0.0


@njit(cache=True, error_model="numpy")
def stops_moving(y, yn, q):
    """With friction, the velocity passes zero inside the step: the piston stops there (stiction
    then holds it, or it slips back at once)."""
    return q[_FRIC] > 0.0 and y[V] * yn[V] < 0.0


@njit(cache=True, error_model="numpy")
def land(y, yc):
    """The step ends at the located state ``yc``."""
    for j in range(NSTATE):
        y[j] = yc[j]


def make_events(step, locate_crossing, locate_level):
    """Compile the located events for a driver's step function ``step(y, u, q, h, W,
    out)`` (the fixed kernels' switched RK step, the adaptive kernel's ramp step) and its
    locators (:mod:`plant.integrate`): ``(hit_stop, at_edge, locate_breakaway, at_rest)``.  Each
    takes the step from ``y`` (valve input ``u``, size ``hs``) up to its event: ``hit_stop`` and
    ``at_edge`` and ``at_rest`` leave ``y`` there (in ``yc`` too) and return the time taken;
    ``locate_breakaway`` returns the sub-step and the state there in ``out`` (the caller decides
    whether to take it).  One factory call per step function: numba's cache knows a closure by
    its name and signature, and the two step functions take different valve inputs (a position,
    a position and rate)."""

    @njit(cache=True, error_model="numpy")
    def hit_stop(y, yn, u, q, hs, t, trk, W, yc):
        """The step from ``y`` to ``yn`` runs into a stop (:func:`into_stop`): it ends there, the
        impact counted in ``trk``, the piston at rest against the stop.  Returns the time taken."""
        x_lo = q[_X01]
        target = x_lo if yn[X] < x_lo else q[_L] - q[_X01]
        s = locate_crossing(y, u, q, hs, X, V, target, W, yc)
        note_impact(trk, yc[V], t + s, -1.0 if target == x_lo else 1.0)
        yc[X] = target
        yc[V] = 0.0
        land(y, yc)
        return s

    @njit(cache=True, error_model="numpy")
    def at_edge(y, u, q, hs, xc, W, yc):
        """The step from ``y`` ends where the piston reaches ``xc`` (a cushion's edge,
        :func:`cushion_edge`).  Returns the time taken."""
        s = locate_crossing(y, u, q, hs, X, V, xc, W, yc)
        yc[X] = xc
        land(y, yc)
        return s

    @njit(cache=True, error_model="numpy")
    def locate_breakaway(y0, u, q, h, W, out):
        """The sub-step at which the pneumatic force reaches the breakaway level (:func:`breaks_away`;
        while the piston is held, a step from y0 of any length up to there is exact: it does not
        move), by false position on the stiction margin; ``out`` holds the state there.  Returns s."""
        lo, hi = 0.0, h
        glo = _stiction_margin(y0, q)
        step(y0, u, q, h, W, out)
        ghi = _stiction_margin(out, q)
        if ghi > 0.0:           # the margin says it holds to the end: it is the stage values that slip
            return h
        for _ in range(60):
            if hi - lo <= 1e-13 * h:
                break
            s = lo + glo * (hi - lo) / (glo - ghi) if glo != ghi else 0.5 * (lo + hi)
            if not (lo < s < hi):
                s = 0.5 * (lo + hi)
            step(y0, u, q, s, W, out)
            g = _stiction_margin(out, q)
            if g > 0.0:
                lo, glo = s, g
            else:
                hi, ghi = s, g
        step(y0, u, q, lo, W, out)
        out[V] = 0.0            # still held there: the slip starts from rest
        return lo

    @njit(cache=True, error_model="numpy")
    def at_rest(y, u, q, hs, W, yc):
        """The velocity passes zero inside the step from ``y`` (:func:`stops_moving`): the step
        ends there with the piston at rest.  Returns the time taken."""
        s = locate_level(y, u, q, hs, V, 0.0, W, yc)
        yc[V] = 0.0
        land(y, yc)
        return s

    return hit_stop, at_edge, locate_breakaway, at_rest
