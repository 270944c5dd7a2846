"""Tables of switching programs (format version 2, issue 21 item 4): the image, its refusals,
the controller's lookup of a program's coordinates, the controller and the bench running a
flashed table of programs, and the refusals where a controller cannot run one."""
from __future__ import annotations

import re
import struct

import numpy as np
import pytest

import dbc
from dbc.errors import ParameterError, TableError
from dbc.valves import PORTS
from firmware_sim.engine import EngineConfig
from firmware_sim.flash import FlashBanks
from firmware_sim.node import ControllerNode
from firmware_sim.program import Coordinates, Direction
from firmware_sim.table import FORMAT_VERSION, PROGRAM_FORMAT, CoordinateTable, pack, unpack
from plant import CylinderParams, SampledController, StrokeOptions
from plant.program import simulate_program_cycle, template
from tools.bench import Scenario, node_args, run_bench

CUTOFF = "cutoff=SE,CE,*CC/CE"
#: the tests' cutoff cycle on the paper's cylinder (tests/test_bench_programs.py): each
#: coordinate's distance from the end its stroke runs to, the same for every stroke of the grid
EXT_FROM_END, RET_FROM_START = (0.14, 0.0256), (0.07, 0.02)
LOCKSTEP = SampledController(1e-3, 0.2e-3, 1e-5)
q = lambda v: int(round(v * 1e4))                  # noqa: E731  (the DBC's 0.1 mm/s)


def program_table(seq=1, program=CUTOFF, strokes=(0.35, 0.45), mass=(350.0,), pressure=(0.6e6,), valve=PORTS):
    """A table of the cutoff program over ``strokes``: each stroke's coordinates at the same
    distances from its ends (so that the cylinder between them looks up those distances)."""
    L = np.asarray(strokes, dtype=float)
    e = np.zeros((len(L), len(mass), len(pressure), 4))
    x01 = 0.01
    for i, Li in enumerate(L):
        e[i, ..., 0] = Li - x01 - EXT_FROM_END[0]
        e[i, ..., 1] = Li - x01 - EXT_FROM_END[1]
        e[i, ..., 2] = x01 + RET_FROM_START[0]
        e[i, ..., 3] = x01 + RET_FROM_START[1]
    return CoordinateTable(L, np.asarray(mass), np.asarray(pressure), e, sequence=seq,
                           metadata={"params": {"x01": x01, "valve": valve}, "generator": "test"},
                           program=program).validate()


def four_two_table(seq=1, valve=PORTS):
    L = np.array([0.35, 0.45])
    e = np.zeros((2, 1, 1, 4))
    e[:, 0, 0, 0], e[:, 0, 0, 1] = 0.9 * L, L - 0.01
    e[:, 0, 0, 2], e[:, 0, 0, 3] = 0.1 * L, 0.01
    return CoordinateTable(L, np.array([350.0]), np.array([0.6e6]), e, sequence=seq,
                           metadata={"params": {"x01": 0.01, "valve": valve}, "generator": "test"}).validate()


def _strokes_equal(bench, sim) -> None:
    """Each bench stroke as its simulated one: arrived, its impacts to the wire's 0.1 mm/s, its
    supply air to the PlantAir frame's 1e-7 kg."""
    assert len(bench) == len(sim) == 4
    for s, r in zip(bench, sim):
        assert s["reached"] and r.reached
        assert q(s["impact_velocity_m_s"]) == q(r.final_velocity)
        assert q(s["max_impact_m_s"]) == q(r.max_impact)
        assert s["air_supply_kg"] == pytest.approx(r.air_supply, abs=1.01e-7)


def reseal(img: bytearray) -> bytes:
    import zlib
    img[16:20] = b"\0\0\0\0"
    img[16:20] = struct.pack("<I", zlib.crc32(bytes(img)))
    return bytes(img)


# -- the image ---------------------------------------------------------------------------------------
def test_a_table_of_programs_is_format_2_and_reads_back_its_program_and_coordinates():
    t = program_table(seq=5)
    img = pack(t)
    ver, = struct.unpack_from("<H", img, 4)
    k, = struct.unpack_from("<H", img, 26)
    assert ver == PROGRAM_FORMAT == 2 and k == 2 | 2 << 8      # the extend's two, the retract's two
    u = unpack(img)
    assert u.program == CUTOFF and u.coord_counts == (2, 2) and u.sequence == 5 and u.format_version == 2
    np.testing.assert_allclose(u.entries, t.entries, atol=0.5e-6)
    assert pack(u) == img
    assert u.program_spec().name == "cutoff" and u.program_spec().brake == 2


def test_a_4_2_table_is_still_format_1_byte_for_byte():
    t = four_two_table()
    img = pack(t)
    assert struct.unpack_from("<H", img, 4)[0] == FORMAT_VERSION == 1
    assert struct.unpack_from("<H", img, 26)[0] == 0
    assert img[32 + 4 * 4 + 16 * 2:32 + 4 * 4 + 16 * 2 + 6] == bytes((0, 1, 0, 1, 0, 1))   # its control map
    assert unpack(img).program is None and unpack(img).coord_counts == (2, 2)


def test_the_lookup_interpolates_each_programs_coordinates_distance_from_its_end():
    t = program_table()
    ext, ret = t.lookup_program(0.4, 350.0, 0.6e6)
    assert ext == pytest.approx((0.25, 0.3644), abs=1e-12) and ret == pytest.approx((0.08, 0.03), abs=1e-12)
    ext, ret = t.lookup_program(0.37, 350.0, 0.6e6)
    assert ext == pytest.approx((0.37 - 0.15, 0.37 - 0.0356), abs=1e-12)
    with pytest.raises(TableError, match="outside the table's axis"):
        t.lookup_program(0.46, 350.0, 0.6e6)
    with pytest.raises(TableError, match="not a program's"):
        four_two_table().lookup_program(0.4, 350.0, 0.6e6)


@pytest.mark.parametrize("change,why", [
    (dict(program="cutoff=SE,CE,*XX/CE"), "the table's program"),
    (dict(program="SE/CE"), "1 phase"),
    (dict(program="cutoff=SE,CE,CC,CE/CE"), r"entries have shape .*program's 3 \+ 3 coordinates"),
    (dict(program="cutoff=SE,CE,*CC/CE|ES,SE,SE,ES/ES"), r"entries have shape .*program's 2 \+ 3 coordinates"),
    (dict(valve=0), "made for the independent ports"),
    (dict(program="cutoff=SE,CE,*CC/CE\u00e9"), "ASCII"),
])
def test_a_bad_table_of_programs_is_refused_by_name(change, why):
    with pytest.raises(TableError, match=why):
        program_table(**change)


def test_coordinates_out_of_order_or_outside_the_stroke_are_refused_by_name():
    t = program_table()
    t.entries[0, 0, 0, 0], t.entries[0, 0, 0, 1] = t.entries[0, 0, 0, 1], t.entries[0, 0, 0, 0]
    with pytest.raises(TableError, match=r"extend coordinates at grid point \(0, 0, 0\) are not in the order"):
        t.validate()
    t = program_table()
    t.entries[1, 0, 0, 3] = t.entries[1, 0, 0, 2] + 0.01
    with pytest.raises(TableError, match=r"retract coordinates .*\(descending\)"):
        t.validate()
    t = program_table()
    t.entries[1, 0, 0, 1] = 0.445
    with pytest.raises(TableError, match="extend coordinate 2 at grid point .* outside the stroke"):
        t.validate()
    t = program_table()
    t.entries[0, 0, 0, 0] = 0.01
    with pytest.raises(TableError, match="extend coordinate 1 .* at the stroke's start"):
        t.validate()
    t = program_table()
    t.metadata["braking_end_before_end"] = 1e-3
    with pytest.raises(TableError, match="braking_end_before_end is the 4/2"):
        t.validate()


def test_a_damaged_header_or_program_field_is_refused_by_name():
    good = bytearray(pack(program_table()))
    for k, why in ((0, "header says 0 extending and 0"), (8 | 2 << 8, "header says 8 extending and 2"),
                   (2 | 9 << 8, "says 2 extending and 9 retracting"),
                   # the entries then read into the program's field: its length is then nonsense
                   (3 | 2 << 8, r"program length \d+ is not 1\.\.1024 bytes")):
        b = bytearray(good)
        b[26:28] = struct.pack("<H", k)
        with pytest.raises(TableError, match=why):
            unpack(reseal(b))
    b = bytearray(good)
    b[4:6] = struct.pack("<H", 3)
    with pytest.raises(TableError, match="format version 3 is not supported"):
        unpack(reseal(b))
    off = 32 + 4 * 4 + 16 * 2              # after the axes and the entries: the program's length
    for plen in (0, 5000):
        b = bytearray(good)
        b[off:off + 2] = struct.pack("<H", plen)
        with pytest.raises(TableError, match=f"program length {plen}"):
            unpack(reseal(b))
    b = bytearray(good)
    b[off + 2] = 0xC3                      # a non-ASCII byte in the program's text
    with pytest.raises(TableError, match="not ASCII"):
        unpack(reseal(b))
    b = bytearray(good)
    b[off + 2 + 7:off + 2 + 9] = b"QQ"     # a phase changed to no port state: the program does not parse
    with pytest.raises(TableError, match="the table's program"):
        unpack(reseal(b))
    # a 4/2 image relabelled as format 2 reads its control map as a program's length: refused
    b = bytearray(pack(four_two_table()))
    b[4:6] = struct.pack("<H", 2)
    b[26:28] = struct.pack("<H", 2)
    with pytest.raises(TableError):
        unpack(reseal(b))


# -- the controller ----------------------------------------------------------------------------------
def _node(tmp_path, valve=PORTS, **kw):
    return ControllerNode(dbc.Network(None), Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(period=1e-3, spin=0),
                          flash_dir=str(tmp_path), cylinder=(0.4, 350.0, 0.6e6), valve_type=valve, **kw)


def test_the_controller_runs_the_program_of_its_flashed_table_for_its_cylinder(tmp_path):
    FlashBanks(str(tmp_path)).install(pack(program_table(seq=3)))
    node = _node(tmp_path)
    assert node.engine.inhibit == 0, node.table_note
    plans = node.program.plans
    assert plans[Direction.EXTEND].coords == pytest.approx((0.25, 0.3644), abs=1e-9)
    assert plans[Direction.RETRACT].coords == pytest.approx((0.08, 0.03), abs=1e-9)
    assert plans[Direction.EXTEND].name == "cutoff" and plans[Direction.EXTEND].brake == 2
    assert "program cutoff=SE,CE,*CC/CE" in node.table_note and "250.000/364.400" in node.table_note
    # at rest, retracted, the outputs hold the retract program's hold (chamber 1 exhausted, 2 closed)
    assert node.program.hold_valve == plans[Direction.RETRACT].hold
    # a 4/2 table downloaded next: the 4/2 map again, its coordinates the table's
    node.banks.install(pack(four_two_table(seq=4)))
    assert node.apply_table() and node.program.plans is None
    assert node.program.coordinates.extend_x1 == pytest.approx(0.36)
    assert node.program.hold_valve == 1
    node.banks.install(pack(program_table(seq=5)))
    assert node.apply_table() and node.program.plans is not None and node.io.table_id == 5


def test_a_controller_that_cannot_run_a_program_refuses_the_table_by_name_and_starts_no_stroke(tmp_path):
    FlashBanks(str(tmp_path)).install(pack(program_table()))
    node = _node(tmp_path, valve=0)
    assert node.engine.inhibit != 0
    assert "made for a 2/2" in node.table_note and "no stroke will start" in node.table_note


def test_a_download_of_a_program_table_the_controller_cannot_run_keeps_the_old_table(tmp_path):
    FlashBanks(str(tmp_path)).install(pack(four_two_table(seq=1, valve=0)))
    node = _node(tmp_path, valve=0)
    assert node.engine.inhibit == 0 and node.io.table_id == 1
    img = pack(program_table(seq=2))
    node.banks.begin(len(img))
    node.banks.write(img)
    with pytest.raises(TableError, match="made for a 2/2"):
        node.banks.finish()
    assert node.banks.table.sequence == 1 and node.program.plans is None


def test_the_firmware_takes_a_flash_on_the_independent_ports_without_a_program_and_refuses_both(tmp_path):
    from dbc.nodecli import Parser
    from firmware_sim.node import add_arguments, settings_from_args
    p = Parser()
    add_arguments(p)
    base = ["--valve", "2/2", "--stroke", "400", "--mass", "350", "--pressure", "0.6"]
    _, _, s, _ = settings_from_args(p.parse_args(base + ["--flash", str(tmp_path)]))
    assert s.plans is None and s.flash_dir == str(tmp_path)
    with pytest.raises(ParameterError, match="a flashed table brings its own program"):
        settings_from_args(p.parse_args(base + ["--flash", str(tmp_path), "--program", CUTOFF,
                                                "--extend", "250,364.4", "--retract", "80,30"]))
    with pytest.raises(ParameterError, match="or --flash a table of programs"):
        settings_from_args(p.parse_args(base))


# -- the bench ---------------------------------------------------------------------------------------
def test_a_lockstep_bench_of_a_flashed_table_of_programs_equals_its_sampled_simulation(bus_cfg, tmp_path):
    """The cutoff cycle of tests/test_bench_programs.py, its coordinates looked up by the
    controller in a flashed table (a cylinder between the table's strokes): two cycles, every
    stroke's impacts to the wire's 0.1 mm/s and its air to the PlantAir frame's 1e-7 kg."""
    t = program_table(seq=9)
    FlashBanks(str(tmp_path)).install(pack(t))
    sc = Scenario(bus=bus_cfg, params={"valve": "2/2"}, flash_dir=str(tmp_path), cycles=2, dwell=0.3,
                  lockstep_latency=0.2e-3, max_impact=10.0, timeout=120.0)
    args = node_args(sc, "controller")
    assert "--flash" in args and "--program" not in args and "--extend" not in args
    res = run_bench(sc)
    rep = res.report
    assert rep["outcome"] == "completed", rep["explanation"]
    p = CylinderParams(valve=PORTS)
    ext, ret = t.lookup_program(p.L, p.m, p.pm)
    sim = simulate_program_cycle(p, (template("cutoff", "extend"), list(ext)), (template("cutoff", "retract"), list(ret)),
                                 cycles=2, dwell=0.3, settle=0.5, controller=LOCKSTEP)
    _strokes_equal(rep["strokes"], sim.strokes)
    # the report judges the strokes by the table's program: the braking start is chamber 2's closing
    assert rep["strokes"][0]["braking_start_time_s"] == pytest.approx(sim.strokes[0].braking_start_time, abs=1.01e-3)


# -- the generator -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A table of cutoff-creep programs (the retract's 4/2) over L 350-450 mm (m 350 kg, pm 0.6
    MPa: a few seconds; benchmarks/bench_table.py --programs runs one), made by ``table
    generate --program`` and written as a user's files."""
    from tools.cli import main
    d = tmp_path_factory.mktemp("programs")
    stem = str(d / "t")
    rc = main(["table", "generate", "--stroke", "350:450:100", "--mass", "350", "--pressure", "0.6",
               "--program", "cutoff-creep", "--braking-end", "0.75", "--out", stem, "--no-progress"])
    assert rc == 0
    from tools.table import load_image
    return stem, load_image(stem + ".bin")[1]


def test_table_generate_program_writes_a_table_of_programs_that_keeps_the_limit_and_holds(made):
    stem, t = made
    assert t.format_version == 2 and t.program == "cutoff-creep+4/2=SE,CE,*CC,CE/CE|ES,*SE,ES/ES"
    assert t.coord_counts == (3, 2) and t.valve == PORTS
    md = t.metadata
    assert md["program_rule"]["template"] == "cutoff-creep" and md["program_rule"]["retract_template"] == "4/2"
    assert md["program_rule"]["braking_end_before_end_m"] == pytest.approx(0.75e-3)
    pr = md["promise"]
    assert pr["max_impact_m_s"] <= 0.15 and md["guarantee"]["bound_max_impact_m_s"] <= 0.15
    assert md["guarantee"]["falsification"]["counter_examples"] == 0
    assert pr["min_hold_force_n"] >= pr["hold_margin_n"] == 140.0
    e = t.entries.reshape(-1, 5)
    L = np.repeat(t.stroke, len(t.mass) * len(t.pressure))
    travel = L - 0.02
    # the rule: the cutoff a fifth of the travel before the braking coordinate (to the micrometre),
    # the braking end 0.75 mm before the end, the retract's braking end 0.75 mm before its end
    assert e[:, 0] == pytest.approx(e[:, 1] - 0.2 * travel, abs=1e-6)
    assert e[:, 2] == pytest.approx(L - 0.01 - 0.75e-3, abs=1e-9) and e[:, 4] == pytest.approx(0.01075, abs=1e-9)
    assert len(md["entries"]["hold_force_n"]) == 2 * len(e) and len(md["entries"]["air_supply_nl"]) == 2 * len(e)


def test_a_table_of_programs_holds_its_promise_between_its_nodes_as_the_controller_runs_it(made):
    """The independent check: random cylinders of the table's range, each run as a lockstep bench
    runs it (two cycles from rest, 300 ms dwell, the sampled controller: 1 ms scan, 0.2 ms
    latency, the wire's 0.01 mm), with the controller's own lookup: every stroke arrives, none
    turns back before it, every impact within the promise, every hold above its margin (the
    extend's three coordinates against the retract's two: the sampled kernel runs the shorter
    program's first phase again over nothing)."""
    from cycles import check_program_strokes
    from tools.programs import plant_program
    _, t = made
    pe, pr_ = plant_program(t.program, PORTS, "extend"), plant_program(t.program, PORTS, "retract")
    promise = t.metadata["promise"]
    rng = np.random.default_rng(7)
    for L in np.concatenate([rng.uniform(0.35, 0.45, 6), t.stroke[1:-1] + 1e-6, [0.35, 0.45]]):
        m = 350.0
        p = CylinderParams(valve=PORTS, L=float(L), m=m)
        ext, ret = t.lookup_program(p.L, p.m, p.pm)
        c = simulate_program_cycle(p, (pe, list(ext)), (pr_, list(ret)), cycles=2, dwell=0.3, settle=0.5,
                                   controller=LOCKSTEP)
        assert len(c.strokes) == 4
        check_program_strokes(c.strokes, p, promise, (L, m))
        # the air a cycle within the promise over the cells (the proof's kernel is dopri5, this
        # run the sampled controller's RK4, late by up to a scan: 1 % between the two)
        cycle_air = (c.strokes[2].air_supply + c.strokes[3].air_supply) * 1e3 * p.R * 293.15 / 100e3   # NL
        assert cycle_air <= promise["max_air_supply_nl_cycle"] * 1.01, (L, cycle_air)


def test_table_verify_simulates_a_table_of_programs_and_refuses_one_whose_rule_is_not_its_program(made, tmp_path,
                                                                                                 capsys):
    from tools.cli import main
    stem, t = made
    assert main(["table", "verify", stem + ".bin", "--simulate", "--no-progress", "--budget", "200"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok:") and "the hold over every cell: >= " in out and "(margin 140 N)" in out
    assert main(["table", "show", stem + ".bin"]) == 0
    out = capsys.readouterr().out
    assert "a table of switching programs" in out and "cutoff-creep+4/2" in out and "hold:" in out
    # the rule names another template than the program the image holds: refused, never proved as it
    bad = CoordinateTable(t.stroke, t.mass, t.pressure, t.entries, t.control_map, t.sequence,
                          dict(t.metadata, program_rule=dict(t.metadata["program_rule"], template="cutoff")),
                          t.program).validate()
    (tmp_path / "bad.bin").write_bytes(pack(bad))
    assert main(["table", "verify", str(tmp_path / "bad.bin"), "--simulate", "--no-progress"]) != 0
    assert "is not its rule's template 'cutoff'" in capsys.readouterr().err


@pytest.mark.parametrize("extra,why", [
    (["--program", "cutoff-curve"], "has a speed rule"),
    (["--program", "crossover"], "a table holds the templates"),
    (["--program", "sawtooth"], "is no template"),
    (["--program", "cutoff", "--braking-end", "0.75"], "brakes to the arrival"),
    (["--program", "cutoff", "--param", "valve=4/2"], "made for the independent ports"),
    (["--program", "cutoff", "--retract-program", "cutoff-curve"], "has a speed rule"),
    (["--gap", "0.2"], "are for a table of programs"),
    (["--program", "4/2", "--gap", "0.2"], "has 0 coordinate"),
    (["--retract-hold", "EC"], "are for a table of programs"),
    (["--program", "cutoff-creep", "--retract-hold", "ECX"], "cross-over open"),
    (["--program", "cutoff-creep", "--retract-hold", "QQ"], "retract_hold must be two letters"),
])
def test_table_generate_refuses_a_program_it_cannot_make_by_name_before_any_work(tmp_path, extra, why, capsys):
    import re
    from tools.cli import main
    assert main(["table", "generate", "--stroke", "400", "--mass", "350", "--pressure", "0.6", "--out",
                 str(tmp_path / "t"), "--no-progress"] + extra) == 2
    err = capsys.readouterr().err
    assert re.search(why, err), err
    assert not list(tmp_path.iterdir())


def test_a_hold_below_its_margin_is_refused_naming_the_nodes(tmp_path):
    from tools.table import GridSpec, generate_table
    spec = GridSpec((0.4,), (350.0,), (0.6e6,), program="cutoff-creep", braking_end=0.75e-3, method="dopri5",
                    hold_margin=5000.0)
    with pytest.raises(TableError, match=r"hold their end with less than the margin of 5000 N.*extend at L 400 mm"):
        generate_table(spec, CylinderParams(valve=PORTS))


def test_a_lockstep_bench_of_a_generated_table_of_programs_equals_its_sampled_simulation(made, bus_cfg, tmp_path):
    """The generated table (the extend's cutoff-creep, three coordinates; the retract's 4/2, two)
    flashed, a cylinder between its nodes: two cycles on the bench equal the sampled simulation of
    the looked-up programs stroke for stroke (impacts to the wire's 0.1 mm/s, air to 1e-7 kg), and
    the bench's air bill is the cycle's."""
    from tools.programs import plant_program
    _, t = made
    FlashBanks(str(tmp_path)).install(pack(t))
    L = 0.4125
    sc = Scenario(bus=bus_cfg, params={"valve": "2/2", "L": L * 1e3}, flash_dir=str(tmp_path), cycles=2, dwell=0.3,
                  lockstep_latency=0.2e-3, timeout=120.0)
    rep = run_bench(sc).report
    assert rep["outcome"] == "completed", rep["explanation"]
    p = CylinderParams(valve=PORTS, L=L)
    ext, ret = t.lookup_program(p.L, p.m, p.pm)
    sim = simulate_program_cycle(p, (plant_program(t.program, PORTS, "extend"), list(ext)),
                                 (plant_program(t.program, PORTS, "retract"), list(ret)), cycles=2, dwell=0.3,
                                 settle=0.5, controller=LOCKSTEP)
    _strokes_equal(rep["strokes"], sim.strokes)
    assert max(s["max_impact_m_s"] for s in rep["strokes"]) <= t.metadata["promise"]["max_impact_m_s"]


# -- found by a review (helper-30): kept as cases -------------------------------------------------
def test_table_verify_refuses_an_image_whose_coordinates_are_not_its_rules(made, tmp_path, capsys):
    """The proof runs the rule's coordinates; an image whose cutoff was moved (CRC resealed) is
    refused, not proved as the rule's (it passed as "ok" and crashed the bench at 0.57 m/s)."""
    from tools.cli import main
    _, t = made
    e = t.entries.copy()
    e[..., 0] = e[..., 1]                          # every extend cutoff moved onto xb
    bad = CoordinateTable(t.stroke, t.mass, t.pressure, e, t.control_map, t.sequence, t.metadata, t.program)
    (tmp_path / "noc.bin").write_bytes(pack(bad.validate()))
    assert main(["table", "verify", str(tmp_path / "noc.bin"), "--simulate", "--no-progress", "--budget", "0"]) != 0
    assert "extend coordinate 1 at grid point (0, 0, 0)" in capsys.readouterr().err


def test_the_header_counts_must_be_the_programs_split_not_only_its_total():
    t = CoordinateTable(np.array([0.4]), np.array([350.0]), np.array([0.6e6]),
                        np.array([[[[0.25, 0.3644, 0.389, 0.08, 0.03]]]]),
                        metadata={"params": {"x01": 0.01, "valve": PORTS}},
                        program="cutoff-creep+4/2=SE,CE,*CC,CE/CE|ES,*SE,ES/ES")
    good = bytearray(pack(t.validate()))
    for ke, kr in ((2, 3), (1, 4)):
        b = bytearray(good)
        b[26:28] = struct.pack("<H", ke | kr << 8)
        with pytest.raises(TableError, match=f"header says {ke} coordinates extending and {kr} retracting"):
            unpack(reseal(b))


def test_a_table_of_programs_that_says_it_does_not_hold_is_refused():
    t = program_table()
    t.metadata["promise"] = {"max_impact_m_s": 0.1, "min_hold_force_n": -500.0, "hold_margin_n": 140.0}
    with pytest.raises(TableError, match="holds an end with -500.0 N beyond the load, below its own margin of 140 N"):
        t.validate()
    t = program_table()
    t.metadata["entries"] = {"hold_force_n": [1000.0]}
    with pytest.raises(TableError, match="hold_force_n has 1 values, the grid's 2 nodes need 4"):
        t.validate()


@pytest.mark.parametrize("text,why", [
    ("a\nb=SE,CE,*CC/CE", "name 'a\\\\nb' may hold"),
    ("SE,*CE>CS@0.03:1.5,CE/CE", "has a speed rule"),
])
def test_a_program_a_table_must_not_hold_is_refused_by_name(text, why):
    with pytest.raises(TableError, match=why):
        program_table(program=text)


def test_a_table_of_the_other_kind_applied_at_rest_holds_the_end_the_piston_rests_at(tmp_path):
    """Extended and stopped (the direction NONE), a download of a program table: the output held
    is the extend program's hold (chamber 1 closed on its air, CE), never the retract's (ES,
    which would drive the resting piston back); and back to a 4/2 table: the 4/2's extended
    hold (Y = 0); the rescue of a compensating controller is back with the 4/2 table."""
    from dbc.valves import port_state
    from firmware_sim.compensation import Compensation
    from firmware_sim.program import InputImage
    FlashBanks(str(tmp_path)).install(pack(four_two_table(seq=1)))
    node = _node(tmp_path, compensation=Compensation(latency=0.2e-3, valve_type=PORTS))
    prog = node.program
    assert prog.plans is None and prog.rescue
    prog.command(Direction.EXTEND)
    prog.run(InputImage(position=0.39, end_extended=True, end_retracted=False, valid=True, kinematics_age=0.0))
    prog.stop()
    assert prog.direction == Direction.NONE
    node.banks.install(pack(program_table(seq=2)))
    assert node.apply_table() and prog.plans is not None and not prog.rescue
    assert prog.hold_valve == port_state("CE") == prog.plans[Direction.EXTEND].hold
    node.banks.install(pack(four_two_table(seq=3)))
    assert node.apply_table() and prog.plans is None
    assert prog.hold_valve == 0 and prog.rescue


def test_the_retract_of_a_table_of_programs_arrives_after_an_extend_that_switched_late(made):
    """A program's hold keeps the air it trapped, so where the extend switched moves the retract's
    cliff: the retract's entries are searched from the states after the extend switched on time
    and a late window late (tools.table.entries._cycle_entries).  At every node, after an extend
    whose every coordinate is that late (its top speed times one scan plus the latency) and the
    300 ms dwell, the retract still arrives braking the clearance nearer its cliff than the
    table's entry, and does not turn back."""
    from plant import Solver
    from plant.program import simulate_program
    from tools.programs import plant_program
    _, t = made
    pe, pr_ = plant_program(t.program, PORTS, "extend"), plant_program(t.program, PORTS, "retract")
    late = t.metadata["scan_period"] + t.metadata["latency"]
    clearance = t.metadata["cliff_clearance"]
    sol = Solver("dopri5", rtol=1e-8, t_max=5.0)
    for L in t.stroke:
        p = CylinderParams(valve=PORTS, L=float(L), m=float(t.mass[0]), pm=float(t.pressure[0]))
        ext, ret = (np.asarray(c) for c in t.lookup_program(p.L, p.m, p.pm))
        on = simulate_program(p, pe, ext, solver=sol)[0]
        for shift in (0.0, on.max_speed * late):
            e = simulate_program(p, pe, np.minimum(ext + shift, p.x_end), solver=sol,
                                 options=StrokeOptions(hold=0.3))[0]
            assert e.reached
            near = ret.copy()
            near[0] -= clearance           # the retract's braking coordinate the clearance nearer its cliff
            r = simulate_program(p, pr_, near, solver=sol, y0=e.final_state, options=StrokeOptions(turn_back=1e-6))[0]
            assert r.reached and r.rebound < 1e-6, (L, shift, r.reached, r.rebound)


def test_the_hold_bound_covers_a_curved_force_over_the_whole_cell_and_a_cell_below_the_margin_is_refused():
    """tools.table.proof.hold_bound on a known force field: a force curved along the stroke and
    the mass is bounded over each whole cell (a dense grid of the cell never goes below it),
    below the least corner where the force sags between the nodes; _the_hold refuses a cell
    whose bound is below the margin though every node holds, naming the cell."""
    from types import SimpleNamespace
    from tools.table.generation import _the_hold
    from tools.table.proof import _proof_points, hold_bound
    from tools.table.spec import GridSpec

    def force(L, m, p):          # sags by 60 N in the middle of each stroke cell, linear in m and p
        return 900.0 + 400.0 * (L - 0.35) - 0.2 * (m - 350.0) + 100.0 * (p - 0.6e6) * 1e-6 \
            - 60.0 * np.sin(np.pi * (L - 0.35) / 0.05) ** 2
    t = SimpleNamespace(stroke=np.array([0.35, 0.40, 0.45]), mass=np.array([300.0, 400.0]),
                        pressure=np.array([0.5e6, 0.6e6]))
    t.entries = np.zeros((3, 2, 2, 4))
    q, cells = _proof_points(t, 10, 3)
    pt = SimpleNamespace(q=q, cells=cells, axes=(t.stroke, t.mass, t.pressure))
    node = np.stack([force(*np.meshgrid(t.stroke, t.mass, t.pressure, indexing="ij"))] * 2, axis=-1)
    pts = np.stack([force(q[:, 0], q[:, 1], q[:, 2])] * 2, axis=1)
    b = hold_bound(pt, node, pts)
    assert b.shape == (2, 1, 1, 2)
    for i in range(2):
        L = np.linspace(t.stroke[i], t.stroke[i + 1], 41)
        LL, MM, PP = np.meshgrid(L, t.mass, t.pressure, indexing="ij")
        true_min = force(LL, MM, PP).min()
        assert b[i, 0, 0, 0] <= true_min < node[i:i + 2].min() - 20.0       # it sags: below the corners
    # a field linear between the nodes: the bound is the least corner, nothing taken off
    lin = lambda L, m, p: 900.0 + 400.0 * L - 0.2 * m  # noqa: E731
    node_l = np.stack([lin(*np.meshgrid(t.stroke, t.mass, t.pressure, indexing="ij"))] * 2, axis=-1)
    bl = hold_bound(pt, node_l, np.stack([lin(q[:, 0], q[:, 1], q[:, 2])] * 2, axis=1))
    assert bl[0, 0, 0, 0] == pytest.approx(node_l[0:2].min(), abs=1e-6)
    spec = GridSpec(tuple(t.stroke), tuple(t.mass), tuple(t.pressure), program="cutoff-creep", hold_margin=850.0)
    table = SimpleNamespace(stroke=t.stroke, mass=t.mass, pressure=t.pressure,
                            metadata={"entries": {}, "promise": {}, "guarantee": {"assumptions": []}})
    assert node.min() >= 850.0 > b.min()
    with pytest.raises(TableError, match=r"cell\(s\) of the table of programs may hold their end with less than the "
                                         r"margin of 850 N .* extend in L 350\.\.400 mm, m 300\.\.400 kg"):
        _the_hold(table, spec, node, b)
    _the_hold(table, spec.__class__(**{**spec.__dict__, "hold_margin": 700.0}), node, b)   # within the margin
    assert table.metadata["promise"]["min_hold_force_n"] <= b.min() + 0.1
    assert table.metadata["guarantee"]["hold"]["safety"] == 2.0 and table.metadata["guarantee"]["assumptions"]


def test_a_gap_too_large_for_the_piston_to_arrive_is_refused_naming_the_gap():
    """A cutoff so early that the expanding air does not carry the piston to its end: refused
    before any table is written, the message naming the gap and what to change."""
    from tools.table import GridSpec, generate_table
    spec = GridSpec((0.425,), (340.0,), (0.63e6,), program="cutoff-creep", braking_end=0.75e-3, method="dopri5",
                    gap=(0.4, None))
    with pytest.raises(ParameterError, match=r"does not arrive even without braking.*the extend's 0\.4 of the "
                                             r"travel; a smaller --gap"):
        generate_table(spec, CylinderParams(valve=PORTS))


def test_a_one_node_table_of_programs_holds_over_three_cycles_as_the_bench_runs_it():
    """A cylinder of the default grid's range with its own one-node table of cutoff-creep programs
    at gap 0.25 (benchmarks/bench_table.py --per-cylinder found it): over three cycles from rest
    under the lockstep bench's sampled controller every stroke arrives without turning back and
    within the promise.  Its third extend used to turn back 0.124 mm: the cutoff alone 0.3 mm
    late, or the braking end alone 0.1 mm late, turns it back, and the proof moved the program's
    coordinates late together; it now runs every corner of the coordinates' lateness (each on
    time or late on its own) and lowers the braking coordinate for the corner that turns back."""
    from tools.programs import plant_program
    from tools.table import GridSpec, generate_table
    L, m, p = 0.39358699056874413, 280.30324268193135, 483527.683630232
    spec = GridSpec((L,), (m,), (p,), program="cutoff-creep", braking_end=0.75e-3, method="dopri5", gap=(0.25, None))
    t = generate_table(spec, CylinderParams(valve=PORTS)).table
    pe, pr_ = plant_program(t.program, PORTS, "extend"), plant_program(t.program, PORTS, "retract")
    e, r = t.lookup_program(L, m, p)
    c = simulate_program_cycle(CylinderParams(valve=PORTS, L=L, m=m, pm=p), (pe, list(e)), (pr_, list(r)), cycles=3,
                               dwell=0.3, settle=0.3, controller=LOCKSTEP)
    for s in c.strokes:
        assert s.reached and s.rebound < 1e-4 and s.max_impact <= t.metadata["promise"]["max_impact_m_s"], \
            (s.direction, s.rebound, s.max_impact)


def test_shifted_moves_each_coordinate_late_on_its_own_clipped_and_in_order():
    """ProgramRule.shifted: each coordinate moved later in the direction of travel by its own
    distance; a coordinate moved past the next drags it along (the controller switches through
    both at once); never past the stroke's end; a negative or non-finite lateness refused."""
    from tools.table.program import ProgramRule
    rule = ProgramRule("cutoff-creep", (0.2, None))
    p = [CylinderParams(valve=PORTS, L=0.4)]
    c = rule.coords(p, "extend", np.array([0.36]), np.array([0.38925]))
    assert c.shape == (1, 3)
    s = rule.shifted(p, "extend", c, np.array([[0.0, 0.3e-3, 0.0]]))
    assert s[0, 0] == c[0, 0] and s[0, 1] == pytest.approx(c[0, 1] + 0.3e-3) and s[0, 2] == c[0, 2]
    s = rule.shifted(p, "extend", c, np.array([[0.0, 0.04, 0.0]]))         # xb past xe and the end
    assert s[0, 1] == s[0, 2] == p[0].x_end
    r = rule.coords(p, "retract", np.array([0.04]), np.array([0.01075]))
    s = rule.shifted(p, "retract", r, np.array([[1e-3, 0.0]]))
    assert s[0, 0] == pytest.approx(r[0, 0] - 1e-3) and s[0, 1] == r[0, 1]
    for bad in (-1e-4, np.nan, np.inf):
        with pytest.raises(ParameterError, match="lateness"):
            rule.shifted(p, "extend", c, np.array([[0.0, bad, 0.0]]))


def test_a_runner_of_the_four_two_strokes_moves_its_braking_start_and_end_late():
    """The 4/2's lateness is its two coordinates' (a braking end before the end of the stroke is
    switched late as a program's is): a shift (n, 2) is the same strokes with x1 and x2 moved,
    clipped to the stroke and in order; another width is refused by name."""
    from tools.table import StrokeRunner
    from plant import StrokeOptions as SO
    p = CylinderParams()
    run = StrokeRunner(memo=False).simulate
    for bad in (np.zeros((1, 3)), np.zeros((1, 1))):
        with pytest.raises(ParameterError, match="two coordinates to move"):
            run([p], np.array([0.3]), np.array([0.39]), "extend", None, SO(), 1, shift=bad)
    got = run([p] * 3, np.array([0.3, 0.3, 0.3]), np.array([0.36, 0.36, 0.39]), "extend", None, SO(), 1,
              shift=np.array([[0.0, 2e-3], [0.07, 0.0], [0.0, 0.5]]))
    # (a braking start moved past its braking end: the controller switches through both at once)
    want = run([p] * 3, np.array([0.3, 0.3 + 0.07, 0.3]), np.array([0.36 + 2e-3, 0.3 + 0.07, p.x_end]), "extend",
               None, SO(), 1)
    np.testing.assert_array_equal(got.metrics, want.metrics)        # (nan where a stroke has no braking: alike)


#: the per-cylinder case of benchmarks/bench_table.py whose third extend turned back
TURN_BACK = (0.39358699056874413, 280.30324268193135, 483527.683630232)


def test_the_proof_runs_each_program_coordinate_late_on_its_own(monkeypatch):
    """The one-node table the proof made when its late strokes moved the coordinates together
    (one corner of the lateness: the cutoff and the braking coordinate late, the braking end on
    time) fails today's proof, which runs every corner, and names the corner that turns back."""
    import tools.table.proof as P
    from tools.table import GridSpec, generate_table, prove_table
    L, m, p = TURN_BACK
    spec = GridSpec((L,), (m,), (p,), program="cutoff-creep", braking_end=0.75e-3, method="dopri5", gap=(0.25, None))
    every = P._ProofPoints.late_masks

    def together(self, direction):     # the old proof's one late stroke
        masks = every(self, direction)
        return [mk for mk in masks if list(mk) == [1.0] * (len(mk) - 1) + [0.0]]
    monkeypatch.setattr(P._ProofPoints, "late_masks", together)
    old = generate_table(spec, CylinderParams(valve=PORTS)).table
    monkeypatch.setattr(P._ProofPoints, "late_masks", every)
    proof = prove_table(old)
    assert not proof.safe
    assert any("late" in f["state"] for f in proof.failures), [f["state"] for f in proof.failures]
    # named by number and by the switching it makes ("coordinate 1 (SE>CE) of 3 late")
    assert any(re.search(r"\d \([SEC]{2}>[SEC]{2}\)", f["state"]) for f in proof.failures), \
        [f["state"] for f in proof.failures]
    assert "late" in proof.summary()
    made = generate_table(spec, CylinderParams(valve=PORTS)).table     # today's, lowered for that corner
    assert prove_table(made).safe
    e_old = old.lookup_program(L, m, p)[0]
    e_new = made.lookup_program(L, m, p)[0]
    assert e_new[1] > e_old[1]      # its braking coordinate later, towards the end


def test_the_proof_runs_the_cycle_to_its_periodic_state_and_says_so(monkeypatch):
    """A table's cycle drifts after its second round (the adiabatic model's air cools from cycle
    to cycle; a program's trapped air moves): the proof runs rounds until the start states stop
    changing, says how many in the image, and a cylinder whose third cycle is above the limit
    is refused, not promised."""
    import tools.table.proof as P
    from dbc.errors import PromiseError
    from tools.table import GridSpec, generate_table
    four_two = GridSpec((0.4,), (350.0,), (0.6e6,), method="dopri5")
    t = generate_table(four_two, CylinderParams()).table
    pr = t.metadata["proof"]
    # its second round's start states are 0.47 K from its third's: a third round at least
    assert pr["cycle_rounds"] >= 3 and pr["cycle_drift"]["converged"], pr
    assert pr["cycle_drift"]["temperature_left_k"] <= P.CYCLE_DT and pr["cycle_drift"]["pressure_left_pa"] <= P.CYCLE_DP
    assert any("the cycle: " in a and "not reached" not in a for a in t.metadata["guarantee"]["assumptions"])
    # a drift that never settles: the proof runs CYCLE_ROUNDS rounds and the image says so
    monkeypatch.setattr(P, "CYCLE_DT", 1e-12)
    monkeypatch.setattr(P, "CYCLE_DP", 1e-12)
    t = generate_table(four_two, CylinderParams()).table
    pr = t.metadata["proof"]
    assert pr["cycle_rounds"] == P.CYCLE_ROUNDS and not pr["cycle_drift"]["converged"], pr
    assert any(f"not reached in {P.CYCLE_ROUNDS} rounds" in a for a in t.metadata["guarantee"]["assumptions"])
    from tools.table import prove_table
    assert "NOT SETTLED" in prove_table(t, points_per_cell=1).summary()      # what generate and verify print
    monkeypatch.undo()
    # bench_table.py --per-cylinder's cylinder that hit 0.1503 m/s in its third cycle
    L, m, p = 0.469, 344.5, 0.671e6
    spec = GridSpec((L,), (m,), (p,), program="cutoff-creep", braking_end=0.75e-3, method="dopri5", gap=(0.25, None))
    with pytest.raises(PromiseError, match="cell bound does not cover"):
        generate_table(spec, CylinderParams(valve=PORTS))
    every = P._ProofPoints.late_masks
    monkeypatch.setattr(P, "CYCLE_ROUNDS", 2)          # the old proof: two rounds, the coordinates late together
    monkeypatch.setattr(P._ProofPoints, "late_masks",
                        lambda self, d: [mk for mk in every(self, d) if list(mk) == [1.0] * (len(mk) - 1) + [0.0]])
    old = generate_table(spec, CylinderParams(valve=PORTS)).table
    assert old.metadata["promise"]["max_impact_m_s"] <= 0.15
    from tools.programs import plant_program
    pe, pr_ = plant_program(old.program, PORTS, "extend"), plant_program(old.program, PORTS, "retract")
    e, r = old.lookup_program(L, m, p)
    c = simulate_program_cycle(CylinderParams(valve=PORTS, L=L, m=m, pm=p), (pe, list(e)), (pr_, list(r)), cycles=3,
                               dwell=0.3, settle=0.3, controller=LOCKSTEP)
    assert max(s.max_impact for s in c.strokes) > 0.15        # what the old promise did not cover


def test_a_retract_hold_closes_chamber_2_on_its_air_and_the_table_says_so():
    """``--retract-hold EC``: the retract holds with chamber 2 closed on the air it arrived with (the
    load and that air press the piston on its stop) instead of filling it to the supply through
    the dwell. The rule, its text and its metadata carry it (the template's own hold, named, is
    no change: the image is the 4/2's as before); a table made with it runs that hold as the
    controller runs the image's program, holds the end above the margin, takes less air a cycle
    than the same node's table with the 4/2's hold, and its next extend's cliff is steeper (why
    it is not the default: docs/tables.md)."""
    from tools.programs import plant_program
    from tools.table import GridSpec, generate_table
    from tools.table.program import ProgramRule
    r = ProgramRule("cutoff-creep", None, None, "EC")
    assert r.text == "cutoff-creep+4/2=SE,CE,*CC,CE/CE|ES,*SE,ES/EC"
    assert r.metadata()["retract_hold"] == "EC" and ProgramRule.from_metadata({"program_rule": r.metadata()}) == r
    same = ProgramRule("cutoff-creep", None, None, "ES")
    assert same == ProgramRule("cutoff-creep") and "retract_hold" not in same.metadata()
    with pytest.raises(ParameterError, match="are for a table of programs"):
        GridSpec((0.4,), (400.0,), (0.6e6,), retract_hold="EC").validate()
    with pytest.raises(TableError, match="retract_hold must be a port state's letters"):   # a state's code is no name
        ProgramRule.from_metadata({"program_rule": dict(r.metadata(), retract_hold=5)})
    made = {}
    for hold in ("ES", "EC"):
        made[hold] = generate_table(GridSpec((0.4,), (400.0,), (0.6e6,), program="cutoff-creep", braking_end=0.75e-3,
                                             method="dopri5", proof_points=1, max_impact=0.3, retract_hold=hold),
                                    CylinderParams(valve=PORTS)).table
    t = unpack(pack(made["EC"]))
    assert t.program.endswith("|ES,*SE,ES/EC") and t.metadata["program_rule"]["retract_hold"] == "EC"
    assert made["ES"].program.endswith("|ES,*SE,ES/ES")
    p = CylinderParams(valve=PORTS, L=0.4, m=400.0)
    air = {}
    for hold, tab in made.items():
        pe, pr_ = plant_program(tab.program, PORTS, "extend"), plant_program(tab.program, PORTS, "retract")
        ext, ret = tab.lookup_program(p.L, p.m, p.pm)
        c = simulate_program_cycle(p, (pe, list(ext)), (pr_, list(ret)), cycles=2, dwell=0.3, settle=0.3,
                                   controller=LOCKSTEP)
        assert all(s.reached and s.rebound < 1e-4 for s in c.strokes), hold
        assert all(s.max_impact <= tab.metadata["promise"]["max_impact_m_s"] + 1e-9 for s in c.strokes), hold
        assert tab.metadata["promise"]["min_hold_force_n"] >= 140.0
        air[hold] = (c.strokes[2].air_supply, c.strokes[3].air_supply)
    # the retract (its stroke and its hold) takes a fifth less, the cycle a tenth
    assert air["EC"][1] < 0.8 * air["ES"][1] and sum(air["EC"]) < 0.9 * sum(air["ES"]), air
    promise = {h: made[h].metadata["promise"]["v_on_time_max_m_s"] for h in made}
    assert promise["EC"] > promise["ES"], promise
    # a hold that supplies chamber 1 at the retracted end drives the piston off its stop through
    # the dwell (a review found it made, verified and benched, the piston 110-280 mm off its stop):
    # it holds nothing, and the table is refused naming the node
    with pytest.raises(TableError, match="retract at L 400 mm.*not held.*off its stop"):
        generate_table(GridSpec((0.4,), (400.0,), (0.6e6,), program="cutoff-creep", braking_end=0.75e-3,
                                method="dopri5", proof_points=1, max_impact=1.0, retract_hold="SE"),
                       CylinderParams(valve=PORTS))
