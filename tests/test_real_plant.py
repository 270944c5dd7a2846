"""A plant like real hardware: ISO 6358 flow, seal friction with stiction, wall heat transfer.

Each effect against the solve_ivp reference with the same equations, the air mass balance with
every effect on, and a physical test of each; with every effect off the paper's figures are
unchanged to the bit.
"""
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from plant import (CylinderParams, ParameterError, SampledController, Solver, StrokeOptions, chamber_masses,
                   from_user_units, simulate_stroke, simulate_strokes)
from plant.model import _port, _port_iso
from plant.params import iso6358_area
from plant.reference import reference_stroke

PAPER = CylinderParams()
#: the paper's lines as ISO 6358 conductances with the same choked flow
C1, C2 = 14e-6 / iso6358_area(1.0), 13e-6 / iso6358_area(1.0)
FRICTION = dict(F0=150.0, fc=200e-6, Fs_ratio=1.4, vs=0.01, cv=300.0)   # ~10 % of the force
EFFECTS = {
    "iso6358": dict(C1=C1, C2=C2, b1=0.3, b2=0.3, m1=0.5, m2=0.5),
    "friction": FRICTION,
    "heat": dict(alpha=30.0, Tw=300.0),
}
EVERYTHING = {k: v for d in EFFECTS.values() for k, v in d.items()}


def test_with_every_effect_off_the_baseline_is_the_papers_to_the_bit():
    r = simulate_stroke(PAPER, 0.355, 0.385, record=False)
    assert r.final_velocity == 0.6331100769943359       # docs/real-plant.md's figure, unchanged
    assert r.stroke_time == 1.54632092874149


def test_iso6358_conductance_converts_to_about_5_mm2_per_dm3_s_bar():
    assert iso6358_area(1e-8) == pytest.approx(5.03e-6, rel=1e-3)
    # choked: the same mass flow through the converted area as through C
    g_sv, _ = _port(0.1e6, 293.0, 0.6e6, 293.0, math.sqrt(1.4 / (288 * 293.0)), iso6358_area(1e-8), 1.4,
                    math.sqrt(1.4 / 288))
    g_iso, _ = _port_iso(0.1e6, 293.0, 0.6e6, 293.0, 1e-8, 0.528, 0.5)
    assert g_iso == pytest.approx(g_sv, rel=2e-3)
    # a smaller critical ratio chokes later: less flow at the braking phase's ratios
    g_b3, _ = _port_iso(0.45e6, 293.0, 0.6e6, 293.0, 1e-8, 0.3, 0.5)
    g_b5, _ = _port_iso(0.45e6, 293.0, 0.6e6, 293.0, 1e-8, 0.528, 0.5)
    assert g_b3 < 0.9 * g_b5


@pytest.mark.parametrize("name", list(EFFECTS) + ["everything"])
@pytest.mark.slow
def test_each_effect_agrees_with_the_solve_ivp_reference(name):
    p = PAPER.replace(**(EVERYTHING if name == "everything" else EFFECTS[name]))
    r = simulate_stroke(p, 0.355, 0.385, solver=Solver(h=5e-5), record=False)
    ref = reference_stroke(p, 0.355, 0.385, rtol=1e-10)
    assert r.reached and ref["reached"]
    assert_allclose(r.final_velocity, ref["final_velocity"], rtol=2e-4)
    assert_allclose(r.stroke_time, ref["stroke_time"], atol=2e-4)
    assert_allclose(r.rebound, ref["rebound"], atol=2e-5)


def test_each_effect_changes_the_stroke():
    base = simulate_stroke(PAPER, 0.355, 0.385, record=False)
    for name, eff in EFFECTS.items():
        r = simulate_stroke(PAPER.replace(**eff), 0.355, 0.385, record=False)
        assert abs(r.final_velocity - base.final_velocity) > 5e-3, name


@pytest.mark.parametrize("ctrl", [None, SampledController(1e-3)], ids=["event", "sampled"])
def test_the_air_mass_balance_closes_with_every_effect_on(ctrl):
    p = PAPER.replace(**EVERYTHING)
    r = simulate_stroke(p, 0.355, 0.385, controller=ctrl, options=StrokeOptions(hold=0.5))
    y0, y1 = r.trajectory.y[:, 0], r.final_state
    m0 = sum(chamber_masses(y0, p))
    m1 = sum(chamber_masses(y1, p))
    net = r.air_supply - r.air_returned - r.air_vented + r.air_drawn
    assert_allclose(m1 - m0, net, rtol=1e-6, atol=1e-9)


def test_below_breakaway_the_piston_does_not_creep():
    """Mid-stroke at rest; the cylinder's largest force (≈ 3.35 kN) stays below a 4 kN breakaway."""
    p = PAPER.replace(F0=3000.0, Fs_ratio=4000.0 / 3000.0)
    y0 = np.array([0.3e6, 293.0, 0.3e6, 293.0, 0.2, 0.0, 0, 0, 0, 0])
    for ctrl in (None, SampledController(1e-3)):
        r = simulate_stroke(p, 0.355, 0.385, y0=y0, solver=Solver(t_max=1.0), controller=ctrl)
        assert not r.reached
        assert np.all(r.trajectory.x == 0.2) and np.all(r.trajectory.v == 0.0)
    # and just above it, it breaks away and moves
    p2 = PAPER.replace(F0=2000.0, Fs_ratio=1.2)
    r = simulate_stroke(p2, 0.355, 0.385, y0=y0, solver=Solver(t_max=1.0), record=False)
    assert r.max_speed > 0.01


def test_a_piston_that_stops_against_friction_is_held_by_stiction():
    """Braking hard with strong friction: the piston stops short of the end and stays."""
    p = PAPER.replace(F0=800.0, fc=400e-6, Fs_ratio=1.5, cv=500.0)
    r = simulate_stroke(p, 0.30, 0.385, solver=Solver(t_max=3.0))
    tr = r.trajectory
    still = (tr.v == 0.0) & (tr.x > p.x_start + 1e-3) & (tr.x < p.x_end - 1e-3)
    assert np.any(still), "the piston should stick somewhere mid-stroke"
    i = np.argmax(still)
    # stuck: no creep while the friction holds it
    j = i + np.argmax(tr.v[i:] != 0.0) if np.any(tr.v[i:] != 0.0) else tr.t.size
    assert j - i > 10 and np.ptp(tr.x[i:j]) == 0.0


def test_wall_heat_transfer_relaxes_the_chambers_after_a_stop_and_adiabatic_is_its_limit():
    hot = simulate_stroke(PAPER.replace(alpha=50.0, Tw=293.0), 0.37173, 0.39, options=StrokeOptions(hold=3.0))
    adiabatic = simulate_stroke(PAPER, 0.37173, 0.39, options=StrokeOptions(hold=3.0))
    tiny = simulate_stroke(PAPER.replace(alpha=1e-9), 0.37173, 0.39, record=False)
    assert tiny.final_velocity == pytest.approx(adiabatic.final_velocity, rel=1e-8)
    T_end_hot = hot.final_state[[1, 3]]
    T_end_adi = adiabatic.final_state[[1, 3]]
    # after 3 s at the cap (time constant ≈ 2 s for chamber 1) the walls took most of it back
    assert np.all(np.abs(T_end_hot - 293.0) < 0.5 * np.abs(T_end_adi - 293.0) + 1e-3)


@pytest.mark.parametrize("field,value,needle", [
    ("C1", -1e-8, "C1 must be >= 0"), ("b1", 1.0, "critical pressure ratio"), ("m2", 0.0, "subsonic index"),
    ("Fs_ratio", 0.5, "breakaway"), ("vs", 0.0, "Stribeck"), ("alpha", -1.0, "alpha must be >= 0"),
    ("Tw", 0.0, "Tw must be > 0"), ("F0", float("nan"), "finite"),
])
def test_bad_hardware_parameters_are_refused_naming_the_field(field, value, needle):
    with pytest.raises(ParameterError, match=needle):
        PAPER.replace(**{field: value}).validate()


def test_hardware_parameters_in_user_units():
    p = from_user_units({"C1": 2.8, "b1": 0.3, "fc": 200.0, "F0": 150})
    assert p.C1 == pytest.approx(2.8e-8) and p.fc == pytest.approx(200e-6) and p.friction


# -- the valve: dead times, a moving spool, four types ---------------------------------------------
VALVES = {
    "dead times": dict(tau_on=0.01, tau_off=0.008),
    "spool travel": dict(t_open=0.01),
    "5/3 closed centre": dict(valve=2, tau_on=0.005, t_open=0.008),
    "5/3 exhaust centre": dict(valve=3, tau_on=0.003, t_open=0.006),
}


@pytest.mark.parametrize("name", list(VALVES))
def test_valve_timing_agrees_with_the_solve_ivp_reference(name):
    """The reference takes the spool's ramp at every instant exactly; the kernels take each
    step's middle position."""
    p = PAPER.replace(**VALVES[name])
    r = simulate_stroke(p, 0.355, 0.385, solver=Solver(h=5e-5), record=False)
    ref = reference_stroke(p, 0.355, 0.385, rtol=1e-10)
    assert_allclose(r.final_velocity, ref["final_velocity"], rtol=1e-5)
    assert_allclose(r.stroke_time, ref["stroke_time"], atol=1e-6)
    assert_allclose(r.rebound, ref["rebound"], atol=1e-6)


def test_a_dead_time_moves_the_effective_switching_point_by_about_v_tau():
    """The controller commands braking at x1; the spool moves tau later, v·tau further on."""
    tau = 0.01
    r = simulate_stroke(PAPER.replace(tau_on=tau, tau_off=tau), 0.355, 0.385)
    tr = r.trajectory
    moving = np.flatnonzero((tr.t > 0.05) & (tr.Y > 0.5))[0]          # the spool in the braking position
    at_x1 = np.flatnonzero(tr.x >= 0.355)[0]
    assert tr.t[moving] - tr.t[at_x1] == pytest.approx(tau, abs=2e-4)
    assert tr.x[moving] - 0.355 == pytest.approx(tr.v[at_x1] * tau, rel=0.05)
    # without the dead time the spool is there at once
    r0 = simulate_stroke(PAPER, 0.355, 0.385)
    first = np.flatnonzero((r0.trajectory.t > 0.05) & (r0.trajectory.Y > 0.5))[0]
    assert r0.trajectory.x[first] == pytest.approx(0.355, abs=0.05e-3)   # the row after the crossing


def test_a_closed_centre_valve_holds_the_piston_where_it_is():
    """Both solenoids off on a 5/3 closed centre mid-stroke: the chambers are shut, the piston
    comes to rest on its air springs (no further travel than the air allows) and stays."""
    from plant import _kernels as K
    from plant.integrate import get_tableau
    p = PAPER.replace(valve=2)
    r = simulate_stroke(p, 0.39, 0.39, solver=Solver(t_max=0.9), record=False)       # accelerating, mid-stroke at 0.9 s
    assert not r.reached and 0.05 < r.final_state[4] < 0.35
    y = r.final_state.copy()
    x0 = y[4]
    tab = get_tableau("rk4")
    trk = K.new_track(1.0, y)
    K.advance(y, 0.5, p.to_vector(), 3.0, 1e-4, tab.A, tab.b, trk, np.empty((0, K.RECW)), 0, 0.0)
    m0, m1 = sum(chamber_masses(r.final_state, p)), sum(chamber_masses(y, p))
    assert m1 == pytest.approx(m0, rel=1e-9)          # no air in or out: both ports closed
    assert abs(y[4] - x0) < 0.1 and abs(y[5]) < 0.5   # held, oscillating on its air springs
    assert p.x_start < y[4] < p.x_end


def test_an_exhaust_centre_valve_vents_both_chambers():
    from plant import _kernels as K
    from plant.integrate import get_tableau
    p = PAPER.replace(valve=3)
    y = np.array([0.5e6, 293.0, 0.5e6, 293.0, 0.2, 0.0, 0, 0, 0, 0])
    tab = get_tableau("rk4")
    K.advance(y, 0.5, p.to_vector(), 2.0, 1e-4, tab.A, tab.b, K.new_track(1.0, y), np.empty((0, K.RECW)), 0, 0.0)
    assert y[0] == pytest.approx(p.pa, rel=1e-3) and y[2] == pytest.approx(p.pa, rel=1e-3)


@pytest.mark.parametrize("ctrl", [None, SampledController(1e-3, 0.2e-3)], ids=["event", "sampled"])
def test_a_bistable_valve_is_the_same_flow_path_as_the_monostable(ctrl):
    """Without dead times the 5/2's two positions connect the chambers as the 4/2's do: two cycles
    of both directions (the holds after each arrival and the dwells included) are the same run
    to the bit: every sample of every state row (both pressures and temperatures, position,
    velocity, the air totals), the valve signal, and every stroke's metrics and final state."""
    from plant.simulate import simulate_cycle
    a, b = (simulate_cycle(p, (0.355, 0.385), (0.045, 0.015), cycles=2, dwell=0.3, controller=ctrl)
            for p in (PAPER, PAPER.replace(valve=1)))
    np.testing.assert_array_equal(a.trajectory.t, b.trajectory.t)
    np.testing.assert_array_equal(a.trajectory.y, b.trajectory.y)
    np.testing.assert_array_equal(a.trajectory.Y, b.trajectory.Y)
    assert set(np.unique(a.trajectory.Y)) == {0.0, 1.0}          # the valve did switch both ways
    assert a.stroke_offsets == b.stroke_offsets
    assert [s.direction for s in a.strokes] == ["extend", "retract"] * 2
    for sa, sb in zip(a.strokes, b.strokes, strict=True):
        assert sa.reached and sa.to_dict() == sb.to_dict()
        np.testing.assert_array_equal(sa.final_state, sb.final_state)
        assert sa.final_valve == sb.final_valve


@pytest.mark.parametrize("ctrl", [None, SampledController(1e-3)], ids=["event", "sampled"])
def test_the_mass_balance_closes_with_a_moving_spool(ctrl):
    p = PAPER.replace(valve=3, tau_on=0.004, tau_off=0.002, t_open=0.01, **EVERYTHING)
    r = simulate_stroke(p, 0.355, 0.385, controller=ctrl, options=StrokeOptions(hold=0.3))
    m0 = sum(chamber_masses(r.trajectory.y[:, 0], p))
    m1 = sum(chamber_masses(r.final_state, p))
    net = r.air_supply - r.air_returned - r.air_vented + r.air_drawn
    assert_allclose(m1 - m0, net, rtol=1e-6, atol=1e-9)


def test_valve_types_by_name_in_user_units():
    assert from_user_units({"valve": "5/3-closed", "tau_on": 10}).valve == 2
    assert from_user_units({"tau_on": 10}).tau_on == pytest.approx(0.01)
    with pytest.raises(ParameterError, match="valve must be one of"):
        from_user_units({"valve": "3/2"})
    with pytest.raises(ParameterError, match="tau_on must be within"):
        PAPER.replace(tau_on=2.0).validate()


# -- end-position cushions ------------------------------------------------------------------------
CUSHION = dict(lc2=0.03, fc2=6e-6, lc1=0.03, fc1=6e-6)


def test_a_tuned_cushion_lowers_the_impact_of_an_unbraked_stroke():
    bare = simulate_stroke(PAPER, 0.39, 0.39, options=StrokeOptions(hold=0.5), record=False)
    cushioned = simulate_stroke(PAPER.replace(**CUSHION), 0.39, 0.39, options=StrokeOptions(hold=0.5), record=False)
    assert bare.max_impact > 0.35
    assert cushioned.reached and cushioned.max_impact < 0.1


def test_a_too_tight_cushion_bounces_the_piston_back():
    r = simulate_stroke(PAPER.replace(lc2=0.03, fc2=1e-6), 0.39, 0.39, record=False)
    assert r.rebound > 0.01


@pytest.mark.parametrize("kw", [CUSHION, dict(lc2=0.02, fc2=1e-6)], ids=["tuned", "tight"])
def test_cushions_agree_with_the_solve_ivp_reference(kw):
    """The throttled chamber spends long near the choking ratio, where docs/model.md's flow function
    jumps by 0.04 % (0.528 / 0.579, not located): RK4 converges there at first order, to 1e-3."""
    p = PAPER.replace(**kw)
    r = simulate_stroke(p, 0.39, 0.39, solver=Solver(h=5e-5), record=False)
    ref = reference_stroke(p, 0.39, 0.39, rtol=1e-10)
    assert_allclose(r.final_velocity, ref["final_velocity"], rtol=1e-3)
    assert_allclose(r.rebound, ref["rebound"], atol=1e-5)


def test_the_mass_balance_closes_through_a_cushion():
    p = PAPER.replace(**CUSHION)
    r = simulate_stroke(p, 0.39, 0.39, options=StrokeOptions(hold=0.3))
    m0, m1 = sum(chamber_masses(r.trajectory.y[:, 0], p)), sum(chamber_masses(r.final_state, p))
    assert_allclose(m1 - m0, r.air_supply - r.air_returned - r.air_vented + r.air_drawn, rtol=1e-6, atol=1e-9)


# -- presets and the air bill --------------------------------------------------------------------
def test_every_preset_validates_names_its_sources_and_changes_only_what_it_says():
    from plant.presets import PRESETS, describe, preset
    for name, entry in PRESETS.items():
        p = preset(name)
        for line in describe(name)[1:]:
            assert "(" in line and ")" in line          # a source or "assumption" for each value
        untouched = set(PAPER.to_dict()) - set(entry["params"])
        assert all(getattr(p, k) == getattr(PAPER, k) for k in untouched)
    assert preset("paper") == PAPER
    with pytest.raises(ParameterError, match="unknown preset"):
        preset("paper-rael")


def test_the_air_bill_compares_both_drives_on_the_same_cycle(tmp_path, capsys):
    from tools.cli import main
    from tools.compare import compare
    c = compare(PAPER, cycles=2)
    assert c.braking["all_arrived"] and c.cushioned["all_arrived"]
    assert c.cushioned["coordinates_mm"]["extend"] == [390.0, 390.0]            # never brakes
    assert c.braking["max_impact_m_s"]["extend"] < 0.15
    assert c.cushioned["air_supply_nl_per_cycle"] > 20 and c.braking["air_supply_nl_per_cycle"] > 20
    assert c.air_saved == pytest.approx(1 - c.braking["air_supply_kg_per_cycle"]
                                        / c.cushioned["air_supply_kg_per_cycle"], abs=1e-5)
    png = tmp_path / "air.png"
    assert main(["compare", "--cycles", "1", "--plot", str(png), "--json"]) == 0
    out = capsys.readouterr().out
    assert '"air_saved_percent"' in out and png.stat().st_size > 10_000


# -- the valve on the wire: solenoids, fault outputs, the plant node ------------------------------
def test_the_controller_drives_each_valve_type_by_its_solenoids():
    from firmware_sim.engine import FAULT_OUTPUTS
    from firmware_sim.node import VALVE_TYPES, solenoids
    from firmware_sim.program import OutputImage
    assert solenoids(OutputImage(1), VALVE_TYPES["4/2"]) == (1, 0)
    assert solenoids(OutputImage(0), VALVE_TYPES["4/2"]) == (0, 0)
    for name in ("5/2", "5/3-closed", "5/3-exhaust"):
        assert solenoids(OutputImage(1), VALVE_TYPES[name]) == (1, 0)
        assert solenoids(OutputImage(0), VALVE_TYPES[name]) == (0, 1)
        assert solenoids(FAULT_OUTPUTS["deenergise"], VALVE_TYPES[name]) == (0, 0)
    assert solenoids(FAULT_OUTPUTS["retract"], VALVE_TYPES["4/2"]) == (1, 0)


@pytest.mark.parametrize("vtype,off,expect", [(0, None, 0.0), (1, None, "hold"), (2, None, 0.5), (3, None, 0.5)])
def test_the_plant_node_moves_each_valve_type_as_its_solenoids_say(vtype, off, expect):
    from plant.node import PlantModel
    m = PlantModel(PAPER.replace(valve=vtype))
    m.command(1, 0)
    assert m.valve == 1.0
    m.command(0, 0)                               # both off
    assert m.valve == (1.0 if expect == "hold" else expect)
    if vtype:
        m.command(0, 1)
        assert m.valve == 0.0


def test_the_plant_node_follows_the_valves_dead_time():
    from plant.node import PlantModel
    m = PlantModel(PAPER.replace(tau_on=0.01, tau_off=0.01))
    m.command(0)                                  # release towards the extend position at t = 0
    m.advance(0.005)
    assert m.spool == 1.0                         # still waiting out the dead time
    m.advance(0.006)
    assert m.spool == 0.0


def test_a_lockstep_bench_with_a_closed_centre_valve_equals_the_sampled_simulation(bus_cfg):
    from tools.bench import Scenario, run_bench
    from plant import simulate_cycle
    params = {"valve": "5/3-closed", "tau_on": 8, "tau_off": 12, "t_open": 4}
    res = run_bench(Scenario(bus=bus_cfg, cycles=1, params=params, timeout=90.0, max_impact=1.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    p = from_user_units(params)
    sim = simulate_cycle(p, res.scenario.extend, res.scenario.retract, cycles=1, dwell=res.scenario.dwell,
                         settle=0.5, controller=SampledController(1e-3, position_resolution=1e-5), record=False)
    for s, r in zip(rep["strokes"], sim.strokes):
        assert int(round(s["impact_velocity_m_s"] * 1e4)) == int(round(r.final_velocity * 1e4))
        assert s["impacts"] == r.impacts
        # the air bill from the plant's PlantAir frames: the window less up to 10 ms at each end
        assert s["air_supply_nl"] == pytest.approx(r.air_supply_nl, rel=0.03)
    assert rep["air"]["air_supply_nl_per_cycle"] == pytest.approx(sum(r.air_supply_nl for r in sim.strokes), rel=0.03)


def test_the_reference_follows_a_piston_that_sticks_mid_stroke_and_breaks_away_again():
    """paper-real braked at 250 mm to 300 mm is pushed back, stops mid-stroke, is held by
    stiction, breaks away and drives on to the end.  The reference once chattered about v = 0
    inside one piece in steps of picoseconds there (it ran for hours, its dense output
    growing): now it ends each stick and breakaway with an event, in a second here (a
    subprocess with a timeout, so that a hang fails the test), and agrees with the adaptive
    kernel: the arrival to 2e-5 relative, its time to 1 us."""
    import json
    import subprocess
    import sys

    from plant.presets import preset
    code = ("import json; from plant.presets import preset; from plant.reference import reference_stroke; "
            "r = reference_stroke(preset('paper-real'), 0.25, 0.30, rtol=1e-8); "
            "print(json.dumps({k: float(r[k]) for k in ('final_velocity', 'stroke_time', 'rebound', 'nfev')} "
            "| {'reached': bool(r['reached'])}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    ref = json.loads(out.stdout.strip().splitlines()[-1])
    b = simulate_strokes(preset("paper-real"), [0.25], [0.30], "extend", solver=Solver("dopri5", rtol=1e-8))
    assert ref["reached"] and b.reached[0]
    assert ref["rebound"] > 0.05                          # it was pushed back ~79 mm first
    assert_allclose(b.final_velocity[0], ref["final_velocity"], rtol=2e-5)
    assert abs(b.stroke_time[0] - ref["stroke_time"]) < 1e-6
    assert ref["nfev"] < 100_000
