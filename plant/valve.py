"""The directional valve as hardware has it: dead times, a spool that takes time to move, and
the four valve types (compiled, for the kernels).

The valve's state is its spool position u in [0, 1]: 0 is the extend position (chamber 1 to
the supply, chamber 2 to the exhaust; the spring position of the paper's monostable 4/2),
1 the retract position (the 4/2 energised).  A three-position valve has its centre at u = 0.5.
What a position connects is :func:`connections`; the right-hand side takes u in place of the
paper's Boolean Y (a 4/2 at u = 0 or 1 is the paper's valve exactly).

A command sets a target position at an instant; the spool starts to move a dead time later
(``tau_on`` for an edge that energises a solenoid: towards the retract position on a
two-position valve, away from the centre on a three-position one; ``tau_off`` otherwise) and
moves at a constant rate, ``t_open`` for the whole way between two adjacent positions (the flow
areas ramp with it).  Commands queue up while earlier ones wait out their dead time.

Valve types (``CylinderParams.valve``; the independent ports, type 4, have a state code in place
of a spool position: the sum of the open valves' bits, :func:`dbc.valves.port_state`, and each
valve opens or closes a dead time after its command, no spool travel):

====  ============================  ==========================================================
code  valve                          both solenoids off
====  ============================  ==========================================================
0     4/2 monostable (the paper)     spring position: extend (u = 0)
1     5/2 bistable                   holds the last position
2     5/3 closed centre              centre: both chambers closed, the piston held by the air
3     5/3 exhaust centre             centre: both chambers to the exhaust
4     2/2 per port (+ cross-over)    every valve closed: both chambers closed
====  ============================  ==========================================================

The solenoid outputs of a controller (``ValveY``: towards retract, ``ValveY2``: towards
extend; a 4/2 has only the first) become a target position in :func:`target_of_solenoids`.

State vector layout (``VS_*``): position, the ramp under way (from, to, start, end), the last
commanded target, and a queue of (instant, target) edges waiting out their dead times.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import _TOFF, _TON, _TOPEN, _VTYPE
from .model import _connections

__all__ = ["NVALVE", "new_valve", "command", "update", "position_at",
           "next_break", "connections", "target_of_solenoids", "timed"]


# the valve-state layout: plant.layout
from .layout import MAXPEND, NVALVE, VS_CMD, VS_FROM, VS_N, VS_PEND, VS_T0, VS_T1, VS_TO, VS_U  # noqa: E402,F401


@njit(cache=True, error_model="numpy")
def timed(q) -> bool:
    """The valve has dead times or a moving spool (otherwise it switches at once)."""
    return q[_TON] > 0.0 or q[_TOFF] > 0.0 or q[_TOPEN] > 0.0


@njit(cache=True, error_model="numpy")
def new_valve(u0):
    vs = np.zeros(NVALVE)
    vs[VS_U] = u0
    vs[VS_FROM] = u0
    vs[VS_TO] = u0
    vs[VS_CMD] = u0
    vs[VS_T0] = -1e300
    vs[VS_T1] = -1e300
    return vs


@njit(cache=True, error_model="numpy")
def _energises(cur, target, q) -> bool:
    if q[_VTYPE] >= 2.0:          # three positions: energising moves away from the centre
        return abs(target - 0.5) > abs(cur - 0.5)
    return target > cur


@njit(cache=True, error_model="numpy")
def _queue(vs, ta, value, floor) -> None:
    """Queue (ta, value) in time order, no earlier than ``floor`` (a full queue: the newest
    replaces the last)."""
    n = int(vs[VS_N])
    if ta < floor:
        ta = floor
    if n == MAXPEND:
        n -= 1
    j = n
    while j > 0 and vs[VS_PEND + 2 * (j - 1)] > ta:
        vs[VS_PEND + 2 * j] = vs[VS_PEND + 2 * (j - 1)]
        vs[VS_PEND + 2 * j + 1] = vs[VS_PEND + 2 * (j - 1) + 1]
        j -= 1
    vs[VS_PEND + 2 * j] = ta
    vs[VS_PEND + 2 * j + 1] = value
    vs[VS_N] = n + 1


@njit(cache=True, error_model="numpy")
def _command_ports(vs, t, target, q) -> None:
    """The independent ports: each valve whose state changes opens ``tau_on`` (its solenoid
    energised) or closes ``tau_off`` after t, on its own; a valve's edges keep their order.  A
    queued edge is (instant, ±(bit index + 1)): open or close that valve."""
    cur = int(vs[VS_CMD])
    tg = int(target)
    for i in range(5):
        bit = 1 << i
        if (cur & bit) == (tg & bit):
            continue
        opening = (tg & bit) != 0
        floor = -1e300
        for j in range(int(vs[VS_N])):
            if abs(vs[VS_PEND + 2 * j + 1]) == i + 1 and vs[VS_PEND + 2 * j] > floor:
                floor = vs[VS_PEND + 2 * j]
        _queue(vs, t + (q[_TON] if opening else q[_TOFF]), float(i + 1) if opening else -float(i + 1), floor)
    vs[VS_CMD] = target


@njit(cache=True, error_model="numpy")
def command(vs, t, target, q) -> None:
    """The controller commands ``target`` at instant t [s]."""
    if target == vs[VS_CMD]:
        return
    if q[_VTYPE] == 4.0:
        _command_ports(vs, t, target, q)
        return
    tau = q[_TON] if _energises(vs[VS_CMD], target, q) else q[_TOFF]
    vs[VS_CMD] = target
    n = int(vs[VS_N])
    ta = t + tau
    if n > 0 and ta < vs[VS_PEND + 2 * (n - 1)]:
        ta = vs[VS_PEND + 2 * (n - 1)]     # a faster edge cannot overtake an earlier one
    if n == MAXPEND:                        # a full queue: the newest target replaces the last
        n -= 1
    vs[VS_PEND + 2 * n] = ta
    vs[VS_PEND + 2 * n + 1] = target
    vs[VS_N] = n + 1


@njit(cache=True, error_model="numpy")
def position_at(vs, t):
    """The spool position at t along the ramp under way (queued edges not applied)."""
    if t >= vs[VS_T1]:
        return vs[VS_TO]
    if t <= vs[VS_T0]:
        return vs[VS_FROM]
    return vs[VS_FROM] + (vs[VS_TO] - vs[VS_FROM]) * (t - vs[VS_T0]) / (vs[VS_T1] - vs[VS_T0])


@njit(cache=True, error_model="numpy")
def update(vs, t, q) -> float:
    """Start the ramps whose dead time is over by t; return the position at t."""
    n = int(vs[VS_N])
    while n > 0 and vs[VS_PEND] <= t + 1e-15:
        ta = vs[VS_PEND]
        tg = vs[VS_PEND + 1]
        if q[_VTYPE] == 4.0:          # one valve of the independent ports opens or closes
            code = int(vs[VS_TO])
            bit = 1 << (int(abs(tg)) - 1)
            tg = float(code | bit) if tg > 0.0 else float(code & ~bit)
            u = tg
        else:
            u = position_at(vs, ta)
        # the full way between two adjacent positions takes t_open: 1 in u on two positions,
        # 0.5 on three
        full = q[_TOPEN] * (2.0 if q[_VTYPE] >= 2.0 else 1.0)
        vs[VS_FROM] = u
        vs[VS_TO] = tg
        vs[VS_T0] = ta
        vs[VS_T1] = ta + abs(tg - u) * full
        for i in range(VS_PEND, VS_PEND + 2 * (n - 1)):
            vs[i] = vs[i + 2]
        n -= 1
        vs[VS_N] = n
    vs[VS_U] = position_at(vs, t)
    return vs[VS_U]


@njit(cache=True, error_model="numpy")
def next_break(vs, t):
    """The next instant after t at which the spool starts or stops moving (inf: none)."""
    nb = math.inf
    if vs[VS_T0] > t:
        nb = vs[VS_T0]
    elif vs[VS_T1] > t:
        nb = vs[VS_T1]
    if vs[VS_N] > 0.0 and t < vs[VS_PEND] < nb:
        nb = vs[VS_PEND]
    return nb


@njit(cache=True, error_model="numpy")
def moving(vs, t) -> bool:
    return vs[VS_T0] <= t < vs[VS_T1]


#: (chamber 1 to supply, chamber 1 to exhaust, chamber 2 to supply, chamber 2 to exhaust): the
#: fractions of each line's flow area open at spool position u, for a valve type
connections = _connections


@njit(cache=True, error_model="numpy")
def target_of_solenoids(y_retract, y_extend, last, vtype):
    """The position a valve of type ``vtype`` is driven to by its solenoids (``last``: the
    position it is in, which a bistable valve holds with both off).  Both on at once: a
    two-position valve keeps its position, a three-position one centres."""
    if vtype == 0.0:
        return 1.0 if y_retract else 0.0
    if y_retract and not y_extend:
        return 1.0
    if y_extend and not y_retract:
        return 0.0
    return last if vtype == 1.0 else 0.5
