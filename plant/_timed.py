"""The timed-valve driver: the event mode for a valve with dead times and a moving spool
(:mod:`plant.valve`), the valve's schedule broken into the steps.

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import valve as VALVE
from ._track import entered, hold_track, record, stroke_track, region_of, track, write_metrics
from ._events import land
from ._fixed import advance, contact_event, erk_step
from ._event_mode import _cross_surface
from .layout import NSTATE, OP_HOLD, OP_LATCH, RECW, TK_IMPMAX, TK_NIMPACT, TK_REBOUND, V, X


# -- a valve with dead times and a moving spool (plant.valve) ------------------------------------
@njit(cache=True, error_model="numpy")
def advance_timed(y, vs, q, duration, h, A, b, trk, rec, nrec, t0):
    """:func:`advance` for a valve with dead times and a moving spool: the commands are in the
    valve state ``vs`` already; the time is cut where the spool starts or stops moving, and
    while it moves it is taken in pieces of at most h at the piece's middle position."""
    t = t0
    t_end = t0 + duration
    while t < t_end - 1e-15:
        u = VALVE.update(vs, t, q)
        tb = VALVE.next_break(vs, t)
        if VALVE.moving(vs, t):
            piece = min(h, tb - t, t_end - t)
            u = VALVE.position_at(vs, t + 0.5 * piece)
        else:
            piece = min(tb, t_end) - t
        nrec = advance(y, u, q, piece, h, A, b, trk, rec, nrec, t)
        t += piece
    VALVE.update(vs, t_end, q)
    return nrec


@njit(cache=True, error_model="numpy")
def stroke_timed(y, q, surf, ymap, term_region, brake_region, dsign, h, t_max, hold, latch, valve0, A, b,
                 rec, met):
    """One stroke of :func:`plant._event_mode.stroke_event` (the valve commanded at every located crossing) for a
    valve with dead times and a moving spool: the valve follows the commands as
    :func:`plant.valve.update` says; steps end where the spool starts or stops moving, and a
    step while it moves takes its middle position.  Flow reversals are not located here (a
    spool between positions connects a chamber to both reservoirs at once).  ``valve0`` is the
    valve's position before the stroke."""
    K = np.empty(b.shape[0] * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    vs = VALVE.new_valve(valve0)
    t = 0.0
    trk = stroke_track(dsign, y)
    region = region_of(y[X], surf)
    VALVE.command(vs, t, ymap[region], q)
    steps = 0
    events = 0
    zero_run = 0
    t_brake = -1.0
    x_brake = np.nan
    if region == brake_region and surf[region] > surf[region - 1]:
        t_brake = 0.0
        x_brake = y[X]
    reached = region == term_region
    vfinal = 0.0 if reached else np.nan
    nrec = record(rec, 0, t, y, VALVE.update(vs, t, q))
    tb = -1.0                 # the valve's next break, and its state until then (cached)
    u_rest = 0.0
    mov = False
    while not reached and t < t_max:
        if t >= tb - 1e-15:
            u_rest = VALVE.update(vs, t, q)
            tb = VALVE.next_break(vs, t)
            mov = VALVE.moving(vs, t)
        hs = h if tb - t > h else tb - t
        u = VALVE.position_at(vs, t + 0.5 * hs) if mov else u_rest
        erk_step(y, u, q, hs, W, yn)
        steps += 1
        rn = region_of(yn[X], surf)
        if rn != region and zero_run >= 3:
            for j in range(NSTATE):       # sliding on a surface: take the step as it is
                y[j] = yn[j]
            t += hs
            region = rn
            zero_run = 0
            events += 1
            VALVE.command(vs, t, ymap[region], q)
            tb = -1.0
        elif rn != region:
            s, region = _cross_surface(y, u, q, hs, surf, region, rn, W, yc)
            zero_run = zero_run + 1 if s == 0.0 else 0
            t += s
            events += 1
            VALVE.command(vs, t, ymap[region], q)
            tb = -1.0
            t_brake, x_brake, reached, vfinal = entered(region, t, y, trk, surf, brake_region, term_region, dsign,
                                                        t_brake, x_brake)
        else:
            dt, ev = contact_event(y, yn, u, q, hs, t, trk, W, yc)
            if ev > 0:
                t += dt
                events += 1
            else:
                land(y, yn)
                t += hs
        track(y, t, trk)
        nrec = record(rec, nrec, t, y, u)
    nimpact = trk[TK_NIMPACT]
    impmax = trk[TK_IMPMAX]
    back = 0.0
    t_window = t
    if reached:
        y[V] = 0.0
        if hold > 0.0:
            post = hold_track(dsign, y, nimpact, impmax)
            # the controller that sees the arrival ``latch`` late commands positioning then
            late = latch if latch < hold else hold
            if late > 0.0:
                nrec = advance_timed(y, vs, q, late, h, A, b, post, rec, nrec, t)
            VALVE.command(vs, t + late, ymap[term_region], q)
            nrec = advance_timed(y, vs, q, hold - late, h, A, b, post, rec, nrec, t + late)
            nimpact = post[TK_NIMPACT]
            impmax = post[TK_IMPMAX]
            back = post[TK_REBOUND]
            t_window = t + hold
    write_metrics(met, reached, vfinal, t, t_brake, x_brake, steps, events, vs[VALVE.VS_CMD], nrec, trk,
                  nimpact, impmax, back, t_window)


@njit(cache=True, parallel=True, error_model="numpy")
def batch_timed(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, OPT, valve0, A, b, MET):
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        stroke_timed(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, OPT[i, OP_HOLD],
                     OPT[i, OP_LATCH], valve0[i], A, b, rec, MET[i])
