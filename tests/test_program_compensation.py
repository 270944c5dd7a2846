"""Dead-time compensation for switching programs: the controller predicts every coordinate's
crossing of a program on the independent ports and sends a timestamped edge, in the controller
(firmware_sim.program) as in the sampled simulation (plant._sampled), decision for decision; the
valves then switch at the coordinates instead of up to a scan plus the latency late."""
from __future__ import annotations

import numpy as np
import pytest

from dbc.errors import ParameterError
from dbc.valves import port_state
from firmware_sim.compensation import Compensation
from firmware_sim.program import ControlProgram, Direction, InputImage, PhasePlan
from plant import CylinderParams, SampledController
from plant.program import ports_program, simulate_program, template

PORTS = CylinderParams(valve=4)
#: (template, extend coordinates, retract coordinates) [m]
CASES = (("cutoff", (0.25, 0.3644), (0.08, 0.03)),
         ("cutoff-push", (0.25, 0.3644, 0.388), (0.08, 0.03, 0.012)),
         ("cutoff-counter", (0.25, 0.36, 0.37), (0.12, 0.03, 0.02)))


def _plan(name, direction, coords):
    p = template(name, direction)
    d = Direction.EXTEND if direction == "extend" else Direction.RETRACT
    return p, PhasePlan(d, tuple(int(s) for s in p.states), tuple(coords), int(p.hold), p.brake, name)


@pytest.mark.parametrize("name,ext,ret", CASES, ids=[c[0] for c in CASES])
def test_the_controllers_decision_is_the_kernels_decision_for_decision(name, ext, ret):
    """Random positions, velocities, accelerations, output phases and dead times: the compiled
    copy in the sampled simulation and the controller's own program decide the same phase and
    the same edge, bit for bit."""
    from plant._sampled import _compensated_ports
    rng = np.random.default_rng(11)
    Q = PORTS.to_vector()[None, :]
    for direction, coords in (("extend", ext), ("retract", ret)):
        prog, plan = _plan(name, direction, coords)
        surf, ymap = prog.maps(Q, np.array([coords]))[:2]
        d = 0 if direction == "extend" else 1
        SURF = np.zeros((2, surf.shape[1]))
        YMAP = np.zeros((2, ymap.size))
        SURF[d], YMAP[d] = surf[0], ymap
        seen = set()
        for _ in range(4000):
            lat, ton, toff = rng.uniform(0, 1e-3), rng.choice([0.0, rng.uniform(0, 0.02)]), rng.uniform(0, 0.02)
            comp = Compensation(latency=lat, tau_on=ton, tau_off=toff, valve_type=4)
            cp = ControlProgram(None, plans={Direction.EXTEND: plan, Direction.RETRACT: plan}, compensation=comp,
                                period=1e-3)
            near = rng.choice(coords)
            x = float(near + rng.normal(0, 0.01))
            v, a = float(prog.dsign * rng.uniform(0, 0.8)), float(rng.normal(0, 40.0))
            cp._accel, cp._step_out = a, int(rng.integers(0, len(coords) + 1))
            img = InputImage(position=x, velocity=v, valid=True, kinematics_age=0.0)
            own = cp._compensated_plan(plan, img)
            ker = _compensated_ports(np.array([1.0, lat, ton, toff, 4.0]), d, SURF, YMAP, x, v, a, 1e-3,
                                     cp._step_out)
            assert (int(ker[0]), float(ker[1])) == own
            seen.add((own[0], own[1] > 0.0))
        # every phase was decided, and edges between the scans as well as at them
        assert {i for i, _ in seen} == set(range(len(coords) + 1)) and {e for _, e in seen} == {False, True}


@pytest.mark.parametrize("name,ext,ret", CASES, ids=[c[0] for c in CASES])
def test_every_coordinate_of_a_program_is_switched_at_within_the_residual(name, ext, ret):
    """Each coordinate in turn reported as the braking start (exactly where the valve changed):
    compensating, within 20 um of it at every latency over a scan and offsets of the coordinates
    across a scan's travel; at the scans, a tenth of a millimetre or more late somewhere."""
    from tools.air import COMPENSATION_RESIDUAL
    errs = {True: [], False: []}
    for direction, coords in (("extend", ext), ("retract", ret)):
        base = template(name, direction)
        for j in range(1, len(coords) + 1):         # phase j begins at coordinate j - 1
            prog = ports_program(direction, [int(s) for s in base.states], int(base.hold), brake=j, name=name)
            for dx in (0.0, 0.23e-3, 0.61e-3):
                C = np.array(coords) + prog.dsign * dx
                for comp in (True, False):
                    for lat in (0.0, 0.35e-3, 0.8e-3):
                        r = simulate_program(PORTS, prog, C, controller=SampledController(1e-3, lat, 1e-5,
                                                                                          compensate=comp))[0]
                        assert np.isfinite(r.braking_start_position), (direction, j, dx, comp, lat)
                        errs[comp].append(prog.dsign * (r.braking_start_position - C[j - 1]))
    assert max(abs(e) for e in errs[True]) < 20e-6 <= COMPENSATION_RESIDUAL, max(errs[True])
    assert max(errs[False]) > 0.1e-3 and min(errs[False]) >= -5e-6 - 1e-9   # (x read to 0.01 mm)


def test_a_compensated_cutoff_lands_on_the_knife_edge_as_its_event_mode_does():
    """The cutoff's braking end 0.2 mm late of its cliff (the extend from rest): with the
    coordinates met exactly it lands at 0.023 m/s; compensated, within 3 mm/s of that at every
    latency over a scan; switched at the scans, at twice that or more."""
    pe = template("cutoff", "extend")
    C = [0.25, 0.3644]
    ev = simulate_program(PORTS, pe, C)[0]
    assert ev.reached and ev.max_impact < 0.03
    for lat in (0.0, 0.2e-3, 0.5e-3, 0.9e-3):
        comp = simulate_program(PORTS, pe, C, controller=SampledController(1e-3, lat, 1e-5, compensate=True))[0]
        plain = simulate_program(PORTS, pe, C, controller=SampledController(1e-3, lat, 1e-5))[0]
        assert comp.reached and abs(comp.max_impact - ev.max_impact) < 3e-3, (lat, comp.max_impact)
        assert comp.air_supply == pytest.approx(ev.air_supply, rel=2e-3)
        assert plain.max_impact > 2 * ev.max_impact, (lat, plain.max_impact)


def test_compensation_of_a_program_is_refused_where_it_cannot_run():
    plan = _plan("cutoff", "extend", (0.25, 0.3644))[1]
    plans = {Direction.EXTEND: plan, Direction.RETRACT: plan}
    with pytest.raises(ParameterError, match="compensation takes valve type 4"):
        ControlProgram(None, plans=plans, compensation=Compensation(valve_type=0))
    with pytest.raises(ParameterError, match="rescue run the 4/2 program only"):
        ControlProgram(None, plans=plans, compensation=Compensation(valve_type=4), rescue=True)
    with pytest.raises(ParameterError, match="valve type must be 0..4"):
        Compensation(valve_type=5).validate()
    # a transition's lead: the slowest valve it moves
    c = Compensation(latency=1e-4, tau_on=2e-3, tau_off=5e-3, valve_type=4)
    se, ce, es = port_state("SE"), port_state("CE"), port_state("ES")
    assert c.lead(se, ce) == pytest.approx(1e-4 + 5e-3)    # SE -> CE closes S1
    assert c.lead(ce, se) == pytest.approx(1e-4 + 2e-3)    # CE -> SE opens it
    assert c.lead(se, es) == pytest.approx(1e-4 + 5e-3)    # SE -> ES: both
    assert c.lead(se, se) == pytest.approx(1e-4)
