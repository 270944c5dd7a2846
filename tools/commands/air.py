"""``pneumohil optimize --objective air``: the switching program that takes the least air."""
from __future__ import annotations

from dbc.errors import ParameterError
from dbc.options import check_output

from .common import PLOT_SUFFIXES, announce, params_from_args, print_json

__all__ = ["do_air"]

#: the coordinates objective's options (--objective air refuses them by name)
_COORD_OPTIONS = {"opt_method": "--method", "x0": "--x0", "x1_range": "--x1-range", "x2_range": "--x2-range",
                  "target_velocity": "--target-velocity"}


def _spec(args):
    from tools.air import AirSpec
    kw = {}
    for attr, key, scale in (("max_impact", "max_impact", 1.0), ("search_impact", "search_impact", 1.0),
                             ("impact_margin", "impact_margin", 1.0),
                             ("turn_back_margin", "turn_back_margin", 1.0),
                             ("max_cycle_time", "max_cycle_time", 1.0),
                             ("hold_margin", "hold_margin", 1.0), ("dwell", "dwell", 1e-3),
                             ("scan_period", "scan_period", 1e-3), ("latency", "latency", 1e-3)):
        v = getattr(args, attr)
        if v is not None:
            kw[key] = v * scale
    for attr in ("cycles", "max_cycles"):
        if getattr(args, attr) is not None:
            kw[attr] = getattr(args, attr)
    if args.compensate:
        kw["compensate"] = True
    limit = kw.get("max_impact", AirSpec.max_impact)
    if kw.get("search_impact", 0.0) > limit:
        raise ParameterError(f"--search-impact must be at most --max-impact ({limit:g} m/s), "
                             f"got {kw['search_impact']:g}")
    return AirSpec(step=args.step * 1e-3, t_max=args.t_max, **kw).validate()


def _names(text, what, known=None):
    if text is None:
        return None
    names = [t.strip().lower() if known is not None else t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ParameterError(f"{what} must name at least one, got {text!r}")
    if len(set(n.upper() for n in names)) != len(names):
        raise ParameterError(f"{what} names one twice: {text!r}")
    if known is not None:
        bad = [t for t in names if t not in known]
        if bad:
            raise ParameterError(f"{what}: unknown template(s) {', '.join(bad)} (known: {', '.join(known)})")
    return names


def do_air(args) -> int:
    from dbc.valves import port_state
    from plant.program import TEMPLATES
    from tools.air import optimize_air
    for attr, flag in _COORD_OPTIONS.items():
        if getattr(args, attr) is not None:
            raise ParameterError(f"{flag} is an option of --objective coordinates, not of --objective air")
    if args.direction != "extend":
        raise ParameterError("--direction: the air objective optimises the whole cycle (both directions)")
    if args.plot:
        check_output(args.plot, "--plot", PLOT_SUFFIXES)
    params = params_from_args(args)
    spec = _spec(args)
    templates = _names(args.templates, "--templates", tuple(TEMPLATES))
    holds = _names(args.holds, "--holds")
    if holds:
        for h in holds:
            port_state(h, "--holds")
    cross = (args.crossover or 0.0) * 1e-6
    announce("optimize --objective air: searching the programs' coordinates (a minute or more a template)")
    r = optimize_air(params, spec, templates=templates, crossover=cross, holds=holds,
                     progress=None if args.no_progress else (lambda name: announce(f"  {name}: done")))
    if args.plot:
        from tools.plotting import plot_air_front
        plot_air_front(r, args.plot)
    if args.json:
        print_json(r.as_dict(), "optimize-air")
    else:
        _print(r)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0 if r.best is not None else 1        # (exit status 1: no program meets the constraints)


def _print(r) -> None:
    s = r.spec
    on = f" (run on to at most {s.max_cycles} while drifting)" if s.cycles >= 2 and s.max_cycles > s.cycles else ""
    print(f"air objective over {s.cycles} cycle(s){on}, {s.dwell * 1e3:g} ms dwell, {s.scan_period * 1e3:g} ms scan + "
          f"{s.latency * 1e3:g} ms latency: every impact <= {s.max_impact:g} m/s, cycle <= {r.max_cycle_time:.3f} s, "
          f"holding margin >= {s.margin_for(r.best.params if r.best else __import__('plant').CylinderParams()):g} N")
    print(f"{'drive':40} {'NL/cycle':>9} {'cycle s':>8} {'max impact m/s':>15}")
    for name, f in (("cushioned (4/2, end-switched)", r.baseline["cushioned"]),
                    ("position-switched braking (4/2)", r.baseline["4/2"])):
        print(f"{name:40} {f['air_supply_nl_per_cycle']:9.3f} {f['cycle_time_s']:8.3f} "
              f"{f['largest_impact_m_s'] or float('nan'):15.4f}")
    if r.best is None:
        print("no program meets every constraint:")
    else:
        f = r.figures
        d = r.best.describe()
        print(f"{'best: ' + r.best.name:40} {f['air_supply_nl_per_cycle']:9.3f} {f['cycle_time_s']:8.3f} "
              f"{f['largest_impact_m_s'] or float('nan'):15.4f}")
        print(f"  extend  {d['extend']['program']} at {', '.join(f'{v:g}' for v in d['extend']['coordinates_mm'])} mm"
              f" (after a dwell); the first, from rest, at "
              f"{', '.join(f'{v:g}' for v in d['extend']['first_stroke_coordinates_mm'])} mm")
        print(f"  retract {d['retract']['program']} at {', '.join(f'{v:g}' for v in d['retract']['coordinates_mm'])} mm")
        print(f"  holding force {f['hold_force_n']:g} N (margin {f['hold_margin_n']:+g} N), travel back "
              f"{f['travel_back_mm']:g} mm; air saved {100 * r.air_saved:+.2f} % of the cushioned drive's")
        # (the command carries the cylinder's own parameters: Drive.bench_command)
        print(f"  on the bench: {r.best.bench_command(s, f['cycles'])}")
    imp = r.search_impact if r.search_impact is not None else s.held_impact
    turn = r.search_turn_back if r.search_turn_back is not None else s.held_turn_back
    if imp < s.max_impact or turn < s.max_turn_back:
        print(f"  the search held its drives to {imp:.4g} m/s and a turn back of {turn * 1e3:.4g} mm at its four "
              f"latenesses (the answer, and every drive refused, to {s.max_impact:g} m/s and "
              f"{s.max_turn_back * 1e3:g} mm over the whole window)")
    for name, v in r.templates.items():
        rounds = "" if "state_rounds" not in v else \
            f" [{v['state_rounds']} round(s) of start states{'' if v['fixed_point'] else ', no fixed point'}]"
        print(f"  {name}: " + (f"{v['air_supply_nl_per_cycle']:.3f} NL/cycle" if "none" not in v else v["none"])
              + rounds)
    if r.front:
        print("trade-off (least air for each cycle-time bound):")
        for t, a in r.front:
            print(f"  cycle <= {t:.3f} s: {a:.3f} NL/cycle")
