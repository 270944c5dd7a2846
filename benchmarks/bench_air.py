"""The air bill of switching programs on independent 2/2 chamber valves against the cushioned drive.

Run:  python benchmarks/bench_air.py [--cases paper,paper-real] [--templates cutoff,expand]
                                     [--ladder 0.05,0.15,0.5] [--cycles 8] [--max-cycles 40]
                                     [--controllers open,compensating]
                                     [--holds CE,EE]

For each cylinder (the paper's; the ``paper-real`` preset) the air optimiser
(``pneumohil optimize --objective air``, tools.air) looks for the program that takes the least
supply air per cycle: every impact <= the rung's limit, the end positions held (20 % of the load,
at least 100 N, the piston no more than 0.1 mm off its stop through the dwell), a cycle no longer
than 1.15 x the cushioned drive's, robust to switching up to one scan plus the latency late.  The
cycle: 1 ms scan, 0.2 ms latency, 300 ms dwell, ``--cycles`` cycles from rest.  It prints side by
side, measured in this run: the cushioned drive (the same cylinder with 30 mm / 6 mm² cushions,
the 4/2 switched at the ends), the paper's 4/2 braking, and the program under the sampled
controller (what a lockstep bench runs), with the saving; the goals (the issue's) at the first
rung (0.05 m/s): at least 40 % less air than the cushioned drive on the paper's cylinder, 30 % on
``paper-real``.  Where a rung has no program it says which constraints bind; the next rungs say
how far the impact limit must be relaxed for one to exist, and what it would save there.  With
``--controllers open,compensating`` each rung is solved for both controllers side by side: the
open-loop one (switching at its scans, robust to up to one scan plus the latency late) and the
compensating one (a timestamped edge at every coordinate's predicted crossing, robust to 25 um
either way).  ``--holds`` names the holding states tried (default the optimiser's four pairs;
``--holds CE``: on trapped air at both ends only).  The speed-rule template ``cutoff-curve``
(``--templates cutoff-curve``, not among the defaults: three braking curves a pair of holds, a
minute or more each) is searched over the whole cycle under the sampled controller.  Exit status
1 if a goal is missed by every controller run.

The figures are simulated air and impacts, not timings: they do not depend on the machine's load
(the wall time and the machine floor are printed for scale).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from _floor import rk4_step_us  # noqa: E402

from plant import CylinderParams  # noqa: E402
from plant.presets import preset  # noqa: E402
from tools.air import AirSpec, Drive, optimize_air, run_drive, window_binds, window_check  # noqa: E402

GOALS = {"paper": 0.40, "paper-real": 0.30}
#: cases run beside the goals' own, with the goal they are read against and why they are not it
BESIDE = {"paper-heat": (0.40, "the paper's cylinder with wall heat, which the paper's model has not: not the "
                               "goal's case")}
#: plants that differ from the model the drive was made for: (what, parameter, factor)
OFF_NOMINAL = (("mass -10 %", "m", 0.9), ("mass +10 %", "m", 1.1), ("load -10 %", "P", 0.9),
               ("load +10 %", "P", 1.1), ("supply -5 %", "pm", 0.95), ("supply +5 %", "pm", 1.05))


def _checks(r, spec: AirSpec, limit: float) -> bool:
    """The chosen drive beyond what the optimiser held it to: over the whole late window (a grid
    and a search between its points, tools.air.window_check), over the cycles and over twice
    them and over AirSpec.max_cycles (all the sampled run runs on to), and on
    plants that differ from the model (OFF_NOMINAL, run on time over max_cycles). Prints them; returns whether
    the window check holds every constraint of the impact limit (the figure the goal needs)."""
    ruled = r.best.extend[0].has_rules or r.best.retract[0].has_rules
    ok = True
    for n in sorted({spec.cycles, 2 * spec.cycles, spec.max_cycles}) if ruled else ():
        t0 = time.perf_counter()
        w = window_check(r.best, spec, cycles=n)
        # every cycle run is held to every constraint; the periodic one at the end of the run-on
        # alone (the optimiser's: a drive runs on to at most max_cycles until it is periodic), so
        # a shorter run still drifting says "not periodic yet" and binds nothing
        every = window_binds(w, spec, r.max_cycle_time)
        binds = [b for b in every if b != "periodic"] if n < spec.max_cycles else every
        held = not binds
        ok = ok and held
        print(f"      window check, {n} cycles ({w['runs']} runs late by 0..1 scan, a grid and a search between, "
              f"{time.perf_counter() - t0:.0f} s): largest impact {w['largest_impact_m_s']:.4f} m/s "
              f"({w['worst_lateness_scans']:.3f} scan late), turn back {w['turn_back_mm']:.2f} mm, holding margin "
              f"{w['hold_margin_n']:+.0f} N, last change {w['cycle_drift_bar']} bar, to come "
              f"{w['drift_to_periodic_bar']} bar (periodic from cycle {w['periodic_from_cycle']}), "
              f"air <= {w['air_supply_nl_per_cycle']:.3f} NL"
              f" -> {'held' if held else 'NOT HELD: ' + ', '.join(binds)}"
              + (" (not periodic yet: run on, as the optimiser runs it)" if held and binds != every else ""))
    for what, key, k in OFF_NOMINAL:
        p = r.best.params.replace(**{key: getattr(r.best.params, key) * k})
        off = Drive(r.best.name, p, r.best.extend, r.best.retract, r.best.first)
        _, f = run_drive(off, spec, spec.max_cycles)
        print(f"      off nominal, {what:12}: {'arrived' if f['all_arrived'] else 'NOT ALL ARRIVED'}, largest impact "
              f"{f['largest_impact_m_s']} m/s, turn back {f['turn_back_mm']} mm, holding margin {f['hold_margin_n']:+} N, "
              f"{f['air_supply_nl_per_cycle']} NL/cycle (the last of {f['cycles']}: "
              f"{f['last_cycle_air_supply_nl']} NL, periodic from cycle {f['periodic_from_cycle']})")
    return ok


def _case(name: str) -> CylinderParams:
    return CylinderParams() if name == "paper" else preset(name)


def _row(label, f, cushioned):
    saved = 100.0 * (1.0 - f["air_supply_kg_per_cycle"] / cushioned["air_supply_kg_per_cycle"])
    imp = f.get("largest_impact_m_s")
    return (f"  {label:44} {f['air_supply_nl_per_cycle']:9.3f} {saved:+8.2f} % {f['cycle_time_s']:8.3f} "
            f"{imp if imp is not None else float('nan'):10.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="paper,paper-real")
    ap.add_argument("--templates", default=None, help="program templates (default: the optimiser's)")
    ap.add_argument("--ladder", default="0.05,0.15,0.5", help="impact limits to try, the first is the goal's")
    ap.add_argument("--cycles", type=int, default=8, help="cycles from rest the air is averaged over (a drive "
                    "that still drifts is run on to its periodic state, at most --max-cycles)")
    ap.add_argument("--max-cycles", type=int, default=40, help="cycles from rest a drive is run on to at most, and "
                    "the chosen drive checked over (default 40)")
    ap.add_argument("--controllers", default="open", help="open, compensating or both (comma-separated)")
    ap.add_argument("--holds", default=None, help="holding states to try, e.g. CE,EE (default: the optimiser's pairs)")
    args = ap.parse_args(argv)
    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not ctrls or any(c not in ("open", "compensating") for c in ctrls) or len(set(ctrls)) != len(ctrls):
        ap.error(f"--controllers: open, compensating or both, got {args.controllers!r}")
    templates = args.templates.split(",") if args.templates else None
    holds = [h.strip() for h in args.holds.split(",") if h.strip()] if args.holds else None
    try:
        ladder = [float(v) for v in args.ladder.split(",")]
    except ValueError:
        ap.error(f"--ladder must be impact limits in m/s, comma-separated, got {args.ladder!r}")
    if not all(0.001 <= v <= 2.0 for v in ladder):
        ap.error(f"--ladder: each limit within 0.001..2 m/s, got {args.ladder!r}")
    from plant.presets import preset_names
    bad = [c for c in args.cases.split(",") if c != "paper" and c not in preset_names()]
    if bad:
        ap.error(f"--cases: unknown {', '.join(bad)} (paper, or a preset: {', '.join(preset_names())})")
    if not 1 <= args.cycles <= 20:
        ap.error(f"--cycles must be within 1..20, got {args.cycles}")
    if not args.cycles <= args.max_cycles <= 200:
        ap.error(f"--max-cycles must be within --cycles ({args.cycles})..200, got {args.max_cycles}")
    print(f"machine floor: {rk4_step_us():.3f} us per RK4 step (one thread, now)")
    missed = {}
    for name in args.cases.split(","):
        p = _case(name)
        print(f"\n{name}: L={p.L * 1e3:g} mm, m={p.m:g} kg, pm={p.pm * 1e-6:g} MPa, P={p.P:g} N; "
              f"{args.cycles} cycles, 300 ms dwell, 1 ms scan + 0.2 ms latency")
        print(f"  {'drive':44} {'NL/cycle':>9} {'saved':>10} {'cycle s':>8} {'impact m/s':>10}")
        first = True
        for limit, ctrl in [(v, c) for v in ladder for c in ctrls]:
            t0 = time.perf_counter()
            windowed = True
            spec = AirSpec(cycles=args.cycles, max_cycles=args.max_cycles, max_impact=limit,
                           compensate=ctrl == "compensating")
            r = optimize_air(p, spec, templates=templates, holds=holds)
            wall = time.perf_counter() - t0
            if first:
                print(_row("cushioned (4/2 at the ends, 30 mm / 6 mm²)", r.baseline["cushioned"], r.baseline["cushioned"]))
                print(_row("position-switched braking (4/2)", r.baseline["4/2"], r.baseline["cushioned"]))
            label = f"2/2 program, {ctrl}, impacts <= {limit:g} m/s"
            if r.best is None:
                print(f"  {label:44} none ({r.evaluated} drives over the cycle, {wall:.0f} s): ")
                for k, v in r.templates.items():
                    rounds = "" if "state_rounds" not in v else \
                        f" [{v['state_rounds']} round(s), {'a fixed point' if v['fixed_point'] else 'no fixed point'}]"
                    print(f"      {k}: {v.get('none', v)}{rounds}")
            else:
                print(_row(f"{label}: {r.best.name}", r.figures, r.baseline["cushioned"])
                      + f"  ({r.evaluated} drives, {wall:.0f} s)")
                d = r.best.describe()
                print(f"      extend  {d['extend']['program']} at {d['extend']['coordinates_mm']} mm after a dwell, "
                      f"from rest at {d['extend']['first_stroke_coordinates_mm']} mm")
                print(f"      retract {d['retract']['program']} at {d['retract']['coordinates_mm']} mm; "
                      f"holding margin {r.figures['hold_margin_n']:+g} N, the last cycle's change "
                      f"{r.figures['cycle_drift_bar']} bar, to come {r.figures['drift_to_periodic_bar']} bar")
                print(f"      run over {r.figures['cycles']} cycles from rest, periodic from cycle "
                      f"{r.figures['periodic_from_cycle']}: its last cycle took "
                      f"{r.figures['last_cycle_air_supply_nl']} NL (the mean above: the first {spec.cycles})")
                print(f"      on the bench: {r.best.bench_command(spec, r.figures['cycles'])}")
                if r.search_impact is not None and r.search_impact < limit:
                    print(f"      the search held it to {r.search_impact:.4g} m/s at its four latenesses (lowered "
                          f"from {limit:g} where the whole window found more: the window rounds)")
                windowed = _checks(r, spec, limit)
            if limit == ladder[0] and name in GOALS:
                goal = GOALS[name]
                got = r.air_saved
                if got is not None and not windowed:
                    missed.setdefault(name, []).append(ctrl)
                    print(f"  GOAL MISSED: {100 * got:.1f} % less air, but the window check above finds a lateness "
                          f"where a constraint of {limit:g} m/s fails")
                elif got is None or got < goal:
                    missed.setdefault(name, []).append(ctrl)
                    print(f"  GOAL MISSED: at least {100 * goal:.0f} % less air with every impact <= {limit:g} m/s: "
                          + ("no program meets the constraints (above: what binds)" if got is None else
                             f"{100 * got:.1f} %, {100 * (goal - got):.1f} points short"))
                else:
                    print(f"  goal met: {100 * got:.1f} % >= {100 * goal:.0f} %")
            elif limit == ladder[0] and name in BESIDE:
                goal, why = BESIDE[name]
                got = r.air_saved
                print(f"  beside the goals ({why}): "
                      + ("no program meets the constraints" if got is None else
                         f"{100 * got:.1f} % less air, {'at or above' if got >= goal and windowed else 'short of'} "
                         f"the paper's cylinder's {100 * goal:.0f} %"
                         + ("" if windowed else " (the window check above fails)")))
            first = False
    return 1 if any(len(v) == len(ctrls) for v in missed.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
