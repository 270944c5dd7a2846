"""The switching-coordinate table: image round trip, refusals, A/B flash, lookup, end to end."""
import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from firmware_sim import Coordinates, EngineConfig
from firmware_sim.flash import FlashBanks
from firmware_sim.node import ControllerNode
from firmware_sim.table import FLASH_ADDRESS, CoordinateTable, TableError, pack, unpack
from tools.table import GridSpec, generate_table, read_image, write_outputs

import dbc


def small_table(seq=1, scale=1.0):
    L = np.array([0.2, 0.3, 0.4])
    t = CoordinateTable(L, np.array([100.0, 350.0]), np.array([0.4e6, 0.7e6]), np.zeros((3, 2, 2, 4)),
                        sequence=seq, metadata={"params": {"x01": 0.01}, "generator": "test"})
    Lc = L[:, None, None]
    t.entries[..., 0] = (0.92 - 0.02 * scale) * Lc
    t.entries[..., 1] = Lc - 0.01
    t.entries[..., 2] = 0.08 * Lc
    t.entries[..., 3] = 0.01
    return t


def reseal(img: bytearray) -> bytes:
    """Recompute the CRC of a deliberately damaged image, so that the content checks must catch it."""
    img[16:20] = b"\0\0\0\0"
    img[16:20] = struct.pack("<I", zlib.crc32(bytes(img)))
    return bytes(img)


def test_image_round_trip_binary_and_intel_hex(tmp_path):
    t = small_table(seq=7)
    img = pack(t)
    u = unpack(img)
    assert u.sequence == 7 and u.control_map == (0, 1, 0, 1, 0, 1)
    np.testing.assert_allclose(u.entries, t.entries, atol=0.5e-6)   # micrometre integers
    assert pack(u) == img
    import bincopy
    bf = bincopy.BinFile()
    bf.add_binary(img, address=FLASH_ADDRESS)
    (tmp_path / "t.hex").write_text(bf.as_ihex())
    assert read_image(str(tmp_path / "t.hex")) == img


def test_pack_refuses_bad_tables():
    t = small_table()
    t.entries[1, 0, 1, 0] = float("nan")
    with pytest.raises(TableError, match="non-finite"):
        pack(t)
    t = small_table()
    t.entries[0, 1, 0, 1] = 0.180
    t.entries[0, 1, 0, 0] = 0.185
    with pytest.raises(TableError, match="extend x1 after x2"):
        pack(t)


def _mutants(img: bytes, rng: random.Random):
    n = len(img)
    for i in range(1000):
        kind = i % 8
        b = bytearray(img)
        if kind == 0:
            yield "truncated", b[:rng.randrange(n)]
        elif kind == 1:
            pos = rng.randrange(n * 8)
            b[pos // 8] ^= 1 << (pos % 8)
            yield "bit flip", bytes(b)
        elif kind == 2:
            b[0:4] = rng.choice([b"PNHX", b"\0\0\0\0", b"GIF8"])
            yield "magic", reseal(b)
        elif kind == 3:
            b[4:6] = struct.pack("<H", rng.choice([0, 2, 99]))
            yield "version", reseal(b)
        elif kind == 4:   # a coordinate far outside the stroke (or a huge / wrapped value)
            off = 32 + 4 * 7 + 16 * rng.randrange(12) + 4 * rng.randrange(4)
            b[off:off + 4] = struct.pack("<I", rng.choice([0, 5_000_000, 0xFFFFFFFF]))
            yield "out of range", reseal(b)
        elif kind == 5:   # extend x1 after x2
            off = 32 + 4 * 7 + 16 * rng.randrange(12)
            x2 = struct.unpack_from("<I", b, off + 4)[0]
            b[off:off + 4] = struct.pack("<I", x2 + 1 + rng.randrange(1000))
            yield "x1 after x2", reseal(b)
        elif kind == 6:   # an axis no longer increasing
            b[32:36] = b[36:40]
            yield "axis", reseal(b)
        else:             # length field or trailing garbage
            if rng.random() < 0.5:
                b += bytes(rng.randrange(1, 9))
            else:
                b[8:12] = struct.pack("<I", n + rng.randrange(1, 100))
            yield "length", reseal(b)


def test_a_thousand_mutated_images_are_refused_and_the_active_bank_is_untouched(tmp_path):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(small_table(seq=1)))
    before = open(banks.path("a"), "rb").read()
    good = pack(small_table(seq=2, scale=2.0))
    rng = random.Random(1234)
    kinds = {}
    for kind, img in _mutants(good, rng):
        with pytest.raises(TableError) as e:
            unpack(img)
        msg = str(e.value)
        assert msg and len(msg) > 8
        kinds.setdefault(kind, set()).add(msg.split(":")[0].split(" ")[0])
        if len(img) > 0:
            with pytest.raises(TableError):
                banks.install(img)
        assert banks.table.sequence == 1 and banks.active == "a"
    assert open(banks.path("a"), "rb").read() == before
    assert FlashBanks(str(tmp_path)).table.sequence == 1    # and a reboot still finds it
    assert set(kinds) == {"truncated", "bit flip", "magic", "version", "out of range", "x1 after x2", "axis", "length"}


def test_specific_refusals_name_the_fault():
    good = pack(small_table(seq=3))
    b = bytearray(good)
    b[0:4] = b"XXXX"
    with pytest.raises(TableError, match="bad magic"):
        unpack(reseal(b))
    b = bytearray(good)
    b[4:6] = struct.pack("<H", 2)
    with pytest.raises(TableError, match="format version 2"):
        unpack(reseal(b))
    with pytest.raises(TableError, match="CRC mismatch"):
        unpack(good[:40] + bytes([good[40] ^ 1]) + good[41:])
    with pytest.raises(TableError, match="shorter than"):
        unpack(good[:10])
    b = bytearray(good)
    off = 32 + 4 * 7
    b[off:off + 4] = struct.pack("<I", 5_000_000)
    with pytest.raises(TableError, match="outside the stroke"):
        unpack(reseal(b))


def test_newest_valid_bank_wins_and_older_sequences_are_refused(tmp_path):
    banks = FlashBanks(str(tmp_path))
    assert banks.table is None
    banks.install(pack(small_table(seq=5)))
    banks.install(pack(small_table(seq=6, scale=3)))
    assert banks.table.sequence == 6 and banks.active == "b"
    with pytest.raises(TableError, match="not newer"):
        banks.install(pack(small_table(seq=4)))
    assert FlashBanks(str(tmp_path)).table.sequence == 6


WRITER = r"""
import sys, time
sys.path.insert(0, {root!r})
from firmware_sim.flash import FlashBanks
banks = FlashBanks(sys.argv[1])
img = open(sys.argv[2], "rb").read()
banks.begin(len(img))
for i in range(0, len(img), 16):
    banks.write(img[i:i + 16])
    time.sleep(0.002)
banks.finish()
banks.activate()
print("done", flush=True)
"""


def test_downloads_killed_at_random_points_boot_old_or_new_never_a_mix(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(root=root))
    flash = tmp_path / "flash"
    banks = FlashBanks(str(flash))
    banks.install(pack(small_table(seq=1)))
    old = FlashBanks(str(flash)).table
    rng = random.Random(99)
    seq = 1
    for trial in range(10):
        new = small_table(seq=seq + 1, scale=trial + 2)      # never the entries of an earlier table
        img_path = tmp_path / f"new{trial}.bin"
        img_path.write_bytes(pack(new))
        p = subprocess.Popen([sys.executable, str(script), str(flash), str(img_path)], stdout=subprocess.PIPE, text=True)
        time.sleep(rng.uniform(0.0, 0.12))
        p.send_signal(signal.SIGKILL)
        p.wait()
        boot = FlashBanks(str(flash))
        assert boot.table is not None, boot.boot_errors
        assert boot.table.sequence in (seq, seq + 1)
        # whichever booted is whole: the new image's entries, or exactly the old table's
        expect = new if boot.table.sequence == seq + 1 else old
        np.testing.assert_allclose(boot.table.entries, expect.entries, atol=1e-6)
        assert not np.allclose(new.entries, old.entries)
        seq = boot.table.sequence
        old = boot.table


def test_lookup_on_and_between_grid_points():
    t = unpack(pack(small_table()))
    e = t.entries[1, 0, 1]
    np.testing.assert_allclose(t.lookup(0.3, 100.0, 0.7e6), e, atol=1e-9)
    x1, x2, r1, r2 = t.lookup(0.35, 225.0, 0.55e6)
    assert x2 == pytest.approx(0.34) and r2 == pytest.approx(0.01)     # braking to the end stays there
    assert t.lookup(0.3, 100, 0.4e6)[0] < x1 < t.lookup(0.4, 100, 0.4e6)[0]
    with pytest.raises(TableError, match="stroke 0.5 is outside"):
        t.lookup(0.5, 100, 0.6e6)


def test_controller_takes_its_coordinates_from_the_flash_and_again_on_a_mass_command(tmp_path):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(small_table(seq=9)))
    net = dbc.Network(None)
    node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(period=1e-4, spin=0),
                          flash_dir=str(tmp_path), cylinder=(0.3, 100.0, 0.7e6))
    c = node.program.coordinates
    assert c.extend_x1 == pytest.approx(banks.table.lookup(0.3, 100.0, 0.7e6)[0])
    assert node.io.table_id == 9
    import can
    net.inject(can.Message(arbitration_id=0x80, is_extended_id=False,
                           data=dbc.encode("ControllerCommand", {"Command": 6, "CommandSeq": 1, "Cycles": 0,
                                                                 "PayloadMass": 300.0})))
    node.engine.run(max_scans=3)
    assert node.program.coordinates.extend_x1 == pytest.approx(banks.table.lookup(0.3, 300.0, 0.7e6)[0])
    assert node.cylinder[1] == 300.0


def test_generation_fit_and_files(tmp_path):
    # 150 kg cannot be braked below 0.18 m/s by this open-loop method (the bound's floor): a
    # limit that lets the image be made, named
    spec = GridSpec(stroke=(0.3, 0.4), mass=(150.0, 300.0), pressure=(0.6e6,), max_impact=0.3)
    res = generate_table(spec)
    r = res.table.entries[..., 0] / res.table.stroke[:, None, None]
    assert np.all(r[1] > r[0])              # rises with the stroke
    assert np.all(r[:, 1] < r[:, 0])        # falls with the mass
    assert np.all(res.x_critical[..., 0] <= res.table.entries[..., 0] + 1e-12)   # never past the cliff
    assert np.all(res.v_on_time <= res.v_worst + 1e-9)
    assert res.fit["rms_error"] < 0.01
    paths = write_outputs(res, str(tmp_path / "t"))
    assert unpack(read_image(paths["hex"])).sequence == 1
    doc = json.loads(open(paths["json"]).read())
    assert doc["fit"]["terms"][0] == "1" and len(doc["entries"]) == 4
    assert open(paths["csv"]).readline().startswith("stroke_mm,mass_kg")


@pytest.mark.slow
def test_end_to_end_generate_install_bench_between_grid_points(tmp_path, bus_cfg):
    from tools.bench import Scenario, run_bench
    # 150 kg: no table brakes it below 0.15 m/s open loop; the limit is named at every step
    spec = GridSpec(stroke=(0.3, 0.5), mass=(150.0, 350.0), pressure=(0.6e6,), scan_period=1e-3, latency=0.0,
                    max_impact=0.3)
    res = generate_table(spec)
    promise = res.table.metadata["promise"]["max_impact_m_s"]
    assert 0.15 < promise <= 0.3
    flash = tmp_path / "flash"
    write_outputs(res, str(tmp_path / "gen"))
    # flash it over UDS into a running controller (empty flash), as a user would
    from tools.flash import flash_image
    from tools.processes import NodeProcess, node_command
    with NodeProcess(node_command("firmware_sim", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port),
                                  "--flash", str(flash), "--stroke", "400", "--mass", "250", "--pressure", "0.6",
                                  "--duration", "30", "--dev-secret", "--max-impact", "0.3"), "firmware"):
        with dbc.Network(dbc.open_bus(bus_cfg)) as net:
            assert net.wait_for("ControllerStatus", timeout=20)
        flash_image(read_image(str(tmp_path / "gen.hex")), bus_cfg)
    assert FlashBanks(str(flash)).table.sequence == 1
    # the dwell the table was made for (300 ms): the controller takes a table only for its own cycle
    sc = Scenario(params={"L": 400, "m": 250}, bus=bus_cfg, flash_dir=str(flash), cycles=1, dwell=0.3, timeout=60,
                  max_impact=0.3)
    rep = run_bench(sc).report
    assert rep["outcome"] == "completed", rep["explanation"]
    ext = rep["strokes"][0]
    assert all(s["impact_velocity_m_s"] <= promise for s in rep["strokes"])
    bound = float(np.nanmax(res.v_worst[..., 0])) + 0.02   # target plus the margin's worst case
    assert ext["impact_velocity_m_s"] <= bound
    assert ext["rebound_mm"] < 0.5
    x1_table = res.table.lookup(0.4, 250.0, 0.6e6)[0]
    # the controller braked where the table says (one scan of travel late at most), not at the
    # scenario's default 355 mm
    assert 0 <= ext["braking_start_position_mm"] - x1_table * 1e3 <= 0.45
    assert ext["x1_mm"] == pytest.approx(x1_table * 1e3) and 0 <= ext["switching_error_mm"] <= 0.45


def test_coordinates_for_remembers_by_value_and_hands_out_copies(monkeypatch):
    from dataclasses import replace as dc_replace

    from plant import CylinderParams, ParameterError
    from tools import table as T
    p = CylinderParams()
    T._coordinates_for.cache_clear()
    e, r, info = T.coordinates_for(p, scan_period=1e-3)
    runs = []
    monkeypatch.setattr(T.StrokeRunner, "simulate",
                        lambda *a, **k: runs.append(1) or (_ for _ in ()).throw(AssertionError))
    info["v_on_time_m_s"][0] = -1.0               # the caller's copy: not the remembered one
    e2, r2, info2 = T.coordinates_for(dc_replace(p), scan_period=0.001)   # equal by value, another object
    assert (e2, r2) == (e, r) and info2["v_on_time_m_s"][0] > 0 and not runs
    monkeypatch.undo()
    e3, _, _ = T.coordinates_for(dc_replace(p, m=250.0), scan_period=1e-3)   # another cylinder: searched
    assert e3 != e
    for bad in ({"scan_period": "abc"}, {"scan_period": True}, {"dwell": True}, {"latency": float("nan")}):
        with pytest.raises(ParameterError, match=next(iter(bad))):       # refused by name, never remembered
            T.coordinates_for(p, **bad)
