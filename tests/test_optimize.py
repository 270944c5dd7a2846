"""The optimisation methods."""
import numpy as np
import pytest

from plant import ParameterError, simulate_stroke
from tools.optimize import METHODS, critical_braking, grid_surface, nelder_mead


def test_methods_registry_names_the_three_methods():
    assert set(METHODS) == {"nelder-mead", "grid", "critical"}


def test_nelder_mead_lowers_the_final_velocity_from_the_baseline(paper):
    r = nelder_mead(paper, x0=(0.355, 0.385))
    base = simulate_stroke(paper, 0.355, 0.385, record=False)
    assert r.final_velocity < 0.1 * base.final_velocity
    assert paper.x_start <= r.x1 <= r.x2 <= paper.x_end
    # it finds a minimum with rebound, as the paper's did
    assert r.rebound > 0.01


def test_grid_surface_matches_single_strokes_and_marks_infeasible(paper):
    x1 = np.linspace(0.30, 0.38, 5)
    x2 = np.linspace(0.34, 0.39, 4)
    g = grid_surface(paper, x1, x2)
    assert g.final_velocity.shape == (5, 4)
    assert np.isnan(g.final_velocity[4, 0])          # 380 > 340: infeasible
    assert not g.feasible[4, 0]
    s = simulate_stroke(paper, x1[2], x2[2], record=False)
    assert g.final_velocity[2, 2] == pytest.approx(s.final_velocity, rel=1e-12)
    zones = g.zones()
    assert [z["zone"] for z in zones] == [1, 2, 3, 4]
    assert sum(z["points"] for z in zones) <= g.reached.sum()


def test_grid_zones_resemble_table_1(paper):
    g = grid_surface(paper, np.linspace(0.2, 0.39, 20), np.linspace(0.25, 0.39, 15))
    z = {row["zone"]: row for row in g.zones()}
    # the lowest final velocities need braking to start late
    assert z[4]["points"] > 0 and z[1]["points"] > 0
    assert z[4]["x1_over_L_percent"][1] > z[1]["x1_over_L_percent"][1] - 1e-9
    b1, b2, bv = g.best()
    assert bv < 0.2


def test_grid_rejects_a_range_outside_the_stroke(paper):
    with pytest.raises(ParameterError, match="leaves the stroke"):
        grid_surface(paper, [0.1, 0.5], [0.3])


def test_critical_search_brackets_the_cliff_to_its_resolution(paper):
    r = critical_braking(paper, resolution=1e-5)
    above = simulate_stroke(paper, r.x_critical, paper.x_end, record=False)
    below = simulate_stroke(paper, r.x_critical - 2e-5, paper.x_end, record=False)
    assert above.reached and above.rebound < 1e-6
    assert below.rebound > 1e-3          # falls off the cliff: reverses before the end
    assert r.final_velocity == pytest.approx(0.03, abs=0.002)


def test_critical_search_retract(paper):
    r = critical_braking(paper, "retract", resolution=1e-4)
    assert paper.x_start < r.x1 < 0.1
    assert r.x2 == paper.x_start
    assert r.final_velocity <= 0.05 and r.rebound == 0.0


def test_critical_rejects_a_bad_target(paper):
    with pytest.raises(ParameterError, match="target velocity"):
        critical_braking(paper, target_velocity=-1)
