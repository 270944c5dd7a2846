"""``pneumohil simulate``: one stroke or whole cycles, metrics, --json, --plot."""
from __future__ import annotations

import sys

import plant

from dbc.errors import ParameterError
from dbc.options import arg_number, arg_whole, check_output

from .common import PLOT_SUFFIXES, add_param_options, announce, check_work, params_from_args, print_json

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a stroke or a cycle and report its metrics",
                       description="Simulate one stroke (or extend/dwell/retract cycles) with the "
                                   "paper's model (RK4 by default, --integrator); coordinates in mm.")
    p.add_argument("--direction", choices=("extend", "retract", "cycle"), default="extend")
    mm = arg_number(0.0, 2000.0, "mm")
    p.add_argument("--x1", type=mm, default=355.0, metavar="MM", help="braking start [mm] (default 355)")
    p.add_argument("--x2", type=mm, default=385.0, metavar="MM", help="braking end [mm] (default 385)")
    p.add_argument("--retract-x1", type=mm, metavar="MM", help="retract braking start [mm] (default: mirror)")
    p.add_argument("--retract-x2", type=mm, metavar="MM", help="retract braking end [mm] (default: mirror)")
    p.add_argument("--cycles", type=arg_whole(1, 1000), default=1, help="cycles with --direction cycle (1..1000)")
    p.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), default=500.0, metavar="MS",
                   help="dwell at each end [ms] (0..60000; default 500), as bench, firmware and table take it")
    p.add_argument("--scan-period", type=arg_number(0.1, 100.0, "ms"), metavar="MS",
                   help="decide only at scan instants of this period [ms], 0.1..100 (sampled controller)")
    p.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), default=0.0, metavar="MS",
                   help="scan start to valve [ms], 0..100 (with --scan-period)")
    p.add_argument("--compensate", action="store_true",
                   help="with --scan-period: the controller compensates the latency and the valve's dead times "
                        "(timestamped edges), as the controller node's --compensate does")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="draw pressures, temperatures, position, velocity")
    add_param_options(p)
    p.set_defaults(func=_do_simulate)


def _do_simulate(args) -> int:
    from plant import Solver, StrokeOptions
    if args.plot:
        check_output(args.plot, "--plot", PLOT_SUFFIXES)
    params = params_from_args(args)
    strokes = 2 * args.cycles if args.direction == "cycle" else 1
    dwell_s = args.dwell * 1e-3
    dwell = 2 * args.cycles * dwell_s if args.direction == "cycle" else 0.0
    h = args.step * 1e-3
    if args.integrator == "dopri5":
        for given, option in ((args.plot, "--plot (it records every step)"),
                              (args.scan_period is not None, "--scan-period (a sampled controller)")):
            if given:
                raise ParameterError(f"{option} needs a fixed-step --integrator (rk4, rk38, heun), not dopri5")
    # the work a fixed step takes (dopri5 takes its own steps, --step unused: its kernel's step limit bounds it)
    steps = 0 if args.integrator == "dopri5" else check_work((strokes * args.t_max + dwell) / h,
                                                             f"simulate ({strokes} stroke(s))", record=bool(args.plot))
    if args.cycles != 1 and args.direction != "cycle":
        raise ParameterError("--cycles needs --direction cycle")
    if steps > 1_000_000:
        announce(f"simulate: {strokes} stroke(s), up to {steps:.3g} integration steps")
    ctrl = None
    if (args.compensate or args.latency) and args.scan_period is None:
        raise ParameterError("--latency and --compensate are for a sampled controller: give --scan-period")
    if args.scan_period is not None:
        ctrl = plant.SampledController(args.scan_period * 1e-3, args.latency * 1e-3, compensate=args.compensate)
    x1, x2 = args.x1 * 1e-3, args.x2 * 1e-3
    record = bool(args.plot)
    retract_given = args.retract_x1 is not None or args.retract_x2 is not None
    if retract_given and args.direction != "cycle":
        raise ParameterError("--retract-x1 and --retract-x2 are for --direction cycle (a single stroke brakes at "
                             "--x1 and --x2)")
    if args.direction == "cycle":
        rx = None
        if retract_given:
            if args.retract_x1 is None or args.retract_x2 is None:
                raise ParameterError("give both --retract-x1 and --retract-x2")
            rx = (args.retract_x1 * 1e-3, args.retract_x2 * 1e-3)
        res = plant.simulate_cycle(params, (x1, x2), rx, cycles=args.cycles, dwell=dwell_s, settle=dwell_s,
                                   solver=Solver(args.integrator, h=h, t_max=args.t_max), controller=ctrl,
                                   record=record)
        strokes, traj = res.strokes, res.trajectory
    else:
        # arrival ends the stroke; the dwell after it is watched for impacts (the piston pushed
        # back off the cap comes back)
        r = plant.simulate_stroke(params, x1, x2, args.direction,
                                  solver=Solver(args.integrator, h=h, t_max=args.t_max),
                                  options=StrokeOptions(hold=dwell_s), controller=ctrl, record=record)
        strokes, traj = [r], r.trajectory
    # the metrics first: a plot that cannot be written (a full disk) loses no result
    if args.json:
        print_json({"strokes": [s.to_dict("user") for s in strokes]}, "simulate")
    else:
        _print_table(strokes)
    sys.stdout.flush()
    if args.plot:
        from tools.plotting import plot_trajectory
        held = (f"L = {params.L * 1e3:g} mm, m = {params.m:g} kg, pm = {params.pm * 1e-6:g} MPa, "
                f"P = {params.P:g} N" + (f", scan {args.scan_period:g} ms" if args.scan_period else ""))
        plot_trajectory(traj, args.plot, title=f"{args.direction}: x1 {x1 * 1e3:.2f} mm, x2 {x2 * 1e3:.2f} mm",
                        x1=x1 if args.direction != "cycle" else None, x2=x2 if args.direction != "cycle" else None,
                        held=held)
    if args.plot and not args.json:
        print(f"plot written to {args.plot}")
    return 0


def _fmt(v, spec):
    return "-" if v is None or v != v else format(v, spec)


def _print_table(strokes) -> None:
    hdr = (f"{'stroke':<8} {'x1 mm':>8} {'x2 mm':>8} {'reached':>7} {'v_end m/s':>9} {'max m/s':>8} "
           f"{'impacts':>7} {'back mm':>7} {'rebound mm':>10} {'time s':>7} {'brake s':>7} {'air NL':>7} "
           f"{'vent NL':>7}")
    print(hdr)
    print("-" * len(hdr))
    for s in strokes:
        print(f"{s.direction:<8} {s.x1 * 1e3:8.2f} {s.x2 * 1e3:8.2f} {'yes' if s.reached else 'NO':>7} "
              f"{_fmt(s.final_velocity, '9.4f')} {_fmt(s.max_impact, '8.4f')} {s.impacts:7d} "
              f"{s.travel_back * 1e3:7.2f} {s.rebound * 1e3:10.2f} {s.stroke_time:7.3f} "
              f"{_fmt(s.braking_start_time, '7.3f')} {s.air_supply_nl:7.2f} {s.air_vented_nl:7.2f}")
