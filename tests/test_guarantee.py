"""The table's guarantee over each whole cell (tools.guarantee), the falsification's search
(tools.falsify), and the promise the limit holds (table generate / install / the controller)."""
import itertools

import numpy as np
import pytest

from dbc.errors import PromiseError
from firmware_sim.table import CoordinateTable, check_promise
from tools.falsify import cells_of, falsify
from tools.guarantee import cell_bound, corners_and_midpoints, edge_midpoints, splits


def _trilinear(axes, values, q):
    """An independent trilinear interpolation (scipy's RegularGridInterpolator)."""
    from scipy.interpolate import RegularGridInterpolator
    return RegularGridInterpolator(axes, values, method="linear")(q)


def _cliff(q):
    """A bent cliff [m] over (L [m], m [kg], pm [Pa]): convex in pm, an S in m, a dip in L."""
    L, m, p = q[..., 0], q[..., 1], q[..., 2]
    return (0.02 + 0.004 * ((L - 0.44) / 0.1) ** 2 + 0.003 * np.tanh((m - 275) / 40)
            + 0.006 * (0.4e6 / p) ** 3)


AXES = [np.array([0.3, 0.4, 0.5]), np.array([200.0, 275.0, 350.0]), np.array([0.4e6, 0.5e6, 0.6e6])]


def _bound(axes, f, safety):
    g = f(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1))
    return g, cell_bound(axes, g, [None if m is None else f(m) for m in edge_midpoints(axes)], safety)


def test_the_lowered_lookup_never_crosses_a_quadratic_cliff_anywhere_in_its_cells():
    # on a cliff quadratic along every axis the midpoint estimate is exact: with safety 1 the
    # lowered interpolant stays below the cliff at every one of 20 000 points, and the bound
    # is tight (the largest excess found is within 3 % of E+)
    def f(q):
        return 0.02 + 30 * (q[..., 0] - 0.41) ** 2 + 1e-7 * (q[..., 1] - 260) ** 2 + 4e-15 * (q[..., 2] - 0.45e6) ** 2
    g, b = _bound(AXES, f, 1.0)
    u = g - b.node_lowering
    rng = np.random.default_rng(3)
    q = np.array([a[0] for a in AXES]) + rng.random((20000, 3)) * np.array([a[-1] - a[0] for a in AXES])
    excess = _trilinear(AXES, g, q) - f(q)
    assert np.all(_trilinear(AXES, u, q) <= f(q) + 1e-12)
    assert excess.max() <= b.e_plus.max() * (1 + 1e-9)
    assert excess.max() >= 0.97 * b.e_plus.max()


def test_the_bound_holds_between_the_samples_of_a_bent_cliff_with_the_safety_factor():
    g, b = _bound(AXES, _cliff, 2.0)
    u = g - b.node_lowering
    rng = np.random.default_rng(5)
    q = np.array([a[0] for a in AXES]) + rng.random((50000, 3)) * np.array([a[-1] - a[0] for a in AXES])
    assert np.all(_trilinear(AXES, u, q) <= _cliff(q))
    # and the depth below the cliff is bounded by the cell's own figure (max corner depth + E-)
    depth = _cliff(q) - _trilinear(AXES, u, q)
    cells = cells_of(AXES)
    for c in cells:
        corners, _ = corners_and_midpoints(AXES, tuple(p[0] for p in c))
        inside = np.all([(q[:, k] >= AXES[k][c[k][0]]) & (q[:, k] <= AXES[k][c[k][1]]) for k in range(3)], axis=0)
        ci = tuple(p[0] for p in c)
        d_on = max(g[k] - u[k] for k in corners) + b.e_minus[ci]
        assert depth[inside].max() <= d_on + 1e-12
    # without lowering the same interpolant crosses this cliff: the test can fail
    assert np.any(_trilinear(AXES, g, q) > _cliff(q) + 1e-4)


def test_a_cell_split_along_the_axis_that_bends_most_and_its_new_nodes_are_the_old_midpoints():
    g, b = _bound(AXES, _cliff, 2.0)
    over = np.zeros(b.e_plus.shape, dtype=bool)
    over[0, 0, 0] = True
    new = splits(AXES, over, b.contrib)
    # independently: the chord's largest distance from the cliff at the cell's edges, per axis
    dev = []
    for i in range(3):
        worst = 0.0
        for corner in itertools.product(*[(AXES[k][0], AXES[k][1]) for k in range(3)]):
            if corner[i] != AXES[i][0]:
                continue
            a, bb = np.array(corner), np.array(corner)
            bb[i] = AXES[i][1]
            worst = max(worst, abs((_cliff(a) + _cliff(bb)) / 2 - _cliff((a + bb) / 2)))
        dev.append(worst)
    i = int(np.argmax(dev))
    assert new == [(i, (AXES[i][0] + AXES[i][1]) / 2)]
    mids = edge_midpoints(AXES)[i]
    assert np.allclose(mids[0, 0, 0][i], (AXES[i][0] + AXES[i][1]) / 2)


def test_one_value_axes_have_no_cells_along_them():
    axes = [np.array([0.45]), np.array([300.0]), np.array([0.4e6, 0.5e6])]
    g, b = _bound(axes, _cliff, 2.0)
    assert b.e_plus.shape == (1, 1, 1) and b.contrib[0, 0, 0, 0] == 0 and b.contrib[0, 0, 0, 1] == 0
    assert b.node_lowering.shape == (1, 1, 2) and np.all(b.node_lowering == b.e_plus[0, 0, 0])
    assert cells_of(axes) == [((0, 0), (0, 0), (0, 1))]


class _Planted:
    """An evaluator with a planted worst point per cell: the arrival velocity near the cliff
    grows with the distance from it, the impact falls with it (the searches must find both)."""

    def __init__(self, axes, rng):
        self.axes = axes
        self.worst = {c: rng.random(3) for c in cells_of(axes)}
        self.strokes = 0

    def __call__(self, q, cells, screen):
        from tools.table import ProofResult
        out = np.empty((len(q), 2))
        for j, (x, c) in enumerate(zip(q, cells)):
            lo = np.array([self.axes[k][c[k][0]] for k in range(3)])
            hi = np.array([self.axes[k][c[k][1]] for k in range(3)])
            out[j] = np.linalg.norm((x - lo) / np.where(hi > lo, hi - lo, 1) - self.worst[c])
        pr = ProofResult(len(q), len(q), 0.0, [], 0.0, 0.0, 0.0, 0, 0)
        pr.strokes = 7 * len(q)
        pr.per_point = {"near_v": 0.05 + out, "impact": 0.2 - out}
        self.strokes += pr.strokes
        return pr


def test_the_falsification_finds_each_cells_planted_worst_point_within_its_budget():
    rng = np.random.default_rng(11)
    ev = _Planted(AXES, rng)
    fz = falsify(AXES, ev, budget=200_000, seed=2)
    assert fz.strokes == ev.strokes and not fz.exhausted
    # every cell's least margin and largest impact found within a few hundredths of the cell
    assert np.all(fz.least_near_v < 0.05 + 0.05) and np.all(fz.max_impact > 0.2 - 0.05)
    # a budget is a budget: its last round takes only the searches it pays for
    small = falsify(AXES, _Planted(AXES, rng), budget=2000, seed=2)
    assert small.exhausted and 2000 - 2 * 7 < small.strokes <= 2000


def test_the_falsification_stops_a_search_at_its_counter_example():
    class Unsafe(_Planted):
        def __call__(self, q, cells, screen):
            pr = super().__call__(q, cells, screen)
            pr.per_point["near_v"] = np.where(pr.per_point["near_v"] < 0.1, -1.0, pr.per_point["near_v"])
            return pr
    fz = falsify(AXES, Unsafe(AXES, np.random.default_rng(1)), budget=200_000, seed=2)
    assert fz.found_unsafe and np.all(fz.least_near_v == -1.0)


def _promised(v, safe=True):
    t = CoordinateTable(np.array([0.3, 0.4]), np.array([200.0]), np.array([0.5e6]), np.zeros((2, 1, 1, 4)),
                        metadata={"promise": {"max_impact_m_s": v}, "proof": {"safe": safe}})
    t.entries[..., 0] = t.stroke[:, None, None] * 0.9
    t.entries[..., 1] = t.stroke[:, None, None] - 0.01
    t.entries[..., 2] = 0.03
    t.entries[..., 3] = 0.01
    return t.validate()


def test_a_promise_above_the_limit_is_refused_unless_the_limit_is_named():
    check_promise(_promised(0.149))
    with pytest.raises(PromiseError, match="0.2 m/s, above this controller's limit of 0.15"):
        check_promise(_promised(0.2))
    check_promise(_promised(0.2), 0.25)
    with pytest.raises(PromiseError, match="not safe"):
        check_promise(_promised(0.1, safe=False), 1.0)
    # an image that states no promise promises nothing: taken as it is
    t = _promised(0.1)
    del t.metadata["promise"]
    check_promise(t)


def test_table_install_and_the_controller_refuse_a_promise_above_their_limit(tmp_path, capsys):
    from firmware_sim import Coordinates, EngineConfig
    from firmware_sim.flash import FlashBanks
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import pack
    from tools.cli import main
    import dbc
    img = tmp_path / "hard.bin"
    img.write_bytes(pack(_promised(0.2)))
    fl = tmp_path / "fl"
    assert main(["table", "install", str(img), "--flash", str(fl)]) == 3
    assert "above this controller's limit of 0.15" in capsys.readouterr().err
    assert not (fl / "bank_a.img").exists() and not (fl / "bank_b.img").exists()
    assert main(["table", "install", str(img), "--flash", str(fl), "--max-impact", "0.25"]) == 0
    capsys.readouterr()
    # the controller: its own limit decides (the bank stays, no stroke takes it)
    net = dbc.Network(dbc.open_bus(dbc.private_bus_config()))
    try:
        for limit, takes in ((0.15, False), (0.25, True)):
            node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(clock="lockstep"),
                                  flash_dir=str(fl), cylinder=(0.35, 200.0, 0.5e6), max_impact=limit)
            assert ("above this controller's limit" in node.table_note) != takes, node.table_note
    finally:
        net.shutdown()


# -- the case of the issue: a small table that said "safe" and crashed a cylinder between its nodes
COARSE = dict(stroke=(0.3, 0.4, 0.5), mass=(200.0, 350.0), pressure=(0.4e6, 0.6e6))


@pytest.fixture(scope="module")
def coarse(run_cache):
    from tools.table import GridSpec, generate_table
    # this grid's bound is 0.39 m/s without refinement (the retract cliff bends by millimetres
    # across its cells): made at a limit it can keep unrefined, named
    return run_cache.get("guarantee-coarse", lambda _: generate_table(GridSpec(**COARSE, max_impact=0.4)))


def _as_the_bench_runs_it(table, L, m, pm):
    """One cycle from rest, 300 ms dwell, 1 ms scan, 0.2 ms to the valve, the controller's own
    lookup: what a lockstep bench run with this table flashed does (bit for bit)."""
    from plant import CylinderParams, SampledController, simulate_cycle
    p = CylinderParams(L=L, m=m, pm=pm)
    e1, e2, r1, r2 = table.lookup(L, m, pm)
    return simulate_cycle(p, (e1, e2), (r1, r2), cycles=1, dwell=0.3, settle=0.5,
                          controller=SampledController(1e-3, 0.2e-3), record=False).strokes


@pytest.mark.slow
def test_the_cylinder_that_crashed_between_the_nodes_arrives_within_the_promise(coarse):
    # the issue's cylinder: L 450 mm, m 300 kg, pm 0.45 MPa hit the cap at 0.536 m/s on the
    # retract with the old generator's image of this grid (which said "safe: True")
    # (a stroke past the cliff turns back by tens of millimetres; the sampled controller's
    # strokes may move back a micrometre as the valve switches: 0.1 mm tells them apart)
    promise = coarse.table.metadata["promise"]["max_impact_m_s"]
    strokes = _as_the_bench_runs_it(coarse.table, 0.45, 300.0, 0.45e6)
    assert len(strokes) == 2 and all(s.reached and s.rebound < 1e-4 for s in strokes)
    assert all(s.max_impact <= promise for s in strokes), [s.max_impact for s in strokes]
    # and anywhere else in its range: 40 random cylinders, as the bench runs them
    rng = np.random.default_rng(20)
    lo, hi = np.array([0.3, 200.0, 0.4e6]), np.array([0.5, 350.0, 0.6e6])
    for q in lo + (hi - lo) * rng.random((40, 3)):
        for s in _as_the_bench_runs_it(coarse.table, *q):
            assert s.reached and s.rebound < 1e-4 and s.max_impact <= promise, (q, s.max_impact)
    gu = coarse.table.metadata["guarantee"]
    assert gu["falsification"]["counter_examples"] == 0 and len(gu["assumptions"]) == 4
    assert "the cycle: " in gu["assumptions"][-1] and "not reached" not in gu["assumptions"][-1]
    assert gu["cell_impact_m_s"] and max(gu["cell_impact_m_s"]) <= promise


@pytest.mark.slow
def test_generate_refuses_a_promise_above_the_limit_naming_the_cells_and_how_much_finer(tmp_path, capsys):
    from tools.cli import main
    # the refinement allowed no node more: the bound of the grid as it is decides
    rc = main(["table", "generate", "--stroke", "300:500:100", "--mass", "200:350:150", "--pressure", "0.4:0.6:0.2",
               "--max-points", "12", "--no-progress", "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "above --max-impact 0.15 m/s" in err and "retract L 400..500 mm, m 200..350 kg, pm 0.4..0.6 MPa" in err
    assert "x finer there" in err and "more than 12 nodes (--max-points)" in err
    assert not any(tmp_path.iterdir())            # nothing written


@pytest.mark.slow
def test_show_states_the_guarantee_and_verify_runs_the_falsification(coarse, tmp_path, capsys):
    from tools.cli import main
    from tools.table import write_outputs
    paths = write_outputs(coarse, str(tmp_path / "t"))
    assert main(["table", "show", paths["bin"]]) == 0
    out = capsys.readouterr().out
    assert "guarantee over every cell" in out and out.count("assumes:") == 4      # the bound's 3, the cycle
    assert main(["table", "verify", paths["bin"], "--simulate", "--budget", "600", "--max-impact", "0.4",
                 "--proof-points", "2", "--no-progress", "--json"]) == 0
    doc = __import__("json").loads(capsys.readouterr().out)
    assert doc["falsification"]["strokes"] >= 600 and doc["falsification"]["counter_examples"] == 0
    assert doc["promise"]["max_impact_m_s"] <= coarse.table.metadata["promise"]["max_impact_m_s"]


def test_a_grid_point_that_hits_hard_at_its_own_entry_is_refused_before_the_bound():
    from tools.table import GridSpec, generate_table
    # 200 mm, 100 kg, 0.7 MPa: the piston hits at ~0.25 m/s even braking the clearance from its
    # cliff (it bounces off the cap and is driven back onto it): no grid keeps 0.15 there
    with pytest.raises(PromiseError, match=r"1 of 2 grid points hit harder than --max-impact 0.15 m/s .*"
                                           r"L 200 mm, m 100 kg, pm 0.7 MPa: 0\.2"):
        generate_table(GridSpec((0.2,), (100.0, 350.0), (0.7e6,)))


def test_every_node_of_the_default_grid_keeps_the_limit_at_its_own_entry():
    """The default grid is the range where the open-loop controller can keep the bench's
    0.15 m/s: every node's floor (braking the clearance from its cliff, on time and one scan
    plus the latency late) is below it with room for the interpolation; 150 kg at its shortest
    stroke is not (docs/tables.md, "A default table")."""
    from tools.commands.table import DEFAULT_GRID, _axis
    from tools.table import CylinderParams, GridSpec, StrokeRunner, _cylinder_data, _grid_keys
    axes = (_axis(DEFAULT_GRID["stroke"], "--stroke", 1e-3), _axis(DEFAULT_GRID["mass"], "--mass", 1.0),
            _axis(DEFAULT_GRID["pressure"], "--pressure", 1e6))
    light = (axes[0][:1], (150.0,), axes[2])
    spec = GridSpec(*axes)
    memo = {}
    st = StrokeRunner.for_spec(spec).strokes()
    for ax in (axes, light):
        _cylinder_data(st, spec, CylinderParams(), _grid_keys(ax), memo)
    floor = lambda ax: max(memo[k][d]["impact"] for k in _grid_keys(ax) for d in ("extend", "retract"))  # noqa: E731
    assert floor(axes) < 0.135 < spec.max_impact
    assert floor(light) > spec.max_impact


# -- a table for the compensating controller ------------------------------------------------------

def test_a_table_for_the_compensating_controller_says_so_and_only_that_controller_takes_it(tmp_path):
    from firmware_sim import Coordinates, EngineConfig
    from firmware_sim.compensation import Compensation
    from firmware_sim.flash import FlashBanks
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import late_window, pack, unpack
    from tools.table import COMPENSATED_WINDOW, GridSpec
    import dbc
    assert GridSpec((0.3,), (200.0,), (0.5e6,)).late_window == pytest.approx(1.2e-3)
    assert GridSpec((0.3,), (200.0,), (0.5e6,), compensate=True).late_window == COMPENSATED_WINDOW
    with pytest.raises(dbc.ParameterError, match="compensate must be true or false"):
        GridSpec((0.3,), (200.0,), (0.5e6,), compensate="yes").validate()
    t = _promised(0.09)
    t.metadata.update(compensated=True, late_window=COMPENSATED_WINDOW, scan_period=1e-3, latency=0.2e-3)
    assert late_window(unpack(pack(t)).metadata) == COMPENSATED_WINDOW
    assert late_window(_promised(0.09).metadata) == pytest.approx(1.2e-3)
    bad = _promised(0.09)
    bad.metadata["compensated"] = "yes"
    with pytest.raises(dbc.TableError, match="metadata compensated must be a JSON boolean"):
        bad.validate()
    fl = tmp_path / "fl"
    FlashBanks(str(fl)).install(pack(t))
    net = dbc.Network(dbc.open_bus(dbc.private_bus_config()))
    try:
        for comp, takes in ((None, False), (Compensation(latency=0.2e-3), True)):
            node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(clock="lockstep"),
                                  flash_dir=str(fl), cylinder=(0.35, 200.0, 0.5e6), compensation=comp)
            assert ("made for the compensating controller" in node.table_note) != takes, node.table_note
    finally:
        net.shutdown()


def test_a_table_made_for_strokes_from_rest_runs_single_strokes_but_no_cycles(tmp_path, bus_cfg):
    """A table made with --from-rest proves a cycle's first stroke only: the controller refuses
    the cycles command with it by name (single strokes it starts), and the bench, which runs
    cycles, refuses it before anything starts (a retract after an extend hit 0.092 m/s against
    such a table's promise of 0.074)."""
    from types import SimpleNamespace

    import dbc
    from dbc.face import Command
    from firmware_sim import Coordinates, EngineConfig
    from firmware_sim.flash import FlashBanks
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import pack
    from tools.bench import Scenario
    fl = {}
    for kind, cycle in (("rest", {"from_rest": True, "dwell_s": None}), ("cycle", {"from_rest": False, "dwell_s": 0.3})):
        t = _promised(0.09)
        t.metadata["cycle"] = cycle
        fl[kind] = tmp_path / kind
        FlashBanks(str(fl[kind])).install(pack(t.validate()))
    net = dbc.Network(dbc.open_bus(dbc.private_bus_config()))
    try:
        for kind in ("rest", "cycle"):
            node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(clock="lockstep"),
                                  flash_dir=str(fl[kind]), cylinder=(0.35, 200.0, 0.5e6), dwell_scans=300)
            cmd = lambda c, seq: node.io._command(node.engine, SimpleNamespace(values={   # noqa: E731
                "Command": int(c), "CommandSeq": seq, "Cycles": 2, "PayloadMass": 0.0}))
            cmd(Command.RUN_CYCLES, 1)
            want = {"the table is made for strokes from rest, not for cycles": 1} if kind == "rest" else {}
            assert dict(node.io.refused) == want, kind
            cmd(Command.EXTEND, 2)
            assert dict(node.io.refused) == want, kind      # a single stroke starts
    finally:
        net.shutdown()
    with pytest.raises(dbc.ParameterError, match=r"is made for strokes from rest, the bench runs cycles"):
        Scenario(bus=bus_cfg, flash_dir=str(fl["rest"])).validate()
    Scenario(bus=bus_cfg, flash_dir=str(fl["cycle"])).validate()


def test_a_compensated_table_holds_its_promise_with_the_compensating_controller(tmp_path, capsys):
    """Made with --compensate (late window 0.1 ms, not 1.2 ms), its promise below 0.10 m/s, and
    held by the compensating controller itself (timestamped edges at the predicted crossing)
    on cylinders between its nodes; the open-loop controller is not what it was made for."""
    from firmware_sim.table import unpack
    from plant import CylinderParams, SampledController, simulate_cycle
    from tools.cli import main
    out = tmp_path / "c"
    assert main(["table", "generate", "--stroke", "450:500:50", "--mass", "300:350:50", "--pressure", "0.6",
                 "--compensate", "--max-impact", "0.10", "--out", str(out), "--no-progress"]) == 0
    t = unpack((tmp_path / "c.bin").read_bytes())
    md = t.metadata
    assert md["compensated"] is True and md["late_window"] == 0.1e-3
    assert md["promise"]["max_impact_m_s"] <= 0.10
    assert any("the controller compensates" in a for a in md["guarantee"]["assumptions"])
    main(["table", "show", str(tmp_path / "c.bin")])
    assert "compensation on (firmware --compensate): switching at most 0.1 ms late" in capsys.readouterr().out
    ctrl = SampledController(1e-3, 0.2e-3, compensate=True)
    rng = np.random.default_rng(5)
    for L, m in zip(0.45 + 0.05 * rng.random(6), 300.0 + 50.0 * rng.random(6)):
        e1, e2, r1, r2 = t.lookup(L, m, 0.6e6)
        st = simulate_cycle(CylinderParams(L=L, m=m, pm=0.6e6), (e1, e2), (r1, r2), cycles=1, dwell=0.3, settle=0.5,
                            controller=ctrl, record=False).strokes
        for s in st:
            assert s.reached and s.rebound <= 1e-4 and s.max_impact <= md["promise"]["max_impact_m_s"], (L, m, s)
