"""UDS as an adversary speaks it: each case with its NRC, a flash that cannot be written, the
keyed seed and key, and the secret on both sides."""
import hashlib
import hmac
import json
import os

import can
import numpy as np
import pytest

import dbc
from conftest import bus_args
from firmware_sim import Coordinates, EngineConfig, State
from firmware_sim.flash import FlashBanks, FlashError
from firmware_sim.node import ControllerNode
from firmware_sim.security import (DEFAULT_SECRET, KEY_BYTES, SEED_BYTES, SECRET_ENV, key_from_seed,
                                   load_secret)
from firmware_sim.table import FLASH_ADDRESS, CoordinateTable, pack
from firmware_sim.uds import Nrc, UdsServer
from tools.flash import FlashFailed, flash_image
from tools.processes import NodeProcess, node_command


def table(seq):
    L = np.array([0.3, 0.4, 0.5])
    t = CoordinateTable(L, np.array([100.0, 350.0]), np.array([0.4e6, 0.7e6]), np.zeros((3, 2, 2, 4)),
                        sequence=seq, metadata={"params": {"x01": 0.01}})
    Lc = L[:, None, None]
    t.entries[..., 0], t.entries[..., 1] = 0.9 * Lc, Lc - 0.01
    t.entries[..., 2], t.entries[..., 3] = 0.1 * Lc, 0.01
    return t


class Busy:
    def __init__(self):
        self.moving = False

    def __call__(self):
        return self.moving


def server(tmp_path, **kw):
    banks = FlashBanks(str(tmp_path / "flash"))
    banks.install(pack(table(1)))
    busy = Busy()
    resets = []
    s = UdsServer(banks, busy=busy, on_reset=lambda: resets.append(1), **kw)
    return s, banks, busy, resets


def nrc(resp):
    assert resp[0] == 0x7F, resp.hex()
    return Nrc(resp[2])


def unlock(s, secret=DEFAULT_SECRET):
    assert s.handle(b"\x10\x02")[0] == 0x50
    seed = s.handle(b"\x27\x01")[2:]
    assert len(seed) == SEED_BYTES
    assert s.handle(b"\x27\x02" + key_from_seed(seed, secret))[0] == 0x67


def request_download(s, size):
    return s.handle(bytes([0x34, 0x00, 0x44]) + FLASH_ADDRESS.to_bytes(4, "big") + size.to_bytes(4, "big"))


# -- ECUReset -------------------------------------------------------------------------------------
def test_ecu_reset_in_the_default_session_is_refused_0x7f(tmp_path):
    s, _, _, resets = server(tmp_path)
    assert nrc(s.handle(b"\x11\x01")) == Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION and not resets


def test_ecu_reset_without_security_access_is_refused_0x33(tmp_path):
    s, _, _, resets = server(tmp_path)
    s.handle(b"\x10\x02")
    assert nrc(s.handle(b"\x11\x01")) == Nrc.SECURITY_ACCESS_DENIED and not resets


def test_ecu_reset_while_the_piston_moves_is_refused_0x22(tmp_path):
    s, _, busy, resets = server(tmp_path)
    unlock(s)
    busy.moving = True
    assert nrc(s.handle(b"\x11\x01")) == Nrc.CONDITIONS_NOT_CORRECT and not resets
    busy.moving = False
    assert s.handle(b"\x11\x01") == b"\x51\x01" and resets == [1]


def test_ecu_reset_while_a_download_is_open_is_refused_0x22(tmp_path):
    s, banks, _, resets = server(tmp_path)
    unlock(s)
    img = pack(table(2))
    assert request_download(s, len(img))[0] == 0x74
    assert nrc(s.handle(b"\x11\x01")) == Nrc.CONDITIONS_NOT_CORRECT and not resets
    assert s.download_open and banks.table.sequence == 1


def test_ecu_reset_with_a_bad_length_is_0x13(tmp_path):
    s, _, _, _ = server(tmp_path)
    assert nrc(s.handle(b"\x11")) == Nrc.INCORRECT_MESSAGE_LENGTH


# -- TransferData block counter ---------------------------------------------------------------------
def test_a_first_block_with_counter_0_is_refused_0x73_and_not_taken_for_a_repeat(tmp_path):
    s, banks, _, _ = server(tmp_path)
    unlock(s)
    img = pack(table(2))
    assert request_download(s, len(img))[0] == 0x74
    assert nrc(s.handle(b"\x36\x00" + img[:100])) == Nrc.WRONG_BLOCK_SEQUENCE_COUNTER
    assert banks.written == 0
    assert s.handle(b"\x36\x01" + img)[:2] == b"\x76\x01" and banks.written == len(img)


def test_a_repeated_block_is_answered_without_writing_twice_but_not_with_other_data(tmp_path):
    s, banks, _, _ = server(tmp_path)
    unlock(s)
    img = pack(table(2))
    assert request_download(s, len(img))[0] == 0x74
    half = len(img) // 2
    assert s.handle(b"\x36\x01" + img[:half]) == b"\x76\x01"
    assert s.handle(b"\x36\x01" + img[:half]) == b"\x76\x01"           # a retry: positive, not written
    assert banks.written == half
    assert nrc(s.handle(b"\x36\x01" + bytes(half))) == Nrc.WRONG_BLOCK_SEQUENCE_COUNTER
    assert s.handle(b"\x36\x02" + img[half:]) == b"\x76\x02"
    assert s.handle(b"\x37") == b"\x77"


def test_the_block_counter_wraps_from_0xff_to_0x00(tmp_path):
    s, banks, _, _ = server(tmp_path)
    unlock(s)
    t = table(2)
    t.metadata["pad"] = "x" * 12000           # > 256 blocks of 40 bytes
    img = pack(t)
    assert request_download(s, len(img))[0] == 0x74
    block, seq = 40, 1
    for off in range(0, len(img), block):
        assert s.handle(bytes([0x36, seq]) + img[off:off + block])[0] == 0x76, (off, seq)
        seq = (seq + 1) & 0xFF
    assert len(img) // block > 256 and s.handle(b"\x37") == b"\x77"


# -- a flash that cannot be written -----------------------------------------------------------------
def test_a_flash_that_cannot_be_written_answers_request_download_0x70(tmp_path):
    s, banks, _, _ = server(tmp_path)
    assert banks.active == "a" and not os.path.exists(banks.path("b"))
    os.mkdir(banks.path("b"))                 # opening it for writing fails (even as root)
    unlock(s)
    assert nrc(request_download(s, 1000)) == Nrc.UPLOAD_DOWNLOAD_NOT_ACCEPTED
    assert "cannot be erased for writing" in s.last_error and not s.download_open
    assert FlashBanks(banks.dir).table.sequence == 1


def test_a_write_error_mid_download_answers_0x72_and_closes_the_download(tmp_path, monkeypatch):
    s, banks, _, _ = server(tmp_path)
    unlock(s)
    img = pack(table(2))
    assert request_download(s, len(img))[0] == 0x74

    def full(data):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(banks._writing, "write", full)
    assert nrc(s.handle(b"\x36\x01" + img[:100])) == Nrc.GENERAL_PROGRAMMING_FAILURE
    assert "No space left on device" in s.last_error and not s.download_open
    assert nrc(s.handle(b"\x37")) == Nrc.REQUEST_SEQUENCE_ERROR
    assert FlashBanks(banks.dir).table.sequence == 1


def test_flash_banks_turn_io_errors_into_flash_errors(tmp_path):
    banks = FlashBanks(str(tmp_path))
    os.mkdir(banks.path("a"))
    with pytest.raises(FlashError, match="bank a .* cannot be erased for writing"):
        banks.begin(100)


def test_an_unforeseen_error_is_0x10_and_the_server_keeps_serving(tmp_path, monkeypatch):
    s, banks, _, _ = server(tmp_path)
    unlock(s)
    monkeypatch.setattr(banks, "begin", lambda size: 1 / 0)
    assert nrc(request_download(s, 1000)) == Nrc.GENERAL_REJECT
    assert "ZeroDivisionError" in s.last_error
    assert s.handle(b"\x3e\x00") == b"\x7e\x00"


def test_a_read_only_flash_over_the_bus_gives_an_nrc_and_the_controller_runs_on(bus_cfg, tmp_path):
    flash = tmp_path / "flash"
    FlashBanks(str(flash)).install(pack(table(1)))
    os.mkdir(flash / "bank_b.img")
    stats = tmp_path / "fw.json"
    with NodeProcess(node_command("firmware_sim", *bus_args(bus_cfg), "--flash", str(flash), "--stroke", "400",
                                  "--mass", "250", "--pressure", "0.6", "--duration", "30", "--stats", str(stats),
                                  "--dev-secret"),
                     "firmware") as fw:
        with dbc.Network(dbc.open_bus(bus_cfg)) as net:
            assert net.wait_for("ControllerStatus", timeout=20)
        with pytest.raises(FlashFailed) as e:
            flash_image(pack(table(2)), bus_cfg)
        assert e.value.nrc == Nrc.UPLOAD_DOWNLOAD_NOT_ACCEPTED and e.value.step == "request download"
        assert fw.alive(), fw.stderr
        assert fw.stop() == 0, fw.stderr
    rep = json.loads(stats.read_text())
    assert rep["table_sequence"] == 1 and "cannot be erased for writing" in rep["uds"]["last_error"]


# -- stroke commands while a download is open -------------------------------------------------------
def _command(net, cmd, seq):
    net.inject(can.Message(arbitration_id=0x80, is_extended_id=False,
                           data=dbc.encode("ControllerCommand", {"Command": cmd, "CommandSeq": seq, "Cycles": 1,
                                                                 "PayloadMass": 0.0})))


def test_a_stroke_command_is_refused_while_a_download_is_open(tmp_path):
    FlashBanks(str(tmp_path)).install(pack(table(1)))
    net = dbc.Network(None)
    node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015), EngineConfig(period=1e-4, spin=0),
                          flash_dir=str(tmp_path), cylinder=(0.4, 250.0, 0.6e6))
    unlock(node.uds)
    assert request_download(node.uds, 1000)[0] == 0x74
    for seq, cmd in enumerate((1, 2, 3), start=1):       # extend, retract, cycles
        _command(net, cmd, seq)
        node.engine.run(max_scans=node.engine.stats.scans + 2)
        assert node.engine.state == State.STOP and node.program.direction == 0
    assert node.report()["commands_refused"] == {"a table download is open": 3}
    node.uds.handle(b"\x10\x01")                         # leaving the session closes the download
    _command(net, 1, 4)
    node.engine.run(max_scans=node.engine.stats.scans + 2)
    assert node.engine.state == State.RUN


# -- seed and key -----------------------------------------------------------------------------------
def test_the_key_is_an_hmac_of_the_seed_with_the_secret():
    secret, seed = os.urandom(32), os.urandom(SEED_BYTES)
    assert key_from_seed(seed, secret) == hmac.new(secret, seed, hashlib.sha256).digest()[:KEY_BYTES]
    assert key_from_seed(seed, secret) != key_from_seed(seed, os.urandom(32))


def _old_key(seed: bytes, secret: int) -> bytes:
    """The placeholder this replaces: an invertible 32-bit mix."""
    k = (int.from_bytes(seed, "big") ^ secret) & 0xFFFFFFFF
    k = ((k << 7) | (k >> 25)) & 0xFFFFFFFF
    return ((k * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF).to_bytes(4, "big")


def _invert_old(seed: bytes, key: bytes) -> int:
    """Recover the old scheme's secret from one observed (seed, key) pair."""
    k = ((int.from_bytes(key, "big") - 0x7F4A7C15) * pow(0x9E3779B1, -1, 1 << 32)) & 0xFFFFFFFF
    k = ((k >> 7) | (k << 25)) & 0xFFFFFFFF
    return k ^ int.from_bytes(seed, "big")


def test_one_observed_pair_gave_the_old_secret_away_and_gives_nothing_now():
    seed1, seed2 = os.urandom(4), os.urandom(4)
    stolen = _invert_old(seed1, _old_key(seed1, 0x5EC17AB1))
    assert _old_key(seed2, stolen) == _old_key(seed2, 0x5EC17AB1)       # the attack, on the old scheme
    secret = os.urandom(32)
    s1, s2 = os.urandom(SEED_BYTES), os.urandom(SEED_BYTES)
    k1 = key_from_seed(s1, secret)
    guess = _invert_old(s1[:4], k1[:4])     # the same algebra gets nowhere with an HMAC
    assert key_from_seed(s2, secret) not in (_old_key(s2[:4], guess) + bytes(12), key_from_seed(s2, k1 + k1))


def test_a_recorded_key_does_not_open_the_next_seed(tmp_path):
    s, _, _, _ = server(tmp_path, secret=b"k" * 32)
    s.handle(b"\x10\x02")
    seed1 = s.handle(b"\x27\x01")[2:]
    key1 = key_from_seed(seed1, b"k" * 32)
    assert s.handle(b"\x27\x02" + key1) == b"\x67\x02"
    s.handle(b"\x10\x01")
    s.handle(b"\x10\x02")
    seed2 = s.handle(b"\x27\x01")[2:]
    assert seed2 != seed1
    assert nrc(s.handle(b"\x27\x02" + key1)) == Nrc.INVALID_KEY          # a replay
    seed3 = s.handle(b"\x27\x01")[2:]
    assert nrc(s.handle(b"\x27\x02" + key_from_seed(seed3, DEFAULT_SECRET))) == Nrc.INVALID_KEY


def test_a_key_of_the_wrong_length_is_invalid(tmp_path):
    s, _, _, _ = server(tmp_path)
    s.handle(b"\x10\x02")
    seed = s.handle(b"\x27\x01")[2:]
    assert nrc(s.handle(b"\x27\x02" + key_from_seed(seed)[:4])) == Nrc.INVALID_KEY


def test_the_secret_comes_from_a_file_or_the_environment_never_a_default_silently(tmp_path):
    f = tmp_path / "secret"
    f.write_text("00112233445566778899aabbccddeeff\n")
    os.chmod(f, 0o600)
    assert load_secret(str(f), env={}) == (bytes.fromhex("00112233445566778899aabbccddeeff"), f"file {f}")
    assert load_secret(None, env={SECRET_ENV: "ab" * 20})[0] == b"\xab" * 20
    with pytest.raises(dbc.ParameterError, match="no security secret"):
        load_secret(None, env={})                        # the public one only when asked for by name
    assert load_secret(None, env={}, required=False)[0] is None
    secret, source = load_secret(None, env={}, dev=True)
    assert secret == DEFAULT_SECRET and "public" in source
    f.write_text("not hex")
    with pytest.raises(dbc.ParameterError, match="--secret-file .* hex"):
        load_secret(str(f), env={})
    with pytest.raises(dbc.ParameterError, match="PNEUMOHIL_SECRET.*16..64 bytes"):
        load_secret(None, env={SECRET_ENV: "abcd"})
    with pytest.raises(dbc.ParameterError, match="cannot be read"):
        load_secret(str(tmp_path / "missing"), env={})


def test_firmware_and_flash_share_a_secret_file_and_a_wrong_one_is_refused(bus_cfg, tmp_path):
    flash = tmp_path / "flash"
    FlashBanks(str(flash)).install(pack(table(1)))
    secret = tmp_path / "device.key"
    secret.write_text(os.urandom(32).hex())
    os.chmod(secret, 0o600)
    with NodeProcess(node_command("firmware_sim", *bus_args(bus_cfg), "--flash", str(flash), "--stroke", "400",
                                  "--mass", "250", "--pressure", "0.6", "--duration", "30",
                                  "--secret-file", str(secret)), "firmware"):
        with dbc.Network(dbc.open_bus(bus_cfg)) as net:
            assert net.wait_for("ControllerStatus", timeout=20)
        with pytest.raises(FlashFailed) as e:           # the public default does not open this device
            flash_image(pack(table(2)), bus_cfg)
        assert e.value.nrc == Nrc.INVALID_KEY
        from tools.cli import main
        img = tmp_path / "t2.bin"
        img.write_bytes(pack(table(2)))
        rc = main(["flash", str(img), "--secret-file", str(secret), *bus_args(bus_cfg), "--no-progress"])
        assert rc == 0
    assert FlashBanks(str(flash)).table.sequence == 2


def test_there_is_no_secret_option_on_the_command_line(capsys):
    from tools.cli import main
    assert main(["flash", "x.bin", "--secret", "0x1234"]) == 2
    assert "unrecognized arguments: --secret" in capsys.readouterr().err


def test_a_whole_learned_record_of_its_largest_size_crosses_iso_tp_both_ways():
    """A record of MAX_ENTRIES entries (16 kB) is one WriteDataByIdentifier: both ISO-TP stacks
    (the controller's and the flashing client's parameters) must carry it whole (8192 bytes
    did not: FrameTooLongError, then an overflow)."""
    import collections
    import isotp
    from firmware_sim.learning import _CRC, _ENTRY, _HEAD, MAX_ENTRIES, record_length_ok
    from firmware_sim.uds import ISOTP_MAX_FRAME
    n = _HEAD.size + MAX_ENTRIES * _ENTRY.size + _CRC.size
    assert record_length_ok(n) and not record_length_ok(n + _ENTRY.size)
    message = 3 + n            # 2E F1 A0 and the record
    qa, qb, errors = collections.deque(), collections.deque(), []

    def stack(rx, tx, txid, rxid):
        return isotp.TransportLayerLogic(lambda t: rx.popleft() if rx else None, tx.append,
                                         isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid),
                                         params={"stmin": 0, "blocksize": 0, "tx_padding": 0,
                                                 "max_frame_size": ISOTP_MAX_FRAME},
                                         error_handler=errors.append)
    a, b = stack(qa, qb, 0x7E0, 0x7E8), stack(qb, qa, 0x7E8, 0x7E0)
    payload = bytes(range(256)) * (message // 256) + bytes(message % 256)
    for src, dst in ((a, b), (b, a)):
        src.send(payload)
        for _ in range(20000):
            src.process()
            dst.process()
            if dst.available():
                break
        assert dst.available() and dst.recv() == payload and not errors, errors
