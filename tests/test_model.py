"""The model against hand-computed values and its invariants."""
import dataclasses as dc
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from plant import (CylinderParams, ParameterError, chamber_masses, flow_function, from_user_units,
                   initial_state, port_flow, rhs, simulate_stroke)


def test_flow_function_is_constant_when_choked():
    assert_allclose(flow_function([0.01, 0.3, 0.527]), 0.579, rtol=0, atol=0)


def test_flow_function_subsonic_matches_the_formula_by_hand():
    # phi(0.8) = sqrt(2/(k-1) * (0.8^(2/k) - 0.8^((k+1)/k))) = 0.47386 (by hand, k = 1.4)
    assert_allclose(flow_function(0.8), 0.47386, rtol=1e-4)
    s = np.array([0.528, 0.6, 0.9, 0.99])
    expected = np.sqrt(5.0 * (s ** (2 / 1.4) - s ** (2.4 / 1.4)))
    assert_allclose(flow_function(s), expected, rtol=1e-12)
    assert flow_function(1.0) == 0.0


def test_flow_function_rejects_ratios_outside_unit_interval():
    with pytest.raises(ValueError, match="sigma"):
        flow_function(1.5)
    with pytest.raises(ValueError, match="sigma"):
        flow_function(0.0)


def test_port_flow_runs_both_ways():
    # chamber below the supply fills at supply temperature; above it, it pushes air back
    g_in, t_in = port_flow(0.3e6, 280.0, 0.6e6, 293.0, 14e-6)
    g_out, t_out = port_flow(0.7e6, 310.0, 0.6e6, 293.0, 14e-6)
    assert g_in > 0 and t_in == 293.0
    assert g_out < 0 and t_out == 310.0
    # by hand: choked inflow G = f pm sqrt(k/(R Tm)) 0.579
    g_choked, _ = port_flow(0.1e6, 293.0, 0.6e6, 293.0, 14e-6)
    assert_allclose(g_choked, 14e-6 * 0.6e6 * math.sqrt(1.4 / (288 * 293)) * 0.579, rtol=1e-12)


def test_rhs_at_rest_matches_hand_computation(paper):
    y = initial_state(paper)[:6]
    d = rhs(y, 0, paper)
    k, R, T = 1.4, 288.0, 293.0
    G = math.sqrt(k / (R * T)) * 0.579 * 0.6e6  # per unit area, choked from 0.6 MPa
    V1 = 0.00785 * (0.01 + 0.01)
    V2 = 0.00659 * (0.4 + 0.01 - 0.01)
    G1, G2 = 14e-6 * G, -13e-6 * G  # chamber 1 fills from the supply, chamber 2 vents
    dp1 = k * R / V1 * G1 * T
    dp2 = k * R / V2 * G2 * T
    dT1 = T * (dp1 / 0.1e6 - R * T * G1 / (0.1e6 * V1))
    dT2 = T * (dp2 / 0.6e6 - R * T * G2 / (0.6e6 * V2))
    assert_allclose(d, [dp1, dT1, dp2, dT2, 0.0, 0.0], rtol=1e-12, atol=1e-12)


def test_rhs_moving_piston_includes_volume_work_and_force(paper):
    y = np.array([0.47e6, 290.0, 0.46e6, 280.0, 0.2, 0.38])
    d = rhs(y, 1, paper)   # energised: chamber 1 vents, chamber 2 from the supply
    V1 = paper.F1 * (paper.x01 + 0.2)
    G1 = -paper.f1 * 0.47e6 * math.sqrt(1.4 / (288 * 290.0)) * 0.579  # choked: 0.1/0.47 < 0.528
    dp1 = 1.4 * 288 / V1 * G1 * 290.0 - 1.4 * 0.47e6 / V1 * paper.F1 * 0.38
    assert_allclose(d[0], dp1, rtol=1e-12)
    assert_allclose(d[4], 0.38)
    assert_allclose(d[5], (0.47e6 * paper.F1 - 0.46e6 * paper.F2 - paper.P) / paper.m, rtol=1e-12)


def test_rhs_evaluates_many_cylinders_in_one_call(paper):
    rng = np.random.default_rng(1)
    n = 50
    y = np.vstack([rng.uniform(0.1e6, 0.6e6, n), rng.uniform(250, 350, n), rng.uniform(0.1e6, 0.6e6, n),
                   rng.uniform(250, 350, n), rng.uniform(0.02, 0.38, n), rng.uniform(-1, 1, n)])
    Y = rng.integers(0, 2, n)
    d = rhs(y, Y, paper)
    assert d.shape == (6, n)
    for j in (0, 17, 49):
        assert_allclose(d[:, j], rhs(y[:, j:j + 1], Y[j], paper)[:, 0], rtol=1e-15)


def test_mass_balance_chamber_masses_change_by_the_port_flows(paper):
    r = simulate_stroke(paper, 0.355, 0.385)
    y0, y1 = r.trajectory.y[:, 0], r.final_state
    m0 = sum(chamber_masses(y0, paper))
    m1 = sum(chamber_masses(y1, paper))
    net = r.air_supply - r.air_returned - r.air_vented + r.air_drawn
    assert_allclose(m1 - m0, net, rtol=1e-6, atol=1e-9)
    assert r.air_supply > 0 and r.air_vented > 0


def test_piston_rests_at_its_stop_while_the_force_pushes_into_it(paper):
    r = simulate_stroke(paper, 0.355, 0.385)
    tr = r.trajectory
    assert np.all(tr.x >= paper.x_start - 1e-12)
    assert np.all(tr.x <= paper.x_end + 1e-12)
    assert r.motion_start_time > 0.005   # the rod side must vent first
    assert np.all(tr.x[tr.t < r.motion_start_time - 1e-4] == paper.x_start)


@pytest.mark.parametrize("field,value,needle", [
    ("m", 0.0, "m must be > 0"),
    ("F1", -1.0, "F1 must be > 0"),
    ("pm", 0.05e6, "pm must be above pa"),
    ("L", 0.015, "L must exceed"),
    ("k", 1.0, "k must be > 1"),
    ("x01", 0.0, "x01 must be > 0"),
    ("f2", float("nan"), "f2 must be finite"),
    ("F2", 0.01, "F2 must be smaller than F1"),
])
def test_validate_names_the_bad_field(field, value, needle):
    with pytest.raises(ParameterError, match=needle):
        CylinderParams().replace(**{field: value}).validate()


def test_bad_parameters_are_rejected_before_any_work():
    with pytest.raises(ParameterError, match="m must be > 0"):
        simulate_stroke(CylinderParams(m=-5.0))


@pytest.mark.parametrize("x1,x2,needle", [
    (0.395, 0.398, "outside the stroke"),
    (0.37, 0.36, "after braking end"),
    (float("nan"), 0.38, "must be finite"),
])
def test_coordinates_are_validated(paper, x1, x2, needle):
    with pytest.raises(ParameterError, match=needle):
        simulate_stroke(paper, x1, x2)


def test_user_units_convert_to_si():
    p = from_user_units({"L": 250, "pm": 0.5, "m": 120, "F1": 7850})
    assert_allclose([p.L, p.pm, p.m, p.F1], [0.25, 0.5e6, 120.0, 0.00785])
    with pytest.raises(ParameterError, match="unknown parameter 'bore'"):
        from_user_units({"bore": 100})


def _order_conditions(t):
    """The order conditions a tableau meets, up to order 5 (Butcher's rooted trees)."""
    A, b, c = t.A, t.b, t.c
    e = np.ones(len(b))
    conds = {1: [b @ e - 1]}
    conds[2] = [b @ c - 1 / 2]
    conds[3] = [b @ c ** 2 - 1 / 3, b @ A @ c - 1 / 6]
    conds[4] = [b @ c ** 3 - 1 / 4, b @ (c * (A @ c)) - 1 / 8, b @ A @ c ** 2 - 1 / 12, b @ A @ A @ c - 1 / 24]
    conds[5] = [b @ c ** 4 - 1 / 5, b @ (c ** 2 * (A @ c)) - 1 / 10, b @ (c * (A @ c ** 2)) - 1 / 15,
                b @ (c * (A @ A @ c)) - 1 / 30, b @ ((A @ c) ** 2) - 1 / 20, b @ A @ c ** 3 - 1 / 20,
                b @ A @ (c * (A @ c)) - 1 / 40, b @ A @ A @ c ** 2 - 1 / 60, b @ A @ A @ A @ c - 1 / 120]
    return conds


def test_every_butcher_tableau_is_explicit_consistent_and_of_its_stated_order():
    """A strictly lower triangular, c the row sums of A, and the order conditions up to the
    stated order hold (and the next order's do not all hold: the order is not understated)."""
    from plant._adaptive import DOPRI5, DOPRI5_E
    from plant.integrate import TABLEAUS
    for t in list(TABLEAUS.values()) + [DOPRI5]:
        assert np.allclose(np.triu(t.A), 0.0), t.name
        assert np.allclose(t.A.sum(axis=1), t.c, atol=1e-15), t.name
        conds = _order_conditions(t)
        for q in range(1, t.order + 1):
            assert np.allclose(conds[q], 0.0, atol=1e-13), (t.name, q)
        if t.order < 5:
            assert not np.allclose(conds[t.order + 1], 0.0, atol=1e-13), t.name
    # the embedded 4th-order weights of Dormand-Prince (b - E) are of order 4, not 5
    emb = dc.replace(DOPRI5, b=DOPRI5.b - DOPRI5_E, order=4)
    c4 = _order_conditions(emb)
    assert all(np.allclose(c4[q], 0.0, atol=1e-13) for q in range(1, 5))
    assert not np.allclose(c4[5], 0.0, atol=1e-13)


def test_cylinder_params_work_out_hash_validity_and_vector_once_and_never_pickle_them():
    """A batch asks each cylinder for its hash, validity and vector again and again: each is
    kept on the (frozen) instance, equal values hash equal, an invalid one is refused every
    time, the vector handed out is a copy, and a pickle (a task for a worker) carries none of it."""
    import pickle
    from plant import ParameterError
    p, q = CylinderParams(), CylinderParams()
    assert p == q and hash(p) == hash(q) and hash(p.replace(m=p.m)) == hash(p)
    assert hash(p.replace(m=300.0)) != hash(p)
    assert p.validate() is p and p.validate() is p
    v = p.to_vector()
    v[:] = -1.0
    assert p.to_vector()[0] == p.k
    bad = CylinderParams(m=-1.0)
    for _ in range(2):
        with pytest.raises(ParameterError, match="m must be"):
            bad.validate()
    r = pickle.loads(pickle.dumps(p))
    assert not {"_hash", "_valid", "_vector"} & set(r.__dict__)
    assert r == p and hash(r) == hash(p)
    assert np.array_equal(r.to_vector(), p.to_vector())
