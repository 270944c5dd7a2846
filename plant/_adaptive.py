"""The adaptive stroke kernel: an embedded Runge–Kutta pair with error-controlled steps.

Private: :mod:`plant.simulate` is the public face (``simulate_strokes(..., solver=Solver("dopri5"))``).

The fixed-step RK4 of :mod:`plant._fixed` takes ~10 000 steps a stroke at h = 0.1 ms whatever
the stroke does; most of a stroke is a smooth acceleration that a 5th-order method crosses in a
few dozen steps.  Here the step size follows the local error estimate of the Dormand–Prince
5(4) pair, and every event is located inside the step with the fixed-step kernels' locators
(:mod:`plant.integrate`) and contact events (:func:`plant._events.make_events`), made for this
kernel's step: the switching crossings (the valve is commanded there), the impacts on either
stop, the cushions' edges, the breakaway of a piston held by stiction, the stop of a moving
piston (friction; here also predicted before a step, :func:`friction_stop`) and the reversal of
a port's flow.  The order differs in one place: a breakaway is looked for before a stop
(:func:`physical_event`), and three events in a row at zero time take the step as it is.  Arrival ends the stroke and the hold after it is integrated the
same way, so the impacts after the arrival are counted too (docs/model.md).  A chamber at its
reservoir's pressure is held at its balance there rather than stepped through the stiff balance
of the flow function's infinite slope at sigma = 1: in the stroke (:func:`stroke_held`) and in
the hold after it (:func:`hold_chambers`).

The valve (:mod:`plant.valve`, dead times and a moving spool) is one code path for every
valve: a step never spans a break of the valve's schedule, and while the spool moves each
*stage* takes the spool's position at its own instant (the ramp is linear in time), which the
fixed-step kernels approximate by the piece's middle position.  The paper's valve is the one
with no dead time and no travel.

Error control: a step is accepted where, in every physical state component i (see
:func:`error_norm` for the ones left out and why), ``|err_i| <= rtol * (max(|y_i|, |y_new_i|)
+ SCALE_i)``; the next step is
``0.9 * err^(-1/5)`` times the last, between 0.2x and 5x, at most :data:`H_MAX`, and no larger
than the last after a rejected trial (the step size does not see-saw across a kink).  The pair
is first same as last: a step's end is its last stage's state, whose derivative is the next
step's first stage where nothing moved the state in between (:func:`controlled_step`), and a
trial again after a rejected one keeps its first stage.  (A PI step control, Hairer's beta 0.04
and 0.08, took 8 % and 39 % more steps on the near-cliff strokes of
``benchmarks/bench_simulate.py``: not taken.)

Speed: the functions a step calls once are inlined into the stroke's loop (``inline="always"``):
numba increments and decrements the reference count of every array argument of a call it
compiles on its own, and those atomic counts were 16 % of a near-cliff stroke's time (perf,
2026-12-25).  The stage function stays a call: inlined into every event locator as well it
doubled the kernel's compile time for another ~10 %.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from . import valve as VALVE
from ._events import (EQUILIBRIUM, _settled, _stiction_margin, breaks_away, cushion_edge, into_stop, make_events,
                      stops_moving)
from ._track import entered, hold_track, record, stroke_track, region_of, surface_between, track, write_metrics
from .integrate import Tableau, make_crossing_locator, make_level_locator, stage_state, step_end
from .layout import (_A1, _A2, _ALPHA, _TW, _VTYPE, _FRIC, _K, _KR, _L, _P, _PA, _PM, _R, _TA, _TM, _X01, _X02, AL_BUDGET,
                     AL_EVENTS, AL_H, AL_NREC, AL_REACHED, AL_REGION, AL_STALL, AL_STEPS, AL_T, AL_TBRAKE,
                     AL_VFINAL, AL_XBRAKE, AL_YLAST, AL_ZERO, MAI, MSI, MSO, MVE, NALOOP, NPHYS, NSTATE, NTRACK,
                     OP_HOLD, OP_IMPACTS_ONLY, OP_LATCH, OP_TURN_BACK, P1, P2, RECW, T1, T2, TK_DSIGN, TK_IMPMAX,
                     TK_NIMPACT, TK_REBOUND, X, V)
from .model import _wall_heat, derivs, line_to_atm, reservoirs, resting

__all__ = ["DOPRI5", "METHODS", "H_MAX", "H_FIRST", "batch_adaptive"]

_t = lambda rows: np.array(rows, dtype=np.float64)  # noqa: E731

#: Dormand & Prince (1980) 5(4): A, the 5th-order weights b (the solution taken), and
#: E = b - b_hat (the 4th-order weights' difference: the error estimate).  7 stages.
DOPRI5 = Tableau("dopri5", _t([[0, 0, 0, 0, 0, 0, 0],
                               [1 / 5, 0, 0, 0, 0, 0, 0],
                               [3 / 40, 9 / 40, 0, 0, 0, 0, 0],
                               [44 / 45, -56 / 15, 32 / 9, 0, 0, 0, 0],
                               [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0, 0, 0],
                               [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656, 0, 0],
                               [35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0]]),
                 _t([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0]),
                 _t([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1, 1]), 5)
DOPRI5_E = _t([71 / 57600, 0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40])

#: adaptive methods by name: (tableau, error weights)
METHODS = {"dopri5": (DOPRI5, DOPRI5_E)}

#: the largest step [s]: no stroke event is shorter-lived than this needs to resolve (the
#: valve's schedule, the surfaces and the stops are located, not stepped over).  50 ms (it was
#: 10 ms): near the cliff a stroke at rtol 1e-6 took 209 steps, most of them this bound's across
#: the smooth acceleration, and takes 139 with the same errors against DOP853 at rtol 1e-11
#: (docs/performance.md, "Near the cliff")
H_MAX = 5e-2
#: a stroke (or its hold) gives up after this many steps and stops where it is (not reached):
#: a bound on the work of a pathological plant, never met by a sane one (~10^2..10^4 steps)
MAX_STEPS = 1_000_000
#: In the hold after the arrival the pressure of a chamber within this fraction of its
#: reservoir's at both ends of a step is left out of the error test (its temperature stays in;
#: see :func:`error_norm`).  A piston resting on its stop there leaves a cold exhaust chamber a
#: few pascals above the atmosphere, its outflow balancing the wall heat across the flow
#: function's infinite slope at sigma = 1: a stiff balance that held an explicit step at ~0.1 ms
#: for the whole hold (10x the work of the stroke itself; now ~4x less).  0.1 % is 100 Pa at the
#: atmosphere and 600 Pa at a 0.6 MPa supply, a few newtons on a piston that kilonewtons hold on
#: its stop: the impacts, the rebound and where the hold leaves the piston are the same, and the
#: next stroke from the state it leaves arrives within 1e-5 of its velocity
#: (tests/test_adaptive.py).  The stroke keeps EQUILIBRIUM (its results are unchanged).
HOLD_EQUILIBRIUM = 1e-3
#: ``impacts_only``: the hold ends once the piston rests on the stop it arrived at, the valve at
#: rest in an end position with nothing queued, each chamber within this fraction of its
#: reservoir's pressure, and the force pressing the piston on its stop still positive were each
#: pressure this fraction further from its reservoir the wrong way (:func:`pinned`).  A chamber
#: that close to its reservoir is held there by the line's conductance (which grows without
#: bound as the pressure ratio goes to 1; the deviations seen in a hold are below 0.1 %), so
#: nothing moves for the rest of the hold: every impact, the rebound and the travel back are
#: what the full hold gives (tests/test_adaptive.py), its end state and air are not computed.
PINNED_BAND = 0.02
#: the first trial step of a stroke [s] (the controller finds its own within a few steps)
H_FIRST = 1e-5
#: per-component scale added to |y| in the error test (Pa, K, Pa, K, m, m/s, kg x4): where a
#: component passes zero (v, x near a stop) its absolute tolerance is rtol times this
SCALE = np.array([1e3, 1.0, 1e3, 1.0, 1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-6])


@njit(cache=True, error_model="numpy")
def ramp_step(y, u, q, h, W, out):
    """One explicit RK step of size h from y with the valve position ``u[0] + u[1] * tau`` at
    each stage's instant tau (u[1] = 0: a valve at rest).  Same contract as the fixed kernels'
    ``erk_step`` (K holds every stage's derivative afterwards), so the locators of
    :mod:`plant.integrate` run on it."""
    ramp_step_held(y, u, q, h, W, out, 0)


locate_crossing = make_crossing_locator(ramp_step)
#: a flow reversal to the roundoff of the pressure (the bracket's last dozen halvings at the
#: roundoff of the step were ~14 of a near-cliff stroke's ~227 steps)
locate_level = make_level_locator(ramp_step, True)
#: the contact events (plant._events) for this kernel's step
hit_stop, at_edge, locate_breakaway, at_rest = make_events(ramp_step, locate_crossing, locate_level)


# -- the hold: a chamber held at its reservoir's pressure ----------------------------------------
#: In the hold a piston resting on its stop, pressed there, with the valve at rest in an end
#: position, leaves each chamber a fixed volume on one line.  Once a chamber's pressure is within
#: plant._events.EQUILIBRIUM of its reservoir's it is *held* there: its pressure is the
#: reservoir's and the line passes exactly the flow that keeps it so (the line's conductance
#: grows without bound as the pressure ratio goes to 1: the limit of the model), its
#: temperature follows the wall's heat alone.  The explicit step otherwise flips the pressure
#: about the reservoir's in a stiff balance that held the step at ~0.1 ms for the whole hold
#: while the other chamber still filled.  A chamber is held step by step, while the piston is
#: pressed on its stop at the step's start; the held pressure moves by at most 1e-5 of the
#: reservoir's when it is taken (tests/test_adaptive.py: impacts, the state the hold leaves and
#: the next stroke against holds without it).


@njit(cache=True, error_model="numpy")
def _held_chamber(y, u0, q, out, off, i):
    """Overwrite chamber i's (1 or 2) rows of the derivative at ``out[off:]`` with the held
    chamber's (module comment): no pressure change, the line's flow -(k-1) H / (k R T*) that
    the wall's heat H calls for, the temperature it gives, and that flow in the air bill."""
    k = q[_K]
    h1, h2 = _wall_heat(y[T1], y[T2], y[X], q)
    H = (h1 if i == 1 else h2) if q[_ALPHA] > 0.0 else 0.0
    T = y[T1] if i == 1 else y[T2]
    p = y[P1] if i == 1 else y[P2]
    vol = q[_A1] * (q[_X01] + y[X]) if i == 1 else q[_A2] * (q[_L] + q[_X02] - y[X])
    dv = q[_A1] * y[V] if i == 1 else -q[_A2] * y[V]
    to_atm = line_to_atm(u0, q, i)
    if dv == 0.0:
        # at rest (the hold on a stop): the wall's heat alone
        ts = T if H > 0.0 else (q[_TA] if to_atm else q[_TM])      # outflow at T, inflow at the reservoir's
        g = -(k - 1.0) * H / (q[_KR] * ts) if q[_ALPHA] > 0.0 else 0.0
        out[off + (T1 if i == 1 else T2)] = -q[_R] * T * T * g / (p * vol)
    else:
        # a moving piston (the stroke): the flow that keeps the pressure as the volume changes
        num = k * p * dv - (k - 1.0) * H
        ts = T if num < 0.0 else (q[_TA] if to_atm else q[_TM])
        g = num / (q[_KR] * ts)
        out[off + (T1 if i == 1 else T2)] = T * (dv / vol - q[_R] * T * g / (p * vol))
    out[off + (P1 if i == 1 else P2)] = 0.0
    # the air bill: this chamber's line alone feeds its accumulators in an end position
    if to_atm:
        out[off + MVE] = -g if g < 0.0 else 0.0
        out[off + MAI] = g if g > 0.0 else 0.0
    else:
        out[off + MSI] = g if g > 0.0 else 0.0
        out[off + MSO] = -g if g < 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def set_held(y, u0, q, i, p):
    """Set chamber i's (1 or 2) pressure to p, the valve at rest in end position u0, and book the
    air that takes in the accounts of the chamber's line (supplied or returned; drawn in or
    vented): a held chamber's pressure is set where its line would have brought it, so the air's
    mass balance closes across the setting too."""
    ip = P1 if i == 1 else P2
    T = y[T1] if i == 1 else y[T2]
    vol = q[_A1] * (q[_X01] + y[X]) if i == 1 else q[_A2] * (q[_L] + q[_X02] - y[X])
    dm = (p - y[ip]) * vol / (q[_R] * T)
    y[ip] = p
    if line_to_atm(u0, q, i):            # this chamber's line is open to the atmosphere
        if dm > 0.0:
            y[MAI] += dm
        else:
            y[MVE] -= dm
    elif dm > 0.0:
        y[MSI] += dm
    else:
        y[MSO] -= dm


@njit(cache=True, error_model="numpy")
def ramp_step_held(y, u, q, h, W, out, held, first=0):
    """:func:`ramp_step` with the chambers in ``held`` (bit 1: chamber 1, bit 2: chamber 2; 0:
    none) held at their reservoirs (:func:`hold_chambers`: only with the valve at rest).
    ``first`` 1: K's first stage already holds the derivative at y (a trial again from the same
    y, u and held after a rejected one: the stage does not depend on h)."""
    A, b, K, ytmp = W
    n = y.shape[0]
    S = b.shape[0]
    for s in range(first, S):
        c = stage_state(y, A, K, s, h, ytmp)
        derivs(ytmp, u[0] + u[1] * c * h, q, K, s * n)
        if held & 1:
            _held_chamber(ytmp, u[0], q, K, s * n, 1)
        if held & 2:
            _held_chamber(ytmp, u[0], q, K, s * n, 2)
    if _fsal(A, b):
        # first same as last (Dormand-Prince): the last stage's state is the step's end, and its
        # derivative the next step's first stage (controlled_step)
        for i in range(n):
            out[i] = ytmp[i]
    else:
        step_end(y, b, K, h, ytmp, out)


@njit(cache=True, error_model="numpy", inline="always")
def _fsal(A, b):
    """The tableau's last stage is its solution (its row of A is b, its own weight 0)."""
    S = b.shape[0]
    if b[S - 1] != 0.0:
        return False
    for j in range(S - 1):
        if A[S - 1, j] != b[j]:
            return False
    return True


@njit(cache=True, error_model="numpy")
def rest_on_stop(y, vs, t, q, dsign):
    """The valve's position (0 or 1; the independent ports: their state's code) when the piston
    rests on the stop of direction ``dsign`` and the valve rests (:func:`plant.model.resting`)
    with nothing queued (what :func:`hold_chambers` and :func:`pinned` ask first); -1
    otherwise."""
    if y[V] != 0.0:
        return -1.0
    if (dsign > 0.0 and y[X] < q[_L] - q[_X01]) or (dsign < 0.0 and y[X] > q[_X01]):
        return -1.0
    if VALVE.moving(vs, t) or vs[VALVE.VS_N] > 0.0:
        return -1.0
    u0 = VALVE.position_at(vs, t)
    if not resting(u0, 0.0, q):
        return -1.0
    return u0


@njit(cache=True, error_model="numpy")
def hold_chambers(y, vs, t, q, dsign):
    """Which chambers to hold for the next step (bits 1, 2; module comment): the piston at rest
    on the stop of direction ``dsign``, pressed there, the valve at rest in an end position with
    nothing queued, the chamber within EQUILIBRIUM of its reservoir (its pressure is set to the
    reservoir's).  0: none."""
    u0 = rest_on_stop(y, vs, t, q, dsign)
    if u0 < 0.0:
        return 0
    f = y[P1] * q[_A1] - y[P2] * q[_A2] - q[_P]
    if dsign * f <= 0.0:
        return 0
    pr1, pr2 = reservoirs(u0, q)
    held = 0
    if abs(y[P1] - pr1) <= EQUILIBRIUM * pr1:
        set_held(y, u0, q, 1, pr1)
        held |= 1
    if abs(y[P2] - pr2) <= EQUILIBRIUM * pr2:
        set_held(y, u0, q, 2, pr2)
        held |= 2
    return held


@njit(cache=True, error_model="numpy", inline="always")
def stroke_held(y, vs, t, q, W):
    """Which chambers to hold at their reservoirs for the stroke's next step from y at t (bits
    1, 2; 0: none; the held chamber's pressure is set to its balance, :func:`_balance`): the valve at rest in
    an end position of a directional valve, the chamber within EQUILIBRIUM of its reservoir, and
    the chamber's own line pushing its pressure back into that band at the band's edge on the
    side the motion and the wall's heat pull it to (so the pressure the model gives stays
    within the band: the line's conductance grows without bound as the pressure ratio goes to
    1, the pressure follows the piston quasi-statically).  That is where a filling chamber sits
    at the supply while the piston leaves its stop and creeps off: the explicit step stepped it
    at ~0.1 ms there, flipping the pressure about the reservoir's (module comment above the
    hold).  The stroke asks only before its braking starts (a review found strokes that turn
    back after the braking start arriving up to 6.8 us early at rtol 1e-7 when held there too);
    the air the setting takes is booked (:func:`set_held`).  W's stage arrays are scratch here."""
    if q[_VTYPE] == 4.0 or q[_ALPHA] > 0.0:
        return 0
    VALVE.update(vs, t, q)
    if VALVE.moving(vs, t):
        return 0
    u0 = VALVE.position_at(vs, t)
    if not (u0 == 0.0 or u0 == 1.0):
        return 0
    K = W[2]
    yt = W[3]
    pr1, pr2 = reservoirs(u0, q)
    held = 0
    ph1 = pr1
    ph2 = pr2
    for c in range(2):
        i = P1 if c == 0 else P2
        pr = pr1 if c == 0 else pr2
        band = EQUILIBRIUM * pr
        if not abs(y[i] - pr) <= band:
            continue
        for j in range(NSTATE):
            yt[j] = y[j]
        yt[i] = pr
        derivs(yt, u0, q, K, 0)
        d0 = K[i]
        ph = pr
        if d0 != 0.0:
            side = 1.0 if d0 > 0.0 else -1.0
            yt[i] = pr + side * band
            derivs(yt, u0, q, K, 0)
            de = K[i]
            if not de * side < 0.0:
                continue
            ph = _balance(yt, u0, q, K, i, pr, d0, pr + side * band, de)
        held |= 1 << c
        if c == 0:
            ph1 = ph
        else:
            ph2 = ph
    if held & 1:
        set_held(y, u0, q, 1, ph1)
    if held & 2:
        set_held(y, u0, q, 2, ph2)
    return held


@njit(cache=True, error_model="numpy")
def _balance(yt, u0, q, K, i, a, fa, b, fb):
    """The pressure of component i in (a, b) at which its derivative (fa at a, fb at b, of
    opposite signs) is zero, the rest of the state as yt: the pressure a chamber held by
    :func:`stroke_held` sits at, where its line passes the flow the motion and the wall's heat
    call for.  False position with the Illinois modification, to 1e-13 of the pressure."""
    side = 0
    for _ in range(60):
        if abs(b - a) <= 1e-13 * abs(b):
            break
        s = b - fb * (b - a) / (fb - fa)
        yt[i] = s
        derivs(yt, u0, q, K, 0)
        fs = K[i]
        if fs == 0.0:
            return s
        if (fs > 0.0) == (fb > 0.0):
            b, fb = s, fs
            if side == 1:
                fa *= 0.5
            side = 1
        else:
            a, fa = s, fs
            if side == -1:
                fb *= 0.5
            side = -1
    return b if abs(fb) < abs(fa) else a


@njit(cache=True, error_model="numpy", inline="always")
def error_norm(y, yn, W, E, h, rtol, scale, u, q, band):
    """The largest component of the embedded error estimate over its tolerance (<= 1: accept).

    Left out: the air accumulators (nothing depends on them; they follow the step); the
    pressure and temperature of a chamber in equilibrium with its reservoir at both ends of the
    step (:func:`plant._events._settled`: the flow function's infinite slope at sigma = 1 flips
    the flow by millipascals there, which no step size resolves and nothing depends on; the
    fixed kernel leaves those flips alone too); the pressure alone of a chamber within ``band``
    of its reservoir's (the stroke passes :data:`plant._events.EQUILIBRIUM`, which adds
    nothing, the hold :data:`HOLD_EQUILIBRIUM`); x and v of a piston held by stiction at the
    step's start (where it breaks away inside the step, :func:`physical_event` cuts the step at
    the breakaway, up to which the piston does not move).  ``W``: the step's work arrays (its
    stage derivatives; the stage state's array is overwritten)."""
    K = W[2]
    n = y.shape[0]
    worst = 0.0
    skip1 = skip2 = wide1 = wide2 = False
    # a directional valve's end positions (on the independent ports the settled chambers stay in
    # the test: left out there, a review measured air pumped in and out of a chamber near its
    # reservoir, 3e-4 of the supply air and 7x the air returned, against RK4 at h = 10 us)
    if u[1] == 0.0 and (u[0] == 0.0 or u[0] == 1.0) and q[_VTYPE] != 4.0:
        pr1, pr2 = reservoirs(u[0], q)
        skip1 = _settled(y[P1], yn[P1], pr1)
        skip2 = _settled(y[P2], yn[P2], pr2)
        wide1 = abs(y[P1] - pr1) < band * pr1 and abs(yn[P1] - pr1) < band * pr1
        wide2 = abs(y[P2] - pr2) < band * pr2 and abs(yn[P2] - pr2) < band * pr2
    held = q[_FRIC] > 0.0 and y[V] == 0.0 and _stiction_margin(y, q) > 0.0
    est = W[3]                   # the stage state's array is free after the step: the estimate
    for i in range(NPHYS):       # the stages' sum in order per component, components innermost
        est[i] = 0.0             # (ramp_step_held says why)
    for s in range(E.shape[0]):
        es = E[s]
        for i in range(NPHYS):
            est[i] += es * K[s * n + i]
    for i in range(NPHYS):
        if (skip1 and (i == P1 or i == T1)) or (skip2 and (i == P2 or i == T2)) or (held and (i == X or i == V)) \
                or (wide1 and i == P1) or (wide2 and i == P2):
            continue
        e = abs(h * est[i]) / (rtol * (max(abs(y[i]), abs(yn[i])) + scale[i]))
        if e > worst:
            worst = e
    return worst


@njit(cache=True, error_model="numpy")
def _crossed(a, b, pr):
    return (a - pr) * (b - pr) < 0.0 and not _settled(a, b, pr)


@njit(cache=True, error_model="numpy", inline="always")
def physical_event(y, yn, u, q, hs, W, yc, trk, t, stall):
    """Whatever ends the accepted step y -> yn of size hs early, besides a switching surface:
    an impact on a stop (noted in ``trk``, the piston left at rest on it), a cushion's edge,
    the breakaway of a held piston, the stop of a moving one (friction), a port's flow reversal
    (the valve at rest in one of its end positions).  ``stall``: events in a row that took no
    time.  Writes the new state to y and returns (time advanced, 1 if it was an event)."""
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    n = NSTATE
    if stall >= 3:
        # three events in a row at zero time (a piston on a stop that the step pushes into it,
        # say): the step as it is, the piston kept within its stops
        s = hs
        for j in range(n):
            yc[j] = yn[j]
        if yc[X] > x_hi or yc[X] < x_lo:
            yc[X] = x_hi if yc[X] > x_hi else x_lo
            yc[V] = 0.0
        ev = 0
    elif breaks_away(y, yn, q):
        s = locate_breakaway(y, u, q, hs, W, yc)
        if s <= 0.0:
            s = hs
            for j in range(n):
                yc[j] = yn[j]
        ev = 1
    elif into_stop(yn, q):
        s = hit_stop(y, yn, u, q, hs, t, trk, W, yc)
        ev = 1
    elif not math.isnan(cushion_edge(y, yn, q)):
        s = at_edge(y, u, q, hs, cushion_edge(y, yn, q), W, yc)
        ev = 1
    elif stops_moving(y, yn, q):
        s = at_rest(y, u, q, hs, W, yc)
        ev = 1
    else:
        s = hs
        for j in range(n):
            yc[j] = yn[j]
        ev = 0
        if u[1] == 0.0 and (u[0] == 0.0 or u[0] == 1.0) and q[_VTYPE] != 4.0:     # (as error_norm's)
            pr1, pr2 = reservoirs(u[0], q)
            c1 = _crossed(y[P1], yn[P1], pr1)
            c2 = _crossed(y[P2], yn[P2], pr2)
            if c1:
                s = locate_level(y, u, q, hs, P1, pr1, W, yc)
            if c2:
                y2 = np.empty(n)
                s2 = locate_level(y, u, q, hs, P2, pr2, W, y2)
                if not c1 or s2 < s:
                    s = s2
                    for j in range(n):
                        yc[j] = y2[j]
    for j in range(n):
        y[j] = yc[j]
    return s, ev


@njit(cache=True, error_model="numpy", inline="always")
def friction_stop(y, vs, t, q, h, W, yc, u):
    """A moving piston that friction brings to rest within the next trial step h, where
    stiction then holds it: the friction force jumps from opposing the motion to holding the
    piston, so no step across that instant passes the error test (the stages on the far side
    feel the opposite friction) and the controller would creep towards it in ever smaller
    steps.  The stop is taken at s = -v/a (the deceleration a at y), the state stepped there and
    left at rest, as the fixed kernel's located stop leaves it.  Returns s, or -1 (no such
    stop: the step goes on as usual; a piston that slips back crosses v = 0 with a kink only,
    which the error control takes)."""
    K = W[2]
    if q[_FRIC] <= 0.0 or y[V] == 0.0 or _stiction_margin(y, q) <= 0.0:
        return -1.0
    VALVE.update(vs, t, q)
    valve_input(vs, t, u)
    derivs(y, u[0], q, K, 0)
    a = K[V]
    if a * y[V] >= 0.0 or -y[V] / a >= h:
        return -1.0
    s = -y[V] / a
    ramp_step(y, u, q, s, W, yc)
    yc[V] = 0.0
    for j in range(NSTATE):
        y[j] = yc[j]
    return s


@njit(cache=True, error_model="numpy", inline="always")
def valve_input(vs, t, u):
    """The valve over the next step from t: u = (position at t, rate [1/s]); returns the time
    up to which that holds (the schedule's next break)."""
    u[0] = VALVE.position_at(vs, t)
    u[1] = 0.0
    if VALVE.moving(vs, t):
        u[1] = (vs[VALVE.VS_TO] - vs[VALVE.VS_FROM]) / (vs[VALVE.VS_T1] - vs[VALVE.VS_T0])
    return VALVE.next_break(vs, t)


#: the first-same-as-last record of :func:`controlled_step` (a stroke's or a hold's own array):
#: the accepted step's end state, its last stage's derivative there, then whether they are valid,
#: the valve position and the held chambers they were taken with
FS_Y, FS_K, FS_OK, FS_U, FS_HELD = 0, NSTATE, 2 * NSTATE, 2 * NSTATE + 1, 2 * NSTATE + 2
NFS = 2 * NSTATE + 3


@njit(cache=True, error_model="numpy")
def new_fsal():
    """An empty first-same-as-last record (nothing to take yet)."""
    rec = np.empty(NFS)
    rec[FS_OK] = 0.0
    return rec


@njit(cache=True, error_model="numpy", inline="always")
def controlled_step(y, t, h, vs, q, rtol, W, E, yn, u, scale, limit, band, held, fsal):
    """Trial steps from y at t until one passes the error test; the step never crosses the
    valve's next break nor ``limit``; ``held``: chambers held at their reservoirs
    (:func:`hold_chambers`).  Returns (the accepted step, the next trial step, rejections); yn
    holds the step's end, u the valve input it took.  ``fsal`` (:func:`new_fsal`): the last
    accepted step's end and its last stage's derivative, taken as this step's first stage where
    y is that end to the bit, with the valve at rest in the same position and the same chambers
    held (the derivative is the same bits as computed again); updated by the step it accepts."""
    K = W[2]
    n = y.shape[0]
    VALVE.update(vs, t, q)
    tb = valve_input(vs, t, u)
    rej = 0
    first = 0
    if fsal[FS_OK] == 1.0 and u[1] == 0.0 and fsal[FS_U] == u[0] and fsal[FS_HELD] == held:
        first = 1
        for i in range(n):
            if y[i] != fsal[FS_Y + i]:
                first = 0
                break
        if first:
            for i in range(n):
                K[i] = fsal[FS_K + i]
    while True:
        hs = h
        if tb - t < hs:
            hs = tb - t
        if limit - t < hs:
            hs = limit - t
        if hs < 1e-14:
            hs = 1e-14
        ramp_step_held(y, u, q, hs, W, yn, held, 1 if rej > 0 else first)
        err = error_norm(y, yn, W, E, hs, rtol, scale, u, q, band)
        if err != err:                 # a nan (a stage outside the model's domain): shrink
            err = 1e10
        if err <= 1.0 or hs <= 1e-12:
            fsal[FS_OK] = 1.0 if u[1] == 0.0 and _fsal(W[0], W[1]) else 0.0
            last = (W[1].shape[0] - 1) * n
            for i in range(n):
                fsal[FS_Y + i] = yn[i]
                fsal[FS_K + i] = K[last + i]
            fsal[FS_U] = u[0]
            fsal[FS_HELD] = held
            fac = 5.0 if err < 1.6e-4 else 0.9 * err ** -0.2
            if fac > 5.0:
                fac = 5.0
            hn = hs * fac if hs >= h * 0.999 else max(h, hs * fac)   # cut by a break: keep h
            if rej > 0 and hn > hs:
                hn = hs                # no growth right after a rejection (Hairer, Norsett, Wanner)
            return hs, min(hn, H_MAX), rej
        rej += 1
        fac = 0.9 * err ** -0.2
        h = hs * (fac if fac > 0.2 else 0.2)


@njit(cache=True, error_model="numpy")
def pinned(y, vs, t, q, dsign):
    """The piston rests on the stop of direction ``dsign`` and stays there for good
    (:data:`PINNED_BAND`)."""
    u0 = rest_on_stop(y, vs, t, q, dsign)
    if u0 < 0.0 or VALVE.next_break(vs, t) < math.inf:
        return False
    pr1, pr2 = reservoirs(u0, q)
    lo1, hi1 = _pinned_range(y[P1], y[T1], pr1, q)
    lo2, hi2 = _pinned_range(y[P2], y[T2], pr2, q)
    if lo1 != lo1 or lo2 != lo2:
        return False
    if dsign > 0.0:
        f = lo1 * q[_A1] - hi2 * q[_A2] - q[_P]
    else:
        f = q[_P] + lo2 * q[_A2] - hi1 * q[_A1]
    return f > 0.0


@njit(cache=True, error_model="numpy")
def _pinned_range(p, T, pr, q):
    """The pressures a chamber of a piston resting on its stop can take for the rest of the hold
    (:func:`pinned`): within :data:`PINNED_BAND` of its reservoir ``pr``, (nan, nan) where it is
    not there yet; a closed chamber (the independent ports; ``pr`` nan) keeps its air in a fixed
    volume, so its pressure goes with its temperature alone: from p to p Tw / T as the wall's
    heat brings it to the wall's temperature, p for good without the wall's heat."""
    if pr == pr:
        B = PINNED_BAND
        if abs(p - pr) > B * pr:
            return np.nan, np.nan
        return pr * (1.0 - B), pr * (1.0 + B)
    if q[_ALPHA] > 0.0:
        pw = p * q[_TW] / T
        return min(p, pw), max(p, pw)
    return p, p


@njit(cache=True, error_model="numpy")
def hold_adaptive(y, vs, q, t0, duration, h, rtol, A, b, E, trk, scale, rec, nrec, band, until_pinned, hold_held):
    """The piston over ``duration`` after t0 with the valve as ``vs`` schedules it: impacts,
    cushions, stiction and reversals located as in the stroke; a chamber within ``band`` of its
    reservoir is left out of the error test (:data:`HOLD_EQUILIBRIUM`); ``until_pinned``: it
    ends where the piston is :func:`pinned`; ``hold_held``: a chamber at its reservoir is held
    there while the piston is pressed on its stop (:func:`hold_chambers`).  Returns (the next
    trial step, records, ended pinned)."""
    K = np.empty(b.shape[0] * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    u = np.zeros(2)
    fsal = new_fsal()
    t = t0
    t_end = t0 + duration
    budget = 0
    stall = 0
    while t < t_end - 1e-15 and budget < MAX_STEPS:
        if until_pinned and pinned(y, vs, t, q, trk[TK_DSIGN]):
            VALVE.update(vs, t_end, q)
            return h, nrec, True
        budget += 1
        s = friction_stop(y, vs, t, q, min(h, t_end - t), W, yc, u)
        if s >= 0.0:
            t += s
            track(y, t, trk)
            continue
        held = hold_chambers(y, vs, t, q, trk[TK_DSIGN]) if hold_held else 0
        hs, h, _ = controlled_step(y, t, h, vs, q, rtol, W, E, yn, u, scale, t_end, band, held, fsal)
        if held and yn[V] == 0.0:
            s, ev = hs, 0              # at rest on its stop, pressed there: the step as it is
            for j in range(NSTATE):
                y[j] = yn[j]
        else:
            s, ev = physical_event(y, yn, u, q, hs, W, yc, trk, t, stall)
        stall = stall + 1 if ev == 1 and s == 0.0 else 0
        t += s
        track(y, t, trk)
        nrec = record(rec, nrec, t, y, u[0])
    VALVE.update(vs, t_end, q)
    return h, nrec, False


# -- a stroke: its start, its steps, the hold after its arrival ----------------------------------
# Strokes of one cylinder from one start state (the k-section's strokes of a row, a proof
# point's strokes on time, late and near the cliff) are the same computation up to the step
# where their switching surfaces first tell them apart.  A group of such strokes runs as one:
# its *leader* steps on, and each *follower* takes a copy of the leader's state at the step
# where its own surfaces would first give that step another outcome, and goes on from there
# alone.  Every stroke then does exactly the operations its run alone would do, in the same
# order: the results are the same bits, grouped or not (tests/test_adaptive.py).


@njit(cache=True, error_model="numpy")
def _begin(y, q, surf, ymap, term_region, brake_region, dsign, valve0, timed, ls, rec):
    """A stroke from y at t = 0: its loop state in ``ls`` (layout AL_*); returns (valve, tracking)."""
    trk = stroke_track(dsign, y)
    region = region_of(y[X], surf)
    vs = VALVE.new_valve(valve0 if timed else ymap[region])
    VALVE.command(vs, 0.0, ymap[region], q)
    for j in range(NALOOP):
        ls[j] = 0.0
    ls[AL_H] = H_FIRST
    ls[AL_TBRAKE] = -1.0
    ls[AL_XBRAKE] = np.nan
    if region == brake_region and surf[region] > surf[region - 1]:
        ls[AL_TBRAKE] = 0.0
        ls[AL_XBRAKE] = y[X]
    reached = region == term_region
    ls[AL_REACHED] = 1.0 if reached else 0.0
    ls[AL_VFINAL] = 0.0 if reached else np.nan
    ls[AL_YLAST] = ymap[region]
    ls[AL_REGION] = region
    ls[AL_NREC] = record(rec, 0, 0.0, y, VALVE.position_at(vs, 0.0))
    return vs, trk


@njit(cache=True, error_model="numpy")
def _same(a, b):
    """Two vectors equal in every entry (nan equal to nan)."""
    for j in range(a.shape[0]):
        if a[j] != b[j] and not (a[j] != a[j] and b[j] != b[j]):
            return False
    return True


@njit(cache=True, error_model="numpy", inline="always")
def _apply(y, yn, u, hs, q, surf, ymap, term_region, brake_region, dsign, W, yc, vs, trk, ls, rec):
    """The accepted step y -> yn (size hs, valve input u) taken by the stroke of loop state ``ls``
    with switching surfaces ``surf``: a crossing of a surface located in the step and the valve
    commanded there (arrival in the terminal region ends the stroke), or else the physical
    events of the step; then tracked and recorded.  yn and u are only read."""
    t = ls[AL_T]
    region = int(ls[AL_REGION])
    zero_run = int(ls[AL_ZERO])
    stall = int(ls[AL_STALL])
    rn = region_of(yn[X], surf)
    if rn != region and zero_run >= 3:
        for j in range(NSTATE):       # sliding on a surface: the step as it is
            y[j] = yn[j]
        t += hs
        region = rn
        zero_run = 0
        ls[AL_EVENTS] += 1.0
        VALVE.command(vs, t, ymap[region], q)
    elif rn != region:
        target, newr = surface_between(surf, region, rn)
        s = locate_crossing(y, u, q, hs, X, V, target, W, yc)
        zero_run = zero_run + 1 if s == 0.0 else 0
        if s > 0.0:
            ls[AL_YLAST] = VALVE.position_at(vs, t + s)
        yc[X] = target
        for j in range(NSTATE):
            y[j] = yc[j]
        t += s
        region = newr
        ls[AL_EVENTS] += 1.0
        VALVE.command(vs, t, ymap[region], q)
        ls[AL_TBRAKE], ls[AL_XBRAKE], arrived, vfinal = entered(region, t, y, trk, surf, brake_region, term_region,
                                                                 dsign, ls[AL_TBRAKE], ls[AL_XBRAKE])
        if arrived:
            ls[AL_REACHED] = 1.0
            ls[AL_VFINAL] = vfinal
    else:
        s, ev = physical_event(y, yn, u, q, hs, W, yc, trk, t, stall)
        stall = stall + 1 if ev == 1 and s == 0.0 else 0
        ls[AL_EVENTS] += ev
        t += s
        ls[AL_YLAST] = VALVE.position_at(vs, t)
    ls[AL_T] = t
    ls[AL_REGION] = region
    ls[AL_ZERO] = zero_run
    ls[AL_STALL] = stall
    track(y, t, trk)
    ls[AL_NREC] = record(rec, int(ls[AL_NREC]), t, y, u[0])


@njit(cache=True, error_model="numpy")
def _copy_state(j, y, ls, vs, trk, fy, fls, fvs, ftrk):
    """The stroke's state (y, loop state, valve, tracking) into row j of the followers' arrays."""
    for k in range(NSTATE):
        fy[j, k] = y[k]
    for k in range(NALOOP):
        fls[j, k] = ls[k]
    for k in range(fvs.shape[1]):
        fvs[j, k] = vs[k]
    for k in range(NTRACK):
        ftrk[j, k] = trk[k]


@njit(cache=True, error_model="numpy")
def _advance(y, q, surf, ymap, term_region, brake_region, dsign, rtol, t_max, A, b, E, ls, vs, trk, rec, turn_back,
             fsurf, ftb, pend, fy, fls, fvs, ftrk, stroke_hold):
    """The stroke's steps from loop state ``ls`` until it arrives, gives up (``t_max``, the step
    budget) or turns back ``turn_back`` > 0.  Followers (rows of fsurf: their surfaces; those
    with ``pend`` True still follow): at the first step whose outcome a follower's surfaces
    change, its state after that step (its own outcome) is written to its rows of fy, fls, fvs,
    ftrk and ``pend`` cleared; so at the step a follower's own ``ftb`` > 0 (its turn_back) stops
    it; one still following at the end gets the end state.  ``stroke_hold``: a chamber at its
    reservoir's balance is held there (:func:`stroke_held`)."""
    K = np.empty(b.shape[0] * NSTATE)
    ytmp = np.empty(NSTATE)
    W = (A, b, K, ytmp)        # the work arrays: tableau, stage derivatives, a stage's state
    yn = np.empty(NSTATE)
    yc = np.empty(NSTATE)
    u = np.zeros(2)
    Kf = np.empty(b.shape[0] * NSTATE)
    ytf = np.empty(NSTATE)
    Wf = (A, b, Kf, ytf)       # the followers' work arrays
    ycf = np.empty(NSTATE)
    norec = np.empty((0, RECW))
    scale = SCALE
    fsal = new_fsal()
    npend = 0
    for j in range(pend.shape[0]):
        if pend[j]:
            npend += 1
    while ls[AL_REACHED] == 0.0 and ls[AL_T] < t_max and ls[AL_BUDGET] < MAX_STEPS:
        if npend > 0:
            for j in range(pend.shape[0]):
                if pend[j] and ftb[j] > 0.0 and trk[TK_REBOUND] >= ftb[j]:
                    _copy_state(j, y, ls, vs, trk, fy, fls, fvs, ftrk)     # it stops here
                    pend[j] = False
                    npend -= 1
        if turn_back > 0.0 and trk[TK_REBOUND] >= turn_back:
            break
        ls[AL_BUDGET] += 1.0
        t = ls[AL_T]
        s = friction_stop(y, vs, t, q, ls[AL_H], W, yc, u)
        if s >= 0.0:
            t += s
            ls[AL_T] = t
            ls[AL_EVENTS] += 1.0
            track(y, t, trk)
            continue
        held = stroke_held(y, vs, t, q, W) if stroke_hold and ls[AL_TBRAKE] < 0.0 else 0
        hs, h, _ = controlled_step(y, t, ls[AL_H], vs, q, rtol, W, E, yn, u, scale, t_max, EQUILIBRIUM, held, fsal)
        ls[AL_H] = h
        ls[AL_STEPS] += 1.0
        if npend > 0:
            region = int(ls[AL_REGION])
            rn = region_of(yn[X], surf)
            for j in range(pend.shape[0]):
                if not pend[j]:
                    continue
                fs = fsurf[j]
                rf = region_of(yn[X], fs)
                same = rf == rn
                if same and rn != region and ls[AL_ZERO] < 3.0:
                    i = region if rn > region else region - 1      # the surface crossed
                    nr = region + 1 if rn > region else region - 1
                    same = fs[i] == surf[i] and (nr != brake_region or
                                                 (fs[nr] > fs[nr - 1]) == (surf[nr] > surf[nr - 1]))
                if not same:
                    _copy_state(j, y, ls, vs, trk, fy, fls, fvs, ftrk)
                    _apply(fy[j], yn, u, hs, q, fs, ymap, term_region, brake_region, dsign, Wf, ycf,
                           fvs[j], ftrk[j], fls[j], norec)
                    pend[j] = False
                    npend -= 1
        _apply(y, yn, u, hs, q, surf, ymap, term_region, brake_region, dsign, W, yc, vs, trk, ls, rec)
    for j in range(pend.shape[0]):
        if pend[j]:
            _copy_state(j, y, ls, vs, trk, fy, fls, fvs, ftrk)
            pend[j] = False


@njit(cache=True, error_model="numpy")
def _finish(y, q, ymap, term_region, dsign, rtol, hold, latch, timed, A, b, E, met, rec, hold_band, impacts_only,
            hold_held, ls, vs, trk):
    """The hold after an arrival and the stroke's metrics row."""
    scale = SCALE
    t = ls[AL_T]
    h = ls[AL_H]
    reached = ls[AL_REACHED] != 0.0
    nrec = int(ls[AL_NREC])
    nimpact = trk[TK_NIMPACT]
    impmax = trk[TK_IMPMAX]
    back = 0.0
    t_window = t
    if reached:
        y[V] = 0.0
        if hold > 0.0:
            post = hold_track(dsign, y, nimpact, impmax)
            late = latch if latch < hold else hold
            if not timed:
                # the paper's valve: the sampled controller that sees the arrival ``latch`` late
                # leaves the valve as it was until then (stroke_event's ``ylast``)
                vs = VALVE.new_valve(ls[AL_YLAST])
            if late > 0.0:
                h, nrec, _ = hold_adaptive(y, vs, q, t, late, h, rtol, A, b, E, post, scale, rec, nrec, hold_band,
                                           False, hold_held)
            VALVE.command(vs, t + late, ymap[term_region], q)
            h, nrec, cut = hold_adaptive(y, vs, q, t + late, hold - late, h, rtol, A, b, E, post, scale, rec, nrec,
                                         hold_band, impacts_only, hold_held)
            if cut:
                for j in range(NSTATE):
                    y[j] = np.nan
            nimpact = post[TK_NIMPACT]
            impmax = post[TK_IMPMAX]
            back = post[TK_REBOUND]
            t_window = t + hold
    region = int(ls[AL_REGION])
    write_metrics(met, reached, ls[AL_VFINAL], t, ls[AL_TBRAKE], ls[AL_XBRAKE], int(ls[AL_STEPS]),
                  int(ls[AL_EVENTS]), vs[VALVE.VS_CMD] if timed else ymap[region], nrec, trk, nimpact, impmax,
                  back, t_window)


@njit(cache=True, parallel=True, error_model="numpy")
def batch_adaptive(Y0, Q, SURF, ymap, term_region, brake_region, dsign, rtol, t_max, OPT, valve0, TIMED, A, b, E, MET,
                   hold_band, hold_held, GSTART, GIDX, stroke_hold):
    """Strokes in groups (the strokes ``GIDX[GSTART[g]:GSTART[g + 1]]``, leader first: one
    cylinder, start state and valve; the module comment above): each group one after the other
    on one thread, the groups in parallel.  ``OPT[i]``: stroke i's options (plant.layout.OP_*:
    hold, latch, turn_back, impacts_only).  Y0 rows become the end states.

    Each stroke: :func:`_advance` to the arrival (a stroke that has travelled back
    ``turn_back`` > 0 before arriving stops there, not arrived), then :func:`_finish`, the hold
    and the metrics row (M_STEPS: the accepted steps; ``impacts_only``: the hold ends once the
    piston is :func:`pinned` on its stop, y then left nan: no end state, no air); ``hold_band``:
    the hold's :data:`HOLD_EQUILIBRIUM`; ``hold_held``: the hold holds a chamber at its reservoir
    while the piston is pressed on its stop (:func:`hold_chambers`); ``stroke_hold``: the stroke
    holds a chamber at its reservoir's balance (:func:`stroke_held`)."""
    rec = np.empty((0, RECW))
    for g in prange(GSTART.shape[0] - 1):
        a = GSTART[g]
        m = GSTART[g + 1] - a - 1
        i = GIDX[a]
        y = Y0[i]
        ls = np.empty(NALOOP)
        vs, trk = _begin(y, Q[i], SURF[i], ymap, term_region, brake_region, dsign, valve0[i], TIMED[i], ls, rec)
        fsurf = np.empty((m, SURF.shape[1]))
        ftb = np.empty(m)
        pend = np.zeros(m, dtype=np.bool_)
        fy = np.empty((m, NSTATE))
        fls = np.empty((m, NALOOP))
        fvs = np.empty((m, vs.shape[0]))
        ftrk = np.empty((m, NTRACK))
        for j in range(m):
            f = GIDX[a + 1 + j]
            for k in range(SURF.shape[1]):
                fsurf[j, k] = SURF[f, k]
            ftb[j] = OPT[f, OP_TURN_BACK]
            for k in range(NSTATE):
                fy[j, k] = Y0[f, k]
            vf, tf = _begin(fy[j], Q[f], SURF[f], ymap, term_region, brake_region, dsign, valve0[f], TIMED[f],
                            fls[j], rec)
            fvs[j] = vf
            ftrk[j] = tf
            # a follower that starts otherwise (its surfaces put it in another region) runs alone
            pend[j] = _same(fls[j], ls) and _same(vf, vs) and _same(tf, trk) and _same(fy[j], y)
        _advance(y, Q[i], SURF[i], ymap, term_region, brake_region, dsign, rtol, t_max, A, b, E, ls, vs, trk, rec,
                 OPT[i, OP_TURN_BACK], fsurf, ftb, pend, fy, fls, fvs, ftrk, stroke_hold)
        _finish(y, Q[i], ymap, term_region, dsign, rtol, OPT[i, OP_HOLD], OPT[i, OP_LATCH], TIMED[i], A, b, E, MET[i],
                rec, hold_band, OPT[i, OP_IMPACTS_ONLY] != 0.0, hold_held, ls, vs, trk)
        none = np.zeros(0, dtype=np.bool_)
        for j in range(m):
            f = GIDX[a + 1 + j]
            yf = Y0[f]
            for k in range(NSTATE):
                yf[k] = fy[j, k]
            lsf = fls[j].copy()
            vsf = fvs[j].copy()
            tkf = ftrk[j].copy()
            _advance(yf, Q[f], SURF[f], ymap, term_region, brake_region, dsign, rtol, t_max, A, b, E, lsf, vsf, tkf,
                     rec, OPT[f, OP_TURN_BACK], np.empty((0, SURF.shape[1])), np.empty(0), none, np.empty((0, NSTATE)),
                     np.empty((0, NALOOP)), np.empty((0, vsf.shape[0])), np.empty((0, NTRACK)), stroke_hold)
            _finish(yf, Q[f], ymap, term_region, dsign, rtol, OPT[f, OP_HOLD], OPT[f, OP_LATCH], TIMED[f], A, b, E,
                    MET[f], rec, hold_band, OPT[f, OP_IMPACTS_ONLY] != 0.0, hold_held, lsf, vsf, tkf)
