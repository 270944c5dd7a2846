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
PACKAGES = ("plant", "firmware_sim", "tools", "benchmarks")

#: literals that look like the wire's but are not, each with its reason
ALLOWED = {
    ("firmware_sim/uds.py", "0xFF"): "the ISO 14229 TransferData block counter, not a DBC signal",
    ("tools/flash.py", "0xFF"): "the ISO 14229 TransferData block counter, not a DBC signal",
    ("firmware_sim/uds.py", "0x0F"): "the ISO 14229 address-and-length format identifier's nibble",
    ("benchmarks/bench_scan.py", "255"): "the payload byte of a raw python-can round trip (ids 1-3, no DBC frame)",
}


def _wire_literals():
    """Spellings a module must take from dbc.face instead: range limits (other than 0 and 1),
    counter masks and moduli, frame ids."""
    floats, ints, masks = set(), set(), set()
    for m in dbc.database().messages:
        ints.add(m.frame_id)
        FRAME_IDS.add(m.frame_id)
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


def _sources(packages=PACKAGES):
    """(path relative to the checkout, text) of every Python file of ``packages``."""
    for pkg in packages:
        for dirpath, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    yield os.path.relpath(path, ROOT), open(path, encoding="utf-8").read()


#: the database's frame ids (filled by :func:`_wire_literals`)
FRAME_IDS: set = set()
#: frame ids that are also everyday numbers (a chunk of 128, a window of 256): spelled in decimal
#: they count only where they meet an arbitration id (:func:`_ast_hits`)
COMMON_NUMBERS = {128, 256}


def _folded(node):
    """The value of an expression of number literals and arithmetic alone (1 << 16, (1 << 16) - 1,
    2 ** 16), else None."""
    try:
        if not all(isinstance(n, (ast.Constant, ast.BinOp, ast.UnaryOp, ast.operator, ast.unaryop, ast.Load))
                   for n in ast.walk(node)):
            return None
        v = eval(compile(ast.Expression(node), "<folded>", "eval"), {"__builtins__": {}})
        return v if isinstance(v, int) and not isinstance(v, bool) else None
    except Exception:
        return None


def _is_id(node) -> bool:
    """An expression that names an arbitration id (msg.arbitration_id, frame_id, can_id ...)."""
    name = node.attr if isinstance(node, ast.Attribute) else node.id if isinstance(node, ast.Name) else ""
    return name.lower() in ("arbitration_id", "frame_id", "can_id", "fid", "msg_id")


def _ast_hits(rel, text):
    """What the tokens alone do not show: a counter's mask or modulus written as an expression
    (``% (1 << 16)``, ``& ((1 << 16) - 1)``), and a frame id in any spelling where it meets an
    arbitration id (``msg.arbitration_id == 272``, ``272 == frame_id``, ``frame_id in (256, 272)``)."""
    _, _, masks = _wire_literals()
    found = []
    for node in ast.walk(ast.parse(text)):
        right = None
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mod, ast.BitAnd)):
            right = node.right
        elif isinstance(node, ast.AugAssign) and isinstance(node.op, (ast.Mod, ast.BitAnd)):
            right = node.value
        if right is not None and not isinstance(right, ast.Constant) and _folded(right) in masks:
            found.append(f"{rel}:{node.lineno}: {ast.unparse(right)}")
        if isinstance(node, ast.Compare):
            sides = [node.left] + list(node.comparators)
            if any(_is_id(n) for n in sides):
                for n in sides:
                    vals = [_folded(e) for e in n.elts] if isinstance(n, (ast.Tuple, ast.List, ast.Set)) \
                        else [_folded(n)]
                    if any(v in FRAME_IDS for v in vals if v is not None):
                        found.append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
                        break
    return found


def _literal_hits(rel, text):
    """A range limit anywhere, a frame id in hex (or in decimal, where it is no everyday number),
    a counter's mask or modulus after & or %; and what :func:`_ast_hits` finds."""
    floats, ints, masks = _wire_literals()
    found = _ast_hits(rel, text)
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
            elif isinstance(v, int) and spelled.isdigit() and v in FRAME_IDS and v not in COMMON_NUMBERS \
                    and v not in masks:
                hit = True                                   # 272, 288: a frame id in decimal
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
        if isinstance(node, ast.Compare):
            # x["State"] == 2, 2 == x["State"], x["State"] in (2, 3), x.get("State") != 2
            sides = [node.left] + list(node.comparators)
            tabled = [_tabled_key(n) for n in sides]
            if any(tabled):
                name = next(t for t in tabled if t)
                for n in sides:
                    elts = n.elts if isinstance(n, (ast.Tuple, ast.List, ast.Set)) else [n]
                    nums = [e.value for e in elts if isinstance(e, ast.Constant) and isinstance(e.value, int)
                            and not isinstance(e.value, bool)]
                    if nums:
                        found.append(f"{rel}:{node.lineno}: [{name!r}] compared with {nums}")
    return found


def _tabled_key(node):
    """The value-table signal that ``node`` reads (x["State"], x.get("State")), else None."""
    if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant) and node.slice.value in _TABLED:
        return node.slice.value
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" \
            and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value in _TABLED:
        return node.args[0].value
    return None


def test_no_module_outside_dbc_compares_or_sends_a_value_table_number():
    """{"Command": 3} or x["State"] == 2 spells a value table by hand: use the enums."""
    found = [h for rel, text in _sources() for h in _table_hits(rel, text)]
    assert not found, "use the dbc.face enums:\n" + "\n".join(found)


def test_the_detectors_find_what_they_are_for():
    bad = ('x = min(p, 6.5535)\nc = (n + 1) & 0xFFFF\nd = k % 64\nfid = 0x110\n'
           'send({"Command": 3})\nif st["State"] == 2:\n    pass\n')
    assert len(_literal_hits("t.py", bad)) == 4
    assert len(_table_hits("t.py", bad)) == 2
    # the spellings the first detector missed: decimal ids, masks as expressions, reversed or
    # membership comparisons, .get()
    more = ('k = 272\nc = n % (1 << 16)\nm = v & ((1 << 16) - 1)\nn %= 2 ** 16\n'
            'if msg.arbitration_id == 256:\n    pass\nif 0x80 == frame_id:\n    pass\n')
    assert len(_literal_hits("t.py", more)) == 6, _literal_hits("t.py", more)
    tables = ('if 2 == st["State"]:\n    pass\nif st["Phase"] in (2, 3):\n    pass\n'
              'if v.get("State") != 4:\n    pass\n')
    assert len(_table_hits("t.py", tables)) == 3
    ok = ('chunk = 64\nwindow = 256\nflag = v & 0x80\nsend({"Command": int(Command.STOP)})\n'
          'b = 1 << 16\nn = len(x) % 7\nif st["State"] == State.RUN:\n    pass\n')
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
