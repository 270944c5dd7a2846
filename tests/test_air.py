"""The air optimiser (tools.air, pneumohil optimize --objective air, compare --valves): it finds
the least air where the constraints allow one, says what binds where they do not, and refuses
bad input by name before any work."""
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from dbc.errors import ParameterError
from plant import CylinderParams
from plant.program import template
from tools.air import AirSpec, evaluate, optimize_air, run_drive
from tools.compare import air_optimal, compare

#: the module's fixtures run the optimiser (a minute each): all its tests on one worker, each fixture once
pytestmark = pytest.mark.xdist_group("air")

PAPER = CylinderParams()


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "tools", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def relaxed():
    """Constraints loose enough that the cutoff's own limit binds: the earliest cutoff whose
    strokes still arrive, at every lateness, from rest and in the cycle."""
    spec = AirSpec(cycles=1, max_impact=2.0, hold_margin=0.0, held_travel=0.05, max_cycle_time=600.0, t_max=3.0,
                   grid=5, keep=3, max_turn_back=1.0)
    comp = compare(PAPER, cycles=1, dwell=spec.dwell, scan_period=spec.scan_period, latency=spec.latency)
    air_optimal(comp, ["2/2"], spec, templates=["expand"], holds=["SE"])      # compare --valves 2/2
    return spec, comp.results["2/2"], comp


def test_the_optimiser_finds_the_least_air_the_constraints_allow(relaxed):
    spec, r, _ = relaxed
    assert r.best is not None and r.figures["all_arrived"]
    f = r.figures
    # under the sampled controller (as a bench runs it) every constraint holds
    assert f["largest_impact_m_s"] <= spec.max_impact
    assert f["cycle_time_s"] <= r.max_cycle_time
    # it takes less air than the cushioned drive and the 4/2 braking on the same cylinder
    assert f["air_supply_kg_per_cycle"] < r.baseline["cushioned"]["air_supply_kg_per_cycle"]
    assert f["air_supply_kg_per_cycle"] < r.baseline["4/2"]["air_supply_kg_per_cycle"]
    assert r.air_saved == pytest.approx(1 - f["air_supply_kg_per_cycle"]
                                        / r.baseline["cushioned"]["air_supply_kg_per_cycle"])
    # least air: no drive with an earlier cutoff (in the order of travel), on a 1-mm lattice over
    # 40 mm, one direction at a time, meets the constraints with less air
    pe, pr = r.best.extend[0], r.best.retract[0]
    ce, cr = np.asarray(r.best.extend[1], float), np.asarray(r.best.retract[1], float)
    off = np.arange(1, 41) * 1e-3
    E = np.concatenate([np.clip(ce[0] - off, PAPER.x_start, PAPER.x_end)[:, None], np.tile(ce, (40, 1))])
    R = np.concatenate([np.tile(cr, (40, 1)), np.clip(cr[0] + off, PAPER.x_start, PAPER.x_end)[:, None]])
    for cand in evaluate(r.best.params, pe, E, pr, R, spec, r.max_cycle_time):
        assert not cand.feasible or cand.air_kg >= r.robust.air_kg - 1e-9, cand
    # ... and a later cutoff takes more air
    later = evaluate(r.best.params, pe, (ce + 20e-3)[None, :], pr, (cr - 20e-3)[None, :], spec, r.max_cycle_time)[0]
    assert later.air_kg > r.robust.air_kg
    # the trade-off is a staircase: more time allowed, never more air
    t = [a for _, a in r.front]
    assert t == sorted(t, reverse=True)


def test_a_search_held_tighter_than_its_answer_refuses_it(relaxed):
    """search_impact: the search holds its strokes to it at every switching error, not to
    max_impact: held just under the relaxed answer's impact (the least its retract reaches) it
    finds none and says so with the bound it held; the result carries the bound."""
    spec, r, _ = relaxed
    tight = 0.999 * r.robust.max_impact
    t = optimize_air(PAPER, replace(spec, search_impact=tight), templates=["expand"], holds=["SE"])
    assert t.best is None and t.search_impact == tight
    why = t.templates["expand (hold SE / ES)"]["none"]
    assert f"at or below {tight:g} m/s" in why, why
    assert t.as_dict()["search_impact_m_s"] == pytest.approx(tight, abs=1e-6)
    assert r.as_dict()["search_impact_m_s"] == spec.max_impact


def test_the_reported_figures_are_the_sampled_run(relaxed):
    spec, r, _ = relaxed
    c, f = run_drive(r.best, spec)
    assert f == r.figures
    assert len(c.strokes) == 2 * spec.cycles


def test_infeasible_says_what_binds():
    """At the default 0.05 m/s the expand program on a cylinder without cushions cannot arrive
    softly (nothing brakes it): no drive, and the reason per variant."""
    r = optimize_air(PAPER, AirSpec(cycles=1), templates=["expand"], holds=["CE"])
    assert r.best is None and r.figures is None and r.air_saved is None
    (why,) = r.templates.values()
    assert "none" in why and ("at or below 0.05 m/s" in why["none"] or "impact" in why["none"]), why
    d = r.as_dict()
    assert d["best"] is None and d["air_saved_percent"] is None
    json.dumps(d)


def test_spec_refused_by_name():
    for kw, name in ((dict(cycles=0), "cycles"), (dict(max_impact=0.0), "max_impact"),
                     (dict(dwell=-1.0), "dwell"), (dict(max_cycle_time=-1.0), "max_cycle_time"),
                     (dict(hold_margin=float("nan")), "hold_margin"), (dict(cycles=1.5), "cycles"),
                     (dict(grid=True), "grid"), (dict(held_travel=1.0), "held_travel"),
                     (dict(compensate=1), "compensate"), (dict(residual=-1e-6), "residual")):
        with pytest.raises(ParameterError, match=name):
            AirSpec(**kw).validate()
    with pytest.raises(ParameterError, match="cross-over"):
        optimize_air(PAPER, AirSpec(cycles=1), templates=["crossover"])
    with pytest.raises(ParameterError, match="unknown program template"):
        optimize_air(PAPER, AirSpec(cycles=1), templates=["nope"])
    assert template("cutoff", "extend", "SE").name == "cutoff/hold SE"


def test_the_compensating_spec_holds_strokes_to_the_residual_either_way():
    """Open loop: late by fractions of one scan plus the latency at each stroke's top speed;
    compensating: the residual early and late, whatever the speed; and its controller compensates."""
    vmax = np.array([0.5, 1.0])
    open_ = AirSpec(scan_period=1e-3, latency=0.2e-3)
    np.testing.assert_allclose(open_.shifts(vmax), [[0.5 * 1.2e-3 * f, 1.2e-3 * f] for f in (1 / 3, 2 / 3, 1)])
    comp = AirSpec(compensate=True, residual=30e-6)
    np.testing.assert_allclose(comp.shifts(vmax), [[v, v] for v in (-30e-6, -10e-6, 10e-6, 30e-6)])
    assert comp.controller().compensate and not open_.controller().compensate


@pytest.mark.parametrize("args,message", [
    (["optimize", "--objective", "air", "--method", "grid"], "--method is an option of --objective coordinates"),
    (["optimize", "--max-impact", "0.1"], "--max-impact is an option of --objective air"),
    (["optimize", "--compensate"], "--compensate is an option of --objective air"),
    (["optimize", "--objective", "air", "--templates", "cutoff,nope"], "unknown template(s) nope"),
    (["optimize", "--objective", "air", "--templates", "crossover"], "cross-over"),
    (["optimize", "--objective", "air", "--holds", "XX"], "--holds"),
    (["optimize", "--objective", "air", "--direction", "retract"], "whole cycle"),
    (["optimize", "--objective", "air", "--max-impact", "0"], "--max-impact"),
    (["optimize", "--objective", "air", "--search-impact", "0.06"], "--search-impact must be at most --max-impact"),
    (["optimize", "--objective", "air", "--max-impact", "0.1", "--search-impact", "0.2"], "(0.1 m/s)"),
    (["optimize", "--objective", "air", "--search-impact", "0"], "--search-impact"),
    (["optimize", "--search-impact", "0.01"], "--search-impact is an option of --objective air"),
    (["optimize", "--objective", "air", "--turn-back-margin", "0.4"], "--turn-back-margin"),
    (["optimize", "--objective", "air", "--impact-margin", "1.5"], "--impact-margin"),
    (["optimize", "--turn-back-margin", "0.9"], "--turn-back-margin is an option of --objective air"),
    (["optimize", "--impact-margin", "0.9"], "--impact-margin is an option of --objective air"),
    (["optimize", "--objective", "air", "--plot", "/nonexistent/dir/a.png"], "--plot"),
    (["compare", "--valves", "2/2,4/3"], "--valves must be a comma list"),
    (["compare", "--max-impact", "0.1"], "--max-impact is an option of --valves"),
])
def test_cli_refuses_before_any_work(args, message):
    p = _cli(*args, timeout=120)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert message in p.stderr, p.stderr
    assert p.stdout == ""


def test_the_json_document_follows_the_schema(relaxed, capsys):
    from test_json_schema import check_document
    from tools.commands.common import print_json
    _, r, _ = relaxed
    print_json(r.as_dict(), "optimize-air")
    doc = json.loads(capsys.readouterr().out)
    check_document(doc, "optimize-air")
    assert doc["best"]["figures"]["air_supply_nl_per_cycle"] == r.figures["air_supply_nl_per_cycle"]
    assert doc["baseline"]["cushioned"]["air_saved_percent"] == 0.0


def test_compare_puts_the_program_beside_both_drives(relaxed):
    """compare --valves 2/2: the program's figures beside the cushioned drive and the 4/2
    braking, each with its own saving against the cushioned drive measured in the same run."""
    _, r, comp = relaxed
    d = comp.as_dict()
    f = d["programs"]["2/2"]
    assert f["feasible"] and f["program"]["name"] == r.best.name
    assert f["air_supply_nl_per_cycle"] == r.figures["air_supply_nl_per_cycle"]
    assert f["air_saved_percent"] == pytest.approx(100 * r.air_saved, abs=0.01)
    assert d["cushioned"]["air_saved_percent"] == 0.0
    assert d["braking"]["air_saved_percent"] == d["air_saved_percent"]
    assert r.baseline["cushioned"]["air_supply_kg_per_cycle"] == pytest.approx(comp.cushioned["air_supply_kg_per_cycle"])


def test_optimiser_inputs_refused_before_the_search():
    with pytest.raises(ParameterError, match="own cross-over"):
        optimize_air(CylinderParams(valve=4, Cx=1e-8), AirSpec(cycles=1), templates=["expand"], crossover=5e-6)
    with pytest.raises(ParameterError, match="cross-over"):
        optimize_air(PAPER, AirSpec(cycles=1), templates=["expand"], holds=["CE", "CCX"])
    for args, message in ((["compare", "--valves", "2/2, 2/2"], "twice"),
                          (["optimize", "--objective", "air", "--templates", "cutoff,CUTOFF"], "twice")):
        p = _cli(*args, timeout=120)
        assert p.returncode == 2 and message in p.stderr, p.stderr


def test_the_trade_off_plot(relaxed, tmp_path):
    """--plot: the trade-off with both baselines and the chosen drive drawn (a file matplotlib wrote)."""
    from tools.plotting import plot_air_front
    _, r, _ = relaxed
    out = tmp_path / "front.png"
    plot_air_front(r, str(out))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


# -- the first stroke from rest, with coordinates of its own -------------------------------------------
def test_evaluate_with_first_stroke_coordinates_equal_to_the_cycles_gives_the_same_figures():
    from plant.program import template
    spec = AirSpec(cycles=2, max_impact=2.0, hold_margin=0.0, held_travel=0.05, max_cycle_time=600.0, t_max=3.0)
    pp = CylinderParams(valve=4)
    pe, pr = template("cutoff", "extend"), template("cutoff", "retract")
    E = np.array([[0.25, 0.3644], [0.24, 0.3650], [0.26, 0.3634]])
    R = np.array([[0.08, 0.03], [0.09, 0.03], [0.08, 0.031]])
    a = evaluate(pp, pe, E, pr, R, spec, 600.0)
    b = evaluate(pp, pe, E, pr, R, spec, 600.0, first=E.copy())
    for x, y in zip(a, b):
        assert (x.air_kg, x.cycle_time, x.max_impact, x.hold_margin, x.off_stop, x.binds) == \
            (y.air_kg, y.cycle_time, y.max_impact, y.hold_margin, y.off_stop, y.binds)
    c = evaluate(pp, pe, E, pr, R, spec, 600.0, first=np.array([[0.20, 0.3644]] * 3))
    assert all(u.air_kg < x.air_kg for u, x in zip(c, a))          # an earlier cutoff from rest: less air
    with pytest.raises(ParameterError, match="first must be one row"):
        evaluate(pp, pe, E, pr, R, spec, 600.0, first=E[:2])


@pytest.fixture(scope="module")
def cycled():
    """Two cycles of the expand program (hold SE), constraints loose enough that the earliest
    cutoff whose strokes arrive binds: from rest that is another cutoff than in the cycle.  RK4 at
    0.4 ms (error ~1e-6 m/s near the cliff, docs/performance.md): what is checked here, which set
    each stroke runs and from which state, does not hang on the step; at the default 0.1 ms the
    fixture took 230 s, at 0.4 ms 46 s.  Two cycles are no periodic state (the second begins
    where the first from rest left it): the drift is not bound here (max_drift) nor run on
    (max_cycles), the first stroke's own coordinates are what this checks."""
    spec = AirSpec(cycles=2, max_impact=2.0, hold_margin=0.0, held_travel=0.05, max_cycle_time=600.0, t_max=3.0,
                   grid=3, keep=2, step=4e-4, max_turn_back=1.0, max_drift=1e6, max_cycles=2)
    return spec, optimize_air(PAPER, spec, templates=["expand"], holds=["SE"])


def test_the_first_stroke_is_solved_from_rest_and_the_cycles_from_the_states_the_cycle_leaves(cycled):
    from plant import initial_state
    from tools.air import _cycle_states, _robust
    spec, r = cycled
    d = r.best
    assert d is not None and d.first is not None
    pe, pr, pp = d.extend[0], d.retract[0], d.params
    f, e, rr = (np.asarray(c, float) for c in (d.first, d.extend[1], d.retract[1]))
    se, sr = _cycle_states(pp, pe, f, e, pr, rr, spec)
    assert len(se) == spec.cycles - 1 and len(sr) == spec.cycles
    assert _robust(pp, pe, f[None, :], [initial_state(pp, "extend")], spec)[0].all()   # from rest
    assert _robust(pp, pe, e[None, :], se, spec)[0].all()                              # after a dwell
    assert _robust(pp, pr, rr[None, :], sr, spec)[0].all()
    # from rest the supply is cut off earlier than the cycle allows: one set could not do both
    assert pe.dsign * (e[0] - f[0]) > 1e-3
    assert not _robust(pp, pe, f[None, :], se, spec)[0].all()
    (why,) = r.templates.values()
    assert why["fixed_point"] and 2 <= why["state_rounds"]
    # the figures reported are the sampled cycle with both sets of coordinates
    c, fig = run_drive(d, spec)
    assert fig == r.figures
    assert c.strokes[0].x1 == pytest.approx(f[0])
    from plant.program import simulate_program_cycle
    ev = simulate_program_cycle(pp, (pe, e), (pr, rr), cycles=2, dwell=spec.dwell, solver=spec.solver, first=f)
    assert [s.x1 for s in ev.strokes[::2]] == [pytest.approx(f[0]), pytest.approx(e[0])]
    desc = d.describe()
    assert desc["extend"]["first_stroke_coordinates_mm"] == [round(f[0] * 1e3, 3)]
    assert desc["extend"]["coordinates_mm"] == [round(e[0] * 1e3, 3)]


def test_a_drive_the_search_passes_but_the_sampled_controller_fails_is_not_the_answer(monkeypatch):
    """The search's strokes are the event mode's at sampled lateness; the answer is the drive of
    least air whose run under the sampled controller meets the constraints too (a drive of less
    air whose sampled run does not is passed over), and with none, none (what failed named)."""
    import tools.air as A
    from tools.air import Candidate, sampled_binds
    spec = AirSpec(cycles=1, max_impact=2.0, hold_margin=0.0, held_travel=0.05, max_cycle_time=600.0, t_max=3.0)
    pe, pr = template("cutoff", "extend"), template("cutoff", "retract")
    stalls = Candidate(np.array([0.02, 0.03]), np.array([0.08, 0.03]), 1e-4, 2.0, 0.1, 1e3, 0.0, True, [])
    good = Candidate(np.array([0.25, 0.3644]), np.array([0.08, 0.03]), 2e-4, 2.0, 0.1, 1e3, 0.0, True, [])
    offered = [[((pe, pr), stalls), ((pe, pr), good)]]
    monkeypatch.setattr(A, "_template_drives", lambda pp, variant, sp, bound: (offered[0], None, None))
    r = optimize_air(PAPER, spec, templates=["cutoff"], holds=["SE"])
    assert r.best is not None and list(r.best.extend[1]) == [0.25, 0.3644]
    assert sampled_binds(r.figures, r.spec, r.max_cycle_time) == [] and r.figures["all_arrived"]
    assert "sampled run" not in r.templates
    offered[0] = [((pe, pr), stalls)]
    r = optimize_air(PAPER, spec, templates=["cutoff"], holds=["SE"])
    assert r.best is None and r.figures is None
    assert "arrival" in r.templates["sampled run"]["none"] and "[20.0, 30.0]" in r.templates["sampled run"]["none"]


def test_sampled_binds_names_each_constraint():
    from tools.air import sampled_binds
    spec = AirSpec(max_impact=0.05)
    ok = {"all_arrived": True, "largest_impact_m_s": 0.04, "hold_margin_n": 10.0, "cycle_time_s": 3.0,
          "turn_back_mm": 0.5, "cycle_drift_bar": 0.005, "drift_to_periodic_bar": 0.008}
    assert sampled_binds(ok, spec, 3.5) == []
    assert sampled_binds(ok | {"drift_to_periodic_bar": 0.012}, spec, 3.5) == ["periodic"]     # over 0.01 bar
    assert sampled_binds(ok | {"drift_to_periodic_bar": None}, spec, 3.5) == []     # one cycle: nothing to compare
    assert sampled_binds(ok | {"drift_to_periodic_bar": 0.06}, AirSpec(max_drift=7e3), 3.5) == []
    assert sampled_binds(ok | {"all_arrived": False}, spec, 3.5) == ["arrival"]
    assert sampled_binds(ok | {"turn_back_mm": 1.01}, spec, 3.5) == ["turn-back"]
    assert sampled_binds(ok | {"turn_back_mm": 20.0}, AirSpec(max_impact=0.05, max_turn_back=0.05), 3.5) == []
    assert sampled_binds(ok | {"largest_impact_m_s": 0.06}, spec, 3.5) == ["impact"]
    assert sampled_binds(ok | {"hold_margin_n": -1.0}, spec, 3.5) == ["hold"]
    assert sampled_binds(ok | {"hold_margin_n": None}, spec, 3.5) == ["hold"]
    assert sampled_binds(ok, spec, 2.9) == ["cycle time"]
