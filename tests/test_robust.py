"""Robust tables over an uncertainty set (tools.robust) and where their strokes run (tools.distribute)."""
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from firmware_sim.table import pack, unpack
from plant import CylinderParams, ParameterError, simulate_strokes
from tools.distribute import TASK_STROKES, DaskEngine, InlineEngine, SchedulerError, check_address, split_tasks
from tools.robust import UncertaintySet, load_uncertainty
from tools.table import GridSpec, generate_table, prove_table

#: a small robust table: 2 x 2 x 1 grid, mass +-5 % and an energising dead time of 0..4 ms
#: (4 corners + centre + 1 sample = 6 plants), the adaptive kernel
UNC = UncertaintySet(mass=(0.95, 1.05), tau_on=(0.0, 0.004), samples=1)
# every plant of the set at 200 kg hits at ~0.22 m/s braking the clearance from its cliff: the
# limit these tests make their tables at is named
SPEC = GridSpec((0.3, 0.4), (200.0, 300.0), (0.6e6,), proof_points=1, uncertainty=UNC, method="dopri5",
                max_impact=0.4)


def image(result) -> bytes:
    """The image with its creation time fixed (the one field that differs run to run)."""
    t = result.table
    t.metadata["created"] = "-"
    return pack(t)


@pytest.fixture(scope="module")
def inline(run_cache):
    return run_cache.get("robust-inline", lambda _: generate_table(SPEC))


def write(tmp_path, text, name="u.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_uncertainty_set_plants_are_corners_centre_and_samples():
    pts = UNC.points()
    assert len(pts) == UNC.count() == 6
    corners = {(p["mass"], p["tau_on"]) for p in pts[:4]}
    assert corners == {(0.95, 0.0), (0.95, 0.004), (1.05, 0.0), (1.05, 0.004)}
    assert pts[4] == {"mass": 1.0, "tau_on": 0.002}
    assert 0.95 < pts[5]["mass"] < 1.05 and 0.0 < pts[5]["tau_on"] < 0.004
    p = UncertaintySet.apply(CylinderParams(m=200.0), pts[1])
    assert p.m == pytest.approx(0.95 * 200.0) and p.tau_on == 0.004 and p.valve_timed


def test_uncertainty_file_round_trip_and_refusals(tmp_path):
    good = write(tmp_path, "mass = [0.9, 1.1]\npressure = [0.95, 1.05]\ntau_on_ms = [0, 8]\ntau_off_ms = [0, 12]\n")
    u = load_uncertainty(good)
    assert u.tau_off == (0.0, 0.012) and u.count() == 16 + 1 + 3
    assert UncertaintySet.from_dict(u.to_dict()) == u
    cases = [("mass = [0.9, 1.1]\nmas = [1, 2]\n", "unknown key.*mas"),
             ("mass = [1.1, 0.9]\n", "lower bound 1.1 is above the upper bound 0.9"),
             ("mass = [-0.5, 1.1]\n", "mass .* must lie within"),
             ("pressure = ['a', 1.0]\n", "pressure bounds must be numbers"),
             ("tau_on_ms = [0, 5000]\n", "tau_on_ms .* must lie within"),
             ("mass = 1.0\n", "mass must be \\[lower, upper\\]"),
             ("mass = [1.0, 1.0]\n", "nothing is uncertain"),
             ("mass = [0.9, 1.1]\nsamples = -1\n", "samples"),
             ("mass = [0.9, 1.1\n", "not valid TOML")]
    for text, msg in cases:
        with pytest.raises(ParameterError, match=msg):
            load_uncertainty(write(tmp_path, text))
    with pytest.raises(ParameterError, match="has none"):     # the paper's cylinder has no friction
        load_uncertainty(write(tmp_path, "friction = [0.8, 1.2]\n"), CylinderParams())
    with pytest.raises(ParameterError, match="ISO 6358"):
        load_uncertainty(write(tmp_path, "b = [0.2, 0.4]\n"), CylinderParams())


def test_scheduler_address_refused_before_work():
    for bad in ("http://127.0.0.1:8786", "127.0.0.1:8786", "tcp://host", "tcp://h:99999", "", "tcp://h:1; rm"):
        with pytest.raises(ParameterError, match="--scheduler must be"):
            check_address(bad)
    check_address("tcp://127.0.0.1:8786")
    check_address("local")
    with pytest.raises(SchedulerError, match="cannot reach the scheduler"):
        DaskEngine("tcp://127.0.0.1:9", connect_timeout=2.0)    # nothing listens on the discard port


def test_cli_refuses_bad_uncertainty_and_scheduler_before_any_work(tmp_path, capsys):
    from tools.cli import main
    u = write(tmp_path, "mass = [0.9, 1.1]\nwhat = 3\n")
    base = ["table", "generate", "--stroke", "300", "--mass", "200", "--pressure", "0.6", "--out",
            str(tmp_path / "t"), "--no-progress"]
    for extra, said in ((["--uncertainty", u], "unknown key(s) what"),
                        (["--scheduler", "udp://127.0.0.1:1"], "--scheduler must be 'local' or tcp://HOST:PORT"),
                        (["--scheduler", "tcp://127.0.0.1:9"], "cannot reach the scheduler")):
        assert main(base + extra) == 2
        assert said in capsys.readouterr().err
    assert not (tmp_path / "t.bin").exists()


def test_tasks_are_whole_cylinders_independent_of_the_workers():
    assert split_tasks(15, 100, "rk4") == [(0, 50), (50, 100)]    # 1500 strokes: 2 tasks of >= 512, even
    assert split_tasks(15, 60, "rk4") == [(0, 60)]                 # 900 strokes: one task
    assert split_tasks(15, 300, "dopri5") == [(0, 150), (150, 300)]    # 4500 strokes: 2 tasks of >= 2048
    for k, n in ((1, 1), (15, 3), (2, 1000), (7, 5000)):
        t = split_tasks(k, n, "dopri5")
        assert t[0][0] == 0 and t[-1][1] == n and all(a < b for a, b in t)
        assert all((b - a) * k >= TASK_STROKES["dopri5"] for a, b in t) or len(t) == 1


def test_robust_table_records_its_set_and_holds_for_every_plant(inline):
    md = unpack(pack(inline.table)).metadata
    assert md["uncertainty"] == {"mass": [0.95, 1.05], "tau_on_ms": [0.0, 4.0], "samples": 1, "seed": 1, "plants": 6}
    assert md["kernel"] == {"method": "dopri5", "rtol": 1e-8}
    assert inline.proof.safe and inline.proof.points == 6 * 6   # (4 nodes + centre + 1 point) x 6 plants
    # the bound over the cell and the falsification, every plant of the set at every point
    gu = md["guarantee"]
    assert gu["cells"] == 1 and gu["falsification"]["counter_examples"] == 0 and gu["falsification"]["strokes"] > 0
    assert md["promise"]["max_impact_m_s"] >= max(gu["cell_impact_m_s"])
    assert inline.falsification.max_impact.shape == (1, 2) and np.all(np.isfinite(inline.falsification.max_impact))
    # independently of the generator: at every node, each corner plant braking at the entry moved
    # most of the clearance (0.04 of 0.05 mm: the kernels' cliffs differ by micrometres) towards
    # the cliff still arrives without turning back (the fixed-step kernel here)
    t = inline.table
    for i, L in enumerate(t.stroke):
        for j, m in enumerate(t.mass):
            e = t.entries[i, j, 0]
            nominal = CylinderParams(L=L, m=m, pm=0.6e6)
            for pt in UNC.points()[:4]:
                p = UncertaintySet.apply(nominal, pt)
                b = simulate_strokes(p, [e[0] - 0.04e-3], [e[1]], "extend")
                assert b.reached[0] and b.rebound[0] < 1e-6, (L, m, pt)


def test_nominal_table_is_not_robust_where_the_robust_one_is(inline):
    """The set matters: the nominal table's extend entries brake earlier (a longer braking
    distance) than the robust ones, and some plant of the set braking at a nominal entry moved
    the clearance towards the cliff turns back; at the robust entries none does (above)."""
    # the nominal nodes' own entries (no bound over the cell, which would lower them on its own)
    nominal = generate_table(GridSpec(SPEC.stroke, SPEC.mass, SPEC.pressure, proof_points=1, method="dopri5",
                                      max_impact=SPEC.max_impact), prove=False)
    ne, re_ = nominal.table.entries, inline.table.entries
    assert np.all(ne[..., 0] <= re_[..., 0]) and np.any(ne[..., 0] < re_[..., 0] - 1e-4)   # extend x1 [m]
    turned = 0
    for i, L in enumerate(nominal.table.stroke):
        for j, m in enumerate(nominal.table.mass):
            e = ne[i, j, 0]
            for pt in UNC.points()[:4]:
                p = UncertaintySet.apply(CylinderParams(L=L, m=m, pm=0.6e6), pt)
                b = simulate_strokes(p, [e[0] - 0.05e-3], [e[1]], "extend")
                turned += int(not b.reached[0] or b.rebound[0] >= 1e-6)
    assert turned > 0


@pytest.mark.slow
@pytest.mark.slow
def test_robust_table_same_bytes_in_process_and_on_a_local_cluster_with_a_worker_killed(inline, monkeypatch):
    """The small table on two worker processes, one of them killed while it runs a task (tasks
    cut small here so that a round has several): dask runs its tasks again, the image is the
    same bytes."""
    import tools.distribute as D
    reference = image(inline)
    killed = []
    monkeypatch.setattr(D, "TASK_STROKES", {"rk4": 32, "dopri5": 32})
    with DaskEngine("local", 2) as eng:
        assert eng.workers == 2

        def progress(n):      # after a few tasks, SIGKILL a worker process (ours) with a task in flight
            if eng.tasks >= 4 and not killed:
                busy = [a for a, keys in eng.client.processing().items() if keys]
                if busy:
                    pid = eng.pids()[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
        eng.progress = progress
        res = generate_table(SPEC, engine=eng)
        assert killed and eng.tasks > 4
    assert image(res) == reference
    # the proof again, on the in-process tasks: the image's set and kernel are what it runs
    proof = prove_table(unpack(reference), points_per_cell=1, engine=InlineEngine())
    assert proof.safe and proof.points == 6 * 6


def test_the_stroke_memo_changes_no_byte_of_the_image(inline):
    """The memo answers a stroke asked again by value (a proof correction round, a cycle state
    met twice); made without it, the image is the same bytes and more strokes were simulated."""
    import tools.table as T
    runner = T.StrokeRunner.for_spec(SPEC, memo_k=0)      # no batch goes through the memo
    plain = generate_table(SPEC, runner=runner)
    assert runner.hits == 0 and runner.memo == {}
    assert image(plain) == image(inline)
    assert plain.strokes > inline.strokes


def test_no_dask_imported_without_a_scheduler():
    code = ("import sys; import tools.table, tools.distribute, tools.robust, tools.cli; "
            "from tools.table import GridSpec; from tools.distribute import InlineEngine; InlineEngine(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_table_show_prints_the_uncertainty_set(inline, tmp_path):
    from tools.table import write_outputs
    paths = write_outputs(inline, str(tmp_path / "robust"))
    r = subprocess.run([sys.executable, "-m", "tools.cli", "table", "show", paths["bin"]], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "robust over an uncertainty set of 6 plants (corners, centre, 1 samples, seed 1): mass 0.95..1.05, " \
           "tau_on_ms 0..4" in r.stdout
    assert "stroke kernel dopri5 (rtol 1e-08)" in r.stdout


@pytest.mark.slow
def test_cli_generates_on_a_local_cluster_and_counts_tasks(tmp_path):
    out = tmp_path / "t"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "table", "generate", "--stroke", "300", "--mass", "200",
                        "--pressure", "0.6", "--kernel", "dopri5", "--proof-points", "0", "--scheduler", "local",
                        "--workers", "1", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "1 worker(s) at local" in r.stderr
    # dask's own INFO log (scheduler, nanny, a closing comm's traceback) only with -v
    assert "INFO distributed" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    t = unpack(open(str(out) + ".bin", "rb").read())
    assert t.metadata["kernel"]["method"] == "dopri5" and "uncertainty" not in t.metadata


#: a robust table of cutoff-creep programs (the retract's 4/2) on the independent ports: L
#: 350-450 mm at 350 kg, 0.6 MPa, mass +-5 % and an energising dead time of 0..4 ms on every valve
#: (6 plants); every plant of the set braking the clearance from its cliff with a valve 4 ms late
#: hits at ~0.25 m/s on the retract, so the limit is named
UNC_P = UncertaintySet(mass=(0.95, 1.05), tau_on=(0.0, 0.004), samples=1)
SPEC_P = GridSpec((0.35, 0.45), (350.0,), (0.6e6,), proof_points=2, uncertainty=UNC_P, method="dopri5",
                  max_impact=0.3, program="cutoff-creep", braking_end=0.75e-3)


@pytest.fixture(scope="module")
def robust_programs(run_cache):
    from dbc.valves import PORTS
    return run_cache.get("robust-programs", lambda _: generate_table(SPEC_P, CylinderParams(valve=PORTS)))


def test_a_robust_table_of_programs_holds_for_every_plant_of_its_set_between_its_nodes(robust_programs):
    """A robust table of switching programs (its strokes run as program tasks, in process here):
    the image records the set and the program, the proof, the bound and the falsification ran
    every plant; then, independently, each plant of the set at random cylinders of the range,
    run as a lockstep bench runs them (two cycles from rest, 300 ms dwell, 1 ms scan, 0.2 ms
    latency, the controller's own lookup): every stroke arrives without turning back, every
    impact within the promise, every end held above the margin."""
    from dbc.valves import PORTS
    from cycles import check_program_strokes
    from plant import SampledController
    from plant.program import simulate_program_cycle
    from tools.programs import plant_program
    res = robust_programs
    t = unpack(pack(res.table))
    md = t.metadata
    assert t.format_version == 2 and t.program.startswith("cutoff-creep+4/2=")
    assert md["uncertainty"]["plants"] == 6 and md["uncertainty"]["tau_on_ms"] == [0.0, 4.0]
    assert res.proof.safe and res.proof.points % 6 == 0
    gu, promise = md["guarantee"], md["promise"]
    assert gu["falsification"]["counter_examples"] == 0 and gu["falsification"]["strokes"] > 0
    assert promise["max_impact_m_s"] <= SPEC_P.max_impact
    assert promise["min_hold_force_n"] >= promise["hold_margin_n"]
    pe, pr_ = plant_program(t.program, PORTS, "extend"), plant_program(t.program, PORTS, "retract")
    lockstep = SampledController(1e-3, 0.2e-3, 1e-5)
    rng = np.random.default_rng(11)
    worst = 0.0
    for L in np.concatenate([rng.uniform(0.35, 0.45, 3), [0.45]]):
        nominal = CylinderParams(valve=PORTS, L=float(L), m=350.0)
        ext, ret = t.lookup_program(nominal.L, nominal.m, nominal.pm)
        for pt in UNC_P.points():
            p = UncertaintySet.apply(nominal, pt)
            c = simulate_program_cycle(p, (pe, list(ext)), (pr_, list(ret)), cycles=2, dwell=0.3, settle=0.5,
                                       controller=lockstep)
            assert len(c.strokes) == 4
            worst = max(worst, check_program_strokes(c.strokes, p, promise, (L, pt)))
    assert worst > 0.1        # the set's dead time makes the retract hit: the check is where it binds


def test_table_verify_says_it_ran_a_robust_table_of_programs_over_its_set(robust_programs, tmp_path, capsys):
    from tools.cli import main
    (tmp_path / "r.bin").write_bytes(pack(robust_programs.table))
    # made with 2 proof points a cell, verified at the default 10 (and the falsification): the
    # retract's late braking end once turned a point between the proof's back (0.023 mm past that
    # corner's cliff), which the cliffs now include (tools.table.entries.LateEnd)
    assert main(["table", "verify", str(tmp_path / "r.bin"), "--simulate", "--budget", "100", "--no-progress",
                 "--max-impact", "0.3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok:") and "every point over the 6 plants of the image's uncertainty set" in out


@pytest.mark.parametrize("edit,needle", [
    (lambda u: u.update(plants=99), "plants 99 is not the set's own count (6: 2 ** 2 corners, the centre and 1 samples)"),
    (lambda u: u.update(samples=999), "uncertainty samples must be a whole number in 0.."),
    (lambda u: u.update(mass=[1.05, 0.95]), "uncertainty mass: lower bound 1.05 is above the upper bound 0.95"),
    (lambda u: u.update(weight=[1, 2]), "unknown key(s) weight"),
    (lambda u: u.update(plants=6.0), "plants 6.0 is not the set's own count"),
    (lambda u: u.pop("plants"), "it records no plant count (plants)"),
    (lambda u: u.update(mass=[10 ** 400, 1]), "mass bounds must be finite numbers, got one of 401 digits"),
    # checked with the image's own cylinder and grid, as a set file is by table generate
    (lambda u: u.update(pressure=[0.1, 1.0], plants=10), "makes a plant with a supply pressure of 0.06 MPa, outside"),
    (lambda u: u.update(b=[0.2, 0.5], plants=10), "uncertainty b is the critical pressure ratio of ISO 6358 lines"),
], ids=["plants", "samples", "bounds", "unknown", "float-plants", "no-plants", "huge", "grid", "cylinder"])
def test_a_robust_image_whose_set_was_edited_is_refused_by_show_verify_and_install(robust_programs, tmp_path, edit,
                                                                                  needle):
    """An image's uncertainty set edited by hand, the CRC resealed: the plant count it records is
    the set's own, and the set is checked as a set file is; show, verify and install refuse it by
    name (exit status 2) and the flash keeps the table it had."""
    import copy
    import io
    import re
    from contextlib import redirect_stderr
    from firmware_sim.flash import FlashBanks
    from tools.cli import main
    good = pack(robust_programs.table)
    fl = tmp_path / "fl"
    FlashBanks(str(fl)).install(good)
    t = copy.deepcopy(unpack(good))
    edit(t.metadata["uncertainty"])
    object.__setattr__(t, "validate", lambda: t)
    (tmp_path / "bad.bin").write_bytes(pack(t))
    for argv in (["table", "show", str(tmp_path / "bad.bin")], ["table", "verify", str(tmp_path / "bad.bin")],
                 ["table", "install", str(tmp_path / "bad.bin"), "--flash", str(fl)]):
        err = io.StringIO()
        with redirect_stderr(err):
            assert main(argv) == 2, (argv, err.getvalue())
        assert re.search(r"bad\.bin: the image's uncertainty set: .*" + re.escape(needle), err.getvalue()), err.getvalue()
    assert FlashBanks(str(fl)).table.sequence == unpack(good).sequence


def test_a_robust_table_of_programs_is_the_same_bytes_run_as_a_clusters_tasks(robust_programs):
    """Its strokes as tools.distribute's program tasks, cut small so that a round has many (what a
    cluster's workers run, each task on its own): the image is the same bytes; and a program task
    of the other direction's program is refused by name."""
    import tools.distribute as D
    from dbc.valves import PORTS
    from plant.program import template
    from plant import Solver
    reference = image(robust_programs)
    eng = InlineEngine()
    old = dict(D.TASK_STROKES)
    try:
        D.TASK_STROKES.update({"rk4": 64, "dopri5": 64})
        res = generate_table(SPEC_P, CylinderParams(valve=PORTS), engine=eng)
    finally:
        D.TASK_STROKES.update(old)
    assert eng.tasks > 10 and image(res) == reference
    p = CylinderParams(valve=PORTS)
    with pytest.raises(ParameterError, match="holds the extend program"):
        D.run_task(([p], np.array([[0.25, 0.33]]), template("cutoff", "extend"), "retract", None,
                    Solver("dopri5"), None, False))
