"""Flashing the table over UDS on ISO-TP: the server's refusals, downloads over the bus, kills."""
import json
import random
import threading
import time

import numpy as np
import pytest

import dbc
from conftest import bus_args
from firmware_sim.flash import FlashBanks
from firmware_sim.table import FLASH_ADDRESS, CoordinateTable, pack
from firmware_sim.uds import Nrc, UdsServer, key_from_seed
from tools.flash import FlashFailed, flash_image
from tools.processes import NodeProcess, node_command


def grid_table(seq, n=(3, 2, 2), shift=0.0):
    L = np.linspace(0.2, 0.5, n[0])
    t = CoordinateTable(L, np.linspace(100, 350, n[1]), np.linspace(0.4e6, 0.7e6, n[2]), np.zeros(n + (4,)),
                        sequence=seq, metadata={"params": {"x01": 0.01}, "generator": "test"})
    Lc = L[:, None, None]
    t.entries[..., 0] = (0.90 + shift) * Lc
    t.entries[..., 1] = Lc - 0.01
    t.entries[..., 2] = (0.10 - shift) * Lc
    t.entries[..., 3] = 0.01
    return t


# -- the server, in-process ---------------------------------------------------------------------
def server(tmp_path, busy=False, **kw):
    banks = FlashBanks(str(tmp_path))
    banks.install(pack(grid_table(1)))
    return UdsServer(banks, busy=lambda: busy, **kw), banks


def nrc(resp):
    assert resp[0] == 0x7F, resp.hex()
    return Nrc(resp[2])


def unlock(s):
    assert s.handle(b"\x10\x02")[0] == 0x50
    seed = s.handle(b"\x27\x01")[2:]
    assert s.handle(b"\x27\x02" + key_from_seed(seed))[0] == 0x67


def download(s, image, block=1024):
    head = bytes([0x34, 0x00, 0x44]) + FLASH_ADDRESS.to_bytes(4, "big") + len(image).to_bytes(4, "big")
    r = s.handle(head)
    if r[0] != 0x74:
        return r
    seq = 1
    for off in range(0, len(image), block):
        r = s.handle(bytes([0x36, seq]) + image[off:off + block])
        if r[0] != 0x76:
            return r
        seq = (seq + 1) & 0xFF
    r = s.handle(b"\x37")
    if r[0] != 0x77:
        return r
    return s.handle(b"\x31\x01\xff\x01")


def test_no_download_without_unlocking(tmp_path):
    s, _ = server(tmp_path)
    assert s.handle(b"\x10\x02")[0] == 0x50
    assert nrc(download(s, pack(grid_table(2)))) == Nrc.SECURITY_ACCESS_DENIED


def test_security_access_needs_the_programming_session(tmp_path):
    s, _ = server(tmp_path)
    assert nrc(s.handle(b"\x27\x01")) == Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION


def test_wrong_keys_then_exceeded_attempts_then_a_delay(tmp_path):
    s, _ = server(tmp_path, lockout=0.3)
    s.handle(b"\x10\x02")
    for i in range(2):
        s.handle(b"\x27\x01")
        assert nrc(s.handle(b"\x27\x02\x00\x00\x00\x00")) == Nrc.INVALID_KEY
    s.handle(b"\x27\x01")
    assert nrc(s.handle(b"\x27\x02\x00\x00\x00\x00")) == Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS
    assert nrc(s.handle(b"\x27\x01")) == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED
    time.sleep(0.35)
    seed = s.handle(b"\x27\x01")[2:]
    assert s.handle(b"\x27\x02" + key_from_seed(seed))[0] == 0x67


def test_no_flashing_while_the_piston_moves(tmp_path):
    s, _ = server(tmp_path, busy=True)
    assert nrc(s.handle(b"\x10\x02")) == Nrc.CONDITIONS_NOT_CORRECT


def test_bad_crc_and_malformed_images_are_refused_and_the_old_table_stays(tmp_path):
    s, banks = server(tmp_path)
    unlock(s)
    img = bytearray(pack(grid_table(2)))
    img[40] ^= 0x01
    assert nrc(download(s, bytes(img))) == Nrc.GENERAL_PROGRAMMING_FAILURE
    assert "CRC mismatch" in s.last_error
    assert banks.table.sequence == 1 and FlashBanks(banks.dir).table.sequence == 1
    bad = bytearray(pack(grid_table(2)))[:-7] + bytes(7)   # wrong tail
    assert nrc(download(s, bytes(bad))) == Nrc.GENERAL_PROGRAMMING_FAILURE
    assert banks.table.sequence == 1
    assert nrc(download(s, b"\x00" * 10)) == Nrc.REQUEST_OUT_OF_RANGE     # too small to be an image
    assert download(s, pack(grid_table(2)))[:4] == b"\x71\x01\xff\x01"
    assert banks.table.sequence == 2


def test_download_protocol_order_and_block_counter(tmp_path):
    s, _ = server(tmp_path)
    unlock(s)
    assert nrc(s.handle(b"\x36\x01abc")) == Nrc.REQUEST_SEQUENCE_ERROR
    img = pack(grid_table(2))
    head = bytes([0x34, 0x00, 0x44]) + FLASH_ADDRESS.to_bytes(4, "big") + len(img).to_bytes(4, "big")
    assert s.handle(head)[0] == 0x74
    assert nrc(s.handle(b"\x36\x05" + img[:100])) == Nrc.WRONG_BLOCK_SEQUENCE_COUNTER
    wrong = bytes([0x34, 0x00, 0x44]) + (0x1000).to_bytes(4, "big") + len(img).to_bytes(4, "big")
    assert nrc(s.handle(wrong)) == Nrc.REQUEST_OUT_OF_RANGE
    assert nrc(s.handle(b"\x31\x01\xff\x01")) == Nrc.REQUEST_SEQUENCE_ERROR


# -- over the bus -------------------------------------------------------------------------------
def controller(cfg, flash, *extra):
    return NodeProcess(node_command("firmware_sim", *bus_args(cfg), "--flash", flash, "--stroke", "400", "--mass",
                                    "250", "--pressure", "0.6", "--scan-period", "1", "--dev-secret", *extra),
                       "firmware")


def wait_status(cfg, timeout=20.0):
    with dbc.Network(dbc.open_bus(cfg)) as net:
        return net.wait_for("ControllerStatus", timeout=timeout)


def test_download_over_the_bus_then_the_controller_uses_the_new_table(bus_cfg, tmp_path):
    flash = str(tmp_path / "flash")
    FlashBanks(flash).install(pack(grid_table(1)))
    new = grid_table(2, shift=0.02)
    stats = tmp_path / "fw.json"
    with controller(bus_cfg, flash, "--duration", "30", "--stats", stats) as fw:
        assert wait_status(bus_cfg) is not None
        done = flash_image(pack(new), bus_cfg)
        assert done["check_status"] == "00"
        st = None
        with dbc.Network(dbc.open_bus(bus_cfg)) as net:
            st = net.wait_for("ControllerStatus", lambda r: r.values["ActiveTableId"] == 2, 5.0)
        assert st is not None
        fw.stop()
    rep = json.loads(stats.read_text())
    assert rep["table_sequence"] == 2
    assert rep["coordinates_mm"][0] == pytest.approx(new.lookup(0.4, 250, 0.6e6)[0] * 1e3, abs=1e-3)
    assert FlashBanks(flash).table.sequence == 2


def test_refusals_over_the_bus_carry_their_codes(bus_cfg, tmp_path):
    flash = str(tmp_path / "flash")
    FlashBanks(flash).install(pack(grid_table(1)))
    with controller(bus_cfg, flash, "--duration", "30"):
        assert wait_status(bus_cfg) is not None
        with pytest.raises(FlashFailed) as e:
            flash_image(pack(grid_table(2)), bus_cfg, secret=bytes(16))
        assert e.value.nrc == Nrc.INVALID_KEY and e.value.step == "security access"
        img = bytearray(pack(grid_table(3)))
        img[50] ^= 4
        with pytest.raises(FlashFailed) as e:
            flash_image(bytes(img), bus_cfg, check=False)
        assert e.value.nrc == Nrc.GENERAL_PROGRAMMING_FAILURE and e.value.step == "request transfer exit"
    assert FlashBanks(flash).table.sequence == 1
    with controller(bus_cfg, flash, "--duration", "30", "--start", "extend", "--input-timeout", "100000"):
        assert wait_status(bus_cfg) is not None
        with pytest.raises(FlashFailed) as e:
            flash_image(pack(grid_table(4)), bus_cfg)
        assert e.value.nrc == Nrc.CONDITIONS_NOT_CORRECT


@pytest.mark.slow
def test_downloads_killed_at_random_points_restart_with_a_valid_table(bus_cfg, tmp_path):
    flash = str(tmp_path / "flash")
    banks = FlashBanks(flash)
    tables = {1: grid_table(1, n=(12, 12, 6))}
    banks.install(pack(tables[1]))
    rng = random.Random(5)
    current = 1
    outcomes = []
    for trial in range(10):
        seq = current + 1
        tables[seq] = grid_table(seq, n=(12, 12, 6), shift=0.001 * (trial + 1))
        img = pack(tables[seq])
        with controller(bus_cfg, flash, "--duration", "60") as fw:
            assert wait_status(bus_cfg) is not None
            errors = []
            th = threading.Thread(target=lambda: errors.append(_try_flash(img, bus_cfg)), daemon=True)
            th.start()
            time.sleep(rng.uniform(0.0, 0.25))
            fw.proc.kill()           # SIGKILL, somewhere in the download
            fw.proc.wait()
            th.join(15)
        boot = FlashBanks(flash)
        assert boot.table is not None, boot.boot_errors
        assert boot.table.sequence in (current, seq)
        np.testing.assert_allclose(boot.table.entries, tables[boot.table.sequence].entries, atol=1e-6)
        outcomes.append("new" if boot.table.sequence == seq else "old")
        current = boot.table.sequence
    print("outcomes", outcomes)
    assert "old" in outcomes      # some kills did land inside the download


def _try_flash(img, cfg):
    try:
        flash_image(img, cfg, timeout=1.0)
        return None
    except FlashFailed as e:
        return e
