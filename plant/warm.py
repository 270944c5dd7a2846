"""Compile the kernels now (or load them from numba's cache): ``python -m plant.warm [PART ...]``.

The first stroke of each kind compiles its kernels and caches them next to the sources
(``plant/__pycache__``); on a fresh checkout that takes minutes (measured on a 2-core machine:
event mode 29 s, the sampled controller 11 s, a timed valve 9 s, dopri5 50 s).  A warm-up does
it before the work that needs it: two parts run at once in two processes use two cores (the
compiler is single-threaded), and a test run or a bench that starts later only loads them.

Parts (default: all): ``event`` (rk4 strokes with in-step switching, their holds and shared
prefixes), ``sampled`` (the sampled controller, strokes and cycles), ``timed`` (valves with
dead times), ``node`` (the plant node's kernels), ``adaptive`` (dopri5 and its holds).
"""
from __future__ import annotations

import sys
import time

__all__ = ["PARTS", "warm", "main"]


def _event():
    import numpy as np

    from .params import CylinderParams
    from .options import StrokeOptions
    from .simulate import simulate_stroke, simulate_strokes
    p = CylinderParams()
    simulate_strokes(p, [0.36, 0.37], [0.385, 0.39])
    simulate_strokes(p, [0.36, 0.37], [0.385, 0.39], options=StrokeOptions(hold=0.3, latch=1e-3))
    simulate_strokes(p, np.full(4, 0.36), np.linspace(0.36, 0.39, 4), options=StrokeOptions(hold=0.3))
    simulate_strokes([p, p.replace(m=250.0)], [0.36, 0.37], [0.385, 0.39], options=StrokeOptions(hold=0.3))
    simulate_stroke(p, 0.37, 0.39)


def _sampled():
    from .params import CylinderParams
    from .simulate import SampledController, simulate_cycle, simulate_stroke
    p = CylinderParams()
    c = SampledController(1e-3, 0.2e-3)
    simulate_stroke(p, 0.37, 0.39, controller=c)
    simulate_stroke(p, 0.37, 0.39, controller=c, record=False)
    simulate_cycle(p, (0.3717, 0.39), (0.0272, 0.01), cycles=1, dwell=0.3, controller=c, record=False)


def _timed():
    from .params import CylinderParams
    from .options import StrokeOptions
    from .simulate import SampledController, simulate_strokes
    p = CylinderParams().replace(tau_on=0.004, tau_off=0.006)
    simulate_strokes(p, [0.36], [0.39])
    simulate_strokes(p, [0.36], [0.39], options=StrokeOptions(hold=0.3, latch=1e-3))
    simulate_strokes(p, [0.36], [0.39], controller=SampledController(1e-3))


def _node():
    from .node import PlantModel
    from .params import CylinderParams
    PlantModel(CylinderParams()).advance(1e-3)
    PlantModel(CylinderParams().replace(tau_on=0.004)).advance(1e-3)


def _adaptive():
    from .params import CylinderParams
    from .options import Solver, StrokeOptions
    from .simulate import simulate_strokes
    p = CylinderParams()
    simulate_strokes(p, [0.36], [0.39], solver=Solver("dopri5"))
    simulate_strokes(p, [0.36], [0.39], solver=Solver("dopri5"), options=StrokeOptions(hold=0.3, latch=1e-3))
    simulate_strokes(p, [0.36], [0.39], solver=Solver("dopri5"),
                     options=StrokeOptions(hold=0.3, latch=1e-3, impacts_only=True, turn_back=1e-6))


#: part -> what runs its kernels once
PARTS = {"event": _event, "sampled": _sampled, "timed": _timed, "node": _node, "adaptive": _adaptive}


def warm(parts=None, out=None) -> dict:
    """Run each part's kernels once (compiling or loading them); returns {part: seconds}."""
    names = list(PARTS) if parts is None else list(parts)
    unknown = [n for n in names if n not in PARTS]
    if unknown:
        from dbc.errors import ParameterError
        raise ParameterError(f"unknown part(s) {', '.join(map(repr, unknown))} (known: {', '.join(PARTS)})")
    took = {}
    for n in names:
        t0 = time.perf_counter()
        PARTS[n]()
        took[n] = time.perf_counter() - t0
        if out is not None:
            print(f"plant.warm: {n} {took[n]:.1f} s", file=out, flush=True)
    return took


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in args):
        print(__doc__)
        return 0
    from dbc.errors import ParameterError
    try:
        warm(args or None, out=sys.stderr)
    except ParameterError as e:   # a part that is not one: the one line, status 2
        print(f"error: {e}", file=sys.stderr)
        return e.exit_status
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
