"""Reproduction of what the paper reports (docs/model.md, 'What the paper reports')."""
import numpy as np
import pytest

from plant import CylinderParams, simulate_stroke
from tools.optimize import critical_braking


def test_baseline_braking_355_385_hits_at_about_half_a_metre_per_second(paper):
    r = simulate_stroke(paper, 0.355, 0.385)
    assert 0.4 <= r.final_velocity <= 0.8
    assert 0.040 <= r.rebound <= 0.080
    assert 1.0 <= r.braking_start_time <= 1.3      # paper: about 1.15 s
    assert 1.3 <= r.stroke_time <= 1.8             # paper: about 1.65 s


def test_steady_motion_pressures_settle_at_0_44_to_0_50_mpa(paper):
    r = simulate_stroke(paper, 0.355, 0.385)
    tr = r.trajectory
    steady = (tr.t > 0.5) & (tr.t < r.braking_start_time - 0.05)
    assert steady.sum() > 1000
    for p in (tr.p1[steady], tr.p2[steady]):
        assert 0.44e6 <= p.min() and p.max() <= 0.50e6
    # 'a small differential'
    assert np.max(np.abs(tr.p1[steady] - tr.p2[steady])) < 0.05e6


def test_one_dimensional_optimum_for_400_mm(paper):
    r = critical_braking(paper, target_velocity=0.03)
    assert 0.360 <= r.x1 <= 0.390
    assert r.final_velocity <= 0.05
    assert r.rebound == 0.0
    assert 1.1 <= r.stroke_time <= 1.4
    assert r.x_critical <= r.x1 and r.margin < 2e-3     # the cliff is right below


@pytest.fixture(scope="module")
def relation(run_cache):
    def build(_):
        out = {}
        for L in (0.2, 0.5):
            for m in (100.0, 350.0):
                for pm in (0.4e6, 0.7e6):
                    r = critical_braking(CylinderParams(L=L, m=m, pm=pm), resolution=1e-4)
                    out[L, m, pm] = r.x1 / L
        return out
    return run_cache.get("paper-relation", build)


def test_braking_start_ratio_rises_with_stroke(relation):
    for m in (100.0, 350.0):
        for pm in (0.4e6, 0.7e6):
            assert relation[0.5, m, pm] > relation[0.2, m, pm]


def test_braking_start_ratio_falls_with_mass(relation):
    for L in (0.2, 0.5):
        for pm in (0.4e6, 0.7e6):
            assert relation[L, 350.0, pm] < relation[L, 100.0, pm]


def test_supply_pressure_moves_the_ratio_by_less_than_5_percent(relation):
    for L in (0.2, 0.5):
        for m in (100.0, 350.0):
            a, b = relation[L, m, 0.4e6], relation[L, m, 0.7e6]
            assert abs(b - a) / a < 0.05
            assert b >= a   # higher pressure: braking closer to the end (paper)


def test_braking_starts_in_the_last_part_of_the_stroke(relation):
    for ratio in relation.values():
        assert 0.80 < ratio < 0.99
