"""The CANopen profile's files: the EDS files load in canopen and in a second EDS reader
(eds-utils), every object the devices and the master use is in its device's EDS, the PDO maps'
DBC is what the EDS files give and decodes a CANopen log with cantools, and the bus load."""
import glob
import os
import subprocess
import sys

import canopen
import pytest
from eds_utils.core.file_io.read_eds import read_eds

from dbc import bus_load
from dbc.canopen import DEVICES, EDS_DIR, eds_path
from dbc.canopen import profile as P
from dbc.canopen.busload import canopen_bus_load
from dbc.canopen.export import DBC_PATH, pdo_database


def test_every_eds_file_loads_in_canopen_and_in_eds_utils_with_the_same_objects():
    files = sorted(glob.glob(os.path.join(EDS_DIR, "*.eds")))
    assert sorted(os.path.basename(eds_path(d)) for d in DEVICES) == [os.path.basename(f) for f in files]
    for f in files:
        od = canopen.import_od(f, 7)
        eds, errors = read_eds(f)
        assert errors == [], (f, errors)
        assert set(od) == set(eds.indexes), f
        for index in od:
            obj = od[index]
            if isinstance(obj, canopen.objectdictionary.ODVariable):
                continue
            assert set(obj.subindices) == set(range(len(eds[index]))), (f, hex(index))


DEVICE_TYPES = {P.ENCODER: 0x00070196, P.VALVES: 0x000F0191, P.PRESSURE: 0x00040191}
#: what the device layer (dbc/canopen/device.py) and the master (firmware_sim/canopen.py) use of
#: every device: CiA 301's objects
CIA_301 = [(0x1000, 0), (0x1001, 0), (0x1005, 0), (0x1006, 0), (0x1014, 0), (0x1017, 0)] + \
          [(0x1018, s) for s in range(1, 5)]


def test_every_object_the_devices_and_the_master_use_is_in_their_eds():
    used = [v for v in vars(P).values() if isinstance(v, P.Obj)]
    assert len(used) > 15
    for obj in used:
        for dev in ([obj.device] if obj.device else DEVICES):
            od = canopen.import_od(eds_path(dev), 1)
            assert obj.index in od, (dev, hex(obj.index))
            o = od[obj.index]
            if not isinstance(o, canopen.objectdictionary.ODVariable):
                assert obj.sub in o or obj.sub == 0, (dev, hex(obj.index), obj.sub)
    for dev in DEVICES:
        od = canopen.import_od(eds_path(dev), 1)
        for index, sub in CIA_301:
            assert index in od and (sub == 0 or sub in od[index]), (dev, hex(index), sub)
        assert od[0x1000].default == DEVICE_TYPES[dev]
        # every default PDO mapping names a mappable object of the length it says
        for mapping in [i for i in od if 0x1600 <= i < 0x1800 or 0x1A00 <= i < 0x1C00]:
            for sub in range(1, od[mapping][0].default + 1):
                e = od[mapping][sub].default
                var = od[e >> 16] if isinstance(od[e >> 16], canopen.objectdictionary.ODVariable) \
                    else od[e >> 16][(e >> 8) & 0xFF]
                assert var.pdo_mappable and len(var) == e & 0xFF, (dev, hex(mapping), sub)


def test_the_pdo_dbc_in_the_repository_is_what_the_eds_files_give():
    with open(DBC_PATH, encoding="utf-8") as f:
        assert f.read() == pdo_database(), "regenerate it: python -m dbc.canopen.export " + DBC_PATH


def test_the_lockstep_pdo_dbc_in_the_repository_is_what_the_eds_files_give_with_the_sync_echo():
    from dbc.canopen.export import LOCKSTEP_DBC_PATH
    with open(LOCKSTEP_DBC_PATH, encoding="utf-8") as f:
        text = f.read()
    assert text == pdo_database(lockstep=True), \
        "regenerate it: python -m dbc.canopen.export --lockstep " + LOCKSTEP_DBC_PATH
    import cantools
    db = cantools.database.load_string(text, strict=True)
    assert db.get_message_by_frame_id(0x181).length == 8          # the echo 0x2002 as the 8th byte


def test_cantools_decode_reads_a_canopen_log_with_the_pdo_dbc():
    log = ("(0.001000) vcan0 181#A0860100640004\n"          # 100000 steps of 10 um: 1000 mm
           "(0.001100) vcan0 202#01\n"
           "(0.001200) vcan0 183#7C11F40EE803\n")
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", DBC_PATH], input=log,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "encoder_TxPDO1_node1(Position_value: 1000.0 mm, Speed_value_channel_1: 0.01 m/s, " \
           "Work_area_state_channel_1: 4)" in lines[0]
    assert "valves_RxPDO1_node2(Write_outputs_1_to_8: 1)" in lines[1]
    assert "Analogue_input_1: 0.4476 MPa" in lines[2] and "Analogue_input_3: 0.1 MPa" in lines[2]


def test_bus_load_at_a_1_ms_sync_and_500_kbit_s_worst_case_stuffing_beside_the_dbc_profile():
    co, ours = canopen_bus_load(1e-3, 500_000), bus_load(500_000)
    # SYNC 11 %, RPDO1 13 %, encoder TPDO1 25 % at every scan: fewer bits than ValveCommand + kinematics;
    # the air totals (the pressure inputs' TPDO2, 8 bytes at 10 ms) 2.7 % as PlantAir is
    assert co["total"] == pytest.approx(0.552, abs=0.002)
    assert co["frames"]["pressures TPDO2 (air)"] == pytest.approx(ours["messages"]["PlantAir"])
    assert co["total"] < ours["total"] == pytest.approx(0.561, abs=0.001)
    assert co["frames"]["encoder TPDO1"] == pytest.approx(ours["messages"]["PlantKinematics"])
    assert canopen_bus_load(1e-3, 500_000, valve_type=4, sync_counter=True)["total"] > co["total"]
    assert canopen_bus_load(0.5e-3, 500_000)["total"] > 1.0        # a 0.5 ms SYNC does not fit either
