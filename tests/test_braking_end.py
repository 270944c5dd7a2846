"""A table that brakes to a point before the end of the stroke (``table generate --braking-end``,
GridSpec.braking_end): the paper's braking end x2, where the valve drives again."""
import numpy as np
import pytest

from dbc.errors import ParameterError


def test_the_braking_end_is_checked_by_name():
    from tools.table import BRAKING_END_MAX, GridSpec
    assert BRAKING_END_MAX == 5e-3        # the CLI's --braking-end range (0..5 mm)
    for bad in (-1e-4, 5.01e-3, float("nan"), float("inf"), True, "0.5"):
        with pytest.raises(ParameterError, match="braking_end must be within 0..5 mm before the end"):
            GridSpec((0.3,), (250.0,), (0.5e6,), braking_end=bad).validate()
    GridSpec((0.3,), (250.0,), (0.5e6,), braking_end=BRAKING_END_MAX).validate()


@pytest.mark.parametrize("value", ["-0.1", "5.01", "nan", "x"])
def test_the_cli_refuses_a_braking_end_out_of_range(value, capsys):
    from tools.cli import main
    assert main(["table", "generate", "--braking-end", value, "--out", "/nonexistent/never"]) == 2
    assert "argument --braking-end" in capsys.readouterr().err


def test_braking_ends_before_the_end_and_a_start_past_it_brakes_over_nothing():
    from plant import CylinderParams, Solver, simulate_strokes
    from tools.cliff import Braking, Strokes
    p = CylinderParams(L=0.3, m=250.0, pm=0.5e6)
    for direction, sign in (("extend", -1.0), ("retract", 1.0)):
        d = Braking([p, p], direction, 0.75e-3)
        far = p.x_end if direction == "extend" else p.x_start
        assert np.allclose(d.end, far + sign * 0.75e-3)
        assert d.take([1]).end_offset == 0.75e-3
        seen = []

        def sim(P, X1, X2, dr, Y0, opts, k):
            seen.append((X1.copy(), X2.copy()))
            return simulate_strokes(P, X1, X2, dr, solver=Solver("dopri5", rtol=1e-8), options=opts, y0=Y0)

        # a braking distance shorter than the braking end's: x1 = x2, no braking at all
        r = Strokes(sim).run(d, np.array([[0.2e-3, 30e-3], [0.5e-3, 40e-3]]))
        X1, X2 = seen[0]
        assert np.allclose(X2, far + sign * 0.75e-3)
        assert X1[0] == X2[0] and X1[2] == X2[2]
        assert np.allclose(X1[[1, 3]], far + sign * np.array([30e-3, 40e-3]))
        assert r["ok"][0, 0]                  # unbraked: it arrives, hard
        assert r["v"][0, 0] > 0.3


def test_a_braking_end_before_the_end_lowers_the_floor_a_table_braking_to_the_end_cannot(tmp_path, capsys):
    """A short light cylinder (300-350 mm, 250-300 kg, 0.5 MPa) braking to the end arrives at
    ~5 mm/s just late of its cliff, but the braking air then pushes it back off its stop and
    the drive returns it at 0.11-0.12 m/s: no compensated table of it keeps 0.10 m/s.  Braking
    to 0.75 mm before the end one does, and the compensating controller holds its promise on
    cylinders between the nodes, in cycles."""
    from dbc.errors import PromiseError  # noqa: F401  (the refusal's exit status is 3)
    from firmware_sim.table import unpack
    from plant import CylinderParams, SampledController, simulate_cycle
    from tools.cli import main
    grid = ["--stroke", "300:350:50", "--mass", "250:300:50", "--pressure", "0.5", "--compensate",
            "--max-impact", "0.10", "--no-progress"]
    assert main(["table", "generate", *grid, "--out", str(tmp_path / "end")]) == 3
    err = capsys.readouterr().err
    assert "hit harder than --max-impact" in err and "--braking-end 0.75" in err
    out = tmp_path / "x2"
    assert main(["table", "generate", *grid, "--braking-end", "0.75", "--out", str(out)]) == 0
    t = unpack((tmp_path / "x2.bin").read_bytes())
    md = t.metadata
    assert md["braking_end_before_end"] == pytest.approx(0.75e-3)
    assert md["promise"]["max_impact_m_s"] <= 0.10
    e = t.entries
    x01 = t.x01
    L = np.asarray(t.stroke)[:, None, None]
    assert np.allclose(e[..., 1], L - x01 - 0.75e-3, atol=1e-8)     # extend x2
    assert np.allclose(e[..., 3], x01 + 0.75e-3, atol=1e-8)         # retract x2
    main(["table", "show", str(tmp_path / "x2.bin")])
    assert "braking ends 0.75 mm before the end of the stroke" in capsys.readouterr().out
    ctrl = SampledController(1e-3, 0.2e-3, compensate=True)
    rng = np.random.default_rng(7)
    worst = 0.0
    for Lq, m in zip(0.3 + 0.05 * rng.random(6), 250.0 + 50.0 * rng.random(6)):
        e1, e2, r1, r2 = t.lookup(Lq, m, 0.5e6)
        assert e2 == pytest.approx(Lq - x01 - 0.75e-3, abs=1e-8)     # interpolated, still 0.75 mm short
        st = simulate_cycle(CylinderParams(L=Lq, m=m, pm=0.5e6), (e1, e2), (r1, r2), cycles=2, dwell=0.3,
                            settle=0.5, controller=ctrl, record=False).strokes
        for s in st:
            assert s.reached and s.rebound <= 1e-4 and s.max_impact <= md["promise"]["max_impact_m_s"], (Lq, m, s)
            worst = max(worst, s.max_impact)
    assert worst > 0.0


def test_an_images_braking_end_is_checked_against_its_entries():
    """metadata.braking_end_before_end is a number within 0..5 mm and what every entry's x2 holds;
    an image that says otherwise is refused by name (table show printed 1000 mm for a forged one)."""
    from firmware_sim.table import CoordinateTable, TableError, pack, unpack

    def image(x2_short, said):
        t = CoordinateTable(np.array([0.3, 0.4]), np.array([250.0]), np.array([0.5e6]), np.zeros((2, 1, 1, 4)),
                            metadata={} if said is None else {"braking_end_before_end": said})
        t.entries[..., 0] = t.stroke[:, None, None] * 0.9
        t.entries[..., 1] = t.stroke[:, None, None] - 0.01 - x2_short
        t.entries[..., 2] = 0.03
        t.entries[..., 3] = 0.01 + x2_short
        return t
    assert unpack(pack(image(0.75e-3, 0.75e-3).validate())).metadata["braking_end_before_end"] == 0.75e-3
    image(0.75e-3, None).validate()                   # an image may brake short without saying so
    for said, why in ((True, "must be a number within 0..0.005"), (-0.004, "must be a number within 0..0.005"),
                      (1e300, "must be a number within 0..0.005"), ("0.75", "must be a number within 0..0.005"),
                      (0.5e-3, "braking_end_before_end = 0.5 mm, but at grid point (0, 0, 0) the extend braking "
                               "end is 0.750 mm before the end")):
        with pytest.raises(TableError, match=why.replace("(", r"\(").replace(")", r"\)")):
            image(0.75e-3, said).validate()


def test_a_braking_end_longer_than_a_tenth_of_the_travel_is_refused_by_name():
    from tools.table import GridSpec
    with pytest.raises(ParameterError, match=r"braking_end 5 mm is more than a tenth of the travel of the 21 mm "
                                             r"stroke \(1 mm\)"):
        GridSpec((0.021, 0.3), (250.0,), (0.5e6,), braking_end=5e-3, max_impact=5).validate()
    GridSpec((0.07, 0.3), (250.0,), (0.5e6,), braking_end=5e-3).validate()


@pytest.mark.parametrize("program", [None, "cutoff-creep"])
def test_the_cliffs_of_a_table_braking_to_a_point_are_its_late_braking_ends(program):
    """The controller switches the braking end late by up to one scan plus the latency, and
    braking that much longer turns back a stroke that on time just arrives: the cliffs a table
    with a braking end keeps its clearance from (and its bound interpolates) are that corner's
    (tools.table.entries.LateEnd), 30-100 um earlier here.  A robust table of programs made
    with 2 proof points a cell once failed between them by that (tests/test_robust.py)."""
    from dbc.valves import PORTS
    from plant import CylinderParams
    from tools import cliff
    from tools.table import GridSpec, StrokeRunner
    from tools.table.entries import LateEnd, _late_end
    spec = GridSpec((0.35, 0.45), (350.0,), (0.6e6,), method="dopri5", max_impact=0.3, program=program,
                    braking_end=0.75e-3)
    base = CylinderParams(valve=PORTS) if program else CylinderParams()
    P = [base.replace(L=L, m=350.0) for L in (0.35, 0.45)]
    st = StrokeRunner.for_spec(spec).strokes()
    assert not isinstance(_late_end(st, GridSpec((0.35,), (350.0,), (0.6e6,), method="dopri5"), "extend"), LateEnd)
    for direction in ("extend", "retract"):
        d = spec.braking(P, direction)
        le = _late_end(st, spec, direction)
        assert isinstance(le, LateEnd)
        kw = dict(target_velocity=spec.target_velocity, resolution=spec.resolution, target=False)
        on, late = cliff.search(d, st, **kw), cliff.search(d, le, **kw)
        assert np.all(on.u_crit - late.u_crit > 20e-6), (direction, on.u_crit - late.u_crit)
        # between them: on time it arrives; its braking end late by its crossing speed times the
        # window (what the proof's lateness corner runs) turns it back
        u = (on.u_crit + late.u_crit)[:, None] / 2
        r = st.run(d, u, arrival_only=True)
        assert r["ok"].all()
        nc = 2 if program is None else spec.rule.program(direction).ncoords
        shift = np.zeros((2, 1, nc))
        shift[:, 0, -1] = r["vswitch"][:, 0] * spec.late_window
        assert not st.run(d, u, arrival_only=True, shift=shift)["ok"].any()
        assert not le.run(d, u, arrival_only=True)["ok"].any()


def test_a_braking_start_lowered_onto_a_braking_end_off_the_micrometre_grid_stays_on_it():
    """The proof lowers a braking start at most onto its braking end (braking over nothing); the
    image's micrometre rounding towards the end then must not put it a roundoff past a braking
    end that is itself off the grid (x01 + 0.75 mm in floating point): it did, and the generator
    died on "retract x1 below x2" (a table of programs braking its retract by cutoff-creep)."""
    from tools.table.image import _on_the_image_grid
    x01 = 0.01
    x2r, x2e = x01 + 0.75e-3 + 3e-13, 0.39 - 0.75e-3 - 3e-13
    e = np.array([[[[x2e, x2e, x2r, x2r], [0.3712345, x2e, 0.0412345, x2r]]]])
    out = _on_the_image_grid(e.copy())
    assert np.all(out[..., 0] <= out[..., 1]) and np.all(out[..., 2] >= out[..., 3])
    assert out[0, 0, 1, 0] == pytest.approx(0.371235, abs=1e-12) and out[0, 0, 1, 2] == pytest.approx(0.041234, abs=1e-12)


def test_the_proof_of_a_4_2_table_with_a_braking_end_checks_it_switched_late():
    """A 4/2 image whose braking start lies between its late braking end's cliff and its on-time
    one (the generator would not write it: its cliffs are the late corner's): on time it arrives,
    and the proof (its clearance taken as 1 um, so that the on-time check passes) fails it at the
    corner where the braking end is late, naming that corner."""
    from plant import CylinderParams
    from tools import cliff
    from tools.table import GridSpec, StrokeRunner, generate_table, prove_table
    from tools.table.entries import _late_end
    spec = GridSpec((0.4,), (350.0,), (0.6e6,), method="dopri5", max_impact=1.0, braking_end=0.75e-3)
    t = generate_table(spec, CylinderParams(), prove=False).table
    p = CylinderParams(L=0.4, m=350.0, pm=0.6e6)
    st = StrokeRunner.for_spec(spec).strokes()
    d = spec.braking([p], "extend")
    kw = dict(target_velocity=spec.target_velocity, resolution=1e-6, target=False)
    on, late = cliff.search(d, st, **kw), cliff.search(d, _late_end(st, spec, "extend"), **kw)
    assert on.u_crit[0] - late.u_crit[0] > 20e-6
    t.entries[0, 0, 0, 0] = np.ceil(d.x1((on.u_crit + late.u_crit) / 2)[0] * 1e6) / 1e6
    res = prove_table(t, points_per_cell=1, clearance=1e-6)
    ext = [f for f in res.failures if f["direction"] == "extend"]
    assert ext and all("coordinate 2 of 2 late" in f["state"] for f in ext), res.failures
