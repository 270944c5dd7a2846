"""The kernels' positional layouts (state, parameter vector, metrics, tracking, resume, valve
state, recorded row) are defined once, in plant.layout, as named indices: no other module
numbers them, and no code indexes a metrics row or a state by a bare number."""
import ast
import os

import numpy as np
import pytest

from plant import CylinderParams, simulate_strokes
from plant import layout as L
from plant.model import initial_state

from test_contract import _sources as _package_sources

PACKAGES = ("plant", "firmware_sim", "tools", "dbc", "benchmarks")


def _sources():
    return _package_sources(PACKAGES)


def _layout_definitions(text):
    """Index layouts a module defines: ``A, B, C = range(n)`` and ``_A, _B = 10, 12`` (names in
    capitals bound to whole numbers)."""
    found = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Tuple):
            names = node.targets[0].elts
            if not all(isinstance(n, ast.Name) and n.id.lstrip("_").isupper() for n in names):
                continue
            v = node.value
            if isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "range":
                found.append(node.lineno)
            elif isinstance(v, ast.Tuple) and all(isinstance(e, ast.Constant) and isinstance(e.value, int)
                                                  for e in v.elts):
                found.append(node.lineno)
    return found


def _bare_indices(text):
    """``x.metrics[:, 7]``, ``b.y_end[:, 4]``, ``met[9]``: a layout's row by its number."""
    found = []
    for node in ast.walk(ast.parse(text)):
        if not isinstance(node, ast.Subscript):
            continue
        base = node.value
        name = base.attr if isinstance(base, ast.Attribute) else base.id if isinstance(base, ast.Name) else ""
        if name not in ("metrics", "y_end", "y0", "met", "MET", "trk", "TRK"):
            continue
        idx = node.slice.elts[-1] if isinstance(node.slice, ast.Tuple) else node.slice
        if isinstance(idx, ast.Constant) and isinstance(idx.value, int):
            found.append(node.lineno)
    return found


def test_no_module_but_the_layout_numbers_a_layout():
    """(In the plant package, whose kernels the layouts are; the wire's numbers are dbc's, held by
    tests/test_contract.py.)"""
    found = [f"{rel}:{ln}" for rel, text in _sources() if rel.startswith("plant" + os.sep)
             and rel != os.path.join("plant", "layout.py") for ln in _layout_definitions(text)]
    assert not found, "define these in plant/layout.py:\n" + "\n".join(found)


def test_no_code_indexes_a_layout_by_a_bare_number():
    found = [f"{rel}:{ln}" for rel, text in _sources() for ln in _bare_indices(text)]
    assert not found, "use plant.layout's names:\n" + "\n".join(found)


def test_the_detectors_find_what_they_are_for():
    assert _layout_definitions("A, B, C = range(3)\n_X01, _L = 10, 12\n") == [1, 2]
    assert not _layout_definitions("a, b = range(2)\nlo, hi = 0, 1\nX, Y = f()\n")
    assert _bare_indices("v = b.metrics[:, 9]\nw = met[3]\nz = b.y_end[:, 4]\n") == [1, 2, 3]
    assert not _bare_indices("v = b.metrics[:, M_VMAX]\nw = rows[3]\n")


def test_every_layout_is_whole_and_the_vectors_have_its_lengths():
    """Each layout's names number 0..n-1 without a gap; the vectors the package makes have those
    lengths."""
    groups = {"M_": L.NMET, "TK_": L.NTRACK, "RS_": L.NRESUME}
    for prefix, n in groups.items():
        vals = sorted(v for k, v in vars(L).items() if k.startswith(prefix) and isinstance(v, int))
        assert vals == list(range(n)), prefix
    q = sorted(v for k, v in vars(L).items() if k.startswith("_") and k[1:].isupper() and isinstance(v, int))
    assert q == list(range(L.NQ))
    state = [L.P1, L.T1, L.P2, L.T2, L.X, L.V, L.MSI, L.MSO, L.MVE, L.MAI]
    assert state == list(range(L.NSTATE)) and len(L.STATE_NAMES) == L.NSTATE and L.AIR == slice(6, 10)
    p = CylinderParams()
    assert p.to_vector().shape == (L.NQ,) and initial_state(p, "extend").shape == (L.NSTATE,)
    assert p.to_vector()[L._L] == p.L and p.to_vector()[L._PM] == p.pm and p.to_vector()[L._M] == p.m
    b = simulate_strokes(p, 0.355, 0.385)
    assert b.metrics.shape == (1, L.NMET) and b.y_end.shape == (1, L.NSTATE)
    assert b.metrics[0, L.M_VFINAL] == b.final_velocity[0] and np.isfinite(b.metrics[0, L.M_VMAX])
    assert L.RECW == L.NSTATE + 2 and L.NVALVE == L.VS_PEND + 2 * L.MAXPEND


def test_every_packages_all_is_true():
    """Each name a package's ``__all__`` lists is there, and ``tools.__all__`` names every one of
    its modules (it is a namespace of modules: ``from tools import *`` brings them all)."""
    import importlib
    import pkgutil
    for pkg in ("plant", "firmware_sim", "dbc", "tools"):
        m = importlib.import_module(pkg)
        for name in m.__all__:
            assert hasattr(m, name) or importlib.util.find_spec(f"{pkg}.{name}") is not None, (pkg, name)
    import tools
    mods = {i.name for i in pkgutil.iter_modules(tools.__path__) if i.name != "__main__"}
    assert set(tools.__all__) == mods


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_valve_names_have_one_home():
    """The valve types are named and numbered in dbc.valves only; every layer imports them."""
    import re
    from dbc.valves import VALVE_NAMES, VALVE_TYPES
    assert VALVE_NAMES == {v: k for k, v in VALVE_TYPES.items()}
    # a table of them: "5/3-closed": 2 or 2: "5/3-closed" (a preset's value "5/3-closed" is data)
    pattern = re.compile(r"""["']5/3-(closed|exhaust)["']\s*:\s*\d|\d\s*:\s*["']5/3-(closed|exhaust)["']""")
    for pkg in ("plant", "firmware_sim", "dbc", "tools"):
        for root, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py") and not (pkg == "dbc" and f == "valves.py"):
                    text = open(os.path.join(root, f), encoding="utf-8").read()
                    assert not pattern.search(text), f"{root}/{f} spells the valve table itself"


def test_every_data_file_of_the_packages_is_in_the_package_data():
    """A wheel (a non-editable install) carries a package's data files only where pyproject's
    package-data names them: the CANopen DBC files were missing from it once.  Every file in a
    listed package's folder that is not Python must match a pattern of its own package."""
    import fnmatch
    import tomllib
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "pyproject.toml"), "rb") as f:
        st = tomllib.load(f)["tool"]["setuptools"]
    packages, data = st["packages"], st.get("package-data", {})
    missing = []
    for pkg in packages:
        folder = os.path.join(root, *pkg.split("."))
        for name in sorted(os.listdir(folder)):
            path = os.path.join(folder, name)
            if os.path.isdir(path):
                # every folder below a package (but the cache) is a package of its own
                if name != "__pycache__" and f"{pkg}.{name}" not in packages:
                    missing.append(f"{pkg}.{name}: a folder not in packages")
            elif not name.endswith((".py", ".pyc")) and not any(fnmatch.fnmatch(name, pat)
                                                                 for pat in data.get(pkg, [])):
                missing.append(f"{pkg}: {name}")
    assert not missing, missing


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_the_speed_at_the_braking_end_is_the_pistons_as_it_crosses_it(method):
    """M_VSWITCH (StrokeBatch.switch_speed_after_braking): the speed at a switching after the
    braking start, the braking end's; the recorded fixed-step stroke's speed where it crosses
    x2 agrees (to the record's 0.1 ms of deceleration); a stroke braking to its end crosses its
    braking end as it arrives (the final velocity); one that turns back across its braking start
    crosses nothing beyond it (0); a sampled controller's is nan (it simulates its own
    lateness)."""
    from plant import SampledController, Solver, simulate_stroke
    from plant.layout import V, X
    p = CylinderParams()
    x1, x2 = 0.355, 0.385
    b = simulate_strokes(p, x1, x2, solver=Solver(method))
    v = b.switch_speed_after_braking[0]
    r = simulate_stroke(p, x1, x2)
    x, vv = r.trajectory.y[X], r.trajectory.y[V]
    i = int(np.argmax(x >= x2))
    assert 0.01 < v < b.max_speed[0] and abs(v - vv[i]) < 5e-3, (v, vv[i - 1:i + 1])
    e = simulate_strokes(p, x1, p.x_end, solver=Solver(method))
    assert e.switch_speed_after_braking[0] == e.final_velocity[0]
    back = simulate_strokes(p, 0.2, p.x_end, solver=Solver(method))
    assert not back.reached[0] and back.switch_speed_after_braking[0] == 0.0
    r = simulate_strokes(p, 0.045, 0.01075, "retract", solver=Solver(method))
    assert r.final_velocity[0] < r.switch_speed_after_braking[0] < r.max_speed[0]
    empty = simulate_strokes(p, 0.385, 0.385, solver=Solver(method))     # braking over nothing
    assert empty.switch_speed_after_braking[0] > 0.3
    s = simulate_strokes(p, x1, x2, controller=SampledController(1e-3, 0.2e-3))
    assert np.isnan(s.switch_speed_after_braking[0])
