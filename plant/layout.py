"""Every positional layout of the compiled kernels, in one place: named indices (plain ints,
which numba takes as compile-time constants) and the vector lengths.

* the **state** y (:data:`NSTATE` rows): chamber pressures and temperatures, position,
  velocity, then the four air accumulators (kg): supply in, back to the supply, vented,
  drawn from the atmosphere;
* the **parameter vector** q (:data:`NQ` rows, :meth:`plant.params.CylinderParams.to_vector`):
  the paper's fields, derived constants, the effects of real hardware and their derived ones;
* a finished stroke's **metrics** row (:data:`NMET`, :class:`plant.simulate.StrokeBatch` reads it);
* the **tracking** vector of a running stroke (:data:`NTRACK`: top speed, rebound, impacts, the
  speed at the switchings after the braking start);
* the **resume** vector (:data:`NRESUME`): where a stroke continues from a shared prefix or a
  branch (plant.simulate's shared work);
* the **loop state** of an adaptive stroke between two steps (:data:`NALOOP`: plant._adaptive's
  strokes that share their common start, a follower taking the leader's state where they part);
* the **valve state** (:data:`NVALVE`, :mod:`plant.valve`): the spool's ramp and the queue of
  commanded edges;
* a **recorded** row (:data:`RECW`): t, the state, the valve signal.

No other module defines an index into these vectors (tests/test_layout.py).  numba's on-disk
cache keys a compiled function on its own source file: after changing a layout here, clear
``plant/__pycache__`` (the kernels would otherwise keep the old numbers).
"""
from __future__ import annotations

__all__ = ["STATE_NAMES", "NSTATE", "NPHYS", "AIR", "NQ", "NMET", "NTRACK", "NRESUME", "NALOOP", "NVALVE", "RECW", "MAXPEND"]

# -- the state y ---------------------------------------------------------------------------------
STATE_NAMES = ("p1", "T1", "p2", "T2", "x", "v", "m_sup_in", "m_sup_out", "m_vent", "m_atm_in")
P1, T1, P2, T2, X, V, MSI, MSO, MVE, MAI = range(10)
NSTATE = 10
#: the physical rows (the rest are accumulators nothing depends on)
NPHYS = 6
#: the air accumulators (kg): supply in, back to the supply, vented, drawn from the atmosphere
AIR = slice(MSI, MAI + 1)

# -- the parameter vector q ----------------------------------------------------------------------
_K, _R, _TM, _TA, _PM, _PA, _F1, _F2, _A1, _A2, _X01, _X02, _L, _M, _P, \
    _CSUP, _CATM, _SQKR, _KR, \
    _C1, _C2, _B1, _B2, _SM1, _SM2, _FR0, _FRC, _FRS, _VS, _CV, _ALPHA, _TW, \
    _TON, _TOFF, _TOPEN, _VTYPE, _LC1, _LC2, _FC1, _FC2, _FE1, _FE2, _FX, _CE1, _CE2, _CX, \
    _PIBORE, _FRIC, _XC1, _XC2, _PLAIN = range(51)
NQ = 51

# -- a finished stroke's metrics row -------------------------------------------------------------
M_REACHED, M_VFINAL, M_REBOUND, M_TEND, M_TMOTION, M_TBRAKE, M_XBRAKE, M_STEPS, M_EVENTS, \
    M_VMAX, M_VALVE, M_NREC, M_NIMPACT, M_IMPMAX, M_BACK, M_TWINDOW, M_VSWITCH = range(17)
NMET = 17

# -- the tracking vector of a running stroke (the drivers and the plant node's advance) ----------
# (TK_FWD: 1 once the piston has moved in the stroke's direction; before, a stroke that starts
# with the piston still carried the other way by the last one's bounce follows it back and its
# rebound, the turning back, counts from where it turns: plant._track.stroke_track)
TK_DSIGN, TK_UMAX, TK_REBOUND, TK_VMAX, TK_TMOTION, TK_NIMPACT, TK_IMPV, TK_IMPT, TK_IMPSTOP, \
    TK_IMPMAX, TK_VSWITCH, TK_FWD = range(12)
NTRACK = 12

# -- the resume vector: where a stroke continues from a shared prefix or branch ------------------
RS_ON, RS_REGION, RS_STEPS, RS_EVENTS, RS_ZERO, RS_TBRAKE, RS_XBRAKE, RS_ZONE, RS_YLAST = range(9)
NRESUME = 9

# -- a stroke's options as the kernels' entries take them (plant.options.StrokeOptions.rows) ------
OP_HOLD, OP_LATCH, OP_TURN_BACK, OP_IMPACTS_ONLY = range(4)
NOPT = 4

# -- the loop state of an adaptive stroke between two steps (plant._adaptive) --------------------
AL_T, AL_H, AL_STEPS, AL_EVENTS, AL_ZERO, AL_YLAST, AL_TBRAKE, AL_XBRAKE, AL_REGION, AL_REACHED, AL_VFINAL, \
    AL_NREC, AL_BUDGET, AL_STALL = range(14)
NALOOP = 14

# -- the valve state: the ramp under way, then the queue of (instant, target) edges --------------
VS_U, VS_FROM, VS_TO, VS_T0, VS_T1, VS_CMD, VS_N = range(7)
VS_PEND = 7
MAXPEND = 16
NVALVE = VS_PEND + 2 * MAXPEND

# -- a recorded row: t, the state, the valve signal -----------------------------------------------
RECW = NSTATE + 2
