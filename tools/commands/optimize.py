"""``pneumohil optimize``: braking coordinates by Nelder–Mead, exhaustive grid or the critical
one-dimensional search (braking to the end of the stroke)."""
from __future__ import annotations

import numpy as np

from tools.optimize import METHODS, critical_braking, grid_surface, nelder_mead

from dbc.errors import ParameterError
from dbc.options import arg_number, arg_whole, check_output

from .common import (PLOT_SUFFIXES, add_param_options, announce, params_from_args, parse_range, print_json,
                     progress_bar)

#: the most stroke-steps (strokes x t_max / step, an upper bound: strokes end at arrival) one
#: optimisation may take; the default 100 x 100 grid is 2e8 (about 5 s here)
MAX_BATCH_STEPS = 2e9
#: the most evaluations Nelder-Mead makes (its maxiter is 200, two evaluations an iteration at most)
NM_EVALUATIONS = 400
#: the critical search: a 64-point scan and two 16-way sections to 10 um and 1 um (~200)
CRITICAL_STROKES = 300

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("optimize", help="find braking coordinates",
                       description="Find braking coordinates (mm) for a cylinder.")
    p.add_argument("--objective", choices=("coordinates", "air"), default="coordinates",
                   help="coordinates (default): braking coordinates of the 4/2 by --method; air: the switching "
                        "program on independent 2/2 chamber valves that takes the least supply air per cycle "
                        "(docs/air.md)")
    p.add_argument("--method", dest="opt_method", choices=tuple(METHODS), default=None,
                   help="coordinates: critical (default), nelder-mead or grid")
    p.add_argument("--direction", choices=("extend", "retract"), default="extend")
    p.add_argument("--target-velocity", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=None, metavar="M/S",
                   help="critical: requested final velocity (default 0.03)")
    p.add_argument("--x0", default=None, metavar="X1,X2", help="nelder-mead: start [mm] (default 355,385)")
    p.add_argument("--x1-range", default=None, metavar="START:STOP:STEP",
                   help="grid: braking starts [mm] (or a comma list; default 100 values over the far half)")
    p.add_argument("--x2-range", default=None, metavar="START:STOP:STEP", help="grid: braking ends [mm]")
    a = p.add_argument_group("--objective air")
    a.add_argument("--templates", metavar="NAMES", help="program templates, comma-separated (plant.program.TEMPLATES; "
                                                        "default: those the cylinder's cushions and valves suit)")
    a.add_argument("--holds", metavar="STATES", help="holding states to try, as for the extend stroke's end "
                                                     "(e.g. CE,SE,EE; default: CE/SE at the extend end, CE/EE at the "
                                                     "retract end; a speed-rule template: CE at both)")
    a.add_argument("--max-impact", type=arg_number(0.001, 2.0, "m/s"), metavar="M/S",
                   help="every impact at most this (default 0.05)")
    a.add_argument("--search-impact", type=arg_number(1e-4, 2.0, "m/s"), metavar="M/S",
                   help="the impact the search holds its drives to at its four latenesses, at most --max-impact "
                        "(default --max-impact, lowered by the optimiser itself where the whole late window finds "
                        "more); the answer is held to --max-impact")
    a.add_argument("--turn-back-margin", type=arg_number(0.5, 1.0), metavar="F",
                   help="the search holds its drives to this fraction of the 1 mm turn back (default 1; below "
                        "1 the least-air drive does not sit on the bound's edge, where the whole late window finds "
                        "more than four latenesses); the answer is held to 1 mm")
    a.add_argument("--impact-margin", type=arg_number(0.5, 1.0), metavar="F",
                   help="where --search-impact is not given, the search holds its drives to this fraction of "
                        "--max-impact (default 1)")
    a.add_argument("--max-cycle-time", type=arg_number(0.0, 600.0, "s", lo_open=True), metavar="S",
                   help="cycle time bound (default 1.15 x the cushioned drive's)")
    a.add_argument("--hold-margin", type=arg_number(0.0, 1e6, "N"), metavar="N",
                   help="holding force beyond the load at each end (default 20 %% of the load, at least 100 N)")
    a.add_argument("--cycles", type=arg_whole(1, 20), metavar="N",
                   help="cycles, the first from rest (default 8), over which the air and the cycle time are "
                        "averaged; a drive that still drifts then is run on, cycle by cycle, until its chambers are "
                        "within 0.01 bar of its periodic state (--max-cycles; not checked over one cycle)")
    a.add_argument("--max-cycles", type=arg_whole(1, 200), metavar="N",
                   help="cycles from rest a drive is run on to at most (default 40; every one held to the "
                        "constraints); one still drifting then binds as not periodic; = --cycles: no run-on")
    a.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), metavar="MS", help="dwell at each end (default 300)")
    a.add_argument("--scan-period", type=arg_number(0.01, 100.0, "ms"), metavar="MS", help="controller scan (default 1)")
    a.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), metavar="MS", help="scan to valve (default 0.2)")
    a.add_argument("--compensate", action="store_const", const=True, default=None,
                   help="the controller compensates (timestamped edges at every coordinate, as firmware "
                        "--compensate): the strokes held robust to its residual instead of a scan's lateness")
    a.add_argument("--crossover", type=arg_number(0.0, 1000.0, "mm²"), metavar="MM2",
                   help="give the 2/2 valves a cross-over valve of this area (the crossover template)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png", help="grid: the surface; critical: the curve; air: the trade-off "
                                                      "of air against cycle time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_param_options(p, integration=("step", "t_max"))     # RK4 at --step
    p.set_defaults(func=_do_optimize)


def _budget(strokes: int, t_max: float, step: float, what: str) -> None:
    steps = strokes * t_max / step
    if steps > MAX_BATCH_STEPS:
        raise ParameterError(f"{what}: {strokes} strokes of up to {t_max:g} s at a {step * 1e3:g} ms step is up to "
                             f"{steps:.3g} integration steps, more than {MAX_BATCH_STEPS:.3g}: use fewer points, "
                             "a larger --step or a shorter --t-max")
    announce(f"{what}: {strokes} strokes (at most {steps:.3g} integration steps)")


#: the options that belong to one method only (any other method refuses them by name)
_METHOD_OPTIONS = {"x0": ("--x0", "nelder-mead"), "x1_range": ("--x1-range", "grid"),
                   "x2_range": ("--x2-range", "grid"), "target_velocity": ("--target-velocity", "critical"),
                   "plot": ("--plot", "grid or critical")}

#: every key of optimize's JSON, whatever the method (null where the method has no such value)
KEYS = ("method", "direction", "x1_mm", "x2_mm", "final_velocity_m_s", "rebound_mm", "stroke_time_s",
        "x1_over_l", "x_critical_mm", "margin_mm", "target_velocity_m_s", "strokes", "converged", "points",
        "reached", "zones", "surface")


#: the options of --objective air (the coordinates objective refuses them by name)
_AIR_OPTIONS = {"templates": "--templates", "holds": "--holds", "max_impact": "--max-impact",
                "search_impact": "--search-impact", "impact_margin": "--impact-margin",
                "turn_back_margin": "--turn-back-margin",
                "max_cycle_time": "--max-cycle-time", "hold_margin": "--hold-margin", "cycles": "--cycles",
                "max_cycles": "--max-cycles",
                "dwell": "--dwell", "scan_period": "--scan-period", "latency": "--latency",
                "crossover": "--crossover", "compensate": "--compensate"}


def _do_optimize(args) -> int:
    if args.objective == "air":
        from .air import do_air
        return do_air(args)
    for attr, flag in _AIR_OPTIONS.items():
        if getattr(args, attr) is not None:
            raise ParameterError(f"{flag} is an option of --objective air")
    args.opt_method = args.opt_method or "critical"
    for attr, (flag, methods) in _METHOD_OPTIONS.items():
        if getattr(args, attr) is not None and args.opt_method not in methods.split(" or "):
            raise ParameterError(f"{flag} is an option of --method {methods}, not of --method {args.opt_method}")
    if args.plot:
        check_output(args.plot, "--plot", PLOT_SUFFIXES)
    params = params_from_args(args)
    show = not args.no_progress
    out = dict.fromkeys(KEYS)
    out.update(method=args.opt_method, direction=args.direction)
    if args.opt_method == "nelder-mead":
        text = args.x0 or "355,385"
        try:
            x0 = tuple(float(v) * 1e-3 for v in text.split(","))
            assert len(x0) == 2 and all(np.isfinite(x0))
        except (ValueError, AssertionError):
            raise ParameterError(f"--x0 must be X1,X2 in mm (finite), got {text!r}") from None
        for name, v in zip(("x1", "x2"), x0):
            if not params.x_start <= v <= params.x_end:
                raise ParameterError(f"--x0 {name} = {v * 1e3:g} mm is outside the stroke "
                                     f"[{params.x_start * 1e3:g}, {params.x_end * 1e3:g}] mm")
        _budget(NM_EVALUATIONS, args.t_max, args.step * 1e-3, "nelder-mead")
        with progress_bar(None, "nelder-mead", show) as up:
            r = nelder_mead(params, args.direction, x0, h=args.step * 1e-3, t_max=args.t_max, progress=up)
        out.update(x1_mm=r.x1 * 1e3, x2_mm=r.x2 * 1e3, final_velocity_m_s=r.final_velocity,
                   rebound_mm=r.rebound * 1e3, stroke_time_s=r.stroke_time, x1_over_l=r.x1 / params.L,
                   strokes=r.nfev, converged=r.converged)
    elif args.opt_method == "grid":
        lo, hi = params.x_start * 1e3, params.x_end * 1e3
        default = f"{lo + 0.5 * (hi - lo):.6f}:{hi:.6f}:{0.5 * (hi - lo) / 99:.6f}"
        x1 = parse_range(args.x1_range or default, "--x1-range")
        x2 = parse_range(args.x2_range or default, "--x2-range")
        n = int(np.sum(np.less_equal.outer(x1, x2) if args.direction == "extend"
                       else np.greater_equal.outer(x1, x2)))
        _budget(n, min(args.t_max, 4.0), args.step * 1e-3, "grid")
        with progress_bar(n, "grid", show) as up:
            g = grid_surface(params, x1, x2, args.direction, h=args.step * 1e-3, t_max=min(args.t_max, 4.0),
                             progress=up)
        b1, b2, bv = g.best()
        out.update(x1_mm=b1 * 1e3, x2_mm=b2 * 1e3, final_velocity_m_s=bv, x1_over_l=b1 / params.L, strokes=n,
                   points=int(g.feasible.sum()), reached=int(g.reached.sum()), zones=g.zones())
        if args.json:       # the surface itself (text output: the best point and the zones)
            out["surface"] = {"x1_mm": (g.x1 * 1e3).tolist(), "x2_mm": (g.x2 * 1e3).tolist(),
                              "final_velocity_m_s": g.final_velocity}
        if args.plot:
            from tools.plotting import plot_surface
            plot_surface(g, args.plot, held=f"L = {params.L * 1e3:g} mm, m = {params.m:g} kg, pm = {params.pm * 1e-6:g} MPa, P = {params.P:g} N")
    else:
        _budget(CRITICAL_STROKES, args.t_max, args.step * 1e-3, "critical")
        with progress_bar(None, "critical", show) as up:
            r = critical_braking(params, args.direction,
                                 target_velocity=0.03 if args.target_velocity is None else args.target_velocity,
                                 h=args.step * 1e-3, t_max=args.t_max, progress=up)
        out.update(x_critical_mm=r.x_critical * 1e3, x1_mm=r.x1 * 1e3, x2_mm=r.x2 * 1e3, margin_mm=r.margin * 1e3,
                   target_velocity_m_s=r.target_velocity, final_velocity_m_s=r.final_velocity,
                   rebound_mm=r.rebound * 1e3, stroke_time_s=r.stroke_time, x1_over_l=r.x1 / params.L,
                   strokes=r.strokes)
        if args.plot:
            from tools.plotting import plot_critical
            plot_critical(r, args.plot, held=f"L = {params.L * 1e3:g} mm, m = {params.m:g} kg, pm = {params.pm * 1e-6:g} MPa, P = {params.P:g} N")
    if args.json:
        print_json(out, "optimize")
    else:
        _print(out)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _print(out: dict) -> None:
    for k, v in out.items():
        if v is None:
            continue
        if k == "zones":
            print("zones (paper Table 1): velocity band -> x1/L %, x2/L %")
            for z in v:
                if z["points"]:
                    print(f"  zone {z['zone']}: {z['v_min_m_s']:.2f}-{z['v_max_m_s']:.2f} m/s  "
                          f"x1 {z['x1_over_L_percent'][0]:.1f}-{z['x1_over_L_percent'][1]:.1f} %  "
                          f"x2 {z['x2_over_L_percent'][0]:.1f}-{z['x2_over_L_percent'][1]:.1f} %  ({z['points']} points)")
                else:
                    print(f"  zone {z['zone']}: {z['v_min_m_s']:.2f}-{z['v_max_m_s']:.2f} m/s  (no points)")
        elif isinstance(v, dict):
            print(f"{k}: " + ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items()))
        elif isinstance(v, float):
            print(f"{k}: {v:.4f}")
        else:
            print(f"{k}: {v}")
