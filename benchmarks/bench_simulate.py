"""Simulator throughput: batched RK4 against a loop of scipy solve_ivp, and the (x1, x2) surface.

Run:  python benchmarks/bench_simulate.py [--quick]

Prints, measured side by side in this run:
* the error of each solver setting against a tight solve_ivp (rtol 1e-11) on the same strokes:
  RK4 at nine steps from 0.1 to 4 ms (five a decade), solve_ivp (DOP853, events) at three
  tolerances;
* strokes per second of each (the batched simulator with and without shared work; solve_ivp
  calling the compiled right-hand side and through the public numpy ``rhs()``), and the ratio
  at the same accuracy: each solve_ivp tolerance against the largest RK4 step that is at least
  as accurate (goal: >= 100);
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


#: every effect of a real plant on: ISO 6358 lines with b = 0.3, ~10 % seal friction, wall heat,
#: a valve with dead times and spool travel, cushions at both ends
EFFECTS = dict(C1=2.8e-8, C2=2.6e-8, b1=0.3, b2=0.3, F0=150.0, fc=200e-6, Fs_ratio=1.4, cv=300.0,
               alpha=30.0, Tw=300.0, tau_on=0.012, tau_off=0.018, t_open=0.004, lc1=0.03, lc2=0.03,
               fc1=6e-6, fc2=6e-6)


def effects(p, x1, x2) -> None:
    """Throughput with every effect on beside the paper model, side by side in one run (goal:
    at most 1.5x slower).  The kernel's cost is the figure for distinct cylinders (nothing
    shared); the one-cylinder figure shows what a user of one cylinder sees."""
    pe = p.replace(**EFFECTS)
    for q in (p, pe):
        simulate_strokes([q.replace() for _ in range(32)], x1[:32], x2[:32])
    rows = {}
    for name, q in (("paper", p), ("every effect", pe)):
        _, t_one = timed(simulate_strokes, q, x1, x2)
        _, t_dist = timed(simulate_strokes, [q.replace() for _ in range(len(x1))], x1, x2)
        rows[name] = (len(x1) / t_one, len(x1) / t_dist)
    print(f"real-plant effects ({', '.join(f'{k}={v:g}' for k, v in EFFECTS.items())}), {len(x1)} strokes, h=1e-4 s:")
    for name, (one, dist) in rows.items():
        print(f"  {name:<12}: one cylinder {one:8.1f} strokes/s, distinct cylinders {dist:8.1f} strokes/s")
    (p1, d1), (p2, d2) = rows["paper"], rows["every effect"]
    print(f"  slowdown with every effect on: distinct cylinders {d1 / d2:.2f}x (goal <= 1.5x), "
          f"one cylinder {p1 / p2:.2f}x (a timed valve, cushions and friction turn the shared phases off)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    ap.add_argument("--effects-only", action="store_true",
                    help="only the throughput with every real-hardware effect on beside the paper model")
    args = ap.parse_args()
    p = CylinderParams()
    rng = np.random.default_rng(0)
    n_batch = 400 if args.quick else 4000
    n_ivp = 5 if args.quick else 30
    x1 = rng.uniform(0.33, 0.37, n_batch)
    x2 = rng.uniform(0.375, 0.39, n_batch)
    effects(p, x1, x2)
    if args.effects_only:
        return

    # warm the compiled kernels (numba) so that compile time is not counted
    simulate_strokes(p, x1[:32], x2[:32])
    simulate_strokes([p.replace() for _ in range(32)], x1[:32], x2[:32])

    # -- accuracy on the same strokes ------------------------------------------------------------
    sub = range(n_ivp)
    tight = np.array([reference_stroke(p, x1[i], x2[i], rtol=1e-11)["final_velocity"] for i in sub])

    def rel_err(v):
        return float(np.max(np.abs(np.asarray(v) - tight) / tight))

    rk = {}
    for h in (1e-4, 1.6e-4, 2.5e-4, 4e-4, 6.3e-4, 1e-3, 1.6e-3, 2.5e-3, 4e-3):   # five a decade
        err = rel_err(simulate_strokes(p, x1[:n_ivp], x2[:n_ivp], h=h).final_velocity)
        simulate_strokes(p, x1[:32], x2[:32], h=h)
        _, dt = timed(simulate_strokes, p, x1, x2, h=h)
        rk[h] = (n_batch / dt, err)
    distinct = [p.replace() for _ in range(n_batch)]  # distinct objects: no shared prefix
    _, t_plain = timed(simulate_strokes, distinct, x1, x2)
    ivp = {}
    for rtol in (1e-5, 1e-6, 1e-7):
        t0 = time.perf_counter()
        v = [reference_stroke(p, x1[i], x2[i], rtol=rtol)["final_velocity"] for i in sub]
        rate = n_ivp / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for i in sub:
            reference_stroke(p, x1[i], x2[i], rtol=rtol, rhs_api="numpy")
        ivp[rtol] = (rate, n_ivp / (time.perf_counter() - t0), rel_err(v))

    print(f"simulator throughput: {n_batch} strokes of one cylinder, braking in 330..370 / 375..390 mm;")
    print(f"max relative error of the final velocity against solve_ivp rtol=1e-11 on {n_ivp} of them")
    for h, (rate, err) in rk.items():
        print(f"  batched RK4 h={h:.1e} s (in-step switching, shared prefix): {rate:8.1f} strokes/s, "
              f"error {err:.1e}")
    print(f"  batched RK4 h=1.0e-04 s, every stroke its own cylinder (no sharing): {n_batch / t_plain:8.1f} strokes/s")
    for rtol, (rate, rate_np, err) in ivp.items():
        print(f"  solve_ivp DOP853 rtol={rtol:.0e} with events: {rate:6.1f} strokes/s (compiled rhs), "
              f"{rate_np:6.1f} strokes/s (numpy rhs() API), error {err:.1e}")
    print("ratio at the same accuracy (the largest RK4 step at least as accurate as solve_ivp; goal >= 100x):")
    for rtol, (rate, rate_np, err) in ivp.items():
        ok = [h for h, (_, e) in rk.items() if e <= err]
        if not ok:
            print(f"  solve_ivp rtol={rtol:.0e} (error {err:.1e}): no RK4 step above is that accurate")
            continue
        h = max(ok)
        r = rk[h][0]
        print(f"  solve_ivp rtol={rtol:.0e} (error {err:.1e}) vs RK4 h={h:.1e} (error {rk[h][1]:.1e}): "
              f"{r / rate:6.1f}x against the compiled rhs, {r / rate_np:6.1f}x against the numpy API")
    r4 = rk[1e-4][0]
    print(f"  at the default step h=1e-4 against rtol=1e-6: {r4 / ivp[1e-6][0]:6.1f}x (compiled rhs), "
          f"{r4 / ivp[1e-6][1]:6.1f}x (numpy API)")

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
