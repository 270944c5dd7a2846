"""tools.table as a package (issue 22, item 2): generation, proof and image output in modules of
their own, the strokes of a table run by an explicit :class:`tools.table.StrokeRunner` that the
entry points make or a caller passes (no module-level state), and functions of a readable size."""
import __future__
import ast
import importlib
import logging
import os
import pkgutil
import types

import numpy as np
import pytest

import tools.table as T
from firmware_sim.table import TableError, pack
from plant import ParameterError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: the files of the table, the command and the searches it runs
SIZED = [os.path.join("tools", "table", f) for f in sorted(os.listdir(os.path.join(ROOT, "tools", "table")))
         if f.endswith(".py")] + [os.path.join("tools", "commands", "table.py"), os.path.join("tools", "falsify.py"),
                                  os.path.join("tools", "cliff.py")]

SPEC = T.GridSpec((0.45,), (300.0,), (0.4e6, 0.5e6), dwell=None, proof_points=4, method="dopri5")


def _modules():
    yield T
    for info in pkgutil.iter_modules(T.__path__):
        yield importlib.import_module(f"tools.table.{info.name}")


def test_every_public_name_is_imported_from_tools_table():
    from tools.table import (GENERATOR, GridSpec, ProofResult, StrokeRunner, TableResult,  # noqa: F401
                             coordinates_for, falsify_table, fit_relation, generate_table, load_image, prove_table,
                             read_image, table_rows, write_outputs)
    for name in T.__all__:
        assert hasattr(T, name), name
    names = {i.name for i in pkgutil.iter_modules(T.__path__)}
    assert {"generation", "proof", "image", "relation", "engine"} <= names


def test_no_module_of_the_table_holds_mutable_state():
    """What a module binds is a module, a function, a class, a logger or an immutable value: no
    context, memo or counter a table's strokes would share with another's."""
    immutable = (int, float, complex, str, bytes, bool, type(None), frozenset, tuple, logging.Logger,
                 __future__._Feature)
    found = []
    for mod in _modules():
        for name, v in vars(mod).items():
            if name.startswith("__") or isinstance(v, (types.ModuleType, type)) or callable(v):
                continue
            if not isinstance(v, immutable) or (isinstance(v, tuple) and not all(isinstance(e, immutable) for e in v)):
                found.append(f"{mod.__name__}.{name}: {type(v).__name__}")
    assert not found, found
    assert not any(hasattr(m, n) for m in _modules() for n in ("_CTX", "_Context", "_running"))


def test_two_runners_share_no_memo_and_a_runner_passed_is_the_one_used():
    r1, r2 = T.StrokeRunner.for_spec(SPEC), T.StrokeRunner.for_spec(SPEC)
    a = T.generate_table(SPEC, runner=r1)
    b = T.generate_table(SPEC, runner=r2)
    assert r1.memo and r2.memo and r1.memo is not r2.memo and r1.cliffs is not r2.cliffs
    assert r1.memo.keys() == r2.memo.keys() and r1.hits == r2.hits > 0      # the same strokes, each its own
    assert a.strokes == b.strokes == r1.counter[0] - r1.hits
    assert np.array_equal(a.table.entries, b.table.entries)
    # the runner's memo answers a second table of the same spec: fewer strokes, the same entries
    hits, asked = r1.hits, r1.counter[0]
    c = T.generate_table(SPEC, runner=r1)
    assert r1.hits > hits and c.strokes == (r1.counter[0] - asked) - (r1.hits - hits) < a.strokes
    assert np.array_equal(c.table.entries, a.table.entries)
    # a generation without a runner makes its own: r2 untouched
    n2 = (len(r2.memo), r2.hits, r2.counter[0])
    d = T.generate_table(SPEC)
    assert (len(r2.memo), r2.hits, r2.counter[0]) == n2 and d.strokes == a.strokes
    meta = lambda t: {k: v for k, v in t.metadata.items() if k != "created"}  # noqa: E731
    assert meta(d.table) == meta(a.table)
    d.table.metadata["created"] = a.table.metadata["created"]
    assert pack(d.table) == pack(a.table)


def test_a_proof_counts_in_the_runner_it_is_given():
    t = T.generate_table(SPEC, prove=False).table
    runner = T.StrokeRunner.for_image(t)
    assert (runner.method, runner.rtol, runner.engine) == ("dopri5", 1e-8, None)
    p1 = T.prove_table(t, points_per_cell=2, runner=runner)
    assert runner.counter[0] == p1.asked and p1.strokes == p1.asked - runner.hits
    hits = runner.hits
    p2 = T.prove_table(t, points_per_cell=2, runner=runner)   # asked again: the memo's (but the deficits' k-section)
    assert p2.asked == p1.asked and 0 < p2.strokes < p1.strokes and runner.hits - hits == p2.asked - p2.strokes
    assert p2.failures == p1.failures and p2.promise() == p1.promise()
    plain = T.prove_table(t, points_per_cell=2)                    # its own runner: simulated again
    assert plain.strokes == p1.strokes and plain.promise() == p1.promise()


def test_a_runner_for_an_image_takes_its_kernel_and_refuses_a_bad_one():
    t = T.generate_table(SPEC, prove=False).table
    t.metadata["kernel"] = {"method": "euler", "rtol": 1e-8}
    with pytest.raises(TableError, match="kernel.method"):
        T.StrokeRunner.for_image(t)
    del t.metadata["kernel"]
    r = T.StrokeRunner.for_image(t)
    assert r.method == "rk4" and r.k_section is not None and T.StrokeRunner("dopri5").k_section is None
    assert T.StrokeRunner(memo=False).memo is None and T.StrokeRunner(memo=False).cliffs is None


def test_stroke_options_are_one_value_or_one_a_stroke():
    """The table's rounds carry plant's StrokeOptions (one name for it: tools.table has none of its
    own), one value or one a stroke (a tuple), cut and taken by rows."""
    from plant import StrokeOptions
    assert not hasattr(T, "StrokeOptions")
    o = StrokeOptions(hold=[0.3, 0.3, 0.5], latch=1.2e-3, turn_back=0.0, impacts_only=[True, True, False])
    assert o.per_stroke and not StrokeOptions(0.3, 1e-3).per_stroke
    b = o.broadcast(3)
    assert b.latch == (1.2e-3,) * 3 and b.impacts_only == (True, True, False)
    same = b.take(np.array([0, 1]))
    assert (same.hold, same.latch, same.impacts_only) == (0.3, 1.2e-3, True) and type(same.hold) is float
    mixed = b.take(np.array([1, 2]))
    assert mixed.hold == (0.3, 0.5) and mixed.latch == 1.2e-3
    assert o.part(1, 3).hold == (0.3, 0.5) and o.part(1, 3).latch == 1.2e-3
    with pytest.raises(ParameterError, match="hold takes one value or one for each of the 2 strokes, got 3"):
        o.broadcast(2)


def _sizes(path):
    out = []
    for node in ast.walk(ast.parse(open(os.path.join(ROOT, path), encoding="utf-8").read())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs if x.arg not in ("self", "cls")]
            out.append((node.name, node.end_lineno - node.lineno + 1,
                        len(names) + (a.vararg is not None) + (a.kwarg is not None)))
    return out


def test_no_function_of_the_table_is_over_80_lines_or_10_parameters():
    big = [f"{p}: {name} {lines} lines, {params} parameters" for p in SIZED for name, lines, params in _sizes(p)
           if lines > 80 or params > 10]
    assert not big, big


#: the image of SPEC with SOURCE_DATE_EPOCH=0, as the table code made it before it was split
#: (tools/table.py, one module, at acbe87a): its SHA-256 (x86-64, numba without fast-math); made
#: anew when dopri5's largest step went from 10 to 50 ms (the same entries and promise, other
#: digits in the proof's figures), and when the proof's metadata came to name its cycle's rounds
#: (1 here: strokes from rest, the strokes and entries as before)
SPEC_IMAGE_SHA256 = "bc084947b648349ff3b72058058d1228633063fdc628c24968e344253cb0041d"


def test_source_date_epoch_makes_the_same_bytes_and_a_bad_one_is_refused_first(monkeypatch):
    import hashlib
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    a = T.generate_table(SPEC)
    b = T.generate_table(SPEC)
    assert a.table.metadata["created"] == "1970-01-01T00:00:00Z"
    assert pack(a.table) == pack(b.table)
    if SPEC_IMAGE_SHA256 is not None:
        assert hashlib.sha256(pack(a.table)).hexdigest() == SPEC_IMAGE_SHA256
    for bad in ("-1", "1e9", "soon", "999999999999"):
        monkeypatch.setenv("SOURCE_DATE_EPOCH", bad)
        runner = T.StrokeRunner.for_spec(SPEC)
        with pytest.raises(ParameterError, match="SOURCE_DATE_EPOCH must be whole seconds since 1970"):
            T.generate_table(SPEC, runner=runner)
        assert runner.counter[0] == 0          # refused before any stroke


def test_a_runner_of_another_kernel_or_beside_an_engine_is_refused():
    """generate_table/prove_table/falsify_table run with the runner given only if it runs the
    spec's or the image's kernel (an rk4 runner on a dopri5 spec wrote a dopri5 label on rk4
    strokes), and never beside an engine (which the runner's own would silently replace)."""
    from tools.distribute import InlineEngine
    with pytest.raises(ParameterError, match="runner runs rk4 .* the spec is made with dopri5"):
        T.generate_table(SPEC, runner=T.StrokeRunner("rk4"), prove=False)
    with pytest.raises(ParameterError, match="runner runs dopri5 \\(rtol 1e-06\\), the spec is made with dopri5"):
        T.generate_table(SPEC, runner=T.StrokeRunner("dopri5", 1e-6), prove=False)
    with pytest.raises(ParameterError, match="give engine= or runner=, not both"):
        T.generate_table(SPEC, runner=T.StrokeRunner.for_spec(SPEC), engine=InlineEngine(), prove=False)
    t = T.generate_table(SPEC, prove=False).table
    for call in (lambda r: T.prove_table(t, points_per_cell=1, runner=r),
                 lambda r: T.falsify_table(t, budget=1, runner=r)):
        with pytest.raises(ParameterError, match="runner runs rk4 .* the image is made with dopri5"):
            call(T.StrokeRunner("rk4"))
    for bad in (dict(method="rk38"), dict(rtol=True), dict(memo_k=-1)):
        with pytest.raises(ParameterError):
            T.StrokeRunner(**bad)
