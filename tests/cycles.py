"""Checks of a program cycle's strokes as a lockstep bench runs them (tables of programs, robust
or not): shared by the tests that run a table between its nodes."""
from plant.layout import P1, P2


def check_program_strokes(strokes, params, promise: dict, where) -> float:
    """Every stroke arrives without turning back more than 0.1 mm (benchmarks/bench_table.py's
    criterion for a bench run; the sampled controller's 0.01 mm wire leaves micrometres where the
    proof's 1 um is the cliff's), hits within the promise and ends pressed on its stop with at
    least the promise's margin beyond the load; returns the largest impact.  ``where`` names the
    case in a failure."""
    worst = 0.0
    for s in strokes:
        assert s.reached and s.rebound < 1e-4, (where, s.direction, s.rebound)
        assert s.max_impact <= promise["max_impact_m_s"] + 1e-9, (where, s.direction, s.max_impact)
        y = s.final_state
        press = (y[P1] * params.F1 - y[P2] * params.F2 - params.P) * (1 if s.direction == "extend" else -1)
        assert press >= promise["hold_margin_n"], (where, s.direction, press)
        worst = max(worst, s.max_impact)
    return worst
