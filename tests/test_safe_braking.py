"""Every stroke arrives softly, everywhere the table claims, and the bench report proves it.

Off the nominal point on purpose: between the table's nodes, in cycles with and without a dwell,
after the arrival, at the latest switching instant, and with coordinates past the cliff.
"""
import json
import math
import re

import numpy as np
import pytest

from firmware_sim.flash import FlashBanks
from firmware_sim.program import ControlProgram, Coordinates, Direction, InputImage, Phase
from firmware_sim.table import CoordinateTable, pack
from plant import (CylinderParams, SampledController, StrokeOptions, from_user_units, simulate_cycle, simulate_stroke,
                   simulate_strokes)
from tools.bench import Scenario, run_bench
from tools.cli import main
from tools.optimize import critical_braking
from tools.table import GridSpec, generate_table, prove_table, table_rows

GRID = dict(stroke=(0.35, 0.45), mass=(250.0, 300.0), pressure=(0.6e6,))
LOCKSTEP = SampledController(1e-3, position_resolution=1e-5)   # what a lockstep bench run is


@pytest.fixture(scope="module")
def tables(run_cache, tmp_path_factory):
    """Small generated tables for cycles with no dwell and with 0.3 s, flashed (generated once a
    run; each module instance flashes its own directory: a controller writes to its flash)."""
    # with no dwell this grid's bound is 0.19 m/s (the strokes start from each other's arrival):
    # above the bench's 0.15, so the limit is named (and the benches below hold each table to
    # its own promise)
    made = run_cache.get("safe_braking-tables", lambda _: {dwell: generate_table(
        GridSpec(**GRID, dwell=dwell, proof_points=6, max_impact=0.2), sequence=1) for dwell in (0.0, 0.3)})
    out = {}
    for dwell, res in made.items():
        flash = tmp_path_factory.mktemp(f"flash-{dwell:g}")
        FlashBanks(str(flash)).install(pack(res.table))
        out[dwell] = (res, str(flash))
    return out


def _img(x, end_ext=False, end_ret=False):
    return InputImage(position=x, end_extended=end_ext, end_retracted=end_ret, valid=True, kinematics_age=0.0)


# -- arrival ends the stroke ---------------------------------------------------------------------
def test_arrival_latches_the_positioning_signal_whatever_the_position():
    prog = ControlProgram(Coordinates(0.37, 0.39, 0.03, 0.01))
    prog.command(Direction.EXTEND)
    assert prog.run(_img(0.2)).phase == Phase.ACCELERATION
    assert prog.run(_img(0.38)).phase == Phase.BRAKING
    assert prog.run(_img(0.39, end_ext=True)).phase == Phase.POSITIONING
    # pushed back off the cap into the braking zone, even below the braking start: still held
    for x in (0.3899, 0.385, 0.36, 0.2):
        out = prog.run(_img(x))
        assert out.phase == Phase.POSITIONING and out.valve == 0 and not prog.busy
    prog.command(Direction.RETRACT)   # the next stroke: phases by position again
    assert prog.run(_img(0.385)).phase == Phase.ACCELERATION


def test_in_a_cycle_the_dwell_holds_positioning_and_then_the_next_stroke_begins():
    prog = ControlProgram(Coordinates(0.37, 0.39, 0.03, 0.01), dwell_scans=3)
    prog.command(Direction.EXTEND, cycles=2)
    prog.run(_img(0.2))
    outs = [prog.run(_img(x, end_ext=(i == 0))) for i, x in enumerate((0.39, 0.385, 0.36))]
    assert [o.phase for o in outs[:2]] == [Phase.POSITIONING, Phase.POSITIONING]
    assert all(o.direction == Direction.EXTEND for o in outs[:2])
    assert outs[2].direction == Direction.RETRACT     # the third scan of the dwell starts the retract


@pytest.mark.parametrize("ctrl", [None, LOCKSTEP], ids=["event", "sampled"])
def test_a_soft_arrival_is_not_followed_by_a_hard_second_impact(ctrl):
    """Braking to the end: the braking chamber pushes the piston back off the cap; with the
    positioning signal held it comes back softly (braked again it came back at 0.64 m/s)."""
    r = simulate_stroke(CylinderParams(), 0.37173, 0.39, controller=ctrl, options=StrokeOptions(hold=0.5),
                        record=False)
    assert r.reached and r.final_velocity < 0.07
    assert r.impacts >= 2
    assert r.max_impact < 0.1
    assert 0.0 < r.travel_back < 2e-3


def test_the_sampled_cycle_keeps_positioning_through_the_dwell():
    c = simulate_cycle(CylinderParams(), (0.37173, 0.39), (0.0272, 0.01), cycles=1, dwell=0.3,
                       controller=LOCKSTEP)
    ext = c.strokes[0]
    tr = ext.trajectory
    after = tr.t > ext.stroke_time + 2e-3          # one scan for the switch to be seen
    assert np.any(after) and np.all(tr.Y[after] == 0.0)
    assert np.min(tr.x[after]) > 0.39 - 2e-3       # stays at the cap (was driven back to 256 mm)
    assert ext.window == pytest.approx(ext.stroke_time + 0.3, abs=2e-3)


def test_a_stroke_that_never_brakes_reports_its_real_impact():
    for ctrl in (None, SampledController(1e-3)):
        r = simulate_stroke(CylinderParams(m=250), 0.39, 0.39, controller=ctrl, record=False)
        assert r.reached and r.final_velocity > 0.3 and r.max_impact == r.final_velocity


# -- the bench in cycles equals the sampled simulation, and keeps the table's promise -------------
@pytest.mark.parametrize("point,dwell", [((400.0, 275.0), 0.0), ((400.0, 275.0), 0.3), ((350.0, 250.0), 0.3)],
                         ids=["off-grid-no-dwell", "off-grid-dwell-0.3s", "node-dwell-0.3s"])
@pytest.mark.slow
def test_five_lockstep_cycles_equal_the_sampled_simulation(tables, bus_cfg, point, dwell):
    """Between the table's nodes with and without a dwell (the strokes of a cycle start from each
    other's arrival states), and at a node (~15 s each under load: the node with no dwell, the
    least telling case, is not run)."""
    res, flash = tables[dwell]
    params = {"L": point[0], "m": point[1], "pm": 0.6}
    promise = res.table.metadata["promise"]["max_impact_m_s"]
    # with no dwell the strokes of a cycle start from each other's arrival states, and the table
    # promises more than the bench's default limit: hold the run to the table's own promise
    rep = run_bench(Scenario(bus=bus_cfg, cycles=5, dwell=dwell, flash_dir=flash, params=params,
                             timeout=120.0, max_impact=max(0.15, promise + 1e-3))).report
    assert rep["outcome"] == "completed", rep["explanation"]
    p = from_user_units(params)
    e1, e2, r1, r2 = res.table.lookup(p.L, p.m, p.pm)
    sim = simulate_cycle(p, (e1, e2), (r1, r2), cycles=5, dwell=dwell, settle=0.5, controller=LOCKSTEP,
                         record=False)
    assert len(rep["strokes"]) == len(sim.strokes) == 10
    q = lambda v: int(round(v * 1e4))   # noqa: E731  (the DBC's 0.1 mm/s)
    for s, r in zip(rep["strokes"], sim.strokes):
        assert s["reached"] and r.reached and s["ok"]
        assert q(s["impact_velocity_m_s"]) == q(r.final_velocity)
        assert q(s["max_impact_m_s"]) == q(r.max_impact)
        assert s["impacts"] == r.impacts
        assert s["stroke_time_s"] == pytest.approx(r.stroke_time, abs=1.01e-3)
        assert s["travel_back_mm"] == pytest.approx(r.travel_back * 1e3, abs=0.02)
        assert s["max_impact_m_s"] <= promise + 1e-4


@pytest.mark.slow
def test_a_flashed_table_runs_over_canopen_as_over_the_contract(tables, bus_cfg):
    """The controller as a CANopen master with a flashed table: it looks the coordinates up for
    the cylinder and the lockstep bench over CANopen lands as the sampled simulation of the
    table's lookup does, impact for impact (to the wire's 0.1 mm/s)."""
    res, flash = tables[0.3]
    params = {"L": 400.0, "m": 275.0, "pm": 0.6}
    rep = run_bench(Scenario(bus=bus_cfg, cycles=1, dwell=0.3, flash_dir=flash, params=params, profile="canopen",
                             timeout=120.0, max_impact=0.2)).report
    assert rep["outcome"] == "completed", rep["explanation"]
    assert rep["profile"] == "canopen"
    p = from_user_units(params)
    e1, e2, r1, r2 = res.table.lookup(p.L, p.m, p.pm)
    assert [s["x1_mm"] for s in rep["strokes"]] == pytest.approx([e1 * 1e3, r1 * 1e3], abs=1e-3)
    sim = simulate_cycle(p, (e1, e2), (r1, r2), cycles=1, dwell=0.3, settle=0.5, controller=LOCKSTEP, record=False)
    q = lambda v: int(round(v * 1e4))   # noqa: E731  (the DBC's 0.1 mm/s)
    for s, r in zip(rep["strokes"], sim.strokes, strict=True):
        assert s["reached"] and r.reached
        assert q(s["impact_velocity_m_s"]) == q(r.final_velocity) and s["impacts"] == r.impacts


def test_a_stroke_past_the_cliff_fails_the_run_with_exit_status_3(bus_cfg, capsys):
    rc = main(["bench", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port), "--json",
               "--extend", "355,385", "--retract", "45,15"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 3 and rep["outcome"] == "impact limit exceeded"
    ext = rep["strokes"][0]
    assert not ext["ok"] and ext["max_impact_m_s"] > 0.5 and "turned back" in ext["failure"]
    assert "stroke 1 (extend)" in rep["explanation"]


def test_a_stroke_that_never_brakes_fails_the_bench_with_its_real_impact(bus_cfg, capsys):
    rc = main(["bench", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port), "--json",
               "--extend", "390,390", "--retract", "27,10", "--param", "m=250"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 3
    assert rep["strokes"][0]["impact_velocity_m_s"] > 0.3 and not rep["strokes"][0]["ok"]


def test_a_cylinder_outside_the_flashed_table_is_refused(tables, bus_cfg, capsys):
    _, flash = tables[0.3]
    rc = main(["bench", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port), "--json",
               "--flash", flash, "--param", "L=600", "--param", "m=250"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 1 and rep["outcome"] == "controller refused"
    assert "OUT_OF_TABLE" in rep["explanation"] and rep["strokes"] == []


def test_the_default_bench_runs_computed_coordinates_and_arrives_softly(bus_cfg):
    res = run_bench(Scenario(bus=bus_cfg, cycles=1, timeout=60.0))
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    assert "table generator's rule" in rep["coordinates"]
    assert res.scenario.extend[1] == pytest.approx(0.39) and 0.36 < res.scenario.extend[0] < 0.38
    assert all(s["max_impact_m_s"] < 0.15 for s in rep["strokes"])


# -- the table: safe between its nodes, by construction and by proof ------------------------------
def test_generated_tables_record_their_cycle_and_are_proved_safe(tables):
    for dwell, (res, _) in tables.items():
        md = res.table.metadata
        assert md["cycle"] == {"from_rest": False, "dwell_s": dwell}
        t = res.table
        cells = (len(t.stroke) - 1) * (len(t.mass) - 1)
        assert md["proof"]["safe"] and md["proof"]["points"] == t.entries.size // 4 + cells * (1 + 6)
        gu = md["guarantee"]
        assert gu["cells"] == cells and gu["falsification"]["counter_examples"] == 0
        assert md["promise"]["max_impact_m_s"] >= gu["bound_max_impact_m_s"] - 1e-4
        pr = md["promise"]
        assert pr["v_on_time_max_m_s"] <= pr["v_late_max_m_s"] + 1e-9 <= pr["max_impact_m_s"] + 2e-9
        rows = table_rows(res.table)
        assert all(r["extend_v_on_time_m_s"] is not None and r["retract_v_late_m_s"] is not None for r in rows)
        # the honest late window: switching one scan + latency late is faster than on time
        assert np.all(res.v_worst >= res.v_on_time - 1e-9)


def test_the_lookup_between_nodes_is_on_the_safe_side_of_an_independent_cliff(tables):
    """Off-grid points the proof did not use, against the one-cylinder critical search of
    tools.optimize (another code path): from rest, the first stroke of every cycle."""
    res, _ = tables[0.3]
    rng = np.random.default_rng(99)
    for _ in range(3):
        L, m = rng.uniform(0.35, 0.45), rng.uniform(250.0, 300.0)
        p = CylinderParams(L=L, m=m, pm=0.6e6)
        e1, _, _, _ = res.table.lookup(L, m, 0.6e6)
        crit = critical_braking(p, "extend", resolution=5e-6)
        assert e1 >= crit.x_critical + 0.04e-3, (L, m, e1, crit.x_critical)


def _unsafe_image():
    """Entries a clearance from the cliff at two pressure nodes, as the old generator made them,
    with no proof: the lookup at the pressure between them crosses the cliff there."""
    res = generate_table(GridSpec((0.45,), (300.0,), (0.4e6, 0.5e6), dwell=None, proof_points=4), prove=False)
    return res.table


def test_the_proof_finds_an_interpolation_that_crosses_the_cliff_and_the_generator_mends_it():
    import tools.table as T
    t = _unsafe_image()
    proof = prove_table(t, points_per_cell=4)
    assert not proof.safe and proof.failures[0]["deficit_m"] > 0
    # the generator's correction mends it (lowering the failing cell's nodes by its deficit)
    from firmware_sim.table import pack, unpack
    mended = unpack(pack(t))
    T._lower_cells(mended, proof)
    assert prove_table(mended, points_per_cell=4).safe and prove_table(mended, points_per_cell=4, seed=7).safe
    # and the generator's own image needs no mending: its bound over the cell braked later
    # than the old entries where they crossed the cliff, before any proof
    res = generate_table(GridSpec((0.45,), (300.0,), (0.4e6, 0.5e6), dwell=None, proof_points=4))
    assert res.proof.safe and res.corrections == 0 and not res.falsification.failures
    e_old, e_new = t.entries.reshape(-1, 4), res.table.entries.reshape(-1, 4)
    assert np.all(e_new[:, 0] >= e_old[:, 0]) and np.all(e_new[:, 2] <= e_old[:, 2])
    assert np.any(e_new[:, 0] > e_old[:, 0] + 1e-5) or np.any(e_new[:, 2] < e_old[:, 2] - 1e-5)
    assert prove_table(res.table, points_per_cell=4, seed=7).safe     # and at points it never saw


def test_a_screening_proof_finds_the_same_failures_for_fewer_strokes_and_claims_no_figures():
    """The generator's screening rounds run only the strokes near the cliff and those of the
    cycle: on an unsafe image they find the failures the whole proof finds near the cliff
    (the same points, deficits and states) for fewer strokes; on the mended image they pass,
    say that they screened, and the whole proof after them (one memo, as in the generator)
    answers their strokes from it."""
    import tools.table as T
    t = _unsafe_image()
    full = prove_table(t, points_per_cell=4, seed=2)
    scr = prove_table(t, points_per_cell=4, seed=2, screen=True)
    key = lambda f: (f["L"], f["m"], f["p"], f["direction"], f["state"])    # noqa: E731
    assert not full.safe and not scr.safe and scr.screen and not full.screen
    assert sorted(map(key, scr.failures)) == sorted(map(key, full.failures))
    assert {key(f): f["deficit_m"] for f in scr.failures} == {key(f): f["deficit_m"] for f in full.failures}
    assert scr.strokes < full.strokes
    assert math.isnan(scr.v_on_time_max) and math.isnan(scr.impact_max)      # nothing it did not measure
    n_bad, n_points = (int(x) for x in re.match(r"(\d+) of (\d+) points unsafe", full.summary()).groups())
    assert 0 < n_bad <= n_points == full.points and f"of {full.checks} checks" in full.summary()
    res = generate_table(GridSpec((0.45,), (300.0,), (0.4e6, 0.5e6), dwell=0.3, proof_points=4))
    assert res.proof.safe and not res.proof.screen
    runner = T.StrokeRunner("rk4", 1e-8)                 # one memo for both proofs
    s1 = prove_table(res.table, points_per_cell=4, screen=True, runner=runner)
    hits = runner.hits
    f1 = prove_table(res.table, points_per_cell=4, runner=runner)
    assert s1.safe and "screened" in s1.summary() and f1.safe
    assert runner.hits - hits >= s1.strokes        # every screening stroke answered again from the memo
    again = prove_table(res.table, points_per_cell=4)
    assert again.safe and again.promise() == f1.promise() and "m/s" in again.summary()


def test_the_proofs_deficit_is_each_cells_largest_as_an_independent_search_finds_it():
    """The proof locates the cliff at its failing points only as far as the cell's correction
    needs: the largest deficit of each cell exactly, the others as bounds from above that stay
    below it.  Against a plain bisection of every failing point's own cliff (simulate_strokes
    from rest, arrival without turning back): the cell's largest deficit agrees to the
    resolution."""
    from tools.table import DEFICIT_RESOLUTION
    t = _unsafe_image()
    proof = prove_table(t, points_per_cell=6, seed=3)
    assert len(proof.failures) >= 3 and any(not f["exact"] for f in proof.failures)
    clearance = float(t.metadata["cliff_clearance"])
    tol = DEFICIT_RESOLUTION + 0.5e-6
    own, cell_max = [], {}
    for f in proof.failures:
        p = CylinderParams(L=f["L"], m=f["m"], pm=f["p"], P=t.metadata["params"]["P"])
        e = t.lookup(f["L"], f["m"], f["p"])
        x1, x2 = (e[0], e[1]) if f["direction"] == "extend" else (e[2], e[3])
        near = x1 - clearance if f["direction"] == "extend" else x1 + clearance
        lo, hi = near, x2                # braking there fails; not braking at all arrives
        while abs(hi - lo) > 0.2e-6:
            x = 0.5 * (lo + hi)
            b = simulate_strokes(p, x, x2, f["direction"])
            ok = bool(b.reached[0] and b.rebound[0] < 1e-6)
            lo, hi = (x, hi) if not ok else (lo, x)
        own.append(abs(hi - near))       # how much later it must brake: the deficit
        key = (str(f["cell"]), f["direction"], f["state"])
        cell_max[key] = max(cell_max.get(key, 0.0), own[-1])
    for f, d in zip(proof.failures, own):
        top = cell_max[(str(f["cell"]), f["direction"], f["state"])]
        if f["exact"]:
            assert f["deficit_m"] == pytest.approx(d, abs=tol)
        else:                            # a bound: at least its own deficit, at most its cell's
            assert d - tol <= f["deficit_m"] <= top + tol
    for key, top in cell_max.items():
        got = max(f["deficit_m"] for f in proof.failures if (str(f["cell"]), f["direction"], f["state"]) == key)
        assert got == pytest.approx(top, abs=tol), key


def test_table_verify_simulate_refuses_the_unsafe_image_and_accepts_the_generators(tables, tmp_path, capsys):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(pack(_unsafe_image()))
    assert main(["table", "verify", "--simulate", "--proof-points", "4", "--no-progress", str(bad)]) == 3
    assert "UNSAFE" in capsys.readouterr().out
    good = tmp_path / "good.bin"
    good.write_bytes(pack(tables[0.3][0].table))
    assert main(["table", "verify", "--simulate", "--proof-points", "4", "--no-progress", "--json", str(good)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["safe"] and out["soft"] and 0 < out["promise"]["max_impact_m_s"] <= 0.15
    # safe from the cliff is not enough: a table that never brakes is refused for its impacts
    t = tables[0.3][0].table
    e = t.entries.copy()
    e[..., 0] = e[..., 1]          # extend: braking start = the end
    e[..., 2] = e[..., 3]
    late = tmp_path / "late.bin"
    late.write_bytes(pack(CoordinateTable(t.stroke, t.mass, t.pressure, e, t.control_map, 2, dict(t.metadata))))
    assert main(["table", "verify", "--simulate", "--proof-points", "2", "--no-progress", str(late)]) == 3
    assert "TOO HARD" in capsys.readouterr().out


def test_an_entry_pushed_past_the_cliff_is_found_at_its_node(tables):
    res, _ = tables[0.3]
    t = res.table
    e = t.entries.copy()
    e[0, 0, 0, 0] = res.x_critical[0, 0, 0, 0] - 0.3e-3       # braking 0.3 mm before the cliff
    bad = CoordinateTable(t.stroke, t.mass, t.pressure, e, t.control_map, 2, dict(t.metadata))
    proof = prove_table(bad, points_per_cell=2)
    assert not proof.safe
    assert any(f["L"] == 0.35 and f["m"] == 250.0 and f["direction"] == "extend" for f in proof.failures)


@pytest.mark.parametrize("period", [5e-3, 10e-3])
def test_a_slow_scan_sees_an_arrival_that_bounces_off_within_the_scan(period):
    """At 5-10 ms the piston can touch the cap and leave it again between two scans; the plant
    holds the touch in its end switch, so the controller latches the arrival instead of braking
    again (it then hit at 0.69-0.74 m/s)."""
    r = simulate_stroke(CylinderParams(), 0.371671, 0.39,
                        controller=SampledController(period, position_resolution=1e-5),
                        options=StrokeOptions(hold=0.5), record=False)
    assert r.reached and r.max_impact < 0.2 and r.travel_back < 5e-3


def test_the_plant_holds_a_touch_of_a_cap_in_its_end_switch():
    from plant.node import END_SWITCH_HOLD, PlantModel
    m = PlantModel(CylinderParams())
    m.y[4], m.y[5] = 0.39 - 2e-6, 0.05          # about to touch the extended cap
    m.command(0)
    m.advance(1e-3)
    assert m.impacts >= 1
    m.y[4] = 0.389                              # pushed off it again
    assert m.end_switches() == (False, True)    # the touch is still reported
    m.switches_reported()
    m.advance(END_SWITCH_HOLD)
    m.y[4] = 0.389
    m.switches_reported()
    assert m.end_switches() == (False, False)


def test_forged_impact_reports_cannot_hide_a_hard_arrival(bus_cfg):
    """PlantStatus carries no counter of its own: the report cross-checks every impact with the
    speed the position frames show on the way to the cap."""
    import can
    import dbc
    from tools.bench import analyse
    res = run_bench(Scenario(bus=bus_cfg, cycles=1, timeout=60.0, extend=(0.355, 0.385), retract=(0.045, 0.015)))
    assert res.report["outcome"] == "impact limit exceeded"
    forged = []
    for f in res.frames:
        try:
            name, v = dbc.decode_message(f)
        except dbc.DecodeError:
            forged.append(f)
            continue
        if name == "PlantStatus":
            v = dict(v, ImpactVelocity=0.01)
            f = can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id, is_extended_id=False,
                            data=dbc.encode("PlantStatus", v))
        forged.append(f)
    rep = analyse(forged, res.scenario)
    ext = rep["strokes"][0]
    assert ext["max_impact_m_s"] > 0.5 and not ext["ok"]


def test_the_image_written_is_the_table_the_proof_passed():
    """The braking starts are on the image's micrometre grid before the proof, each rounded
    towards its end: the image read back is the same table, and its own proof passes.
    (At 250 kg the retract entry sits on the clearance; the image rounded it to the nearest
    micrometre after the proof, 0.4 um towards the cliff, and verify refused it.)"""
    from firmware_sim.table import unpack
    res = generate_table(GridSpec((0.4,), (250.0,), (0.6e6,), proof_points=1), sequence=1)
    back = unpack(pack(res.table))
    starts = [0, 2]                                   # the braking ends are the stroke's ends
    assert np.array_equal(back.entries[..., starts], res.table.entries[..., starts])
    np.testing.assert_allclose(back.entries, res.table.entries, rtol=0, atol=1e-12)
    q = res.table.entries[..., starts] * 1e6
    assert np.all(np.abs(q - np.round(q)) < 1e-6)
    proof = prove_table(back, points_per_cell=1)
    assert proof.safe, proof.summary()
    assert proof.worst_clearance >= 0.05e-3 - 1e-12
