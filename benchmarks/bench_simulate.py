"""Simulator throughput: batched RK4 against a loop of scipy solve_ivp, and the (x1, x2) surface.

Run:  python benchmarks/bench_simulate.py [--quick]

Prints, measured side by side in this run:
* the error of each solver against a tight solve_ivp (rtol 1e-11) on the same strokes, so that
  the comparison is made at the same accuracy;
* strokes per second of the batched simulator (with and without the shared acceleration
  prefix) and of the solve_ivp loop, and their ratio (goal: >= 100);
* the wall time of a 100 x 100 (x1, x2) surface at L = 400 mm (goal: < 10 s).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from plant import CylinderParams, simulate_strokes  # noqa: E402
from plant.reference import reference_stroke  # noqa: E402
from tools.optimize import grid_surface  # noqa: E402


def timed(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = ap.parse_args()
    p = CylinderParams()
    rng = np.random.default_rng(0)
    n_batch = 400 if args.quick else 4000
    n_ivp = 5 if args.quick else 30
    x1 = rng.uniform(0.33, 0.37, n_batch)
    x2 = rng.uniform(0.375, 0.39, n_batch)

    # warm the compiled kernels (numba) so that compile time is not counted
    simulate_strokes(p, x1[:32], x2[:32])
    simulate_strokes([p.replace() for _ in range(32)], x1[:32], x2[:32])

    # -- accuracy on the same strokes ------------------------------------------------------------
    sub = range(n_ivp)
    tight = [reference_stroke(p, x1[i], x2[i], rtol=1e-11)["final_velocity"] for i in sub]
    rk = simulate_strokes(p, x1[:n_ivp], x2[:n_ivp]).final_velocity
    err_rk = np.max(np.abs(rk - tight) / np.array(tight))
    ivp_rates = {}
    for rtol in (1e-6, 1e-7, 1e-8):
        t0 = time.perf_counter()
        v = [reference_stroke(p, x1[i], x2[i], rtol=rtol)["final_velocity"] for i in sub]
        dt = time.perf_counter() - t0
        ivp_rates[rtol] = (n_ivp / dt, np.max(np.abs(np.array(v) - tight) / np.array(tight)))

    # -- throughput --------------------------------------------------------------------------------
    b, t_shared = timed(simulate_strokes, p, x1, x2)
    distinct = [p.replace() for _ in range(n_batch)]  # distinct objects: no shared prefix
    _, t_plain = timed(simulate_strokes, distinct, x1, x2)
    rate_shared = n_batch / t_shared
    rate_plain = n_batch / t_plain

    print("simulator throughput (RK4, h = 1e-4 s, in-step switching)")
    print(f"  max relative error of final velocity vs solve_ivp rtol=1e-11: RK4 {err_rk:.1e}")
    for rtol, (rate, err) in ivp_rates.items():
        print(f"  solve_ivp DOP853 rtol={rtol:.0e}: {rate:8.1f} strokes/s, max rel. error {err:.1e}")
    print(f"  batched RK4, {n_batch} strokes, shared prefix: {rate_shared:8.1f} strokes/s")
    print(f"  batched RK4, {n_batch} strokes, no sharing   : {rate_plain:8.1f} strokes/s")
    # same accuracy: the loosest solve_ivp setting that is at least as accurate as RK4
    ok = [r for r in ivp_rates if ivp_rates[r][1] <= err_rk]
    fair = max(ok) if ok else min(ivp_rates)
    ivp_rate = ivp_rates[fair][0]
    t0 = time.perf_counter()
    for i in sub:
        reference_stroke(p, x1[i], x2[i], rtol=fair, rhs_api="numpy")
    ivp_np = n_ivp / (time.perf_counter() - t0)
    print(f"  solve_ivp DOP853 rtol={fair:.0e} through the numpy rhs() API: {ivp_np:8.1f} strokes/s")
    print(f"  ratio vs solve_ivp rtol={fair:.0e}, compiled rhs: shared {rate_shared / ivp_rate:6.1f}x, "
          f"no sharing {rate_plain / ivp_rate:6.1f}x   (goal >= 100x)")
    print(f"  ratio vs solve_ivp rtol={fair:.0e}, numpy rhs  : shared {rate_shared / ivp_np:6.1f}x, "
          f"no sharing {rate_plain / ivp_np:6.1f}x")

    # -- the surface -------------------------------------------------------------------------------
    n = 30 if args.quick else 100
    xs = np.linspace(0.2, 0.39, n)
    for h in (1e-4, 2.5e-4):
        g, dt = timed(grid_surface, p, xs, xs, h=h)
        if h == 1e-4:
            ref = g.final_velocity
        dv = np.nanmax(np.abs(g.final_velocity - ref))
        print(f"surface {n}x{n} (x1, x2 in 200..390 mm, {int(g.feasible.sum())} feasible strokes), "
              f"h={h:.1e} s: {dt:6.2f} s wall (goal < 10 s); max |dv| vs h=1e-4: {dv:.1e} m/s")


if __name__ == "__main__":
    main()
