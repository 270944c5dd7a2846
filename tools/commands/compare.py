"""``pneumohil compare``: the air bill, position-switched braking against end-position cushions."""
from __future__ import annotations

from dbc.options import arg_number, arg_whole, check_output

from .common import PLOT_SUFFIXES, add_param_options, params_from_args, print_json

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("compare", help="the air bill: braking at computed coordinates against cushions",
                       description="On the same cylinder, controller and cycle: position-switched braking "
                                   "(coordinates by the table generator's rule) against the same cylinder with "
                                   "end-position cushions and the valve switched only at the ends; supply air "
                                   "per cycle (kg, NL), cycle and stroke times, impacts.")
    p.add_argument("--cycles", type=arg_whole(1, 50), default=None,
                   help="cycles, the first from rest (1..50; default 3, with --valves 8: the programs must reach "
                        "their periodic state)")
    p.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), default=300.0, metavar="MS",
                   help="dwell at each end [ms] (default 300)")
    p.add_argument("--scan-period", type=arg_number(0.1, 100.0, "ms"), default=1.0, metavar="MS",
                   help="controller scan [ms] (default 1)")
    p.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), default=0.2, metavar="MS",
                   help="scan start to valve [ms] (default 0.2)")
    p.add_argument("--cushion-length", type=arg_number(1.0, 200.0, "mm"), metavar="MM",
                   help="cushions of the conventional drive (default: the cylinder's, else 30 mm)")
    p.add_argument("--cushion-throttle", type=arg_number(0.01, 100.0, "mm²"), metavar="MM2",
                   help="their throttle area (default 6 mm²)")
    p.add_argument("--valves", metavar="TOPOLOGIES",
                   help="also the air-optimal switching program on these valve topologies, comma-separated: "
                        "2/2 (a 2/2 valve a chamber and reservoir), 2/2-crossover (and a cross-over valve); "
                        "optimize --objective air's constraints (every impact <= --max-impact, the ends held, "
                        "the cycle <= 1.15 x the cushioned one, periodic over the cycles); several minutes each")
    p.add_argument("--max-impact", type=arg_number(0.001, 2.0, "m/s"), default=None, metavar="M/S",
                   help="--valves: every impact of the programs at most this (default 0.05)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png", help="position and cumulative supply air of both drives")
    add_param_options(p, integration=())      # the coordinates and both drives: the table's own kernel
    p.set_defaults(func=_do_compare)


def _do_compare(args) -> int:
    from tools.compare import DEFAULT_CUSHION, compare
    params = params_from_args(args)
    if args.plot:
        check_output(args.plot, "--plot", PLOT_SUFFIXES)     # writable before the work, nothing left behind
    cushion = None
    if args.cushion_length is not None or args.cushion_throttle is not None:
        lc = (args.cushion_length or DEFAULT_CUSHION[0] * 1e3) * 1e-3
        cushion = (lc, (args.cushion_throttle or DEFAULT_CUSHION[1] * 1e6) * 1e-6)
    valves = _valves(args.valves)
    if args.max_impact is not None and not valves:
        from dbc.errors import ParameterError
        raise ParameterError("--max-impact is an option of --valves (the programs' constraint)")
    if args.cycles is None:
        args.cycles = 8 if valves else 3
    comp = compare(params, cycles=args.cycles, dwell=args.dwell * 1e-3, scan_period=args.scan_period * 1e-3,
                   latency=args.latency * 1e-3, cushion=cushion, record=bool(args.plot))
    if valves:
        from tools.air import AirSpec
        from tools.compare import air_optimal
        spec = AirSpec(cycles=min(args.cycles, 20), dwell=args.dwell * 1e-3, scan_period=args.scan_period * 1e-3,
                       latency=args.latency * 1e-3,
                       max_impact=0.05 if args.max_impact is None else args.max_impact).validate()
        air_optimal(comp, valves, spec)
    if args.plot:
        from tools.plotting import plot_compare
        plot_compare(comp, args.plot)
    if args.json:
        print_json(comp.as_dict(), "compare")
        return 0
    b, c = comp.braking, comp.cushioned
    print(f"air bill over {args.cycles} cycle(s), {args.dwell:g} ms dwell, {args.scan_period:g} ms scan "
          f"+ {args.latency:g} ms latency:")
    print(f"{'':34} {'NL/cycle':>9} {'cycle s':>8} {'extend s':>9} {'retract s':>9} {'max impact m/s':>15}")
    for name, f in (("position-switched braking", b),
                    (f"cushions {c['cushion']['length_mm']:g} mm / {c['cushion']['throttle_mm2']:g} mm², "
                     f"end-switched", c)):
        mi = f["max_impact_m_s"]
        print(f"{name:34} {f['air_supply_nl_per_cycle']:9.3f} {f['cycle_time_s']:8.3f} "
              f"{f['stroke_time_s']['extend']:9.3f} {f['stroke_time_s']['retract']:9.3f} "
              f"{max(v for v in mi.values() if v is not None):15.4f}")
    for name, f in (comp.programs or {}).items():
        if not f["feasible"]:
            print(f"{'program on ' + name:34} no program meets the constraints (see --json)")
            continue
        print(f"{'program on ' + name:34} {f['air_supply_nl_per_cycle']:9.3f} {f['cycle_time_s']:8.3f} "
              f"{f['stroke_time_s']['extend']:9.3f} {f['stroke_time_s']['retract']:9.3f} "
              f"{f['largest_impact_m_s']:15.4f}  {f['air_saved_percent']:+.2f} %, {f['program']['name']}, "
              f"holding margin {f['hold_margin_n']:+g} N")
    print(f"air saved by braking: {100 * comp.air_saved:+.2f} % of the cushioned drive's supply air"
          + ("" if b["all_arrived"] and c["all_arrived"] else "  (a stroke did not arrive: see --json)"))
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0


def _valves(text):
    """--valves: known topology names, refused by name before any work."""
    if text is None:
        return []
    from dbc.errors import ParameterError
    from tools.compare import TOPOLOGIES
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in TOPOLOGIES]
    if len(set(names)) != len(names):
        raise ParameterError(f"--valves names a topology twice: {text!r}")
    if not names or bad:
        raise ParameterError(f"--valves must be a comma list of {', '.join(TOPOLOGIES)}, got {text!r}")
    return names
