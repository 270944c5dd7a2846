"""Open-loop table against dead-time compensation + learning, on plants the table was not made for.

Run:  python benchmarks/bench_learning.py [--cycles 8] [--quick]

The table's coordinates are the generator's rule for the paper's nominal cylinder (a 1 ms scan,
cycles with a 300 ms dwell).  Each plant of the matrix differs from it in one factor (mass -20 %
/ +20 %; valve dead time 0/5/10/20 ms, the controller told the data sheet's value; friction
0/10/20 % of the supply force; ISO 6358 critical ratio b = 0.528 / 0.3; supply 0.5 / 0.7 MPa),
plus the mass x supply corners and one plant with every factor at its bound.  Every plant runs
``--cycles`` extend/retract cycles twice, with the controller's own program and the plant's own
model scan by scan (``tools.closedloop``, what a lockstep bench run does, without the bus):

* open loop: the table's coordinates, switching at the scan;
* closed loop: compensation + learning from an untaught controller.

Per plant and mode it prints: the strokes until every later stroke is <= 0.05 m/s (the goal:
<= 10), the largest impact after that, and the largest impact during learning (the goal: none
above 0.3 m/s).  Exit status 1 if a goal is missed.  The figures are simulated impacts, not
timings: they do not depend on the machine's load (the wall time is printed for scale).
"""
from __future__ import annotations

import argparse
import dataclasses as dc
import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from firmware_sim.learning import LearnConfig  # noqa: E402
from firmware_sim.program import Coordinates  # noqa: E402
from plant.params import CylinderParams  # noqa: E402
from tools.closedloop import ClosedLoop, compensation_for  # noqa: E402
from tools.table import coordinates_for  # noqa: E402

GOAL, LIMIT, WITHIN = 0.05, 0.3, 10


def matrix(p0: CylinderParams) -> dict:
    force = p0.pm * p0.F1
    iso = dict(C1=2.8e-8, C2=2.6e-8)        # the paper's areas as ISO 6358 conductances
    return {
        "nominal": {},
        "mass -20 %": dict(m=p0.m * 0.8), "mass +20 %": dict(m=p0.m * 1.2),
        "dead time 5 ms": dict(tau_on=5e-3, tau_off=5e-3),
        "dead time 10 ms": dict(tau_on=10e-3, tau_off=10e-3),
        "dead time 20 ms": dict(tau_on=20e-3, tau_off=20e-3),
        "friction 10 %": dict(F0=0.1 * force), "friction 20 %": dict(F0=0.2 * force),
        "b 0.528 (ISO 6358)": dict(iso), "b 0.3 (ISO 6358)": dict(iso, b1=0.3, b2=0.3),
        "supply 0.5 MPa": dict(pm=0.5e6), "supply 0.7 MPa": dict(pm=0.7e6),
        "mass -20 %, 0.7 MPa": dict(m=p0.m * 0.8, pm=0.7e6),
        "mass +20 %, 0.5 MPa": dict(m=p0.m * 1.2, pm=0.5e6),
        "all at bounds": dict(iso, m=p0.m * 1.2, tau_on=20e-3, tau_off=20e-3, F0=0.2 * force,
                              b1=0.3, b2=0.3, pm=0.5e6),
    }


def figures(rs) -> tuple:
    v = [r.max_impact_m_s if r.reached else math.inf for r in rs]
    conv = next((i for i in range(len(v)) if all(x <= GOAL for x in v[i:])), None)
    after = max(v[conv:]) if conv is not None else math.nan
    return conv, after, max(v), sum(r.turned_back for r in rs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=8, help="extend/retract cycles per plant and mode (default 8)")
    ap.add_argument("--quick", action="store_true", help="4 cycles, the one-factor plants only")
    a = ap.parse_args(argv)
    cycles = 4 if a.quick else a.cycles
    p0 = CylinderParams()
    (e1, e2), (r1, r2), _ = coordinates_for(p0)
    table = Coordinates(e1, e2, r1, r2)
    plants = matrix(p0)
    if a.quick:
        plants = {k: v for k, v in plants.items() if "," not in k and k != "all at bounds"}
    print(f"table for the nominal cylinder: extend {e1 * 1e3:.3f}/{e2 * 1e3:.3f} mm, retract {r1 * 1e3:.3f}/"
          f"{r2 * 1e3:.3f} mm; 1 ms scan, 300 ms dwell, {cycles} cycles = {2 * cycles} strokes per run")
    print(f"goals: every stroke <= {GOAL} m/s after at most {WITHIN} strokes; none above {LIMIT} m/s\n")
    hdr = (f"{'plant':<22} | {'open loop: conv':>15} {'after':>7} {'max':>7} | "
           f"{'comp+learn: conv':>16} {'after':>7} {'max':>7} {'turn-backs':>10} | goals")
    print(hdr)
    print("-" * len(hdr))
    failed = []
    t0 = time.perf_counter()
    for name, kw in plants.items():
        p = dc.replace(p0, **kw).validate()
        ol = figures(ClosedLoop(p, table).run_cycles(cycles))
        cl = figures(ClosedLoop(p, table, compensation=compensation_for(p), learn=LearnConfig()).run_cycles(cycles))
        ok = cl[0] is not None and cl[0] <= WITHIN and cl[2] <= LIMIT
        if not ok:
            failed.append(name)
        fmt = lambda c: "never" if c is None else f"{c}"  # noqa: E731
        print(f"{name:<22} | {fmt(ol[0]):>15} {ol[1]:7.3f} {ol[2]:7.3f} | {fmt(cl[0]):>16} {cl[1]:7.3f} "
              f"{cl[2]:7.3f} {cl[3]:10d} | {'met' if ok else 'MISSED'}", flush=True)
    wall = time.perf_counter() - t0
    n = len(plants) * 2 * 2 * cycles
    print(f"\n{n} strokes simulated scan by scan in {wall:.1f} s wall ({wall / n * 1e3:.0f} ms per stroke; "
          "the impacts above do not depend on the machine)")
    if failed:
        print("goals missed on: " + ", ".join(failed))
        return 1
    print("goals met on every plant")
    return 0


if __name__ == "__main__":
    sys.exit(main())
