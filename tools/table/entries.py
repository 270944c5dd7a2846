"""The entries of a table's grid points: the cliff and the target of every cylinder of a batch
from every start state of the operating cycle (:func:`tools.cliff.search`, the plants of a
robust table's set as one group), the entry's braking distance, its figures on time and late,
and the memo of the cylinders searched (by their grid key)."""
from __future__ import annotations

import functools

import numpy as np

from plant import CylinderParams
from plant.model import initial_state
from tools import cliff
from tools.cliff import Braking, Strokes

from .engine import RunnerStrokes
from .spec import GridSpec

def _over_plants(a, nv, reduce):
    """Reduce (nv * n,) plant-major values over the nv plants of each cylinder and repeat the
    result for every plant again (nv = 1: the values themselves)."""
    a = np.asarray(a)
    return np.tile(reduce(a.reshape(nv, -1), axis=0), nv)


def _states_after(st: RunnerStrokes, d: Braking, u, y0, dwell, latch):
    """The state a stroke of braking distance u from y0 (None: rest) and the dwell after it
    leave: where the next stroke of the cycle starts."""
    return st.run(d, u[:, None], y0, dwell, latch=latch)["y_end"][:, 0]


class LateEnd(Strokes):
    """Strokes that arrive only where they also arrive with their braking end switched late: the
    controller sees the braking end cross in a scan of its own and switches one scan plus the
    latency after it (``period``), at most that window times the crossing speed further on, and
    braking that much longer turns back strokes that on time just arrive.  A table whose braking
    end lies before the end of the stroke (``GridSpec.braking_end``: the 4/2's x2, a program's
    coordinate after its braking coordinate) finds its cliffs with these, so that the cliff the
    entries keep their clearance from, and that the bound interpolates between the nodes and the
    edges' midpoints (:mod:`tools.guarantee`), is the lateness corner's where it is the earlier:
    a proof's points check that corner too, but only at points.  Each stroke is run on time and
    then with its braking end moved its own crossing speed (the on-time stroke's, the speed there
    is no more) times ``period`` later; everything but ``ok`` is the on-time stroke's, and a
    stroke whose late corner turns back is reported as one that does not arrive."""

    def __init__(self, st: RunnerStrokes, ncoords: int, brake: int, period: float):
        super().__init__(st.simulate, st.progress, st.counter)
        self.st, self.runner, self.nc, self.brake, self.period = st, st.runner, ncoords, brake, period

    def run(self, d: Braking, U, y0=None, hold=0.0, x2=None, latch=0.0, arrival_only=False, impacts_only=False,
            shift=None) -> dict:
        r = self.st.run(d, U, y0, hold, x2, latch, arrival_only, impacts_only, shift)
        vsw = np.nan_to_num(np.asarray(r["vswitch"], dtype=float), nan=0.0)
        late = np.zeros(np.shape(U) + (self.nc,)) if shift is None else \
            np.array(np.broadcast_to(shift, np.shape(U) + (self.nc,)), dtype=float)
        late[..., self.brake + 1:] += (vsw * self.period)[..., None]
        ask = r["ok"] & (vsw > 0)
        if not np.any(ask):
            return r
        rows = np.flatnonzero(ask.any(axis=1))
        lr = self.st.run(d.take(rows), np.asarray(U, dtype=float)[rows], None if y0 is None else np.asarray(y0)[rows],
                         hold, None if x2 is None else np.asarray(x2)[rows], latch, True, True, late[rows])
        ok = r["ok"].copy()
        ok[rows] &= lr["ok"] | ~ask[rows]
        out = dict(r, ok=ok)
        out["v"] = np.where(ok, r["v"], np.nan)
        out["impact"] = np.where(ok, r["impact"], np.inf)
        return out


def _late_end(st: RunnerStrokes, spec: GridSpec, direction: str):
    """The strokes a direction's cliffs are searched with: :class:`LateEnd` where its braking end
    lies before the end of the stroke, else ``st``."""
    if not spec.braking_end:
        return st
    rule = st.runner.rule
    if rule is None:
        return LateEnd(st, 2, 0, spec.late_window)
    p = rule.program(direction)
    return LateEnd(st, p.ncoords, p.brake - 1, spec.late_window) if p.ncoords > p.brake else st


def _cliffs(st: RunnerStrokes, d: Braking, spec: GridSpec, y0, nv: int, memo: dict, target: bool = True, prior=None):
    """:func:`tools.cliff.search` for every row of d from y0, the nv plants of each cylinder as
    one group (plant-major rows); the same search (direction and start states) is made once.
    A row whose exact cliff an earlier search of the same stroke found starts there; one with a
    ``prior`` (lo, hi) bracket (an edge's midpoint: around the chord of its ends' cliffs) starts
    from it where its two strokes confirm it (lo arrives, hi turns back), else it is scanned."""
    key = (d.direction, None if y0 is None else np.asarray(y0, dtype=float).tobytes(), target)
    runner = st.runner
    st = _late_end(st, spec, d.direction)
    if key not in memo:
        groups = np.arange(len(d)) % (len(d) // nv) if nv > 1 else None
        rows = _cliff_keys(d, y0, spec, isinstance(st, LateEnd))
        known = runner.cliffs
        got = [known.get(r) if known is not None else None for r in rows]
        kb = (np.array([np.nan if g is None else g[0] for g in got]), np.array([np.nan if g is None else g[1]
                                                                               for g in got]))
        if prior is not None:
            lo, hi = (np.asarray(v, dtype=float) for v in prior)
            ask = np.flatnonzero(np.isnan(kb[0]) & np.isfinite(lo) & np.isfinite(hi) & (hi > lo))
            if ask.size:
                r = st.run(d.take(ask), np.stack([lo[ask], hi[ask]], axis=1), None if y0 is None else y0[ask],
                           arrival_only=True)
                good = ask[r["ok"][:, 0] & ~r["ok"][:, 1]]
                kb[0][good], kb[1][good] = lo[good], hi[good]
        c = cliff.search(d, st, target_velocity=spec.target_velocity, resolution=spec.resolution, y0=y0,
                         groups=groups, k=runner.k_section, target=target, known=kb)
        if known is not None:      # the exact cliffs, for a later search of the same strokes
            for r, a, b in zip(rows, c.u_crit, c.u_bad):
                if b - a <= spec.resolution:
                    known[r] = (float(a), float(b))
        memo[key] = c
    return memo[key]


def _cliff_keys(d: Braking, y0, spec: GridSpec, late_end: bool = False) -> list:
    """What makes a row's cliff the same in another search: the cylinder, the direction, its
    start state, the braking end, the cliff's resolution, whether it is the late braking end's
    (:class:`LateEnd`: its late window)."""
    ys = [None] * len(d) if y0 is None else [row.tobytes() for row in np.asarray(y0, dtype=float)]
    late = spec.late_window if late_end else None
    return [(d.direction, p, y, d.end_offset, spec.resolution, late) for p, y in zip(d.params, ys)]


def _entries(st: RunnerStrokes, d: Braking, spec: GridSpec, states, nv=1, memo=None, full: bool = True, priors=None):
    """Table braking distances for one direction, safe from every start state in ``states``
    (each (n, NSTATE) or None for rest) and, for a robust table, for every one of the ``nv``
    plants of each cylinder (d's rows plant-major); velocities on time and late, largest
    impact (the worst over the plants).  ``full`` False: the cliff only (what the bound needs of
    the edges' midpoints: no target, no figures; the entry the clearance below the cliff).
    ``priors``: {(direction, start state index): (lo, hi)} brackets to try before a cliff's
    scan (:func:`_cliffs`)."""
    memo = {} if memo is None else memo
    parts = [_cliffs(st, d, spec, y0, nv, memo, full, None if priors is None else priors.get((d.direction, s)))
             for s, y0 in enumerate(states)]
    each = [c.u_crit for c in parts]
    if not full:
        u_crit = _over_plants(np.min([c.u_crit for c in parts], axis=0), nv, np.min)
        delta = _over_plants(np.max([c.vmax for c in parts], axis=0), nv, np.max) * (spec.late_window)
        nan = np.full(len(d), np.nan)
        return {"u_each": each, "u_crit": u_crit, "u_target": u_crit, "u": np.maximum(u_crit - spec.cliff_clearance, 0.0),
                "delta": delta, "v_on_time": nan, "v_worst": nan, "impact": nan}
    u_crit = _over_plants(np.min([c.u_crit for c in parts], axis=0), nv, np.min)
    u_target = _over_plants(np.max([c.u_target for c in parts], axis=0), nv, np.max)
    delta = _over_plants(np.max([c.vmax for c in parts], axis=0), nv, np.max) * (spec.late_window)
    u_table = np.maximum(np.minimum(u_target + delta, u_crit - spec.cliff_clearance), 0.0)
    hold = max(spec.dwell or 0.0, spec.settle)
    v_on = np.zeros(len(d))
    v_late = np.zeros(len(d))
    imp = np.zeros(len(d))
    for y0 in states:
        r = st.run(d, np.stack([u_table, np.maximum(u_table - delta, 0.0)], axis=1), y0, hold,
                   latch=spec.late_window, impacts_only=True)
        v_on = np.fmax(v_on, np.where(r["ok"][:, 0], r["v"][:, 0], np.nan))
        v_late = np.fmax(v_late, np.where(r["ok"][:, 1], r["v"][:, 1], np.nan))
        imp = np.maximum(imp, r["impact"].max(axis=1))
    v_on, v_late = _over_plants(v_on, nv, np.fmax.reduce), _over_plants(v_late, nv, np.fmax.reduce)
    imp = _over_plants(imp, nv, np.max)
    return {"u_each": each, "u_crit": u_crit, "u_target": u_target, "u": u_table, "delta": delta,
            "v_on_time": v_on, "v_worst": v_late, "impact": imp}


def _cycle_entries(st: RunnerStrokes, params, spec: GridSpec, nv=1, full: bool = True, priors=None):
    """Both directions' entries for the spec's operating cycle (``nv`` plants per cylinder,
    plant-major: one entry for all of them; ``full`` False: the cliffs only, :func:`_entries`)."""
    ext, ret = spec.braking(params, "extend"), spec.braking(params, "retract")
    memo = {}
    _entries_ = functools.partial(_entries, full=full, priors=priors)
    if spec.dwell is None:
        e, r = _entries_(st, ext, spec, [None], nv, memo), _entries_(st, ret, spec, [None], nv, memo)
        e["states"], r["states"] = [None], [None]
        return e, r
    rest = np.array([initial_state(p, "extend") for p in params])
    lat = spec.late_window
    # a table of programs holds its end on air the program trapped (cutoff-creep's CE: chamber 1
    # closed since its cutoff), so the next stroke starts from a state that depends on where the
    # stroke before switched: from the states after it switched on time and a late window late
    # (the controller's own lateness; and the bound's and the proof's lowering of the entries,
    # which are within it).  The 4/2's hold refills the chamber from the supply whatever came
    # before: on time only, as before.
    late = spec.program is not None

    def after(d: Braking, x: dict, starts: list) -> list:
        u = [x["u"]] + ([np.maximum(x["u"] - x["delta"], 0.0)] if late else [])
        return [_states_after(st, d, v, y0, spec.dwell, lat) for y0 in starts for v in u]
    # round 0: the first extend from rest, and the retract after it
    e0 = _entries_(st, ext, spec, [rest], nv, memo)
    r0 = after(ext, e0, [rest])
    q0 = _entries_(st, ret, spec, r0, nv, memo)
    s_e = after(ret, q0, r0[:1])
    # round 1: extends from rest (the search of round 0) and from the cycle's states, retracts after each
    e1 = _entries_(st, ext, spec, [rest] + s_e, nv, memo)
    r1 = after(ext, e1, [rest] + s_e[:1])
    q1 = _entries_(st, ret, spec, r1, nv, memo)
    e1["states"], q1["states"] = [rest] + s_e, r1     # where the strokes start (plant-major rows)
    return e1, q1


def _key(q) -> tuple:
    return tuple(round(float(v), 9) for v in q)


#: a midpoint's prior bracket: the chord of its ends' cliffs, widened by half their difference
#: and this [m] on either side
PRIOR_WIDTH = 1e-3


def _cylinder_data(st: RunnerStrokes, spec: GridSpec, base: CylinderParams, keys, memo: dict, full: bool = True,
                   ends: dict | None = None) -> None:
    """The cycle's entries of every cylinder of ``keys`` not in ``memo``, one batch:
    memo[key][direction] = {u_crit, u_target, delta, v_on_time, v_worst, impact, states, plants}
    (the worst over the plants of a robust table's set; states and plants one row a plant).
    ``full`` False: the cliffs only (the edges' midpoints); a node needs the whole entry.
    ``ends``: {key: (key a, key b)}, the nodes of a midpoint's edge (in the memo): its cliff
    searches start from a bracket around their chord."""
    todo = list(dict.fromkeys(k for k in keys if k not in memo or (full and not memo[k]["full"])))
    if not todo:
        return
    params = [base.replace(L=L, m=m, pm=p, P=float(spec.load)) for L, m, p in todo]
    unc = spec.uncertainty
    nv = 1 if unc is None else unc.count()
    plants = unc.plants(params) if unc is not None else params
    e, r = _cycle_entries(st, plants, spec, nv, full, _priors(todo, nv, memo, ends))
    n = len(todo)
    for j, key in enumerate(todo):
        rows = j + n * np.arange(nv)
        memo[key] = {"full": full} | {d: {**{k: float(v[j]) for k, v in x.items() if k not in ("states", "u_each")},
                         "states": [None if y is None else np.asarray(y)[rows] for y in x["states"]],
                         "u_each": [np.asarray(u)[rows] for u in x["u_each"]],
                         "plants": [plants[i] for i in rows]}
                     for d, x in (("extend", e), ("retract", r))}


def _priors(todo: list, nv: int, memo: dict, ends: dict | None):
    """The prior brackets of the cliffs of ``todo`` (plant-major rows, nan where a cylinder has
    no ends in the memo): {(direction, start state index): (lo, hi)}."""
    if not ends:
        return None
    out = {}
    for d in ("extend", "retract"):
        for s in range(MAX_STATES):
            lo, hi = np.full((nv, len(todo)), np.nan), np.full((nv, len(todo)), np.nan)
            for j, key in enumerate(todo):
                ab = ends.get(key)
                if ab is None or any(k not in memo or len(memo[k][d].get("u_each", ())) <= s for k in ab):
                    continue
                ua, ub = memo[ab[0]][d]["u_each"][s], memo[ab[1]][d]["u_each"][s]
                mid, half = (ua + ub) / 2, np.abs(ua - ub) / 2 + PRIOR_WIDTH
                lo[:, j], hi[:, j] = np.maximum(mid - half, 0.0), mid + half
            out[(d, s)] = (lo.reshape(-1), hi.reshape(-1))
    return out


#: the most start states a direction's entries are searched from (:func:`_cycle_entries`: a
#: table of programs' retract from the states after the extend on time and late, from rest and
#: in the cycle)
MAX_STATES = 4


def _grid_keys(axes) -> list:
    return [_key(q) for q in np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)]

