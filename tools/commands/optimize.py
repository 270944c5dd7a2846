"""``pneumohil optimize``: braking coordinates by Nelder–Mead, exhaustive grid or the critical
one-dimensional search (braking to the end of the stroke)."""
from __future__ import annotations

import numpy as np

from tools.optimize import METHODS, critical_braking, grid_surface, nelder_mead

from .common import add_param_options, params_from_args, parse_range, print_json, progress_bar

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("optimize", help="find braking coordinates",
                       description="Find braking coordinates (mm) for a cylinder.")
    p.add_argument("--method", dest="opt_method", choices=tuple(METHODS), default="critical")
    p.add_argument("--direction", choices=("extend", "retract"), default="extend")
    p.add_argument("--target-velocity", type=float, default=0.03, metavar="M/S",
                   help="critical: requested final velocity (default 0.03)")
    p.add_argument("--x0", default="355,385", metavar="X1,X2", help="nelder-mead: start [mm]")
    p.add_argument("--x1-range", default=None, metavar="A:B:N", help="grid: braking starts [mm]")
    p.add_argument("--x2-range", default=None, metavar="A:B:N", help="grid: braking ends [mm]")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png", help="grid: the surface; critical: the curve")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_param_options(p)
    p.set_defaults(func=_do_optimize)


def _do_optimize(args) -> int:
    params = params_from_args(args)
    show = not args.no_progress
    if args.opt_method == "nelder-mead":
        try:
            x0 = tuple(float(v) * 1e-3 for v in args.x0.split(","))
            assert len(x0) == 2
        except (ValueError, AssertionError):
            raise ValueError(f"--x0 must be X1,X2 in mm, got {args.x0!r}") from None
        with progress_bar(None, "nelder-mead", show) as up:
            r = nelder_mead(params, args.direction, x0, h=args.step, t_max=args.t_max, progress=up)
        out = {"method": "nelder-mead", "x1_mm": r.x1 * 1e3, "x2_mm": r.x2 * 1e3,
               "final_velocity_m_s": r.final_velocity, "rebound_mm": r.rebound * 1e3,
               "stroke_time_s": r.stroke_time, "evaluations": r.nfev, "converged": r.converged}
    elif args.opt_method == "grid":
        lo, hi = params.x_start * 1e3, params.x_end * 1e3
        default = f"{lo + 0.5 * (hi - lo):.3f}:{hi:.3f}:100"
        x1 = parse_range(args.x1_range or default, "--x1-range")
        x2 = parse_range(args.x2_range or default, "--x2-range")
        n = int(np.sum(np.less_equal.outer(x1, x2) if args.direction == "extend"
                       else np.greater_equal.outer(x1, x2)))
        with progress_bar(n, "grid", show) as up:
            g = grid_surface(params, x1, x2, args.direction, h=args.step, t_max=min(args.t_max, 4.0),
                             progress=up)
        b1, b2, bv = g.best()
        out = {"method": "grid", "points": int(g.feasible.sum()), "reached": int(g.reached.sum()),
               "best": {"x1_mm": b1 * 1e3, "x2_mm": b2 * 1e3, "final_velocity_m_s": bv},
               "zones": g.zones()}
        if args.json:
            out["x1_mm"] = (g.x1 * 1e3).tolist()
            out["x2_mm"] = (g.x2 * 1e3).tolist()
            out["final_velocity_m_s"] = g.final_velocity
        if args.plot:
            from tools.plotting import plot_surface
            plot_surface(g, args.plot)
    else:
        with progress_bar(None, "critical", show) as up:
            r = critical_braking(params, args.direction, target_velocity=args.target_velocity,
                                 h=args.step, t_max=args.t_max, progress=up)
        out = {"method": "critical", "direction": r.direction,
               "x_critical_mm": r.x_critical * 1e3, "x1_mm": r.x1 * 1e3, "x2_mm": r.x2 * 1e3,
               "margin_mm": r.margin * 1e3, "target_velocity_m_s": r.target_velocity,
               "final_velocity_m_s": r.final_velocity, "rebound_mm": r.rebound * 1e3,
               "stroke_time_s": r.stroke_time, "x1_over_L": r.x1 / params.L, "strokes": r.strokes}
        if args.plot:
            from tools.plotting import plot_critical
            plot_critical(r, args.plot)
    if args.json:
        print_json(out)
    else:
        _print(out)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _print(out: dict) -> None:
    for k, v in out.items():
        if k == "zones":
            print("zones (paper Table 1): velocity band -> x1/L %, x2/L %")
            for z in v:
                if z["points"]:
                    print(f"  zone {z['zone']}: {z['v_min']:.2f}-{z['v_max']:.2f} m/s  "
                          f"x1 {z['x1_pct'][0]:.1f}-{z['x1_pct'][1]:.1f} %  "
                          f"x2 {z['x2_pct'][0]:.1f}-{z['x2_pct'][1]:.1f} %  ({z['points']} points)")
                else:
                    print(f"  zone {z['zone']}: {z['v_min']:.2f}-{z['v_max']:.2f} m/s  (no points)")
        elif isinstance(v, dict):
            print(f"{k}: " + ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items()))
        elif isinstance(v, float):
            print(f"{k}: {v:.4f}")
        else:
            print(f"{k}: {v}")
