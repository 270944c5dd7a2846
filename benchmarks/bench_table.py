"""Wall time of the default switching-coordinate table grid, and the proof's share of it.

Run:  python benchmarks/bench_table.py [--quick] [--from-rest]
      python benchmarks/bench_table.py --guarantee default|wide|coarse|heavy [--max-impact M/S] [--mc N]
                                       [--compensate] [--braking-end MM] [--kernel rk4|dopri5]
      python benchmarks/bench_table.py --robust [--grid default|wide|small] [--kernel dopri5|rk4]
      python benchmarks/bench_table.py --programs cutoff-creep [--program-grid programs|default] [--mc N]
                                       [--air N] [--braking-end MM] [--gap F] [--per-cylinder N]

The default grid of ``pneumohil table generate`` (tools.commands.table.DEFAULT_GRID): stroke
300..500 mm step 50, mass 250..350 kg step 50, supply 0.4..0.7 MPa step 0.1 (60 cylinders, both
directions; ``wide``: the 168-cylinder grid 200..500 mm x 100..350 kg that was the default
before issue 20, refused at 0.15 m/s), for the default cycle
(300 ms dwell; ``--from-rest`` for strokes from rest), batched, with the proof between the
nodes (every node, cell centre and 10 random points per cell), against the same grid searched
one cylinder at a time with tools.optimize.critical_braking (from rest, no proof; measured on
a sample and scaled), side by side.

``--guarantee GRID``: the table of the default grid or of issue 20's coarse grid made with its
bound over every cell (refined where the bound is above ``--max-impact``), then per cell the
falsification's least margin (the arrival velocity braking the clearance nearer the cliff) and
largest impact beside the bound, and a Monte Carlo of ``--mc`` random cylinders over the whole
range run as a lockstep bench runs them: how many are above the promise, above the limit, or
turned back; the wall times and the machine floor before and after.

``--robust``: the grid with a 16-corner uncertainty set (mass +-5 %, supply +-3 %, valve dead
times 0..4 ms energising and 0..6 ms releasing: 16 corners and the centre, 17 plants a grid
point), made side by side in one run in-process and on a ``LocalCluster`` of 1 and of 2 worker
processes (127.0.0.1 only), with the seconds a task took, whether the images are the same
bytes, and the machine floor (one RK4 step on one thread) before and after each figure.  Goal
for the default grid: under 5 minutes on this 2-core machine.  ``--grid small`` (3 x 2 x 2)
for a run that fits in a few minutes.

``--programs TEMPLATE``: a table of switching programs (``table generate --program``; the
retract's template the default's, the 4/2) on ``--program-grid`` (``programs``: L 350..450 mm x
m 350..450 kg at 0.6 MPa, about 5 minutes; ``default``: the default grid) with its guarantee,
then a Monte Carlo of ``--mc`` random cylinders of its range run as the bench runs them (two
cycles from rest, the controller's own lookup: impacts against the promise, the holding force
against its margin), and on the first ``--air`` of them the supply air per cycle side by side
(three cycles from rest, ``pneumohil compare``'s figures): the table's programs against the
cushioned drive and the 4/2 braking of the same cylinder (on the paper's valve), the median
saving and the worst point, with the machine floor.  ``--per-cylinder N``: no table; ``N``
random cylinders of the grid's range, each with its own program (the generator's rule for one
node, its proof and falsification) at the largest gap of PER_CYLINDER_GAPS with which it keeps
the limit and its hold, then the same air bill: what a drive made for its one cylinder saves
where the grid's table is refused.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from tools.optimize import critical_braking  # noqa: E402
from tools.commands.table import DEFAULT_GRID  # noqa: E402
from tools.table import GridSpec, generate_table  # noqa: E402


#: the 16-corner set of --robust (tools.robust)
ROBUST_SET = dict(mass=(0.95, 1.05), pressure=(0.97, 1.03), tau_on=(0.0, 0.004), tau_off=(0.0, 0.006), samples=0)


def robust(grid: str, kernel: str) -> None:
    from _floor import rk4_step_us
    from firmware_sim.table import pack
    from tools.distribute import DaskEngine, InlineEngine
    from tools.robust import UncertaintySet
    unc = UncertaintySet(**ROBUST_SET)
    axes = GRIDS[grid] if grid in GRIDS else ((0.2, 0.35, 0.5), (100.0, 350.0), (0.4e6, 0.7e6))
    # the cost of making the table: its promise is printed, not judged (a robust table's light
    # plants hit harder than the bench's 0.15 m/s on the wide grid)
    spec = GridSpec(*axes, uncertainty=unc, method=kernel, max_impact=10.0)
    generate_table(GridSpec((0.3,), (200.0,), (0.6e6,), method=kernel, proof_points=0))   # compiled first
    n = int(np.prod(spec.shape))
    print(f"robust table: grid {spec.shape} = {n} cylinders x {unc.count()} plants (16 corners + centre of "
          f"{ROBUST_SET}), kernel {kernel}, cycles with a 300 ms dwell, proof {spec.proof_points} points a cell")
    images = {}
    for name, make in (("in-process (numba threads)", lambda: InlineEngine()),
                       ("LocalCluster, 1 worker", lambda: DaskEngine("local", 1)),
                       ("LocalCluster, 2 workers", lambda: DaskEngine("local", 2))):
        f0 = rk4_step_us()
        t = time.perf_counter()
        with make() as eng:
            t_up = time.perf_counter() - t
            res = generate_table(spec, engine=eng)
            tasks = eng.tasks
            per_task = float(np.median(eng.task_seconds)) if eng.task_seconds else float("nan")
        dt = time.perf_counter() - t
        f1 = rk4_step_us()
        res.table.metadata["created"] = "-"
        images[name] = pack(res.table)
        print(f"  {name:<27}: {dt:7.1f} s ({t_up:.1f} s to start), {res.strokes} strokes, {tasks} tasks, "
              f"a task's work: median {per_task:.2f} s{' (on numba threads)' if 'in-process' in name else ' (one thread)'}; "
              f"floor {f0:.3f} / {f1:.3f} us per RK4 step before / after")
    first = next(iter(images.values()))
    print(f"  images the same bytes (creation time aside): {all(v == first for v in images.values())}")
    print(f"  promise: {res.table.metadata['promise']}; proof: {res.proof.summary()}")


def _cli_axes(grid: dict) -> tuple:
    """A grid in the CLI's user units ('A:B:STEP') in SI, as ``table generate`` reads it."""
    from tools.commands.table import _axis
    return (_axis(grid["stroke"], "--stroke", 1e-3), _axis(grid["mass"], "--mass", 1.0),
            _axis(grid["pressure"], "--pressure", 1e6))


#: the grid table generate made by default before issue 20 (168 cylinders): refused at 0.15 m/s
WIDE = {"stroke": "200:500:50", "mass": "100:350:50", "pressure": "0.4:0.7:0.1"}

GRIDS = {
    "default": _cli_axes(DEFAULT_GRID),     # table generate's, tools.commands.table.DEFAULT_GRID
    "wide": _cli_axes(WIDE),
    # the grid of issue 20: its old image said "safe: True" and crashed L 450, m 300, pm 0.45
    "coarse": ((0.3, 0.4, 0.5), (200.0, 350.0), (0.4e6, 0.6e6)),
    # where a table for the compensating controller keeps 0.10 m/s (on the default grid 19 of 60
    # nodes hit above it at their own entries even with the late window closed)
    "heavy": _cli_axes({"stroke": "400:500:50", "mass": "300:350:50", "pressure": "0.4:0.7:0.1"}),
}


def monte_carlo(table, n: int, seed: int = 7, cycles: int = 1):
    """n random cylinders over the table's whole range, each run as a lockstep bench runs it
    (``cycles`` cycles from rest, 300 ms dwell, 1 ms scan, 0.2 ms latency, the controller's own lookup;
    for a table made for the compensating controller, that controller: timestamped edges at the
    crossing it predicts from the wire's position and velocity): their largest impacts (n, 2)
    and whether any turned back before arriving: (n, 2 * cycles) impacts, (n,) turned back."""
    from plant import CylinderParams, SampledController, simulate_cycle
    rng = np.random.default_rng(seed)
    lo = np.array([table.stroke[0], table.mass[0], table.pressure[0]])
    hi = np.array([table.stroke[-1], table.mass[-1], table.pressure[-1]])
    ctrl = SampledController(1e-3, 0.2e-3, compensate=table.metadata.get("compensated") is True)
    imp = np.full((n, 2 * cycles), np.inf)
    back = np.zeros(n, dtype=bool)
    for i, (L, m, p) in enumerate(lo + (hi - lo) * rng.random((n, 3))):
        e1, e2, r1, r2 = table.lookup(L, m, p)
        st = simulate_cycle(CylinderParams(L=L, m=m, pm=p), (e1, e2), (r1, r2), cycles=cycles, dwell=0.3,
                            settle=0.5, controller=ctrl, record=False).strokes
        for j, s in enumerate(st):
            imp[i, j] = s.max_impact if s.reached else np.inf
            back[i] |= (not s.reached) or s.rebound > 1e-4
    return imp, back


def guarantee(grid: str, max_impact: float, mc: int, max_points: int, compensate: bool = False,
              kernel: str = "rk4", braking_end: float = 0.0, mc_cycles: int = 1) -> None:
    """Make the table of a grid with its guarantee, then print the falsification per cell and a
    Monte Carlo of ``mc`` cylinders run as the bench runs them, with the floor and wall times."""
    from _floor import rk4_step_us
    from dbc.errors import PromiseError
    generate_table(GridSpec((0.3,), (200.0,), (0.6e6,), method=kernel))   # compile the kernels first
    f0 = rk4_step_us()
    spec = GridSpec(*GRIDS[grid], max_impact=max_impact, max_points=max_points, compensate=compensate, method=kernel,
                    braking_end=braking_end).validate()
    t = time.perf_counter()
    try:
        res = generate_table(spec)
    except PromiseError as e:
        print(f"{grid} grid {spec.shape} at --max-impact {max_impact:g}: REFUSED after {time.perf_counter() - t:.1f} s "
              f"(floor {f0:.3f} / {rk4_step_us():.3f} us per RK4 step): {e}")
        return
    dt = time.perf_counter() - t
    f1 = rk4_step_us()
    md = res.table.metadata
    gu, pr = md["guarantee"], md["promise"]
    fz = res.falsification
    shape = tuple(len(a) for a in (res.table.stroke, res.table.mass, res.table.pressure))
    print(f"{grid} grid {spec.shape}{' for the compensating controller' if compensate else ''}"
          f"{f', braking to {braking_end * 1e3:g} mm before the end' if braking_end else ''}, kernel {kernel}, "
          f"at --max-impact "
          f"{max_impact:g}: made in {dt:.1f} s ({res.strokes} strokes; "
          f"bound {dt - res.proof_seconds:.1f} s, proof + falsification {res.proof_seconds:.1f} s), floor "
          f"{f0:.3f} / {f1:.3f} us per RK4 step before / after")
    print(f"  grid after refinement {shape} ({gu['refinement_rounds']} rounds, {gu['cliffs_searched']} cliffs), "
          f"interpolation error <= {gu['interpolation_error_mm']} mm, bound: every impact <= "
          f"{gu['bound_max_impact_m_s']} m/s; promise {pr}")
    print(f"  falsification: {fz.strokes} strokes ({fz.evaluations} points, converged: {not fz.exhausted}), "
          f"{len(fz.failures)} counter-examples; per cell (extend, retract):")
    for ci, c in enumerate(fz.cells):
        box = " ".join(f"{a[k[0]] * f:g}..{a[k[1]] * f:g}" for a, k, f in
                       zip((res.table.stroke, res.table.mass, res.table.pressure), c, (1e3, 1.0, 1e-6)))
        print(f"    L,m,pm {box}: least arrival v braking the clearance nearer "
              f"{fz.least_near_v[ci, 0]:.4f} / {fz.least_near_v[ci, 1]:.4f} m/s, largest impact "
              f"{fz.max_impact[ci, 0]:.4f} / {fz.max_impact[ci, 1]:.4f} m/s, bound "
              f"{gu['cell_impact_m_s'][2 * ci]:.4f} / {gu['cell_impact_m_s'][2 * ci + 1]:.4f}")
    t = time.perf_counter()
    imp, back = monte_carlo(res.table, mc, cycles=mc_cycles)
    dmc = time.perf_counter() - t
    worst = float(np.max(imp))
    per = ", ".join(f"{float(np.max(imp[:, j])):.4f}" for j in range(imp.shape[1]))
    print(f"  Monte Carlo, {mc} random cylinders as the bench runs them, {mc_cycles} cycle(s) from rest ({dmc:.1f} s, "
          f"floor {rk4_step_us():.3f} us): largest impact of each stroke of the cycles {per}; "
          f"largest impact {worst:.4f} m/s (promise {pr['max_impact_m_s']}), {int(np.sum(np.max(imp, axis=1) > pr['max_impact_m_s']))} "
          f"above the promise, {int(np.sum(np.max(imp, axis=1) > max_impact))} above the limit {max_impact:g}, "
          f"{int(back.sum())} turned back; above 0.15 m/s: {int(np.sum(np.max(imp, axis=1) > 0.15))}")


PROGRAM_GRIDS = {"programs": ((0.35, 0.45), (350.0, 450.0), (0.6e6,)), "default": GRIDS["default"]}


def programs(template: str, grid: str, mc: int, air: int, braking_end: float, max_impact: float,
             gap: float | None = None, cycles: int = 2, robust_set: bool = False,
             retract_hold: str | None = None) -> None:
    """The table of programs of ``grid`` with its guarantee, its Monte Carlo, its air bill;
    ``robust_set``: a robust table over :data:`ROBUST_SET`, each Monte Carlo cylinder a plant of
    the set drawn at random (its corners and centre), the air bill the nominal plant's."""
    from _floor import rk4_step_us
    from dbc.errors import PromiseError
    from dbc.valves import PORTS
    from plant import CylinderParams, SampledController
    from plant.layout import P1, P2
    from plant.program import simulate_program_cycle
    from tools.programs import plant_program
    f0 = rk4_step_us()
    from tools.robust import UncertaintySet
    unc = UncertaintySet(**ROBUST_SET) if robust_set else None
    spec = GridSpec(*PROGRAM_GRIDS[grid], program=template, braking_end=braking_end, method="dopri5",
                    max_impact=max_impact, gap=None if gap is None else (gap, None), uncertainty=unc,
                    retract_hold=retract_hold).validate()
    what = f"robust over {unc.count()} plants ({ROBUST_SET}) " if unc is not None else ""
    t = time.perf_counter()
    try:
        res = generate_table(spec, CylinderParams(valve=PORTS))
    except PromiseError as e:
        print(f"programs {template} {what}on the {grid} grid {spec.shape}: REFUSED after {time.perf_counter() - t:.1f} s "
              f"(floor {f0:.3f} / {rk4_step_us():.3f} us per RK4 step): {e}")
        return
    dt = time.perf_counter() - t
    tab = res.table
    md = tab.metadata
    gu, pr = md["guarantee"], md["promise"]
    print(f"programs {tab.program} {what}on the {grid} grid {spec.shape}, gap {spec.rule.gap[0]} of the travel, braking end "
          f"{braking_end * 1e3:g} mm: made in "
          f"{dt:.1f} s ({res.strokes} strokes), floor {f0:.3f} / {rk4_step_us():.3f} us per RK4 step before / after")
    print(f"  grid after refinement {tab.entries.shape[:3]}, bound: every impact <= {gu['bound_max_impact_m_s']} m/s; "
          f"falsification {gu['falsification']['strokes']} strokes, {gu['falsification']['counter_examples']} "
          f"counter-examples; promise {pr}")
    pe, pr_ = plant_program(tab.program, PORTS, "extend"), plant_program(tab.program, PORTS, "retract")
    ctrl = SampledController(1e-3, 0.2e-3, 1e-5)
    rng = np.random.default_rng(7)
    lo = np.array([tab.stroke[0], tab.mass[0], tab.pressure[0]])
    hi = np.array([tab.stroke[-1], tab.mass[-1], tab.pressure[-1]])
    pts = lo + (hi - lo) * rng.random((mc, 3))
    imp, hold, back = np.zeros(mc), np.zeros(mc), 0
    t = time.perf_counter()
    plants = unc.points()[:-unc.samples or None] if unc is not None else None     # its corners and centre
    for i, (L, m, p) in enumerate(pts):
        cyl = CylinderParams(valve=PORTS, L=L, m=m, pm=p)
        e, r = tab.lookup_program(L, m, p)
        if plants is not None:
            cyl = UncertaintySet.apply(cyl, plants[rng.integers(len(plants))])
        st = simulate_program_cycle(cyl, (pe, list(e)), (pr_, list(r)), cycles=cycles, dwell=0.3, settle=0.5,
                                    controller=ctrl).strokes
        imp[i] = max(s.max_impact if s.reached else np.inf for s in st)
        back += _turned_back(st)
        hold[i] = min((s.final_state[P1] * cyl.F1 - s.final_state[P2] * cyl.F2 - cyl.P)
                      * (1 if s.direction == "extend" else -1) for s in st)
    dmc = time.perf_counter() - t
    if mc < 1:
        print("  no Monte Carlo (--mc 0), no air bill (it runs on the Monte Carlo's cylinders)")
        return
    print(f"  Monte Carlo, {mc} random cylinders{' (each a random corner or the centre of the set)' if unc else ''} "
          f"as the bench runs them, {cycles} cycles from rest ({dmc:.1f} s): largest "
          f"impact {imp.max():.4f} m/s (promise {pr['max_impact_m_s']}), {int(np.sum(imp > pr['max_impact_m_s']))} "
          f"above the promise, {int(np.sum(imp > 0.15))} above 0.15 m/s, {back} turned back; least holding force "
          f"{hold.min():.0f} N beyond the load (margin {pr['hold_margin_n']} N), {int(np.sum(hold < pr['hold_margin_n']))} "
          "below it")
    t = time.perf_counter()
    rows = [_air_row(L, m, p, *tab.lookup_program(L, m, p), (pe, pr_)) for L, m, p in pts[:air]]
    _air_line(rows, f"air, {len(rows)} of them, 3 cycles from rest ({time.perf_counter() - t:.1f} s): the table's "
                    "programs", max_impact)


def _air_row(L, m, p, e, r, progs) -> tuple:
    """(L, m, pm, the program's supply air a cycle, the cushioned drive's, the 4/2 braking's [kg],
    the program's largest impact [m/s], whether a stroke turned back) over three cycles from rest
    under the lockstep bench's sampled controller, ``pneumohil compare``'s figures beside."""
    from dbc.valves import PORTS
    from plant import CylinderParams, SampledController
    from plant.program import simulate_program_cycle
    from tools.compare import compare
    cyl = CylinderParams(valve=PORTS, L=L, m=m, pm=p)
    st = simulate_program_cycle(cyl, (progs[0], list(e)), (progs[1], list(r)), cycles=3, dwell=0.3, settle=0.3,
                                controller=SampledController(1e-3, 0.2e-3, 1e-5)).strokes
    c = compare(CylinderParams(L=L, m=m, pm=p), cycles=3)
    return (L, m, p, sum(s.air_supply for s in st) / 3, c.cushioned["air_supply_kg_per_cycle"],
            c.braking["air_supply_kg_per_cycle"], max(s.max_impact if s.reached else np.inf for s in st),
            _turned_back(st))


def _turned_back(strokes) -> bool:
    """A stroke of the run did not arrive, or travelled back more than 0.1 mm before it did."""
    return any((not s.reached) or s.rebound > 1e-4 for s in strokes)


def _air_line(rows: list, what: str, limit: float = 0.15) -> None:
    """The air bill of :func:`_air_row`'s rows: medians, the saving, the worst point."""
    if not rows:
        return
    from plant import CylinderParams
    from plant.simulate import NORMAL_DENSITY_CONDITIONS
    a = np.array([r[:7] for r in rows], dtype=float)
    vs_cush, vs_42 = 100 * (1 - a[:, 3] / a[:, 4]), 100 * (1 - a[:, 3] / a[:, 5])
    w = int(np.argmin(vs_cush))
    T, p0 = NORMAL_DENSITY_CONDITIONS
    nl = 1e3 * CylinderParams().R * T / p0          # kg -> NL (ISO 8778), as pneumohil compare
    print(f"  {what} {np.median(a[:, 3]) * nl:.2f} NL a cycle (median), the cushioned drive "
          f"{np.median(a[:, 4]) * nl:.2f}, the 4/2 braking {np.median(a[:, 5]) * nl:.2f}; saved against the cushioned "
          f"drive: median {np.median(vs_cush):.1f} %, worst {vs_cush[w]:.1f} % (L {a[w, 0] * 1e3:.1f} mm, m "
          f"{a[w, 1]:.1f} kg, pm {a[w, 2] * 1e-6:.3f} MPa), best {vs_cush.max():.1f} %; against the 4/2 braking: "
          f"median {np.median(vs_42):.1f} %, worst {vs_42.min():.1f} %; largest impact {a[:, 6].max():.4f} m/s, "
          f"{sum(bool(r[7]) for r in rows)} turned back")
    for r in rows:
        if r[6] > limit or r[7]:
            print(f"    L {r[0] * 1e3:.1f} mm, m {r[1]:.1f} kg, pm {r[2] * 1e-6:.3f} MPa: largest impact {r[6]:.4f} m/s"
                  f"{', turned back' if r[7] else ''}" + (f" ({r[8]})" if len(r) > 8 else ""))


#: the gaps the per-cylinder programs try, largest first (the largest a cylinder takes saves most)
PER_CYLINDER_GAPS = (0.4, 0.35, 0.3, 0.25, 0.2, 0.15, 0.1)


def per_cylinder(template: str, grid: str, n: int, braking_end: float, max_impact: float) -> None:
    """``n`` random cylinders of ``grid``'s range, each with its own program: the table
    generator's rule for one node (its cliff, its late window, its hold; the proof and the
    falsification of that one node) at the largest gap of PER_CYLINDER_GAPS it keeps
    ``max_impact`` and the holding margin with; then its air bill, run as the bench runs it."""
    from _floor import rk4_step_us
    from dbc.errors import ParameterError, TableError
    from dbc.valves import PORTS
    from plant import CylinderParams
    from tools.programs import plant_program
    f0 = rk4_step_us()
    axes = PROGRAM_GRIDS[grid]
    lo = np.array([axes[0][0], axes[1][0], axes[2][0]])
    hi = np.array([axes[0][-1], axes[1][-1], axes[2][-1]])
    pts = lo + (hi - lo) * np.random.default_rng(7).random((n, 3))
    rows, gaps, none = [], [], []
    t = time.perf_counter()
    for L, m, p in pts:
        for gap in PER_CYLINDER_GAPS:
            spec = GridSpec((float(L),), (float(m),), (float(p),), program=template, braking_end=braking_end,
                            method="dopri5", max_impact=max_impact, gap=(gap, None)).validate()
            try:
                tab = generate_table(spec, CylinderParams(valve=PORTS)).table
            except (TableError, ParameterError):      # too hard, too weak a hold, or no arrival at all
                continue
            progs = (plant_program(tab.program, PORTS, "extend"), plant_program(tab.program, PORTS, "retract"))
            rows.append(_air_row(L, m, p, *tab.lookup_program(L, m, p), progs) + (f"gap {gap:g}",))
            gaps.append(gap)
            break
        else:
            none.append((L, m, p))
    print(f"programs {template}, one a cylinder, on {n} random cylinders of the {grid} grid's range "
          f"(L {lo[0] * 1e3:g}..{hi[0] * 1e3:g} mm, m {lo[1]:g}..{hi[1]:g} kg, pm {lo[2] * 1e-6:g}..{hi[2] * 1e-6:g} "
          f"MPa; {time.perf_counter() - t:.1f} s, floor {f0:.3f} / {rk4_step_us():.3f} us per RK4 step before / "
          f"after): the largest gap each keeps {max_impact:g} m/s and its hold with: "
          + ", ".join(f"{g:g}: {gaps.count(g)}" for g in PER_CYLINDER_GAPS if gaps.count(g))
          + (f"; none of {PER_CYLINDER_GAPS} for {len(none)}: " + "; ".join(
              f"L {L * 1e3:.1f} mm, m {m:.1f} kg, pm {p * 1e-6:.3f} MPa" for L, m, p in none[:4]) if none else ""))
    _air_line(rows, f"air, {len(rows)} of them, 3 cycles from rest: the programs", max_impact)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--guarantee", choices=tuple(GRIDS),
                    help="make this grid's table with its guarantee, then its falsification per cell and a "
                         "Monte Carlo as the bench runs it")
    ap.add_argument("--max-impact", type=float, default=0.15, help="of --guarantee (default 0.15 m/s)")
    ap.add_argument("--mc", type=int, default=1000, help="random cylinders of --guarantee's Monte Carlo")
    ap.add_argument("--mc-cycles", type=int, default=2,
                    help="cycles from rest each of the Monte Carlo's cylinders runs (default 2: the second "
                         "cycle's strokes start from what the cycle leaves)")
    ap.add_argument("--max-points", type=int, default=1000, help="of --guarantee's refinement")
    ap.add_argument("--compensate", action="store_true",
                    help="of --guarantee: the table for the compensating controller, and its Monte Carlo with it")
    ap.add_argument("--braking-end", type=float, default=0.0, metavar="MM",
                    help="of --guarantee: the braking end this far before the end of the stroke (table generate "
                         "--braking-end)")
    ap.add_argument("--quick", action="store_true", help="a 2 x 2 x 2 grid")
    ap.add_argument("--from-rest", action="store_true", help="strokes from rest instead of the default cycle")
    ap.add_argument("--robust", action="store_true", help="the grid with a 16-corner uncertainty set, in-process "
                                                          "and on LocalCluster with 1 and 2 workers; with --programs: "
                                                          "its table of programs robust over that set")
    ap.add_argument("--grid", choices=("default", "wide", "small"), default="default",
                    help="of --robust (wide: the 168-point grid that was the default before issue 20)")
    ap.add_argument("--kernel", choices=("dopri5", "rk4"), default=None,
                    help="of --robust (default dopri5) and --guarantee (default rk4, table generate's)")
    ap.add_argument("--programs", metavar="TEMPLATE",
                    help="a table of switching programs of this template (cutoff-creep, cutoff, 4/2), its "
                         "guarantee, its Monte Carlo and its air bill against the cushioned drive and the 4/2")
    ap.add_argument("--program-grid", choices=tuple(PROGRAM_GRIDS), default="programs", help="of --programs")
    ap.add_argument("--gap", type=float, default=None, help="of --programs (default: the template's)")
    ap.add_argument("--retract-hold", default=None, metavar="STATE",
                    help="of --programs: the retract's hold (table generate --retract-hold; default its template's)")
    ap.add_argument("--air", type=int, default=40, help="of --programs: cylinders of the Monte Carlo whose air is "
                                                        "compared (default 40)")
    ap.add_argument("--per-cylinder", type=int, default=0, metavar="N",
                    help="of --programs: instead of a table, N random cylinders of --program-grid's range, each "
                         "with its own program at the largest gap it keeps the limit and its hold with")
    args = ap.parse_args()
    for name in ("mc", "air", "mc_cycles", "max_points", "per_cylinder"):
        if getattr(args, name) < (1 if name in ("mc_cycles", "max_points") else 0):
            ap.error(f"--{name.replace('_', '-')} must be a whole number >= "
                     f"{1 if name in ('mc_cycles', 'max_points') else 0}, got {getattr(args, name)}")
    if args.per_cylinder and not args.programs:
        ap.error("--per-cylinder is of --programs TEMPLATE")
    if args.per_cylinder and (args.gap is not None or any(getattr(args, n) != ap.get_default(n)
                                                          for n in ("mc", "mc_cycles", "air"))):
        ap.error("--per-cylinder chooses each cylinder's gap and runs no Monte Carlo: --gap, --mc, --mc-cycles and "
                 "--air are of the table's run")
    if args.programs and args.per_cylinder:
        per_cylinder(args.programs, args.program_grid, args.per_cylinder,
                     (0.75 if args.braking_end == 0.0 and args.programs == "cutoff-creep" else args.braking_end) * 1e-3,
                     args.max_impact)
        return
    if args.programs:
        programs(args.programs, args.program_grid, args.mc, args.air,
                 (0.75 if args.braking_end == 0.0 and args.programs == "cutoff-creep" else args.braking_end) * 1e-3,
                 args.max_impact, args.gap, args.mc_cycles, args.robust, args.retract_hold)
        return
    args.kernel_given = args.kernel is not None
    args.kernel = args.kernel or "dopri5"
    if args.guarantee:
        guarantee(args.guarantee, args.max_impact, args.mc, args.max_points, args.compensate,
                  args.kernel if args.kernel_given else "rk4", args.braking_end * 1e-3, args.mc_cycles)
        return
    if args.robust:
        robust(args.grid, args.kernel)
        return
    dwell = None if args.from_rest else 0.3
    if args.quick:
        spec = GridSpec((0.3, 0.5), (250.0, 350.0), (0.4e6, 0.7e6), dwell=dwell)
    else:
        spec = GridSpec(*GRIDS["default"], dwell=dwell)
    generate_table(GridSpec((0.3,), (200.0,), (0.6e6,)))   # compile the kernels first
    t = time.perf_counter()
    res = generate_table(spec)
    dt = time.perf_counter() - t
    n = int(np.prod(spec.shape))
    cyl = spec.cylinders()
    sample = cyl[:: max(1, len(cyl) // 6)][:6]
    t = time.perf_counter()
    for p in sample:
        for d in ("extend", "retract"):
            critical_braking(p, d)
    per = (time.perf_counter() - t) / len(sample)
    cycle = "from rest" if dwell is None else f"cycles with a {dwell * 1e3:g} ms dwell"
    print(f"table grid {spec.shape} = {n} cylinders x 2 directions, {cycle}: {dt:6.1f} s batched, "
          f"of which the proof {res.proof_seconds:.1f} s ({res.proof_seconds / dt:.0%}) "
          f"({res.strokes} strokes, {res.strokes / dt:.0f} strokes/s)")
    print(f"  proof: {res.proof.summary()}; cells lowered in {res.corrections} round(s)")
    print(f"  promise: {res.table.metadata['promise']}")
    print(f"  for comparison, the old work only (from rest, no proof) one cylinder at a time "
          f"(critical_braking, {len(sample)} sampled): {per:.2f} s per cylinder, ~{per * n:.0f} s for the grid")
    print(f"  fit of extend x1/L: rms {res.fit['rms_error']:.2e}, max {res.fit['max_error']:.2e}")


if __name__ == "__main__":
    main()
