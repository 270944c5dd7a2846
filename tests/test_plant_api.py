"""The simulator's face refuses what it cannot run, by name, before any work (the review of the
Solver/StrokeOptions API: each case here reached numpy's, numba's or Python's own error from
deep inside, or was silently accepted)."""
from __future__ import annotations

import numpy as np
import pytest

from plant import (CylinderParams, ParameterError, SampledController, Solver, StrokeOptions, initial_state,
                   simulate_cycle, simulate_stroke, simulate_strokes)

P = CylinderParams()
CTRL = SampledController(1e-3, 0.2e-3)
Y0 = initial_state(P, "extend")

CASES = [
    ("dopri5 cycle with a controller", lambda: simulate_cycle(P, (0.36, 0.39), solver=Solver("dopri5"),
                                                              controller=CTRL, record=False),
     "method 'dopri5' runs the event mode only"),
    ("a chunk too large", lambda: Solver(chunk=2 ** 63), "chunk must be a whole number within 1..1000000"),
    ("a t_max too long", lambda: Solver(t_max=1e300), "t_max must be within 0..600 s"),
    ("a step too small", lambda: Solver(h=1e-300), "step h must be within 1e-07..0.01 s"),
    ("a field that is not", lambda: Solver().but(nope=1), "Solver has no nope"),
    ("latch with a controller", lambda: simulate_strokes(P, 0.36, 0.39, controller=CTRL,
                                                         options=StrokeOptions(hold=0.3, latch=0.5)),
     "latch is the event mode's"),
    ("ragged x1", lambda: simulate_strokes(P, [[0.36], [0.37, 0.38]], 0.39), "x1 must be numbers"),
    ("x1 text", lambda: simulate_strokes(P, "abc", 0.39), "x1 must be numbers"),
    ("x1 complex", lambda: simulate_strokes(P, 0.36 + 0j, 0.39), "x1 must be numbers"),
    ("lengths that differ", lambda: simulate_strokes(P, [0.36] * 3, [0.39] * 2),
     "x1, x2, params and y0 take one value or one a stroke: got x1 3, x2 2, params 1"),
    ("more cylinders than strokes", lambda: simulate_strokes([P, P, P], [0.36, 0.37], 0.39),
     "x1, x2, params and y0 take one value or one a stroke: got x1 2, x2 1, params 3"),
    ("no strokes", lambda: simulate_strokes(P, [], 0.39, options=StrokeOptions(hold=[])), "no strokes"),
    ("a direction list", lambda: simulate_strokes(P, 0.36, 0.39, ["extend"]), "direction must be one of"),
    ("a 0-d y0", lambda: simulate_strokes(P, 0.36, 0.39, y0=np.array(1.0)), "y0 must have 10 entries"),
    ("y0 velocity nan", lambda: simulate_strokes(P, 0.36, 0.39, y0=np.r_[Y0[:5], np.nan, Y0[6:]]),
     "y0 must be finite numbers"),
    ("y0 velocity huge", lambda: simulate_strokes(P, 0.36, 0.39, y0=np.r_[Y0[:5], 1e6, Y0[6:]]),
     "initial velocity v must be finite and within 100 m/s"),
    ("valve0 text", lambda: simulate_strokes(P, 0.36, 0.39, valve0="x"), "valve0 must be numbers"),
    ("valve0 out of 0..1", lambda: simulate_strokes(P, 0.36, 0.39, valve0=5), "valve0 must be within 0..1"),
    ("progress not callable", lambda: simulate_strokes(P, 0.36, 0.39, progress=3), "progress must be a callable"),
    ("controller text", lambda: simulate_strokes(P, 0.36, 0.39, controller="x"),
     "controller must be a plant.SampledController"),
    ("one stroke of two", lambda: simulate_stroke(P, [0.36, 0.37], 0.39, record=False),
     "x1 must be finite, one position [m]"),
    ("one stroke, a list of cylinders", lambda: simulate_stroke([P], 0.36, 0.39),
     "params must be one plant.CylinderParams"),
    ("record text", lambda: simulate_stroke(P, 0.36, 0.39, record="no"), "record must be True or False"),
    ("a cycle's pair", lambda: simulate_cycle(P, 0.36), "extend must be a pair (x1, x2)"),
    ("a cycle without a cylinder", lambda: simulate_cycle(None), "params must be a plant.params.CylinderParams"),
    ("a scan period true", lambda: SampledController(True), "period must be a number"),
    ("a scan period negative", lambda: SampledController(-1), "scan period must be within 0.01..1000 ms"),
    ("a 10 m resolution", lambda: SampledController(1e-3, position_resolution=10.0),
     "position_resolution must be within 0..10 mm"),
]


@pytest.mark.parametrize("call, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_bad_call_is_refused_by_name(call, message):
    with pytest.raises(ParameterError) as e:
        call()
    assert str(e.value).startswith(message), str(e.value)


def test_numpy_scalars_are_their_one_value_in_a_solver():
    s = Solver(h=np.float32(1e-4), chunk=np.int64(8), method=np.str_("rk4"))
    assert type(s.h) is float and type(s.chunk) is int and type(s.method) is str and s == Solver(h=float(
        np.float32(1e-4)), chunk=8)
