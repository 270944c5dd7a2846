"""An independent reference: scipy ``solve_ivp`` with events at the switching surfaces.

Slow (one Python call per derivative evaluation) but adaptive and tight; the tests and the
benchmark hold the fixed-step RK4 simulator against it.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from dbc.errors import ParameterError

from .layout import _A1, _A2, _FR0, _FRC, _FRS, _P, _XC1, _XC2, NSTATE, P1, P2, X, V
from .model import derivs, initial_state
from .params import CylinderParams

__all__ = ["reference_stroke", "reference_program"]

_ATOL = np.array([1e-3, 1e-8, 1e-3, 1e-8, 1e-12, 1e-12, 1e-14, 1e-14, 1e-14, 1e-14])
# (friction: the stick event below; the breakaway needs none, the friction force is continuous there)


def _rhs(params, q, Y, vs, rhs_api, out):
    """The right-hand side of one piece: the valve's schedule (``vs``) at every instant, else the
    valve ``Y`` held; the compiled scalar function or the public array one (``rhs_api``)."""
    if vs is not None:
        from . import valve as VALVE

        def fun(tt, yy):
            derivs(yy, VALVE.position_at(vs, tt), q, out, 0)
            return out.copy()
    elif rhs_api == "compiled":
        def fun(_t, yy):
            derivs(yy, Y, q, out, 0)
            return out.copy()
    else:
        from .model import rhs as rhs_numpy

        def fun(_t, yy):
            return rhs_numpy(yy, Y, params)
    return fun


def _level(ix, level, direction):
    """A terminal solve_ivp event: component ``ix`` crossing ``level`` (``direction`` as scipy's)."""
    ev = (lambda _t, yy: yy[ix] - level)
    ev.terminal, ev.direction = True, direction
    return ev


def _piece_events(surf, region, q, y, stops, friction) -> tuple[list, list]:
    """The events that end a piece from y in ``region``: the surfaces either side, the cushions'
    edges (the exhaust area changes there), the stops, and with friction the velocity passing
    zero (the piston stops, and stiction may hold it).  Returns (events, what each one is:
    (kind, direction, position))."""
    events, kinds = [], []
    if region < surf.shape[0]:
        events.append(_level(X, surf[region], 1.0))
        kinds.append(("surface", +1, surf[region]))
    if region > 0:
        events.append(_level(X, surf[region - 1], -1.0))
        kinds.append(("surface", -1, surf[region - 1]))
    x_lo, x_hi = stops
    for xc in (q[_XC1], q[_XC2]):
        if x_lo < xc < x_hi and abs(y[X] - xc) > 1e-12:
            events.append(_level(X, xc, 0.0))
            kinds.append(("cushion", 0, xc))
    for stop, d in ((x_lo, -1.0), (x_hi, 1.0)):
        if any(k[0] == "surface" and k[2] == stop and k[1] == d for k in kinds):
            continue
        # offset by a hair: a piston resting on the stop keeps x - stop exactly 0, which
        # solve_ivp would report as a crossing at every restart
        events.append(_level(X, stop + d * 1e-12, d))
        kinds.append(("stop", int(d), stop))
    if friction and y[V] != 0.0:
        events.append(_level(V, 0.0, -math.copysign(1.0, y[V])))
        kinds.append(("stick", 0, 0.0))
    elif friction and x_lo + 1e-9 < y[X] < x_hi - 1e-9:
        # at rest between the stops: held by stiction until the pneumatic force reaches the
        # breakaway level; breaking away, until the velocity passes zero the other way (without
        # these a piston that slips and sticks again inside one piece chatters about v = 0 in
        # steps of picoseconds: a stroke of paper-real, braked to a stop mid-stroke, ran for
        # hours with its dense output growing)
        margin = _stiction(q)
        if margin(0.0, y) < 0.0:
            margin.terminal, margin.direction = True, 1.0
            events.append(margin)
            kinds.append(("breakaway", 0, 0.0))
        else:
            events.append(_level(V, 0.0, -math.copysign(1.0, _pneumatic(q, y))))
            kinds.append(("stick", 0, 0.0))
    return events, kinds


def _pneumatic(q, y) -> float:
    """The air's net force on the piston less the load [N] (positive: towards the extend)."""
    return y[P1] * q[_A1] - y[P2] * q[_A2] - q[_P]


def _stiction(q):
    """The pneumatic force's magnitude over the breakaway level at the state [N] (< 0: stiction
    holds a piston at rest), as a solve_ivp event function."""
    def margin(_t, yy):
        return abs(_pneumatic(q, yy)) - q[_FRS] * (q[_FR0] + q[_FRC] * (yy[P1] + yy[P2]))
    return margin


def _rebound(sol, dsign, umax, rebound) -> tuple[float, float]:
    """The largest travel back so far over the dense output of a piece: (rebound, furthest)."""
    ts = np.linspace(sol.t[0], sol.t[-1], max(2, int((sol.t[-1] - sol.t[0]) / 1e-4)))
    xs = sol.sol(ts)[X] * dsign
    run = np.maximum.accumulate(np.maximum(xs, umax))
    return max(rebound, float(np.max(run - xs))), float(run[-1])


def reference_stroke(params: CylinderParams, x1: float, x2: float, direction: str = "extend", *,
                     rtol: float = 1e-9, t_max: float = 5.0, method: str = "DOP853",
                     rhs_api: str = "compiled", rebound: bool = True) -> dict:
    """One stroke integrated piecewise between switching events.

    ``rhs_api='compiled'`` calls the compiled scalar right-hand side; ``'numpy'`` goes through
    the public array function :func:`plant.model.rhs`, as a plain scipy user would.
    ``rebound`` False: no dense output and no rebound (nan), the least a loop that wants the
    arrival does (what a benchmark times the loop at).
    Returns final_velocity, rebound, stroke_time, braking_start_time, reached, nfev.
    """
    params.validate()
    params.validate_coordinates(direction, x1, x2)
    from .program import four_two
    return reference_program(params, four_two(direction), [x1, x2], rtol=rtol, t_max=t_max, method=method,
                             rhs_api=rhs_api, rebound=rebound)


def reference_program(params: CylinderParams, program, coords, *, rtol: float = 1e-9, t_max: float = 5.0,
                      method: str = "DOP853", rhs_api: str = "compiled", y0=None, hold: float = 0.0,
                      rebound: bool = True) -> dict:
    """:func:`reference_stroke` for a switching program (:mod:`plant.program`) with its
    coordinates [m]; ``y0`` the state it starts from (default: at rest,
    :func:`plant.initial_state`); ``hold`` [s]: after the arrival the program's hold is integrated
    for that long too.  Returns :func:`reference_stroke`'s figures and ``y_end``, the state at the
    end (the arrival, or the end of the hold)."""
    if rhs_api not in ("compiled", "numpy"):
        raise ValueError(f"rhs_api must be 'compiled' or 'numpy', got {rhs_api!r}")
    if not isinstance(rebound, bool):
        raise ValueError(f"rebound must be True or False, got {rebound!r}")
    params.validate()
    program.check_cylinder(params)
    if program.has_rules:
        raise ParameterError(f"program {program.name or program.describe()!r} has a speed rule, decided at a "
                             "controller's scans: the reference switches at positions only (simulate it with a "
                             "sampled controller)")
    q = params.to_vector()
    C = program.coordinates(q[None, :], np.asarray(coords, dtype=np.float64).reshape(1, -1))
    direction = program.direction
    surf, ymap, term_region, brake_region, dsign = program.maps(q[None, :], C)
    surf = surf[0]
    y = initial_state(params, direction) if y0 is None else np.asarray(y0, dtype=np.float64).copy()
    out = _pieces(params, q, y, surf, ymap, (term_region, brake_region, dsign), program.mirror().hold,
                  rtol, t_max, method, rhs_api, rebound)
    if hold > 0.0 and (params.valve_timed or params.friction):
        raise ValueError("reference_program's hold takes a valve without dead times and no friction")
    if hold > 0.0 and out["reached"]:
        y = out["y_end"]
        fun = _rhs(params, q, float(ymap[term_region]), None, rhs_api, np.empty(NSTATE))
        events, kinds = _piece_events(np.array([]), 0, q, y, (params.x_start, params.x_end), params.friction)
        t = out["stroke_time"]
        while t < out["stroke_time"] + hold - 1e-12:
            sol = solve_ivp(fun, (t, out["stroke_time"] + hold), y, method=method, rtol=rtol, atol=_ATOL,
                            events=[e for e, k in zip(events, kinds) if k[0] == "stop"])
            out["nfev"] += sol.nfev
            hit = [(i, te[0]) for i, te in enumerate(sol.t_events) if len(te)]
            if not hit:
                y = sol.y[:, -1].copy()
                break
            i, te = min(hit, key=lambda a: a[1])
            y = sol.y_events[i][0].copy()
            y[V] = 0.0
            t = float(te)
        out["y_end"] = y
    return out


def _pieces(params, q, y, surf, ymap, regions, valve0, rtol, t_max, method, rhs_api, dense=True) -> dict:
    """The stroke from y piece by piece between its events (reference_stroke's loop)."""
    term_region, brake_region, dsign = regions
    region = int(np.sum(surf <= y[X]))
    out = np.empty(NSTATE)
    t, nfev, umax, rebound = 0.0, 0, dsign * y[X], 0.0
    t_brake, reached, v_final = math.nan, False, math.nan
    vs = None
    if params.valve_timed:
        # the valve's own schedule (plant.valve): the controller commands at each crossing, the
        # spool follows after its dead time along its ramp, which the right-hand side takes at
        # every instant exactly (the fixed-step kernels take each step's middle position)
        from . import valve as VALVE
        vs = VALVE.new_valve(float(valve0))   # the valve before the stroke: the other direction's hold
        VALVE.command(vs, 0.0, float(ymap[region]), q)
    while t < t_max:
        t_seg = t_max
        if vs is not None:
            VALVE.update(vs, t, q)
            t_seg = min(t_max, VALVE.next_break(vs, t))
        fun = _rhs(params, q, float(ymap[region]), vs, rhs_api, out)
        events, kinds = _piece_events(surf, region, q, y, (params.x_start, params.x_end), params.friction)
        sol = solve_ivp(fun, (t, t_seg), y, method=method, rtol=rtol, atol=_ATOL, events=events,
                        dense_output=dense)
        nfev += sol.nfev
        if dense:
            rebound, umax = _rebound(sol, dsign, umax, rebound)
        else:
            rebound = math.nan
        hit = [(i, te[0]) for i, te in enumerate(sol.t_events) if len(te)]
        if not hit:
            t = sol.t[-1]
            if t >= t_max or not sol.success:
                break
            y = sol.y[:, -1].copy()   # a break of the valve's schedule: go on from there
            continue
        i, te = min(hit, key=lambda a: a[1])
        y = sol.y_events[i][0].copy()
        t = float(te)
        kind, d, s = kinds[i]
        if kind == "stick":
            y[V] = 0.0
            continue
        if kind == "breakaway":        # the piece goes on from there, the piston breaking away
            continue
        y[X] = s
        if kind == "stop":
            y[V] = 0.0
        if kind != "surface":          # a cushion's edge or a stop: the piece goes on from there
            continue
        region += 1 if d > 0 else -1
        if vs is not None:
            VALVE.command(vs, t, float(ymap[region]), q)
        if region == brake_region and math.isnan(t_brake):
            t_brake = t
        if region == term_region:
            reached, v_final = True, abs(y[V])
            break
    return {"final_velocity": v_final, "rebound": rebound, "stroke_time": t,
            "braking_start_time": t_brake, "reached": reached, "nfev": nfev, "y_end": y}
