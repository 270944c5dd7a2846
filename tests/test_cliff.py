"""The one cliff search (tools.cliff): its k-section, its groups, one cylinder as the batch's case,
and ``optimize --method critical`` and the table generator on it."""
import numpy as np
import pytest

from plant import CylinderParams, ParameterError, Solver, simulate_stroke, simulate_strokes
from tools import cliff
from tools.optimize import critical_braking
from tools.robust import UncertaintySet
from tools.table import coordinates_for


def _counting(thresholds):
    """pred(U, rows) = U below each row's threshold, counting the evaluations of each row."""
    seen = np.zeros(len(thresholds), dtype=int)

    def pred(U, rows):
        seen[rows] += U.shape[1]
        return U < thresholds[rows, None]
    return pred, seen


def test_bisect_brackets_every_threshold_to_its_resolution():
    rng = np.random.default_rng(3)
    thr = rng.uniform(0.1, 0.9, 40)
    pred, seen = _counting(thr)
    lo, hi = cliff.bisect(pred, np.zeros(40), np.ones(40), 1e-6, k=7)
    assert np.all(lo < thr) and np.all(hi >= thr) and np.all(hi - lo <= 1e-6)
    assert np.all(seen > 0)


def test_bisect_stops_a_row_that_has_reached_its_resolution():
    thr = np.array([0.5, 0.5])
    pred, seen = _counting(thr)
    lo = np.array([0.4999995, 0.0])           # the first is closed already
    cliff.bisect(pred, lo, np.array([0.5000004, 1.0]), 1e-6, k=7)
    assert seen[0] == 0 and seen[1] > 0


@pytest.mark.parametrize("keep", ["min", "max"])
def test_bisect_by_groups_gives_each_groups_extreme_bit_for_bit_for_fewer_evaluations(keep):
    """Five groups of 17 rows (a robust table's plants of five cylinders): the smallest (largest)
    threshold of each group is the same number as with every row refined, and most rows stop early."""
    rng = np.random.default_rng(7)
    thr = rng.uniform(0.2, 0.8, 85)
    groups = np.arange(85) % 5
    full_pred, full_seen = _counting(thr)
    lo_full, _ = cliff.bisect(full_pred, np.zeros(85), np.ones(85), 1e-7, k=15)
    pred, seen = _counting(thr)
    lo, hi = cliff.bisect(pred, np.zeros(85), np.ones(85), 1e-7, k=15, groups=groups, keep=keep)
    red = np.minimum if keep == "min" else np.maximum
    for g in range(5):
        rows = groups == g
        assert red.reduce(lo[rows]) == red.reduce(lo_full[rows])
        best = np.argmin(thr[rows]) if keep == "min" else np.argmax(thr[rows])
        assert hi[rows][best] - lo[rows][best] <= 1e-7            # the deciding row is refined
    assert np.all(lo < thr) and np.all(hi >= thr)                  # every bracket still holds its threshold
    assert seen.sum() < 0.5 * full_seen.sum()


def test_one_cylinder_is_the_batchs_case():
    """A cylinder searched alone and in a batch of others: the same numbers."""
    ps = [CylinderParams().replace(m=m) for m in (30.0, 45.0, 60.0)]
    run = cliff.Strokes(lambda P, X1, X2, d, Y0, opts, k: simulate_strokes(
        P, X1, X2, d, y0=Y0, options=opts.but(turn_back=0.0, impacts_only=False)))
    many = cliff.search(cliff.Braking(ps, "extend"), run, target_velocity=0.03, resolution=1e-5)
    one = cliff.search(cliff.Braking(ps[1:2], "extend"), run, target_velocity=0.03, resolution=1e-5)
    assert many.u_crit[1] == one.u_crit[0] and many.u_target[1] == one.u_target[0] and many.vmax[1] == one.vmax[0]


def test_groups_keep_the_robust_extremes_of_the_plants():
    """Two cylinders x the 4 corners and centre of a mass/pressure set, dopri5: the smallest cliff of
    each cylinder's plants is the same number as with every plant refined, the largest target within
    the resolution, for fewer strokes."""
    base = [CylinderParams().replace(m=m) for m in (30.0, 50.0)]
    plants = UncertaintySet(mass=(0.9, 1.1), pressure=(0.95, 1.05), samples=0).plants(base)
    d = cliff.Braking(plants, "extend")

    def sim(P, X1, X2, direction, Y0, opts, k):
        return simulate_strokes(P, X1, X2, direction, y0=Y0, solver=Solver("dopri5", rtol=1e-8), options=opts)
    full_run, grp_run = cliff.Strokes(sim), cliff.Strokes(sim)
    full = cliff.search(d, full_run, target_velocity=0.03, resolution=1e-5)
    grp = cliff.search(d, grp_run, target_velocity=0.03, resolution=1e-5, groups=np.arange(len(plants)) % 2)
    for c in range(2):
        rows = np.arange(len(plants)) % 2 == c
        assert grp.u_crit[rows].min() == full.u_crit[rows].min()
        assert abs(grp.u_target[rows].max() - full.u_target[rows].max()) <= 1e-5
        assert np.all(grp.u_crit[rows] <= full.u_crit[rows] + 1e-12)   # a row left coarse is on its safe side
    assert grp_run.count < 0.8 * full_run.count


def test_critical_braking_and_the_table_find_the_same_cliff():
    """optimize --method critical and the table generator's rule, one cylinder from rest: the
    same cliff to the resolution, each bracketing it."""
    p = CylinderParams()
    r = critical_braking(p, resolution=1e-5)
    _, _, info = coordinates_for(p, dwell=None)
    assert abs(r.x_critical * 1e3 - info["critical_mm"][0]) <= 1e-2 + 1e-9
    above = simulate_stroke(p, r.x_critical, p.x_end, record=False)
    below = simulate_stroke(p, r.x_critical - 1e-5, p.x_end, record=False)
    assert above.reached and above.rebound < cliff.NO_REBOUND and below.rebound > 1e-3
    # its curve: every stroke it ran, each braking start once, points on both sides of the cliff
    xs, v, ok = r.curve
    assert np.all(np.diff(xs) != 0) and ok.any() and (~ok).any() and len(xs) <= r.strokes
    near = np.abs(xs - r.x_critical) < 1e-3
    assert near.sum() >= 10                                    # the zoom on the cliff has points


def test_the_search_refuses_what_has_no_cliff_by_name():
    weak = CylinderParams().replace(pm=0.2e6, P=3000.0)
    run = cliff.Strokes(lambda P, X1, X2, d, Y0, opts, k: simulate_strokes(P, X1, X2, d, solver=Solver(t_max=2.0)))
    with pytest.raises(ParameterError, match="does not arrive even without braking"):
        cliff.search(cliff.Braking([weak], "extend"), run, target_velocity=0.03)
    with pytest.raises(ParameterError, match="scan_points"):
        critical_braking(CylinderParams(), scan_points=1)
    with pytest.raises(ParameterError, match="direction"):
        critical_braking(CylinderParams(), "sideways")



def test_rounds_k_keeps_the_rounds_of_k_for_fewer_points():
    """The fewest points a round that close every bracket in as many rounds as K: never more
    rounds, never more points, and the brackets closed to the resolution."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        res = 10 ** rng.uniform(-7, -4)
        lo = rng.uniform(0, 0.01, 20)
        hi = lo + rng.uniform(0.1, 1.0, 20) * 10 ** rng.uniform(-4, -1)
        thr = lo + (hi - lo) * rng.uniform(0.01, 0.99, 20)
        rounds = {}
        for k in (cliff.K, None):
            pred, seen = _counting(thr)
            calls = []
            a, b = cliff.bisect(lambda U, rows: (calls.append(U.shape[1]), pred(U, rows))[1], lo, hi, res, k=k)
            assert np.all(b - a <= res) and np.all(a < thr) and np.all(thr <= b)
            rounds[k] = (len(calls), calls[0], seen.sum())
        assert rounds[None][0] <= rounds[cliff.K][0] and rounds[None][1] <= cliff.K
        assert rounds[None][2] <= rounds[cliff.K][2]
    assert cliff.rounds_k([0.0], [4.2e-3], 1e-5) == 7            # 8^3 >= 420 (16^3 is 10x more than needed)
    assert cliff.rounds_k([0.0], [5e-6], 1e-5) == 1              # closed already
    for bad in (dict(lo=[np.nan, 0.0], hi=[1.0, 4.2e-3], resolution=1e-5), dict(lo=[0.0], hi=[np.inf], resolution=1e-5),
                dict(lo=[0.0], hi=[1.0], resolution=0.0), dict(lo=[0.0], hi=[1.0], resolution=1e-5, k=0)):
        with pytest.raises(ValueError):
            cliff.rounds_k(**bad)
    with pytest.raises(ValueError, match="finite"):
        cliff.bisect(lambda U, rows: U < 0.5, [np.nan], [1.0], 1e-3, k=None)
    with pytest.raises(ValueError, match="first must be"):
        cliff.below([1e-2], 0.0)
    assert cliff.below(0.01, 1e-4).shape == (1, cliff.K)         # a single top is a row


@pytest.mark.parametrize("target", [0.03, 0.3], ids=["just below the cliff", "far below it"])
@pytest.mark.parametrize("method,k", [("rk4", cliff.K), ("dopri5", None)])
def test_the_target_is_where_independent_strokes_put_it(target, method, k):
    """The target's braking distance (a first round at geometric steps below the cliff, then
    k-section): braking there still arrives at or above the target velocity, braking twice the
    resolution further does not (unless that is past the cliff), for a target just below the
    cliff and one far below it, with both kernels."""
    p = CylinderParams().replace(m=60.0)
    d = cliff.Braking([p], "extend")

    def sim(P, X1, X2, direction, Y0, opts, k_):
        return simulate_strokes(P, X1, X2, direction, y0=Y0, solver=Solver(method, rtol=1e-8),
                                options=opts.but(turn_back=0.0, impacts_only=False) if method == "rk4" else opts)
    c = cliff.search(d, cliff.Strokes(sim), target_velocity=target, resolution=1e-5, k=k)
    assert c.u_target[0] < c.u_crit[0] - 2e-5 or target == 0.03

    def v(u):
        b = simulate_strokes(p, d.x1(u)[0], p.x_end, "extend", solver=Solver(method, rtol=1e-8))
        return b.final_velocity[0] if b.reached[0] and b.rebound[0] < cliff.NO_REBOUND else -1.0
    assert v(c.u_target[0]) >= target
    if c.u_target[0] + 2e-5 < c.u_crit[0]:
        assert v(c.u_target[0] + 2e-5) < target
