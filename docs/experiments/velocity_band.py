"""An experiment outside the product (not tested, not used by any command): a last phase that
ends on the velocity instead of a position, on the independent 2/2 ports (valve 4).

The extend stroke: SE (chamber 1 supplied, chamber 2 exhausted) up to xc, then CE (chamber 1
cut off, its air expanding); from xr on, at every scan: the brake state once v > v_hi, CE
again once v <= v_hi - hyst (a velocity threshold, with hysteresis hyst >= 0); after the
arrival, hold CE.  The brake state is CC (both closed: chamber 2's trapped air) or, with the
fifth argument CS, chamber 2 supplied.  With CURVE=a in the environment the threshold follows
a braking curve instead, v_hi(x) = sqrt(v_hi^2 + 2 a (x_end - x)).

The plant: plant.model.derivs (the paper's cylinder on valve 4) stepped by a plain RK4 at
0.1 ms; the controller scans every 1 ms and its command reaches the valve 0.2 ms later, plus
a further 0, 0.5 or 1 ms (the lateness a robust program must bear).  Each stroke from three
start states: rest, and two in-cycle extend starts measured by the air optimiser (docs/air.md,
"With the first stroke's own coordinates").  The arrival is located by linear interpolation
within the step.  Prints, per start state and lateness: the arrival time, the arrival
velocity and the supply air [NL].

    python docs/experiments/velocity_band.py 0.25 0.345 0.06 0 CS      # xc xr v_hi hyst [CS]
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

from plant import CylinderParams  # noqa: E402
from plant.layout import MSI, NSTATE, P1, P2, T1, T2, V, X  # noqa: E402
from plant.model import derivs, initial_state  # noqa: E402
from tools.air import _litres  # noqa: E402

SE, CE, CC, CS = 1 + 8, 8, 0, 4           # port states: S1 = 1, E1 = 2, S2 = 4, E2 = 8
CURVE = float(os.environ.get("CURVE", "0"))


def rk4(y, Y, q, h, k):
    derivs(y, Y, q, k[0], 0)
    derivs(y + 0.5 * h * k[0], Y, q, k[1], 0)
    derivs(y + 0.5 * h * k[1], Y, q, k[2], 0)
    derivs(y + h * k[2], Y, q, k[3], 0)
    return y + h / 6 * (k[0] + 2 * k[1] + 2 * k[2] + k[3])


def stroke(p, y0, xc, xr, vhi, hyst, brake, scan=1e-3, lat=0.2e-3, h=1e-4, tmax=4.0, dwell=0.3, offset=0.0):
    """One extend stroke and its dwell: ((arrival time, arrival velocity) or None, end state)."""
    q = p.to_vector()
    y = y0.copy()
    k = np.zeros((4, NSTATE))
    xend = p.x_end
    out = cmd_now = SE
    pending = []                         # (the instant the valve takes it, state)
    t = 0.0
    arrived = None
    while t < tmax:
        x, v = y[X], y[V]
        if arrived is not None:
            cmd = CE
        elif x < xc:
            cmd = SE
        elif x < xr:
            cmd = CE
        else:
            cmd = cmd_now if cmd_now in (CE, brake) else CE
            top = (vhi * vhi + 2.0 * CURVE * max(xend - x, 0.0)) ** 0.5 if CURVE > 0 else vhi
            if v > top:
                cmd = brake
            elif v <= top - hyst:
                cmd = CE
        if cmd != cmd_now:
            pending.append((t + lat + offset, cmd))
            cmd_now = cmd
        for _ in range(int(round(scan / h))):
            while pending and pending[0][0] <= t + 1e-12:
                out = pending.pop(0)[1]
            yn = rk4(y, float(out), q, h, k)
            if arrived is None and yn[X] >= xend:
                f = (xend - y[X]) / (yn[X] - y[X]) if yn[X] != y[X] else 1.0
                arrived = (t + f * h, y[V] + f * (yn[V] - y[V]))
            if arrived is not None and yn[X] >= xend and yn[V] > 0.0:
                yn[X], yn[V] = xend, 0.0
            y = yn
            t += h
        if arrived is not None and t >= arrived[0] + dwell:
            break
    return arrived, y


def main():
    p = CylinderParams(valve=4)
    rest = initial_state(p, "extend")
    second = rest.copy()
    second[P2], second[T2], second[T1] = 0.88e5, 212.0, 208.0
    third = rest.copy()
    third[P1], third[T1], third[P2], third[T2], third[X] = 2.43e5, 316.0, 0.51e5, 163.0, 0.0125
    xc, xr, vhi, hyst = (float(a) for a in sys.argv[1:5])
    brake = CS if len(sys.argv) > 5 and sys.argv[5] == "CS" else CC
    for name, y0 in (("rest", rest), ("second extend", second), ("third extend", third)):
        for off in (0.0, 0.5e-3, 1.0e-3):
            a, y = stroke(p, y0, xc, xr, vhi, hyst, brake, offset=off)
            air = _litres(y[MSI] - y0[MSI], p)
            print(f"{name:14} {off * 1e3:.1f} ms late: "
                  + (f"arrives at {a[0]:.2f} s, {a[1]:.3f} m/s" if a else "does not arrive") + f", {air:.1f} NL")


if __name__ == "__main__":
    main()
