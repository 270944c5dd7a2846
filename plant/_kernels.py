"""Compiled stroke drivers: event-accurate switching and the sampled-controller mode.

Private: :mod:`plant.simulate` is the public face.  Each driver runs one cylinder; the batch
drivers run many in parallel threads (``prange``).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from dbc import face as _face

from . import valve as VALVE
from .integrate import make_crossing_locator, make_level_locator, make_switched_erk_step
from .layout import _A1, _A2, _FR0, _FRC, _FRIC, _FRS, _P, _XC1, _XC2, NSTATE, P1, P2, X, V
from .model import derivs, derivs_paper, paper_applies

#: the paper's model takes a step of its own right-hand side (a small leaf function), anything
#: else the full one: the choice is made once per step
erk_step = make_switched_erk_step(derivs_paper, derivs, paper_applies)
locate_crossing = make_crossing_locator(erk_step)
locate_level = make_level_locator(erk_step)

# the metrics, tracking and resume layouts (plant.layout), named here too for the drivers' callers
from .layout import (_L, _PA, _PM, _X01, M_BACK, M_EVENTS, M_IMPMAX, M_NIMPACT, M_NREC, M_REACHED,  # noqa: F401
                     M_REBOUND, M_STEPS, M_TBRAKE, M_TEND, M_TMOTION, M_TWINDOW, M_VALVE, M_VFINAL, M_VMAX,
                     M_XBRAKE, NMET, NRESUME, NTRACK, RECW, RS_EVENTS, RS_ON, RS_REGION, RS_STEPS, RS_TBRAKE,
                     RS_XBRAKE, RS_YLAST, RS_ZERO, RS_ZONE, TK_DSIGN, TK_IMPMAX, TK_IMPSTOP, TK_IMPT, TK_IMPV,
                     TK_NIMPACT, TK_REBOUND, TK_TMOTION, TK_UMAX, TK_VMAX)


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
def reversal_cut(y, yn, Y, q, h, A, b, K, ytmp, yc, pr1, pr2):
    """Where a port's flow reverses inside the step y -> yn (a chamber pressure crossing pr1 or
    pr2, the pressure of the reservoir the valve connects it to), the step must end there: the
    flow function has an infinite slope at that point, which costs RK4 its order (with the
    graded steps of :data:`REFINE_ZONE` around it).  Returns the sub-step to the earliest
    reversal with the state just past it in ``yc``, or h (nothing reverses; yc = yn)."""
    c1 = (y[P1] - pr1) * (yn[P1] - pr1) < 0.0 and not _settled(y[P1], yn[P1], pr1)
    c2 = (y[P2] - pr2) * (yn[P2] - pr2) < 0.0 and not _settled(y[P2], yn[P2], pr2)
    if not (c1 or c2):
        for j in range(NSTATE):
            yc[j] = yn[j]
        return h
    s = h
    if c1:
        s = locate_level(y, Y, q, h, P1, pr1, A, b, K, ytmp, yc)
    if c2:
        y2 = np.empty(NSTATE)
        s2 = locate_level(y, Y, q, h, P2, pr2, A, b, K, ytmp, y2)
        if s2 < s:
            s = s2
            for j in range(NSTATE):
                yc[j] = y2[j]
    return s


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
def locate_breakaway(y0, u, q, h, A, b, K, ytmp, out):
    """The sub-step at which the pneumatic force reaches the breakaway level (while the piston
    is held, a step from y0 of any length up to there is exact: it does not move), by false
    position on the stiction margin; ``out`` holds the state there.  Returns s."""
    lo, hi = 0.0, h
    glo = _stiction_margin(y0, q)
    erk_step(y0, u, q, h, A, b, K, ytmp, out)
    ghi = _stiction_margin(out, q)
    if ghi > 0.0:           # the margin says it holds to the end: it is the stage values that slip
        return h
    for _ in range(60):
        if hi - lo <= 1e-13 * h:
            break
        s = lo + glo * (hi - lo) / (glo - ghi) if glo != ghi else 0.5 * (lo + hi)
        if not (lo < s < hi):
            s = 0.5 * (lo + hi)
        erk_step(y0, u, q, s, A, b, K, ytmp, out)
        g = _stiction_margin(out, q)
        if g > 0.0:
            lo, glo = s, g
        else:
            hi, ghi = s, g
    erk_step(y0, u, q, lo, A, b, K, ytmp, out)
    out[V] = 0.0            # still held there: the slip starts from rest
    return lo


@njit(cache=True, error_model="numpy")
def region_of(x, surf):
    r = 0
    for i in range(surf.shape[0]):
        if surf[i] <= x:
            r += 1
    return r


@njit(cache=True, error_model="numpy")
def new_track(dsign, y):
    trk = np.zeros(NTRACK)
    trk[TK_DSIGN] = dsign
    trk[TK_UMAX] = dsign * y[X]
    trk[TK_TMOTION] = 0.0 if y[V] != 0.0 else -1.0
    trk[TK_IMPSTOP] = 0.0
    return trk


@njit(cache=True, error_model="numpy")
def track(y, t, trk):
    u = trk[TK_DSIGN] * y[X]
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
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    pr1 = q[_PA] if Y > 0.5 else q[_PM]   # the reservoirs the valve connects the chambers to
    pr2 = q[_PM] if Y > 0.5 else q[_PA]
    for i in range(n):
        rem = hs
        tl = t0 + i * hs
        fresh = False            # yn is the step of the remaining rem from y
        for piece in range(64):  # an impact, a reversal or a refined step ends a piece
            erk_step(y, Y, q, rem, A, b, K, ytmp, yn)
            fresh = True
            step = rem
            if near_reversal(y, yn, pr1, pr2) and rem > hs / REFINE_SUB * 1.000001:
                step = hs / REFINE_SUB
                erk_step(y, Y, q, step, A, b, K, ytmp, yn)
                fresh = False
            stop = 0
            if yn[X] > x_hi and yn[V] > 0.0:
                stop = 1
            elif yn[X] < x_lo and yn[V] < 0.0:
                stop = -1
            if stop != 0:
                target = x_hi if stop == 1 else x_lo
                s = locate_crossing(y, Y, q, step, X, V, target, A, b, K, ytmp, yc)
                note_impact(trk, yc[V], tl + s, stop)
                yc[X] = target
                yc[V] = 0.0
                track(yc, tl + s, trk)
            elif not math.isnan(cushion_edge(y, yn, q)):
                xc = cushion_edge(y, yn, q)
                s = locate_crossing(y, Y, q, step, X, V, xc, A, b, K, ytmp, yc)
                yc[X] = xc
            elif breaks_away(y, yn, q) and step > 1e-9 * hs:
                s = locate_breakaway(y, Y, q, step, A, b, K, ytmp, yc)
                if s <= 0.0:
                    s = step
                    for j in range(NSTATE):
                        yc[j] = yn[j]
            elif q[_FRIC] > 0.0 and y[V] * yn[V] < 0.0:
                s = locate_level(y, Y, q, step, V, 0.0, A, b, K, ytmp, yc)
                yc[V] = 0.0      # the piston stops: stiction holds it or it slips back
            elif reverses(y, yn, pr1, pr2):
                s = reversal_cut(y, yn, Y, q, step, A, b, K, ytmp, yc, pr1, pr2)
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
                erk_step(y, Y, q, rem, A, b, K, ytmp, yn)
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
def _resume(y, surf, brake_region, dsign, t0, trk0, rs0):
    """A stroke's bookkeeping where it starts: fresh (``rs0[RS_ON] == 0``), or where another run
    left it (shared work).  Returns (tracking, region, steps, events, zero_run, t_brake, x_brake,
    zone): the region of x among the surfaces, the steps and events taken, the consecutive
    zero-time crossings, when and where braking began (-1, nan: not yet), the graded small
    steps still to take."""
    if trk0[TK_DSIGN] == 0.0:
        trk = new_track(dsign, y)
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
                x_brake, zone, ylast, A, b, K, ytmp, yc, WY, WT, WTRK, WRS):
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
        sw = locate_crossing(y, Y, q, hs, X, V, w, A, b, K, ytmp, yc)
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
def _land(y, yc):
    """The step ends at the located state ``yc``."""
    for j in range(NSTATE):
        y[j] = yc[j]


@njit(cache=True, error_model="numpy")
def _cross_surface(y, Y, q, hs, surf, region, rn, A, b, K, ytmp, yc):
    """The step from ``y`` leaves ``region`` towards ``rn``: it ends on the surface between them
    (the valve switches there).  Returns (time taken, the new region)."""
    if rn > region:
        target = surf[region]
        newr = region + 1
    else:
        target = surf[region - 1]
        newr = region - 1
    s = locate_crossing(y, Y, q, hs, X, V, target, A, b, K, ytmp, yc)
    yc[X] = target
    _land(y, yc)
    return s, newr


@njit(cache=True, error_model="numpy")
def _hit_stop(y, yn, Y, q, hs, t, x_lo, x_hi, trk, A, b, K, ytmp, yc):
    """The step from ``y`` to ``yn`` runs into a stop: it ends there, the impact counted in
    ``trk``, the piston at rest against the stop.  Returns the time taken."""
    target = x_lo if yn[X] < x_lo else x_hi
    s = locate_crossing(y, Y, q, hs, X, V, target, A, b, K, ytmp, yc)
    note_impact(trk, yc[V], t + s, -1.0 if target == x_lo else 1.0)
    yc[X] = target
    yc[V] = 0.0
    _land(y, yc)
    return s


@njit(cache=True, error_model="numpy")
def _at_position(y, Y, q, hs, xc, A, b, K, ytmp, yc):
    """The step from ``y`` ends where the piston reaches ``xc`` (a cushion's edge).  Returns the
    time taken."""
    s = locate_crossing(y, Y, q, hs, X, V, xc, A, b, K, ytmp, yc)
    yc[X] = xc
    _land(y, yc)
    return s


@njit(cache=True, error_model="numpy")
def _at_rest(y, Y, q, hs, A, b, K, ytmp, yc):
    """The velocity passes zero inside the step from ``y``: the step ends there with the piston
    at rest (stiction holds it, the right-hand side keeping it at rest while the force stays below
    breakaway, or it slips back at once).  Returns the time taken."""
    s = locate_level(y, Y, q, hs, V, 0.0, A, b, K, ytmp, yc)
    yc[V] = 0.0
    _land(y, yc)
    return s


@njit(cache=True, error_model="numpy")
def _kept(box, value):
    """``value``, also kept in ``box[0]``: a value located inside a condition, used in its branch."""
    box[0] = value
    return value


@njit(cache=True, error_model="numpy")
def _hold_after(y, ylast, Yhold, q, hold, latch, h, A, b, rec, nrec, t, dsign, nimpact, impmax):
    """After the arrival: for ``hold`` seconds the positioning signal ``Yhold`` (for the first
    ``latch`` of them the valve ``ylast`` the piston arrived with, a sampled controller seeing the
    arrival only at its next scan), every impact on either stop counted.  Returns (impacts, largest
    impact [m/s], largest travel back from the cap [m], the window's end, the record count)."""
    post = new_track(dsign, y)
    post[TK_NIMPACT] = nimpact
    post[TK_IMPMAX] = impmax
    late = latch if latch < hold else hold
    if late > 0.0:
        nrec = advance(y, ylast, q, late, h, A, b, post, rec, nrec, t)
    nrec = advance(y, Yhold, q, hold - late, h, A, b, post, rec, nrec, t + late)
    return post[TK_NIMPACT], post[TK_IMPMAX], post[TK_REBOUND], t + hold, nrec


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
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    box = np.empty(1)
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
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
        pr1 = q[_PA] if Y > 0.5 else q[_PM]   # the reservoirs the valve connects the chambers to
        pr2 = q[_PM] if Y > 0.5 else q[_PA]
        # 1. the trial step: inside a graded stretch the small step, else the full one (graded
        # from here if it would pass close to a flow reversal)
        if zone > 0:
            hs = h / REFINE_SUB
            erk_step(y, Y, q, hs, A, b, K, ytmp, yn)
            zone -= 1
        else:
            erk_step(y, Y, q, h, A, b, K, ytmp, yn)
            hs = h
            if near_reversal(y, yn, pr1, pr2):
                hs = h / REFINE_SUB
                erk_step(y, Y, q, hs, A, b, K, ytmp, yn)
                zone = REFINE_SUB - 1
        steps += 1
        # 2. the strokes braking only up to a braking end inside this step leave this one here
        while jw < nw and region == brake_region and (
                yn[X] >= watch[jw] if dsign > 0 else yn[X] < watch[jw]):
            _branch_out(jw, watch[jw], y, yn, Y, q, hs, t, surf, region, branch_to, zero_run, trk, steps, events,
                        t_brake, x_brake, zone, ylast, A, b, K, ytmp, yc, WY, WT, WTRK, WRS)
            jw += 1
        # 3. the first event inside the step ends it
        rn = region_of(yn[X], surf)
        if rn != region and zero_run >= 3:
            # sliding on a surface (the piston at rest on it, each side pushing it across):
            # take the step as it is instead of switching back and forth in zero time
            _land(y, yn)
            t += hs
            region = rn
            zero_run = 0
            events += 1
        elif rn != region:
            s, region = _cross_surface(y, Y, q, hs, surf, region, rn, A, b, K, ytmp, yc)
            zero_run = zero_run + 1 if s == 0.0 else 0
            if s > 0.0:
                ylast = Y
            t += s
            events += 1
            if region == brake_region and t_brake < 0.0 and surf[region] > surf[region - 1]:
                t_brake = t
                x_brake = y[X]
            if region == term_region:
                reached = True
                vfinal = abs(y[V])
                note_impact(trk, y[V], t, dsign)
        elif yn[X] < x_lo and yn[V] < 0.0 or yn[X] > x_hi and yn[V] > 0.0:
            t += _hit_stop(y, yn, Y, q, hs, t, x_lo, x_hi, trk, A, b, K, ytmp, yc)
            events += 1
        elif not math.isnan(cushion_edge(y, yn, q)):
            t += _at_position(y, Y, q, hs, cushion_edge(y, yn, q), A, b, K, ytmp, yc)
            events += 1
            ylast = Y
        elif breaks_away(y, yn, q) and _kept(box, locate_breakaway(y, Y, q, hs, A, b, K, ytmp, yc)) > 0.0:
            # held by stiction, the piston breaks away inside the step: the step ends there
            _land(y, yc)
            t += box[0]
            events += 1
            ylast = Y
        elif q[_FRIC] > 0.0 and y[V] * yn[V] < 0.0:
            t += _at_rest(y, Y, q, hs, A, b, K, ytmp, yc)
            events += 1
            ylast = Y
        elif reverses(y, yn, pr1, pr2):
            # a flow reversing through a port: the step ends at the reversal
            s = reversal_cut(y, yn, Y, q, hs, A, b, K, ytmp, yc, pr1, pr2)
            _land(y, yc)
            t += s
            ylast = Y
        else:
            _land(y, yn)
            t += hs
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


# -- the compensating controller (firmware_sim.compensation, operation for operation) -----------
#: comp vector of cycle_sampled: on, latency [s], tau_on [s], tau_off [s], valve type
NCOMP = 5
_NO_CROSSING = np.inf
#: the rescue of firmware_sim.program (on with compensation)
RESCUE_VELOCITY = 5e-3
STALL_VELOCITY = 1e-3
STALL_TIME = 0.05


@njit(cache=True, error_model="numpy")
def predict_crossing(x, v, a, target, dsign, horizon):
    """``firmware_sim.compensation.predict_crossing``, the same expression."""
    gap = dsign * (target - x)
    if gap <= 0.0:
        return 0.0
    w = dsign * v
    al = dsign * a
    disc = w * w + 2.0 * al * gap
    if disc < 0.0:
        return _NO_CROSSING
    den = w + math.sqrt(disc)
    if den <= 0.0:
        return _NO_CROSSING
    tau = 2.0 * gap / den
    if tau > horizon:
        return _NO_CROSSING
    return tau


@njit(cache=True, error_model="numpy")
def _lead(comp, cur, target):
    vt = comp[4]
    if vt >= 2.0:
        en = abs(target - 0.5) > abs(cur - 0.5)
    else:
        en = target > cur
    return comp[1] + (comp[2] if en else comp[3])


@njit(cache=True, error_model="numpy")
def _compensated(comp, d, SURF, YMAP, BRAKE, TERM, xs, vq, a, period, yout):
    """The region the compensating program decides for the coming scan, and its edge [s]
    (``firmware_sim.program.ControlProgram._compensated``)."""
    acc_r = 0 if d == 0 else 3
    if d == 0:
        x1 = SURF[d, 0]
        ds = 1.0
    else:
        x1 = SURF[d, 2]
        ds = -1.0
    x2 = SURF[d, 1]
    y_acc = YMAP[d, acc_r]
    y_brk = YMAP[d, BRAKE[d]]
    lead_b = _lead(comp, y_acc, y_brk)
    lead_p = _lead(comp, y_brk, y_acc)
    t1 = predict_crossing(xs, vq, a, x1, ds, lead_b + period)
    t2 = predict_crossing(xs, vq, a, x2, ds, lead_p + period)
    e1 = t1 - lead_b
    e2 = t2 - lead_p
    if 0.0 < e1 < period and e2 < period and yout == y_acc:
        return BRAKE[d], e1
    if e2 < period:
        return TERM[d], max(0.0, e2)
    if e1 < period:
        return BRAKE[d], max(0.0, e1)
    return acc_r, 0.0


#: the kinematics frame's resolution and range, from the DBC (frozen into the compiled kernels:
#: numba's cache does not see a changed DBC; clear plant/__pycache__ after changing it)
_POS_LO, _POS_HI = _face.signal_range("PlantKinematics", "Position")
_POS_Q = _face.scale("PlantKinematics", "Position")
_VEL_LO, _VEL_HI = _face.signal_range("PlantKinematics", "Velocity")
_VEL_Q = _face.scale("PlantKinematics", "Velocity")
_EDGE_MAX = float(_face.signal_range("ValveCommand", "EdgeOffset")[1])


@njit(cache=True, error_model="numpy")
def _wire_position(x):
    """x as the controller reads it from PlantKinematics (mm on the wire), decoded as raw * scale."""
    mm = min(max(x * 1e3, _POS_LO), _POS_HI)
    return (np.rint(mm / _POS_Q) * _POS_Q) * 1e-3


@njit(cache=True, error_model="numpy")
def _wire_velocity(v):
    return np.rint(min(max(v, _VEL_LO), _VEL_HI) / _VEL_Q) * _VEL_Q


@njit(cache=True, error_model="numpy")
def _wire_edge(e, period):
    """The edge as the ValveCommand frame carries it: whole microseconds within the period."""
    if e <= 0.0:
        return 0.0
    us = np.rint(e * 1e6)
    top = np.rint(period * 1e6) - 1.0
    if us > top:
        us = top
    if us > _EDGE_MAX:
        us = _EDGE_MAX
    if us < 0.0:
        us = 0.0
    return us * 1e-6


#: The plant's end switches close within this distance of a stop [m] (plant.node reports them
#: from the same rule; the sampled controller below reads them as the controller node does).
END_SWITCH_BAND = 1e-5


@njit(cache=True, error_model="numpy")
def cycle_sampled(y, q, SURF, YMAP, TERM, BRAKE, first, nstrokes, dwell_scans, hold, period, delay,
                  quantum, valve0, h, t_max, A, b, rec, MET, Y0S, YENDS, comp):
    """Strokes under a sampled controller that runs the control program scan by scan, as the
    controller node does (``firmware_sim.program.ControlProgram``), on one continuous scan grid.

    Direction d (0 extend, 1 retract; the first is ``first``, then alternating) has ascending
    switching positions ``SURF[d]``, the valve signal ``YMAP[d, r]`` of region r, its terminal
    region ``TERM[d]`` and braking region ``BRAKE[d]``.  At every scan instant t_k = k·period the
    controller samples x (rounded to ``quantum`` when > 0) and the end switches (within
    :data:`END_SWITCH_BAND` of a stop).  While a stroke is under way the valve follows the
    region of the sampled position; once the stroke's end switch is seen the stroke has arrived
    and the positioning signal is held (docs/model.md).  From that scan the next stroke begins
    ``max(1, dwell_scans) - 1`` scans later (the program's dwell); the last stroke is followed
    for ``hold`` seconds after its arrival (0: it ends at the arrival).  A decision reaches the
    valve ``delay`` seconds after its scan; between decisions the plant integrates with
    :func:`advance`, exactly as the plant node does.

    With ``comp[0]`` on, the controller compensates as ``firmware_sim.program`` does with a
    ``Compensation(latency=comp[1], tau_on=comp[2], tau_off=comp[3], valve_type=comp[4])``: it
    reads x and v at the wire's resolution, predicts each coordinate's crossing and sends a
    timestamped edge (whole microseconds) that the plant applies ``delay`` + edge after the
    scan; a turn-back or a stall in braking is rescued (driven on to the cap).

    Per stroke ``MET[s]`` gets the metrics row (times relative to the stroke's first scan;
    arrival = the impact on the stroke's own stop), ``Y0S[s]``/``YENDS[s]`` the states at the
    start and end of its window.  Returns the number of strokes begun.
    """
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    tv = VALVE.timed(q)
    vs = VALVE.new_valve(valve0)
    nd = int(math.floor(delay / period + 1e-12))
    rem = delay - nd * period
    if rem < 1e-15:
        rem = 0.0
    ring = np.empty(nd + 1)
    ring_r = np.empty(nd + 1, dtype=np.int64)
    ring_s = np.empty(nd + 1, dtype=np.int64)
    ring_e = np.zeros(nd + 1)
    compensating = comp[0] > 0.0
    v_prev = np.nan
    accel = 0.0
    yout = valve0             # the controller's last output (its hold_valve)
    rescued = False
    moving = False
    still = 0
    spill = False             # an edge of the scan before that falls into this period
    spill_rel = 0.0
    spill_Y = 0.0
    spill_brk = False
    bp_rel = np.zeros(3)
    bp_Y = np.zeros(3)
    bp_brk = np.zeros(3, dtype=np.bool_)
    Ycur = valve0
    nrec = record(rec, 0, 0.0, y, Ycur)
    s = 0
    d = first
    dsign = 1.0 if d == 0 else -1.0
    trk = new_track(dsign, y)
    for j in range(NSTATE):
        Y0S[0, j] = y[j]
    t_start = 0.0
    k_start = 0
    t_brake = -1.0
    x_brake = np.nan
    arrived = False           # the controller has seen the end switch of this stroke
    reached = False           # the plant reported the impact on this stroke's own stop
    hit = False               # ... and it was an impact (not only the end switch seen)
    touched = False           # the stroke's own cap was hit since the last scan
    vfinal = np.nan
    t_arr = 0.0
    reb = 0.0
    vmax = 0.0
    dwell_left = 0
    k = 0
    while True:
        t = k * period
        # -- the controller's scan at t: input image, program, output --------------------------
        xs = y[X]
        vq = y[V]
        if compensating:
            xs = _wire_position(xs)
            vq = _wire_velocity(vq)
            if v_prev == v_prev:
                accel = (vq - v_prev) / period
            v_prev = vq
        elif quantum > 0.0:
            xs = np.round(xs / quantum) * quantum
        # the end switch as the plant reports it: closed within the band, or touched since the
        # last scan (the plant holds a touch for the next frame: a piston that hits the cap and
        # leaves it again within one scan is not missed)
        at_end = (y[X] >= x_hi - END_SWITCH_BAND if d == 0 else y[X] <= x_lo + END_SWITCH_BAND) or touched
        touched = False
        if at_end and not arrived:
            arrived = True
            if not reached:   # the switch closed before the piston touched the cap
                reached = True
                hit = False
                trk[TK_IMPV] = y[V]
                trk[TK_IMPT] = t
                vfinal, t_arr, reb, vmax = _sampled_arrival(trk, y, dsign, x_hi if d == 0 else x_lo)
            if s + 1 < nstrokes:
                dwell_left = dwell_scans if dwell_scans > 1 else 1
        if dwell_left > 0:
            dwell_left -= 1
            if dwell_left == 0:   # the dwell is over: this scan begins the next stroke
                _sampled_close(MET[s], YENDS[s], y, trk, reached, vfinal, t_arr, t_start, t_brake,
                               x_brake, k - k_start, Ycur, reb, vmax, t)
                s += 1
                d = 1 - d
                dsign = 1.0 if d == 0 else -1.0
                trk = new_track(dsign, y)
                if trk[TK_TMOTION] == 0.0:
                    trk[TK_TMOTION] = t
                for j in range(NSTATE):
                    Y0S[s, j] = y[j]
                t_start = t
                k_start = k
                t_brake = -1.0
                x_brake = np.nan
                arrived = False
                reached = False
                hit = False
                vfinal = np.nan
                rescued = False
                moving = False
                still = 0
        last = s + 1 >= nstrokes
        if last and reached and t >= t_arr + hold - 1e-12:
            break                 # the last stroke is followed for ``hold`` after its arrival
        if t - t_start >= t_max - 1e-12:
            break
        edge = 0.0
        if compensating and not arrived and not rescued:
            w = dsign * vq
            if w > 10.0 * RESCUE_VELOCITY:
                moving = True
            if moving:
                if w < -RESCUE_VELOCITY:
                    rescued = True
                elif abs(w) < STALL_VELOCITY and yout == YMAP[d, BRAKE[d]]:
                    still += 1
                    if still * period >= STALL_TIME:
                        rescued = True
                else:
                    still = 0
        if arrived or rescued:
            r = TERM[d]
        elif compensating:
            r, edge = _compensated(comp, d, SURF, YMAP, BRAKE, TERM, xs, vq, accel, period, yout)
        else:
            r = region_of(xs, SURF[d])
        if YMAP[d, r] == yout:
            edge = 0.0
        yout = YMAP[d, r]
        slot = k % (nd + 1)
        ring[slot] = YMAP[d, r]
        ring_r[slot] = r
        ring_s[slot] = s
        ring_e[slot] = _wire_edge(edge, period)
        # -- the plant over [t, t + period] ----------------------------------------------------
        # the valve changes at the breakpoints: an edge of the scan before that spilled into
        # this period, and the decision of scan k - nd at delay + its edge
        nb = 0
        if spill:
            bp_rel[nb] = spill_rel
            bp_Y[nb] = spill_Y
            bp_brk[nb] = spill_brk
            nb += 1
            spill = False
        if k - nd >= 0:
            s2 = (k - nd) % (nd + 1)
            rel = rem + ring_e[s2]
            brk = ring_s[s2] == s and ring_r[s2] == BRAKE[d]
            if rel < period:
                bp_rel[nb] = rel
                bp_Y[nb] = ring[s2]
                bp_brk[nb] = brk
                nb += 1
            else:
                spill = True
                spill_rel = rel - period
                spill_Y = ring[s2]
                spill_brk = brk
        done = False
        pos = 0.0
        for i in range(nb + 1):
            end = bp_rel[i] if i < nb else period
            if end - pos > 0.0:
                n0 = trk[TK_NIMPACT]
                nrec = _valve_advance(y, Ycur, vs, tv, q, end - pos, h, A, b, trk, rec, nrec, t + pos)
                if trk[TK_NIMPACT] > n0 and trk[TK_IMPSTOP] == dsign:
                    touched = True
                if not hit and trk[TK_NIMPACT] > n0 and trk[TK_IMPSTOP] == dsign:
                    if reached:     # the switch was seen first: the arrival is this impact
                        vfinal, t_arr = abs(trk[TK_IMPV]), trk[TK_IMPT]
                    else:
                        vfinal, t_arr, reb, vmax = _sampled_arrival(trk, y, dsign, x_hi if d == 0 else x_lo)
                    reached = hit = True
                    done = last and hold <= 0.0
                    if done:
                        break
            if i < nb:
                Ycur = bp_Y[i]
                if bp_brk[i] and t_brake < 0.0:
                    t_brake = t + bp_rel[i] - t_start
                    x_brake = y[X]
            pos = end
        k += 1
        if done:
            break             # the last stroke ends at its arrival
    _sampled_close(MET[s], YENDS[s], y, trk, reached, vfinal, t_arr, t_start, t_brake, x_brake,
                   k - k_start, Ycur, reb, vmax, k * period if not (reached and hold <= 0.0) else t_arr)
    MET[s, M_NREC] = nrec
    return s + 1


@njit(cache=True, error_model="numpy")
def _valve_advance(y, Y, vs, timed_valve, q, duration, h, A, b, trk, rec, nrec, t0):
    """The plant over ``duration`` with the valve commanded to Y at t0: at once (the paper's
    valve) or through its dead times and spool travel."""
    if not timed_valve:
        return advance(y, Y, q, duration, h, A, b, trk, rec, nrec, t0)
    VALVE.command(vs, t0, Y, q)
    return advance_timed(y, vs, q, duration, h, A, b, trk, rec, nrec, t0)


@njit(cache=True, error_model="numpy")
def _sampled_arrival(trk, y, dsign, cap):
    """At the impact on the stroke's own stop: (velocity, time, rebound and top speed of the
    stroke up to here); from here ``trk`` measures the travel back from the cap."""
    out = (abs(trk[TK_IMPV]), trk[TK_IMPT], trk[TK_REBOUND], trk[TK_VMAX])
    trk[TK_UMAX] = dsign * cap
    trk[TK_REBOUND] = max(0.0, trk[TK_UMAX] - dsign * y[X])
    return out


@njit(cache=True, error_model="numpy")
def _sampled_close(met, yend, y, trk, reached, vfinal, t_arr, t_start, t_brake, x_brake, scans, valve,
                   reb, vmax, t_window):
    """The metrics row of a stroke of :func:`cycle_sampled` at the end of its window."""
    for j in range(NSTATE):
        yend[j] = y[j]
    if not reached:
        reb = trk[TK_REBOUND]
        vmax = trk[TK_VMAX]
    met[M_REACHED] = 1.0 if reached else 0.0
    met[M_VFINAL] = vfinal
    met[M_REBOUND] = reb
    met[M_TEND] = (t_arr if reached else t_window) - t_start
    met[M_TMOTION] = trk[TK_TMOTION] - t_start if trk[TK_TMOTION] >= 0.0 else -1.0
    met[M_TBRAKE] = t_brake
    met[M_XBRAKE] = x_brake
    met[M_STEPS] = scans
    met[M_EVENTS] = trk[TK_NIMPACT]
    met[M_VMAX] = vmax
    met[M_VALVE] = valve
    met[M_NIMPACT] = trk[TK_NIMPACT]
    met[M_IMPMAX] = max(trk[TK_IMPMAX], vfinal) if reached else trk[TK_IMPMAX]
    met[M_BACK] = trk[TK_REBOUND] if reached else 0.0
    met[M_TWINDOW] = t_window - t_start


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
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    trk = new_track(dsign, y)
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
    pr1 = q[_PA] if Yacc > 0.5 else q[_PM]
    pr2 = q[_PM] if Yacc > 0.5 else q[_PA]
    zone = 0
    while j < m and t < t_max and monotonic:
        # the same graded step as stroke_event's, written out: as a function call (even
        # inlined by numba) it cost 9 % of the simulator's throughput
        if zone > 0:
            hs = h / REFINE_SUB
            erk_step(y, Yacc, q, hs, A, b, K, ytmp, yn)
            zone -= 1
        else:
            erk_step(y, Yacc, q, h, A, b, K, ytmp, yn)
            hs = h
            if near_reversal(y, yn, pr1, pr2):
                hs = h / REFINE_SUB
                erk_step(y, Yacc, q, hs, A, b, K, ytmp, yn)
                zone = REFINE_SUB - 1
        steps += 1
        # crossing braking start pos[j]: x >= pos (extend) or x < pos (retract), as region_of
        while j < m and (yn[X] >= pos[j] if dsign > 0 else yn[X] < pos[j]):
            s = locate_crossing(y, Yacc, q, hs, X, V, pos[j], A, b, K, ytmp, yc)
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
            s = reversal_cut(y, yn, Yacc, q, hs, A, b, K, ytmp, yc, pr1, pr2)
            src = yc
        for i in range(NSTATE):
            y[i] = src[i]
        t += s
        track(y, t, trk)
    while j < m:
        OK[j] = False
        j += 1


@njit(cache=True, parallel=True, error_model="numpy")
def batch_event(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, hold, latch, A, b, MET, T0, TRK0,
                RS0):
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        w, wy, wt, wtrk, wrs = no_watch()
        stroke_event(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, hold, latch,
                     A, b, rec, MET[i], T0[i], TRK0[i], RS0[i], w, wy, wt, wtrk, wrs)


@njit(cache=True, parallel=True, error_model="numpy")
def batch_branches(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, hold, latch, A, b, MET, T0,
                   TRK0, RS0, NW, WATCH, WY, WT, WTRK, WRS):
    """Parent strokes (braking to the end) that hand out the states of their branches."""
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        m = NW[i]
        stroke_event(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, hold, latch,
                     A, b, rec, MET[i], T0[i], TRK0[i], RS0[i], WATCH[i, :m], WY[i, :m], WT[i, :m],
                     WTRK[i, :m], WRS[i, :m])


@njit(cache=True, parallel=True, error_model="numpy")
def batch_sampled(Y0, Q, SURF, YMAP, TERM, BRAKE, first, hold, period, delay, quantum, valve0, h, t_max,
                  A, b, MET, YEND, comp):
    """Single strokes of :func:`cycle_sampled`, one per row."""
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        y0s = np.empty((1, NSTATE))
        cycle_sampled(Y0[i], Q[i], SURF[i], YMAP, TERM, BRAKE, first, 1, 0, hold, period, delay, quantum,
                      valve0[i], h, t_max, A, b, rec, MET[i:i + 1], y0s, YEND[i:i + 1], comp)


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
    """One stroke of :func:`stroke_event` (the valve commanded at every located crossing) for a
    valve with dead times and a moving spool: the valve follows the commands as
    :func:`plant.valve.update` says; steps end where the spool starts or stops moving, and a
    step while it moves takes its middle position.  Flow reversals are not located here (a
    spool between positions connects a chamber to both reservoirs at once).  ``valve0`` is the
    valve's position before the stroke."""
    K = np.empty(b.shape[0] * NSTATE)
    ytmp = np.empty(NSTATE)
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    box = np.empty(1)
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    vs = VALVE.new_valve(valve0)
    t = 0.0
    trk = new_track(dsign, y)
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
        erk_step(y, u, q, hs, A, b, K, ytmp, yn)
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
            s, region = _cross_surface(y, u, q, hs, surf, region, rn, A, b, K, ytmp, yc)
            zero_run = zero_run + 1 if s == 0.0 else 0
            t += s
            events += 1
            VALVE.command(vs, t, ymap[region], q)
            tb = -1.0
            if region == brake_region and t_brake < 0.0 and surf[region] > surf[region - 1]:
                t_brake = t
                x_brake = y[X]
            if region == term_region:
                reached = True
                vfinal = abs(y[V])
                note_impact(trk, y[V], t, dsign)
        elif yn[X] < x_lo and yn[V] < 0.0 or yn[X] > x_hi and yn[V] > 0.0:
            t += _hit_stop(y, yn, u, q, hs, t, x_lo, x_hi, trk, A, b, K, ytmp, yc)
            events += 1
        elif not math.isnan(cushion_edge(y, yn, q)):
            t += _at_position(y, u, q, hs, cushion_edge(y, yn, q), A, b, K, ytmp, yc)
            events += 1
        elif breaks_away(y, yn, q) and _kept(box, locate_breakaway(y, u, q, hs, A, b, K, ytmp, yc)) > 0.0:
            _land(y, yc)
            t += box[0]
            events += 1
        elif q[_FRIC] > 0.0 and y[V] * yn[V] < 0.0:
            t += _at_rest(y, u, q, hs, A, b, K, ytmp, yc)
            events += 1
        else:
            for j in range(NSTATE):
                y[j] = yn[j]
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
            post = new_track(dsign, y)
            post[TK_NIMPACT] = nimpact
            post[TK_IMPMAX] = impmax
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
def batch_timed(Y0, Q, SURF, ymap, term_region, brake_region, dsign, h, t_max, hold, latch, valve0, A, b, MET):
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        stroke_timed(Y0[i], Q[i], SURF[i], ymap, term_region, brake_region, dsign, h, t_max, hold, latch,
                     valve0[i], A, b, rec, MET[i])
