"""Switching programs on the bench: the controller node runs a program scan by scan, the plant
node drives the independent ports from the ValveCommand frame's port solenoids, and a lockstep
bench of a program cycle equals its sampled simulation (impacts to the wire's 0.1 mm/s, the air
bill to the PlantAir frame's 1e-7 kg)."""
from __future__ import annotations


import pytest

import dbc
from dbc.errors import ParameterError
from dbc.nodecli import Parser
from dbc.valves import port_state
from firmware_sim.node import add_arguments, settings_from_args, valve_signals
from firmware_sim.program import (ControlProgram, Direction, InputImage, OutputImage, Phase, parse_program,
                                  program_plans)
from plant import CylinderParams, SampledController, simulate_cycle
from plant.program import template, simulate_program_cycle
from tools.bench import Scenario, node_args, run_bench
from tools.cli import main
from tools.programs import plant_program, program_text

#: the cutoff cycle of the tests: the paper's cylinder with 2/2 valves; extend cut off at 250 mm,
#: closed at 364.4 mm; retract cut off at 80 mm and closed at 30 mm (the mirror of the extend's,
#: 150/35.6 mm, leaves the second extend stalled mid-stroke: the bench would never complete)
EXT, RET = (0.25, 0.3644), (0.08, 0.03)
LOCKSTEP = SampledController(1e-3, 0.2e-3, 1e-5)   # 1 ms scan, 0.2 ms to the valve, the wire's 0.01 mm
q = lambda v: int(round(v * 1e4))                  # noqa: E731  (the DBC's 0.1 mm/s)


def _strokes_equal(report_strokes, sim_strokes) -> None:
    """Each bench stroke as its simulated one: arrived, its impacts to the wire's 0.1 mm/s, their
    count, and its supply air to the PlantAir frame's 1e-7 kg."""
    assert len(report_strokes) == len(sim_strokes)
    for s, r in zip(report_strokes, sim_strokes):
        assert s["reached"] and r.reached
        assert q(s["impact_velocity_m_s"]) == q(r.final_velocity)
        assert q(s["max_impact_m_s"]) == q(r.max_impact)
        assert s["impacts"] == r.impacts
        assert s["air_supply_kg"] == pytest.approx(r.air_supply, abs=1.01e-7)


def _img(x, ext=False, ret=False):
    return InputImage(position=x, end_extended=ext, end_retracted=ret, valid=True, kinematics_age=0.0)


def _cutoff_cycle(cycles, controller, ext=EXT, dwell=0.3):
    """The sampled simulation of the tests' cutoff cycle (extend ``ext``, retract RET)."""
    return simulate_program_cycle(CylinderParams(valve=4), (template("cutoff", "extend"), list(ext)),
                                  (template("cutoff", "retract"), list(RET)), cycles=cycles, dwell=dwell, settle=0.5,
                                  controller=controller)


def _cutoff_plans():
    return program_plans(parse_program(program_text("cutoff", 4)), EXT, RET)


# -- the controller's program ----------------------------------------------------------------------
def test_a_template_is_written_out_as_phases_and_read_back():
    assert program_text("cutoff", 4) == "cutoff=SE,CE,*CC/CE"
    spec = parse_program("cutoff=SE,CE,*CC/CE")
    assert spec.states == (port_state("SE"), port_state("CE"), port_state("CC")) and spec.hold == port_state("CE")
    assert spec.brake == 2 and parse_program(spec.text()) == spec
    p = plant_program(spec.text(), 4)
    t = template("cutoff")
    assert (p.states, p.hold, p.brake) == (t.states, t.hold, t.brake)
    assert program_text("4/2", 0) == "4/2"                 # the paper's map on a directional valve
    assert program_text("4/2", 4) == "4/2=SE,*ES,SE/SE"   # the 4/2 on 2/2 valves
    for bad, why in (("SE,CE", "then / and the state"), ("SE,*CE,*CC/CE", "one braking phase"),
                     ("SE,SC,XX/CE", "two letters"), ("SE,CE,CC/SEX2", "two letters")):
        with pytest.raises(ParameterError, match=why):
            parse_program(bad)


def test_the_program_phase_is_the_region_of_the_position_and_the_hold_follows_the_arrival():
    prog = ControlProgram(None, dwell_scans=3, plans=_cutoff_plans())
    assert prog.idle_output().valve == port_state("EC") and prog.idle_output().ports   # the retract's hold
    prog.command(Direction.EXTEND, cycles=1)
    outs = [prog.run(_img(x)) for x in (0.01, 0.2499, 0.25, 0.3643, 0.3644, 0.39)]
    assert [o.valve for o in outs] == [port_state(s) for s in ("SE", "SE", "CE", "CE", "CC", "CC")]
    assert [o.phase for o in outs] == [Phase.ACCELERATION] * 4 + [Phase.BRAKING] * 2
    assert [o.step for o in outs] == [0, 0, 1, 1, 2, 2]
    o = prog.run(_img(0.39, ext=True))
    assert (o.valve, o.phase) == (port_state("CE"), Phase.POSITIONING)
    assert prog.run(_img(0.2)).valve == port_state("CE")   # pushed off the cap: still held
    o = prog.run(_img(0.39))                               # the third scan of the dwell: the retract
    assert o.direction == Direction.RETRACT and o.valve == port_state("ES")
    outs = [prog.run(_img(x)) for x in (0.08, 0.0799, 0.03, 0.0299)]
    # retracting a coordinate belongs to the phase before it until the piston is below it
    assert [o.valve for o in outs] == [port_state(s) for s in ("ES", "EC", "EC", "CC")]


def test_the_controller_writes_a_state_as_its_port_solenoids():
    sig = valve_signals(OutputImage(port_state("SE"), ports=True), 4)
    assert sig == {"ValveY": 0, "ValveY2": 0, "ValveS1": 1, "ValveE1": 0, "ValveS2": 0, "ValveE2": 1, "ValveX": 0}
    assert not any(valve_signals(OutputImage(port_state("SE"), ports=True, deenergised=True), 4).values())
    assert valve_signals(OutputImage(1), 4)["ValveS2"] == 1          # a fault output "retract": ES
    assert valve_signals(OutputImage(1), 0) == {"ValveY": 1, "ValveY2": 0, **{s: 0 for s in
                                                ("ValveS1", "ValveE1", "ValveS2", "ValveE2", "ValveX")}}
    with pytest.raises(ParameterError, match="port state"):
        valve_signals(OutputImage(9, ports=True), 0)


# -- the plant: the port solenoids, a contradiction refused ----------------------------------------
def _plant(valve=4):
    from plant.node import PlantModel, PlantNode
    net = dbc.Network(None)
    node = PlantNode(net, PlantModel(CylinderParams(valve=valve)), "lockstep", 1e-3)
    node.publish = lambda names: None          # no bus: what it would send is not the point here
    return net, node


def _valve_frame(k, **on):
    sig = {"ValveY": 0, "Direction": 1, "Phase": 1, "CtrlState": 1, "Lockstep": 1, "ScanCounter": k, "ValveY2": 0,
           "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0}
    return dbc.make_message("ValveCommand", {**sig, **on})


def test_the_plant_drives_the_ports_from_the_solenoids_and_refuses_a_chamber_open_both_ways():
    net, node = _plant()
    assert node.model.valve == 0.0                      # power-up: every valve closed
    net.inject(_valve_frame(0, ValveS1=1, ValveE2=1))
    assert node.model.valve == port_state("SE") and node.stats["steps"] == 1
    net.inject(_valve_frame(1, ValveS1=1, ValveE1=1, ValveE2=1))
    assert node.stats["steps"] == 1 and node.stats["refused_frames"] == 1 and node.model.valve == port_state("SE")
    assert net.malformed == 1 and any("ValveS1 and ValveE1 both on" in r for r in net.malformed_reasons)
    net.inject(_valve_frame(1, ValveY=1))               # a 4/2 controller's frame on 2/2 valves
    assert node.stats["refused_frames"] == 2 and node.stats["steps"] == 1
    net.inject(_valve_frame(1, ValveE1=1, ValveS2=1))   # the controller's next frame: taken
    assert node.stats["steps"] == 2 and node.model.valve == port_state("ES")
    net, node = _plant(0)
    net.inject(_valve_frame(0, ValveS1=1))              # port solenoids for a 4/2
    assert node.stats["refused_frames"] == 1 and node.stats["steps"] == 0


def test_the_lockstep_latency_delays_each_frame_into_its_period():
    from plant.node import PlantModel, PlantNode
    node = PlantNode(dbc.Network(None), PlantModel(CylinderParams()), "lockstep", 1e-3, latency=2.3e-3)
    cmds = [node._changes(0.0, (k, 0, None)) for k in range(4)]
    assert cmds[0] == cmds[1] == [] and cmds[2] == [(pytest.approx(0.3e-3), (0, 0, None))]
    node = PlantNode(dbc.Network(None), PlantModel(CylinderParams()), "lockstep", 1e-3, latency=0.6e-3)
    assert node._changes(0.5e-3, "a") == []                       # 0.6 + 0.5 ms: into the next period
    assert node._changes(0.0, "b") == [(pytest.approx(0.1e-3), "a"), (pytest.approx(0.6e-3), "b")]
    with pytest.raises(ParameterError, match="lockstep"):
        PlantNode(dbc.Network(None), PlantModel(CylinderParams()), "realtime", 1e-3, latency=1e-3)


# -- refused before any process starts ---------------------------------------------------------------
PROG = dict(params={"valve": "2/2"}, program="cutoff", extend=EXT, retract=RET)


@pytest.mark.parametrize("change,why", [
    (dict(params={}), "independent-port states: it runs on valve 2/2"),
    (dict(params={"valve": "5/3-closed"}), "independent-port states: it runs on valve 2/2"),
    (dict(program="crossover", extend=(0.01, 0.25, 0.3644), retract=(0.39, 0.08, 0.03)), "cross-over"),
    (dict(learn=True), "learn runs the 4/2 program only"),
    (dict(flash_dir="."), "a flashed table brings its own program"),
    (dict(extend=(0.25,)), "takes 2 extend coordinate"),
    (dict(retract=(0.03, 0.08)), r"retract \(--retract\): .*not in the order of travel"),
    (dict(extend=(0.25, 0.395)), r"extend \(--extend\): .*outside the stroke"),
    (dict(extend=None), "give extend"),
    (dict(program="sawtooth"), "unknown program template 'sawtooth'"),
    (dict(program=None), "valve 2/2 .* runs a switching program"),
    (dict(clock="realtime", lockstep_latency=2e-4), "lockstep_latency is for the lockstep clock"),
    (dict(first_extend=(0.25,)), "takes 2 first_extend coordinate"),
    (dict(first_extend=(0.3644, 0.25)), r"first_extend \(--first-extend\): .*not in the order of travel"),
    (dict(first_extend=(0.25, 0.395)), r"first_extend \(--first-extend\): .*outside the stroke"),
    (dict(params={"valve": "5/3-closed"}, program=None, extend=(0.355, 0.385), retract=(0.045, 0.015),
          first_extend=(0.355, 0.385)), "first_extend .* is for a switching program"),
])
def test_a_bench_of_a_program_is_refused_by_name_before_anything_starts(bus_cfg, monkeypatch, change, why):
    import tools.bench as bench
    started = []
    monkeypatch.setattr(bench.NodeProcess, "start", lambda self: started.append(self) or self)
    with pytest.raises(ParameterError, match=why):
        run_bench(Scenario(bus=bus_cfg, **{**PROG, **change}))
    assert not started


def _controller(argv):
    p = Parser(prog="firmware")
    add_arguments(p)
    return settings_from_args(p.parse_args(argv))


@pytest.mark.parametrize("argv,why", [
    (["--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,364.4", "--retract", "80,30"],
     "it runs on --valve 2/2, this controller drives a 4/2 valve"),
    (["--valve", "2/2"], "--valve 2/2 .* give --program"),
    (["--valve", "2/2", "--program", "cutoff"], "a template's name is resolved by pneumohil firmware"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,364.4", "--retract", "80,30",
      "--learn", "--stroke", "400"], "--learn runs the 4/2 program only"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,364.4", "--retract", "80,30",
      "--flash", "f", "--stroke", "400", "--mass", "200", "--pressure", "0.6"], "a flashed table brings its own program"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250", "--retract", "80,30"],
     "it takes 2 coordinate\\(s\\) a stroke, --extend gives 1"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,364.4", "--retract", "30,80"],
     "--retract coordinates 30, 80 mm are not in the order of travel"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,394", "--retract", "80,30"],
     "--extend coordinate 2 = 394 mm is outside the stroke"),
    (["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE"], "give --extend and --retract"),
])
def test_the_controller_refuses_a_program_it_cannot_run_by_name(argv, why):
    with pytest.raises(ParameterError, match=why):
        _controller(argv)


def test_pneumohil_firmware_takes_a_templates_name_and_refuses_a_bad_one(capsys, monkeypatch):
    import firmware_sim.node as fw
    seen = []
    monkeypatch.setattr(fw, "run_from_args", lambda args: seen.append(settings_from_args(args)) or 0)
    assert main(["firmware", "--valve", "2/2", "--program", "cutoff", "--extend", "250,364.4",
                 "--retract", "80,30"]) == 0
    plans = seen[0][2].plans
    assert plans[Direction.EXTEND].describe() == "SE -> CE -> CC, hold CE"
    assert plans[Direction.RETRACT].describe() == "ES -> EC -> CC, hold EC"
    assert plans[Direction.RETRACT].coords == (0.08, 0.03)
    monkeypatch.undo()
    assert main(["firmware", "--valve", "2/2", "--program", "sawtooth", "--extend", "1", "--retract", "1"]) != 0
    assert "unknown program template 'sawtooth'" in capsys.readouterr().err


def test_the_bench_passes_the_program_written_out_and_the_latency_to_its_nodes():
    sc = Scenario(**PROG, lockstep_latency=0.2e-3).validate()
    a = node_args(sc, "controller")
    assert a[a.index("--program") + 1] == "cutoff=SE,CE,*CC/CE" and a[a.index("--valve") + 1] == "2/2"
    assert a[a.index("--extend") + 1] == "250.000000,364.400000"
    assert "--latency" not in a and node_args(sc, "plant")[node_args(sc, "plant").index("--latency") + 1] == "0.2"
    coords, _, settings, _ = _controller(a)
    assert coords is None and settings.plans[Direction.EXTEND].coords == EXT
    assert "--program" not in node_args(Scenario(extend=(0.355, 0.385), retract=(0.045, 0.015)), "controller")
    assert "--first-extend" not in a


def test_the_bench_passes_the_first_strokes_coordinates_to_the_controller():
    sc = Scenario(**PROG, first_extend=(0.25, 0.3654)).validate()
    a = node_args(sc, "controller")
    assert a[a.index("--first-extend") + 1] == "250.000000,365.400000"
    _, _, settings, _ = _controller(a)
    plan = settings.plans[Direction.EXTEND]
    assert plan.coords == EXT and plan.first_coords == (0.25, 0.3654)


def test_a_scenario_file_and_the_bench_options_take_first_extend_and_refuse_it_without_a_program(tmp_path):
    from tools.bench import load_scenario
    from tools.commands.bench import scenario_from_args
    f = tmp_path / "s.toml"
    f.write_text('[bench]\nprogram = "cutoff"\nextend = [250, 363.4]\nretract = [80, 30]\n'
                 'first_extend = [250, 364.4]\n[params]\nvalve = "2/2"\n')
    sc = load_scenario(str(f)).validate()
    assert sc.first_extend == pytest.approx((0.25, 0.3644)) and sc.extend == pytest.approx((0.25, 0.3634))
    f.write_text('[bench]\nextend = [355, 385]\nfirst_extend = [355, 385]\n')
    with pytest.raises(ParameterError, match="first_extend is for a switching program"):
        load_scenario(str(f))
    p = Parser(prog="pneumohil")
    sub = p.add_subparsers()
    from tools.commands.bench import add_subparser
    add_subparser(sub)
    args = p.parse_args(["bench", "--param", "valve=2/2", "--program", "cutoff", "--extend", "250,363.4",
                         "--retract", "80,30", "--first-extend", "250,364.4"])
    assert scenario_from_args(args).first_extend == pytest.approx((0.25, 0.3644))
    args = p.parse_args(["bench", "--extend", "355,385", "--first-extend", "355,385"])
    with pytest.raises(ParameterError, match="--first-extend is for --program"):
        scenario_from_args(args)


# -- the bench equals the simulation -----------------------------------------------------------------
def test_a_lockstep_bench_of_the_cutoff_cycle_equals_its_sampled_simulation(bus_cfg):
    """Two cycles of the cutoff program (1 ms scan, 0.2 ms latency, 300 ms dwell): every stroke's
    impacts to the wire's 0.1 mm/s, and its supply air, from the plant's PlantAir frames, to the
    frame's 1e-7 kg (the retract strokes land hard: the limit is lifted, this is about equality)."""
    res = run_bench(Scenario(bus=bus_cfg, **PROG, cycles=2, dwell=0.3, lockstep_latency=0.2e-3, max_impact=10.0,
                             timeout=120.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    sim = _cutoff_cycle(2, LOCKSTEP)
    assert len(sim.strokes) == 4
    _strokes_equal(rep["strokes"], sim.strokes)
    for s, r in zip(rep["strokes"], sim.strokes):
        assert s["stroke_time_s"] == pytest.approx(r.stroke_time, abs=1.01e-3)
        assert s["held"] and s["end_off_stop_mm"] <= 0.1         # each hold kept its piston on its stop
    per_cycle = [sim.strokes[i].air_supply + sim.strokes[i + 1].air_supply for i in (0, 2)]
    assert rep["air"]["cycle_air_supply_kg"] == pytest.approx(per_cycle, abs=2.01e-7)
    assert rep["air"]["air_supply_kg_per_cycle"] == pytest.approx(sum(per_cycle) / 2, abs=2.01e-7)
    # the braking start reported is the program's braking phase (chamber 2 closed at 364.4 mm)
    assert rep["strokes"][0]["braking_start_time_s"] == pytest.approx(sim.strokes[0].braking_start_time, abs=1.01e-3)


@pytest.mark.parametrize("program,cycles,dwell,bad", [
    ("cutoff=SE,CE,*CC/CE|ES,EC,*CC/SE", 1, 0.3, "retract"),
    ("cutoff=SE,CE,*CC/ES|ES,EC,*CC/ES", 2, 0.15, "extend"),
], ids=["retract-held-SE", "extend-held-ES-in-cycles"])
def test_a_bench_whose_hold_lets_the_piston_leave_its_stop_fails_by_name(bus_cfg, program, cycles, dwell, bad):
    """A hold that drives the piston away: a retract held SE (chamber 1 supplied, chamber 2
    exhausted, as the retract runs it) goes 270 mm back off the retracted stop during the dwell
    and the settle; an extend held ES, 70 mm off the extended one in each 150 ms dwell of the
    cycles.  Every stroke arrived within the limit, yet the run is no success: each such stroke
    says it did not hold its end and how far off its stop it was, and the outcome is "end not
    held" (exit status 3, as a stroke over the limit); the other direction's hold is held.  The
    hold is judged in simulated time: lockstep runs faster than real time, and judged by the
    wall clock the dwells of the cycles went unjudged and the extends passed."""
    from tools.commands.bench import EXIT_STATUS
    res = run_bench(Scenario(bus=bus_cfg, params={"valve": "2/2"}, program=program, extend=EXT, retract=RET,
                             cycles=cycles, dwell=dwell, lockstep_latency=0.2e-3, max_impact=10.0, timeout=120.0))
    rep = res.report
    assert rep["outcome"] == "end not held" and EXIT_STATUS[rep["outcome"]] == 3, rep["explanation"]
    assert len(rep["strokes"]) == 2 * cycles
    for i, r in enumerate(rep["strokes"]):
        assert r["reached"] and r["max_impact_m_s"] < 10.0 and r["held"] is not None, r
        if r["direction"] != bad:
            assert r["ok"] and r["held"] and r["end_off_stop_mm"] <= 0.1, r
            continue
        assert not r["ok"] and r["held"] is False and r["end_off_stop_mm"] > 50.0, r
        last = i == len(rep["strokes"]) - 1
        assert r["failure"].startswith("did not hold its end: ") and \
            f"mm off its stop when {'the run ended' if last else 'the next stroke began'}" in r["failure"]
        assert f"stroke {i + 1} ({bad}) did not hold its end" in rep["explanation"]


#: a cycle whose first stroke has coordinates of its own: from rest chamber 2 closes at 364.4 mm,
#: after a dwell at 363.4 mm (the cycle's extend starts with chamber 2 nearer the atmosphere)
FIRST, IN_CYCLE = (0.25, 0.3644), (0.25, 0.3634)


@pytest.mark.parametrize("compensate", [False, True], ids=["at-the-scans", "compensated"])
def test_a_lockstep_bench_with_first_stroke_coordinates_equals_its_sampled_simulation(bus_cfg, compensate):
    """Two cycles with a 300 ms dwell, the first extend at its own coordinates, the second at the
    cycle's: every stroke's impacts to the wire's 0.1 mm/s and its air to the PlantAir frame's
    1e-7 kg, as the sampled simulation with ``first``; and the first extend is not the one the
    in-cycle coordinates would make."""
    res = run_bench(Scenario(bus=bus_cfg, **{**PROG, "extend": IN_CYCLE}, first_extend=FIRST, cycles=2, dwell=0.3,
                             lockstep_latency=0.2e-3, max_impact=10.0, compensate=compensate, timeout=120.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    ctl = SampledController(1e-3, 0.2e-3, compensate=True) if compensate else LOCKSTEP
    sim = simulate_program_cycle(CylinderParams(valve=4), (template("cutoff", "extend"), list(IN_CYCLE)),
                                 (template("cutoff", "retract"), list(RET)), cycles=2, dwell=0.3, settle=0.5,
                                 controller=ctl, first=list(FIRST))
    same = simulate_program_cycle(CylinderParams(valve=4), (template("cutoff", "extend"), list(IN_CYCLE)),
                                  (template("cutoff", "retract"), list(RET)), cycles=2, dwell=0.3, settle=0.5,
                                  controller=ctl)
    assert len(sim.strokes) == 4
    _strokes_equal(rep["strokes"], sim.strokes)
    assert q(sim.strokes[0].final_velocity) != q(same.strokes[0].final_velocity)
    # the first extend's braking starts at its own braking end, the second's at the cycle's
    assert abs(rep["strokes"][0]["braking_start_position_mm"] * 1e-3 - FIRST[1]) < 0.6e-3
    assert abs(rep["strokes"][2]["braking_start_position_mm"] * 1e-3 - IN_CYCLE[1]) < 0.6e-3


def test_a_lockstep_bench_of_a_compensated_program_equals_its_sampled_simulation(bus_cfg):
    """The compensating controller on a program: a timestamped edge at each coordinate's predicted
    crossing, on the bench as in the simulation (one cycle, 0.2 ms latency, 300 ms dwell)."""
    res = run_bench(Scenario(bus=bus_cfg, **PROG, cycles=1, dwell=0.3, lockstep_latency=0.2e-3, max_impact=10.0,
                             compensate=True, timeout=120.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    sim = _cutoff_cycle(1, SampledController(1e-3, 0.2e-3, compensate=True))
    plain = _cutoff_cycle(1, LOCKSTEP)
    assert len(sim.strokes) == 2
    _strokes_equal(rep["strokes"], sim.strokes)
    # compensated, chamber 2 closes at the coordinate; at the scans it closes late, and the
    # extend arrives harder (0.024 against 0.051 m/s)
    assert abs(sim.strokes[0].braking_start_position - EXT[1]) < 20e-6
    assert plain.strokes[0].braking_start_position - EXT[1] > 0.1e-3
    assert sim.strokes[0].final_velocity < 0.04 < plain.strokes[0].final_velocity


def test_a_lockstep_4_2_bench_with_a_latency_equals_the_sampled_simulation(bus_cfg):
    """The latency is the plant's, whatever the program: the paper's 4/2 with 0.2 ms to the valve."""
    e, r = (0.37173, 0.39), (0.0272, 0.01)
    res = run_bench(Scenario(bus=bus_cfg, extend=e, retract=r, cycles=1, dwell=0.3, lockstep_latency=0.2e-3,
                             max_impact=10.0, timeout=90.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    sim = simulate_cycle(CylinderParams(), e, r, cycles=1, dwell=0.3, settle=0.5, controller=LOCKSTEP, record=False)
    for s, st in zip(rep["strokes"], sim.strokes, strict=True):
        assert q(s["impact_velocity_m_s"]) == q(st.final_velocity) and s["impacts"] == st.impacts


def test_the_controllers_mirror_of_a_state_is_the_simulators():
    from dbc.valves import port_mirror
    from plant.program import mirror_state
    assert [port_mirror(c) for c in range(32)] == [mirror_state(c) for c in range(32)]


def test_the_report_names_the_program_and_its_coordinates():
    """A program's bench says which program ran and every coordinate it switched at (a review
    found only its last coordinate in the report)."""
    from tools.bench import Scenario, resolve_coordinates
    sc = Scenario(params={"valve": "2/2"}, program="cutoff", extend=(0.25, 0.3644), retract=(0.08, 0.03))
    _, how = resolve_coordinates(sc)
    assert "program cutoff" in how and "250, 364.4 mm" in how and "80, 30 mm" in how


@pytest.mark.timing
@pytest.mark.parametrize("compensate", [False, True], ids=["at-the-scans", "compensated"])
def test_a_realtime_bench_of_a_program_runs_its_cycle_within_the_wall_clocks_envelope(bus_cfg, compensate):
    """The cutoff cycle on the wall clock (braking end 1.6 mm late of the cliff, where the impact
    grows smoothly with a late switching): every stroke arrives, the extend's impact between the
    sampled simulation's with the valve reaching 0 and 10 ms after the scan (a loaded 2-core
    machine's wall clock), the air from the PlantAir frames within 3 % of the simulation's, the
    scan at its 1 ms."""
    ext = (0.25, 0.366)
    res = run_bench(Scenario(bus=bus_cfg, params={"valve": "2/2"}, program="cutoff", extend=ext, retract=RET,
                             cycles=1, dwell=0.2, clock="realtime", compensate=compensate, input_timeout=0.3,
                             watchdog_time=0.05, max_impact=10.0, timeout=60.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    assert all(s["reached"] for s in rep["strokes"]) and len(rep["strokes"]) == 2
    sims = [_cutoff_cycle(1, SampledController(1e-3, d, 1e-5), ext, dwell=0.2) for d in (0.0, 10e-3)]
    v = [s.strokes[0].final_velocity for s in sims]
    assert min(v) - 0.03 <= rep["strokes"][0]["impact_velocity_m_s"] <= max(v) + 0.03, (v, rep["strokes"][0])
    air = sims[0].strokes[0].air_supply + sims[0].strokes[1].air_supply
    assert rep["air"]["air_supply_kg_per_cycle"] == pytest.approx(air, rel=0.03)
    assert rep["scan"]["valve_interval_ms"]["p50"] == pytest.approx(1.0, abs=0.1)
