"""What a stroke driver keeps of a stroke as it runs: its region among the switching surfaces, the
tracking row (the furthest position, the rebound, the largest velocity, the impacts), the record
of its steps and the metrics row it ends with.  Shared by every driver, fixed-step and adaptive.

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .layout import (M_BACK, M_EVENTS, M_IMPMAX, M_NIMPACT, M_NREC, M_REACHED, M_REBOUND, M_STEPS, M_TBRAKE, M_TEND,
                     M_TMOTION, M_TWINDOW, M_VALVE, M_VFINAL, M_VMAX, M_VSWITCH, M_XBRAKE, NSTATE, NTRACK, TK_DSIGN,
                     TK_IMPMAX, TK_IMPSTOP, TK_IMPT, TK_IMPV, TK_NIMPACT, TK_REBOUND, TK_TMOTION, TK_UMAX, TK_VMAX, TK_FWD,
                     TK_VSWITCH, V, X)


@njit(cache=True, error_model="numpy")
def region_of(x, surf):
    r = 0
    for i in range(surf.shape[0]):
        if surf[i] <= x:
            r += 1
    return r


@njit(cache=True, error_model="numpy")
def new_track(dsign, y):
    """A tracking row from y: every travel against ``dsign`` counts (a hold's travel back)."""
    trk = np.zeros(NTRACK)
    trk[TK_DSIGN] = dsign
    trk[TK_UMAX] = dsign * y[X]
    trk[TK_TMOTION] = 0.0 if y[V] != 0.0 else -1.0
    trk[TK_IMPSTOP] = 0.0
    trk[TK_FWD] = 1.0
    return trk


@njit(cache=True, error_model="numpy")
def stroke_track(dsign, y):
    """A stroke's tracking row from its start state y.  A piston that starts it still carried
    the other way (a short dwell after the last stroke's arrival: its bounce off the stop) is
    followed back until it turns, and the stroke's rebound (its turning back before the
    arrival) counts from there: the last stroke's way is no turning back of this one (a 30-60 ms
    dwell found every braking start, and none, 'turning back' by the 0.7 mm of that bounce)."""
    trk = new_track(dsign, y)
    if dsign * y[V] < 0.0:
        trk[TK_FWD] = 0.0
    return trk


@njit(cache=True, error_model="numpy")
def track(y, t, trk):
    u = trk[TK_DSIGN] * y[X]
    if trk[TK_FWD] == 0.0:
        trk[TK_UMAX] = u
        if trk[TK_DSIGN] * y[V] >= 0.0:
            trk[TK_FWD] = 1.0
    if u > trk[TK_UMAX]:
        trk[TK_UMAX] = u
    rb = trk[TK_UMAX] - u
    if rb > trk[TK_REBOUND]:
        trk[TK_REBOUND] = rb
    av = abs(y[V])
    if av > trk[TK_VMAX]:
        trk[TK_VMAX] = av
    if trk[TK_TMOTION] < 0.0 and y[V] != 0.0:
        trk[TK_TMOTION] = t


#: A piston that touches a stop slower than this [m/s] (the resolution of the velocity on the
#: wire) re-establishes contact rather than impacting: right after an impact the integrator can
#: let it leave and touch again at a few um/s within the same step, which must not hide the
#: impact itself.
IMPACT_MIN = 1e-4


@njit(cache=True, error_model="numpy")
def note_impact(trk, v, t, stop):
    """An impact on a stop (+1 upper, -1 lower) at velocity v [m/s] and time t [s]."""
    if abs(v) < IMPACT_MIN:
        return
    trk[TK_NIMPACT] += 1.0
    trk[TK_IMPV] = v
    trk[TK_IMPT] = t
    trk[TK_IMPSTOP] = stop
    if abs(v) > trk[TK_IMPMAX]:
        trk[TK_IMPMAX] = abs(v)


@njit(cache=True, error_model="numpy")
def record(rec, nrec, t, y, Y):
    if nrec < rec.shape[0]:
        rec[nrec, 0] = t
        for i in range(NSTATE):
            rec[nrec, 1 + i] = y[i]
        rec[nrec, NSTATE + 1] = Y
        return nrec + 1
    return nrec


@njit(cache=True, error_model="numpy")
def write_metrics(met, reached, vfinal, t_end, t_brake, x_brake, steps, events, valve, nrec, trk,
                  nimpact, impmax, back, t_window):
    """The metrics row of a finished stroke (layout M_*).  ``trk`` holds what was tracked up to
    the arrival; ``nimpact``, ``impmax`` [m/s] count every impact on either stop until the end of
    the stroke's window ``t_window`` (the next stroke's start), ``back`` [m] is the largest travel
    back from the cap after the arrival."""
    met[M_REACHED] = 1.0 if reached else 0.0
    met[M_VFINAL] = vfinal
    met[M_REBOUND] = trk[TK_REBOUND]
    met[M_TEND] = t_end
    met[M_TMOTION] = trk[TK_TMOTION]
    met[M_TBRAKE] = t_brake
    met[M_XBRAKE] = x_brake
    met[M_STEPS] = steps
    met[M_EVENTS] = events
    met[M_VMAX] = trk[TK_VMAX]
    met[M_VALVE] = valve
    met[M_NREC] = nrec
    met[M_NIMPACT] = nimpact
    met[M_IMPMAX] = impmax
    met[M_BACK] = back
    met[M_TWINDOW] = t_window
    met[M_VSWITCH] = trk[TK_VSWITCH]


@njit(cache=True, error_model="numpy")
def surface_between(surf, region, rn):
    """The switching surface between ``region`` and its neighbour towards ``rn``: (its position,
    the region beyond it)."""
    if rn > region:
        return surf[region], region + 1
    return surf[region - 1], region - 1


@njit(cache=True, error_model="numpy")
def entered(region, t, y, trk, surf, brake_region, term_region, dsign, t_brake, x_brake):
    """A switching crossing into ``region`` at t, the piston at y: the braking start where it
    enters a non-empty braking region the first time, the arrival where it enters the terminal
    region (its impact noted in ``trk``), and the largest speed at a crossing after the braking
    start (``trk[TK_VSWITCH]``: the braking end's, which a sampled controller switches late by its
    own speed times its window).  Returns (t_brake, x_brake, arrived, final velocity or nan)."""
    # (a crossing forward into a region beyond the braking region, an empty one's too: regions
    # number by position, so a retract's lie below it; a piston turning back across the braking
    # start crosses none)
    if region != term_region and (region - brake_region) * dsign > 0 and abs(y[V]) > trk[TK_VSWITCH]:
        trk[TK_VSWITCH] = abs(y[V])
    if region == brake_region and t_brake < 0.0 and surf[region] > surf[region - 1]:
        t_brake = t
        x_brake = y[X]
    if region == term_region:
        vfinal = abs(y[V])
        note_impact(trk, y[V], t, dsign)
        return t_brake, x_brake, True, vfinal
    return t_brake, x_brake, False, np.nan


@njit(cache=True, error_model="numpy")
def hold_track(dsign, y, nimpact, impmax):
    """The tracking row of the hold after an arrival: new from the arrival's state, counting on
    from the stroke's impacts."""
    post = new_track(dsign, y)
    post[TK_NIMPACT] = nimpact
    post[TK_IMPMAX] = impmax
    return post
