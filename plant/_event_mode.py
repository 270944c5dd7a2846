"""The event-mode driver: one stroke with every switching crossing located inside the step, the
work strokes of one cylinder share (the acceleration prefix, the braking branches) and the
parallel batches.

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._track import entered, record, stroke_track, region_of, surface_between, track, write_metrics
from ._events import REFINE_SUB, land, near_reversal, reverses
from ._fixed import _hold_after, contact_event, erk_step, locate_crossing, reversal_cut
from .model import reservoirs
from .layout import (NRESUME, NSTATE, NTRACK, OP_HOLD, OP_LATCH, RECW, RS_EVENTS, RS_ON, RS_REGION, RS_STEPS,
                     RS_TBRAKE, RS_XBRAKE, RS_YLAST, RS_ZERO, RS_ZONE, TK_DSIGN, TK_IMPMAX, TK_NIMPACT, V, X, _PA,
                     _PM)


@njit(cache=True, error_model="numpy")
def _resume(y, surf, brake_region, dsign, t0, trk0, rs0):
    """A stroke's bookkeeping where it starts: fresh (``rs0[RS_ON] == 0``), or where another run
    left it (shared work).  Returns (tracking, region, steps, events, zero_run, t_brake, x_brake,
    zone): the region of x among the surfaces, the steps and events taken, the consecutive
    zero-time crossings, when and where braking began (-1, nan: not yet), the graded small
    steps still to take."""
    if trk0[TK_DSIGN] == 0.0:
        trk = stroke_track(dsign, y)
    else:
        trk = trk0.copy()
    if rs0[RS_ON] != 0.0:
        return (trk, int(rs0[RS_REGION]), int(rs0[RS_STEPS]), int(rs0[RS_EVENTS]), int(rs0[RS_ZERO]),
                rs0[RS_TBRAKE], rs0[RS_XBRAKE], int(rs0[RS_ZONE]))
    region = region_of(y[X], surf)
    t_brake = -1.0
    x_brake = np.nan
    if region == brake_region and surf[region] > surf[region - 1]:
        t_brake = t0
        x_brake = y[X]
    return trk, region, 0, 0, 0, t_brake, x_brake, 0


@njit(cache=True, error_model="numpy")
def _branch_out(jw, w, y, yn, Y, q, hs, t, surf, region, branch_to, zero_run, trk, steps, events, t_brake,
                x_brake, zone, ylast, W, yc, WY, WT, WTRK, WRS):
    """The state of the stroke that brakes only up to ``w`` (its braking end), written to row
    ``jw`` of ``WY, WT, WTRK, WRS``: this stroke's state after its own crossing of ``w`` inside
    the step from ``y`` to ``yn``; up to there both take the same steps."""
    if zero_run >= 3:
        # sliding on the surface: that stroke takes the step as it is, like this one
        cs = surf.copy()
        cs[1] = w
        for j in range(NSTATE):
            WY[jw, j] = yn[j]
        tw = t + hs
        WRS[jw, RS_REGION] = region_of(yn[X], cs)
        WRS[jw, RS_ZERO] = 0.0
    else:
        sw = locate_crossing(y, Y, q, hs, X, V, w, W, yc)
        yc[X] = w
        for j in range(NSTATE):
            WY[jw, j] = yc[j]
        tw = t + sw
        WRS[jw, RS_REGION] = branch_to
        WRS[jw, RS_ZERO] = zero_run + 1.0 if sw == 0.0 else 0.0
    tj = trk.copy()
    track(WY[jw], tw, tj)
    for j in range(NTRACK):
        WTRK[jw, j] = tj[j]
    WT[jw] = tw
    WRS[jw, RS_ON] = 1.0
    WRS[jw, RS_STEPS] = steps
    WRS[jw, RS_EVENTS] = events + 1.0
    WRS[jw, RS_TBRAKE] = t_brake
    WRS[jw, RS_XBRAKE] = x_brake
    WRS[jw, RS_ZONE] = zone
    WRS[jw, RS_YLAST] = Y if tw > t else ylast


@njit(cache=True, error_model="numpy")
def _cross_surface(y, Y, q, hs, surf, region, rn, W, yc):
    """The step from ``y`` leaves ``region`` towards ``rn``: it ends on the surface between them
    (the valve switches there).  Returns (time taken, the new region)."""
    target, newr = surface_between(surf, region, rn)
    s = locate_crossing(y, Y, q, hs, X, V, target, W, yc)
    yc[X] = target
    land(y, yc)
    return s, newr


@njit(cache=True, error_model="numpy")
def stroke_event(y, q, surf, ymap, term_region, brake_region, dsign, h, t_max, hold, latch, A, b, rec, met,
                 t0, trk0, rs0, watch, WY, WT, WTRK, WRS):
    """One stroke with every switching crossing located inside the step.

    ``surf`` are the ascending switching positions, ``ymap[r]`` the valve signal in region r
    (r = number of surfaces at or below x).  The stroke arrives on entering ``term_region``;
    arrival ends the stroke (docs/model.md): for ``hold`` seconds after it the positioning signal
    ``ymap[term_region]`` is held, whatever the position, and every impact on either stop until
    then is counted (the piston pushed back off the cap by the braking chamber comes back).
    A sampled controller sees the arrival only at its next scan: for the first ``latch`` seconds
    of the hold the valve stays as it was when the piston arrived.

    Resuming (shared work, see :mod:`plant.simulate`): ``t0``, ``trk0`` and ``rs0`` continue a
    stroke from a state that another run computed (``rs0[RS_ON] == 0``: a fresh stroke).

    Branching: while the piston brakes, the first time it reaches ``watch[j]`` (braking ends in
    the order the piston meets them) the state that a stroke braking only up to ``watch[j]``
    would have after its own crossing is written to ``WY[j], WT[j], WTRK[j], WRS[j]``
    (``WRS[j, RS_ON] = 1``); up to there that stroke and this one take the same steps.

    Each step: a trial step (graded into small ones near a flow reversal), the branches it hands
    out, then the first event inside it, which ends the step there: a switching surface, a stop,
    a cushion's edge, a breakaway, the velocity passing zero, a flow reversing through a port.
    """
    K = np.empty(b.shape[0] * NSTATE)   # stage derivatives, flat (stage s at s * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    t = t0
    trk, region, steps, events, zero_run, t_brake, x_brake, zone = _resume(y, surf, brake_region, dsign, t0,
                                                                           trk0, rs0)
    nw = watch.shape[0]
    jw = 0
    branch_to = brake_region + 1 if dsign > 0 else brake_region - 1
    reached = region == term_region
    vfinal = 0.0 if reached else np.nan
    Y = ymap[region]
    # the valve of the last stretch of time, which a sampled controller keeps on for a scan
    # after the arrival (``latch``)
    ylast = rs0[RS_YLAST] if rs0[RS_ON] != 0.0 else Y
    nrec = record(rec, 0, t, y, Y)
    while not reached and t < t_max:
        Y = ymap[region]
        pr1, pr2 = reservoirs(Y, q)   # the reservoirs the valve connects the chambers to
        # 1. the trial step: inside a graded stretch the small step, else the full one (graded
        # from here if it would pass close to a flow reversal)
        if zone > 0:
            hs = h / REFINE_SUB
            erk_step(y, Y, q, hs, W, yn)
            zone -= 1
        else:
            erk_step(y, Y, q, h, W, yn)
            hs = h
            if near_reversal(y, yn, pr1, pr2):
                hs = h / REFINE_SUB
                erk_step(y, Y, q, hs, W, yn)
                zone = REFINE_SUB - 1
        steps += 1
        # 2. the strokes braking only up to a braking end inside this step leave this one here
        while jw < nw and region == brake_region and (
                yn[X] >= watch[jw] if dsign > 0 else yn[X] < watch[jw]):
            _branch_out(jw, watch[jw], y, yn, Y, q, hs, t, surf, region, branch_to, zero_run, trk, steps, events,
                        t_brake, x_brake, zone, ylast, W, yc, WY, WT, WTRK, WRS)
            jw += 1
        # 3. the first event inside the step ends it
        rn = region_of(yn[X], surf)
        if rn != region and zero_run >= 3:
            # sliding on a surface (the piston at rest on it, each side pushing it across):
            # take the step as it is instead of switching back and forth in zero time
            land(y, yn)
            t += hs
            region = rn
            zero_run = 0
            events += 1
        elif rn != region:
            s, region = _cross_surface(y, Y, q, hs, surf, region, rn, W, yc)
            zero_run = zero_run + 1 if s == 0.0 else 0
            if s > 0.0:
                ylast = Y
            t += s
            events += 1
            t_brake, x_brake, reached, vfinal = entered(region, t, y, trk, surf, brake_region, term_region, dsign,
                                                        t_brake, x_brake)
        else:
            dt, ev = contact_event(y, yn, Y, q, hs, t, trk, W, yc)
            if ev > 0:
                t += dt
                events += 1
            elif reverses(y, yn, pr1, pr2):
                # a flow reversing through a port: the step ends at the reversal
                t += reversal_cut(y, yn, Y, q, hs, W, yc, pr1, pr2)
                land(y, yc)
            else:
                land(y, yn)
                t += hs
            if ev != 1:
                ylast = Y
        track(y, t, trk)
        nrec = record(rec, nrec, t, y, Y)
    nimpact = trk[TK_NIMPACT]
    impmax = trk[TK_IMPMAX]
    back = 0.0
    t_window = t
    if reached:
        y[V] = 0.0  # the piston is stopped by the cap
        if hold > 0.0:
            nimpact, impmax, back, t_window, nrec = _hold_after(y, ylast, ymap[term_region], q, hold, latch, h, A,
                                                                b, rec, nrec, t, dsign, nimpact, impmax)
    write_metrics(met, reached, vfinal, t, t_brake, x_brake, steps, events, ymap[region], nrec, trk,
                  nimpact, impmax, back, t_window)


@njit(cache=True, error_model="numpy")
def no_watch():
    """Arguments of :func:`stroke_event` for a stroke that feeds no branches."""
    return (np.zeros(0), np.zeros((0, NSTATE)), np.zeros(0), np.zeros((0, NTRACK)),
            np.zeros((0, NRESUME)))


@njit(cache=True, error_model="numpy")
def prefix_states(y, q, Yacc, pos, dsign, brake_region, h, t_max, A, b, OUT, TOUT, TRK, RS, OK):
    """Integrate the acceleration phase once and keep the state at each braking start.

    ``pos`` are braking starts in the order the piston meets them.  The steps are the ones a
    stroke of :func:`stroke_event` takes before its first switching crossing, and each kept
    state is the one that stroke would land on, so a stroke continued from it (with RS[j] as
    its resume vector; the caller sets the braking start time where the braking region is not
    empty) gives the same numbers as one run from the start.  OK[j] is False where the piston
    moved backwards before reaching pos[j] (then the prefix is not shared).
    """
    K = np.empty(b.shape[0] * NSTATE)   # stage derivatives, flat (stage s at s * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    trk = stroke_track(dsign, y)
    t = 0.0
    j = 0
    m = pos.shape[0]
    monotonic = True
    steps = 0
    while j < m and dsign * (y[X] - pos[j]) >= 0.0:
        OUT[j] = y
        TOUT[j] = t
        TRK[j] = trk
        RS[j, RS_ON] = 0.0        # starts beyond its braking start: a fresh stroke from here
        OK[j] = True
        j += 1
    pr1, pr2 = reservoirs(Yacc, q)
    zone = 0
    while j < m and t < t_max and monotonic:
        # the same graded step as stroke_event's, written out: as a function call (even
        # inlined by numba) it cost 9 % of the simulator's throughput
        if zone > 0:
            hs = h / REFINE_SUB
            erk_step(y, Yacc, q, hs, W, yn)
            zone -= 1
        else:
            erk_step(y, Yacc, q, h, W, yn)
            hs = h
            if near_reversal(y, yn, pr1, pr2):
                hs = h / REFINE_SUB
                erk_step(y, Yacc, q, hs, W, yn)
                zone = REFINE_SUB - 1
        steps += 1
        # crossing braking start pos[j]: x >= pos (extend) or x < pos (retract), as region_of
        while j < m and (yn[X] >= pos[j] if dsign > 0 else yn[X] < pos[j]):
            s = locate_crossing(y, Yacc, q, hs, X, V, pos[j], W, yc)
            yc[X] = pos[j]
            OUT[j] = yc
            TOUT[j] = t + s
            tj = trk.copy()
            track(yc, t + s, tj)
            TRK[j] = tj
            RS[j, RS_ON] = 1.0
            RS[j, RS_REGION] = brake_region
            RS[j, RS_STEPS] = steps
            RS[j, RS_EVENTS] = 1.0
            RS[j, RS_ZERO] = 1.0 if s == 0.0 else 0.0
            RS[j, RS_TBRAKE] = -1.0
            RS[j, RS_XBRAKE] = np.nan
            RS[j, RS_ZONE] = zone
            RS[j, RS_YLAST] = Yacc
            OK[j] = True
            j += 1
        if dsign * yn[V] < 0.0:
            monotonic = False
        # the plain step a stroke braking later takes here (stroke_event's last branches)
        s = hs
        src = yn
        if reverses(y, yn, pr1, pr2):
            s = reversal_cut(y, yn, Yacc, q, hs, W, yc, pr1, pr2)
            src = yc
        for i in range(NSTATE):
            y[i] = src[i]
        t += s
        track(y, t, trk)
    while j < m:
        OK[j] = False
        j += 1


@njit(cache=True, parallel=True, error_model="numpy")
def batch_event(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, OPT, A, b, MET, T0, TRK0, RS0):
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        w, wy, wt, wtrk, wrs = no_watch()
        stroke_event(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, OPT[i, OP_HOLD],
                     OPT[i, OP_LATCH], A, b, rec, MET[i], T0[i], TRK0[i], RS0[i], w, wy, wt, wtrk, wrs)


@njit(cache=True, parallel=True, error_model="numpy")
def batch_branches(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, OPT, A, b, MET, T0, TRK0, RS0, NW,
                   WATCH, WY, WT, WTRK, WRS):
    """Parent strokes (braking to the end) that hand out the states of their branches."""
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        m = NW[i]
        stroke_event(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, OPT[i, OP_HOLD],
                     OPT[i, OP_LATCH], A, b, rec, MET[i], T0[i], TRK0[i], RS0[i], WATCH[i, :m], WY[i, :m], WT[i, :m],
                     WTRK[i, :m], WRS[i, :m])
