"""The contact events of a stroke, one definition each for every driver: the impact on a stop, a
cushion's edge, the breakaway of a piston held by stiction, the stop of a moving one
(friction), and a port's flow reversing.  Each is a test on a step (does the step y -> yn
cross it?) and, made by :func:`make_events` for a driver's step function, where it is inside
the step and the state there.

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .layout import P1, P2, V, X, _A1, _A2, _FR0, _FRC, _FRIC, _FRS, _P, _XC1, _XC2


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
