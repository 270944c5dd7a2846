"""``pneumohil table``: generate / show / verify / install the switching-coordinate table."""
from __future__ import annotations

import math
import os

import numpy as np

from dbc.errors import ParameterError
from dbc.options import arg_number, arg_whole, check_input, check_output
from firmware_sim.table import MAX_SEQUENCE, PLAUSIBLE

from .common import announce, print_json, progress_bar

__all__ = ["add_subparser", "MAX_AXIS_POINTS", "MAX_GRID_POINTS"]

#: bounded work: each grid point is a cylinder optimised in both directions (~0.2 s each here)
MAX_AXIS_POINTS = 100
MAX_GRID_POINTS = 2000
MAX_PROOF_POINTS = 1000
#: the most nodes --max-points lets the refinement make
MAX_REFINED_POINTS = 20_000


#: the default grid of ``table generate`` (user units: mm, kg, MPa, as its options take them):
#: the range a table keeps the bench's 0.15 m/s over with the open-loop controller (1 ms scan,
#: 0.2 ms latency).  Lighter and shorter cylinders cannot: braking the clearance from the cliff,
#: at their own entries, 100 kg hits at 0.21-0.26 m/s and 200 kg at 0.13-0.18 m/s (even at a
#: 0.1 ms scan with no latency: the piston still arrives hard just on the safe side of the
#: cliff), so no grid over them keeps the limit (docs/tables.md, "A default table").
DEFAULT_GRID = {"stroke": "300:500:50", "mass": "250:350:50", "pressure": "0.4:0.7:0.1"}


def _axis(text: str, name: str, scale: float):
    """'A:B:STEP' or 'A,B,C' or 'A' in user units -> tuple in SI; finite, increasing, at most
    MAX_AXIS_POINTS values (counted before any array is made), each a plausible cylinder
    (firmware_sim.table.PLAUSIBLE: what an image may hold)."""
    try:
        if ":" in text:
            a, b, st = (float(v) for v in text.split(":"))
            if not all(math.isfinite(v) for v in (a, b, st)) or st <= 0 or b < a:
                raise ValueError
            count = math.floor((b - a) / st * (1 + 1e-12) + 1e-9) + 1    # STOP never passed (parse_range's rule)
            if count > MAX_AXIS_POINTS:
                raise ParameterError(f"{name} {text!r} has {count} values, more than {MAX_AXIS_POINTS}")
            vals = a + st * np.arange(count)
        else:
            vals = np.array([float(v) for v in text.split(",")])
            if len(vals) > MAX_AXIS_POINTS:
                raise ParameterError(f"{name} has {len(vals)} values, more than {MAX_AXIS_POINTS}")
    except ParameterError:          # (a ValueError too: the count's own message, not the form's)
        raise
    except ValueError:
        raise ParameterError(f"{name} must be START:STOP:STEP (finite, STEP > 0, STOP >= START) or a comma "
                             f"list, got {text!r}") from None
    if not np.all(np.isfinite(vals)):
        raise ParameterError(f"{name} values must be finite, got {text!r}")
    if np.any(np.diff(vals) <= 0):
        raise ParameterError(f"{name} values must be strictly increasing, got {text!r}")
    unit, f, lo, hi = PLAUSIBLE[{"--stroke": "stroke", "--mass": "mass", "--pressure": "pressure"}[name]]
    si = vals * scale
    if np.any(si < lo * (1 - 1e-9)) or np.any(si > hi * (1 + 1e-9)):
        raise ParameterError(f"{name} values must be within {lo * f:g}..{hi * f:g} {unit}, got {text!r}")
    return tuple(float(v) for v in np.round(si, 9))


def add_subparser(sub) -> None:
    p = sub.add_parser("table", help="switching-coordinate table: generate, show, verify, install",
                       description="Generate the switching-coordinate table from the generalised "
                                   "stroke/mass/pressure relation, and inspect or install images.")
    s = p.add_subparsers(dest="table_cmd", metavar="ACTION")
    s.required = True
    g = s.add_parser("generate", help="optimise every grid point and write the image and its companions")
    _add_grid_options(g)
    _add_work_options(g)
    g.set_defaults(func=_do_generate)
    _add_show_and_verify(s)
    i = s.add_parser("install", help="write an image into a controller's emulated flash offline")
    i.add_argument("file")
    i.add_argument("--flash", required=True, metavar="DIR")
    i.add_argument("--max-impact", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=0.15, metavar="M/S",
                   help="refuse an image whose promise is above this (default 0.15 m/s, the controller's)")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=_do_install)


def _add_grid_options(g) -> None:
    """``table generate``'s grid, cylinder, controller and cycle."""
    for axis, unit, what in (("stroke", "MM", "strokes"), ("mass", "KG", "masses"), ("pressure", "MPA", "supply pressures")):
        g.add_argument(f"--{axis}", default=DEFAULT_GRID[axis], metavar=unit,
                       help=f"grid of {what} (default {DEFAULT_GRID[axis]}: the range the default table keeps "
                            f"0.15 m/s over)" if axis == "mass" else f"grid of {what} (default {DEFAULT_GRID[axis]})")
    g.add_argument("--load", type=arg_number(-1e6, 1e6, "N"), metavar="N",
                   help="load opposing extension [N] (default: the cylinder's, 700 N for the paper's)")
    g.add_argument("--preset", metavar="NAME",
                   help="the cylinder the grid varies (plant.presets; its stroke, mass, pressure and load are "
                        "the grid's): valve, friction, ... change the coordinates")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of that cylinder in user units (on top of --preset)")
    g.add_argument("--target-velocity", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=0.03,
                   metavar="M/S")
    g.add_argument("--scan-period", type=arg_number(0.1, 100.0, "ms"), default=1.0, metavar="MS",
                   help="of the controller")
    g.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), default=0.2, metavar="MS",
                   help="scan start to valve")
    g.add_argument("--compensate", action="store_true",
                   help="made for the compensating controller (firmware --compensate: timestamped edges "
                        "at the predicted crossing): its late window is 0.1 ms, not one scan plus the "
                        "latency; the controller takes it only with its compensation on")
    g.add_argument("--braking-end", type=arg_number(0.0, 5.0, "mm"), default=0.0, metavar="MM",
                   help="the braking end x2 this far before the end of the stroke (default 0: braking to the "
                        "end): the valve drives again there and the driving chamber fills before the arrival, "
                        "so the braking air does not push the piston back off its stop (docs/tables.md)")
    g.add_argument("--program", metavar="TEMPLATE",
                   help="a table of switching programs on the independent ports (valve 2/2; format version 2): "
                        "cutoff-creep (chamber 1 cut off the supply, braking on the air chamber 2 traps, chamber 2 "
                        "vented again at the braking end), cutoff, or 4/2; its braking coordinate is found as the "
                        "4/2's braking start, the others by --gap (docs/tables.md, tables of switching programs)")
    g.add_argument("--retract-program", metavar="TEMPLATE",
                   help="the retract stroke's template (default 4/2: the cutoff's mirror brakes a retract on a "
                        "steep cliff)")
    g.add_argument("--retract-hold", metavar="STATE",
                   help="the retract's hold after its arrival, a port state chamber 1 first (default: its "
                        "template's, the 4/2's ES: chamber 2 filled to the supply through the dwell; EC closes "
                        "chamber 2 on the air it arrived with, and the load and that air hold the end)")
    g.add_argument("--gap", type=arg_number(0.0, 0.9, ""), default=None, metavar="F",
                   help="the program's cutoff this fraction of the travel before its braking coordinate "
                        "(default 0.2; larger: less air, a weaker hold)")
    g.add_argument("--hold-margin", type=arg_number(0.0, 1e6, "N"), default=None, metavar="N",
                   help="a table of programs holds each end with at least this force net of the load (default "
                        "20 %% of the load, at least 100 N)")
    cyc = g.add_mutually_exclusive_group()
    cyc.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), default=300.0, metavar="MS",
                     help="the operating cycle the table is made for: dwell between strokes [ms] "
                          "(default 300, the bench's)")
    cyc.add_argument("--from-rest", action="store_true", help="strokes from rest instead of a cycle")


def _add_work_options(g) -> None:
    """``table generate``'s clearance, proof, limit, refinement, kernel, cluster and outputs."""
    g.add_argument("--clearance", type=arg_number(0.0, 10.0, "mm"), default=0.05, metavar="MM",
                   help="every lookup stays at least this far on the safe side of its cliff (default 0.05)")
    g.add_argument("--proof-points", type=arg_whole(0, MAX_PROOF_POINTS), default=10, metavar="N",
                   help=f"random points per cell the proof simulates, besides the centre (default 10, "
                        f"at most {MAX_PROOF_POINTS}): the second, independent check")
    g.add_argument("--max-impact", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=0.15, metavar="M/S",
                   help="no image is written whose promise (its bound on every impact, over every cell) is above "
                        "this; cells above it are split first (default 0.15 m/s, the bench's limit)")
    g.add_argument("--safety", type=arg_number(1.0, 100.0, ""), default=2.0, metavar="F",
                   help="safety factor of the bound over each cell on the cliff's curvature found at the cells' "
                        "edge midpoints (default 2)")
    g.add_argument("--max-points", type=arg_whole(1, MAX_REFINED_POINTS), default=MAX_GRID_POINTS, metavar="N",
                   help=f"the most nodes the refinement may make (default {MAX_GRID_POINTS})")
    g.add_argument("--budget", type=arg_whole(0, 10 ** 8), default=None, metavar="STROKES",
                   help="strokes of the falsification's searches (default 1000 a cell; every search's "
                        "start is evaluated whatever the budget, then the steps stop when it is spent; 0: "
                        "none, and the image says so)")
    g.add_argument("--uncertainty", metavar="FILE",
                   help="a robust table: bounds on mass, supply pressure, valve dead times, friction and b (TOML, "
                        "see tools/robust.py); every entry holds for every plant of the set")
    g.add_argument("--kernel", choices=("rk4", "dopri5"), default="dopri5",
                   help="stroke kernel: dopri5 (adaptive, error-controlled to --rtol; the default: it shares a "
                        "cylinder's steps between strokes and ends an impacts-only hold once the piston is pinned, "
                        "the default table in under a minute) or rk4 (fixed step 0.1 ms, the plant node's "
                        "arithmetic; the default table in about 10 minutes)")
    g.add_argument("--rtol", type=arg_number(1e-12, 1e-3, ""), default=1e-8, metavar="TOL",
                   help="relative tolerance of --kernel dopri5 (default 1e-8)")
    g.add_argument("--scheduler", metavar="ADDR",
                   help="run the strokes on a dask.distributed cluster: tcp://HOST:PORT of a running scheduler, or "
                        "'local' for a LocalCluster of worker processes here (default: in this process)")
    g.add_argument("--workers", type=arg_whole(1, 64), default=None, metavar="N",
                   help="worker processes of --scheduler local (default 2)")
    g.add_argument("--sequence", type=arg_whole(0, MAX_SEQUENCE), default=1,
                   help=f"sequence number (the newer bank wins), 0..{MAX_SEQUENCE}")
    g.add_argument("--out", default="table", metavar="STEM", help="writes STEM.bin/.hex/.csv/.json")
    g.add_argument("--plot-dir", metavar="DIR", help="figures like the paper's Figs. 11-13")
    g.add_argument("--json", action="store_true", help="what was made as JSON (the files are written as without it)")
    g.add_argument("--no-progress", action="store_true")


def _add_show_and_verify(s) -> None:
    for name, helptext in (("show", "print a table image (.bin or .hex)"), ("verify", "check an image")):
        q = s.add_parser(name, help=helptext)
        q.add_argument("file")
        q.add_argument("--json", action="store_true")
        if name == "verify":
            q.add_argument("--simulate", action="store_true",
                           help="also prove by simulation that the controller's lookup is safe between the "
                                "nodes (exit status 3 where it is not)")
            q.add_argument("--proof-points", type=arg_whole(0, MAX_PROOF_POINTS), default=10, metavar="N",
                           help="random points per cell (default 10)")
            q.add_argument("--seed", type=arg_whole(0, 2 ** 63 - 1), default=None,
                           help="of the random points (default: the image's)")
            q.add_argument("--clearance", type=arg_number(0.0, 10.0, "mm"), metavar="MM", help="default: the image's")
            q.add_argument("--max-impact", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=0.15,
                           metavar="M/S", help="a table whose lookups hit harder than this anywhere fails "
                                               "(default 0.15 m/s, the bench's limit)")
            q.add_argument("--budget", type=arg_whole(0, 10 ** 8), default=None, metavar="STROKES",
                           help="strokes of the falsification: in every cell an optimiser searches for the "
                                "cylinder with the least margin to its cliff and the one with the largest "
                                "impact (default 1000 a cell; 0: none; every search's start is evaluated "
                                "whatever the budget, then the steps stop when it is spent)")
            q.add_argument("--no-progress", action="store_true")
        q.set_defaults(func=_do_show if name == "show" else _do_verify)


def _check_outputs(args) -> None:
    """Everything the run will write, checked before it starts (the work takes minutes)."""
    if not os.path.basename(args.out) or args.out.endswith(os.sep):
        raise ParameterError(f"--out {args.out}: a stem names the files (STEM.bin, ...), not a directory: "
                             f"give {os.path.join(args.out, 'table')}, say")
    for ext in ("bin", "hex", "csv", "json"):
        check_output(f"{args.out}.{ext}", "--out")
    if args.plot_dir:
        d = args.plot_dir
        if os.path.lexists(d) and not os.path.isdir(d):
            raise ParameterError(f"--plot-dir {d}: not a directory")
        check_output(os.path.join(d if os.path.isdir(d) else os.path.dirname(os.path.abspath(d)), "probe.png"),
                     "--plot-dir")


def _base_cylinder(args):
    """The cylinder whose stroke, mass, pressure and load the grid varies (the paper's by default;
    a table of programs: on the independent ports, valve 2/2, unless another valve is named, which
    the spec then refuses)."""
    from dbc.valves import PORTS
    from plant import from_user_units
    from .common import param_items, preset_base
    items = param_items(args.param)
    base = from_user_units(items, base=preset_base(args.preset))
    if getattr(args, "program", None) is not None and "valve" not in items and base.valve != PORTS:
        base = base.replace(valve=PORTS)
    return base


def _do_generate(args) -> int:
    from tools.table import write_outputs
    spec, base, n = _generate_spec(args)
    res = _run_generation(args, spec, base, n)
    paths = write_outputs(res, args.out)
    plots = []
    if args.plot_dir:
        from tools.plotting import plot_table
        plots = list(plot_table(res, args.plot_dir))
    if args.json:
        print_json(_generate_json(args, res, n, paths, plots), "table.generate")
        return 0
    _print_generation(args, res, n)
    for k, v in paths.items():
        print(f"  wrote {v}")
    for path in plots:
        print(f"  plot {path}")
    return 0


def _generate_spec(args):
    """The grid spec ``table generate`` is asked for, its base cylinder and its number of grid
    points, every option checked (and the outputs) before any work."""
    from tools.table import GridSpec
    from tools.table.generation import created
    created()          # SOURCE_DATE_EPOCH, if set, a time: before a cluster is reached or a line printed
    if args.workers is not None and args.scheduler != "local":   # never ignored: the processes it starts
        raise ParameterError(f"--workers {args.workers} is for --scheduler local (the worker processes it starts), "
                             + ("given without --scheduler" if args.scheduler is None else
                                f"not {args.scheduler}, whose workers are the cluster's"))
    _check_outputs(args)
    base = _base_cylinder(args)
    unc = None
    if args.uncertainty:
        from tools.robust import load_uncertainty
        check_input(args.uncertainty, "--uncertainty")
        unc = load_uncertainty(args.uncertainty, base)
    if args.scheduler is not None:
        from tools.distribute import check_address
        check_address(args.scheduler)
    spec = GridSpec(_axis(args.stroke, "--stroke", 1e-3), _axis(args.mass, "--mass", 1.0),
                    _axis(args.pressure, "--pressure", 1e6), load=base.P if args.load is None else args.load,
                    target_velocity=args.target_velocity, scan_period=args.scan_period * 1e-3,
                    latency=args.latency * 1e-3, cliff_clearance=args.clearance * 1e-3,
                    dwell=None if args.from_rest else args.dwell * 1e-3,
                    proof_points=args.proof_points, uncertainty=unc, method=args.kernel, rtol=args.rtol,
                    max_impact=args.max_impact, safety=args.safety, max_points=args.max_points, budget=args.budget,
                    compensate=args.compensate, braking_end=args.braking_end * 1e-3, program=args.program,
                    retract_program=args.retract_program, retract_hold=args.retract_hold,
                    gap=None if args.gap is None else (args.gap, None), hold_margin=args.hold_margin)
    n = int(np.prod(spec.shape))
    if n > MAX_GRID_POINTS:
        raise ParameterError(f"the grid has {n} points (cylinders), more than {MAX_GRID_POINTS}: "
                             "use coarser axes or several tables")
    spec.validate()
    if unc is not None:   # every plant of the set on this grid, within what an image holds: before any work
        unc.validate(base, (spec.stroke, spec.mass, spec.pressure))
    plants = "" if unc is None else f" x {unc.count()} plants of the uncertainty set"
    announce(f"table: {n} grid points (cylinders){plants}, each optimised in both directions")
    return spec, base, n


def _run_generation(args, spec, base, n: int):
    """The table, here or on ``--scheduler``'s cluster."""
    from tools.table import generate_table
    if args.scheduler is None:
        with progress_bar(None, f"table ({n} cylinders)", not args.no_progress) as up:
            res = generate_table(spec, base=base, sequence=args.sequence, progress=up)
    else:
        from tools.distribute import DaskEngine
        with progress_bar(None, f"table ({n} cylinders) on {args.scheduler}", not args.no_progress,
                          unit="task") as up:
            # connected (or the cluster started) before any work; stopped however the run ends
            with DaskEngine(args.scheduler, args.workers, progress=up) as eng:
                announce(f"table: {eng.workers} worker(s) at {args.scheduler}")
                res = generate_table(spec, base=base, sequence=args.sequence, engine=eng)
    return res


def _generate_json(args, res, n: int, paths: dict, plots: list) -> dict:
    """``table generate --json``'s document."""
    spec, unc = res.spec, res.spec.uncertainty
    fit = res.fit
    pr = res.table.metadata["promise"]
    return {"grid_points": n, "plants": 1 if unc is None else unc.count(),
            "cycle": {"from_rest": spec.dwell is None, "dwell_ms": None if spec.dwell is None
                      else spec.dwell * 1e3},
            "sequence": args.sequence, "kernel": args.kernel, "strokes": res.strokes,
            "duration_wall_s": res.seconds, "proof_wall_s": res.proof_seconds, "corrections": res.corrections,
            "proof": {"safe": res.proof.safe, "summary": res.proof.summary(), **res.proof.metadata()},
            "promise": pr, "soft": pr["max_impact_m_s"] <= args.max_impact,
            "guarantee": _guarantee_json(res.table.metadata.get("guarantee")),
            "axes": {"stroke_mm": [round(v * 1e3, 6) for v in res.table.stroke],
                     "mass_kg": [round(v, 6) for v in res.table.mass],
                     "pressure_mpa": [round(v * 1e-6, 9) for v in res.table.pressure]},
            "fit": {"target": fit["target"], "units": fit["units"], "terms": list(fit["terms"]),
                    "coefficients_over_l": [float(c) for c in fit["coefficients"]],
                    "rms_error_over_l": fit["rms_error"], "max_error_over_l": fit["max_error"],
                    "points": fit["points"]},
            "files": dict(paths), "plots": plots}


def _print_generation(args, res, n: int) -> None:
    """What ``table generate`` made, for people."""
    spec, fit = res.spec, res.fit
    pr = res.table.metadata["promise"]
    cycle = "strokes from rest" if spec.dwell is None else f"cycles with a {spec.dwell * 1e3:g} ms dwell"
    print(f"table: {n} grid points for {cycle}, {res.strokes} strokes in {res.seconds:.1f} s "
          f"(the proof {res.proof_seconds:.1f} s of it), sequence {args.sequence}")
    if res.table.program is None:
        print(f"  extend x1/L from {np.min(res.table.entries[..., 0] / res.table.stroke[:, None, None]):.4f} "
              f"to {np.max(res.table.entries[..., 0] / res.table.stroke[:, None, None]):.4f}")
    else:
        _print_program(res.table)
    print(f"  proof between the nodes: {res.proof.summary()}"
          + (f" (after lowering the failing cells {res.corrections} time(s))" if res.corrections else ""))
    gu = res.table.metadata.get("guarantee") or {}
    fz = gu.get("falsification") or {}
    shape = "x".join(str(len(a)) for a in (res.table.stroke, res.table.mass, res.table.pressure))
    print(f"  bound over every cell: grid {shape} after {gu.get('refinement_rounds')} refinement round(s) "
          f"({gu.get('cliffs_searched')} cliffs searched), interpolation error <= {gu.get('interpolation_error_mm')} "
          f"mm (safety factor {gu.get('safety_factor')}), every impact <= {gu.get('bound_max_impact_m_s')} m/s")
    print(f"  falsification: {fz.get('strokes')} strokes, {fz.get('counter_examples')} counter-examples, largest "
          f"impact found {fz.get('max_impact_m_s')} m/s")
    if pr["max_impact_m_s"] > 0.15:
        print(f"  WARNING: the table promises impacts up to {pr['max_impact_m_s']:.3f} m/s, above the bench's "
              f"default limit of 0.15 m/s (allowed here by --max-impact {args.max_impact:g}): a controller or "
              "table install takes it only when told the same limit")
    late = (f"{spec.late_window * 1e3:g} ms late (the compensating controller's window)" if spec.compensate
            else "one scan + latency late")
    print(f"  the table's promise: final velocity on time <= {pr['v_on_time_max_m_s']:.4f} m/s, switching {late} "
          f"<= {pr['v_late_max_m_s']:.4f} m/s, every impact <= {pr['max_impact_m_s']:.4f} m/s "
          f"(target {spec.target_velocity} m/s: the clearance to the cliff, not the target, sets the late figure)")
    print(f"  generalised relation {fit['target']} = " + " + ".join(
        f"{c:+.4g}*{t}" for c, t in zip(fit["coefficients"], fit["terms"])) + f"  ({fit['units']})")
    print(f"  fit error: rms {fit['rms_error']:.2e}, max {fit['max_error']:.2e} over {fit['points']} points")


def _print_program(t) -> None:
    """A table of programs: its program, its rule, its air and its hold, for people."""
    md = t.metadata
    rule = md.get("program_rule") if isinstance(md.get("program_rule"), dict) else {}
    figs = md.get("entries") if isinstance(md.get("entries"), dict) else {}
    print(f"  program {t.program} (format version {t.format_version}; extend {rule.get('template')}, retract "
          f"{rule.get('retract_template')}; gaps {rule.get('gap_extend')} / {rule.get('gap_retract')} of the travel "
          "before the braking coordinate)")
    air = figs.get("air_supply_nl")
    if isinstance(air, list) and air and all(isinstance(v, (int, float)) for v in air):
        cyc = [air[i] + air[i + 1] for i in range(0, len(air) - 1, 2)]
        print(f"  supply air a cycle at the nodes {min(cyc):.2f}..{max(cyc):.2f} NL (extend and retract on time)")
    pr = md.get("promise") if isinstance(md.get("promise"), dict) else {}
    if isinstance(pr.get("max_air_supply_nl_cycle"), (int, float)):
        print(f"  supply air a cycle over every cell: <= {pr['max_air_supply_nl_cycle']:.3f} NL (a bound: each "
              "direction's most over the cells, added)")
    if "min_hold_force_n" in pr:
        gu = md.get("guarantee") if isinstance(md.get("guarantee"), dict) else {}
        where = (f"over every cell (a bound: safety {gu['hold'].get('safety')} on the departure from the nodes' "
                 "interpolation)" if isinstance(gu.get("hold"), dict) else "at every node")
        print(f"  hold: each end pressed onto its stop with >= {pr['min_hold_force_n']} N net of the load (the air "
              f"less the load at the extended end, with it at the retracted one) {where} (asked: "
              f"{pr.get('hold_margin_n')} N)")


def _cells(t) -> int:
    return int(np.prod([max(len(a) - 1, 1) for a in (t.stroke, t.mass, t.pressure)]))


def _guarantee_json(gu) -> dict | None:
    """The image's guarantee in ``--json`` output (the per-cell list left in the image)."""
    if not isinstance(gu, dict):
        return None
    return {k: v for k, v in gu.items() if k != "cell_impact_m_s"}


def _load(path):
    from tools.table import load_image
    return load_image(path, "table")[1]


def _do_show(args) -> int:
    from tools.table import table_rows
    t = _load(args.file)
    if args.json:
        # the image's metadata as the image holds it: in SI (m, kg, Pa, s, m/s), hence the key
        print_json({"sequence": t.sequence, "control_map": list(t.control_map), "metadata_si": t.metadata,
                    "entries": table_rows(t)}, "table.show")
        return 0
    md = t.metadata
    print(f"table sequence {t.sequence}: {len(t.stroke)} strokes x {len(t.mass)} masses x {len(t.pressure)} "
          f"pressures; " + (f"control map {t.control_map}" if t.program is None else
                            "a table of switching programs") + f"; generator {md.get('generator', '?')}")
    if t.program is not None:
        _print_program(t)
    cyc = md.get("cycle") if isinstance(md.get("cycle"), dict) else None
    if cyc is not None:
        print("  made for " + ("strokes from rest" if cyc.get("from_rest") else
                               f"cycles with a {float(cyc.get('dwell_s') or 0) * 1e3:g} ms dwell"))
    from dbc.valves import VALVE_NAMES
    from firmware_sim.table import late_window
    print(f"  made for a {VALVE_NAMES.get(t.valve, t.valve)} valve and a dead length x01 = {t.x01 * 1e3:g} mm "
          "(the controller takes it for no other)")
    print(f"  made for a {float(md.get('scan_period', 1e-3)) * 1e3:g} ms scan"
          + (f" with the controller's compensation on (firmware --compensate): switching at most "
             f"{late_window(md) * 1e3:g} ms late" if md.get("compensated") is True else
             f" and {float(md.get('latency', 0.2e-3)) * 1e3:g} ms latency: switching up to "
             f"{late_window(md) * 1e3:g} ms late"))
    if isinstance(md.get("braking_end_before_end"), (int, float)):
        print(f"  braking ends {float(md['braking_end_before_end']) * 1e3:g} mm before the end of the stroke "
              "(x2; there the valve drives again)")
    if isinstance(md.get("promise"), dict):
        pr = md["promise"]
        print(f"  promise: every impact <= {pr.get('max_impact_m_s')} m/s (bounded over every cell); the final "
              f"velocity at the proof's points (sampled, not bounded): on time <= {pr.get('v_on_time_max_m_s')} m/s, "
              f"at the latest switching <= {pr.get('v_late_max_m_s')} m/s")
    if isinstance(md.get("uncertainty"), dict):
        u = md["uncertainty"]
        dims = ", ".join(f"{k} {v[0]:g}..{v[1]:g}" for k, v in u.items() if isinstance(v, list) and len(v) == 2)
        print(f"  robust over an uncertainty set of {u.get('plants')} plants (corners, centre, {u.get('samples')} "
              f"samples, seed {u.get('seed')}): {dims}")
    if isinstance(md.get("kernel"), dict):
        print(f"  stroke kernel {md['kernel'].get('method')} (rtol {md['kernel'].get('rtol')})")
    if isinstance(md.get("proof"), dict):
        print(f"  proof (random points, a second check): {md['proof'].get('points')} points, safe: "
              f"{md['proof'].get('safe')}, clearance >= {md['proof'].get('worst_clearance_mm')} mm")
    gu = md.get("guarantee")
    if isinstance(gu, dict):
        fz = gu.get("falsification") if isinstance(gu.get("falsification"), dict) else {}
        print(f"  guarantee over every cell ({gu.get('method')}): {gu.get('cells')} cells, interpolation error <= "
              f"{gu.get('interpolation_error_mm')} mm, every impact <= {gu.get('bound_max_impact_m_s')} m/s; "
              f"falsification {fz.get('strokes')} strokes, {fz.get('counter_examples')} counter-examples, "
              f"largest impact found {fz.get('max_impact_m_s')} m/s")
        for a in gu.get("assumptions") or []:
            print(f"    assumes: {a}")
    else:
        print("  no guarantee over the cells: the image states none (made by an older generator or by hand)")

    def v(x):
        return "-" if x is None else f"{x:.4f}"
    if t.program is not None:
        _print_program_rows(t, v)
        return 0
    print(f"{'L mm':>7} {'m kg':>7} {'pm MPa':>7} {'ext x1':>9} {'ext x2':>9} {'ret x1':>9} {'ret x2':>9} "
          f"{'ext on':>7} {'ext late':>8} {'ret on':>7} {'ret late':>8}  [m/s]")
    for r in table_rows(t):
        print(f"{r['stroke_mm']:7.1f} {r['mass_kg']:7.1f} {r['pressure_mpa']:7.3f} {r['extend_x1_mm']:9.3f} "
              f"{r['extend_x2_mm']:9.3f} {r['retract_x1_mm']:9.3f} {r['retract_x2_mm']:9.3f} "
              f"{v(r['extend_v_on_time_m_s']):>7} {v(r['extend_v_late_m_s']):>8} {v(r['retract_v_on_time_m_s']):>7} "
              f"{v(r['retract_v_late_m_s']):>8}")
    return 0


def _print_program_rows(t, v) -> None:
    from tools.table import table_rows
    ke, kr = t.coord_counts
    print(f"{'L mm':>7} {'m kg':>7} {'pm MPa':>7} {'extend coordinates mm':>{9 * ke}} {'retract mm':>{9 * kr}} "
          f"{'ext late':>8} {'ret late':>8} {'air NL':>7} {'hold N':>7}")
    for r in table_rows(t):
        ext = " ".join(f"{r[f'extend_c{c + 1}_mm']:8.3f}" for c in range(ke))
        ret = " ".join(f"{r[f'retract_c{c + 1}_mm']:8.3f}" for c in range(kr))
        air = [r["extend_air_supply_nl"], r["retract_air_supply_nl"]]
        hold = [h for h in (r["extend_hold_force_n"], r["retract_hold_force_n"]) if h is not None]
        print(f"{r['stroke_mm']:7.1f} {r['mass_kg']:7.1f} {r['pressure_mpa']:7.3f} {ext:>{9 * ke}} {ret:>{9 * kr}} "
              f"{v(r['extend_v_late_m_s']):>8} {v(r['retract_v_late_m_s']):>8} "
              f"{'-' if None in air else f'{sum(air):7.2f}':>7} {'-' if not hold else f'{min(hold):7.1f}':>7}")


#: every key of ``table verify --json``, with or without --simulate (null where it was not simulated)
VERIFY_KEYS = ("file", "sequence", "grid_points", "crc_valid", "simulated", "safe", "soft", "max_impact_limit_m_s",
               "summary", "points", "checks", "seed", "points_per_cell", "worst_clearance_mm", "promise", "strokes",
               "duration_wall_s", "failures", "falsification",
               # a table of programs: the least holding force beyond the load at its nodes, and its margin
               "min_hold_force_n", "hold_margin_n",
               # the largest impact found within the image's promise (a bound over every cell); the
               # final velocities found above its own figures (its proof's points' maxima, a sample)
               "promise_kept", "above_sampled_figures",
               # the rounds of the cycle the proof ran and the last round's drift (tools.table.proof)
               "cycle_rounds", "cycle_drift")


def _failure_json(f: dict) -> dict:
    """A failing proof point in user units (the largest 50 of them in ``table verify --json``)."""
    return {"stroke_mm": round(f["L"] * 1e3, 3), "mass_kg": round(f["m"], 3), "pressure_mpa": round(f["p"] * 1e-6, 6),
            "direction": f["direction"], "state": f["state"], "plant_index": f["plant"],
            "deficit_mm": round(f["deficit_m"] * 1e3, 4), "clearance_mm": round(f["clearance_m"] * 1e3, 4),
            "deficit_exact": f["exact"]}


def _do_verify(args) -> int:
    t = _load(args.file)   # raises with the fault named
    doc = dict.fromkeys(VERIFY_KEYS)
    points = int(np.prod(t.entries.shape[:3]))
    doc.update(file=args.file, sequence=t.sequence, grid_points=points, crc_valid=True, simulated=False)
    if not args.simulate:
        if args.json:
            print_json(doc, "table.verify")
        else:
            print(f"ok: {args.file}: table sequence {t.sequence}, {points} grid points, CRC valid")
        return 0
    from tools.table import prove_table
    seed = args.seed if args.seed is not None else int((t.metadata.get("proof") or {}).get("seed", 1))
    with progress_bar(None, "proof", not args.no_progress) as up:
        proof = prove_table(t, points_per_cell=args.proof_points, seed=seed, progress=up,
                            clearance=None if args.clearance is None else args.clearance * 1e-3)
    fz = None
    from tools.table import FALSIFY_PER_CELL, falsify_table
    budget = args.budget if args.budget is not None else FALSIFY_PER_CELL * _cells(t)
    if budget:
        with progress_bar(None, "falsification", not args.no_progress) as up:
            fz = falsify_table(t, budget=budget, proof=proof, seed=seed, progress=up)
        proof.failures += [f for f in fz.failures if f not in proof.failures]
        proof.impact_max = max(proof.impact_max, fz.worst_impact() if fz.max_impact.size else 0.0)
    # safe from the cliff is not enough: a table that brakes too late (or not at all) is safe from
    # it and hits hard everywhere
    soft = proof.impact_max <= args.max_impact
    held = _holds(t, proof)
    kept, sampled = _against_promise(t, proof)
    if args.json:
        doc.update(simulated=True, safe=proof.safe, soft=soft, max_impact_limit_m_s=args.max_impact,
                   summary=proof.summary(), **{k: v for k, v in proof.metadata().items() if k != "safe"},
                   promise=proof.promise(), strokes=proof.strokes + (fz.strokes if fz else 0),
                   duration_wall_s=proof.seconds, failures=[_failure_json(f) for f in proof.failures[:50]],
                   falsification=None if fz is None else fz.metadata(),
                   min_hold_force_n=None if held is None else round(held[0], 1),
                   hold_margin_n=None if held is None else held[1], promise_kept=kept,
                   above_sampled_figures=[{"figure": w, "found_m_s": g, "image_m_s": h} for w, g, h in sampled])
        print_json(doc, "table.verify")
    else:
        verdict = ("ok" if held is None or held[0] >= held[1] else "DOES NOT HOLD") if proof.safe and soft else \
            "UNSAFE" if not proof.safe else "TOO HARD"
        if verdict == "ok" and not kept:
            verdict = "ABOVE ITS PROMISE"
        found = fz.worst_impact() if fz is not None else math.nan
        fzs = "" if fz is None else (f"; falsification ({fz.strokes} strokes): {len(fz.failures)} counter-examples, "
                                     + (f"largest impact found {found:.4f} m/s" if math.isfinite(found) else
                                        "no stroke it tried arrived"))
        plants = ""
        if isinstance(t.metadata.get("uncertainty"), dict):      # (load_image has checked its plant count)
            plants = f"; every point over the {t.metadata['uncertainty']['plants']} plants of the image's uncertainty set"
        print(f"{verdict}: {args.file}: table sequence {t.sequence}: {proof.summary()} "
              f"({proof.strokes} strokes in {proof.seconds:.1f} s){plants}{fzs}"
              + ("" if soft else f"; the largest impact {proof.impact_max:.4f} m/s is above the limit of "
                                 f"{args.max_impact:g} m/s")
              + ("" if held is None else f"; the hold over every cell: >= {held[0]:.0f} N net of the load "
                                         f"(margin {held[1]:g} N)")
              + ("" if kept else f"; the largest impact {proof.impact_max:.4f} m/s is above the image's promise of "
                                 f"{t.metadata['promise']['max_impact_m_s']} m/s (a bound over every cell: it does "
                                 "not hold)")
              + "".join(f"; the final velocity {what} {got:.4f} m/s is above the image's sampled figure {had} m/s "
                        "(its proof's points; the promise bounds the impacts, not these)"
                        for what, got, had in sampled))
    return 0 if proof.safe and soft and kept and (held is None or held[0] >= held[1]) else 3


def _against_promise(t, proof) -> tuple:
    """(whether the largest impact verify found is within the image's promise, a bound over every
    cell; [(what, found, the image's figure)] of the final velocities above the image's own,
    which are its proof's points' maxima: a sample, said but no failure)."""
    pr = t.metadata.get("promise") if isinstance(t.metadata.get("promise"), dict) else {}
    promised = pr.get("max_impact_m_s")
    kept = not isinstance(promised, (int, float)) or not proof.impact_max > float(promised) + 1e-9
    sampled = [(what, got, pr[key]) for what, got, key in (("on time", proof.v_on_time_max, "v_on_time_max_m_s"),
                                                            ("at the latest switching", proof.v_late_max,
                                                             "v_late_max_m_s"))
               # (the image holds them to the nearest 0.1 mm/s)
               if isinstance(pr.get(key), (int, float)) and math.isfinite(got) and got > float(pr[key]) + 0.5e-4 + 1e-9]
    return kept, sampled


def _holds(t, proof):
    """A table of programs: (the least holding force beyond the load as the proof simulated it,
    at the nodes and bounded over every cell, tools.table.proof.hold_bound; the margin it is
    held to) [N]; None for a 4/2 table."""
    if t.program is None or "hold" not in proof.node_figures:
        return None
    pr = t.metadata.get("promise") if isinstance(t.metadata.get("promise"), dict) else {}
    from tools.table.spec import default_hold_margin
    load = float((t.metadata.get("params") or {}).get("P", 700.0))
    need = pr.get("hold_margin_n", default_hold_margin(load))
    least = float(np.min(proof.node_figures["hold"]))
    if proof.hold_bound is not None:      # over every cell, not only at the nodes
        least = min(least, float(np.min(proof.hold_bound)))
    return least, float(need)


def _do_install(args) -> int:
    from firmware_sim.flash import FlashBanks
    from firmware_sim.table import check_promise
    from tools.table import load_image
    image, table = load_image(args.file, "table install")
    check_promise(table, args.max_impact)          # refused before the flash is touched
    banks = FlashBanks(args.flash)
    old = banks.table.sequence if banks.table else None
    t = banks.install(image)
    if args.json:
        print_json({"file": args.file, "flash_dir": args.flash, "sequence": t.sequence, "bank": banks.active,
                    "previous_sequence": old}, "table.install")
    else:
        print(f"installed table sequence {t.sequence} into bank {banks.active} of {args.flash} (was {old})")
    return 0
