"""Every --json output follows the documented schema: its ``schema`` first, the unit in every
number's key (or its parent's), null where a value is absent rather than a missing key, values
rounded to their resolution (no float noise)."""
import json
import os
import re

import pytest

from tools.cli import main
from tools.commands.common import SCHEMA_VERSION

UNITS = ("_mm", "_m", "_s", "_ms", "_us", "_m_s", "_kg", "_mpa", "_pa", "_n", "_nl", "_k", "_percent",
         "_bit_s", "_mm2", "_per_mm", "_per_cycle", "_over_l", "_m2_s2", "_si")
#: numbers that are counts (or identifiers), unitless by nature
COUNTS = ("events", "impacts", "steps", "strokes", "frames", "scans", "points", "count", "cycles", "sequence",
          "seed", "evaluations", "reached", "version", "pid", "returncode", "missing", "repeated", "late",
          "malformed", "unknown", "resends", "overruns", "skipped", "duplicates", "stale", "resyncs", "mismatch",
          "commands", "edges", "refusals", "errors", "received", "sent", "own", "failures", "zone", "turn_backs",
          "control_map", "rows", "cells", "iterations", "entries", "index", "cell", "seq", "nodes",
          "proof_points", "grid_points", "sample", "corners", "tasks", "workers", "valve", "plants", "corrections",
          "bank", "bytes", "blocks", "checks", "starts", "rounds", "cliffs", "factor")


def _numbers(o, path="", unit=False):
    if isinstance(o, dict):
        for k, v in o.items():
            yield from _numbers(v, f"{path}.{k}", unit or str(k).lower().endswith(UNITS))
    elif isinstance(o, list):
        for v in o:
            yield from _numbers(v, path + "[]", unit)
    elif isinstance(o, (int, float)) and not isinstance(o, bool):
        yield path, o, unit


def check_document(doc: dict, kind: str) -> None:
    assert list(doc)[0] == "schema" and doc["schema"] == f"pneumohil.{kind}/{SCHEMA_VERSION}"
    for path, v, unit in _numbers(doc):
        leaf = re.sub(r"\[\]", "", path.split(".")[-1]).lower()
        # a message or signal name as a key counts frames (nodes' network statistics)
        named = re.fullmatch(r"[a-z]+(command|status|kinematics|pressures|temperatures|air|learning)", leaf)
        assert unit or leaf.endswith(UNITS) or any(c in leaf for c in COUNTS) or named, \
            f"{path} = {v!r} has no unit in its key"
        if isinstance(v, float):
            assert len(repr(v).lstrip("-").replace(".", "").lstrip("0").split("e")[0]) <= 12, \
                f"{path} = {v!r} carries float noise"


def _run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr().out
    return rc, json.loads(out)


@pytest.mark.parametrize("argv,kind", [
    (["simulate", "--json"], "simulate"),
    (["simulate", "--direction", "cycle", "--dwell", "300", "--scan-period", "1", "--compensate", "--json"],
     "simulate"),
    (["optimize", "--json", "--no-progress"], "optimize"),
    (["optimize", "--method", "grid", "--x1-range", "340:380:20", "--x2-range", "380,385,390", "--json",
      "--no-progress"], "optimize"),
    (["compare", "--json"], "compare"),
])
def test_the_simulation_commands_json_follows_the_schema(capsys, argv, kind):
    rc, doc = _run(capsys, *argv)
    assert rc == 0
    check_document(doc, kind)


_GENERATED = {}


@pytest.fixture(scope="module")
def tiny_table(run_cache):
    """A one-point table made by ``table generate --json`` (its document kept for a test; the
    files are only read)."""
    import contextlib
    import io

    def build(d):
        stem = os.path.join(d, "t")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["table", "generate", "--stroke", "400", "--mass", "350", "--pressure", "0.6",
                         "--proof-points", "1", "--out", stem, "--no-progress", "--json"]) == 0
        return stem + ".bin", json.loads(out.getvalue())
    path, _GENERATED["doc"] = run_cache.get("json_schema-tiny_table", build)
    return path


def test_table_generate_and_install_json_follow_the_schema(capsys, tiny_table, tmp_path):
    doc = _GENERATED["doc"]
    check_document(doc, "table.generate")
    assert doc["grid_points"] == 1 and doc["proof"]["safe"] is True and doc["files"]["bin"] == tiny_table
    assert doc["strokes"] > 0 and doc["promise"]["max_impact_m_s"] > 0
    rc, doc = _run(capsys, "table", "install", tiny_table, "--flash", str(tmp_path / "flash"), "--json")
    assert rc == 0 and doc["previous_sequence"] is None and doc["sequence"] == 1
    check_document(doc, "table.install")


def test_table_show_and_verify_json_follow_the_schema(capsys, tiny_table):
    capsys.readouterr()
    rc, doc = _run(capsys, "table", "show", tiny_table, "--json")
    assert rc == 0
    check_document(doc, "table.show")
    rc, doc = _run(capsys, "table", "verify", tiny_table, "--json")   # was text without --simulate
    assert rc == 0 and doc["crc_valid"] is True and doc["safe"] is None and doc["simulated"] is False
    check_document(doc, "table.verify")
    rc, sim = _run(capsys, "table", "verify", tiny_table, "--json", "--simulate", "--proof-points", "1",
                   "--no-progress", "--max-impact", "10")
    assert rc == 0 and sim["simulated"] is True and sim["safe"] is True and sim["strokes"] > 0
    check_document(sim, "table.verify")
    assert list(sim) == list(doc)                      # the same keys, simulated or not


def test_table_verify_json_of_an_unsafe_image_follows_the_schema(capsys, tmp_path):
    """The failing points of an unsafe image, in user units with their units in the keys."""
    from firmware_sim.table import pack
    from tools.table import GridSpec, generate_table
    res = generate_table(GridSpec((0.45,), (300.0,), (0.4e6, 0.5e6), dwell=None, proof_points=4), prove=False)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(pack(res.table))
    capsys.readouterr()
    rc, doc = _run(capsys, "table", "verify", str(bad), "--json", "--simulate", "--proof-points", "4", "--no-progress")
    assert rc == 3 and doc["safe"] is False and doc["failures"]
    f = doc["failures"][0]
    assert f["stroke_mm"] == 450.0 and f["deficit_mm"] > 0 and isinstance(f["deficit_exact"], bool)
    check_document(doc, "table.verify")


def test_flash_json_follows_the_schema(capsys, bus_cfg, tmp_path):
    from test_flash import controller, grid_table, wait_status
    from firmware_sim.flash import FlashBanks
    from firmware_sim.table import pack
    flash = str(tmp_path / "flash")
    FlashBanks(flash).install(pack(grid_table(1)))
    img = tmp_path / "t2.bin"
    img.write_bytes(pack(grid_table(2)))
    with controller(bus_cfg, flash, "--duration", "30") as fw:
        assert wait_status(bus_cfg) is not None
        rc, doc = _run(capsys, "flash", str(img), "--json", "--no-progress", "-c", bus_cfg.channel,
                       "--port", str(bus_cfg.port), "--dev-secret")
        fw.stop()
    assert rc == 0 and doc["check_status"] == "00" and doc["bytes"] == img.stat().st_size
    check_document(doc, "flash")


def test_the_bench_json_follows_the_schema_with_stable_stroke_keys(capsys, bus_cfg):
    rc, doc = _run(capsys, "bench", "--json", "--cycles", "2", "-c", bus_cfg.channel, "--port", str(bus_cfg.port))
    assert rc in (0, 3)
    check_document(doc, "bench")
    keys = {tuple(s) for s in doc["strokes"]}
    assert len(keys) == 1, keys
    w = doc["wire"]
    assert w["duration_wall_s"] is None and w["duration_simulated_s"] > 0 and 0 < w["bus_load_percent"] < 100


def test_the_checker_finds_what_it_is_for():
    with pytest.raises(AssertionError, match="unit"):
        check_document({"schema": f"pneumohil.x/{SCHEMA_VERSION}", "bus_load": 0.5}, "x")
    with pytest.raises(AssertionError, match="noise"):
        check_document({"schema": f"pneumohil.x/{SCHEMA_VERSION}", "d_mm": 45.00000000000004}, "x")
    with pytest.raises(AssertionError):
        check_document({"d_mm": 1.0}, "x")


def test_table_verify_says_where_an_image_breaks_its_promise_and_where_it_passes_its_sampled_figures(
        capsys, tmp_path, tiny_table):
    """An image's promise has one bound (every impact, over every cell) and two sampled figures
    (the final velocity on time and late, its proof's maxima).  Verify found more than a
    compensated image's sampled figures and said ok with no remark; an impact above the bound is
    a broken promise: the verdict ABOVE ITS PROMISE, exit status 3.  Here the image's own promise,
    lowered by hand (the CRC resealed), in both ways."""
    import copy
    from firmware_sim.table import pack, unpack
    t0 = unpack(open(tiny_table, "rb").read())
    rc, doc = _run(capsys, "table", "verify", tiny_table, "--json", "--simulate", "--proof-points", "1",
                   "--no-progress", "--max-impact", "10", "--budget", "0")
    assert rc == 0 and doc["promise_kept"] is True and doc["above_sampled_figures"] == []
    check_document(doc, "table.verify")
    for key, rc_want, verdict in (("v_on_time_max_m_s", 0, "ok"), ("max_impact_m_s", 3, "ABOVE ITS PROMISE")):
        t = copy.deepcopy(t0)
        t.metadata["promise"][key] = 0.001
        (tmp_path / "t.bin").write_bytes(pack(t))
        capsys.readouterr()
        from tools.cli import main
        assert main(["table", "verify", str(tmp_path / "t.bin"), "--simulate", "--proof-points", "1", "--no-progress",
                     "--max-impact", "10", "--budget", "0"]) == rc_want
        out = capsys.readouterr().out
        assert out.startswith(f"{verdict}: ")
        if key == "max_impact_m_s":
            assert "is above the image's promise of 0.001 m/s (a bound over every cell: it does not hold)" in out
        else:
            assert "the final velocity on time" in out and "is above the image's sampled figure 0.001 m/s" in out
        rc, doc = _run(capsys, "table", "verify", str(tmp_path / "t.bin"), "--json", "--simulate", "--proof-points",
                       "1", "--no-progress", "--max-impact", "10", "--budget", "0")
        assert rc == rc_want and doc["promise_kept"] is (key != "max_impact_m_s")
        assert [f["figure"] for f in doc["above_sampled_figures"]] == (["on time"] if key != "max_impact_m_s" else [])
        check_document(doc, "table.verify")
