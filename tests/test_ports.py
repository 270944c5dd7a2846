"""The independent-port topology (valve 4: a 2/2 valve per chamber and reservoir, an optional
cross-over) and switching programs (plant.program), held against the solve_ivp reference, the
air mass balance, and the 4/2 they must reproduce."""
import math

import numpy as np
import pytest

from dbc.errors import ParameterError
from dbc.valves import PORT_BITS, port_name, port_state, port_valves
from plant import CylinderParams, SampledController, StrokeOptions, initial_state
from plant import valve as VALVE
from plant.layout import MAI, MSI, MSO, MVE, P1, P2, T1, T2, X
from plant.model import chamber_masses, rhs
from plant.program import (Program, four_two, mirror_state, ports_program, simulate_program,
                           simulate_program_cycle, template)
from plant.reference import reference_program
from plant.simulate import simulate_cycle, simulate_strokes

PORTS = CylinderParams(valve=4)
CROSS = CylinderParams(valve=4, fx=8e-6)
#: let chamber 2's air over into chamber 1 first, then the cutoff
CROSS_CUTOFF = ports_program("extend", ["CCX", "SE", "CE", "CC"], "CE", brake=3, name="crossover-cutoff")


def test_state_names_round_trip_and_refuse_a_short_circuit():
    for name, code in (("SE", 9), ("ES", 6), ("CE", 8), ("EC", 2), ("CC", 0), ("CCX", 16), ("SC", 1)):
        assert port_state(name) == code and port_name(code) == name
        assert port_state(name.lower()) == code
    assert port_valves(port_state("SE")) == (True, False, False, True, False)
    assert mirror_state(port_state("SE")) == port_state("ES")
    assert mirror_state(port_state("CEX")) == port_state("ECX")
    for bad in ("BE", "S", "SEE", "SEY", "", 32, -1, 3.0, None):
        with pytest.raises(ParameterError):
            port_state(bad)
    with pytest.raises(ParameterError, match="supply and the exhaust at once"):
        port_state(PORT_BITS["S1"] | PORT_BITS["E1"])


def test_parameters_refused_by_name():
    with pytest.raises(ParameterError, match="t_open"):
        CylinderParams(valve=4, t_open=0.005).validate()
    for name in ("fe1", "fx", "Cx"):
        with pytest.raises(ParameterError, match=name):
            CylinderParams(valve=4, **{name: -1e-6}).validate()
    with pytest.raises(ParameterError, match="cross-over"):
        simulate_program(PORTS, template("crossover"), [0.05, 0.25])
    with pytest.raises(ParameterError, match="valve 2/2"):
        simulate_program(CylinderParams(), template("cutoff"), [0.25, 0.364])
    with pytest.raises(ParameterError, match="directional valve"):
        simulate_program(PORTS, four_two("extend"), [0.355, 0.385])
    with pytest.raises(ParameterError, match="2 coordinates"):
        simulate_program(PORTS, template("cutoff"), [0.25])
    with pytest.raises(ParameterError, match="order of travel"):
        simulate_program(PORTS, template("cutoff"), [0.30, 0.25])
    with pytest.raises(ParameterError, match="outside the stroke"):
        simulate_program(PORTS, template("cutoff"), [0.25, 0.5])
    with pytest.raises(ParameterError, match="compensate: on a directional valve .* three phases"):
        simulate_program(CylinderParams(), Program("extend", (0.0, 1.0), 0.0), [0.3],
                         controller=SampledController(1e-3, 2e-4, compensate=True))
    with pytest.raises(ParameterError, match="unknown program template"):
        template("nope")
    with pytest.raises(ParameterError, match="supply and the exhaust"):
        ports_program("extend", ["SE", 3], "CE")
    with pytest.raises(ParameterError, match="brake"):
        Program("extend", (0.0, 1.0), 0.0, brake=2)
    with pytest.raises(ParameterError, match="valve0"):
        simulate_program(PORTS, template("cutoff"), [0.25, 0.364], valve0=0.5,
                         controller=SampledController(1e-3))


def test_closed_chamber_keeps_its_air_exactly():
    """With a chamber closed its mass derivative is exactly 0: d(pV/RT)/dt from the right-hand
    side, at any state; and over a whole stroke expanding on trapped air alone."""
    y = initial_state(PORTS, "extend")
    y[P1], y[T1], y[P2], y[T2], y[X] = 0.45e6, 300.0, 0.2e6, 280.0, 0.2
    y[5] = 0.4
    for code in ("CE", "CS", "CC", "EC", "SC"):
        d = rhs(y, float(port_state(code)), PORTS)
        for i, (p, T, vol, dvol) in enumerate(((P1, T1, PORTS.F1 * (PORTS.x01 + y[X]), PORTS.F1 * y[5]),
                                               (P2, T2, PORTS.F2 * (PORTS.L + PORTS.x02 - y[X]), -PORTS.F2 * y[5]))):
            dm = (d[p] * vol + y[p] * dvol) / (PORTS.R * y[T]) - y[p] * vol * d[T] / (PORTS.R * y[T] ** 2)
            closed = port_name(port_state(code))[i] == "C"
            if closed:
                assert abs(dm) <= 1e-12 * y[p] * vol / (PORTS.R * y[T]), code
            else:
                assert abs(dm) > 1e-6
    # a stroke on the air trapped in chamber 1 at the supply pressure: chamber 1's mass stays
    y0 = initial_state(PORTS, "extend")
    y0[P1] = PORTS.pm
    prog = ports_program("extend", ["CE"], "CE", brake=0)
    r = simulate_program(PORTS, prog, np.zeros(0), y0=y0)[0]
    m1_0, _ = chamber_masses(y0, PORTS)
    m1_1, _ = chamber_masses(r.final_state, PORTS)
    assert r.final_state[X] > y0[X] + 0.01          # it moved on the expanding air
    assert abs(m1_1 - m1_0) <= 1e-9 * m1_0
    assert r.final_state[MSI] == 0.0


@pytest.mark.parametrize("params,program,coords", [
    (PORTS, template("cutoff"), [0.25, 0.3644]),
    (PORTS, template("cutoff", "retract"), [0.2, 0.08]),
    (PORTS, template("cutoff-counter"), [0.22, 0.33, 0.36]),
    (CROSS, CROSS_CUTOFF, [0.03, 0.24, 0.3644]),
    (CylinderParams(valve=4, C1=2.8e-8, C2=2.6e-8, b1=0.3, b2=0.3, Ce1=4e-8, Ce2=4e-8, Cx=1e-8),
     CROSS_CUTOFF, [0.03, 0.22, 0.3675]),
    (CylinderParams(valve=4, fe1=20e-6, fe2=20e-6, tau_on=0.012, tau_off=0.006), template("cutoff"), [0.25, 0.36]),
])
def test_programs_agree_with_the_solve_ivp_reference(params, program, coords):
    """Each new valve state (closed chamber, cross-over, separate exhaust valves, ISO lines, dead
    times per valve) against scipy's DOP853 at rtol 1e-10, and the air mass balance closes."""
    b = simulate_program(params, program, coords, solver=__import__("plant").Solver(h=2.5e-5))[0]
    ref = reference_program(params, program, coords, rtol=1e-10)
    assert b.reached and ref["reached"]
    assert abs(b.final_velocity - ref["final_velocity"]) < 2e-5, (b.final_velocity, ref["final_velocity"])
    assert abs(b.stroke_time - ref["stroke_time"]) < 2e-5
    for y, y0 in ((b.final_state, initial_state(params, program.direction)), (ref["y_end"], None)):
        y0 = initial_state(params, program.direction)
        m0 = sum(chamber_masses(y0, params))
        m1 = sum(chamber_masses(y, params))
        inflow = (y[MSI] - y[MSO]) + (y[MAI] - y[MVE])
        assert abs((m1 - m0) - inflow) <= 1e-6 * max(m0, m1), (m1 - m0, inflow)
    if program.uses_crossover():
        # the cross-over moved air without a reservoir: the supply saw less than without it
        plain = simulate_program(params, template("cutoff"), coords[1:])[0]
        assert b.air_supply < plain.air_supply


def test_the_4_2_program_on_2_2_valves_gives_the_4_2s_figures():
    """The paper's three phases on the four 2/2 valves (each chamber's supply and exhaust valve of
    the line's area) are the 4/2: the same impacts, times and air, event and sampled mode."""
    p4 = CylinderParams(valve=4)
    x1 = np.array([0.340, 0.355, 0.362])
    x2 = np.array([0.385, 0.390, 0.390])
    for direction, X1, X2 in (("extend", x1, x2), ("retract", 0.4 - x1, 0.4 - x2)):
        a = simulate_strokes(CylinderParams(), X1, X2, direction, options=StrokeOptions(hold=0.3))
        b = simulate_program(p4, template("4/2", direction), np.stack([X1, X2], axis=1),
                             options=StrokeOptions(hold=0.3))
        for name in ("final_velocity", "stroke_time", "max_impact", "rebound"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(b.y_end[:, MSI], a.y_end[:, MSI], rtol=1e-12)
    ctrl = SampledController(1e-3, 2e-4, 1e-5)
    e = (0.355, 0.385)
    r = (0.045, 0.015)
    ca = simulate_cycle(CylinderParams(), e, r, cycles=2, dwell=0.3, settle=0.3, controller=ctrl, record=False)
    cb = simulate_program_cycle(p4, (template("4/2"), e), (template("4/2", "retract"), r), cycles=2, dwell=0.3,
                                settle=0.3, controller=ctrl)
    assert len(ca.strokes) == len(cb.strokes) == 4
    for sa, sb in zip(ca.strokes, cb.strokes):
        assert sb.max_impact == pytest.approx(sa.max_impact, abs=1e-12)
        assert sb.air_supply == pytest.approx(sa.air_supply, rel=1e-12)


def test_each_2_2_valve_waits_its_own_dead_time():
    q = CylinderParams(valve=4, tau_on=0.010, tau_off=0.004).to_vector()
    vs = VALVE.new_valve(float(port_state("SE")))
    VALVE.command(vs, 1.0, float(port_state("ES")), q)   # S1, E2 close (4 ms); E1, S2 open (10 ms)
    assert VALVE.update(vs, 1.0039, q) == port_state("SE")
    assert VALVE.update(vs, 1.0041, q) == port_state("CC")
    assert VALVE.update(vs, 1.0099, q) == port_state("CC")
    assert VALVE.update(vs, 1.0101, q) == port_state("ES")
    # a valve's edges keep their order: open (10 ms) then close (4 ms) 1 ms later
    vs = VALVE.new_valve(float(port_state("CE")))
    VALVE.command(vs, 0.0, float(port_state("SE")), q)
    VALVE.command(vs, 0.001, float(port_state("CE")), q)
    assert VALVE.update(vs, 0.0099, q) == port_state("CE")
    assert VALVE.update(vs, 0.0101, q) == port_state("CE")   # opened and closed at 10 ms: never open after
    assert VALVE.next_break(vs, 0.0101) == math.inf


def test_program_cycle_sampled_and_event_agree():
    """The same cutoff program cycle under a 0.1 ms scan without latency and in the event mode:
    impacts within 2 mm/s, air within 0.5 %."""
    e = (template("cutoff"), [0.25, 0.3640])
    r = (template("cutoff", "retract"), [0.2, 0.045])
    ev = simulate_program_cycle(PORTS, e, r, cycles=1, dwell=0.3, settle=0.3)
    sa = simulate_program_cycle(PORTS, e, r, cycles=1, dwell=0.3, settle=0.3,
                                controller=SampledController(1e-4))
    assert len(ev.strokes) == len(sa.strokes) == 2
    for a, b in zip(ev.strokes, sa.strokes):
        assert a.reached and b.reached
        assert abs(a.max_impact - b.max_impact) < 2e-3
        assert b.air_supply == pytest.approx(a.air_supply, rel=5e-3)


def test_review_refusals():
    """What a review found silently ignored or answered by a Python exception (helper-12)."""
    for kw, name in ((dict(valve=0, fe1=1e-6), "fe1"), (dict(valve=4, Ce1=1e-8), "Ce1"),
                     (dict(valve=4, C1=1e-8, C2=1e-8, fe2=1e-6), "fe2"), (dict(valve=4, fx=1e-6, Cx=1e-8), "one law"),
                     (dict(valve=4, fx=1.0), "fx"), (dict(valve=4, C1=1e-8, Ce1=1.0), "Ce1")):
        with pytest.raises(ParameterError, match=name):
            CylinderParams(**kw).validate()
    with pytest.raises(ParameterError, match="direction"):
        template("cutoff", "sideways")
    for states, match in ((("SE", "CE"), "a number"), ((float("nan"), 9.0), "a number"),
                          ((float("inf"), 9.0), "a number"), ((8.5, 9.0), "whole code")):
        with pytest.raises(ParameterError, match=match):
            Program("extend", states, 8.0, 1, True)
    with pytest.raises(ParameterError, match="valve0"):
        simulate_program(PORTS, template("cutoff"), [0.25, 0.364], valve0=True, controller=SampledController(1e-3))


def _braking_sweep(params, name, direction):
    """Strokes of template ``name`` whose braking coordinate runs from far before the stop to
    just short of it (hard hits, soft arrivals, strokes that stall and turn back); every other
    coordinate a fifth of the travel before it, a braking end 0.75 mm before the stop."""
    prog = template(name, direction)
    ext = direction == "extend"
    lo, hi = (params.x_start, params.x_end) if ext else (params.x_end, params.x_start)
    sgn = 1.0 if ext else -1.0
    xb = hi - sgn * np.linspace(0.08, 0.002, 24)
    cols = [xb - sgn * 0.2 * abs(hi - lo)] * (prog.brake - 1) + [xb]
    if prog.ncoords > prog.brake:
        cols.append(np.full(xb.shape, hi - sgn * 0.75e-3))
    return [params] * len(xb), prog, np.stack(cols, axis=1)


@pytest.mark.parametrize("params,name,direction", [
    (PORTS, "cutoff-creep", "extend"), (PORTS, "cutoff", "extend"), (PORTS, "4/2", "retract"),
    (PORTS.replace(tau_on=0.004, tau_off=0.006, m=300.0), "cutoff-creep", "extend"),
    (PORTS.replace(alpha=30.0, Tw=300.0), "cutoff-creep", "extend"),
    (PORTS.replace(fe1=20e-6, fe2=20e-6, P=-300.0), "4/2", "retract")],
    ids=["cutoff-creep", "cutoff", "4/2 on the ports, retract", "dead times", "wall heat",
         "exhaust valves, a load that pulls"])
def test_a_ports_hold_holds_its_open_chambers_and_ends_pinned(params, name, direction):
    """The hold after a program's arrival on the independent ports: a chamber open to its
    reservoir is held there once within EQUILIBRIUM of it (plant._adaptive.hold_chambers, as a
    directional valve's), and an impacts_only hold ends once the piston is pinned, a closed
    chamber's pressure bounded by its temperature's way to the wall's (plant._adaptive.pinned).
    Against the hold that steps every chamber through the stiff balance at its reservoir (the
    kernel before, whose stroke is unchanged): the stroke bit for bit, the same impacts, rebound and travel back, the state it leaves within
    1e-5 in pressure and the supply air within 1e-4 (each hold took ~30 ms a stroke before, 60x
    a directional valve's); impacts_only gives the full hold's metrics bit for bit."""
    from plant import Solver, _kernels as K
    from plant.simulate import AdaptiveTuning, _simulate_program
    plist, prog, C = _braking_sweep(params, name, direction)
    kw = dict(solver=Solver("dopri5", rtol=1e-8), y0=None, controller=None, valve0=None, progress=None)
    o = StrokeOptions(hold=0.5, latch=1.2e-3)
    held = _simulate_program(plist, prog, C, options=o, **kw)
    free = _simulate_program(plist, prog, C, options=o, tuning=AdaptiveTuning(share=False, hold_held=False), **kw)
    assert held.reached.sum() >= 8
    for m in (K.M_REACHED, K.M_VFINAL, K.M_TEND, K.M_TBRAKE, K.M_STEPS, K.M_EVENTS):
        np.testing.assert_array_equal(held.metrics[:, m], free.metrics[:, m])
    np.testing.assert_array_equal(held.impacts, free.impacts)
    np.testing.assert_allclose(held.max_impact, free.max_impact, rtol=1e-6)
    np.testing.assert_allclose(held.travel_back, free.travel_back, atol=1e-7)
    np.testing.assert_allclose(held.y_end[:, X], free.y_end[:, X], atol=1e-9)
    np.testing.assert_allclose(held.y_end[:, [P1, P2]], free.y_end[:, [P1, P2]], rtol=1e-5)
    np.testing.assert_allclose(held.air[:, 0], free.air[:, 0], rtol=1e-4)
    cut = _simulate_program(plist, prog, C, options=o.but(impacts_only=True), **kw)
    np.testing.assert_array_equal(cut.metrics, held.metrics)
    ended = np.isnan(cut.y_end[:, X])
    assert ended[held.reached].sum() >= 0.5 * held.reached.sum()        # most holds end pinned
    assert not ended[~held.reached].any()
    np.testing.assert_array_equal(cut.y_end[~ended], held.y_end[~ended])


def test_a_hold_with_the_crossover_open_is_not_held_nor_pinned():
    """A chamber of a hold with the cross-over open feeds the other one: neither is held at a
    reservoir nor is the hold cut short (the resting states are plant.model.resting's)."""
    from plant.model import resting
    q = CROSS.to_vector()
    assert not resting(float(port_state("CCX")), 0.0, q) and resting(float(port_state("CE")), 0.0, q)
    assert resting(0.0, 0.0, q) and not resting(float(port_state("CE")), 1.0, q)
    cross_hold = ports_program("extend", ["SE", "CE", "CC"], "CCX", brake=2, name="cross-hold")
    from plant import Solver
    o = StrokeOptions(hold=0.3)
    a = simulate_program(CROSS, cross_hold, [0.25, 0.3644], solver=Solver("dopri5", rtol=1e-8), options=o)
    b = simulate_program(CROSS, cross_hold, [0.25, 0.3644], solver=Solver("dopri5", rtol=1e-8),
                         options=o.but(impacts_only=True))
    assert a.reached.all()
    np.testing.assert_array_equal(a.metrics, b.metrics)
    np.testing.assert_array_equal(a.y_end, b.y_end)                     # never pinned: the whole hold
