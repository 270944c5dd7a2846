"""The adaptive kernel (plant._adaptive, method="dopri5"): against solve_ivp with every effect on,
and the same events as the fixed-step kernel."""
import numpy as np
import pytest

from plant import (CylinderParams, ParameterError, SampledController, Solver, StrokeOptions, chamber_masses,
                   simulate_strokes)
from plant.reference import reference_stroke

#: every effect of a real plant on (benchmarks/bench_simulate.py's EFFECTS): ISO 6358 lines with
#: b = 0.3, seal friction with stiction, wall heat, a valve with dead times and spool travel, cushions
EFFECTS = dict(C1=2.8e-8, C2=2.6e-8, b1=0.3, b2=0.3, F0=150.0, fc=200e-6, Fs_ratio=1.4, cv=300.0,
               alpha=30.0, Tw=300.0, tau_on=0.012, tau_off=0.018, t_open=0.004, lc1=0.03, lc2=0.03,
               fc1=6e-6, fc2=6e-6)
REAL = CylinderParams().replace(**EFFECTS)
#: (direction, x1, x2) [m] of strokes of REAL that arrive: braking late and early, to the end and not
STROKES = [("extend", 0.34, 0.39), ("extend", 0.365, 0.385), ("retract", 0.06, 0.01), ("retract", 0.035, 0.015)]


@pytest.mark.parametrize("direction,x1,x2", STROKES)
def test_adaptive_kernel_agrees_with_solve_ivp_with_every_effect_on(direction, x1, x2):
    """Stated tolerance at rtol 1e-8: final velocity to 1e-5 relative, stroke time and braking
    start to 1 us (solve_ivp DOP853 at rtol 1e-9 with events as the reference)."""
    ref = reference_stroke(REAL, x1, x2, direction, rtol=1e-9)
    b = simulate_strokes(REAL, [x1], [x2], direction, solver=Solver("dopri5", rtol=1e-8))
    assert ref["reached"] and b.reached[0]
    np.testing.assert_allclose(b.final_velocity[0], ref["final_velocity"], rtol=1e-5)
    assert abs(b.stroke_time[0] - ref["stroke_time"]) < 1e-6
    assert abs(b.braking_start_time[0] - ref["braking_start_time"]) < 1e-6


def test_adaptive_kernel_is_more_accurate_than_fixed_rk4_where_the_spool_moves():
    """The fixed kernel takes a moving spool's middle position per 0.1 ms piece, the adaptive
    one the exact ramp at every stage: against solve_ivp the adaptive error is the smaller."""
    d, x1, x2 = STROKES[0]
    ref = reference_stroke(REAL, x1, x2, d, rtol=1e-9)["final_velocity"]
    fixed = simulate_strokes(REAL, [x1], [x2], d).final_velocity[0]
    ad = simulate_strokes(REAL, [x1], [x2], d, solver=Solver("dopri5", rtol=1e-8)).final_velocity[0]
    assert abs(ad - ref) < 0.1 * abs(fixed - ref)


@pytest.mark.parametrize("params", [CylinderParams(), REAL], ids=["paper", "every effect"])
def test_adaptive_kernel_locates_every_event_as_the_fixed_kernel(params):
    """Switchings, impacts (in the hold after the arrival too), cushion edges, stiction: the same
    events, the braking start exactly on x1, the arrival exactly at the cap, in far fewer steps."""
    x1 = np.array([0.33, 0.35, 0.36, 0.37])
    x2 = np.array([0.39, 0.385, 0.39, 0.38])
    kw = dict(options=StrokeOptions(hold=0.5, latch=1.2e-3))
    f = simulate_strokes([params.replace() for _ in x1], x1, x2, **kw)
    a = simulate_strokes([params.replace() for _ in x1], x1, x2, solver=Solver("dopri5", rtol=1e-9), **kw)
    np.testing.assert_array_equal(a.reached, f.reached)
    np.testing.assert_array_equal(a.metrics[:, 8], f.metrics[:, 8])          # events in the stroke
    np.testing.assert_array_equal(a.impacts, f.impacts)                       # impacts until the window's end
    np.testing.assert_array_equal(a.braking_start_position, f.braking_start_position)
    np.testing.assert_allclose(a.y_end[:, 4], f.y_end[:, 4], atol=2e-5)     # where the hold leaves it [m]
    assert np.all(a.metrics[:, 7] * 10 < f.metrics[:, 7])                    # steps
    tol = 2e-3 if params.valve_timed else 2e-4      # the fixed kernel's own error (spool midpoints)
    np.testing.assert_allclose(a.final_velocity[a.reached], f.final_velocity[f.reached], rtol=tol)


def test_adaptive_kernel_between_tolerances_converges():
    """Tighter rtol, closer to the tight reference (and more steps): it is error control, not a fixed step."""
    p = CylinderParams()
    ref = reference_stroke(p, 0.355, 0.385, rtol=1e-11)["final_velocity"]
    errs, steps = [], []
    for rtol in (1e-5, 1e-7, 1e-9):
        b = simulate_strokes(p, [0.355], [0.385], solver=Solver("dopri5", rtol=rtol))
        errs.append(abs(b.final_velocity[0] - ref))
        steps.append(b.metrics[0, 7])
    assert errs[2] < errs[0] and errs[2] < 1e-7 * 10 and steps[0] < steps[1] < steps[2]


def test_adaptive_method_refuses_what_it_does_not_do():
    with pytest.raises(ParameterError, match="rtol"):
        simulate_strokes(CylinderParams(), [0.35], [0.385], solver=Solver("dopri5", rtol=0.5))
    with pytest.raises(ParameterError, match="rtol"):
        simulate_strokes(CylinderParams(), [0.35], [0.385], solver=Solver("dopri5", rtol=float("nan")))
    with pytest.raises(ParameterError, match="event mode"):
        simulate_strokes(CylinderParams(), [0.35], [0.385], solver=Solver("dopri5"),
                         controller=SampledController(1e-3))
    with pytest.raises(ParameterError, match="outside the stroke"):
        simulate_strokes(CylinderParams(), [0.5], [0.385], solver=Solver("dopri5"))


def _hard_to_soft(params, direction="extend", latch=1.2e-3):
    """Five strokes of ``params`` braking from hard (bouncing) to soft, to the end, with a 0.5 s
    hold: (cylinders, x1, x2, the solver and options of plant.simulate._simulate_adaptive)."""
    x1 = np.array([0.30, 0.33, 0.35, 0.36, 0.37])
    end = params.x_end
    if direction == "retract":                # the same distances before the other cap
        x1, end = params.x_start + params.x_end - x1, params.x_start
    kw = dict(solver=Solver("dopri5", rtol=1e-8), options=StrokeOptions(hold=0.5, latch=latch))
    return [params.replace() for _ in x1], x1, np.full(x1.shape, end), kw


@pytest.mark.parametrize("params", [CylinderParams().replace(tau_on=0.004, tau_off=0.006), REAL],
                         ids=["dead-time valve", "every effect"])
def test_the_holds_wider_equilibrium_band_changes_nothing_that_is_reported(params):
    """In the hold the pressure of a chamber within HOLD_EQUILIBRIUM (0.1 %) of its reservoir is
    left out of the error test (the stiff balance there held the step at ~0.1 ms).  Against the
    stroke's tight band: the stroke bit for bit, the same impacts after the arrival, the rebound,
    the state the hold leaves and the air drawn, and the next stroke from that state arriving
    within the kernel's stated 1e-5 of its velocity; hard hits that bounce included."""
    from plant import _adaptive as AD
    from plant import _kernels as K
    from plant.simulate import AdaptiveTuning, _simulate_adaptive
    plist, x1, x2, kw = _hard_to_soft(params)
    wide = _simulate_adaptive(plist, x1, x2, "extend", **kw)
    tight = _simulate_adaptive(plist, x1, x2, "extend", tuning=AdaptiveTuning(hold_band=K.EQUILIBRIUM), **kw)
    assert AD.HOLD_EQUILIBRIUM > 10 * K.EQUILIBRIUM
    for m in (K.M_REACHED, K.M_VFINAL, K.M_TEND, K.M_TBRAKE, K.M_STEPS, K.M_EVENTS):   # the stroke itself
        np.testing.assert_array_equal(wide.metrics[:, m], tight.metrics[:, m])
    assert np.any(tight.impacts > 1)                      # some do bounce
    np.testing.assert_array_equal(wide.impacts, tight.impacts)
    np.testing.assert_allclose(wide.max_impact, tight.max_impact, rtol=1e-6)
    np.testing.assert_allclose(wide.travel_back, tight.travel_back, atol=1e-7)
    np.testing.assert_allclose(wide.y_end[:, 4], tight.y_end[:, 4], atol=1e-9)           # x [m]
    np.testing.assert_allclose(wide.y_end[:, [0, 2]], tight.y_end[:, [0, 2]], rtol=1e-4)  # p1, p2
    np.testing.assert_allclose(wide.y_end[:, [1, 3]], tight.y_end[:, [1, 3]], rtol=3e-3)  # T1, T2
    np.testing.assert_allclose(wide.air[:, 0], tight.air[:, 0], rtol=1e-4)                # supply air
    nxt = [simulate_strokes(plist, np.full(x1.shape, 0.06), np.full(x1.shape, params.x_start), "retract",
                            y0=b.y_end, solver=Solver("dopri5", rtol=1e-8)) for b in (wide, tight)]
    assert np.all(nxt[1].reached)
    np.testing.assert_allclose(nxt[0].final_velocity, nxt[1].final_velocity, rtol=1e-5)


def test_turn_back_stops_only_the_strokes_that_turned_back():
    """Braking starts swept across the cliff, with dead-time valves and a hold: with turn_back the
    strokes that turn back stop there (not arrived, sooner); every other stroke is the same
    numbers, bit for bit, and "arrives without turning back" the same answer for every stroke."""
    ps = [CylinderParams().replace(m=m, tau_on=0.003, tau_off=0.005) for m in (30.0, 45.0)]
    P = [p for p in ps for _ in range(40)]
    x1 = np.concatenate([np.linspace(p.x01 + 0.6 * (p.x_end - p.x01), p.x_end, 40) for p in ps])
    x2 = np.array([p.x_end for p in P])
    kw = dict(solver=Solver("dopri5", rtol=1e-8))
    o = StrokeOptions(hold=0.2, latch=1.2e-3)
    full = simulate_strokes(P, x1, x2, "extend", options=o, **kw)
    cut = simulate_strokes(P, x1, x2, "extend", options=o.but(turn_back=1e-6), **kw)
    ok_full = full.reached & (full.rebound < 1e-6)
    ok_cut = cut.reached & (cut.rebound < 1e-6)
    assert np.array_equal(ok_full, ok_cut) and ok_full.any() and (~ok_full).any()
    assert np.array_equal(full.metrics[ok_full], cut.metrics[ok_full], equal_nan=True)
    assert np.array_equal(full.y_end[ok_full], cut.y_end[ok_full])
    turned = ~ok_full
    assert not cut.reached[turned].any() and np.all(cut.rebound[turned] >= 1e-6)
    assert np.all(cut.stroke_time[turned] < 5.0)
    assert np.all(cut.stroke_time[turned & ~full.reached] < full.stroke_time[turned & ~full.reached])


@pytest.mark.parametrize("bad", [-1e-3, 2.0, float("nan"), True, "1e-6"])
def test_turn_back_refuses_what_is_not_a_distance(bad):
    p = CylinderParams()
    with pytest.raises(ParameterError, match="turn_back"):
        simulate_strokes(p, 0.15, p.x_end, solver=Solver("dopri5"), options=StrokeOptions(turn_back=bad))


def test_turn_back_is_refused_by_the_fixed_step_kernel_by_name():
    p = CylinderParams()
    with pytest.raises(ParameterError, match="turn_back is a feature of the adaptive methods"):
        simulate_strokes(p, 0.15, p.x_end, options=StrokeOptions(turn_back=1e-6))


@pytest.mark.parametrize("params,direction", [(CylinderParams().replace(tau_on=0.004, tau_off=0.006, m=60.0), "extend"),
                                              (CylinderParams().replace(tau_on=0.004, tau_off=0.006, P=-300.0),
                                               "retract"),
                                              (REAL, "extend"), (REAL, "retract")],
                         ids=["dead-time valve", "dead-time valve retract, a load", "every effect",
                              "every effect retract"])
def test_a_hold_for_its_impacts_only_ends_pinned_with_the_same_metrics(params, direction):
    """impacts_only: the hold ends once the piston is pinned on its stop.  Braking starts from no
    braking to just short of the cliff, hard hits that bounce included, and strokes that turn
    back: every metric (impacts, largest impact, rebound, travel back, the window) is the full
    hold's bit for bit; the end state and the air are nan where it ended early (what it saves is
    benchmarks/bench_table.py's)."""
    lo, hi = (params.x_start, params.x_end) if direction == "extend" else (params.x_end, params.x_start)
    x1 = lo + (hi - lo) * np.linspace(0.7, 1.0, 30)
    x2 = np.full(x1.shape, hi)
    plist = [params.replace() for _ in x1]
    kw = dict(solver=Solver("dopri5", rtol=1e-8))
    o = StrokeOptions(hold=0.5, latch=1.2e-3)
    full = simulate_strokes(plist, x1, x2, direction, options=o, **kw)
    cut = simulate_strokes(plist, x1, x2, direction, options=o.but(impacts_only=True), **kw)
    assert full.reached.sum() >= 8 and np.any(full.impacts > 1)
    np.testing.assert_array_equal(full.metrics, cut.metrics)
    ended = np.isnan(cut.y_end[:, 4])
    assert ended[full.reached].sum() >= 0.8 * full.reached.sum()          # most holds end pinned
    assert not ended[~full.reached].any()                                  # no hold: nothing to cut
    np.testing.assert_array_equal(cut.y_end[~ended], full.y_end[~ended])
    assert np.all(np.isnan(cut.air[ended]))


def test_impacts_only_is_refused_where_it_is_not_a_flag_or_not_the_kernels():
    p = CylinderParams()
    with pytest.raises(ParameterError, match="impacts_only must be True or False"):
        simulate_strokes(p, 0.15, p.x_end, solver=Solver("dopri5"), options=StrokeOptions(impacts_only="yes"))
    with pytest.raises(ParameterError, match="impacts_only is a feature of the adaptive methods"):
        simulate_strokes(p, 0.15, p.x_end, options=StrokeOptions(impacts_only=True))


DEAD = CylinderParams().replace(tau_on=0.004, tau_off=0.006)


@pytest.mark.parametrize("params,direction,latch", [
    (CylinderParams(), "extend", 1.2e-3), (DEAD, "extend", 1.2e-3), (CylinderParams().replace(alpha=30.0, Tw=300.0),
                                                                     "extend", 1.2e-3),
    (DEAD, "retract", 1.2e-3), (DEAD.replace(valve=1), "extend", 1.2e-3), (DEAD.replace(valve=1), "retract", 1.2e-3),
    (DEAD.replace(valve=2, t_open=0.008), "extend", 1.2e-3), (DEAD.replace(valve=3, t_open=0.006), "retract", 1.2e-3),
    # a latch longer than the dead time: the positioning edge is queued in the valve while the
    # piston already rests on its stop (nothing may be held until the valve is at rest)
    (DEAD, "extend", 8e-3), (DEAD, "retract", 8e-3)],
    ids=["paper", "dead-time valve", "wall heat", "retract", "5/2", "5/2 retract", "5/3 closed centre",
         "5/3 exhaust centre retract", "latch past the dead time", "latch past the dead time retract"])
def test_a_chamber_held_at_its_reservoir_in_the_hold_changes_nothing_but_the_flips(params, direction, latch):
    """In the hold a chamber within EQUILIBRIUM of its reservoir, the piston pressed on its stop,
    is held at the reservoir's pressure (plant._adaptive.hold_chambers) instead of being stepped
    through the stiff balance there.  Against the hold without it: the stroke bit for bit, the
    same impacts after the arrival, the same rebound and travel back; the state the hold leaves
    within 1e-5 in pressure, the supply air within 1e-4; the next stroke from it within 5e-5 m/s.
    What differs is the explicit step's flips about the reservoir: air drawn in from the
    atmosphere into a chamber that only vents, warming it (never more than without the hold)."""
    from plant import _kernels as K
    from plant.simulate import AdaptiveTuning, _simulate_adaptive
    plist, x1, x2, kw = _hard_to_soft(params, direction, latch)
    held = _simulate_adaptive(plist, x1, x2, direction, **kw)
    free = _simulate_adaptive(plist, x1, x2, direction, tuning=AdaptiveTuning(hold_held=False), **kw)
    assert held.reached.all()
    for m in (K.M_REACHED, K.M_VFINAL, K.M_TEND, K.M_TBRAKE, K.M_STEPS, K.M_EVENTS):
        np.testing.assert_array_equal(held.metrics[:, m], free.metrics[:, m])
    np.testing.assert_array_equal(held.impacts, free.impacts)
    np.testing.assert_allclose(held.max_impact, free.max_impact, rtol=1e-6)
    np.testing.assert_allclose(held.travel_back, free.travel_back, atol=1e-7)
    np.testing.assert_allclose(held.y_end[:, 4], free.y_end[:, 4], atol=1e-9)
    np.testing.assert_allclose(held.y_end[:, [0, 2]], free.y_end[:, [0, 2]], rtol=1e-5)
    np.testing.assert_allclose(held.air[:, 0], free.air[:, 0], rtol=1e-4)             # supply air
    assert np.all(held.air[:, 3] <= free.air[:, 3] + 1e-12)                             # drawn from outside
    assert np.all(np.abs(held.y_end[:, 3] - free.y_end[:, 3]) < 1.5)                     # T2 [K]
    back = "retract" if direction == "extend" else "extend"        # the next stroke, from the held state
    rx1 = np.full(x1.shape, params.x01 + 0.08 if back == "retract" else params.x_end - 0.07)
    rx2 = np.full(x1.shape, params.x_start if back == "retract" else params.x_end)
    nxt = dict(kw, options=kw["options"].but(hold=0.0))
    a = _simulate_adaptive(plist, rx1, rx2, back, **dict(nxt, y0=held.y_end))
    b = _simulate_adaptive(plist, rx1, rx2, back, **dict(nxt, y0=free.y_end))
    assert a.reached.all() and b.reached.all()
    np.testing.assert_allclose(a.final_velocity, b.final_velocity, atol=5e-5)


@pytest.mark.parametrize("params", [CylinderParams(), CylinderParams().replace(tau_on=0.004, tau_off=0.006),
                                    CylinderParams().replace(valve=3, tau_on=0.003, t_open=0.006, F0=150.0,
                                                             fc=200e-6, Fs_ratio=1.4, cv=300.0),
                                    REAL], ids=["paper", "dead times", "5/3 with friction", "every effect"])
@pytest.mark.parametrize("opts", [dict(), dict(hold=0.4, latch=1.2e-3), dict(hold=0.4, latch=1.2e-3, impacts_only=True),
                                  dict(turn_back=1e-6), dict(hold=0.3, turn_back=1e-6, impacts_only=True)],
                         ids=["stroke", "hold", "impacts only", "turn back", "all"])
def test_strokes_sharing_their_start_are_the_same_bits_as_alone(params, opts):
    """Strokes of one cylinder from one start state run as a group (the leader steps on, the
    others take its state where their surfaces part): every metric and end state is the same
    bits as each stroke run alone, braking from behind the start to past the end, across the
    cliff, to x2 short of the end, from rest and from a state a stroke and its hold left, with
    two cylinders and duplicates interleaved."""
    from plant.simulate import AdaptiveTuning, _simulate_adaptive, _stroke_groups
    rng = np.random.default_rng(3)
    other = params.replace(m=params.m * 1.07)
    lo, hi = params.x01 + 1e-3, params.x_end - 1e-3
    x1 = np.concatenate([rng.uniform(lo, hi, 6), rng.uniform(lo + 0.85 * (hi - lo), hi, 12), [hi, hi]])
    x2 = np.where(rng.random(x1.size) < 0.6, params.x_end, np.minimum(x1 + rng.uniform(0, 0.03, x1.size), params.x_end))
    P = [params if i % 3 else other for i in range(x1.size)]
    kw = dict(solver=Solver("dopri5", rtol=1e-8, chunk=7),
              options=StrokeOptions(**({"hold": 0.0, "latch": 0.0} | opts)))
    for direction, y0 in (("extend", None), ("retract", None), ("retract", "cycle")):
        a, b = (x1, x2) if direction == "extend" else (params.L - x1, params.L - x2)
        if y0 == "cycle":
            first = simulate_strokes(params, hi - 0.02, params.x_end, "extend", solver=Solver("dopri5"),
                                     options=StrokeOptions(hold=0.3))
            y0 = np.repeat(first.y_end, x1.size, axis=0)
            assert np.all(np.isfinite(y0))
        alone = _simulate_adaptive(P, a, b, direction, y0=y0, tuning=AdaptiveTuning(share=False), **kw)
        grouped = _simulate_adaptive(P, a, b, direction, y0=y0, tuning=AdaptiveTuning(share=True), **kw)
        assert np.array_equal(alone.metrics, grouped.metrics, equal_nan=True)
        assert np.array_equal(alone.y_end, grouped.y_end, equal_nan=True)
        gstart, gidx = _stroke_groups(P, alone.y0, np.zeros(x1.size), a, 1.0 if direction == "extend" else -1.0, True)
        assert len(gstart) == 3 and sorted(gidx) == list(range(x1.size))      # two cylinders: two groups
    assert alone.reached.any() and (~(alone.reached & (alone.rebound < 1e-6))).any()   # both sides of the cliff


def test_stroke_groups_lead_with_the_latest_switching():
    """The group's leader is the stroke that switches last in its direction (the others part
    from it one by one); groups by value: equal parameter sets in distinct objects are one."""
    from plant.simulate import _stroke_groups
    p = CylinderParams()
    P = [p, p.replace(m=p.m), p.replace(m=60.0), p]
    y0 = np.zeros((4, 10))
    gs, gi = _stroke_groups(P, y0, np.zeros(4), np.array([0.30, 0.36, 0.33, 0.35]), 1.0, True)
    assert gs.tolist() == [0, 3, 4] and gi.tolist() == [1, 0, 3, 2]
    gs, gi = _stroke_groups(P, y0, np.zeros(4), np.array([0.30, 0.36, 0.33, 0.35]), -1.0, True)
    assert gi.tolist()[:3] == [0, 1, 3]
    gs, gi = _stroke_groups(P, y0, np.zeros(4), np.zeros(4), 1.0, False)
    assert gs.tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("params", [CylinderParams().replace(tau_on=0.004, tau_off=0.006), REAL],
                         ids=["dead times", "every effect"])
def test_options_per_stroke_are_the_same_bits_as_batches_of_one_option(params):
    """hold, latch, turn_back and impacts_only one a stroke (a proof point's state stroke, its
    strokes on time and late and its stroke near the cliff in one batch, sharing their start):
    each stroke the same bits as in a batch of its own options alone, strokes that share their
    braking start (and so their whole stroke) among them."""
    rng = np.random.default_rng(8)
    lo, hi = params.x01 + 0.8 * (params.x_end - params.x01), params.x_end - 1e-3
    opts = [dict(hold=0.3, latch=1.2e-3, turn_back=0.0, impacts_only=False),
            dict(hold=0.5, latch=1.2e-3, turn_back=0.0, impacts_only=True),
            dict(hold=0.5, latch=0.0, turn_back=0.0, impacts_only=False),
            dict(hold=0.0, latch=0.0, turn_back=1e-6, impacts_only=False)]
    x1 = np.repeat(rng.uniform(lo, hi, 6), len(opts))      # each braking start with every option
    which = np.arange(24) % len(opts)
    P = [params if i % 8 < 4 else params.replace(m=params.m * 1.1) for i in range(24)]
    per = {key: np.array([opts[w][key] for w in which]) for key in opts[0]}
    mixed = simulate_strokes(P, x1, params.x_end, "extend", solver=Solver("dopri5", rtol=1e-8),
                             options=StrokeOptions(**per))
    for w, o in enumerate(opts):
        rows = np.flatnonzero(which == w)
        alone = simulate_strokes([P[i] for i in rows], x1[rows], params.x_end, "extend",
                                 solver=Solver("dopri5", rtol=1e-8), options=StrokeOptions(**o))
        assert np.array_equal(mixed.metrics[rows], alone.metrics, equal_nan=True), o
        assert np.array_equal(mixed.y_end[rows], alone.y_end, equal_nan=True), o
    turned = ~(mixed.reached | (mixed.rebound < 1e-6))
    assert turned[which == 3].any() and mixed.reached[which == 0].any()   # both sides of the cliff


@pytest.mark.parametrize("kw,match", [(dict(hold=[0.1, -1.0]), "hold after the arrival"),
                                      (dict(hold=[0.1, 0.2, 0.3]), "one for each of the 2 strokes|feature of the "
                                                                   "adaptive methods"),
                                      (dict(turn_back=[0.0, 2.0]), "turn_back must be a distance"),
                                      (dict(impacts_only=[1, 0]), "impacts_only per stroke must be True or False"),
                                      (dict(latch=["a", "b"]), "latch per stroke must be numbers"),
                                      (dict(hold=[[0.1], [0.2]]), "hold per stroke"),
                                      (dict(hold=[]), "hold takes one value or one for each of the 2 strokes, got 0"),
                                      (dict(hold=True), "hold after the arrival"),
                                      (dict(latch=True), "latch delay")])
@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_options_per_stroke_refuse_what_one_option_refuses(kw, match, method):
    with pytest.raises(ParameterError, match=match):
        simulate_strokes(CylinderParams(), [0.36, 0.37], 0.39, "extend", solver=Solver(method),
                         options=StrokeOptions(**kw))


@pytest.mark.parametrize("kw", [dict(hold=np.float32(0.1)), dict(hold=np.int64(0)), dict(hold=np.array(0.05)),
                                dict(latch=np.float32(0.001)), dict(turn_back=np.float32(0.001)),
                                dict(impacts_only=np.array(True)), dict(impacts_only=np.bool_(False))])
def test_a_numpy_scalar_is_one_value(kw):
    """A numpy scalar or a 0-d array is the one value it holds (was refused as not a number)."""
    b = simulate_strokes(CylinderParams(), [0.375, 0.38], 0.39, "extend", solver=Solver("dopri5"),
                         options=StrokeOptions(**kw))
    assert b.reached.all()          # braking after the cliff (371.7 mm): both arrive


def test_the_fixed_step_kernel_takes_one_option_for_the_batch():
    p = CylinderParams()
    one = simulate_strokes(p, [0.36, 0.37], 0.39, "extend", options=StrokeOptions(hold=[0.2, 0.2]))
    assert np.array_equal(one.metrics, simulate_strokes(p, [0.36, 0.37], 0.39, "extend",
                                                        options=StrokeOptions(hold=0.2)).metrics)
    with pytest.raises(ParameterError, match="hold per stroke is a feature of the adaptive methods"):
        simulate_strokes(p, [0.36, 0.37], 0.39, "extend", options=StrokeOptions(hold=[0.2, 0.3]))
    with pytest.raises(ParameterError, match="hold takes one value or one for each of the 2 strokes, got 3"):
        simulate_strokes(p, [0.36, 0.37], 0.39, "extend", options=StrokeOptions(hold=[0.2, 0.2, 0.2]))


def _near_cliff(n, direction, seed):
    """n distinct cylinders of the default table range braking 0.05-3 mm late of their own
    cliff to the end of the stroke (benchmarks/bench_simulate.py --near-cliff's strokes)."""
    from tools import cliff
    rng = np.random.default_rng(seed)
    cyl = [CylinderParams(L=float(L), m=float(m), pm=float(pm))
           for L, m, pm in zip(rng.uniform(0.3, 0.5, n), rng.uniform(250, 350, n), rng.uniform(0.4e6, 0.7e6, n))]

    def search(P, X1, X2, d, Y0, opts, k):
        return simulate_strokes(P, X1, X2, d, solver=Solver("dopri5", rtol=1e-9),
                                options=opts.but(turn_back=0.0, impacts_only=False), y0=Y0)

    d = cliff.Braking(cyl, direction)
    c = cliff.search(d, cliff.Strokes(search), target_velocity=0.03, resolution=1e-5, target=False)
    return cyl, d.x1(c.u_crit - rng.uniform(0.05e-3, 3e-3, n)), np.full(n, d.far)


@pytest.mark.slow
@pytest.mark.parametrize("direction", ["extend", "retract"])
def test_a_chamber_held_at_its_balance_in_the_stroke_keeps_the_stroke_as_solve_ivp_has_it(direction):
    """A filling chamber at the supply while the piston leaves its stop is held at the pressure
    where its line passes what the motion calls for (plant._adaptive.stroke_held), instead of
    being stepped at ~0.1 ms through the stiff balance there.  Near the cliff, where the final
    velocity magnifies every error, at rtol 1e-7: the held and the stepped stroke each within
    2e-6 m/s of solve_ivp at rtol 1e-11 (their largest errors here are 3-7e-7) and within 1 us of its
    arrival, the air's mass balance closing to 1e-6 on each, the supply air within 1e-4 of each
    other (the stepped one's flips about the supply draw and return air); and the held one takes
    fewer steps."""
    from plant import _kernels as K
    from plant.simulate import AdaptiveTuning, _simulate_adaptive
    cyl, x1, x2 = _near_cliff(4, direction, 5)
    ref = [reference_stroke(c, a, b, direction, rtol=1e-11) for c, a, b in zip(cyl, x1, x2)]
    kw = dict(solver=Solver("dopri5", rtol=1e-7), options=StrokeOptions())
    held = _simulate_adaptive(cyl, x1, x2, direction, **kw)
    free = _simulate_adaptive(cyl, x1, x2, direction, tuning=AdaptiveTuning(stroke_held=False), **kw)
    assert held.reached.all() and free.reached.all() and all(r["reached"] for r in ref)
    for b in (held, free):
        np.testing.assert_allclose(b.final_velocity, [r["final_velocity"] for r in ref], atol=2e-6, rtol=0)
        np.testing.assert_allclose(b.stroke_time, [r["stroke_time"] for r in ref], atol=1e-6, rtol=0)
    for b in (held, free):          # the air's mass balance closes on either
        for j, c in enumerate(cyl):
            r = b[j]
            net = r.air_supply - r.air_returned - r.air_vented + r.air_drawn
            np.testing.assert_allclose(sum(chamber_masses(b.y_end[j], c)) - sum(chamber_masses(b.y0[j], c)), net,
                                       rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(held.air[:, 0], free.air[:, 0], rtol=1e-4)
    steps, stepped = held.metrics[:, K.M_STEPS], free.metrics[:, K.M_STEPS]
    assert np.all(steps <= stepped) and np.any(steps < 0.8 * stepped)        # 146-185 against 241-507


@pytest.mark.parametrize("params", [CylinderParams().replace(alpha=30.0, Tw=300.0, cv=300.0), REAL],
                         ids=["wall heat", "every effect"])
def test_no_chamber_is_held_in_the_stroke_with_wall_heat(params):
    """With wall heat the stroke steps every chamber (a held chamber there moved a stroke's
    arrival by 1-2 us against solve_ivp with every effect on, more than the test above allows):
    the same bits with and without the stroke's hold."""
    from plant.simulate import AdaptiveTuning, _simulate_adaptive
    x1 = np.array([0.33, 0.36])
    x2 = np.full(2, 0.385)
    kw = dict(solver=Solver("dopri5", rtol=1e-7), options=StrokeOptions(hold=0.2))
    a = _simulate_adaptive(params, x1, x2, "extend", **kw)
    b = _simulate_adaptive(params, x1, x2, "extend", tuning=AdaptiveTuning(stroke_held=False), **kw)
    np.testing.assert_array_equal(a.metrics, b.metrics)
    np.testing.assert_array_equal(a.y_end, b.y_end)


@pytest.mark.slow
@pytest.mark.parametrize("rtol", [1e-7, 1e-9])
def test_the_strokes_hold_ends_at_the_braking_start_so_turn_backs_arrive_on_time(rtol):
    """A review found the stroke's held chamber biasing strokes that brake just past their cliff,
    turn back and come again: the held kernel arrived early by up to 6.8 us at rtol 1e-7 and
    0.7 us at 1e-9 (a bias that did not shrink with rtol), and the pressure it set was not in the
    air's accounts (up to 6e-5 of the net air).  Now a chamber is held only before the braking
    starts (where the filling chamber sits at the supply as the piston leaves its stop) and the
    air it takes is booked: turn-back retracts 0.3 mm past the cliff and extends 20 mm late of
    it, on five cylinders (one with friction and a dead-time valve), arrive within 1 us of
    solve_ivp at rtol 1e-11 (the stepped kernel's
    figure) and the mass balance closes to 1e-6."""
    from plant.simulate import AdaptiveTuning, _simulate_adaptive
    from tools import cliff
    base = CylinderParams()
    cyl = [base, base.replace(L=1.2), base.replace(pm=0.3e6), base.replace(P=2500.0),
           # a plant unlike the paper's: seal friction and a valve with dead times and a moving spool
           base.replace(F0=150.0, fc=200e-6, Fs_ratio=1.4, tau_on=0.012, tau_off=0.018, t_open=0.004)]

    def search(P, X1, X2, d, Y0, opts, k):
        return simulate_strokes(P, X1, X2, d, solver=Solver("dopri5", rtol=1e-9),
                                options=opts.but(turn_back=0.0, impacts_only=False), y0=Y0)

    for direction, late in (("retract", -0.3e-3), ("extend", 20e-3)):
        d = cliff.Braking(cyl, direction)
        c = cliff.search(d, cliff.Strokes(search), target_velocity=0.03, resolution=1e-5, target=False)
        x1, x2 = d.x1(c.u_crit - late), np.full(len(cyl), d.far)
        ref = [reference_stroke(p, a, b, direction, rtol=1e-11) for p, a, b in zip(cyl, x1, x2)]
        kw = dict(solver=Solver("dopri5", rtol=rtol), options=StrokeOptions())
        held = _simulate_adaptive(cyl, x1, x2, direction, **kw)
        free = _simulate_adaptive(cyl, x1, x2, direction, tuning=AdaptiveTuning(stroke_held=False), **kw)
        assert held.reached.all() and all(r["reached"] for r in ref)
        if direction == "retract":
            assert all(r["rebound"] > 0.0 for r in ref)            # they do turn back
        t_ref = np.array([r["stroke_time"] for r in ref])
        assert np.all(np.abs(held.stroke_time - t_ref) < 1e-6), held.stroke_time - t_ref
        assert np.all(np.abs(held.stroke_time - t_ref) <= np.abs(free.stroke_time - t_ref) + 0.5e-6)
        for j, p in enumerate(cyl):
            r = held[j]
            net = r.air_supply - r.air_returned - r.air_vented + r.air_drawn
            np.testing.assert_allclose(sum(chamber_masses(held.y_end[j], p)) - sum(chamber_masses(held.y0[j], p)),
                                       net, rtol=1e-6, atol=1e-9)
