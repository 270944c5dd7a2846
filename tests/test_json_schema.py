"""Every --json output follows the documented schema: its ``schema`` first, the unit in every
number's key (or its parent's), null where a value is absent rather than a missing key, values
rounded to their resolution (no float noise)."""
import json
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
          "proof_points", "grid_points", "sample", "corners", "tasks", "workers", "valve")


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


@pytest.fixture(scope="module")
def tiny_table(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    stem = str(d / "t")
    assert main(["table", "generate", "--stroke", "400", "--mass", "350", "--pressure", "0.6", "--proof-points", "1",
                 "--out", stem, "--no-progress"]) == 0
    return stem + ".bin"


def test_table_show_and_verify_json_follow_the_schema(capsys, tiny_table):
    capsys.readouterr()
    rc, doc = _run(capsys, "table", "show", tiny_table, "--json")
    assert rc == 0
    check_document(doc, "table.show")
    rc, doc = _run(capsys, "table", "verify", tiny_table, "--json")   # was text without --simulate
    assert rc == 0 and doc["crc_valid"] is True and doc["safe"] is None
    check_document(doc, "table.verify")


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
