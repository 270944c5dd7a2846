"""The CANopen profile's options: every bad value refused by name, exit status 2, before anything
opens (no bus, no model)."""
import pytest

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
    (["plant", "--profile", "canopen", "--clock", "lockstep", "--latency", "1"], "--latency"),
    (["plant", "--profile", "modbus"], "invalid choice"),
    (["firmware", "--profile", "canopen", "--compensate", "--clock", "lockstep"], "runs on the realtime clock"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "0x900"], "0x001..0x7FF"),
    (["firmware", "--profile", "canopen", "--sync-cob-id", "sync"], "0x001..0x7FF"),
    (["firmware", "--profile", "canopen", "--eds", "encoder=/nonexistent.eds"], "no such file"),
    (["firmware", "--profile", "canopen", "--eds", "encoder"], "DEVICE=FILE"),
    (["bench", "--profile", "canopen", "--learn"], "--learn"),
])
def test_bad_canopen_option_is_refused_by_name_with_status_2(argv, says, capsys, tmp_path):
    assert main(argv + ["--duration", "0.1"] if argv[0] != "bench" else argv) == 2
    assert says in capsys.readouterr().err


def test_an_eds_file_that_is_no_eds_is_refused(tmp_path, capsys):
    bad = tmp_path / "x.eds"
    bad.write_text("[1000]\nParameterName=x\nObjectType=0x7\nDataType=0x0099\n")
    assert main(["firmware", "--profile", "canopen", "--eds", f"encoder={bad}", "--duration", "0.1"]) == 2
    assert "no EDS canopen can read" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["plant", "--node-id", "encoder=5"], ["plant", "--eds-default", "encoder:0x6200=2"],
                                  ["firmware", "--node-id", "encoder=5"], ["firmware", "--image-frame"],
                                  ["firmware", "--sync-cob-id", "0x07F"]])
def test_canopen_options_with_the_dbc_profile_are_refused(argv, capsys):
    assert main(argv + ["--duration", "0.1"]) == 2
    assert "for --profile canopen" in capsys.readouterr().err
