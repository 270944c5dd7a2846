"""The fixed-step core: the RK step of the model, its locators and events, the flow-reversal cut,
:func:`advance` (the valve held for a while, impacts located) and the hold after the arrival.

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._track import hold_track, record, track
from ._events import (REFINE_SUB, _settled, breaks_away, cushion_edge, into_stop, land, make_events, near_reversal,
                      reverses, stops_moving)
from .integrate import make_crossing_locator, make_level_locator, make_switched_erk_step
from .layout import NSTATE, P1, P2, TK_IMPMAX, TK_NIMPACT, TK_REBOUND, V, X, _L, _PA, _PM, _X01
from .model import derivs, derivs_paper, paper_applies, reservoirs


#: the paper's model takes a step of its own right-hand side (a small leaf function), anything
#: else the full one: the choice is made once per step
erk_step = make_switched_erk_step(derivs_paper, derivs, paper_applies)
locate_crossing = make_crossing_locator(erk_step)
locate_level = make_level_locator(erk_step)
#: the contact events (plant._events) for this step
hit_stop, at_edge, locate_breakaway, at_rest = make_events(erk_step, locate_crossing, locate_level)


@njit(cache=True, error_model="numpy")
def reversal_cut(y, yn, Y, q, h, W, yc, pr1, pr2):
    """Where a port's flow reverses inside the step y -> yn (a chamber pressure crossing pr1 or
    pr2, the pressure of the reservoir the valve connects it to), the step must end there: the
    flow function has an infinite slope at that point, which costs RK4 its order (with the
    graded steps of :data:`plant._events.REFINE_ZONE` around it).  Returns the sub-step to the earliest
    reversal with the state just past it in ``yc``, or h (nothing reverses; yc = yn)."""
    c1 = (y[P1] - pr1) * (yn[P1] - pr1) < 0.0 and not _settled(y[P1], yn[P1], pr1)
    c2 = (y[P2] - pr2) * (yn[P2] - pr2) < 0.0 and not _settled(y[P2], yn[P2], pr2)
    if not (c1 or c2):
        for j in range(NSTATE):
            yc[j] = yn[j]
        return h
    s = h
    if c1:
        s = locate_level(y, Y, q, h, P1, pr1, W, yc)
    if c2:
        y2 = np.empty(NSTATE)
        s2 = locate_level(y, Y, q, h, P2, pr2, W, y2)
        if not c1 or s2 < s:      # (s2 == h: yc is the state there too, not a stale one)
            s = s2
            for j in range(NSTATE):
                yc[j] = y2[j]
    return s


@njit(cache=True, error_model="numpy")
def advance(y, Y, q, duration, h, A, b, trk, rec, nrec, t0):
    """Integrate for ``duration`` seconds with valve Y held, in ceil(duration/h) equal substeps.

    Impacts on either stop are located inside the substep: the impact velocity and time go to
    ``trk``, the piston is left at rest against the stop, and the substep is completed from
    there.  A flow reversing through a port ends a piece of the substep too (see
    :func:`reversal_cut`).  Returns the new record count.
    """
    if duration <= 0.0:
        return nrec
    n = int(math.ceil(duration / h - 1e-9))
    if n < 1:
        n = 1
    hs = duration / n
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    K = np.empty(b.shape[0] * NSTATE)   # stage derivatives, flat (stage s at s * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    pr1, pr2 = reservoirs(Y, q)   # the reservoirs the valve connects the chambers to
    for i in range(n):
        rem = hs
        tl = t0 + i * hs
        fresh = False            # yn is the step of the remaining rem from y
        for piece in range(64):  # an impact, a reversal or a refined step ends a piece
            erk_step(y, Y, q, rem, W, yn)
            fresh = True
            step = rem
            if near_reversal(y, yn, pr1, pr2) and rem > hs / REFINE_SUB * 1.000001:
                step = hs / REFINE_SUB
                erk_step(y, Y, q, step, W, yn)
                fresh = False
            if into_stop(yn, q):
                s = hit_stop(y, yn, Y, q, step, tl, trk, W, yc)
                track(yc, tl + s, trk)
            elif not math.isnan(cushion_edge(y, yn, q)):
                s = at_edge(y, Y, q, step, cushion_edge(y, yn, q), W, yc)
            elif breaks_away(y, yn, q) and step > 1e-9 * hs:
                s = locate_breakaway(y, Y, q, step, W, yc)
                if s <= 0.0:
                    s = step
                    for j in range(NSTATE):
                        yc[j] = yn[j]
            elif stops_moving(y, yn, q):
                s = at_rest(y, Y, q, step, W, yc)   # stiction holds it or it slips back
            elif reverses(y, yn, pr1, pr2):
                s = reversal_cut(y, yn, Y, q, step, W, yc, pr1, pr2)
            elif step == rem:
                break
            else:                # a refined piece, taken as it is
                s = step
                for j in range(NSTATE):
                    yc[j] = yn[j]
            for j in range(NSTATE):
                y[j] = yc[j]
            fresh = False
            rem -= s
            tl += s
            if rem <= 1e-15 * hs:
                rem = 0.0
                break
        if rem > 0.0:
            if not fresh:        # 64 pieces were not enough: the rest in one step
                erk_step(y, Y, q, rem, W, yn)
            for j in range(NSTATE):
                y[j] = yn[j]
            if y[X] > x_hi:      # only after 64 pieces: rest against the stop
                y[X] = x_hi
                y[V] = 0.0
            elif y[X] < x_lo:
                y[X] = x_lo
                y[V] = 0.0
        t = t0 + (i + 1) * hs
        track(y, t, trk)
        nrec = record(rec, nrec, t, y, Y)
    return nrec


@njit(cache=True, error_model="numpy")
def contact_event(y, yn, u, q, hs, t, trk, W, yc):
    """The first contact event inside the step from ``y`` to ``yn`` (valve input ``u``), in the
    event drivers' order: a stop, a cushion's edge, a breakaway (where it is inside the step), the
    velocity passing zero.  The step is taken up to it (``y`` there, the impact counted in
    ``trk``).  Returns (the time taken, 0: none, y unchanged; 1: a stop; 2: another)."""
    if into_stop(yn, q):
        return hit_stop(y, yn, u, q, hs, t, trk, W, yc), 1
    if not math.isnan(cushion_edge(y, yn, q)):
        return at_edge(y, u, q, hs, cushion_edge(y, yn, q), W, yc), 2
    if breaks_away(y, yn, q):
        s = locate_breakaway(y, u, q, hs, W, yc)
        if s > 0.0:          # held by stiction, the piston breaks away inside the step
            land(y, yc)
            return s, 2
    if stops_moving(y, yn, q):
        return at_rest(y, u, q, hs, W, yc), 2
    return 0.0, 0


@njit(cache=True, error_model="numpy")
def _hold_after(y, ylast, Yhold, q, hold, latch, h, A, b, rec, nrec, t, dsign, nimpact, impmax):
    """After the arrival: for ``hold`` seconds the positioning signal ``Yhold`` (for the first
    ``latch`` of them the valve ``ylast`` the piston arrived with, a sampled controller seeing the
    arrival only at its next scan), every impact on either stop counted.  Returns (impacts, largest
    impact [m/s], largest travel back from the cap [m], the window's end, the record count)."""
    post = hold_track(dsign, y, nimpact, impmax)
    late = latch if latch < hold else hold
    if late > 0.0:
        nrec = advance(y, ylast, q, late, h, A, b, post, rec, nrec, t)
    nrec = advance(y, Yhold, q, hold - late, h, A, b, post, rec, nrec, t + late)
    return post[TK_NIMPACT], post[TK_IMPMAX], post[TK_REBOUND], t + hold, nrec
