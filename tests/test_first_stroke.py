"""A program cycle's first stroke (the extend from rest) with coordinates of its own: the
simulator (event mode, the sampled controller, compensating), the controller's program and its
options run them for the first stroke only, and coordinates equal to the in-cycle ones give
today's results bit for bit."""
from __future__ import annotations

import numpy as np
import pytest

from dbc.errors import ParameterError
from dbc.nodecli import Parser
from dbc.valves import port_state
from firmware_sim.node import add_arguments, settings_from_args
from firmware_sim.program import ControlProgram, Direction, InputImage, PhasePlan, parse_program, program_plans
from plant import CylinderParams, SampledController, StrokeOptions
from plant.program import simulate_program, simulate_program_cycle, template

#: the paper's cylinder with 2/2 valves, one off it (lighter, shorter, less pressure) and one in
#: between; each with the cutoff's coordinates (extend cut off and closed, retract the same)
CYLINDERS = {
    "paper": (dict(), (0.25, 0.3634), (0.25, 0.3644), (0.08, 0.03)),
    "between": (dict(m=275.0, L=0.35, pm=0.55e6), (0.21, 0.318), (0.215, 0.32), (0.07, 0.03)),
    "off": (dict(m=200.0, L=0.3, pm=0.5e6), (0.22, 0.285), (0.16, 0.277), (0.08, 0.03)),
}
CONTROLLERS = {
    "event": None,
    "sampled": SampledController(1e-3, 0.2e-3, 1e-5),
    "compensated": SampledController(1e-3, 0.2e-3, compensate=True),
}


def _cycle(name, controller, first="none", cycles=2, dwell=0.3):
    kw, ext, fst, ret = CYLINDERS[name]
    p = CylinderParams(valve=4, **kw)
    f = {"none": None, "equal": list(ext), "own": list(fst)}[first]
    return p, simulate_program_cycle(p, (template("cutoff", "extend"), list(ext)), (template("cutoff", "retract"),
                                     list(ret)), cycles=cycles, dwell=dwell, settle=0.5, controller=controller,
                                     first=f)


def _bits(r):
    """A stroke's figures and final state, as text (a nan equals a nan; every bit counts)."""
    return repr((r.reached, float(r.final_velocity), float(r.max_impact), float(r.air_supply), float(r.stroke_time),
                 float(r.window), r.impacts, float(r.braking_start_position), tuple(map(float, r.final_state))))


@pytest.mark.parametrize("ctl", CONTROLLERS)
@pytest.mark.parametrize("cyl", CYLINDERS)
def test_first_stroke_coordinates_equal_to_the_in_cycle_ones_give_the_same_bits(cyl, ctl):
    _, a = _cycle(cyl, CONTROLLERS[ctl])
    _, b = _cycle(cyl, CONTROLLERS[ctl], "equal")
    assert len(a.strokes) == len(b.strokes) >= 2
    for x, y in zip(a.strokes, b.strokes):
        assert _bits(x) == _bits(y)
    assert a.stroke_offsets == b.stroke_offsets


@pytest.mark.parametrize("ctl", ("sampled", "compensated"))
@pytest.mark.parametrize("cyl", CYLINDERS)
def test_the_sampled_cycles_first_stroke_runs_its_own_coordinates_and_the_later_extends_the_cycles(cyl, ctl):
    """The first stroke of (first F, extend E) is the first stroke of (extend F) bit for bit; the
    second extend is not, and switches at E's braking end, not F's."""
    kw, ext, fst, ret = CYLINDERS[cyl]
    _, own = _cycle(cyl, CONTROLLERS[ctl], "own")
    p = CylinderParams(valve=4, **kw)
    as_f = simulate_program_cycle(p, (template("cutoff", "extend"), list(fst)), (template("cutoff", "retract"),
                                  list(ret)), cycles=2, dwell=0.3, settle=0.5, controller=CONTROLLERS[ctl])
    assert _bits(own.strokes[0]) == _bits(as_f.strokes[0])
    assert (own.strokes[0].x1, own.strokes[0].x2) == fst and (own.strokes[2].x1, own.strokes[2].x2) == ext
    assert _bits(own.strokes[2]) != _bits(as_f.strokes[2])
    # braking (chamber 2 closed) begins at E's coordinate (within a scan's travel late), not at F's
    xb = own.strokes[2].braking_start_position
    assert ext[1] - 25e-6 <= xb <= ext[1] + 0.6e-3 and abs(fst[1] - ext[1]) > 0.7e-3


@pytest.mark.parametrize("cyl", CYLINDERS)
def test_the_event_cycles_first_stroke_is_the_stroke_from_rest_and_the_next_extend_runs_the_cycles(cyl):
    kw, ext, fst, ret = CYLINDERS[cyl]
    p, c = _cycle(cyl, None, "own")
    one = simulate_program(p, template("cutoff", "extend"), list(fst), options=StrokeOptions(hold=0.3))[0]
    assert _bits(c.strokes[0]) == _bits(one)
    if len(c.strokes) >= 3:
        again = simulate_program(p, template("cutoff", "extend"), list(ext), options=StrokeOptions(hold=0.3),
                                 y0=c.strokes[1].final_state)[0]
        assert _bits(c.strokes[2]) == _bits(again)


@pytest.mark.parametrize("first,why", [
    ([0.25], "first .*takes 2 coordinates"),
    ([0.25, 0.395], "first .*outside the stroke"),
    ([0.3644, 0.25], "first .*not in the order of travel"),
    ("x", r"first .*must be one row of positions \[m\], got 'x'"),
    ([True, 0.3644], r"first .*must be one row of positions \[m\], got \[True"),      # not read as 1 m
    ([None, 0.3644], r"first .*must be one row of positions \[m\], got \[None"),
    ([[0.25, 0.3644]], r"first .*must be one row of positions \[m\], got \[\[0.25"),
])
def test_bad_first_stroke_coordinates_are_refused_by_name_before_anything_runs(first, why):
    with pytest.raises(ParameterError, match=why):
        simulate_program_cycle(CylinderParams(valve=4), (template("cutoff"), [0.25, 0.3644]),
                               (template("cutoff", "retract"), [0.08, 0.03]), first=first)


# -- the controller --------------------------------------------------------------------------------------
def _img(x, ext=False, ret=False):
    return InputImage(position=x, end_extended=ext, end_retracted=ret, valid=True, kinematics_age=0.0)


def _plans(first=(0.25, 0.3644)):
    return program_plans(parse_program("cutoff=SE,CE,*CC/CE"), (0.25, 0.3634), (0.08, 0.03), first)


def test_the_controller_runs_the_first_coordinates_for_the_extend_a_command_begins_only():
    prog = ControlProgram(None, dwell_scans=2, plans=_plans())
    cc, ce = port_state("CC"), port_state("CE")
    prog.command(Direction.EXTEND, cycles=2)
    assert prog.run(_img(0.364)).valve == ce          # from rest: closed at 364.4, not 363.4
    assert prog.run(_img(0.3644)).valve == cc
    prog.run(_img(0.39, ext=True))                    # arrival; the dwell; the retract
    prog.run(_img(0.39))
    assert prog.run(_img(0.39)).direction == Direction.RETRACT
    prog.run(_img(0.01, ret=True))
    prog.run(_img(0.01))
    o = prog.run(_img(0.364))                         # the second extend, after a dwell: in-cycle
    assert o.direction == Direction.EXTEND and o.valve == cc
    assert prog.run(_img(0.3633)).valve == ce
    prog.command(Direction.EXTEND)                    # a new command: from rest again
    assert prog.run(_img(0.364)).valve == ce
    prog.command(Direction.RETRACT)                   # the retract has no first coordinates
    assert prog.run(_img(0.0799)).valve == port_state("EC")
    plain = ControlProgram(None, dwell_scans=2, plans=_plans(None))
    plain.command(Direction.EXTEND, cycles=2)
    assert plain.run(_img(0.364)).valve == cc         # without them: the in-cycle ones throughout


def test_a_plan_refuses_first_coordinates_that_do_not_fit_by_name():
    spec = parse_program("cutoff=SE,CE,*CC/CE")
    with pytest.raises(ParameterError, match="--first-extend gives 1"):
        program_plans(spec, (0.25, 0.3634), (0.08, 0.03), (0.25,))
    with pytest.raises(ParameterError, match="--first-extend coordinates 364.4, 250 mm are not in the order"):
        program_plans(spec, (0.25, 0.3634), (0.08, 0.03), (0.3644, 0.25))
    with pytest.raises(ParameterError, match="the extend's"):
        PhasePlan(Direction.RETRACT, spec.states, (0.08, 0.03), spec.hold, 2, "", (0.08, 0.03)).validate()


def _controller(argv):
    p = Parser(prog="firmware")
    add_arguments(p)
    return settings_from_args(p.parse_args(argv))


PROG = ["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--extend", "250,363.4", "--retract", "80,30"]


def test_the_controller_takes_first_extend_as_an_option_and_from_its_coords_file(tmp_path):
    _, _, s, _ = _controller(PROG + ["--first-extend", "250,364.4"])
    assert s.plans[Direction.EXTEND].first_coords == (0.25, 0.3644)
    assert s.plans[Direction.EXTEND].coords == (0.25, 0.3634)
    _, _, s, _ = _controller(PROG)
    assert s.plans[Direction.EXTEND].first_coords is None
    f = tmp_path / "c.toml"
    f.write_text("extend = [250, 363.4]\nretract = [80, 30]\nfirst_extend = [250, 364.4]\n")
    _, _, s, _ = _controller(["--valve", "2/2", "--program", "cutoff=SE,CE,*CC/CE", "--coords", str(f)])
    assert s.plans[Direction.EXTEND].first_coords == (0.25, 0.3644)


@pytest.mark.parametrize("argv,why", [
    (["--first-extend", "250,364.4"], "--first-extend is for --program"),
    (PROG + ["--first-extend", "250"], "--first-extend gives 1"),
    (PROG + ["--first-extend", "250,395"], "--first-extend coordinate 2 = 395 mm is outside the stroke"),
    (PROG + ["--first-extend", "250,x"], "--first-extend must be coordinates in mm"),
])
def test_the_controller_refuses_bad_first_extend_coordinates_by_name(argv, why):
    with pytest.raises(ParameterError, match=why):
        _controller(argv)


def test_a_4_2_coords_file_with_first_extend_is_refused(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("extend = [355, 385]\nretract = [45, 15]\nfirst_extend = [355, 385]\n")
    with pytest.raises(ParameterError, match="unknown key.*first_extend"):
        _controller(["--coords", str(f)])
