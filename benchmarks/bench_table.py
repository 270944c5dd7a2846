"""Wall time of the default switching-coordinate table grid, and the proof's share of it.

Run:  python benchmarks/bench_table.py [--quick] [--from-rest]
      python benchmarks/bench_table.py --robust [--grid default|small] [--kernel dopri5|rk4]

The default grid of ``pneumohil table generate``: stroke 200..500 mm step 50, mass 100..350 kg
step 50, supply 0.4..0.7 MPa step 0.1 (168 cylinders, both directions), for the default cycle
(300 ms dwell; ``--from-rest`` for strokes from rest), batched, with the proof between the
nodes (every node, cell centre and 10 random points per cell), against the same grid searched
one cylinder at a time with tools.optimize.critical_braking (from rest, no proof; measured on
a sample and scaled), side by side.

``--robust``: the grid with a 16-corner uncertainty set (mass +-5 %, supply +-3 %, valve dead
times 0..4 ms energising and 0..6 ms releasing: 16 corners and the centre, 17 plants a grid
point), made side by side in one run in-process and on a ``LocalCluster`` of 1 and of 2 worker
processes (127.0.0.1 only), with the seconds a task took, whether the images are the same
bytes, and the machine floor (one RK4 step on one thread) before and after each figure.  Goal
for the default grid: under 5 minutes on this 2-core machine.  ``--grid small`` (3 x 2 x 2)
for a run that fits in a few minutes.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from tools.optimize import critical_braking  # noqa: E402
from tools.table import GridSpec, generate_table  # noqa: E402


#: the 16-corner set of --robust (tools.robust)
ROBUST_SET = dict(mass=(0.95, 1.05), pressure=(0.97, 1.03), tau_on=(0.0, 0.004), tau_off=(0.0, 0.006), samples=0)


def robust(grid: str, kernel: str) -> None:
    from _floor import rk4_step_us
    from firmware_sim.table import pack
    from tools.distribute import DaskEngine, InlineEngine
    from tools.robust import UncertaintySet
    unc = UncertaintySet(**ROBUST_SET)
    axes = (tuple(np.arange(200, 501, 50) * 1e-3), tuple(np.arange(100, 351, 50) * 1.0),
            tuple(np.round(np.arange(0.4, 0.71, 0.1), 2) * 1e6)) if grid == "default" else \
        ((0.2, 0.35, 0.5), (100.0, 350.0), (0.4e6, 0.7e6))
    spec = GridSpec(*axes, uncertainty=unc, method=kernel)
    generate_table(GridSpec((0.3,), (200.0,), (0.6e6,), method=kernel, proof_points=0))   # compiled first
    n = int(np.prod(spec.shape))
    print(f"robust table: grid {spec.shape} = {n} cylinders x {unc.count()} plants (16 corners + centre of "
          f"{ROBUST_SET}), kernel {kernel}, cycles with a 300 ms dwell, proof {spec.proof_points} points a cell")
    images = {}
    for name, make in (("in-process (numba threads)", lambda: InlineEngine()),
                       ("LocalCluster, 1 worker", lambda: DaskEngine("local", 1)),
                       ("LocalCluster, 2 workers", lambda: DaskEngine("local", 2))):
        f0 = rk4_step_us()
        t = time.perf_counter()
        with make() as eng:
            t_up = time.perf_counter() - t
            res = generate_table(spec, engine=eng)
            tasks = eng.tasks
            per_task = float(np.median(eng.task_seconds)) if eng.task_seconds else float("nan")
        dt = time.perf_counter() - t
        f1 = rk4_step_us()
        res.table.metadata["created"] = "-"
        images[name] = pack(res.table)
        print(f"  {name:<27}: {dt:7.1f} s ({t_up:.1f} s to start), {res.strokes} strokes, {tasks} tasks, "
              f"a task's work: median {per_task:.2f} s{' (on numba threads)' if 'in-process' in name else ' (one thread)'}; "
              f"floor {f0:.3f} / {f1:.3f} us per RK4 step before / after")
    first = next(iter(images.values()))
    print(f"  images the same bytes (creation time aside): {all(v == first for v in images.values())}")
    print(f"  promise: {res.table.metadata['promise']}; proof: {res.proof.summary()}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a 2 x 2 x 2 grid")
    ap.add_argument("--from-rest", action="store_true", help="strokes from rest instead of the default cycle")
    ap.add_argument("--robust", action="store_true", help="the grid with a 16-corner uncertainty set, in-process "
                                                          "and on LocalCluster with 1 and 2 workers")
    ap.add_argument("--grid", choices=("default", "small"), default="default", help="of --robust")
    ap.add_argument("--kernel", choices=("dopri5", "rk4"), default="dopri5", help="of --robust")
    args = ap.parse_args()
    if args.robust:
        robust(args.grid, args.kernel)
        return
    dwell = None if args.from_rest else 0.3
    if args.quick:
        spec = GridSpec((0.2, 0.5), (100.0, 350.0), (0.4e6, 0.7e6), dwell=dwell)
    else:
        spec = GridSpec(tuple(np.arange(200, 501, 50) * 1e-3), tuple(np.arange(100, 351, 50) * 1.0),
                        tuple(np.round(np.arange(0.4, 0.71, 0.1), 2) * 1e6), dwell=dwell)
    generate_table(GridSpec((0.3,), (200.0,), (0.6e6,)))   # compile the kernels first
    t = time.perf_counter()
    res = generate_table(spec)
    dt = time.perf_counter() - t
    n = int(np.prod(spec.shape))
    cyl = spec.cylinders()
    sample = cyl[:: max(1, len(cyl) // 6)][:6]
    t = time.perf_counter()
    for p in sample:
        for d in ("extend", "retract"):
            critical_braking(p, d)
    per = (time.perf_counter() - t) / len(sample)
    cycle = "from rest" if dwell is None else f"cycles with a {dwell * 1e3:g} ms dwell"
    print(f"table grid {spec.shape} = {n} cylinders x 2 directions, {cycle}: {dt:6.1f} s batched, "
          f"of which the proof {res.proof_seconds:.1f} s ({res.proof_seconds / dt:.0%}) "
          f"({res.strokes} strokes, {res.strokes / dt:.0f} strokes/s)")
    print(f"  proof: {res.proof.summary()}; cells lowered in {res.corrections} round(s)")
    print(f"  promise: {res.table.metadata['promise']}")
    print(f"  for comparison, the old work only (from rest, no proof) one cylinder at a time "
          f"(critical_braking, {len(sample)} sampled): {per:.2f} s per cylinder, ~{per * n:.0f} s for the grid")
    print(f"  fit of extend x1/L: rms {res.fit['rms_error']:.2e}, max {res.fit['max_error']:.2e}")


if __name__ == "__main__":
    main()
