"""The realtime bench over CANopen beside the DBC profile's, in one run, alternating.

Run:  python benchmarks/bench_canopen.py [--runs 3] [--cycles 1]

Each run is ``pneumohil bench --clock realtime`` on a private host-local bus, once with
``--profile dbc`` and once with ``--profile canopen``, the two alternating so that the machine's
load falls on both alike.  Per profile it prints every stroke's arrival and largest impact, the
reaction latency (from the frame that crossed the braking start to the valve frame that answered
it, tools.report), the controller's overruns and largest lateness, and the wire's load.  The
machine floor (one RK4 step, benchmarks/_floor.py) is printed beside them: the figures move with
it.  Exit status 1 if a run does not complete.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import dbc  # noqa: E402
from _floor import rk4_step_us  # noqa: E402
from tools.bench import Scenario, run_bench  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--cycles", type=int, default=1)
    args = p.parse_args(argv)
    floor = rk4_step_us()
    rows = {"dbc": [], "canopen": []}
    ok = True
    for i in range(args.runs):
        for k, profile in enumerate(rows):
            sc = Scenario(clock="realtime", cycles=args.cycles, timeout=120.0, profile=profile,
                          bus=dbc.private_bus_config(os.getpid() + 31 * i + 7 * k))
            t = time.monotonic()
            rep = run_bench(sc).report
            ok &= rep["outcome"] == "completed"
            rows[profile].append((rep, time.monotonic() - t))
    print(f"machine floor: {floor:.2f} us per RK4 step (one thread)")
    print(f"{'profile':8} {'run':>3} {'outcome':10} {'arrive m/s (per stroke)':28} {'max m/s':>8} "
          f"{'react ms p50/max':>17} {'overruns':>8} {'lateness ms':>11} {'load %':>7}")
    for profile, runs in rows.items():
        lat = []
        for j, (rep, wall) in enumerate(runs):
            s = rep["strokes"]
            react = [x["reaction_latency_ms"] for x in s if x.get("reaction_latency_ms") is not None]
            lat += react
            load = (rep["wire"].get("canopen") or rep["wire"])["bus_load_percent"]
            arrive = " ".join(f"{x['impact_velocity_m_s']:.4f}" for x in s)
            print(f"{profile:8} {j:3d} {rep['outcome']:10} {arrive:28} "
                  f"{max((x['max_impact_m_s'] for x in s), default=float('nan')):8.4f} "
                  f"{(statistics.median(react) if react else float('nan')):8.3f}/{max(react, default=float('nan')):<8.3f}"
                  f"{rep['scan'].get('overruns', 0):8d} {rep['scan'].get('max_lateness_ms') or 0:11.3f} {load:7.1f}")
        if lat:
            print(f"{profile:8} reaction latency over {len(lat)} strokes: median {statistics.median(lat):.3f} ms, "
                  f"max {max(lat):.3f} ms")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
