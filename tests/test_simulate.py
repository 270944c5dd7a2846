"""The simulator: convergence, agreement with an adaptive reference, batching, modes."""
import os

import numpy as np
import pytest
from numpy.testing import assert_allclose

from plant import (ParameterError, SampledController, Solver, StrokeOptions, simulate_cycle, simulate_stroke,
                   simulate_strokes)
from plant.reference import reference_stroke

# cases away from the cliff of docs/model.md
CASES = [(0.355, 0.385, "extend"), (0.33, 0.37, "extend"), (0.30, 0.35, "extend"),
         (0.045, 0.015, "retract")]


def test_baseline_final_velocity_converges_as_the_step_shrinks(paper):
    a = simulate_stroke(paper, 0.355, 0.385, solver=Solver(h=1e-4), record=False)
    b = simulate_stroke(paper, 0.355, 0.385, solver=Solver(h=2.5e-5), record=False)
    assert abs(a.final_velocity - b.final_velocity) / b.final_velocity < 0.005
    # and it converges at the rate of a 4th-order method with located switching, not 1st
    c = simulate_stroke(paper, 0.355, 0.385, solver=Solver(h=1e-3), record=False)
    assert abs(c.final_velocity - b.final_velocity) / b.final_velocity < 1e-3


@pytest.mark.parametrize("x1,x2,direction", CASES)
def test_the_papers_1_ms_step_is_accurate_to_1e_5_with_located_switching_and_graded_reversals(
        paper, x1, x2, direction):
    """Switching located in the step, a step ending on each flow reversal and graded steps
    around it keep RK4 at its order; with a fixed step across the sqrt(1 - sigma) of a reversing
    port the 1 ms error was ~1e-4, and ~1e-3 with switching quantised to the step."""
    ref = reference_stroke(paper, x1, x2, direction, rtol=1e-11)
    r = simulate_stroke(paper, x1, x2, direction, solver=Solver(h=1e-3), record=False)
    assert abs(r.final_velocity / ref["final_velocity"] - 1) < 2e-5


def test_switching_is_located_inside_the_step_not_quantised_to_it(paper):
    # with the paper's 1 ms step a quantised switch would land up to 0.38 mm late
    r = simulate_stroke(paper, 0.35512, 0.385, solver=Solver(h=1e-3), record=False)
    assert_allclose(r.braking_start_position, 0.35512, atol=1e-9)


@pytest.mark.parametrize("x1,x2,direction", CASES)
def test_rk4_agrees_with_solve_ivp_reference(paper, x1, x2, direction):
    ref = reference_stroke(paper, x1, x2, direction, rtol=1e-9)
    r = simulate_stroke(paper, x1, x2, direction, record=False)
    assert ref["reached"] and r.reached
    assert_allclose(r.final_velocity, ref["final_velocity"], rtol=0.01)
    assert abs(r.rebound - ref["rebound"]) < 0.5e-3
    assert_allclose(r.stroke_time, ref["stroke_time"], rtol=1e-3)


def test_batched_path_gives_the_numbers_of_the_single_one(paper):
    x1 = np.array([0.30, 0.33, 0.355, 0.36, 0.371, 0.372] * 3)
    x2 = np.array([0.35, 0.37, 0.385, 0.39, 0.39, 0.39] * 3)
    b = simulate_strokes(paper, x1, x2)
    for i in range(6):
        s = simulate_stroke(paper, x1[i], x2[i], record=False)
        assert_allclose([b.final_velocity[i], b.rebound[i], b.stroke_time[i], b.braking_start_time[i]],
                        [s.final_velocity, s.rebound, s.stroke_time, s.braking_start_time], rtol=1e-12)


def _grid(lo, hi, n, direction):
    xs = np.linspace(lo, hi, n)
    X1, X2 = np.meshgrid(xs, xs, indexing="ij")
    keep = X1 <= X2 if direction == "extend" else X1 >= X2
    return X1[keep], X2[keep]


REAL = dict(C1=2.8e-8, C2=2.6e-8, b1=0.3, b2=0.3, F0=150.0, fc=200e-6, Fs_ratio=1.4, cv=300.0, alpha=30.0)


@pytest.mark.parametrize("plant,hold,start", [("paper", 0.0, "rest"), ("paper", 0.3, "cycle"),
                                              ("real", 0.3, "rest"), ("real", 0.0, "cycle")])
@pytest.mark.parametrize("direction", ["extend", "retract"])
def test_shared_prefixes_and_branches_change_no_number(paper, direction, plant, hold, start):
    """A grid shares the acceleration phase per cylinder and, per braking start, the braking
    until each braking end (and the whole run where the piston never gets there).  Every
    metric, step and event counts included, must equal that of strokes run one by one: for
    the paper's plant and one with every real-hardware effect, with a hold after the arrival,
    from rest and from a state a cycle leaves."""
    if plant == "real":
        paper = paper.replace(**REAL)
    y0 = None
    if start == "cycle":   # the state an earlier stroke and a dwell leave
        prev = "retract" if direction == "extend" else "extend"
        far = (0.028, 0.01) if prev == "retract" else (0.3717, 0.39)
        y0 = simulate_stroke(paper, *far, prev, options=StrokeOptions(hold=0.2), record=False).final_state
    if direction == "extend":
        x1, x2 = _grid(0.25, 0.39, 12, direction)
        x2 = np.concatenate([x2, [paper.x_end] * 3])        # braking to the end: the parent itself
        x1 = np.concatenate([x1, [0.30, 0.36, 0.372]])
    else:
        x1, x2 = _grid(0.012, 0.15, 12, direction)
        x2 = np.concatenate([x2, [paper.x_start] * 2])
        x1 = np.concatenate([x1, [0.05, 0.03]])
    kw = dict(solver=Solver(t_max=2.5), options=StrokeOptions(hold=hold, latch=1.2e-3), y0=y0)
    shared = simulate_strokes(paper, x1, x2, direction, **kw)
    alone = simulate_strokes([paper.replace() for _ in x1], x1, x2, direction, **kw)
    assert shared.reached.any() and (~shared.reached).any()    # both kinds are in the grid
    np.testing.assert_array_equal(shared.metrics, alone.metrics)
    np.testing.assert_array_equal(shared.y_end, alone.y_end)


def test_batch_over_parameters(paper):
    ps = [paper, paper.replace(m=150.0), paper.replace(pm=0.5e6)]
    b = simulate_strokes(ps, 0.355, 0.385)
    for i, p in enumerate(ps):
        s = simulate_stroke(p, 0.355, 0.385, record=False)
        assert_allclose(b.final_velocity[i], s.final_velocity, rtol=1e-12)
    assert len(set(np.round(b.final_velocity, 6))) == 3


def test_stroke_reports_every_metric(paper):
    r = simulate_stroke(paper, 0.355, 0.385)
    assert r.reached
    assert 0 < r.braking_start_time < r.stroke_time
    assert_allclose(r.braking_start_position, 0.355)
    assert r.max_speed >= r.final_velocity
    assert r.air_supply_nl > 0 and r.air_vented_nl > 0
    d = r.to_dict("user")
    assert d["x1_mm"] == pytest.approx(355.0) and d["reached"] is True


def test_too_early_braking_never_arrives_and_says_so(paper):
    r = simulate_stroke(paper, 0.2, 0.28, record=False, solver=Solver(t_max=3.0))
    assert not r.reached
    assert np.isnan(r.final_velocity)
    assert r.stroke_time == pytest.approx(3.0, abs=1e-3)


def test_retract_stroke_mirrors_the_control_map(paper):
    r = simulate_stroke(paper, 0.045, 0.015, "retract")
    assert r.reached
    tr = r.trajectory
    # acceleration Y=1 above x1, braking Y=0 between, positioning Y=1 below x2
    assert np.all(tr.Y[tr.x > 0.0451] == 1.0)
    mid = (tr.x < 0.0449) & (tr.x > 0.0151) & (tr.t < r.braking_start_time + 0.05)
    assert np.any(mid) and np.all(tr.Y[mid] == 0.0)
    with pytest.raises(ParameterError, match="below braking end"):
        simulate_stroke(paper, 0.015, 0.045, "retract")


def test_cycle_strokes_start_where_the_previous_ended(paper):
    c = simulate_cycle(paper, (0.355, 0.385), (0.045, 0.015), cycles=2, dwell=0.3)
    assert len(c.strokes) == 4 and all(s.reached for s in c.strokes)
    tr = c.trajectory
    assert np.all(np.diff(tr.t) >= -1e-12)
    # the retract stroke begins with the extend stroke's final pressures, not the textbook ones
    ret = c.strokes[1]
    y_ret0 = ret.trajectory.y[:, 0]
    assert abs(y_ret0[0] - paper.pm) > 1.0 or abs(y_ret0[2] - paper.pa) > 1.0
    assert_allclose(y_ret0[4], paper.x_end)
    # and it is exactly the state the dwell after the extend stroke ended in: the extend
    # stroke's window runs from its start through the dwell that follows its arrival
    ext = c.strokes[0]
    assert ext.window == pytest.approx(ext.stroke_time + 0.3, abs=1e-12)
    assert ext.trajectory.t[-1] == pytest.approx(ext.window, abs=1e-12)
    assert_allclose(y_ret0[:6], ext.trajectory.y[:6, -1], rtol=1e-12)
    assert c.stroke_offsets[1] == pytest.approx(ext.window, abs=1e-12)


def test_sampled_controller_switches_late_by_at_most_one_scan(paper):
    T = 1e-3
    r = simulate_stroke(paper, 0.355, 0.385, controller=SampledController(T), record=False)
    vmax = 0.45
    assert 0.355 <= r.braking_start_position <= 0.355 + vmax * T
    ev = simulate_stroke(paper, 0.355, 0.385, record=False)
    assert abs(r.final_velocity - ev.final_velocity) < 0.05


def test_sampled_controller_converges_to_the_event_mode(paper):
    ev = simulate_stroke(paper, 0.355, 0.385, record=False)
    r = simulate_stroke(paper, 0.355, 0.385, controller=SampledController(1e-5), solver=Solver(h=1e-5),
                        record=False)
    assert_allclose(r.final_velocity, ev.final_velocity, rtol=2e-3)


def test_sampled_controller_delay_moves_the_switch_later(paper):
    a = simulate_stroke(paper, 0.355, 0.385, controller=SampledController(1e-3), record=False)
    b = simulate_stroke(paper, 0.355, 0.385, controller=SampledController(1e-3, delay=2.5e-3), record=False)
    # decisions happen on the scan grid and reach the valve 2.5 ms later (the start command too)
    k = (b.braking_start_time - 2.5e-3) / 1e-3
    assert k == pytest.approx(round(k), abs=1e-9)
    assert a.braking_start_time / 1e-3 == pytest.approx(round(a.braking_start_time / 1e-3), abs=1e-9)
    assert b.braking_start_position - 0.355 > 0.3 * 2.5e-3
    assert b.braking_start_position - 0.355 < 0.45 * 3.5e-3


def test_sampled_controller_sees_only_the_quantised_position(paper):
    """Coordinates that differ by less than the resolution and do not straddle one of its steps
    are the same coordinates to a controller that sees x rounded: identical strokes; exact
    position, they differ; a coarse resolution moves the braking start by up to half a step."""
    q = 1e-5
    ctrl = SampledController(1e-3, position_resolution=q)
    a = simulate_stroke(paper, 0.3550012, 0.385, controller=ctrl, record=False)
    b = simulate_stroke(paper, 0.3550038, 0.385, controller=ctrl, record=False)
    assert a.reached and a.final_velocity == b.final_velocity and a.braking_start_time == b.braking_start_time
    # 2 mm steps: 354.1 and 355.9 mm lie in one step (both brake when x reads 356 mm), while a
    # controller that sees x exactly brakes some scans apart for them
    coarse = SampledController(1e-3, position_resolution=2e-3)
    exact = SampledController(1e-3)
    c1 = simulate_stroke(paper, 0.3541, 0.385, controller=coarse, record=False)
    c2 = simulate_stroke(paper, 0.3559, 0.385, controller=coarse, record=False)
    assert c1.braking_start_time == c2.braking_start_time and c1.final_velocity == c2.final_velocity
    e1 = simulate_stroke(paper, 0.3541, 0.385, controller=exact, record=False)
    e2 = simulate_stroke(paper, 0.3559, 0.385, controller=exact, record=False)
    assert e2.braking_start_time - e1.braking_start_time >= 3e-3       # 1.8 mm at ~0.4 m/s: 4 scans
    with pytest.raises(ParameterError, match="scan period"):
        simulate_stroke(paper, controller=SampledController(0.0))


def test_batched_sampled_mode_matches_single(paper):
    ctrl = SampledController(2e-3, 0.3e-3, 1e-5)
    x1 = np.linspace(0.34, 0.37, 4)
    b = simulate_strokes(paper, x1, 0.385, controller=ctrl)
    for i in range(4):
        s = simulate_stroke(paper, x1[i], 0.385, controller=ctrl, record=False)
        assert_allclose(b.final_velocity[i], s.final_velocity, rtol=1e-12)


@pytest.mark.parametrize("method,rtol", [("rk38", 1e-6), ("heun", 1e-4)])
def test_other_tableaus_agree_with_rk4(paper, method, rtol):
    """The stage loop runs any Butcher tableau: the 3/8 rule (a full A) and Heun's method
    (two stages) land where RK4 does."""
    ref = simulate_stroke(paper, 0.355, 0.385, record=False)
    r = simulate_stroke(paper, 0.355, 0.385, solver=Solver(method), record=False)
    assert r.reached and abs(r.final_velocity / ref.final_velocity - 1) < rtol


def test_work_is_shared_by_parameter_value_not_by_object():
    """Strokes of equal parameter sets held by distinct objects are strokes of one cylinder: the
    same shared phases, the same results as one object's."""
    from plant.params import CylinderParams
    x1 = np.linspace(0.36, 0.38, 64)
    same = [CylinderParams() for _ in range(64)]
    a = simulate_strokes(same, x1, 0.39, "extend")
    b = simulate_strokes(CylinderParams(), x1, 0.39, "extend")
    assert np.array_equal(a.final_velocity, b.final_velocity) and np.array_equal(a.stroke_time, b.stroke_time)


def test_warm_runs_the_named_parts_and_refuses_an_unknown_one(capsys):
    from plant.warm import PARTS, main, warm
    took = warm(["node"])
    assert list(took) == ["node"] and took["node"] >= 0.0
    with pytest.raises(ParameterError, match="unknown part.*'nope'.*known: event"):
        warm(["node", "nope"])
    assert main(["nope"]) == 2 and "error: unknown part" in capsys.readouterr().err
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(f"``{p}``" in out for p in PARTS)


def test_the_parallel_kernels_give_the_same_bits_on_two_threads():
    """The tests run numba on one thread (conftest); in a process of its own a batch on two
    threads gives the same bits as on one, for the fixed-step and the adaptive kernel (a race
    between the strokes of a batch would show here)."""
    import subprocess
    import sys
    import textwrap
    code = textwrap.dedent("""
        import hashlib
        import numba
        import numpy as np
        from plant import CylinderParams, Solver, simulate_strokes
        p = [CylinderParams(m=float(m)) for m in np.linspace(200.0, 300.0, 12)]
        h = hashlib.sha256()
        for method in ("rk4", "dopri5"):
            b = simulate_strokes(p + p[:1], np.full(13, 0.37), np.full(13, 0.39), "extend", solver=Solver(method))
            h.update(np.ascontiguousarray(b.metrics).tobytes())
            h.update(np.ascontiguousarray(b.y_end).tobytes())
        print(numba.get_num_threads(), h.hexdigest())
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = {}
    for n in ("1", "2"):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=root,
                           env=dict(os.environ, NUMBA_NUM_THREADS=n))
        assert r.returncode == 0, r.stderr[-2000:]
        threads, digest = r.stdout.split()
        assert threads == n
        out[n] = digest
    assert out["1"] == out["2"]


@pytest.mark.parametrize("program", [False, True], ids=["4/2", "cutoff program"])
def test_t_max_bounds_a_sampled_stroke_up_to_its_arrival_not_its_dwell(program):
    """A stroke that arrives within t_max whose dwell runs past it goes on to the next stroke
    (51495f0: the dwell's end once ended the sampled cycle there, while the event mode went on):
    with t_max a little above the longest stroke and under the stroke plus its dwell, the cycle
    is the one a generous t_max gives, bit for bit; with t_max under a stroke that stroke does
    not arrive and the cycle ends there."""
    from plant import CylinderParams
    from plant.program import simulate_program_cycle, template
    ctl = SampledController(1e-3, 0.2e-3)

    def cycle(t_max):
        sv = Solver(t_max=t_max)
        if program:
            return simulate_program_cycle(CylinderParams(valve=4), (template("cutoff", "extend"), [0.25, 0.3644]),
                                          (template("cutoff", "retract"), [0.08, 0.03]), cycles=2, dwell=0.3,
                                          settle=0.5, solver=sv, controller=ctl)
        return simulate_cycle(CylinderParams(), (0.37173, 0.39), (0.0272, 0.01), cycles=2, dwell=0.3, settle=0.5,
                              solver=sv, controller=ctl, record=False)

    free = cycle(10.0)
    assert len(free.strokes) == 4 and all(s.reached for s in free.strokes)
    longest = max(s.stroke_time for s in free.strokes)
    tight = cycle(longest + 0.05)                 # under the stroke plus its 0.3 s dwell
    assert longest + 0.05 < longest + 0.3
    assert len(tight.strokes) == 4
    for a, b in zip(tight.strokes, free.strokes):
        assert a.reached and a.final_velocity == b.final_velocity and a.max_impact == b.max_impact
        assert a.air_supply == b.air_supply and np.array_equal(a.final_state, b.final_state)
    short = cycle(min(s.stroke_time for s in free.strokes) - 0.05)
    assert not short.strokes[-1].reached and len(short.strokes) < 4


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_a_stroke_that_starts_in_the_last_ones_bounce_is_no_turning_back(method):
    """50 ms after an extend's arrival the piston is still 0.7 mm off its stop, coming back onto
    it (the braking air pushed it off).  A retract started then first goes on the extend's way
    until it turns: that is no turning back of the retract, whose rebound counts from where it
    turns (plant._track.stroke_track; the report counts the bench's frames alike).  Counted from
    the start, every braking start of a 30-60 ms dwell 'turned back' and the generator's rule
    refused the paper's cylinder as one that "does not arrive even without braking"."""
    from plant import CylinderParams
    from plant.layout import V, X
    from tools.table import coordinates_for
    p = CylinderParams()
    sol = Solver(method)
    ext = simulate_strokes([p], np.array([0.3717]), np.array([p.x_end]), "extend", solver=sol,
                           options=StrokeOptions(hold=0.05))
    y = ext.y_end
    assert ext.reached[0] and p.x_end - y[0, X] > 0.3e-3 and y[0, V] > 0.0     # off the stop, carried on
    (e1, e2), (r1, r2), _ = coordinates_for(p, latency=0.2e-3, dwell=0.05)
    assert p.x_start <= r2 < r1 < p.x_end and e1 < e2
    for x1 in (p.x_start, r1):          # no braking, and the rule's braking start
        r = simulate_strokes([p], np.array([x1]), np.array([p.x_start]), "retract", solver=sol, y0=y)
        assert r.reached[0] and r.rebound[0] < 1e-6, (x1, r.rebound[0])
    # a stroke that stalls and comes back still turns back (counted from the furthest it got)
    r = simulate_strokes([p], np.array([p.x_start + 0.0156]), np.array([p.x_start]), "retract", solver=sol, y0=y)
    assert r.rebound[0] > 10e-3


def test_the_sampled_cycle_counts_no_turning_back_of_a_stroke_that_starts_in_the_last_ones_bounce():
    """The same in the bench's own simulation (the sampled controller, cycles with a 50 ms dwell)."""
    from plant import CylinderParams
    p = CylinderParams()
    (e1, e2), (r1, r2), _ = coordinates_for_cached(p)
    c = simulate_cycle(p, (e1, e2), (r1, r2), cycles=2, dwell=0.05, settle=0.5,
                       controller=SampledController(1e-3, 0.2e-3, 1e-5), record=False)
    assert len(c.strokes) == 4
    for s in c.strokes:     # (a second bounce off the start's stop: 1.3 um, below the frames' 0.01 mm)
        assert s.reached and s.rebound < 1e-5, s


def coordinates_for_cached(p):
    from tools.table import coordinates_for
    return coordinates_for(p, latency=0.2e-3, dwell=0.05)
