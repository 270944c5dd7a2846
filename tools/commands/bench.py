"""``pneumohil bench``: start plant + controller on the bus, run cycles, record, report, plot."""
from __future__ import annotations

import sys
from dataclasses import replace

import dbc
from dbc.errors import ParameterError

from dbc.options import arg_number, arg_whole, check_directory, check_input, check_output

from .common import PLOT_SUFFIXES, print_json

__all__ = ["add_subparser"]


def add_subparser(sub) -> None:
    p = sub.add_parser("bench", help="plant + controller on the bus: cycles, recording, report",
                       description="Start the plant and the controller as separate processes on the bus, "
                                   "run extend/retract cycles, record every frame and report what happened "
                                   "at the end caps (computed from the recorded frames).")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario: [bench], [params], [bus], [faults]")
    p.add_argument("--cycles", type=arg_whole(1, 1000), help="extend/retract cycles, 1..1000 (default 1)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="default lockstep")
    p.add_argument("--scan-period", type=arg_number(0.1, 100.0, "ms"), metavar="MS",
                   help="controller scan period, 0.1..100 (default 1 ms)")
    p.add_argument("--extend", metavar="X1,X2",
                   help="extend braking start,end [mm] (default: computed for the cylinder by the table "
                        "generator's rule; 355,385 is the paper's baseline)")
    p.add_argument("--retract", metavar="X1,X2", help="retract braking start,end [mm] (default: computed)")
    p.add_argument("--program", metavar="TEMPLATE",
                   help="a switching program in place of the 4/2 map, for --param valve=2/2: a template's name "
                        "(cutoff, cutoff-counter, cutoff-curve, cutoff-curve-trap, crossover, 4/2, ...: "
                        "plant.program.TEMPLATES) or "
                        "its phases ([NAME=]P1,...,Pk/HOLD, e.g. cutoff=SE,CE,*CC/CE; a phase with a speed rule "
                        "CE>CS@0.03:1.5 or with a lead CE>CS@0.015:0.7:0.02; after a | the retract's own phases, "
                        "else its mirror; docs/air.md); --extend and --retract are then its coordinates [mm], as "
                        "many as it has phases less one, in the order met (e.g. --extend 250,364.4 --retract "
                        "150,35.6).  Not with --learn or --flash")
    p.add_argument("--first-extend", metavar="X1,...",
                   help="with --program: the coordinates of the first stroke, the extend from rest [mm], as many as "
                        "--extend (the controller's --first-extend); the later extends run --extend's (default: "
                        "--extend's for every extend)")
    p.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), metavar="MS",
                   help="lockstep: the plant applies each valve frame this long after its scan, as a bus would "
                        "(the simulator's SampledController delay; default 0)")
    p.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), metavar="MS",
                   help="dwell at each end [ms] (default 300)")
    p.add_argument("--timeout", type=arg_number(0.0, 3600.0, "s", lo_open=True), metavar="S",
                   help="limit of the whole run [s] (default 120)")
    p.add_argument("--preset", metavar="NAME", help="a named cylinder (plant.presets); --param on top of it")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="cylinder parameter in user units (mm, MPa, kg, N)")
    p.add_argument("--flash", metavar="DIR", help="controller's emulated flash: coordinates from its table")
    p.add_argument("--fmu", metavar="FILE.fmu", help="the plant node runs this FMU as its plant (docs/fmi.md); the "
                                                    "controller is told the cylinder of --preset/--param")
    p.add_argument("--map", dest="fmu_map", metavar="FILE.toml",
                   help="with --fmu: which FMU variable is which signal (default: the names of fmu export)")
    p.add_argument("--busy-wait", action="store_true",
                   help="realtime: the controller never sleeps and gets a CPU of its own (see docs/bench.md)")
    p.add_argument("--max-impact", type=arg_number(0.0, 10.0, "m/s", lo_open=True), metavar="M/S",
                   help="a stroke whose largest impact on either cap exceeds this fails the run "
                        "(default 0.15 m/s; exit status 3)")
    p.add_argument("--log", metavar="FILE", help="record every frame (.blf, .asc, or .log = candump format)")
    p.add_argument("--log-time", choices=("wall", "simulated"), default=None,
                   help="the recording's timestamps: wall clock (default) or, in lockstep, simulated time")
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="position, velocity, pressures and valve against time "
                                                     "(with --learn: the convergence, stroke by stroke)")
    p.add_argument("--compensate", action="store_true",
                   help="the controller predicts each crossing and places its valve edges early by the valve's "
                        "dead times (the cylinder's tau_on/tau_off) and the latency")
    p.add_argument("--learn", action="store_true",
                   help="commissioning: the controller learns the braking start from stroke to stroke "
                        "(compensating too); prints each stroke's impact and stores the learned record")
    p.add_argument("--profile", choices=("dbc", "canopen"), default=None,
                   help="the wire: dbc (our contract, default) or canopen (the plant as CiA 406/401 devices, the "
                        "controller their master; docs/canopen.md)")
    p.add_argument("--force-bus-load", action="store_true",
                   help="run even if the worst-case bus load at this scan and bitrate is over 100 %%")
    p.add_argument("--learned-dir", metavar="DIR",
                   help="where --learn keeps the learned record (default: --flash DIR, else ./pneumohil-learned)")
    dbc.add_bus_options(p, poll_spin_default="0 here: the bench's recorder must see every frame, and "
                                             "two spinning nodes starve it on a small machine")
    p.set_defaults(func=_do_bench)


def _scenario_tables(path: str) -> set:
    from .common import load_toml
    return set(load_toml(path, "--scenario"))


def scenario_from_args(args):
    from firmware_sim.node import parse_coords_mm, parse_pair_mm
    from tools.bench import Scenario, load_scenario
    if args.scenario:
        check_input(args.scenario, "--scenario")
    sc = load_scenario(args.scenario) if args.scenario else Scenario()
    ch = {}
    if args.cycles is not None:
        ch["cycles"] = args.cycles
    if args.clock:
        ch["clock"] = args.clock
    if args.scan_period is not None:
        ch["period"] = args.scan_period * 1e-3
    if args.program is not None:
        ch["program"] = args.program
    if args.latency is not None:
        ch["lockstep_latency"] = args.latency * 1e-3
    # the 4/2's two coordinates a stroke; a program's as many as it has phases less one
    program = args.program if args.program is not None else sc.program
    parse = parse_pair_mm if program is None else parse_coords_mm
    if args.extend:
        ch["extend"] = parse(args.extend, "--extend")
    if args.retract:
        ch["retract"] = parse(args.retract, "--retract")
    if args.first_extend:
        if program is None:
            raise ParameterError("--first-extend is for --program (a switching program's first stroke from rest)")
        ch["first_extend"] = parse_coords_mm(args.first_extend, "--first-extend")
    if args.dwell is not None:
        ch["dwell"] = args.dwell * 1e-3
    if args.timeout is not None:
        ch["timeout"] = args.timeout
    if args.max_impact is not None:
        ch["max_impact"] = args.max_impact
    if args.flash:
        ch["flash_dir"] = args.flash
    if args.fmu:
        ch["fmu"] = args.fmu
    if args.fmu_map:
        ch["fmu_map"] = args.fmu_map
    if args.busy_wait:
        ch["busy_wait"] = True
    if args.log_time:
        ch["log_time"] = args.log_time
    if args.force_bus_load:
        ch["force_bus_load"] = True
    if args.profile:
        ch["profile"] = args.profile
    if args.compensate:
        ch["compensate"] = True
    if args.learn:
        ch["learn"] = True
        ch["learned_dir"] = args.learned_dir or args.flash or sc.learned_dir or sc.flash_dir or "pneumohil-learned"
        if args.max_impact is None and sc.max_impact == type(sc)().max_impact:
            # commissioning: the first strokes of an untaught cylinder arrive at up to ~0.3 m/s by
            # design (the conservative start); the run fails only above that
            ch["max_impact"] = 0.3
    elif args.learned_dir:
        raise ParameterError("--learned-dir is for --learn")
    if args.poll_spin is not None:
        ch["poll_spin"] = dbc.poll_spin_from_args(args)
    if args.preset is not None:
        from dbc.options import nonempty
        from plant.presets import user_values
        nonempty(args.preset, "--preset")
        ch["params"] = {**user_values(args.preset), **sc.params}
    if args.param:
        from .common import param_items
        # converted and checked, naming the field, when the scenario is validated
        ch["params"] = {**ch.get("params", sc.params), **param_items(args.param)}
    explicit = any(getattr(args, k, None) for k in ("interface", "channel", "bitrate", "port", "bus_config",
                                                    "bus_kwargs"))
    if explicit or not (args.scenario and "bus" in _scenario_tables(args.scenario)):
        # the options, else the scenario's [bus], else python-can's own configuration, else the
        # embedded default
        cfg = dbc.bus_config_from_args(args)
        ch["bus"] = cfg
        if cfg.bitrate is not None:
            ch["bitrate"] = cfg.bitrate
    sc = replace(sc, **ch).validate()
    if sc.learn and sc.learned_dir:
        check_directory(sc.learned_dir, "--learned-dir")   # checked and made only once the rest is valid
    if sc.params:     # checked above (each value named); the scenario carries numbers, as TOML would
        sc = replace(sc, params={k: (v if k == "valve" else float(v)) for k, v in sc.params.items()})
    return sc


def _do_bench(args) -> int:
    from tools.bench import check_log_path, run_bench
    sc = scenario_from_args(args)
    if args.log:
        check_log_path(args.log)
    if args.plot:
        check_output(args.plot, "--plot", PLOT_SUFFIXES)

    def progress(done, want):
        if sys.stderr.isatty():
            print(f"\rstrokes {done}/{want}", end="", file=sys.stderr, flush=True)

    res = run_bench(sc, log_path=args.log, progress=progress)
    if sys.stderr.isatty():
        print("\r", end="", file=sys.stderr)
    rep = res.report
    # the report first: a plot that cannot be written (a full disk) loses no result
    if args.json:
        print_json(rep, "bench")
    else:
        print_report(rep)
        if args.log:
            print(f"frames recorded to {args.log}")
    sys.stdout.flush()
    if args.plot:
        if rep.get("learning"):
            from tools.plotting import plot_learning
            plot_learning(rep, args.plot)
        else:
            from tools.plotting import plot_bench
            plot_bench(res.frames, sc, args.plot)
        if not args.json:
            print(f"plot written to {args.plot}")
    return EXIT_STATUS.get(rep["outcome"], 1)


#: the bench's exit statuses: 0 every stroke arrived within the impact limit and held its end; 3
#: the run went through but a stroke hit a cap harder than --max-impact (or never arrived), or
#: its hold let the piston leave its stop; 1 the run did not go through (a FAULT, a node that
#: ended, the timeout); 2 bad input, nothing run
EXIT_STATUS = {"completed": 0, "impact limit exceeded": 3, "end not held": 3}


def _f(v, spec, none="-"):
    return none if v is None else format(v, spec)


def _record_line(rec: dict | None) -> str:
    """Where the learned record went: "stored" only when it is on flash (every write went through)."""
    if not rec:
        return "  not stored (no directory)"
    if rec.get("write_errors"):
        return (f"  NOT stored in {rec['directory']}: {rec['write_errors']} write(s) failed"
                + (f" ({rec['last_error']})" if rec.get("last_error") else "")
                + (f"; record {rec['sequence']} there is older" if rec.get("sequence") else ""))
    if not rec.get("stored", rec.get("sequence")):
        return f"  nothing stored in {rec['directory']} (no record written)"
    return f"  stored in {rec['directory']} (record {rec['sequence']})"


def print_report(rep: dict) -> None:
    print(f"bench: {rep.get('profile', 'dbc')} profile, {rep['clock']} clock, scan {rep['scan_period_ms']:g} ms, {rep['cycles']} cycle(s): "
          f"{rep['outcome']} - {rep['explanation']}")
    if rep.get("coordinates"):
        print(f"coordinates: {rep['coordinates']}")
    hdr = (f"{'stroke':<8} {'x1 mm':>7} {'reached':>7} {'arrive m/s':>10} {'max m/s':>8} {'impacts':>7} "
           f"{'back mm':>7} {'off mm':>6} {'rebound mm':>10} {'time s':>7} {'brake s':>7} {'brake @ mm':>10} {'sw.err mm':>9} "
           f"{'react ms':>8}  result")
    print(hdr)
    print("-" * len(hdr))
    for s in rep["strokes"]:
        print(f"{s['direction']:<8} {s['x1_mm']:7.2f} {'yes' if s['reached'] else 'NO':>7} "
              f"{_f(s['impact_velocity_m_s'], '10.4f')} {_f(s['max_impact_m_s'], '8.4f')} {s['impacts']:7d} "
              f"{_f(s['travel_back_mm'], '7.2f')} {_f(s.get('end_off_stop_mm'), '6.2f')} {s['rebound_mm']:10.2f} {_f(s['stroke_time_s'], '7.3f')} "
              f"{_f(s['braking_start_time_s'], '7.3f')} {_f(s['braking_start_position_mm'], '10.2f')} "
              f"{_f(s['switching_error_mm'], '9.3f')} {_f(s['reaction_latency_ms'], '8.2f')}  "
              f"{'ok' if s['ok'] else 'FAILED: ' + s['failure']}")
    air = rep.get("air") or {}
    if air.get("air_supply_nl") is not None:
        per = air.get("air_supply_nl_per_cycle")
        print(f"air: {air['air_supply_nl']:.2f} NL from the supply (ISO 8778)"
              + (f", {per:.2f} NL per cycle" if per is not None else "")
              + "; per stroke: " + ", ".join(f"{s['air_supply_nl']:.2f}" for s in rep["strokes"]
                                             if s.get("air_supply_nl") is not None))
    sc = rep["scan"]
    if sc:
        vi = sc.get("valve_interval_ms", {})
        print(f"scan: max scan time {_f(sc.get('max_scan_time_ms'), '.3f')} ms, max lateness "
              f"{_f(sc.get('max_lateness_ms'), '.3f', 'saturated')} ms, overruns {_f(sc.get('overruns'), 'd', 'saturated')}, "
              f"valve frame interval p50/p99/max {_f(vi.get('p50'), '.3f')}/{_f(vi.get('p99'), '.3f')}/"
              f"{_f(vi.get('max'), '.3f')} ms, final state {sc.get('final_state', '-')} ({sc.get('fault', '-')})")
        if sc.get("saturated_on_the_wire"):
            print(f"      ({', '.join(sc['saturated_on_the_wire'])} hit the limit of its ControllerStatus signal; "
                  f"shown from {sc.get('source')})")
    w = rep["wire"]
    if w.get("bus"):
        print(f"bus: {w['bus']}")
    dur = w["duration_simulated_s"] if w["duration_simulated_s"] is not None else w["duration_wall_s"]
    base = "simulated" if w["duration_simulated_s"] is not None else "wall-clock"
    print(f"wire: {w['frames']} frames in {dur:.2f} s ({base}), bus load {w['bus_load_percent']:.1f} % at "
          f"{w['bitrate_bit_s'] // 1000} kbit/s (worst-case stuffing); valve frames missing {w['valve_frames_missing']}, "
          f"repeated {w['valve_frames_repeated']}, late {w['valve_frames_late']}; malformed {w['malformed']}, "
          f"unknown {w['unknown']}, malformed datagrams {w.get('malformed_datagrams', 0)}"
          + "".join(f"; {n} {k} frame(s) dropped: values the plant cannot have"
                    for k, n in sorted((w.get("implausible_frames") or {}).items()))
          + "".join(f"; {n} {k} frame(s) on a contested counter, not used"
                    for k, n in sorted((w.get("contested_frames") or {}).items())))
    if w.get("canopen"):
        co = w["canopen"]
        print(f"canopen: {co['frames']} frames on the wire, bus load {co['bus_load_percent']:.1f} % without the "
              f"controller's {co['image_frames']} image frames (its cyclic frames at this SYNC: "
              f"{co['cyclic_bus_load_percent']:.1f} %, the rest configuration, heartbeats, EMCY); the line above reads them as the contract's frames")
        em = co.get("emcy") or {}
        print(f"canopen: EMCY {em.get('frames', 0)} frames, {em.get('errors', 0)} errors"
              + (" (" + ", ".join(f"{n} x {c}" for c, n in em["by_code"].items()) + ")" if em.get("by_code") else ""))
    ff = rep.get("foreign_frames") or {}
    if ff.get("count"):
        print(f"foreign frames: {ff['count']} (" + ", ".join(f"{n} {k}" for k, n in sorted(ff["by_kind"].items()))
              + ")" + (f"; {ff['plant']}" if ff.get("plant") else ""))
        for f in ff["frames"]:
            print(f"  at {f['t_s']:.3f} s: {f['message']} {f['what']} [{f['kind']}]"
                  + (f": {f['effect']}" if f.get("effect") else ""))
    comp = rep.get("compensation")
    if comp:
        print(f"compensation: edges {comp['latency_ms']:g} ms latency + dead time (on {comp['tau_on_ms']:g} ms, "
              f"off {comp['tau_off_ms']:g} ms) early")
    lr = rep.get("learning")
    if lr:
        print("learning, stroke by stroke (what the controller measured; the impacts above are the plant's):")
        for i, h in enumerate(lr["history"], 1):
            print(f"  {i:3d} {h['direction']:<8} x1 {h['correction_mm']:+7.3f} mm: arrival {h['arrival_m_s']:.4f} m/s"
                  + (" TURNED BACK" if h["turned_back"] else "") + f" -> next {h['next_correction_mm']:+7.3f} mm "
                  f"({h['mode']})" + (f"\n      x1 HELD: {h['clamped']}" if h.get("clamped") else ""))
        for k, d in lr["directions"].items():
            print(f"  learned {k}: {d['correction_mm']:+.3f} mm ({d['mode']}, {d['strokes']} strokes, "
                  f"{d['turn_backs']} turn-backs)")
        rec = lr.get("record")
        print(_record_line(rec))
    for e in rep.get("events", []):
        print(f"event: {e}")
    if rep.get("relay"):
        print("relay: " + ", ".join(f"{k} {v}" for k, v in sorted(rep["relay"].items())))
