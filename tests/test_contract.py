"""The DBC is the single source of truth: no module outside ``dbc`` spells a frame id, a range
limit, a counter modulus or a value-table number of the wire, and every enum that mirrors a
value table equals it."""
import ast
import io
import math
import os
import tokenize

import pytest

import dbc
from dbc import face

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("plant", "firmware_sim", "tools")

#: literals that look like the wire's but are not, each with its reason
ALLOWED = {
    ("firmware_sim/uds.py", "0xFF"): "the ISO 14229 TransferData block counter, not a DBC signal",
    ("tools/flash.py", "0xFF"): "the ISO 14229 TransferData block counter, not a DBC signal",
    ("firmware_sim/uds.py", "0x0F"): "the ISO 14229 address-and-length format identifier's nibble",
}


def _wire_literals():
    """Spellings a module must take from dbc.face instead: range limits (other than 0 and 1),
    counter masks and moduli, frame ids."""
    floats, ints, masks = set(), set(), set()
    for m in dbc.database().messages:
        ints.add(m.frame_id)
        for s in m.signals:
            for v in (s.minimum, s.maximum):
                if v is None or v in (0, 1):
                    continue
                if float(v).is_integer():
                    ints.add(int(v))
                else:
                    floats.add(float(v))
            if s.length > 2 and not s.is_signed and s.scale == 1:
                masks.add((1 << s.length) - 1)
                masks.add(1 << s.length)
    floats |= {face.span("PlantAir", "SupplyAir")}
    return floats, ints, masks


def _sources():
    for pkg in PACKAGES:
        for dirpath, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    yield os.path.relpath(path, ROOT), open(path, encoding="utf-8").read()


def _literal_hits(rel, text):
    """A range limit anywhere, a frame id in hex, a counter's mask or modulus after & or %."""
    floats, ints, masks = _wire_literals()
    found = []
    prev = None
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.NUMBER:
            spelled = tok.string
            try:
                v = ast.literal_eval(spelled)
            except (ValueError, SyntaxError):
                v = None
            hit = False
            if isinstance(v, float) and any(math.isclose(v, f, rel_tol=1e-12) for f in floats):
                hit = True                                   # 167772.15, 65.535, 4.095 ...
            elif isinstance(v, int) and spelled.lower().startswith("0x") and v in ints \
                    and (v >= 0x100 or len(spelled) == 5):
                hit = True                                   # 0x100, 0x110, 0x080: a frame id
            elif isinstance(v, int) and prev in ("&", "%", "&=", "%=") and v in masks:
                hit = True                                   # & 0xFFFF, % 64: a counter's wrap
            if hit and (rel, spelled) not in ALLOWED:
                found.append(f"{rel}:{tok.start[0]}: {spelled}")
        if tok.type not in (tokenize.NL, tokenize.COMMENT):
            prev = tok.string
    return found


def test_no_module_outside_dbc_spells_a_range_limit_a_counter_mask_or_a_frame_id():
    found = [h for rel, text in _sources() for h in _literal_hits(rel, text)]
    assert not found, "take these from dbc.face:\n" + "\n".join(found)


_TABLED = {s.name for m in dbc.database().messages for s in m.signals if s.choices}


def _table_hits(rel, text):
    found = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if isinstance(k, ast.Constant) and k.value in _TABLED and isinstance(v, ast.Constant) \
                        and isinstance(v.value, int) and not isinstance(v.value, bool) and v.value != 0:
                    found.append(f"{rel}:{node.lineno}: {{{k.value!r}: {v.value}}}")
        if isinstance(node, ast.Compare) and isinstance(node.left, ast.Subscript):
            sl = node.left.slice
            if isinstance(sl, ast.Constant) and sl.value in _TABLED:
                for c in node.comparators:
                    if isinstance(c, ast.Constant) and isinstance(c.value, int) and not isinstance(c.value, bool):
                        found.append(f"{rel}:{node.lineno}: [{sl.value!r}] compared with {c.value}")
    return found


def test_no_module_outside_dbc_compares_or_sends_a_value_table_number():
    """{"Command": 3} or x["State"] == 2 spells a value table by hand: use the enums."""
    found = [h for rel, text in _sources() for h in _table_hits(rel, text)]
    assert not found, "use the dbc.face enums:\n" + "\n".join(found)


def test_the_detectors_find_what_they_are_for():
    bad = ('x = min(p, 6.5535)\nc = (n + 1) & 0xFFFF\nd = k % 64\nfid = 0x110\n'
           'send({"Command": 3})\nif st["State"] == 2:\n    pass\n')
    assert len(_literal_hits("t.py", bad)) == 4
    assert len(_table_hits("t.py", bad)) == 2
    ok = 'chunk = 64\nwindow = 256\nflag = v & 0x80\nsend({"Command": int(Command.STOP)})\n'
    assert not _literal_hits("t.py", ok) and not _table_hits("t.py", ok)


def _same(enum_cls, table):
    return {m.name: int(m) for m in enum_cls} == {m.name: int(m) for m in table}


def test_the_enums_that_mirror_value_tables_equal_them():
    from firmware_sim.learning import MODES
    from firmware_sim.program import Direction, Phase
    from firmware_sim.states import FaultCode, State
    assert _same(State, face.ControllerState) and _same(State, face.CtrlState)
    assert _same(FaultCode, face.FaultCodeWire)
    assert _same(Direction, face.ValveDirection)
    assert _same(Phase, face.ValvePhase)
    assert {k: v.upper() for k, v in MODES.items()} == {int(m): m.name for m in face.LearnState}
    assert _same(face.LearnState, face.enum("ControllerLearning", "RetractLearn"))


def test_the_face_derives_what_it_says_from_the_database():
    assert face.cycle_time("ValveCommand") == 1e-3 and face.cycle_time("ControllerCommand") is None
    assert face.byte_slice("ValveCommand", "ScanCounter") == slice(1, 3)
    assert face.byte_slice("PlantKinematics", "Seq") == slice(6, 7)
    with pytest.raises(ValueError, match="byte-aligned"):
        face.byte_slice("ValveCommand", "Phase")
    assert face.wrap("PlantStatus", "ImpactCount", 70) == 6
    assert face.modulus("ValveCommand", "ScanCounter") == 65536
    vals, hit = face.saturate("ControllerStatus", {"OverrunCount": 435, "MaxLateness": 2.0, "State": 1})
    assert vals["OverrunCount"] == 63 and hit == ["OverrunCount"]
    assert face.edge_microseconds(0.0003704, 1e-3) == 370 and face.edge_microseconds(5e-3, 1e-3) == 999
    assert face.edge_microseconds(0.2, 0.1) == 65535 and face.edge_microseconds(-1.0, 1e-3) == 0
    with pytest.raises(KeyError, match="no value table"):
        face.enum("ValveCommand", "ScanCounter")
    with pytest.raises(KeyError, match="no signal"):
        face.signal_range("ValveCommand", "Nope")


def test_every_exception_class_of_the_package_has_the_one_root():
    """One error tree: every exception class defined in the package derives from PneumohilError."""
    from dbc.errors import PneumohilError
    found = []
    for rel, text in _sources():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and (node.name.endswith("Error") or node.name.endswith("Exception")):
                mod = rel[:-3].replace("/", ".")
                import importlib
                cls = getattr(importlib.import_module(mod), node.name)
                if not issubclass(cls, PneumohilError):
                    found.append(f"{rel}: {node.name}")
    assert not found, found
