"""The sampled-controller driver: strokes under a controller that decides only at scan instants, as
the controller node's program does (with its dead-time compensation), on one scan grid.

How :func:`cycle_sampled` runs the controller: at every scan instant t_k = k·period it samples x
(rounded to ``quantum`` when > 0) and the end switches (within :data:`END_SWITCH_BAND` of a
stop).  While a stroke is under way the valve follows the region of the sampled position; once
the stroke's end switch is seen the stroke has arrived and the positioning signal is held
(docs/model.md).  From that scan the next stroke begins ``max(1, dwell_scans) - 1`` scans later
(the program's dwell); the last stroke is followed for ``hold`` seconds after its arrival (0: it
ends at the arrival).  A decision reaches the valve ``delay`` seconds after its scan; between
decisions the plant integrates with :func:`plant._fixed.advance` (:func:`_plant_period`), exactly
as the plant node does.

With ``comp[0]`` on, the controller compensates as ``firmware_sim.program`` does with a
``Compensation(latency=comp[1], tau_on=comp[2], tau_off=comp[3], valve_type=comp[4])``: it reads
x and v at the wire's resolution, predicts each coordinate's crossing and sends a timestamped
edge (whole microseconds) that the plant applies ``delay`` + edge after the scan; a 4/2 stroke's
turn-back or stall in braking is rescued (driven on to the cap, :func:`_rescue`).  On the
independent ports (valve type 4) every coordinate of the switching program is predicted so
(:func:`_compensated_ports`); a program has no rescue (its phases say what follows a stall).

Private: :mod:`plant.simulate` is the public face (plant._kernels names the drivers).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from dbc import face as _face
from dbc.valves import PORTS as _PORTS

from . import valve as VALVE
from ._track import record, region_of, stroke_track
from ._fixed import advance
from ._timed import advance_timed
from .layout import (M_BACK, M_EVENTS, M_IMPMAX, M_NIMPACT, M_NREC, M_REACHED, M_REBOUND, M_STEPS, M_TBRAKE, M_TEND,
                     M_TMOTION, M_TWINDOW, M_VALVE, M_VFINAL, M_VMAX, M_VSWITCH, M_XBRAKE, NSTATE, OP_HOLD, RECW,
                     TK_IMPMAX, TK_IMPSTOP, TK_IMPT, TK_IMPV, TK_NIMPACT, TK_REBOUND, TK_TMOTION, TK_UMAX, TK_VMAX, V,
                     X, _L, _X01)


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


@njit(cache=True, error_model="numpy")
def _port_lead(comp, cur, target):
    """The lead of an independent-port transition (``firmware_sim.compensation``): the latency and
    the slowest of the valves it moves (``tau_on`` for those it opens, ``tau_off`` for those it
    closes), so that the last valve of the transition moves at the coordinate."""
    a = int(cur)
    b = int(target)
    tau = 0.0
    if (b & ~a) != 0:
        tau = comp[2]
    if (a & ~b) != 0 and comp[3] > tau:
        tau = comp[3]
    return comp[1] + tau


@njit(cache=True, error_model="numpy")
def _compensated_ports(comp, d, SURF, YMAP, xs, vq, a, period, iout):
    """The phase (in the order of travel) a compensating controller decides for the coming scan
    of a switching program on the independent ports, and its edge [s]
    (``firmware_sim.program.ControlProgram._compensated_plan``): each coordinate's crossing
    predicted, the transitions due within the scan (a prefix of the coordinates); of two or more
    due, the first still ahead of the output ``iout`` whose edge is not late yet is sent, else
    the last at its edge (at once if late)."""
    k = SURF.shape[1]
    ds = 1.0 if d == 0 else -1.0
    last, e_last = -1, 0.0
    for j in range(k - 1):
        if d == 0:
            c, ya, yb = SURF[d, j], YMAP[d, j], YMAP[d, j + 1]
        else:
            c, ya, yb = SURF[d, k - 1 - j], YMAP[d, k - j], YMAP[d, k - 1 - j]
        lead = _port_lead(comp, ya, yb)
        e = predict_crossing(xs, vq, a, c, ds, lead + period) - lead
        if not e < period:
            break
        if last >= 0 and e_last > 0.0 and iout <= last:
            return last + 1, e_last
        last, e_last = j, e
    if last < 0:
        return 0, 0.0
    return last + 1, max(0.0, e_last)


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


@njit(cache=True, error_model="numpy")
def _rule_signal(RULE, d, r, sig, y, dsign, stop, accel):
    """The signal of region r under its speed rule (``RULE[d, r]``: state, speed at the stop,
    deceleration, lead; NaN: none): the rule's state while the piston, as the kinematics frame
    carries it, is faster along its travel, ``lead`` ahead at the acceleration estimate
    ``accel``, than the braking curve to ``stop`` (``dbc.valves.SpeedRule.fires``, the same
    expression; ``firmware_sim.program``'s ``ControlProgram._run_plan`` decides the same), else
    ``sig``."""
    alt = RULE[d, r, 0]
    if alt != alt:
        return sig
    x = _wire_position(y[X])
    v = _wire_velocity(y[V])
    vs = RULE[d, r, 1]
    top = math.sqrt(vs * vs + 2.0 * RULE[d, r, 2] * max(dsign * (stop - x), 0.0))
    if dsign * (v + RULE[d, r, 3] * accel) > top:
        return alt
    return sig


#: The plant's end switches close within this distance of a stop [m] (plant.node reports them
#: from the same rule; the sampled controller below reads them as the controller node does).
END_SWITCH_BAND = 1e-5


@njit(cache=True, error_model="numpy")
def _scan_inputs(y, compensating, quantum, v_prev, accel, period):
    """The controller's input image at a scan: the position and velocity it reads (at the wire's
    resolution when it compensates; else the position rounded to ``quantum`` when > 0), and its
    acceleration from the last two scans' velocities at the wire's resolution (in every mode,
    as the controller node estimates it at every frame: compensation and the speed rules' lead
    use it).  Returns (x, v, v_prev, accel)."""
    xs = y[X]
    vq = y[V]
    vw = _wire_velocity(vq)
    if v_prev == v_prev:
        accel = (vw - v_prev) / period
    v_prev = vw
    if compensating:
        xs = _wire_position(xs)
        vq = vw
    elif quantum > 0.0:
        xs = np.round(xs / quantum) * quantum
    return xs, vq, v_prev, accel


@njit(cache=True, error_model="numpy")
def _rescue(w, moving, still, braking, period):
    """The compensating controller's rescue (firmware_sim.program), scan by scan: ``w`` the
    velocity along the stroke; once moving, a turn back or a stall in braking (``braking``: the
    output is the braking signal) for STALL_TIME rescues the stroke (driven on to the cap).
    Returns (rescued, moving, still)."""
    rescued = False
    if w > 10.0 * RESCUE_VELOCITY:
        moving = True
    if moving:
        if w < -RESCUE_VELOCITY:
            rescued = True
        elif abs(w) < STALL_VELOCITY and braking:
            still += 1
            if still * period >= STALL_TIME:
                rescued = True
        else:
            still = 0
    return rescued, moving, still


@njit(cache=True, error_model="numpy")
def _breakpoint(bp_rel, bp_Y, bp_brk, nb, rel, Y, brk):
    """A valve change within the plant's period: at ``rel`` after the scan, to ``Y`` (``brk``:
    the braking signal of the stroke under way).  Returns the number of breakpoints."""
    bp_rel[nb] = rel
    bp_Y[nb] = Y
    bp_brk[nb] = brk
    return nb + 1


@njit(cache=True, error_model="numpy")
def _pipeline(nd):
    """The valve's pipeline of a controller whose decisions reach it ``nd`` whole scans late: the
    ring of the last nd + 1 decisions (signal, region, stroke, edge) and the breakpoints of one
    period (when, to what, braking)."""
    return (np.empty(nd + 1), np.empty(nd + 1, dtype=np.int64), np.empty(nd + 1, dtype=np.int64),
            np.zeros(nd + 1), np.zeros(3), np.zeros(3), np.zeros(3, dtype=np.bool_))


@njit(cache=True, error_model="numpy")
def _begin_stroke(Y0S, s, d, y, t):
    """Stroke ``s`` (direction ``d``: 0 extend, 1 retract) begins at t from the state y: its start
    state kept in ``Y0S[s]``.  Returns (its direction's sign, its tracking row)."""
    dsign = 1.0 if d == 0 else -1.0
    trk = stroke_track(dsign, y)
    if trk[TK_TMOTION] == 0.0:
        trk[TK_TMOTION] = t
    for j in range(NSTATE):
        Y0S[s, j] = y[j]
    return dsign, trk


@njit(cache=True, error_model="numpy")
def _plant_period(y, vs, tv, q, h, A, b, trk, rec, nrec, t, period, bp, dsign, cap, Ycur, arr, brake, t_start,
                  end_at_arrival):
    """The plant over [t, t + period] as the plant node runs it: the valve ``Ycur`` changes at the
    breakpoints ``bp = (n, when, to what, braking)``, impacts located.  ``arr = (reached, hit,
    vfinal, t_arr, rebound, vmax)`` is the stroke's arrival so far (an impact on its own stop,
    ``cap``, is its arrival), ``brake = (t_brake, x_brake)`` where its braking began (``t_start``
    its start); ``end_at_arrival``: the last stroke ends at its arrival.  Returns (the record
    count, the valve, the stroke's cap touched, arr, brake, the stroke ended)."""
    nb, bp_rel, bp_Y, bp_brk = bp
    reached, hit, vfinal, t_arr, reb, vmax = arr
    t_brake, x_brake = brake
    touched = False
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
                    vfinal, t_arr, reb, vmax = _sampled_arrival(trk, y, dsign, cap)
                reached = hit = True
                done = end_at_arrival
                if done:
                    break
        if i < nb:
            Ycur = bp_Y[i]
            if bp_brk[i] and t_brake < 0.0:
                t_brake = t + bp_rel[i] - t_start
                x_brake = y[X]
        pos = end
    return nrec, Ycur, touched, (reached, hit, vfinal, t_arr, reb, vmax), (t_brake, x_brake), done


@njit(cache=True, error_model="numpy")
def cycle_sampled(y, q, SURF, SURF0, YMAP, TERM, BRAKE, RULE, first, nstrokes, dwell_scans, hold, period, delay,
                  quantum, valve0, h, t_max, A, b, rec, MET, Y0S, YENDS, comp):
    """Strokes under a sampled controller that runs the control program scan by scan, as the
    controller node does (``firmware_sim.program.ControlProgram``), on one continuous scan grid
    (the module's docstring says how).  Direction d (0 extend, 1 retract; the first is ``first``,
    then alternating) has ascending switching positions ``SURF[d]``, the valve signal ``YMAP[d, r]``
    of region r (and its speed rule ``RULE[d, r]``, :func:`_rule_signal`), its terminal region
    ``TERM[d]`` and braking region ``BRAKE[d]``; the first stroke
    (from rest) switches at ``SURF0`` instead of ``SURF[first]`` (its own coordinates; equal ones
    give the same bits).  Per stroke
    ``MET[s]`` gets the metrics row (times relative to the stroke's first scan; arrival = the
    impact on the stroke's own stop), ``Y0S[s]``/``YENDS[s]`` the states at the start and end of
    its window.  Returns the number of strokes begun."""
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    # the surfaces of the stroke under way: the first stroke's own, then each direction's
    S = SURF.copy()
    for j in range(S.shape[1]):
        S[first, j] = SURF0[j]
    tv = VALVE.timed(q)
    vs = VALVE.new_valve(valve0)
    nd = int(math.floor(delay / period + 1e-12))
    rem = delay - nd * period
    if rem < 1e-15:
        rem = 0.0
    ring, ring_r, ring_s, ring_e, bp_rel, bp_Y, bp_brk = _pipeline(nd)
    compensating = comp[0] > 0.0
    ports = comp[4] == _PORTS   # a switching program on the independent ports
    # the controller: the last velocity it read, its acceleration estimate, its last output (its
    # hold_valve), the rescue's state
    v_prev, accel, yout = np.nan, 0.0, valve0
    rescued, moving, still = False, False, 0
    iout = 0                  # the phase of its output (a program on the ports, compensating)
    # an edge of the scan before that falls into this period: (when, to what, braking)
    spill, spill_rel, spill_Y, spill_brk = False, 0.0, 0.0, False
    Ycur = valve0
    nrec = record(rec, 0, 0.0, y, Ycur)
    s, d = 0, first
    dsign, trk = _begin_stroke(Y0S, s, d, y, 0.0)
    t_start, k_start, t_brake, x_brake = 0.0, 0, -1.0, np.nan
    arrived = False           # the controller has seen the end switch of this stroke
    reached = False           # the plant reported the impact on this stroke's own stop
    hit = False               # ... and it was an impact (not only the end switch seen)
    touched = False           # the stroke's own cap was hit since the last scan
    vfinal, t_arr, reb, vmax = np.nan, 0.0, 0.0, 0.0
    dwell_left = 0
    k = 0
    while True:
        t = k * period
        # -- the controller's scan at t: input image, program, output --------------------------
        xs, vq, v_prev, accel = _scan_inputs(y, compensating, quantum, v_prev, accel, period)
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
                s, d = s + 1, 1 - d
                for j in range(S.shape[1]):
                    S[d, j] = SURF[d, j]
                dsign, trk = _begin_stroke(Y0S, s, d, y, t)
                t_start, k_start, t_brake, x_brake = t, k, -1.0, np.nan
                arrived, reached, hit, vfinal = False, False, False, np.nan
                rescued, moving, still = False, False, 0
                iout = 0
        last = s + 1 >= nstrokes
        if last and reached and t >= t_arr + hold - 1e-12:
            break                 # the last stroke is followed for ``hold`` after its arrival
        if not arrived and t - t_start >= t_max - 1e-12:
            break                 # t_max bounds a stroke up to its arrival, as in the event mode (not its dwell)
        edge = 0.0
        if compensating and not ports and not arrived and not rescued:
            rescued, moving, still = _rescue(dsign * vq, moving, still, yout == YMAP[d, BRAKE[d]], period)
        if arrived or rescued:
            r = TERM[d]
        elif compensating and ports:
            iout, edge = _compensated_ports(comp, d, S, YMAP, xs, vq, accel, period, iout)
            r = iout if d == 0 else S.shape[1] - iout
        elif compensating:
            r, edge = _compensated(comp, d, S, YMAP, BRAKE, TERM, xs, vq, accel, period, yout)
        else:
            r = region_of(xs, S[d])
        sig = YMAP[d, r]
        if not arrived and not rescued:
            sig = _rule_signal(RULE, d, r, sig, y, dsign, x_hi if d == 0 else x_lo, accel)
        if sig == yout:
            edge = 0.0
        yout = sig
        slot = k % (nd + 1)
        ring[slot] = sig
        ring_r[slot] = r
        ring_s[slot] = s
        ring_e[slot] = _wire_edge(edge, period)
        # -- the plant over [t, t + period] ----------------------------------------------------
        # the valve changes at the breakpoints: an edge of the scan before that spilled into
        # this period, and the decision of scan k - nd at delay + its edge
        nb = 0
        if spill:
            nb = _breakpoint(bp_rel, bp_Y, bp_brk, nb, spill_rel, spill_Y, spill_brk)
            spill = False
        if k - nd >= 0:
            s2 = (k - nd) % (nd + 1)
            rel = rem + ring_e[s2]
            brk = ring_s[s2] == s and ring_r[s2] == BRAKE[d]
            if rel < period:
                nb = _breakpoint(bp_rel, bp_Y, bp_brk, nb, rel, ring[s2], brk)
            else:
                spill, spill_rel, spill_Y, spill_brk = True, rel - period, ring[s2], brk
        nrec, Ycur, touched, arr, brake, done = _plant_period(
            y, vs, tv, q, h, A, b, trk, rec, nrec, t, period, (nb, bp_rel, bp_Y, bp_brk), dsign,
            x_hi if d == 0 else x_lo, Ycur, (reached, hit, vfinal, t_arr, reb, vmax), (t_brake, x_brake), t_start,
            last and hold <= 0.0)
        reached, hit, vfinal, t_arr, reb, vmax = arr
        t_brake, x_brake = brake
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
    met[M_VSWITCH] = np.nan          # (the event modes' figure: a sampled controller's own lateness is simulated)


@njit(cache=True, parallel=True, error_model="numpy")
def batch_sampled(Y0, Q, SURF, YMAP, TERM, BRAKE, RULE, first, OPT, period, delay, quantum, valve0, h, t_max,
                  A, b, MET, YEND, comp):
    """Single strokes of :func:`cycle_sampled`, one per row."""
    n = Y0.shape[0]
    for i in prange(n):
        rec = np.empty((0, RECW))
        y0s = np.empty((1, NSTATE))
        cycle_sampled(Y0[i], Q[i], SURF[i], SURF[i, first], YMAP, TERM, BRAKE, RULE, first, 1, 0, OPT[i, OP_HOLD], period, delay, quantum,
                      valve0[i], h, t_max, A, b, rec, MET[i:i + 1], y0s, YEND[i:i + 1], comp)
