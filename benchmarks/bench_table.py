"""Wall time of the default switching-coordinate table grid, and the proof's share of it.

Run:  python benchmarks/bench_table.py [--quick] [--from-rest]

The default grid of ``pneumohil table generate``: stroke 200..500 mm step 50, mass 100..350 kg
step 50, supply 0.4..0.7 MPa step 0.1 (168 cylinders, both directions), for the default cycle
(300 ms dwell; ``--from-rest`` for strokes from rest), batched, with the proof between the
nodes (every node, cell centre and 10 random points per cell), against the same grid searched
one cylinder at a time with tools.optimize.critical_braking (from rest, no proof; measured on
a sample and scaled), side by side.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from tools.optimize import critical_braking  # noqa: E402
from tools.table import GridSpec, generate_table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a 2 x 2 x 2 grid")
    ap.add_argument("--from-rest", action="store_true", help="strokes from rest instead of the default cycle")
    args = ap.parse_args()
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
