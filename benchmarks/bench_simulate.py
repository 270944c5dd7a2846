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
* the wall time of a 100 x 100 (x1, x2) surface at L = 400 mm (goal: < 10 s);
* strokes of **distinct** cylinders (every stroke its own mass and supply pressure: nothing is
  shared, as in a table, a robust table or a product-line sweep): the fixed-step RK4 and the
  adaptive dopri5 kernel against a loop of solve_ivp (LSODA, events) at matched accuracy (the
  cheapest kernel setting at least as accurate as each solve_ivp tolerance; goal >= 100x), with
  the machine floor (one RK4 step on one thread) measured before and after.
  ``--distinct-only`` runs only this part.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from plant import CylinderParams, Solver, simulate_strokes  # noqa: E402
from plant.layout import M_STEPS  # noqa: E402
from plant.reference import reference_stroke  # noqa: E402
from tools.optimize import grid_surface  # noqa: E402


def matched(settings, e):
    """The fastest of ``settings`` ((rate, name, error) each) at least as accurate as ``e``, or None."""
    ok = [c for c in settings if c[2] <= e]
    return max(ok) if ok else None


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


def distinct_cylinders(quick: bool) -> None:
    """Distinct-cylinder throughput of the fixed and adaptive kernels against solve_ivp (LSODA)."""
    from _floor import rk4_step_us
    floor0 = rk4_step_us()
    rng = np.random.default_rng(1)
    n = 400 if quick else 2000
    n_ivp = 6 if quick else 20
    cyl = [CylinderParams(m=float(m), pm=float(pm)) for m, pm in zip(rng.uniform(150, 350, n), rng.uniform(0.5e6, 0.7e6, n))]
    x1 = rng.uniform(0.33, 0.37, n)      # the one-cylinder figures' coordinates: clear of the cliff,
    x2 = rng.uniform(0.375, 0.39, n)     # where a stroke's outcome does not flip between solvers
    sub = range(n_ivp)
    tight = np.array([reference_stroke(cyl[i], x1[i], x2[i], rtol=1e-11)["final_velocity"] for i in sub])
    ok = np.isfinite(tight)

    def err(v):
        return float(np.max(np.abs(np.asarray(v)[:n_ivp][ok] - tight[ok]) / tight[ok]))

    rows = {}
    for name, kw in [(f"RK4 h={h:.1e}", dict(solver=Solver(h=h))) for h in (1e-4, 2.5e-4, 6.3e-4)] + \
                    [(f"dopri5 rtol={r:.0e}", dict(solver=Solver("dopri5", rtol=r)))
                     for r in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10)]:
        simulate_strokes(cyl[:8], x1[:8], x2[:8], **kw)                 # compiled (or loaded) first
        b, dt = timed(simulate_strokes, cyl, x1, x2, **kw)
        rows[name] = (n / dt, err(b.final_velocity), float(np.mean(b.metrics[:, M_STEPS])))
    def loop(rtol, method, api):
        """The user's loop: one solve_ivp stroke after the other; (strokes/s, final velocities,
        strokes on which solve_ivp raised: its event location needs a sign change that LSODA's
        interpolant does not always give)."""
        t0 = time.perf_counter()
        v, failed = [], 0
        for i in sub:
            try:
                v.append(reference_stroke(cyl[i], x1[i], x2[i], rtol=rtol, method=method,
                                          rhs_api=api)["final_velocity"])
            except ValueError:
                v.append(np.nan)
                failed += 1
        return n_ivp / (time.perf_counter() - t0), np.array(v), failed

    ivp = {}
    for method in ("LSODA", "DOP853"):
        for rtol in (1e-5, 1e-6, 1e-7):
            rate, v, failed = loop(rtol, method, "compiled")
            rate_np, _, _ = loop(rtol, method, "numpy")
            good = ok & np.isfinite(v)
            e = float(np.max(np.abs(v[good] - tight[good]) / tight[good])) if good.any() else np.nan
            ivp[(method, rtol)] = (rate, rate_np, e, failed)
    floor1 = rk4_step_us()
    print(f"distinct cylinders: {n} strokes, each its own mass (150..350 kg) and supply (0.5..0.7 MPa), "
          f"braking in 330..370 / 375..390 mm; error: max relative error of the final velocity against "
          f"solve_ivp rtol=1e-11 on {int(ok.sum())} of them; machine floor {floor0:.3f} us per RK4 step on one "
          f"thread before, {floor1:.3f} after")
    for name, (rate, e, steps) in rows.items():
        print(f"  {name:<18}: {rate:9.1f} strokes/s, error {e:.1e}, {steps:7.0f} steps a stroke")
    for (method, rtol), (rate, rate_np, e, failed) in ivp.items():
        print(f"  solve_ivp {method} rtol={rtol:.0e} with events: {rate:6.1f} strokes/s (compiled rhs), "
              f"{rate_np:6.1f} strokes/s (numpy rhs() API), error {e:.1e}"
              + (f"; raised on {failed} of {n_ivp} strokes" if failed else ""))
    print("ratio at matched accuracy (the fastest kernel setting at least as accurate; goal >= 100x):")
    for (method, rtol), (rate, rate_np, e, _) in ivp.items():
        for kind in ("RK4", "dopri5"):
            best = matched([(r, nm, ee) for nm, (r, ee, _) in rows.items() if nm.startswith(kind)], e)
            if best is None:
                print(f"  solve_ivp {method} rtol={rtol:.0e} (error {e:.1e}): no {kind} setting above is that accurate")
                continue
            r, nm, ee = best
            print(f"  solve_ivp {method} rtol={rtol:.0e} (error {e:.1e}) vs {nm} (error {ee:.1e}): {r / rate:7.1f}x against "
                  f"the compiled rhs, {r / rate_np:7.1f}x against the numpy API")


#: dopri5's tolerances near the cliff: a grid finer than decades, so that a match does not jump
#: a decade on the last digit of one error
NEAR_CLIFF_RTOLS = (1e-6, 5e-7, 3e-7, 2e-7, 1e-7, 5e-8, 1e-8)


def near_cliff(quick: bool) -> None:
    """Distinct cylinders braking near the cliff to the end (issue 20's strokes: where tables
    live): each cylinder's own cliff found first, then each braking a few millimetres late of it
    with the braking end at the stroke's end; the kernels against a loop of solve_ivp (LSODA,
    events) at matched accuracy, measured side by side in this run.

    Matched: the fastest kernel setting whose largest error on the strokes the loop got through
    is at most the loop's (and, with a margin, at most half of it); each kernel's largest error
    over the whole sample (the loop has no answer on the strokes it raised on) beside it."""
    from _floor import rk4_step_us

    from tools import cliff
    floor0 = rk4_step_us()
    rng = np.random.default_rng(2)
    n = 400 if quick else 2000
    n_ivp = 12 if quick else 200
    half = n // 2
    cyl = [CylinderParams(L=float(L), m=float(m), pm=float(pm))
           for L, m, pm in zip(rng.uniform(0.3, 0.5, n), rng.uniform(250, 350, n), rng.uniform(0.4e6, 0.7e6, n))]
    dirs = (("extend", slice(0, half)), ("retract", slice(half, n)))

    def search(P, X1, X2, d, Y0, opts, k):
        return simulate_strokes(P, X1, X2, d, solver=Solver("dopri5", rtol=1e-9),
                                options=opts.but(turn_back=0.0, impacts_only=False), y0=Y0)

    x1, x2, t_cliff = np.empty(n), np.empty(n), time.perf_counter()
    late = rng.uniform(0.05e-3, 3e-3, n)     # late of the cliff (less braking): the piston arrives
    for direction, sl in dirs:
        d = cliff.Braking(cyl[sl], direction)
        c = cliff.search(d, cliff.Strokes(search), target_velocity=0.03, resolution=1e-5, target=False)
        x1[sl] = d.x1(c.u_crit - late[sl])
        x2[sl] = d.far
    t_cliff = time.perf_counter() - t_cliff
    # the accuracy sample: the first n_ivp / 2 strokes of each direction
    sub = [i for _, sl in dirs for i in range(sl.start, sl.start + n_ivp // 2)]

    def ref(i, **kw):
        return reference_stroke(cyl[i], x1[i], x2[i], "extend" if i < half else "retract", **kw)["final_velocity"]

    tight = np.array([ref(i, rtol=1e-11) for i in sub])
    ok = np.isfinite(tight)

    def err(v, mask):
        """(the largest, the second largest) absolute error of the final velocity [m/s] over the
        sample's strokes in ``mask``"""
        a = np.sort(np.abs(np.asarray(v)[mask] - tight[mask]))
        return float(a[-1]), float(a[-2])

    def run(kw):
        out = np.empty(n)
        steps = 0.0
        t = 0.0
        for direction, sl in dirs:
            simulate_strokes(cyl[sl][:4], x1[sl][:4], x2[sl][:4], direction, **kw)     # compiled (or loaded) first
            b, dt = timed(simulate_strokes, cyl[sl], x1[sl], x2[sl], direction, **kw)
            out[sl] = b.final_velocity
            steps += float(np.sum(b.metrics[:, M_STEPS]))
            t += dt
        return n / t, out, steps / n

    import numba
    threads = numba.get_num_threads()
    settings = [(f"RK4 h={h:.1e}", dict(solver=Solver(h=h))) for h in (1e-4, 2.5e-4, 1e-3)] + \
               [(f"dopri5 rtol={r:.0e}", dict(solver=Solver("dopri5", rtol=r))) for r in NEAR_CLIFF_RTOLS]
    two_r = {name: [] for name, _ in settings}
    one_r = {name: [] for name, _ in settings}
    rows = {}
    floors = [floor0]

    def timing_round():
        """Every kernel setting on all threads and on one (the loop has one): one round of the
        timings, interleaved with the loop's so that a slow minute of this VM falls on both."""
        for name, kw in settings:
            r2, v, steps = run(kw)
            rows.setdefault(name, (r2, v, steps))
            two_r[name].append(r2)
            numba.set_num_threads(1)
            try:
                one_r[name].append(run(kw)[0])
            finally:
                numba.set_num_threads(threads)
        floors.append(rk4_step_us())

    timing_round()
    ivp = {}
    for rtol in (1e-5, 1e-6, 1e-7):
        v, each = [], []
        for i in sub:
            t0 = time.perf_counter()
            try:
                v.append(ref(i, rtol=rtol, method="LSODA", rebound=False))   # the least a loop does
            except ValueError:          # its event location needs a sign change its interpolant lacks
                v.append(np.nan)
            each.append(time.perf_counter() - t0)
        ivp[rtol] = (len(sub) / sum(each), 1.0 / float(np.median(each)), np.array(v))
        timing_round()
    # each kernel's rate: the median of its rounds (before the loop and after each tolerance's)
    one = {name: float(np.median(r)) for name, r in one_r.items()}
    rows = {name: (float(np.median(two_r[name])), v, steps) for name, (_, v, steps) in rows.items()}
    floor1 = floors[-1]
    print(f"near the cliff: {n} distinct cylinders (L 300..500 mm, m 250..350 kg, pm 0.4..0.7 MPa), half extending, "
          f"half retracting, each braking 0.05..3 mm late of its own cliff (found in {t_cliff:.1f} s) to the end of "
          f"the stroke; error: the largest (second largest) absolute error of the final velocity against solve_ivp "
          f"rtol=1e-11 on all {int(ok.sum())} of the sample, and on those the loop got through (for the ratios); "
          f"the kernels' rates: the median of {len(floors) - 1} rounds, one before the loop and one after each of "
          f"its tolerances; machine floor {floor0:.3f} us per RK4 step on one thread before, "
          f"{', '.join(f'{f:.3f}' for f in floors[1:])} after each round")
    for name in two_r:
        print(f"  {name:<18} rounds: {' '.join(f'{r:8.1f}' for r in two_r[name])} on {threads} threads; "
              f"{' '.join(f'{r:8.1f}' for r in one_r[name])} on one")
    for name, (rate, v, steps) in rows.items():
        e1, e2 = err(v[sub], ok)
        lost = int(np.sum(~np.isfinite(v)))
        print(f"  {name:<18}: {rate:9.1f} strokes/s on {threads} threads, {one[name]:9.1f} on one, error {e1:.1e} "
              f"({e2:.1e}) m/s on all, {steps:6.0f} steps a stroke"
              + (f", {lost} not arrived" if lost else ""))
    for rtol, (rate, med, v) in ivp.items():
        good = ok & np.isfinite(v)
        e1, e2 = err(v, good)
        failed = len(sub) - int(good.sum())
        print(f"  solve_ivp LSODA rtol={rtol:.0e} with events (compiled rhs): {rate:6.1f} strokes/s over the loop, "
              f"{med:6.1f} at its median stroke, error {e1:.1e} ({e2:.1e}) m/s"
              + (f"; raised on {failed} of {len(sub)} strokes (not in its error)" if failed else ""))
    print("ratio at matched accuracy (the fastest kernel setting whose largest error, on the strokes the loop got "
          "through, is at most the loop's; 'margin 2': at most half of it; goal >= 100x), against the loop's rate and "
          f"against its median stroke, the kernels on one thread (like for like: the loop has one) and on {threads}:")
    for rtol, (rate, med, v) in ivp.items():
        good = ok & np.isfinite(v)
        e = err(v, good)[0]
        for kind in ("RK4", "dopri5"):
            for margin in (1.0, 2.0):
                cand = [(one[nm], nm, err(kv[sub], good)[0]) for nm, (r, kv, _) in rows.items() if nm.startswith(kind)]
                best = matched(cand, e / margin)
                tag = f"LSODA rtol={rtol:.0e} (error {e:.1e}){', margin 2' if margin > 1 else ''}"
                if best is None:
                    print(f"  {tag}: no {kind} setting above is that accurate")
                    continue
                r1, nm, ee = best
                r = rows[nm][0]
                print(f"  {tag} vs {nm} (error {ee:.1e}; {err(rows[nm][1][sub], ok)[0]:.1e} on all): "
                      f"one thread {r1 / rate:7.1f}x the loop, {r1 / med:7.1f}x its median stroke; on {threads} "
                      f"threads {r / rate:7.1f}x, {r / med:7.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    ap.add_argument("--distinct-only", action="store_true",
                    help="only distinct-cylinder throughput: fixed and adaptive kernels against solve_ivp (LSODA)")
    ap.add_argument("--effects-only", action="store_true",
                    help="only the throughput with every real-hardware effect on beside the paper model")
    ap.add_argument("--near-cliff", action="store_true",
                    help="only distinct cylinders braking near their cliff to the end against solve_ivp (LSODA)")
    args = ap.parse_args()
    p = CylinderParams()
    rng = np.random.default_rng(0)
    n_batch = 400 if args.quick else 4000
    n_ivp = 5 if args.quick else 30
    x1 = rng.uniform(0.33, 0.37, n_batch)
    x2 = rng.uniform(0.375, 0.39, n_batch)
    if args.distinct_only:
        distinct_cylinders(args.quick)
        return
    if args.near_cliff:
        near_cliff(args.quick)
        return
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
        err = rel_err(simulate_strokes(p, x1[:n_ivp], x2[:n_ivp], solver=Solver(h=h)).final_velocity)
        simulate_strokes(p, x1[:32], x2[:32], solver=Solver(h=h))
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
    distinct_cylinders(args.quick)
    near_cliff(args.quick)


if __name__ == "__main__":
    main()
