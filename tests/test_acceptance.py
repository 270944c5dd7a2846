"""Table images with a correct CRC and a wrong content: each refused, the old table still boots.

A CRC proves only that nobody changed the bytes after the CRC was computed; anyone can compute
one.  These images are forged with a packer that skips every check (``forge_image``)."""
import json
import os
import struct
import zlib

import numpy as np
import pytest

import dbc
from firmware_sim import Coordinates, EngineConfig
from firmware_sim.flash import FlashBanks
from firmware_sim.node import ControllerNode
from firmware_sim.table import FLASH_ADDRESS, HEADER, MAGIC, CoordinateTable, TableError, pack, unpack
from firmware_sim.uds import Nrc, UdsServer
from firmware_sim.security import key_from_seed


def good_table(seq=1, **meta):
    L = np.array([0.3, 0.4, 0.5])
    t = CoordinateTable(L, np.array([100.0, 350.0]), np.array([0.4e6, 0.7e6]), np.zeros((3, 2, 2, 4)),
                        sequence=seq, metadata={"params": {"x01": 0.01}, "generator": "test", **meta})
    Lc = L[:, None, None]
    t.entries[..., 0] = 0.9 * Lc
    t.entries[..., 1] = Lc - 0.01
    t.entries[..., 2] = 0.1 * Lc
    t.entries[..., 3] = 0.01
    return t


def forge_image(stroke_um, mass_g, pressure_pa, entries_um, cmap=(0, 1, 0, 1, 0, 1), seq=2,
                meta: bytes = b'{"params":{"x01":0.01}}') -> bytes:
    """The image layout with a correct CRC and no check of the content at all."""
    u4 = lambda a: np.asarray(a, dtype="<u4").tobytes()  # noqa: E731
    body = u4(stroke_um) + u4(mass_g) + u4(pressure_pa) + u4(np.asarray(entries_um).reshape(-1)) \
        + bytes(cmap) + struct.pack("<I", len(meta)) + meta
    head = HEADER.pack(MAGIC, 1, HEADER.size, HEADER.size + len(body), seq, 0, len(stroke_um), len(mass_g),
                       len(pressure_pa), 0, 0)
    crc = zlib.crc32(head + body)
    return head[:16] + struct.pack("<I", crc) + head[20:] + body


def forged(meta=None, *, raw_meta: bytes | None = None, stroke=None, mass=None, pressure=None, cmap=None,
           seq=2, entries=None):
    t = good_table()
    s = np.round(np.asarray(stroke if stroke is not None else t.stroke) * 1e6)
    m = np.round(np.asarray(mass if mass is not None else t.mass) * 1e3)
    p = np.round(np.asarray(pressure if pressure is not None else t.pressure))
    e = np.round((entries if entries is not None else t.entries) * 1e6)
    if raw_meta is None:
        raw_meta = json.dumps(t.metadata if meta is None else meta).encode()
    return forge_image(s, m, p, e, cmap or (0, 1, 0, 1, 0, 1), seq, raw_meta)


def _beyond_end():
    e = good_table().entries.copy()
    e[..., 1] = e[..., 1] + 0.0099      # braking end within 0.1 mm of the cap: needs x01 = 0.1 mm
    return e


#: (what, image, the refusal must name this)
BAD_IMAGES = [
    ("params is a list", forged({"params": [1, 2]}), "params must be a JSON object"),
    ("params is a string", forged({"params": "x01=0.01"}), "params must be a JSON object"),
    ("x01 is null", forged({"params": {"x01": None}}), "params.x01 must be a number"),
    ("x01 is a string", forged({"params": {"x01": "0.01"}}), "params.x01 must be a number"),
    ("x01 is true", forged({"params": {"x01": True}}), "params.x01 must be a number"),
    ("JSON nested 100000 deep", forged(raw_meta=b'{"a":' * 100_000 + b"1" + b"}" * 100_000), "nested deeper"),
    ("x01 is -1", forged({"params": {"x01": -1}}), "params.x01 = -1"),
    ("x01 is NaN", forged(raw_meta=b'{"params":{"x01":NaN}}'), "NaN"),
    ("x01 is Infinity", forged(raw_meta=b'{"params":{"x01":Infinity}}'), "Infinity"),
    ("x01 beyond half the shortest stroke", forged({"params": {"x01": 0.16}}), "half the shortest stroke"),
    ("a coordinate beyond the stroke end", forged(entries=_beyond_end()), "outside the stroke"),
    ("pressure axis of 1-2 Pa", forged(pressure=[1.0, 2.0]), "pressure axis value 1e-06 MPa"),
    ("stroke axis of 4000 m", forged(stroke=[0.3, 0.4, 4000.0]), "stroke axis value 4e+06 mm"),
    ("mass axis of 1 g", forged(mass=[0.001, 350.0]), "mass axis value 0.001 kg"),
    ("control map 1 1 1 1 1 1", forged(cmap=(1, 1, 1, 1, 1, 1)), "control map 1 1 1 1 1 1 is not this valve's"),
    ("control map 1 0 1 0 1 0", forged(cmap=(1, 0, 1, 0, 1, 0)), "control map 1 0 1 0 1 0 is not this valve's"),
    ("sequence 0xFFFFFFFF", forged(seq=0xFFFF_FFFF), "0xFFFFFFFF is reserved"),
    ("metadata is a list", forged(raw_meta=b"[1,2]"), "metadata must be a JSON object"),
    ("metadata repeats a key", forged(raw_meta=b'{"params":{"x01":0.01},"params":{"x01":0.02}}'), "repeats the key"),
    ("metadata is not UTF-8", forged(raw_meta=b'{"generator":"\xff\xfe"}'), "not UTF-8"),
    ("generator is a number", forged({"generator": 5}), "generator must be a JSON string"),
    ("target velocity is negative", forged({"target_velocity": -0.03}), "target_velocity must be a number"),
    ("target velocity is a string", forged({"target_velocity": "fast"}), "target_velocity must be a number"),
    ("F2 is not smaller than F1", forged({"params": {"x01": 0.01, "F1": 0.005, "F2": 0.006}}), "F2"),
    ("the atmosphere above the supply axis", forged({"params": {"x01": 0.01, "pa": 0.15e6}},
                                                    pressure=[0.15e6, 0.7e6]), "not above the atmosphere"),
    ("k is true", forged({"params": {"x01": 0.01, "k": True}}), "params.k must be a number"),
    ("a model parameter is a string", forged({"params": {"x01": 0.01, "b1": "0.528"}}),
     "params.b1 must be a number"),
    ("no such valve type", forged({"params": {"x01": 0.01, "valve": 7}}), "params.valve = 7 is no valve type"),
    ("cycle is a list", forged({"params": {"x01": 0.01}, "cycle": [0.3]}), "cycle must be a JSON object"),
    ("cycle.dwell_s is a string", forged({"params": {"x01": 0.01}, "cycle": {"dwell_s": "300 ms"}}),
     "cycle.dwell_s must be null or a number"),
    ("proof.seed is a string", forged({"params": {"x01": 0.01}, "proof": {"seed": "x"}}),
     "proof.seed must be a whole number"),
    ("entries hold a string", forged({"params": {"x01": 0.01}, "entries": {"v_on_time_m_s": ["fast"]}}),
     "entries.v_on_time_m_s must be a list of numbers or null"),
]


@pytest.mark.parametrize("what,image,needle", BAD_IMAGES, ids=[w for w, _, _ in BAD_IMAGES])
def test_a_crc_valid_bad_image_is_refused_naming_the_fault_and_the_old_table_boots(tmp_path, what, image, needle):
    assert zlib.crc32(image[:16] + b"\0\0\0\0" + image[20:]) == struct.unpack_from("<I", image, 16)[0]
    with pytest.raises(TableError) as e:
        unpack(image)
    assert needle in str(e.value), str(e.value)
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(good_table(seq=1)))
    before = open(banks.path("a"), "rb").read()
    with pytest.raises(TableError):
        banks.install(image)
    assert os.path.getsize(banks.path("b")) == 0          # the refused image was erased
    assert open(banks.path("a"), "rb").read() == before
    again = FlashBanks(str(tmp_path))
    assert again.table is not None and again.table.sequence == 1 and again.active == "a"


def _server(tmp_path, busy=False):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(good_table(seq=1)))
    return UdsServer(banks, busy=lambda: busy), banks


def _unlock(s):
    assert s.handle(b"\x10\x02")[0] == 0x50
    seed = s.handle(b"\x27\x01")[2:]
    assert s.handle(b"\x27\x02" + key_from_seed(seed))[0] == 0x67


def _download(s, image, block=1024):
    r = s.handle(bytes([0x34, 0x00, 0x44]) + FLASH_ADDRESS.to_bytes(4, "big") + len(image).to_bytes(4, "big"))
    if r[0] != 0x74:
        return r
    for i, off in enumerate(range(0, len(image), block)):
        r = s.handle(bytes([0x36, (i + 1) & 0xFF]) + image[off:off + block])
        if r[0] != 0x76:
            return r
    return s.handle(b"\x37")


@pytest.mark.parametrize("what,image,needle", [b for b in BAD_IMAGES if len(b[1]) < 20_000],
                         ids=[w for w, i, _ in BAD_IMAGES if len(i) < 20_000])
def test_a_crc_valid_bad_image_over_uds_is_answered_0x72_and_the_server_goes_on(tmp_path, what, image, needle):
    s, banks = _server(tmp_path)
    _unlock(s)
    r = _download(s, image)
    assert r[0] == 0x7F and r[2] == Nrc.GENERAL_PROGRAMMING_FAILURE, r.hex()
    assert needle in s.last_error
    assert banks.table.sequence == 1 and FlashBanks(banks.dir).table.sequence == 1
    assert _download(s, pack(good_table(seq=2))) == b"\x77"     # and the next good one is taken
    assert s.handle(b"\x31\x01\xff\x01")[:4] == b"\x71\x01\xff\x01" and banks.table.sequence == 2


def test_the_nested_image_is_refused_over_uds_too(tmp_path):
    s, banks = _server(tmp_path)
    _unlock(s)
    image = forged(raw_meta=b'{"a":' * 100_000 + b"1" + b"}" * 100_000)
    r = _download(s, image)
    assert r[0] == 0x7F and r[2] == Nrc.GENERAL_PROGRAMMING_FAILURE
    assert "nested deeper" in s.last_error and banks.table.sequence == 1


def test_a_bad_image_left_in_a_bank_never_stops_the_boot(tmp_path):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(good_table(seq=1)))
    for what, image, _ in BAD_IMAGES:
        with open(banks.path("b"), "wb") as f:      # as an older firmware might have left it
            f.write(image)
        boot = FlashBanks(str(tmp_path))
        assert boot.table.sequence == 1 and boot.active == "a", what
        assert "b" in boot.boot_errors
        node = ControllerNode(dbc.Network(None), Coordinates(0.355, 0.385, 0.045, 0.015),
                              EngineConfig(period=1e-4, spin=0), flash_dir=str(tmp_path), cylinder=(0.4, 250.0, 0.6e6))
        assert node.io.table_id == 1, what


def test_an_unreadable_bank_is_skipped_at_boot(tmp_path):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(good_table(seq=1)))
    os.mkdir(banks.path("b"))          # reading it fails with IsADirectoryError
    boot = FlashBanks(str(tmp_path))
    assert boot.table.sequence == 1 and "cannot be read" in boot.boot_errors["b"]


def test_metadata_keys_of_a_newer_generator_are_accepted():
    t = good_table(seq=3, cycle={"from_rest": False, "dwell_s": 0.3, "cycles": 2}, dwell_s=0.3,
                   v_on_time=[[0.01, None], [0.02, 0.03]], v_late=0.04, clearance={"x1_mm": 0.05},
                   proof={"seed": 7, "points": 30, "safe": True, "cells": [1, 2, 3]},
                   future={"anything": [1, "two", None, {"three": 3.0}]})
    u = unpack(pack(t))
    assert u.metadata["proof"]["cells"] == [1, 2, 3] and u.metadata["v_on_time"][0][1] is None
    assert u.metadata["future"]["anything"][3] == {"three": 3.0}


def test_pack_refuses_metadata_that_json_cannot_hold():
    with pytest.raises(TableError, match="NaN"):
        pack(good_table(v_on_time=[float("nan")]))
    with pytest.raises(TableError, match="not a JSON value|not plain JSON"):
        pack(good_table(when=object()))


def _node(tmp_path, cylinder=(0.4, 250.0, 0.6e6), dead_length=0.01):
    return ControllerNode(dbc.Network(None), Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(period=1e-4, spin=0),
                          flash_dir=str(tmp_path), cylinder=cylinder, dead_length=dead_length)


def test_the_controller_refuses_a_valid_table_that_does_not_fit_its_cylinder(tmp_path):
    node = _node(tmp_path)
    assert node.banks.table is None
    node.uds.busy = lambda: False
    _unlock(node.uds)
    # for strokes 200..300 mm: no entry for this 400 mm cylinder
    short = good_table(seq=2)
    short.stroke = np.array([0.2, 0.25, 0.3])
    short.entries[..., 0] = 0.9 * short.stroke[:, None, None]
    short.entries[..., 1] = short.stroke[:, None, None] - 0.01
    short.entries[..., 2] = 0.1 * short.stroke[:, None, None]
    r = _download(node.uds, pack(short))
    assert r[2] == Nrc.GENERAL_PROGRAMMING_FAILURE and "stroke 0.4 is outside" in node.uds.last_error
    # made for a dead length of 0.1 mm: its braking ends sit beyond this cylinder's real stroke end
    t = good_table(seq=3)
    t.metadata["params"]["x01"] = 0.0001
    t.entries[..., 1] += 0.0099
    r = _download(node.uds, pack(t))
    assert r[2] == Nrc.GENERAL_PROGRAMMING_FAILURE and "dead length x01 = 0.1 mm" in node.uds.last_error
    assert node.banks.table is None and os.path.getsize(node.banks.path("a")) == 0
    assert _download(node.uds, pack(good_table(seq=4))) == b"\x77"


def test_a_table_for_another_valve_is_refused_by_the_controller_and_taken_by_one_that_drives_it(tmp_path):
    t = good_table(seq=2)
    t.metadata["params"]["valve"] = 1                  # made for a 5/2 valve
    node = _node(tmp_path)                             # drives the default 4/2
    _unlock(node.uds)
    r = _download(node.uds, pack(t))
    assert r[2] == Nrc.GENERAL_PROGRAMMING_FAILURE and "made for a 5/2 valve" in node.uds.last_error
    other = ControllerNode(dbc.Network(None), Coordinates(0.355, 0.385, 0.045, 0.015),
                           EngineConfig(period=1e-4, spin=0), flash_dir=str(tmp_path / "b"),
                           cylinder=(0.4, 250.0, 0.6e6), valve_type=1)
    _unlock(other.uds)
    assert _download(other.uds, pack(t)) == b"\x77"


def test_a_table_for_another_cylinder_installed_offline_starts_no_stroke_and_says_why(tmp_path):
    from firmware_sim import FaultCode, State
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(good_table(seq=1)))
    t = good_table(seq=2)
    t.metadata["params"]["x01"] = 0.0001
    t.entries[..., 1] += 0.0099        # braking ends beyond this cylinder's real stroke end
    banks.install(pack(t))             # offline, without the controller's check
    node = _node(tmp_path)
    assert node.banks.table.sequence == 2 and node.engine.inhibit == FaultCode.OUT_OF_TABLE
    assert "made for a dead length x01 = 0.1 mm" in node.table_note
    assert not node.engine.start_stroke(1) and node.engine.state == State.STOP
