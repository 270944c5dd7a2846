"""The CANopen profile's options: every bad value refused by name, exit status 2, before anything
opens (no bus, no model)."""
import pytest

from conftest import bus_args
from tools.cli import main


@pytest.mark.parametrize("argv,says", [
    (["plant", "--profile", "canopen", "--node-id", "encoder=200"], "1..127"),
    (["plant", "--profile", "canopen", "--node-id", "encoder=2"], "both have node id 2"),
    (["plant", "--profile", "canopen", "--node-id", "gripper=4"], "DEVICE=ID"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x9999=1"], "no such object"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x6200=70000"], "within 0..65535"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1006=200000"], "within 0..100000"),
    (["plant", "--profile", "canopen", "--eds-default", "valves:0x2001=3"], "set by the plant itself"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder=3"], "DEVICE:INDEX"),
    # F6: the checks an SDO write gets (each was accepted: the string object, a reserved
    # transmission type, an absent or empty mapping entry, the SYNC on the device's own TPDO1)
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1008=5"], "0x1008:0: 'Manufacturer device name' is a VISIBLE_STRING, not a number"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1800:2=245"], "0x1800:2: transmission type 245 is reserved"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1A00:1=0x99990020"], "0x1A00:1: entry 1 (0x99990020) maps 0x9999:0, which is not in the dictionary"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1A00:1=0x60050120"], "which is not mappable"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1A00:0=8"], "0x1A00:0: sub-index 0 maps 8 objects but entry 4 is empty"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1005=0x181"], "encoder:0x1005:0: COB-ID 0x181 (SYNC) is also the encoder's TPDO1"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1800:1=0x281"], "encoder:0x1800:1: COB-ID 0x281 (TPDO1) is also the encoder's TPDO2"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1800:1=0x601"], "0x1800:1: COB-ID 0x601 is in a range CiA 301 7.3.5 restricts"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1014=0x701"], "0x1014:0: COB-ID 0x701 (EMCY) is in a range"),
    (["plant", "--profile", "canopen", "--eds-default", "encoder:0x1800:1=0x202"], "COB-ID 0x202 is the encoder's TPDO1 and the valve terminal's RPDO1"),
    (["plant", "--profile", "canopen", "--clock", "lockstep", "--latency", "1"], "--latency"),
    (["plant", "--profile", "modbus"], "invalid choice"),
    (["firmware", "--profile", "canopen", "--compensate", "--clock", "lockstep"], "runs on the realtime clock"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x900"], "0x001..0x7FF"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "sync"], "0x001..0x7FF"),
    (["firmware", "--profile", "canopen", "--eds", "encoder=/nonexistent.eds"], "no such file"),
    # F1: a SYNC on a device's own COB-ID (the valve terminal counted its RPDO1 as a SYNC), on the
    # image frame's, or in a range CiA 301 7.3.5 restricts
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x202"], "RPDO1 COB-ID of the valve terminal (node 2)"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x181"], "TPDO1 COB-ID of the encoder (node 1)"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x283"], "TPDO2 COB-ID of the pressure inputs (node 3)"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x081"], "EMCY COB-ID of the encoder"),
    (["firmware", "--profile", "canopen", "--node-id", "valves=9", "--sync-cob-id", "0x209"], "node 9"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x601"], "CiA 301 7.3.5 restricts (0x601..0x67F"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x701"], "restricts (0x701..0x77F"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x07F"], "restricts (0x001..0x07F"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x7FF"], "restricts (0x780..0x7FF"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x120"], "restricts (0x101..0x180"),
    (["firmware", "--profile", "canopen", "--image-frame", "--sync-cob-id", "0x100"], "ValveCommand"),
    (["firmware", "--profile", "canopen", "--eds", "encoder"], "DEVICE=FILE"),
    (["bench", "--profile", "canopen", "--learn"], "--learn"),
])
def test_bad_canopen_option_is_refused_by_name_with_status_2(argv, says, capsys, tmp_path, bus_cfg):
    # (a private bus: a value wrongly accepted runs the node for 0.1 s, not on the default group)
    assert main(argv + ["--duration", "0.1"] + bus_args(bus_cfg) if argv[0] != "bench" else argv) == 2
    assert says in capsys.readouterr().err


def test_an_eds_file_that_is_no_eds_is_refused(tmp_path, capsys):
    bad = tmp_path / "x.eds"
    bad.write_text("[1000]\nParameterName=x\nObjectType=0x7\nDataType=0x0099\n")
    assert main(["firmware", "--profile", "canopen", "--eds", f"encoder={bad}", "--duration", "0.1"]) == 2
    assert "no EDS canopen can read" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["plant", "--node-id", "encoder=5"], ["plant", "--eds-default", "encoder:0x6200=2"],
                                  ["firmware", "--node-id", "encoder=5"], ["firmware", "--image-frame"],
                                  ["firmware", "--sync-cob-id", "0x200"]])
def test_canopen_options_with_the_dbc_profile_are_refused(argv, capsys):
    assert main(argv + ["--duration", "0.1"]) == 2
    assert "for --profile canopen" in capsys.readouterr().err


@pytest.mark.slow
def test_the_plant_takes_an_emcy_inhibit_time_and_holds_an_emcy_storm_on_the_bus_to_it(bus_cfg, tmp_path):
    """``--eds-default valves:0x1015=200`` (20 ms): a master floods the valve terminal with RPDOs of
    the wrong length (each an EMCY 0x8210) for about a second; on the bus the terminal's EMCYs
    are at most one an inhibit time over the span they came in (the bus's receive times: 30 ms
    of slack for a loaded host), and the plant's statistics count every EMCY, the frames sent
    and the rest suppressed."""
    import json
    import struct
    import time

    import can

    import dbc
    from dbc.canopen import profile as P
    from tools.processes import NodeProcess, node_command
    nid = P.DEFAULT_NODE_IDS[P.VALVES]
    stats = tmp_path / "plant.json"
    bus = dbc.open_bus(bus_cfg)
    try:
        with NodeProcess(node_command("plant", "--profile", "canopen", "--eds-default", "valves:0x1015=200",
                                      "--duration", "60", "--stats", str(stats), *bus_args(bus_cfg)), "plant") as pl:
            end = time.monotonic() + 30.0
            while time.monotonic() < end:            # its heartbeat: up (importing numba takes seconds)
                m = bus.recv(0.5)
                if m is not None and m.arbitration_id == 0x700 + nid:
                    break
                assert pl.alive(), pl.stderr
            else:
                pytest.fail("no heartbeat of the valve terminal")
            bus.send(can.Message(arbitration_id=0, data=[0x01, nid], is_extended_id=False))   # NMT start
            time.sleep(0.2)
            emcy, t_flood = [], time.monotonic()
            bad = can.Message(arbitration_id=0x200 + nid, data=[0x00], is_extended_id=False)
            flood = 0
            while time.monotonic() - t_flood < 1.0:
                bus.send(bad)
                flood += 1
                time.sleep(0.001)
                while (m := bus.recv(0)) is not None:
                    if m.arbitration_id == 0x80 + nid:
                        emcy.append((m.timestamp, struct.unpack_from("<H", bytes(m.data))[0]))
            t_end = time.monotonic() + 1.0                # the queue drains (EMCY_QUEUE x 20 ms)
            while time.monotonic() < t_end:
                m = bus.recv(0.05)
                if m is not None and m.arbitration_id == 0x80 + nid:
                    emcy.append((m.timestamp, struct.unpack_from("<H", bytes(m.data))[0]))
            pl.stop()
            assert pl.proc.returncode == 0, pl.stderr
    finally:
        bus.shutdown()
    rep = json.loads(stats.read_text())["devices"]["valves"]
    got = rep["stats"]["pdo_wrong_length"]
    assert got > 200, (got, flood)                    # (a loaded host sends fewer than 1000 a second)
    assert {c for _, c in emcy} == {0x8210}
    span = emcy[-1][0] - emcy[0][0]
    assert len(emcy) <= (span + 0.03) / 0.02 + 1, (len(emcy), span)
    assert len(emcy) >= min(got, 1.0 / 0.02 * 0.5)    # and it sends: about one an inhibit time
    assert rep["emcy_count"] == rep["stats"]["emcy"] == got
    assert rep["stats"]["emcy_frames"] == len(emcy)
    assert rep["emcy_suppressed"] == got - len(emcy) > 0
