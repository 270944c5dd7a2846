"""A phase that sees the speed (dbc.valves.SpeedRule): at each scan of the phase the valve takes
the rule's state while the piston is faster than a braking curve to the stop, the phase's own
state otherwise.  The program text carries it (``CE>CS@0.03:1.5``), the plant's Program and the
controller's PhasePlan mirror it for the retract, the sampled kernel and the controller decide
alike (a lockstep bench equals the sampled simulation), and the event mode, which switches at
positions only, refuses it by name."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from dbc.errors import ParameterError
from dbc.valves import SpeedRule, braking_curve, parse_phase, phase_text, port_state
from firmware_sim.program import Direction, InputImage, parse_program, program_plans
from plant import CylinderParams, SampledController
from plant.program import Program, ports_program, simulate_program, simulate_program_cycle, template
from tools.bench import Scenario, run_bench
from tools.programs import plant_program, program_text

LOCKSTEP = SampledController(1e-3, 0.2e-3, 1e-5)   # 1 ms scan, 0.2 ms to the valve, the wire's 0.01 mm
EXT, RET = (0.28, 0.30), (0.20, 0.10)               # cutoff at 280 / 200 mm, the curve from 300 / 100 mm
q = lambda v: int(round(v * 1e4))                   # noqa: E731  (the DBC's 0.1 mm/s)


# -- the text and the program ------------------------------------------------------------------------
def test_a_phase_with_a_speed_rule_is_written_and_read_back():
    assert parse_phase("CE>CS@0.03:1.5") == (port_state("CE"), SpeedRule("CS", 0.03, 1.5))
    assert parse_phase("SE") == (port_state("SE"), None)
    assert phase_text(*parse_phase("CE>CS@0.03:1.5")) == "CE>CS@0.03:1.5"
    # the numbers written back exactly (the bench gives the controller the text: the same curve to
    # the bit), codes taken as codes
    exact = "CE>CS@0.0123456789:1.23456789"
    assert phase_text(*parse_phase(exact)) == exact
    assert parse_phase("8>4@0.05:2") == parse_phase("CE>CS@0.05:2")
    assert phase_text(*parse_phase("CE>CS@0.05:2.0")) == "CE>CS@0.05:2"
    # a lead (the speed compared is the one that far ahead at the acceleration estimate): a third
    # number, written back exactly, none when 0 (the rule of before, to the bit)
    assert parse_phase("CE>CS@0.03:1.5:0.01") == (port_state("CE"), SpeedRule("CS", 0.03, 1.5, 0.01))
    assert phase_text(*parse_phase("CE>CS@0.03:1.5:0.0123456789")) == "CE>CS@0.03:1.5:0.0123456789"
    assert parse_phase("CE>CS@0.03:1.5:0") == parse_phase("CE>CS@0.03:1.5")
    assert phase_text(*parse_phase("CE>CS@0.03:1.5:0")) == "CE>CS@0.03:1.5"
    assert SpeedRule("CS", 0.03, 1.5, 0.01).mirror() == SpeedRule("SC", 0.03, 1.5, 0.01)
    spec = parse_program("c=SE,CE,*CE>CS@0.03:1.5/CE")
    assert spec.rules == (None, None, SpeedRule("CS", 0.03, 1.5)) and spec.brake == 2
    assert parse_program(spec.text()) == spec
    assert program_text("cutoff-curve", 4) == "cutoff-curve=SE,CE,*CE>CS@0.03:1.5/CE"
    # the simulator's program of that text is the template's, and its mirror swaps the rule's chambers
    assert plant_program(program_text("cutoff-curve", 4), 4) == template("cutoff-curve")
    ret = template("cutoff-curve", "retract")
    assert ret.describe() == "ES -> EC -> EC>SC@0.03:1.5, hold EC"
    assert ret.mirror() == template("cutoff-curve")


@pytest.mark.parametrize("text,why", [
    ("CE>CS@0:1.5", "speed at the stop must be a number within"),
    ("CE>CS@0.03:-1", "deceleration must be a number within"),
    ("CE>CS@nan:1", "speed at the stop must be a number within"),
    ("CE>CS@x:1", "are numbers"),
    ("CE>CS0.03:1", "STATE>BRAKE@V_STOP:DECEL"),
    ("CE>SSE@0.03:1", "two letters"),
    ("CE>SEX@0.03:1", None),                 # a valid state (the cross-over opened): taken
    ("CE>CE@0.03:1", "the phase's own \\(CE\\): it would do nothing"),
    ("CE>CS@3.3:1", "speed at the stop must be a number within 0.001..3.2767"),   # above the wire's: never fires
    ("CE>CS@0.03:1:-0.01", "lead must be a number within 0..0.1 s"),
    ("CE>CS@0.03:1:0.5", "lead must be a number within 0..0.1 s"),
    ("CE>CS@0.03:1:0.01:2", "STATE>BRAKE@V_STOP:DECEL\\[:LEAD\\]"),
    ("CE>CS@0.0_3:1", "are numbers"),              # (float() would take the digit group)
    ("CE>CS@0.03:1:", "are numbers"),
])
def test_a_bad_speed_rule_is_refused_by_name(text, why):
    if why is None:
        assert parse_phase(text)[1].state == port_state("SEX")
        return
    with pytest.raises(ParameterError, match=why):
        parse_phase(text)
    with pytest.raises(ParameterError, match="--program phase 2"):
        parse_program(f"SE,{text}/CE")


def test_a_speed_rule_and_its_programs_pickle_and_copy():
    """A rule travels (Dask workers, node processes, copies): pickle and deepcopy rebuild it, and
    the programs and drives that hold it, equal to the original and still a SpeedRule."""
    import copy
    import pickle
    from tools.air import Drive
    rule = SpeedRule("CS", 0.03, 1.5, 0.01)
    for back in (pickle.loads(pickle.dumps(rule)), copy.deepcopy(rule), copy.copy(rule)):
        assert back == rule and type(back) is SpeedRule and back.lead == 0.01
    prog = template("cutoff-curve-trap")
    assert pickle.loads(pickle.dumps(prog)) == prog and prog.has_rules
    p = CylinderParams(valve=4)
    drive = Drive("trap", p, (prog, np.array([0.3, 0.35])), (template("cutoff-curve-trap", "retract"),
                                                             np.array([0.15, 0.1])))
    back = pickle.loads(pickle.dumps(drive))
    assert back.extend[0] == drive.extend[0] and back.retract[0] == drive.retract[0]
    assert back.describe() == drive.describe()


def test_the_hold_and_a_spool_program_have_no_speed_rule():
    with pytest.raises(ParameterError, match="hold after the arrival has no speed rule"):
        parse_program("SE,CE/CE>CS@0.03:1")
    with pytest.raises(ParameterError, match="spool positions"):
        Program("extend", (0.0, 1.0), 0.0, 1, False, "", (None, (port_state("CS"), 0.03, 1.0)))
    with pytest.raises(ParameterError, match="one entry"):
        Program("extend", (9.0, 8.0), 8.0, 1, True, "", (None,))
    with pytest.raises(ParameterError, match="in its text and in rules"):
        ports_program("extend", ["SE", "CE>CS@0.03:1"], "CE", rules=(None, SpeedRule("CS", 0.03, 1.0)))


def test_a_rule_that_opens_the_cross_over_needs_the_valve_and_the_reference_refuses_rules():
    from plant.reference import reference_program
    prog = ports_program("extend", ["SE", "CE", "CE>CSX@0.06:0.7"], "CE", brake=2)
    assert prog.uses_crossover()
    with pytest.raises(ParameterError, match="opens the cross-over valve"):
        prog.check_cylinder(CylinderParams(valve=4))
    prog.check_cylinder(CylinderParams(valve=4, fx=2e-6))
    with pytest.raises(ParameterError, match="speed rule.*reference switches at positions only"):
        reference_program(CylinderParams(valve=4), template("cutoff-curve"), list(EXT))
    with pytest.raises(ParameterError, match="stops must be"):
        program_plans(parse_program(program_text("cutoff-curve", 4)), EXT, RET, stops=(0.39, 0.01))


def test_the_kernels_speed_rules_are_in_their_regions():
    ext, ret = template("cutoff-curve"), template("cutoff-curve", "retract")
    m = ext.rule_map()                       # extend: region r is phase r; the last region the hold
    assert np.isnan(m[[0, 1, 3]]).all() and tuple(m[2]) == (port_state("CS"), 0.03, 1.5, 0.0)
    m = ret.rule_map()                       # retract: region 0 the hold, region k - i phase i
    assert np.isnan(m[[0, 2, 3]]).all() and tuple(m[1]) == (port_state("SC"), 0.03, 1.5, 0.0)
    m = template("cutoff-curve", "retract", curve=(0.04, 0.7, 0.012)).rule_map()
    assert tuple(m[1]) == (port_state("SC"), 0.04, 0.7, 0.012)


def test_the_event_mode_refuses_a_speed_rule_by_name():
    p = CylinderParams(valve=4)
    with pytest.raises(ParameterError, match="speed rule.*sampled controller"):
        simulate_program(p, template("cutoff-curve"), list(EXT))
    with pytest.raises(ParameterError, match="speed rule.*sampled controller"):
        simulate_program_cycle(p, (template("cutoff-curve"), list(EXT)),
                               (template("cutoff-curve", "retract"), list(RET)))


# -- the decision ------------------------------------------------------------------------------------
@pytest.mark.parametrize("lead", [0.0, 0.012])
def test_the_controller_and_the_kernel_decide_the_rule_alike_on_and_about_the_curve(lead):
    """PhasePlan.state_at and the sampled kernel's _rule_signal on the same wire values: positions
    before, at and past the stop, velocities about the curve (the values the DBC can carry
    nearest above and below it, and on it where it can), accelerations either way, both
    directions; with a lead the speed compared is v + lead * a."""
    from plant._sampled import _rule_signal, _wire_position, _wire_velocity
    from plant.layout import NSTATE, V, X
    p = CylinderParams(valve=4)
    text = phase_text(port_state("CE"), SpeedRule("CS", 0.03, 1.5, lead))
    prog = f"c=SE,CE,*{text}/CE"
    plans = program_plans(parse_program(prog), EXT, RET, stops=(p.x_start, p.x_end))
    progs = {Direction.EXTEND: plant_program(prog, 4), Direction.RETRACT: plant_program(prog, 4, "retract")}
    rules = np.stack([progs[Direction.EXTEND].rule_map(), progs[Direction.RETRACT].rule_map()])
    y = np.zeros(NSTATE)
    seen = set()
    for d, plan in plans.items():
        di, ds = (0, 1.0) if d == Direction.EXTEND else (1, -1.0)
        stop = p.x_end if di == 0 else p.x_start
        r = 2 if di == 0 else 1              # the region of the rule's phase
        for gap_mm in (-0.5, 0.0, 0.01, 0.3, 5.0, 40.0, 120.0):
            x = _wire_position(stop - ds * gap_mm * 1e-3)
            top = braking_curve(0.03, 1.5, ds * (stop - x))
            for v in (top - 1e-4, top, top + 1e-4, 0.0, -0.2, 2.0):
                for a in (0.0, -2.0, 0.3, 15.0):            # along the travel
                    y[X], y[V] = x, ds * v
                    vw = _wire_velocity(y[V])
                    img = InputImage(position=_wire_position(y[X]), velocity=vw, valid=True, kinematics_age=0.0)
                    got = plan.state_at(2, img, ds * a)
                    assert got == _rule_signal(rules, di, r, float(plan.states[2]), y, ds, stop, ds * a)
                    seen.add(got == plan.rules[2].state)
                    assert (got == plan.rules[2].state) == (ds * vw + lead * a > top)
                    if lead and a == -2.0 and v == top + 1e-4:
                        assert got == plan.states[2]     # above the curve, braked hard: the lead lets it be
    assert seen == {True, False}


def test_the_controller_refuses_a_speed_rule_without_the_stroke():
    from dbc.nodecli import Parser
    from firmware_sim.node import add_arguments, settings_from_args
    p = Parser(prog="firmware_sim")
    add_arguments(p)
    base = ["--valve", "2/2", "--program", program_text("cutoff-curve", 4), "--extend", "300,300",
            "--retract", "200,100"]
    with pytest.raises(ParameterError, match="speed rule.*give --stroke"):
        settings_from_args(p.parse_args(base))
    settings_from_args(p.parse_args(base + ["--stroke", "400"]))


# -- what it does to a stroke ------------------------------------------------------------------------
def _curve_cycle(cycles, controller, prog="cutoff-curve", dwell=0.3, coords=(EXT, RET)):
    return simulate_program_cycle(CylinderParams(valve=4), (plant_program(prog, 4), list(coords[0])),
                                  (plant_program(prog, 4, "retract"), list(coords[1])), cycles=cycles, dwell=dwell,
                                  settle=0.5, controller=controller)


def test_the_rule_brakes_on_its_curve_where_the_same_phases_without_it_crash():
    """Three cycles at 1 ms + 0.2 ms: with the rule every stroke arrives at 0.03-0.07 m/s (the
    curve's 0.03 m/s and a scan's lateness); the same phases without it (chamber 2 never
    supplied) arrive at 0.08-0.48 m/s, as the start state falls; and the rule's state was taken
    (the air in chamber 2)."""
    ruled = _curve_cycle(3, LOCKSTEP)
    plain = _curve_cycle(3, LOCKSTEP, prog="plain=SE,CE,*CE/CE")
    assert len(ruled.strokes) == 6 and all(s.reached for s in ruled.strokes)
    for s in ruled.strokes:     # (the bounce after the arrival is the hold's: not the rule's business)
        assert 0.02 < s.final_velocity < 0.07, (s.direction, s.final_velocity)
    worst = max(s.final_velocity for s in ruled.strokes)
    assert max(s.final_velocity for s in plain.strokes) > max(0.3, 4 * worst)
    # the braking start reported is the first scan of the rule's phase (its coordinate)
    assert abs(ruled.strokes[0].braking_start_position - EXT[1]) < 1e-3
    assert ruled.strokes[0].air_supply > plain.strokes[0].air_supply


#: a cylinder whose stroke and dead length are no whole millimetres (the controller's stop comes
#: from --stroke and --x01 in mm, the simulator's from L - x01 in m), and a curve of many digits
ODD = dict(params={"valve": "2/2", "L": 412.3456, "x01": 10.1234},      # (--param units: mm)
           program="odd=SE,CE,*CE>CS@0.0312345678:1.2345678/CE")


#: the curve with a lead, at the scans and compensated (the acceleration estimate: the controller's
LEAD = "lead=SE,CE,*CE>CS@0.03:1.5:0.012/CE"
#: a drive the optimiser found on the paper's cylinder at 0.05 m/s (2026-12-24, docs/air.md; its
#: coordinates to the micrometre; 43.2 % less air over 8 cycles, but not periodic: from the 11th
#: cycle its retracts turn back, from the 13th they arrive at up to 0.18 m/s; the periodic bound
#: now refuses it): its retract its own, braking on chamber 1's trapped air
TRAP_DRIVE = dict(program="cutoff-curve-trap=SE,CE,*CE>CS@0.015:0.7:0.02/CE|ES,EC,*EC>CC@0.015:0.7:0.02/EC",
                  extend=(0.336558, 0.366851), retract=(0.136434, 0.103987))


@pytest.mark.parametrize("case", ["at-the-scans", "compensated", "odd-stroke", "lead", "lead-compensated", "trap"])
def test_a_lockstep_bench_of_the_curve_cycle_equals_its_sampled_simulation(bus_cfg, case):
    """Two cycles of cutoff-curve (1 ms scan, 0.2 ms latency, 300 ms dwell): every stroke's
    impacts to the wire's 0.1 mm/s and its supply air from the PlantAir frames to the frame's
    1e-7 kg, as the sampled simulation decides them scan by scan; compensated; and on a stroke of
    no whole millimetres with a curve of ten digits."""
    compensate = case.endswith("compensated")
    prog = LEAD if case.startswith("lead") else TRAP_DRIVE["program"] if case == "trap" else "cutoff-curve"
    how = ODD if case == "odd-stroke" else dict(params={"valve": "2/2"}, program=prog)
    ext, ret = (TRAP_DRIVE["extend"], TRAP_DRIVE["retract"]) if case == "trap" else (EXT, RET)
    res = run_bench(Scenario(bus=bus_cfg, **how, extend=ext, retract=ret, cycles=2, dwell=0.3,
                             lockstep_latency=0.2e-3, max_impact=10.0, compensate=compensate, timeout=120.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    ctl = SampledController(1e-3, 0.2e-3, compensate=True) if compensate else LOCKSTEP
    if case == "odd-stroke":
        p = CylinderParams(valve=4, L=0.4123456, x01=0.0101234)
        sim = simulate_program_cycle(p, (plant_program(ODD["program"], 4), list(EXT)),
                                     (plant_program(ODD["program"], 4, "retract"), list(RET)), cycles=2, dwell=0.3,
                                     settle=0.5, controller=ctl)
    else:
        sim = _curve_cycle(2, ctl, prog=prog, coords=(ext, ret))
    assert len(rep["strokes"]) == len(sim.strokes) == 4
    for s, r in zip(rep["strokes"], sim.strokes):
        assert s["reached"] and r.reached
        assert q(s["impact_velocity_m_s"]) == q(r.final_velocity)
        assert q(s["max_impact_m_s"]) == q(r.max_impact)
        assert s["impacts"] == r.impacts
        assert s["air_supply_kg"] == pytest.approx(r.air_supply, abs=1.01e-7)
        assert r.final_velocity < 0.08


# -- the air optimiser -------------------------------------------------------------------------------
def test_the_air_optimiser_searches_a_speed_rule_template_over_the_whole_cycle(monkeypatch):
    """cutoff-curve on the paper's cylinder, one cycle, impacts <= 0.10 m/s, one curve and a small
    search: a drive is found; its figures are its sampled run's; run again at every lateness of
    the window (the decisions up to a scan later than the latency) as whole cycles, every stroke
    arrives within the limit, held; and it takes less air than the cushioned drive."""
    import tools.air as A
    from tools.air import AirSpec, optimize_air, run_drive
    monkeypatch.setattr(A, "CURVES", ((0.6, 0.7),))
    monkeypatch.setattr(A, "CURVE_ROWS", 32)
    monkeypatch.setattr(A, "CURVE_ROUNDS", 2)
    spec = AirSpec(cycles=1, max_impact=0.10)
    p = CylinderParams(valve=4)
    r = optimize_air(p, spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is not None, r.templates
    (key,) = r.templates
    assert "curve 0.06 m/s, 0.7 m/s^2" in key
    pe, ce = r.best.extend
    pr, cr = r.best.retract
    assert pe.rules[2] == SpeedRule("CS", 0.06, 0.7) and pr.rules[2] == SpeedRule("SC", 0.06, 0.7)
    assert r.figures == run_drive(r.best, spec)[1]
    assert r.robust.max_impact <= spec.max_impact and r.robust.cycle_time <= r.max_cycle_time
    need = spec.margin_for(p)
    for f in A.LATENESS:
        c = simulate_program_cycle(p, (pe, list(ce)), (pr, list(cr)), cycles=1, dwell=spec.dwell,
                                   settle=spec.dwell, controller=SampledController(1e-3, 0.2e-3 + f * 1e-3, 1e-5))
        fig = A.drive_figures(c, p, spec)
        assert fig["all_arrived"], f
        assert fig["largest_impact_m_s"] <= spec.max_impact, (f, fig)
        assert fig["hold_force_n"] >= need, (f, fig)
    assert r.air_saved > 0.2
    # the bench command it prints runs this drive: its program text reads back as the drive's programs
    import shlex
    cmd = shlex.split(r.best.bench_command(spec))
    text = cmd[cmd.index("--program") + 1]
    assert plant_program(text, 4) == pe and plant_program(text, 4, "retract") == pr
    ext = [float(v) * 1e-3 for v in cmd[cmd.index("--extend") + 1].split(",")]
    assert ext == pytest.approx(list(ce), abs=1e-6)
    assert cmd[cmd.index("--latency") + 1] == "0.2" and cmd[cmd.index("--cycles") + 1] == "1"
    assert cmd[cmd.index("--max-impact") + 1] == "0.1"
    # a drive whose retract is not the extend's mirror (its holds are not): the retract's own phases
    from tools.air import Drive
    odd_r = template("cutoff-curve", "retract", "EE", curve=(0.06, 0.7))
    odd = Drive("x", p, (pe, ce), (odd_r, cr))
    cmd = shlex.split(odd.bench_command(spec))
    text = cmd[cmd.index("--program") + 1]
    assert "|" in text and plant_program(text, 4) == pe
    assert plant_program(text, 4, "retract") == replace(odd_r, name=pe.name)
    assert r.figures["turn_back_mm"] <= 1.0


def test_the_bench_command_of_a_drive_carries_its_cylinder():
    """The command the optimiser prints runs the drive on its own cylinder: a preset's valve,
    friction and wall heat as --param values that read back to the same parameters (the
    paper-real drive's command once ran the paper's ideal cylinder); the paper's own, none."""
    import shlex
    from plant.params import from_user_units
    from plant.presets import preset
    from tools.air import AirSpec, Drive
    pe, pr = template("cutoff-curve", "extend", "CE"), template("cutoff-curve", "retract", "CE")
    for p in (preset("paper-real").replace(valve=4, t_open=0.0), CylinderParams(valve=4),
              CylinderParams(valve=4, m=123.456789, L=0.3333, alpha=30.0)):
        cmd = shlex.split(Drive("d", p, (pe, [0.25, 0.3]), (pr, [0.15, 0.1])).bench_command(AirSpec()))
        pairs = dict(cmd[i + 1].split("=", 1) for i, a in enumerate(cmd) if a == "--param")
        assert pairs.pop("valve") == "2/2"
        back = from_user_units({**pairs, "valve": "2/2"})
        assert back == p.validate() or all(math.isclose(getattr(back, k), getattr(p, k), rel_tol=1e-15)
                                           for k in ("L", "m", "alpha")), pairs
        if p.alpha == 30.0 and p.C1:             # the preset's values, from user units: exactly
            assert back == p.validate()
    assert [a for a in shlex.split(Drive("d", CylinderParams(valve=4), (pe, [0.25, 0.3]), (pr, [0.15, 0.1]))
                                   .bench_command(AirSpec())) if a.startswith("--param")] == ["--param"]


def test_a_rule_drive_that_fails_between_the_latenesses_is_not_the_answer(monkeypatch):
    """The search holds a speed-rule drive at four latenesses; the answer must hold over the
    whole window (window_check): a drive of less air whose window check finds an impact above
    the limit between them (measured on paper-real: 0.060 m/s at 0.94 scan late) is passed over
    for the next, and with none, none, the window's failure named with where it is.  window_binds
    names each constraint as sampled_binds does."""
    import tools.air as A
    from tools.air import AirSpec, Candidate, optimize_air, window_binds
    spec = AirSpec(cycles=1, max_impact=0.1)
    pe, pr = template("cutoff-curve", "extend", "CE"), template("cutoff-curve", "retract", "CE")
    edge = Candidate(np.array([0.25, 0.3]), np.array([0.15, 0.1]), 1e-4, 2.0, 0.04, 1e3, 0.0, True, [])
    good = Candidate(np.array([0.26, 0.31]), np.array([0.15, 0.1]), 2e-4, 2.0, 0.04, 1e3, 0.0, True, [])
    twice = Candidate(edge.extend.copy(), edge.retract.copy(), 1.5e-4, 2.0, 0.04, 1e3, 0.0, True, [])
    offered = [[((pe, pr), edge), ((pe, pr), twice), ((pe, pr), good)]]      # one drive twice: tried once
    fig = {"all_arrived": True, "turn_back_mm": 0.0, "largest_impact_m_s": 0.04, "hold_margin_n": 500.0,
           "cycle_time_s": 2.0, "drift_to_periodic_bar": None, "cycles": 1}
    win = dict(fig, runs=27, worst_lateness_scans=0.0, largest_impact_m_s=0.04)
    seen = []

    def window(drive, sp, cycles=None, **kw):
        seen.append((float(drive.extend[1][0]), cycles))
        return dict(win, largest_impact_m_s=0.16, worst_lateness_scans=0.94) if drive.extend[1][0] == 0.25 else win
    monkeypatch.setattr(A, "CURVES", ((0.6, 0.7, 0.02),))
    monkeypatch.setattr(A, "_curve_drives", lambda pp, variant, sp, bound: (offered[0], None, None))
    monkeypatch.setattr(A, "run_drive", lambda drive, sp, cycles=None: (None, dict(fig)))
    monkeypatch.setattr(A, "window_check", window)
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is not None and list(r.best.extend[1]) == [0.26, 0.31]
    assert seen == [(0.25, 1), (0.26, 1)]
    offered[0] = [((pe, pr), edge)]
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is None
    why = r.templates["sampled run"]["none"]
    assert "window: impact (the largest impact 0.1600 m/s, 0.940 scan late, over 1 cycles)" in why, why
    # each constraint by name
    assert window_binds(win, spec, 3.0) == []
    bad = dict(win, all_arrived=False, turn_back_mm=2.0, largest_impact_m_s=float("inf"), hold_margin_n=-1.0,
               cycle_time_s=4.0, drift_to_periodic_bar=0.5)
    assert window_binds(bad, spec, 3.0) == ["arrival", "turn-back", "hold", "cycle time", "periodic"]
    assert window_binds(dict(win, largest_impact_m_s=0.11), spec, 3.0) == ["impact"]


def test_where_the_window_refuses_every_try_on_its_impact_the_search_is_held_tighter(monkeypatch):
    """The drives of least air sit on the edge of what the search holds at its four latenesses;
    where the whole window finds an impact above the limit on every try, the template is searched
    again with the impact it holds its drives to lowered by the window's excess (limit² / found x
    WINDOW_SHRINK), at most WINDOW_ROUNDS times; the answer is held to the limit itself, and the
    result says what the search was held to.  A failure of the window on anything but the impact
    does not tighten the search."""
    import tools.air as A
    from tools.air import AirSpec, Candidate, optimize_air
    spec = AirSpec(turn_back_margin=1.0, cycles=1, max_impact=0.05)
    pe, pr = template("cutoff-curve", "extend", "CE"), template("cutoff-curve", "retract", "CE")

    def cand(x, air):
        return Candidate(np.array([x, 0.31]), np.array([0.15, 0.1]), air, 2.0, 0.04, 1e3, 0.0, True, [])
    held, impact_at = [], {}

    def search(pp, variant, sp, bound):
        held.append(sp.held_impact)
        x = 0.25 + 0.01 * len(held)                # a drive of its own each round
        # (the window finds more on a drive of a looser search; its curve stays the limit's)
        impact_at[x] = 0.06 if sp.held_impact > 0.045 else 0.049
        return [((pe, pr), cand(x, 1e-4 * len(held)))], None, None
    fig = {"all_arrived": True, "turn_back_mm": 0.0, "largest_impact_m_s": 0.04, "hold_margin_n": 500.0,
           "cycle_time_s": 2.0, "drift_to_periodic_bar": None, "cycles": 1, "air_supply_kg_per_cycle": 1e-4}

    def window(drive, sp, cycles=None, **kw):
        assert sp.max_impact == 0.05 and sp.search_impact is None    # the answer: held to the limit
        return dict(fig, runs=27, worst_lateness_scans=0.94, largest_impact_m_s=impact_at[drive.extend[1][0]])
    monkeypatch.setattr(A, "CURVES", ((0.6, 0.7, 0.02),))
    monkeypatch.setattr(A, "_curve_drives", search)
    monkeypatch.setattr(A, "run_drive", lambda drive, sp, cycles=None: (None, dict(fig)))
    monkeypatch.setattr(A, "window_check", window)
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert held[0] == 0.05 and held[1] == pytest.approx(0.05 * 0.05 / 0.06 * A.WINDOW_SHRINK)
    assert r.best is not None and r.best.extend[1][0] == pytest.approx(0.27)
    assert r.search_impact == pytest.approx(held[1])
    assert r.as_dict()["search_impact_m_s"] == pytest.approx(held[1], 1e-5)
    assert any("window round 1" in k for k in r.templates), r.templates
    # every round refused on its impact: WINDOW_ROUNDS rounds, then none, each failure named
    held.clear()
    monkeypatch.setattr(A, "window_check", lambda drive, sp, cycles=None, **kw:
                        dict(fig, runs=27, worst_lateness_scans=0.94, largest_impact_m_s=0.06))
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is None and len(held) == 1 + A.WINDOW_ROUNDS
    assert held == sorted(held, reverse=True) and held[-1] < held[-2] < 0.05
    assert r.templates["sampled run"]["none"].count("window: impact") == 1 + A.WINDOW_ROUNDS
    # a window that fails on the turn back alone (1.025 mm, as measured on paper-real at 0.47 of a
    # scan late): the turn back the search holds is lowered, its impact not
    held.clear()
    turns = []
    monkeypatch.setattr(A, "_curve_drives", lambda pp, variant, sp, bound: (turns.append(sp.held_turn_back),
                                                                            search(pp, variant, sp, bound))[1])
    monkeypatch.setattr(A, "window_check", lambda drive, sp, cycles=None, **kw:
                        dict(fig, runs=27, worst_lateness_scans=0.5, largest_impact_m_s=0.04, turn_back_mm=1.025))
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is None and held == [0.05] * (1 + A.WINDOW_ROUNDS)
    assert turns[0] == 1e-3 and turns[1] == pytest.approx(1e-3 / 1.025 * A.WINDOW_SHRINK) and turns[2] < turns[1]
    assert r.search_turn_back == turns[-1] and any("turn back of" in k for k in r.templates), r.templates
    assert r.as_dict()["search_turn_back_mm"] == pytest.approx(1e3 * turns[-1], abs=1e-4)
    # two variants (two curves): the window refuses the first's eight least-air drives on their
    # impact, and the second's drive (more air, ninth) was never tried; in the round after, that
    # drive stays in the pool beside what the first's tighter search finds, and it is the answer
    # where it holds and takes less air than the new ones
    monkeypatch.setattr(A, "CURVES", ((0.6, 0.7, 0.02), (0.3, 0.7, 0.02)))
    offer = {}

    def two(pp, variant, sp, bound):
        k = variant[3][0]
        if k not in offer or sp.search_impact is not None:
            base = 0.2 if k == 0.6 else 0.3
            n = 8 if k == 0.6 else 1
            tight = sp.search_impact is not None
            offer[k] = [((pe, pr), cand(base + 0.001 * i + (0.05 if tight else 0.0), (5e-4 if tight else 1e-4)
                                        * (1 + i) * (1 if k == 0.6 else 10))) for i in range(n)]
        return offer[k], None, None

    def win2(drive, sp, cycles=None, **kw):
        x = float(drive.extend[1][0])
        return dict(fig, runs=27, worst_lateness_scans=0.9, largest_impact_m_s=0.06 if x < 0.25 else 0.04)
    monkeypatch.setattr(A, "_curve_drives", two)
    monkeypatch.setattr(A, "window_check", win2)
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is not None and r.best.extend[1][0] == pytest.approx(0.25), r.templates   # the tighter search's
    assert r.robust.air_kg == pytest.approx(5e-4)
    monkeypatch.setattr(A, "window_check", lambda drive, sp, cycles=None, **kw:
                        dict(fig, runs=27, worst_lateness_scans=0.9,
                             largest_impact_m_s=0.06 if float(drive.extend[1][0]) < 0.3 else 0.04))
    offer.clear()
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    # the first variant's tighter drives (0.25..) fail too; the second's untried one (0.3) holds
    assert r.best is not None and r.best.extend[1][0] == pytest.approx(0.3), r.templates
    # a window that fails on the cycle time alone: no tighter search
    monkeypatch.setattr(A, "CURVES", ((0.6, 0.7, 0.02),))
    monkeypatch.setattr(A, "_curve_drives", search)
    held.clear()
    monkeypatch.setattr(A, "window_check", lambda drive, sp, cycles=None, **kw:
                        dict(fig, runs=27, worst_lateness_scans=0.5, largest_impact_m_s=0.04, cycle_time_s=9.0))
    r = optimize_air(CylinderParams(valve=4), spec, templates=["cutoff-curve"], holds=["CE"])
    assert r.best is None and len(held) == 1


def test_the_search_impact_is_refused_out_of_its_range_and_binds_the_search():
    """search_impact: within 1e-4..max_impact, by name; a candidate held to it binds on its
    impact where the limit alone would not."""
    from tools.air import AirSpec, evaluate
    for bad in (0.06, 0.0, float("nan"), True, "0.01"):
        with pytest.raises(ParameterError, match="search_impact"):
            AirSpec(search_impact=bad).validate()
    for bad in (2e-3, -1e-4, float("inf"), True):
        with pytest.raises(ParameterError, match="search_turn_back"):
            AirSpec(search_turn_back=bad).validate()
    p = CylinderParams(valve=4)
    pe, pr = template("cutoff", "extend", "SE"), template("cutoff", "retract", "SE")
    Ce, Cr = np.array([[0.25, 0.3645]]), np.array([[0.15, 0.0355]])
    loose = evaluate(p, pe, Ce, pr, Cr, AirSpec(cycles=1, max_impact=2.0), 99.0)[0]
    assert np.isfinite(loose.max_impact) and "impact" not in loose.binds
    tight = evaluate(p, pe, Ce, pr, Cr, AirSpec(cycles=1, max_impact=2.0, search_impact=loose.max_impact * 0.5),
                     99.0)[0]
    assert "impact" in tight.binds and tight.max_impact == loose.max_impact
    # by default the search holds the bounds themselves (tools.air.TURN_BACK_MARGIN, IMPACT_MARGIN: on
    # paper-real no drive has a margin); a margin below 1 holds a fraction; out of range refused by name
    assert AirSpec().held_impact == 0.05 and AirSpec().held_turn_back == 1e-3
    assert AirSpec(turn_back_margin=0.9).held_turn_back == pytest.approx(0.9e-3)
    assert AirSpec(search_impact=0.03).held_impact == 0.03
    assert AirSpec(impact_margin=0.8).held_impact == pytest.approx(0.04)
    for name in ("impact_margin", "turn_back_margin"):
        for bad in (0.4, 1.01, float("nan"), True):
            with pytest.raises(ParameterError, match=name):
                AirSpec(**{name: bad}).validate()
    at = loose.max_impact
    edge = evaluate(p, pe, Ce, pr, Cr, AirSpec(cycles=1, max_impact=at / 0.95, impact_margin=0.9), 99.0)[0]
    assert "impact" in edge.binds
    bounds = evaluate(p, pe, Ce, pr, Cr, AirSpec(cycles=1, max_impact=at / 0.95), 99.0)[0]
    assert "impact" not in bounds.binds


def test_a_drive_whose_stroke_stalls_and_is_pushed_back_is_bound_by_its_turn_back():
    """The first measured 0.10 m/s drive (a review found it): its retracts stall short of the stop,
    are pushed back tens of millimetres and then arrive softly; the optimiser's evaluation binds
    it on the turn back (and on nothing else), and passes it with a bound above that turn back."""
    from tools.air import AirSpec, evaluate
    p = CylinderParams(valve=4)
    cv = (0.06, 0.7)
    pe, pr = template("cutoff-curve", "extend", curve=cv), template("cutoff-curve", "retract", curve=cv)
    ce, cr = [[0.299726, 0.349375]], [[0.132614, 0.091878]]
    # (the three cycles of the measurement)
    spec = AirSpec(turn_back_margin=1.0, max_impact=0.10, cycles=3, max_drift=1e6, max_cycles=3)
    (c,) = evaluate(p, pe, ce, pr, cr, spec, 3.606)
    assert c.binds == ["turn-back"] and c.turn_back > 0.02, (c.binds, c.turn_back)
    (c2,) = evaluate(p, pe, ce, pr, cr, replace(spec, max_turn_back=1.01 * c.turn_back), 3.606)
    assert c2.feasible and c2.turn_back == c.turn_back


#: a drive that meets every constraint of 0.05 m/s over three cycles from rest (the first measured
#: 0.05 m/s drive with a lead): its trapped air drifts from cycle to cycle, and from the fifth
#: cycle on its retracts turn back tens of millimetres and arrive hard
DRIFTING = dict(curve=(0.03, 0.7, 0.02), extend=[0.283083, 0.375857], retract=[0.09724, 0.034932])


def _drifting():
    from tools.air import Drive
    cv = DRIFTING["curve"]
    pe, pr = template("cutoff-curve", "extend", curve=cv), template("cutoff-curve", "retract", curve=cv)
    return Drive("cutoff-curve", CylinderParams(valve=4), (pe, DRIFTING["extend"]), (pr, DRIFTING["retract"]))


def test_a_drive_whose_trapped_air_still_drifts_is_bound_as_not_periodic():
    """Over three cycles every stroke of DRIFTING arrives within 0.05 m/s, but the last cycle's
    chambers end 0.6 bar from the cycle's before: held to three cycles (max_cycles 3) the
    optimiser binds it on that alone; run on towards its periodic state (the default) or over
    eight cycles, what it does then binds it: turn back, impact, hold.  The sampled run's
    figures give the drift and sampled_binds names it."""
    from tools.air import AirSpec, Drive, evaluate, run_drive, sampled_binds
    d = _drifting()
    three = AirSpec(turn_back_margin=1.0, cycles=3, max_cycles=3)
    (c3,) = evaluate(d.params, d.extend[0], [d.extend[1]], d.retract[0], [d.retract[1]], three, 3.606)
    assert c3.binds == ["periodic"] and c3.drift > 0.3e5 and c3.max_impact <= 0.05, (c3.binds, c3.drift)
    assert c3.cycles == 3
    (on,) = evaluate(d.params, d.extend[0], [d.extend[1]], d.retract[0], [d.retract[1]],
                      AirSpec(turn_back_margin=1.0, cycles=3), 3.606)
    assert 3 < on.cycles <= 8 and {"turn-back"} <= set(on.binds) and on.air_kg == c3.air_kg, (on.binds, on.cycles)
    (c8,) = evaluate(d.params, d.extend[0], [d.extend[1]], d.retract[0], [d.retract[1]],
                      AirSpec(turn_back_margin=1.0, cycles=8), 3.606)
    assert {"turn-back", "impact", "hold"} <= set(c8.binds), (c8.binds, c8.drift)
    assert c8.turn_back > 0.01 and c8.max_impact > 0.1 and c8.cycles == 8
    _, f3 = run_drive(d, three)
    assert f3["cycle_drift_bar"] > 0.3 and f3["drift_to_periodic_bar"] >= f3["cycle_drift_bar"]
    assert sampled_binds(f3, three, 3.606) == ["periodic"] and f3["periodic_from_cycle"] is None
    # run on (the default): from rest over max_cycles, where the turn back shows
    _, fon = run_drive(d, AirSpec(cycles=3))
    assert fon["cycles"] == 40 and {"turn-back", "impact"} <= set(sampled_binds(fon, AirSpec(cycles=3), 3.606))
    assert fon["air_supply_nl_per_cycle"] == f3["air_supply_nl_per_cycle"]      # (the first three cycles')
    _, f1 = run_drive(d, AirSpec(cycles=1))
    assert f1["drift_to_periodic_bar"] is None and "periodic" not in sampled_binds(f1, AirSpec(cycles=1), 3.606)
    assert f1["cycles"] == 1
    # the bound is the spec's: relaxed, the three cycles pass
    (c3r,) = evaluate(d.params, d.extend[0], [d.extend[1]], d.retract[0], [d.retract[1]],
                      replace(three, max_drift=1.01 * c3.drift), 3.606)
    assert c3r.feasible
    with pytest.raises(ParameterError, match="max_drift"):
        AirSpec(max_drift=-1.0).validate()
    for bad in (2, 3.0, 201, True):
        with pytest.raises(ParameterError, match="max_cycles"):
            AirSpec(cycles=3, max_cycles=bad).validate()
    # the 43.2 % drive: over 8 cycles every constraint but the periodic one holds (its last change,
    # 0.048 bar, was under the old bound on the last change alone); the drift still to come is
    # estimated at 0.18 bar (the least over the periods of one to three cycles; at lag 1 alone
    # nearly a bar); run on, its retracts turn back in the 11th cycle
    trap_e, trap_r = plant_program(TRAP_DRIVE["program"], 4), plant_program(TRAP_DRIVE["program"], 4, "retract")
    ce, cr = [TRAP_DRIVE["extend"]], [TRAP_DRIVE["retract"]]
    (t8,) = evaluate(d.params, trap_e, ce, trap_r, cr, AirSpec(turn_back_margin=1.0, cycles=8, max_cycles=8), 3.626)
    assert t8.binds == ["periodic"] and t8.drift > 0.1e5, (t8.binds, t8.drift)
    (ton,) = evaluate(d.params, trap_e, ce, trap_r, cr, AirSpec(turn_back_margin=1.0, cycles=8), 3.626)
    assert "turn-back" in ton.binds and ton.cycles == 11 and ton.air_kg == t8.air_kg, (ton.binds, ton.cycles)
    # running on is running the chain longer: the figures of 11 cycles straight from rest
    (t11,) = evaluate(d.params, trap_e, ce, trap_r, cr, AirSpec(turn_back_margin=1.0, cycles=11, max_cycles=11), 3.626)
    assert (t11.turn_back, t11.max_impact, t11.hold_margin, t11.off_stop, t11.arrived) == \
        (ton.turn_back, ton.max_impact, ton.hold_margin, ton.off_stop, ton.arrived)
    assert t11.air_last_kg == ton.air_last_kg
    # and the sampled run, run on over 40 cycles from rest: periodic from the 20th, its retracts
    # turned back 36 mm and arriving at 0.19 m/s there
    drive = Drive("trap", d.params, (trap_e, TRAP_DRIVE["extend"]), (trap_r, TRAP_DRIVE["retract"]))
    _, ft = run_drive(drive, AirSpec())
    assert ft["cycles"] == 40 and 15 <= ft["periodic_from_cycle"] <= 25, ft["periodic_from_cycle"]
    assert ft["turn_back_mm"] > 30 and ft["largest_impact_m_s"] > 0.15 and ft["air_supply_nl_per_cycle"] == 18.318
    assert ft["last_cycle_air_supply_nl"] < 14.0


def test_a_steady_drift_under_the_scans_jitter_is_run_on_until_it_binds():
    """What the optimiser passed on the paper's cylinder (cutoff-curve, the curve to 0.03 m/s):
    its retracts' chamber 2 lost 0.006-0.012 bar a cycle, jittered by the rule's decisions at
    the scans, and the ratio of two changes put it within 0.01 bar of its periodic state in the
    11th cycle; the sampled run over 40 cycles turns its retracts back from the 23rd (19 mm in
    the 24th).  With the three-cycle means compared it is run on to its 23rd cycle, where the
    turn back binds, as in the sampled run; the first eight cycles' figures are the same.  From
    three cycles (fewer than the block means need) it is run on all the same."""
    from tools.air import AirSpec, evaluate, run_drive, sampled_binds, Drive
    p = CylinderParams(valve=4)
    cv = (0.03, 0.7, 0.02)
    pe, pr = template("cutoff-curve", "extend", "CE", curve=cv), template("cutoff-curve", "retract", "CE", curve=cv)
    e, r = np.array([0.281456, 0.341169]), np.array([0.089489, 0.03946])
    (c,) = evaluate(p, pe, [e], pr, [r], AirSpec(turn_back_margin=1.0), 3.5983)
    assert "turn-back" in c.binds and c.cycles == 23, (c.binds, c.cycles)
    assert c.max_impact <= 0.05 and c.air_kg == pytest.approx(0.0233426537, rel=1e-6)
    (c8,) = evaluate(p, pe, [e], pr, [r], AirSpec(turn_back_margin=1.0, max_cycles=8), 3.5983)
    assert c8.binds == ["periodic"] and c8.air_kg == c.air_kg
    # from three cycles: run on to six at least (the block means need them), then on to the 23rd
    (c3,) = evaluate(p, pe, [e], pr, [r], AirSpec(turn_back_margin=1.0, cycles=3), 3.5983)
    assert "turn-back" in c3.binds and c3.cycles == 23, (c3.binds, c3.cycles)
    drive = Drive("cutoff-curve", p, (pe, e), (pr, r))
    _, f = run_drive(drive, AirSpec())
    assert f["cycles"] == 40 and f["turn_back_mm"] > 15 and "turn-back" in sampled_binds(f, AirSpec(), 3.5983)
    # periodic from the cycle the estimate stays within the bound to the last: not the 11th,
    # where it first dipped under it.  Its periodic state is the turned-back one (27 mm every
    # retract from the 30th on, chamber 2 at 1.747-1.751 bar at the retracts' ends, a jitter
    # the estimate reads as 70-3400 Pa still to come): at most the last cycles are within the bound
    assert f["periodic_from_cycle"] is None or f["periodic_from_cycle"] > 35, f
    _, f3 = run_drive(drive, AirSpec(cycles=3))          # three cycles pass: run again over forty
    assert f3["cycles"] == 40 and "turn-back" in sampled_binds(f3, AirSpec(cycles=3), 3.5983)


def test_the_drift_still_to_come_is_estimated_from_the_last_cycles_changes():
    """_settle: one cycle 0; two, the last change; more, the last change d times r/(1 - r), r
    the last change over the one before, at most SETTLE_RATIO (a steady drift is far from
    periodic even where each change is small); per row; both strokes' ends count."""
    from tools.air import SETTLE_RATIO, _settle
    def ends(p1s):          # one row; each cycle's extend end and retract end (chamber 2 fixed)
        return [np.array([[v, 1e5]]) for v in p1s]
    assert _settle(ends([3e5, 1e5]))[0] == 0.0
    assert _settle(ends([3e5, 1e5, 2.9e5, 1e5]))[0] == pytest.approx(1e4)
    halving = _settle(ends([3e5, 1e5, 2.9e5, 1e5, 2.85e5, 1e5]))[0]       # 10 kPa, then 5 kPa: 5 kPa to come
    assert halving == pytest.approx(5e3)
    steady = _settle(ends([3e5, 1e5, 2.99e5, 1e5, 2.98e5, 1e5]))[0]       # 1 kPa a cycle, steadily
    assert steady == pytest.approx(1e3 * SETTLE_RATIO / (1 - SETTLE_RATIO))
    # the retract's end counts as the extend's does; two rows apart
    two = [np.array([[3e5, 1e5], [3e5, 1e5]]), np.array([[1e5, 2e5], [1e5, 2e5]]),
           np.array([[3e5, 1e5], [3e5, 1e5]]), np.array([[1e5, 2e5], [1e5, 2.2e5]])]
    assert list(_settle(two)) == [0.0, pytest.approx(2e4)]
    # a steady drift of 0.8 kPa a cycle with a jitter on it (1.2 kPa, then 0.4 kPa): the ratio
    # of the last two changes alone (1/3) would put it 0.2 kPa from periodic; from four cycles
    # on the larger of the last two ratios counts (3, taken at SETTLE_RATIO); the three-cycle
    # means moved more than 2 kPa, which the estimate takes from six cycles on (SETTLE_BLOCK)
    from tools.air import SETTLE_BLOCK
    assert SETTLE_BLOCK == 3
    p1, v = [], 3e5
    for i in range(8):
        p1 += [v, 1e5]
        v -= 1.2e3 if i % 2 == 0 else 0.4e3
    jittered = 0.4e3 * SETTLE_RATIO / (1 - SETTLE_RATIO)
    assert _settle(ends(p1[:6]))[0] == pytest.approx(0.4e3 * (1 / 3) / (1 - 1 / 3))     # three cycles: one ratio
    assert _settle(ends(p1[:10]))[0] == pytest.approx(jittered)                          # five: the larger of two
    # seven cycles: lag 1 as at five; lag 2 reads the steady 1.6 kPa every two cycles (14.8 kPa
    # to come); the means of cycles 5-7 and 2-4 are (2.0 + 2.8 + 2.0) / 3 kPa apart
    assert _settle(ends(p1[:14]))[0] == pytest.approx(jittered) and jittered > 6.8e3 / 3
    # settled: the means agree, the estimate is the ratio's (0 here)
    flat = ends([3e5, 1e5] * 3 + [2.9e5, 1e5] + [2.9e5, 1e5] * 5)
    assert _settle(flat)[0] == 0.0
    assert _settle(flat[:12])[0] == pytest.approx(1e4)              # a step of 10 kPa between the blocks
    assert _settle(flat[:14])[0] == pytest.approx(2e4 / 3)          # ... in the block before, its last
    assert _settle(flat[:16])[0] == pytest.approx(1e4 / 3)          # ... its second
    # a drive that repeats itself every three cycles (the scan's phase against the cycle) has
    # nothing to come, from the ten cycles lag 3 needs on; at lags 1 and 2 alone it reads as a
    # drift (at lag 2 its changes go 50, 700, 650 Pa: both of the last two ratios count); with a
    # shrinking drift on top, the drift is what is left
    from tools.air import SETTLE_PERIODS
    assert SETTLE_PERIODS == 3
    three = ends([3e5, 3.4842e5, 3e5, 3.4912e5, 3e5, 3.4847e5] * 5)
    before = [_settle(three[:2 * c])[0] for c in range(3, 10)]
    assert min(before) > 400 and max(before) > 1e4, before        # 8450, 650, 13300, 12350, 650, 6017, 463 Pa
    assert _settle(three[:20])[0] == 0.0 and _settle(three)[0] == 0.0
    decaying = [np.array([[v[0][0], v[0][1] + 4e3 * 0.5 ** (i // 2)]]) for i, v in enumerate(three)]
    # 13 cycles: at lag 3, 4 kPa x (0.5^9 - 0.5^12) after 4 kPa x (0.5^6 - 0.5^9): r = 1/8, and
    # d r / (1 - r) = 4 kPa x 0.5^12, what is left indeed; the three-cycle means moved more
    left = 4e3 * 0.5 ** 12
    block = 4e3 * (0.5 ** 7 + 0.5 ** 8 + 0.5 ** 9) * (1 - 0.5 ** 3) / 3
    assert _settle(decaying[:26])[0] == pytest.approx(block) and block > left
    assert _settle([e[:, ::-1] for e in decaying[:26]])[0] == pytest.approx(block)     # either chamber


def test_a_drive_that_repeats_itself_every_three_cycles_is_periodic():
    """What the search passed on the paper's cylinder with wall heat (alpha 30, Tw 293 K;
    cutoff-curve, the curve to 0.015 m/s): from its 11th cycle it repeats itself every three
    cycles (chamber 2 at 3.4842, 3.4912, 3.4847 bar at the retract's end), which the cycle-to-cycle
    estimate alone read as up to 0.13 bar still to come, and the sampled run refused it as
    "periodic".  With lag 3 it is periodic from its 13th cycle in the sampled run and the search
    takes it at its 15th; every constraint holds at the search's latenesses."""
    from tools.air import AirSpec, Drive, evaluate, run_drive, sampled_binds
    p = CylinderParams(valve=4, alpha=30.0, Tw=293.0)
    cv = (0.015, 0.7, 0.02)
    pe, pr = template("cutoff-curve", "extend", "CE", curve=cv), template("cutoff-curve", "retract", "CE", curve=cv)
    e, r = np.array([0.230408, 0.265435]), np.array([0.059324, 0.048628])
    _, f = run_drive(Drive("cutoff-curve", p, (pe, e), (pr, r)), AirSpec())
    assert f["cycles"] == 40 and f["periodic_from_cycle"] is not None and 10 <= f["periodic_from_cycle"] <= 20, f
    assert sampled_binds(f, AirSpec(), 99.0) == [] and f["cycle_drift_bar"] > 0.005     # it still changes a cycle
    (c,) = evaluate(p, pe, [e], pr, [r], AirSpec(turn_back_margin=1.0), 99.0)
    assert c.binds == [] and 10 <= c.cycles <= 20 and c.drift <= AirSpec().max_drift, (c.binds, c.cycles, c.drift)


def test_the_window_check_searches_between_the_latenesses_the_optimiser_holds():
    """window_check runs a drive late by a grid of fractions of a scan over the whole window and a
    bounded search about the grid's worst: its worst impact is the largest of every run, each
    run equal to the sampled simulation at that lateness; bad arguments are refused."""
    from tools.air import AirSpec, drive_figures, window_check
    d = _drifting()
    spec = AirSpec(cycles=2)
    w = window_check(d, spec, points=5, budget=4)
    assert 5 < w["runs"] <= 5 + 2 * 4 and w["cycles"] == 2 and w["all_arrived"]      # a search each: impact, turn back
    f = w["worst_lateness_scans"]
    assert 0.0 <= f <= 1.0
    c = simulate_program_cycle(d.params, d.extend, d.retract, cycles=2, dwell=spec.dwell, settle=spec.dwell,
                               controller=SampledController(1e-3, 0.2e-3 + f * 1e-3, 1e-5))
    assert drive_figures(c, d.params, spec)["largest_impact_m_s"] == w["largest_impact_m_s"]
    grid = [window_check(d, spec, points=5, budget=0)["largest_impact_m_s"]]
    assert w["largest_impact_m_s"] >= grid[0]
    # the turn back's worst lateness is where the largest turn back of every run is
    ft = w["worst_turn_back_lateness_scans"]
    c = simulate_program_cycle(d.params, d.extend, d.retract, cycles=2, dwell=spec.dwell, settle=spec.dwell,
                               controller=SampledController(1e-3, 0.2e-3 + ft * 1e-3, 1e-5))
    assert drive_figures(c, d.params, spec)["turn_back_mm"] == w["turn_back_mm"]
    for bad in (dict(points=1), dict(budget=-1), dict(points=2.5)):
        with pytest.raises(ParameterError, match="points must be"):
            window_check(d, spec, **bad)


def test_the_window_check_finds_the_turn_back_between_the_latenesses_of_a_coarser_grid():
    """The drive the optimiser chose on paper-real (cutoff-curve-trap, 61.4 % less air than the
    cushioned drive over 8 cycles) met every constraint at 17 latenesses and in the search about
    their worst impact; at 0.467-0.47 of a scan late its 4th extend turns back 1.025 mm (the bound
    1 mm).  The window check's 33 latenesses see it, and it binds."""
    from plant.presets import preset
    from tools.air import AirSpec, Drive, window_binds, window_check
    from tools.programs import plant_program
    text = "cutoff-curve-trap=SE,CE,*CE>CS@0.015:0.7:0.02/CE|ES,EC,*EC>CC@0.015:0.7:0.02/EC"
    p = preset("paper-real").replace(valve=4, t_open=0.0)
    d = Drive("cutoff-curve-trap", p, (plant_program(text, 4), np.array([303.076175545, 354.826722436]) * 1e-3),
              (plant_program(text, 4, "retract"), np.array([293.589753866, 31.0809949492]) * 1e-3))
    w = window_check(d, AirSpec(), cycles=4)
    assert w["turn_back_mm"] == pytest.approx(1.0249, abs=1e-4) and 0.46 <= w["worst_turn_back_lateness_scans"] <= 0.47
    assert "turn-back" in window_binds(w, AirSpec(), 4.09) and w["largest_impact_m_s"] <= 0.05


def test_a_speed_rule_template_is_a_default_tried_with_the_trapped_air_holds():
    """The speed-rule templates are the defaults of a cylinder without cushions (none with them:
    they brake on trapped air); their variants are the trapped-air holds with each curve of
    CURVES (each with a lead) unless holds are named, the other templates the four pairs."""
    from tools.air import CURVES, HOLD_PAIRS, _variants, default_templates
    assert default_templates(CylinderParams(valve=4)) == ["cutoff-curve-trap", "cutoff-curve"]
    assert not {"cutoff-curve", "cutoff-curve-trap"} & set(default_templates(CylinderParams(valve=4, lc1=0.03, lc2=0.03)))
    v = _variants(["cutoff-curve", "cutoff"], None)
    assert [x for x in v if x[0] == "cutoff-curve"] == [("cutoff-curve", "CE", "CE", c) for c in CURVES]
    assert [x[1:] for x in v if x[0] == "cutoff"] == list(HOLD_PAIRS)
    assert len(_variants(["cutoff-curve"], ["CE", "SE"])) == 4 * len(CURVES)
    assert all(len(c) == 3 and c[2] > 0 for c in CURVES)


# -- a retract of its own -----------------------------------------------------------------------------
TRAP = "t=SE,CE,*CE>CS@0.03:1.5/CE|ES,EC,*EC>CC@0.02:0.7:0.01/EC"


def test_a_program_with_a_retract_of_its_own_is_written_read_and_run_as_given():
    """After a |, the retract's own phases in its order of travel and its own states: the
    controller's retract plan takes them as they are (no mirror), the simulator's retract
    program is the same, the text reads back exactly, and a retract that is the mirror is
    written without one.  Refused by name: three parts, a different number of phases, a rule in
    the retract's hold; a rule in the retract only still needs --stroke."""
    spec = parse_program(TRAP)
    assert spec.retract is not None and spec.retract.states == (port_state("ES"), port_state("EC"), port_state("EC"))
    assert spec.retract.rules[2] == SpeedRule("CC", 0.02, 0.7, 0.01) and spec.retract.hold == port_state("EC")
    assert parse_program(spec.text()) == spec and spec.text() == TRAP
    p = CylinderParams(valve=4)
    plans = program_plans(spec, EXT, RET, stops=(p.x_start, p.x_end))
    r = plans[Direction.RETRACT]
    assert r.states == spec.retract.states and r.rules == spec.retract.rules and r.hold == port_state("EC")
    assert plans[Direction.EXTEND].states == spec.states
    pr = plant_program(TRAP, 4, "retract")
    assert pr.direction == "retract" and pr.describe() == "ES -> EC -> EC>CC@0.02:0.7:0.01, hold EC"
    assert plant_program(TRAP, 4) == ports_program("extend", ["SE", "CE", "CE>CS@0.03:1.5"], "CE", brake=2, name="t")
    # the template: the simulator's and the controller's agree, the text carries the retract
    assert program_text("cutoff-curve-trap", 4) == "cutoff-curve-trap=SE,CE,*CE>CS@0.03:1.5/CE|ES,EC,*EC>CC@0.03:1.5/EC"
    assert plant_program(program_text("cutoff-curve-trap", 4), 4, "retract") == template("cutoff-curve-trap", "retract")
    # a retract written out that is the mirror: no | part when written back from the programs
    from tools.programs import programs_text
    mirror = "m=SE,CE,*CE>CS@0.03:1.5/CE|ES,EC,*EC>SC@0.03:1.5/EC"
    assert programs_text(plant_program(mirror, 4), plant_program(mirror, 4, "retract")) == \
        "m=SE,CE,*CE>CS@0.03:1.5/CE"
    # the retract's own phases may be more or fewer than the extend's (each takes its own coordinates)
    assert parse_program("SE,CE,*CC/CE|ES,EC/EC").counts == (2, 1)
    for bad, why in (("SE,CE/CE|ES,EC/EC|ES/EC", "after one \\|"),
                     ("SE,CE/CE|ES,EC/EC>SC@0.03:1", "retract hold after the arrival has no speed rule"),
                     ("SE,CE/CE|ES,EX/EC", "retract phase 2"),
                     # a name after the | would have made the extend's phases the name (a review found it)
                     ("n=SE,CE/CE|r=ES,EC/EC", "the retract's own phases after the \\| have none"),
                     ("SE,CE/CE|x=ES,EC/EC", "the retract's own phases after the \\| have none")):
        with pytest.raises(ParameterError, match=why):
            parse_program(bad)
    from dbc.nodecli import Parser
    from firmware_sim.node import add_arguments, settings_from_args
    ap = Parser(prog="firmware_sim")
    add_arguments(ap)
    base = ["--valve", "2/2", "--program", "r=SE,CE,CE/CE|ES,EC,EC>CC@0.03:1/EC", "--extend", "300,300",
            "--retract", "200,100"]
    with pytest.raises(ParameterError, match="speed rule.*give --stroke"):
        settings_from_args(ap.parse_args(base))
    settings_from_args(ap.parse_args(base + ["--stroke", "400"]))


def test_the_retract_brakes_on_the_air_chamber_1_traps():
    """cutoff-curve-trap's retract closes chamber 1 above the curve (no supply air) and vents it
    below: over two cycles at 1 ms + 0.2 ms every stroke arrives within 0.05 m/s from the
    coordinates of a drive the optimiser found, and its retracts take less supply air than the
    same drive's retracts braked on supply air (cutoff-curve)."""
    p = CylinderParams(valve=4)
    cv = (0.015, 0.7, 0.02)
    ext, ret = list(TRAP_DRIVE["extend"]), list(TRAP_DRIVE["retract"])
    assert plant_program(TRAP_DRIVE["program"], 4, "retract") == template("cutoff-curve-trap", "retract", curve=cv)
    runs = {}
    for name in ("cutoff-curve-trap", "cutoff-curve"):
        runs[name] = simulate_program_cycle(p, (template(name, curve=cv), ext), (template(name, "retract", curve=cv), ret),
                                            cycles=2, dwell=0.3, settle=0.3, controller=LOCKSTEP)
    trap = runs["cutoff-curve-trap"]
    assert all(s.reached for s in trap.strokes) and len(trap.strokes) == 4
    assert max(s.max_impact for s in trap.strokes) <= 0.05, [s.max_impact for s in trap.strokes]
    air = {k: sum(s.air_supply for s in c.strokes if s.direction == "retract") for k, c in runs.items()}
    assert air["cutoff-curve-trap"] < air["cutoff-curve"], air


def test_review_findings_on_a_retract_of_its_own():
    """What a review found: the bench checks the retract's own program against the cylinder too
    (a cross-over there needs the valve); the event-mode cycle starts each stroke's valve in the
    hold the stroke before left, not the program's mirror's; program_text keeps a name with a /;
    a code in another script's digits is refused by name; window_check takes a run whose strokes
    do not all arrive."""
    from plant.program import simulate_program
    from tools.air import AirSpec, Drive, window_check
    with pytest.raises(ParameterError, match="cross-over"):
        Scenario(params={"valve": "2/2"}, program="x=SE,CE/CE|ES,ECX/EC", extend=(0.25,), retract=(0.15,))._validate_program()
    with pytest.raises(ParameterError, match="cross-over"):
        Scenario(params={"valve": "2/2"}, program="x=SE,CE/CE|ES,EC>ECX@0.03:1.5/EC", extend=(0.25,),
                 retract=(0.15,))._validate_program()
    # valves with dead times, holds that are not each other's mirror
    p = CylinderParams(valve=4, tau_on=0.01, tau_off=0.01)
    text = "x=SE/CE|ES/EE"                          # supplied to the stop, holds CE and EE
    pe, pr = plant_program(text, 4), plant_program(text, 4, "retract")
    c = simulate_program_cycle(p, (pe, []), (pr, []), cycles=2, dwell=0.3, settle=0.3)
    assert len(c.strokes) == 4 and all(s.reached for s in c.strokes)
    from plant import StrokeOptions
    after = c.strokes[1].final_state                 # the retract's end (its dwell included)
    own = simulate_program(p, pe, [], y0=after, valve0=float(pr.hold), options=StrokeOptions(hold=0.3))[0]
    mirrored = simulate_program(p, pe, [], y0=after, options=StrokeOptions(hold=0.3))[0]   # from EC
    assert c.strokes[2].stroke_time == own.stroke_time != mirrored.stroke_time
    assert program_text("4/2", 4).startswith("4/2=") and program_text("a/b=SE,CE/CE", 4).startswith("a/b=")
    with pytest.raises(ParameterError):
        parse_phase("\u00b2")
    with pytest.raises(ParameterError):
        parse_phase("CE>\u00b2@0.03:1")
    cv = (0.015, 0.7, 0.02)
    pp = CylinderParams(valve=4)
    d = Drive("s", pp, (template("cutoff-curve-trap", curve=cv), [pp.x_start + 0.002, pp.x_start + 0.003]),
              (template("cutoff-curve-trap", "retract", curve=cv), list(TRAP_DRIVE["retract"])))
    w = window_check(d, AirSpec(cycles=2, t_max=1.0), points=2, budget=0)
    assert not w["all_arrived"] and w["largest_impact_m_s"] == float("inf") and w["cycle_drift_bar"] is None
