"""Making a table: the entries of every node of the grid the bound settles on, on the image's
micrometre grid, then the proof between the nodes, the falsification and the corrections, and
the image's metadata (see the package docstring); :func:`coordinates_for`, the generator's rule
for one cylinder."""
from __future__ import annotations

import functools
import math
import os
import time

import numpy as np

from firmware_sim.table import FIG1_MAP, CoordinateTable, TableError
from dbc.valves import PORTS
from plant import CylinderParams, ParameterError
from tools.cliff import NO_ARRIVAL

from .bound import _bound_grid, _guarantee_meta, _plain_grid, _refined_grid
from .engine import StrokeRunner
from .entries import _cycle_entries, _grid_keys
from .image import _on_the_image_grid
from . import proof as _proof
from .proof import (HOLD_SAFETY, ProofResult, _failure_text, _falsify, _keep_the_limit, _lower_cells, _promise,
                    _proof_rounds, cell_text)
from .program import ProgramView, program_image
from .relation import fit_relation
from .spec import GENERATOR, GridSpec, TableResult

__all__ = ["generate_table", "coordinates_for"]


def generate_table(spec: GridSpec, base: CylinderParams = CylinderParams(), sequence: int = 1,
                   progress=None, prove: bool = True, engine=None, *,
                   runner: StrokeRunner | None = None) -> TableResult:
    """Entries for every grid point, then (``prove``) the proof between the nodes, lowering the
    cells where it fails; raises :class:`TableError` if a cell cannot be made safe.

    ``engine`` (tools.distribute) runs the strokes: None runs them here, in one batch a round
    (a robust table: in the tasks that a cluster would run, so that the image is the same).
    ``runner``: the :class:`tools.table.StrokeRunner` every stroke of the table runs with, its
    memo and count shared by the search, the proof and the falsification (None: a new one for
    ``spec``, :meth:`StrokeRunner.for_spec` with ``engine``); the image is the same bytes with
    any runner of the spec's kernel; ``SOURCE_DATE_EPOCH`` set: the image's ``created`` is that
    time, and the same table the same bytes."""
    spec.validate()
    created()                  # a bad SOURCE_DATE_EPOCH refused before any work
    if spec.uncertainty is not None:
        spec.uncertainty.validate(base)
    if spec.program is not None and base.valve != PORTS:
        raise ParameterError(f"a table of programs ({spec.program}) is made for the independent ports (valve 2/2), "
                             f"the cylinder has valve {base.valve}")
    runner = StrokeRunner.for_spec(spec, engine) if runner is None else runner.check(spec.method, spec.rtol,
                                                                                        engine, "the spec", spec.rule)
    try:
        return _generate(spec, base, sequence, (progress, prove), runner)
    except ParameterError as e:
        if spec.program is None or NO_ARRIVAL not in str(e):
            raise
        gaps = "; ".join(f"the {d}'s {', '.join(f'{v:g}' for v in g)} of the travel" for d, g in
                         zip(("extend", "retract"), spec.rule.gap) if g)
        raise ParameterError(f"{e} (a table of programs: its cutoff before the braking coordinate by {gaps}; a "
                             "smaller --gap lets the supply drive the piston further)") from None


def _generate(spec, base, sequence, how, runner: StrokeRunner) -> TableResult:
    """``how``: (progress, prove)."""
    progress, prove = how
    t0 = time.perf_counter()
    st = runner.strokes(progress)
    n0, h0 = st.count, runner.hits

    def simulated() -> int:      # strokes simulated (the memo's answers aside)
        return (st.count - n0) - (runner.hits - h0)
    memo = {}
    grid = _refined_grid(st, spec, base, memo) if prove else _plain_grid(st, spec, base, memo)
    out = _table_of(grid, spec, base, memo, sequence)
    out.strokes = simulated()
    table = out.table
    if prove and grid.stopped:      # the limit cannot be kept: refused before the proof's minutes
        table.metadata["promise"] = {"max_impact_m_s": round(max(float(np.max(b.impact))
                                                                 for b in grid.bounds.values()), 4)}
        _keep_the_limit(table, spec, grid)
    t1 = time.perf_counter()
    if prove:
        # the proof's cylinder is the grid's: its load too (the grid varies L, m and pm)
        kw = dict(base=base.replace(P=spec.load), points_per_cell=spec.proof_points, seed=spec.seed,
                  progress=progress, runner=runner)
        proof, fz = _prove_and_falsify(table, out, spec, kw)
        _after_the_proof(out, st, memo, base, (proof, fz))
        out.proof_seconds = time.perf_counter() - t1
        _keep_the_limit(table, spec, grid, proof, fz)
    out.strokes = simulated()
    out.fit = fit_relation(table)
    if spec.program is not None:           # the image: the program's coordinates of every node
        out.table = program_image(table)
    out.seconds = time.perf_counter() - t0
    return out


def _table_of(grid, spec: GridSpec, base: CylinderParams, memo: dict, sequence: int) -> TableResult:
    """The table of the grid's entries (on the image's grid) and their figures, before any proof."""
    axes = grid.axes
    shape = tuple(len(a) for a in axes)
    keys = _grid_keys(axes)
    params = [base.replace(L=L, m=m, pm=p, P=float(spec.load)) for L, m, p in keys]
    ext, ret = spec.braking(params, "extend"), spec.braking(params, "retract")
    u_e, u_r = grid.u["extend"].reshape(-1), grid.u["retract"].reshape(-1)
    entries = _on_the_image_grid(np.stack([ext.x1(u_e), ext.end, ret.x1(u_r), ret.end],
                                          axis=1).reshape(shape + (4,)))
    fig = lambda d, f: np.array([memo[k][d][f] for k in keys])  # noqa: E731
    both = lambda f: np.stack([fig("extend", f), fig("retract", f)], axis=1).reshape(shape + (2,))  # noqa: E731
    meta = _metadata(spec, base)
    xc = np.stack([ext.x1(fig("extend", "u_crit")), ret.x1(fig("retract", "u_crit"))], axis=1).reshape(shape + (2,))
    xt = np.stack([ext.x1(fig("extend", "u_target")), ret.x1(fig("retract", "u_target"))],
                  axis=1).reshape(shape + (2,))
    v_on, v_w, imp = both("v_on_time"), both("v_worst"), both("impact")
    meta["entries"] = _entry_meta(v_on, v_w, imp)
    if spec.program is None:
        table = CoordinateTable(axes[0].copy(), axes[1].copy(), axes[2].copy(), entries, FIG1_MAP, sequence,
                                meta).validate()
    else:     # the 4/2 view of a table of programs (x1 each direction's braking coordinate)
        table = ProgramView(axes[0].copy(), axes[1].copy(), axes[2].copy(), entries, FIG1_MAP, sequence, meta,
                            None, spec.rule).validate()
    out = TableResult(table, spec, xc, xt, v_on, v_w, imp)
    out.grid = grid
    return out


def _prove_and_falsify(table, out: TableResult, spec: GridSpec, kw: dict):
    """The proof rounds and the falsification, the cells lowered where either fails (at most
    three times): (the proof, the falsification) of the table as it then is."""
    for rounds in range(4):
        proof = _proof_rounds(table, out, kw)
        fz = _falsify(table, proof, spec, kw)
        if not fz.failures:
            break
        if rounds == 3:
            raise TableError(f"the falsification still finds cylinders that turn back after 3 corrections: "
                             f"{_failure_text(fz.failures)}")
        _lower_cells(table, ProofResult(0, 0, 0.0, fz.failures, 0.0, 0.0, 0.0, 0, 0))
        out.corrections += 1
    return proof, fz


def _after_the_proof(out: TableResult, st, memo: dict, base: CylinderParams, found: tuple) -> None:
    """The bound again with the entries as they now are (the corrections brake later), the
    entries' figures as they stand after the corrections, and what the image says of its proof,
    guarantee and promise.  ``found``: (the proof, the falsification)."""
    proof, fz = found
    table, spec, grid = out.table, out.spec, out.grid
    out.proof, out.falsification = proof, fz
    axes = grid.axes
    shape = tuple(len(a) for a in axes)
    params = [base.replace(L=L, m=m, pm=p, P=float(spec.load)) for L, m, p in _grid_keys(axes)]
    actual = {"extend": spec.braking(params, "extend").u(table.entries[..., 0].reshape(-1)).reshape(shape),
              "retract": spec.braking(params, "retract").u(table.entries[..., 2].reshape(-1)).reshape(shape)}
    bound = _bound_grid(st, spec, axes, memo, base, u_given=actual)
    grid.bounds = {d: bound[d][1] for d in bound}
    out.v_on_time, out.v_worst = proof.node_figures["v_on_time"], proof.node_figures["v_late"]
    out.impact_max = proof.node_figures["impact"]
    table.metadata["entries"] = _entry_meta(out.v_on_time, out.v_worst, out.impact_max)
    table.metadata["entries"]["air_supply_nl"] = [round(float(v), 3) for v in
                                                  proof.node_figures["air"].reshape(-1)]
    table.metadata["proof"] = proof.metadata()
    table.metadata["guarantee"] = _guarantee_meta(spec, grid, fz)
    _proof_assumptions(table.metadata["guarantee"]["assumptions"], spec, proof)
    table.metadata["promise"] = _promise(proof, grid, fz)
    if spec.program is not None:
        _the_hold(table, spec, proof.node_figures["hold"], proof.hold_bound)
        if proof.air_bound is not None:
            # the air a cycle promised over every cell: each direction's most, added (conservative)
            a = np.max(proof.air_bound, axis=tuple(range(proof.air_bound.ndim - 1)))
            table.metadata["promise"]["max_air_supply_nl_cycle"] = math.ceil(float(np.sum(a)) * 1e3) / 1e3


def _proof_assumptions(assumptions: list, spec: GridSpec, proof: ProofResult) -> None:
    """What the promise rests on beyond the cell bound: the cycle the proof and the falsification
    ran, and a program's coordinates late each on its own."""
    if spec.dwell is not None:
        d = proof.cycle_drift or {"pressure_pa": 0.0, "temperature_k": 0.0}
        assumptions.append(
            f"the cycle: {proof.cycle_rounds} rounds (the first from rest), until the start states are estimated "
            f"within {_proof.CYCLE_DP:g} Pa and {_proof.CYCLE_DT:g} K of the periodic state (the last two rounds' "
            f"drifts as a geometric tail; the last drift {d['pressure_pa']:.0f} Pa, {d['temperature_k']:.3f} K"
            + ("" if proof.cycle_converged else f"; not reached in {_proof.CYCLE_ROUNDS} rounds, later cycles not "
                                                "simulated") + ") at the proof's points; the falsification's "
            "candidates run the same rule")
    if spec.program is not None:
        assumptions.append("the controller switches each program coordinate late on its own: the proof and the "
                           "falsification run every corner of that lateness at their points, each coordinate on "
                           "time or late by the late window times its speed (up to the braking coordinate the "
                           "stroke's top speed, the braking end its own crossing speed); the cell bound moves the "
                           "coordinates late together, and a lateness between the corners is not simulated")


def _the_hold(table, spec: GridSpec, hold: np.ndarray, bound: np.ndarray | None = None) -> None:
    """A table of programs holds each end against the load: the force the air presses the piston
    onto its stop with at the end of the hold (the cycle's dwell or the settle, on time, the
    smallest over the cycle's start states), at every node and bounded over every cell
    (``bound``, tools.table.proof.hold_bound); refused (TableError naming the nodes, or the
    cells) where it is below ``spec.margin``.  The promise's ``min_hold_force_n`` is the least
    of the bound."""
    table.metadata["entries"]["hold_force_n"] = [None if not np.isfinite(v) else round(float(v), 1)
                                                 for v in hold.reshape(-1)]
    need = spec.margin
    least = float(np.min(hold)) if bound is None else min(float(np.min(hold)), float(np.min(bound)))
    table.metadata["promise"]["min_hold_force_n"] = math.floor(least * 10) / 10 if math.isfinite(least) else least
    table.metadata["promise"]["hold_margin_n"] = need
    if bound is not None:
        table.metadata["guarantee"]["hold"] = {
            "bound_min_force_n": table.metadata["promise"]["min_hold_force_n"], "safety": HOLD_SAFETY,
            "method": "the least holding force over each cell: the least of its corners and of the proof's points "
                      "in it, less the safety factor times the largest departure from the corners' trilinear "
                      "interpolation found at those points (assumed nowhere larger than that)"}
        gu = table.metadata["guarantee"]
        if isinstance(gu.get("assumptions"), list):
            gu["assumptions"].append(f"within a cell the holding force and the supply air a stroke depart from "
                                     f"their trilinear interpolation between the nodes by at most {HOLD_SAFETY:g} "
                                     "times the largest departure found at the proof's points in it (its centre and "
                                     "its random points)")
    low = np.argwhere(~(hold >= need))
    if not low.size and bound is not None and np.any(~(bound >= need)):
        cl = np.argwhere(~(bound >= need))
        ax = (table.stroke, table.mass, table.pressure)
        where = "; ".join(f"{('extend', 'retract')[d]} in "
                          f"{cell_text(ax, [(n, min(n + 1, len(a) - 1)) for n, a in zip((i, j, k), ax)])}: "
                          f"{bound[i, j, k, d]:.0f} N" for i, j, k, d in cl[:6])
        raise TableError(f"{len(cl)} cell(s) of the table of programs may hold their end with less than the margin "
                         f"of {need:g} N beyond the load between their nodes (the bound over the cell, safety "
                         f"{HOLD_SAFETY:g} on the departure from the nodes' interpolation): {where}"
                         f"{' ...' if len(cl) > 6 else ''}. A finer grid there, a smaller gap, or a smaller --hold-margin")
    if low.size:
        axes = (table.stroke, table.mass, table.pressure)
        def force(v):
            return (f"{v:.0f} N" if math.isfinite(v) else
                    "not held (the stroke did not arrive, or the piston is more than 0.1 mm off its stop at the "
                    "hold's end: a hold that drives it away)")
        where = "; ".join(f"{('extend', 'retract')[d]} at L {axes[0][i] * 1e3:g} mm, m {axes[1][j]:g} kg, "
                          f"pm {axes[2][k] * 1e-6:g} MPa: {force(hold[i, j, k, d])}" for i, j, k, d in low[:6])
        raise TableError(f"{len(low)} node(s) of the table of programs hold their end with less than the margin of "
                         f"{need:g} N net of the load (the force pressing the piston onto its stop at the end of the "
                         f"hold): {where}{' ...' if len(low) > 6 else ''}. A smaller gap (the cutoff later: "
                         "more air trapped), another hold, or a smaller --hold-margin")


#: the independent ports' valve areas (CylinderParams): an image leaves them out where they are 0
#: (every directional valve's, so that its bytes are what they were before the fields existed)
PORT_FIELDS = ("fe1", "fe2", "fx", "Ce1", "Ce2", "Cx")


def _metadata(spec: GridSpec, base: CylinderParams) -> dict:
    return {"generator": GENERATOR,
            "params": {k: v for k, v in base.to_dict().items() if k not in ("L", "m", "pm", "P")
                       and not (k in PORT_FIELDS and v == 0.0)} | {"P": spec.load},
            "target_velocity": spec.target_velocity, "scan_period": spec.scan_period, "latency": spec.latency,
            "cliff_clearance": spec.cliff_clearance, "cycle": spec.cycle, "settle": spec.settle,
            "created": created()} | _robust_meta(spec) | (
        {"compensated": True, "late_window": spec.late_window} if spec.compensate else {}) | (
        {"braking_end_before_end": spec.braking_end} if spec.braking_end else {}) | (
        {"program_rule": spec.rule.metadata()} if spec.program is not None else {})


def created() -> str:
    """When the image is made (UTC), or the time ``SOURCE_DATE_EPOCH`` gives (whole seconds since
    1970, the reproducible-builds convention): the same table then makes the same bytes."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    digits = epoch.strip()
    if not (0 < len(digits) <= 12 and digits.isascii() and digits.isdigit()) or int(digits) > 253402300799:
        raise ParameterError(f"SOURCE_DATE_EPOCH must be whole seconds since 1970 (up to the year 9999), got {epoch!r}")
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(int(digits)))


def _robust_meta(spec: GridSpec) -> dict:
    """What a robust table or one made with another kernel records besides (nothing for the
    default: its image stays as it was)."""
    out = {}
    if spec.uncertainty is not None:
        out["uncertainty"] = spec.uncertainty.to_dict()
    if spec.method != "rk4":
        out["kernel"] = {"method": spec.method, "rtol": spec.rtol}
    return out


def _entry_meta(v_on, v_late, imp) -> dict:
    """Per-entry velocities for the image's metadata (C order over the grid, extend then retract)."""
    def q(a):
        return [None if not np.isfinite(v) else round(float(v), 4) for v in np.asarray(a).reshape(-1)]
    return {"v_on_time_m_s": q(v_on), "v_late_m_s": q(v_late), "max_impact_m_s": q(imp)}


def coordinates_for(params: CylinderParams, *, scan_period: float = 1e-3, latency: float = 0.0,
                    dwell: float | None = 0.3, target_velocity: float = 0.03,
                    cliff_clearance: float = 0.05e-3) -> tuple[tuple, tuple, dict]:
    """The table generator's rule for one cylinder: ((extend x1, x2), (retract x1, x2)) [m] and
    the figures of the entry (velocities on time, at the latest switching, largest impact).

    Remembered by value for the life of the process (the 64 latest): a program that runs the
    bench again and again on one cylinder (a sweep over scan periods, faults or buses; the
    tests) searches its cliff once per set of arguments, not once per run."""
    spec = GridSpec((params.L,), (params.m,), (params.pm,), load=params.P, target_velocity=target_velocity,
                    scan_period=scan_period, latency=latency, cliff_clearance=cliff_clearance, dwell=dwell)
    e, r, info = _coordinates_for(params, spec.validate())   # refused by name, never remembered
    return e, r, {k: list(v) for k, v in info}


@functools.lru_cache(maxsize=64)
def _coordinates_for(params, spec):
    """:func:`coordinates_for` of a validated one-cylinder spec (both frozen: the memo's key);
    the figures as pairs of tuples, which no caller can change."""
    cyl = [params]
    runner = StrokeRunner(spec.method, spec.rtol, memo=False)     # no memo: the result is remembered
    e, r = _cycle_entries(runner.strokes(), cyl, spec)
    ext, ret = spec.braking(cyl, "extend"), spec.braking(cyl, "retract")
    info = {"v_on_time_m_s": [float(e["v_on_time"][0]), float(r["v_on_time"][0])],
            "v_late_m_s": [float(e["v_worst"][0]), float(r["v_worst"][0])],
            "max_impact_m_s": [float(e["impact"][0]), float(r["impact"][0])],
            "critical_mm": [float(ext.x1(e["u_crit"])[0] * 1e3), float(ret.x1(r["u_crit"])[0] * 1e3)]}
    return ((float(ext.x1(e["u"])[0]), float(ext.end[0])), (float(ret.x1(r["u"])[0]), float(ret.end[0])),
            tuple((k, tuple(v)) for k, v in info.items()))

