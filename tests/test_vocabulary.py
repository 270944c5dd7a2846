"""One vocabulary across the command line: python-can's bus options, --version, options after
the subcommand, files whose unknown keys are refused by name, exit statuses that say what
happened."""
import argparse
import json
import os
import subprocess
import sys

import pytest

import dbc
from dbc.bus import add_bus_options, bus_config_from_args, python_can_config
from tools.cli import main


def _bus(argv, env=None, monkeypatch=None):
    p = argparse.ArgumentParser()
    add_bus_options(p)
    return bus_config_from_args(p.parse_args(argv))


def test_python_cans_short_options_and_bus_kwargs_reach_can_bus():
    cfg = _bus(["-i", "socketcan", "-c", "vcan0", "-b", "250000", "--bus-kwargs", "receive_own_messages=True",
                "local_loopback=False"])
    kw = cfg.kwargs()
    assert kw["interface"] == "socketcan" and kw["channel"] == "vcan0" and kw["bitrate"] == 250000
    assert kw["receive_own_messages"] is True and kw["local_loopback"] is False
    # a keyword of another interface (Vector's app_name) is not passed on to socketcan, which
    # would ignore it: refused by name
    with pytest.raises(dbc.ParameterError, match="app_name unknown to python-can's socketcan interface"):
        _bus(["-i", "socketcan", "-c", "vcan0", "--bus-kwargs", "app_name=bench"]).kwargs()
    assert "options" in cfg.describe()
    with pytest.raises(SystemExit):
        _bus(["--bus-kwargs", "not a pair"])


def test_a_bus_table_takes_its_interfaces_keywords_and_refuses_what_it_cannot_be(tmp_path):
    f = tmp_path / "bus.toml"
    f.write_text('[bus]\ninterface = "socketcan"\nchannel = "vcan1"\nlocal_loopback = false\nreceive_own_messages = true\n')
    kw = _bus(["--bus-config", str(f)]).kwargs()
    assert kw["local_loopback"] is False and kw["receive_own_messages"] is True and kw["channel"] == "vcan1"
    for body, needle in (('[bus]\nhop_limit = 5\n', "hop_limit"), ('[bus]\nfilters = [1, 2]\n', "filters"),
                         ('[bus]\nchannel = 5\n', "channel"), ('[buss]\nchannel = "x"\n', "buss")):
        f.write_text(body)
        with pytest.raises(dbc.ParameterError, match=needle):
            _bus(["--bus-config", str(f)])


def test_the_embedded_bus_stays_host_local_whatever_kwargs_say():
    """Keywords that would change which bus is opened, or let frames leave the host, are refused
    by name, not silently overridden."""
    for bad in ("hop_limit=5", "channel=ff15::1", "interface=socketcan", "port=5000", "fd=False"):
        with pytest.raises(dbc.ParameterError, match=bad.split("=")[0]):
            _bus(["--bus-kwargs", bad]).kwargs()
    kw = _bus([]).kwargs()
    assert kw["hop_limit"] == 0 and kw["channel"].startswith("ff11:")
    with pytest.raises(dbc.ParameterError, match="ff11"):
        _bus(["-c", "ff15::1"]).kwargs()


def test_python_cans_own_configuration_is_used_when_nothing_is_given(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))          # no ~/.canrc of the user's
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    assert python_can_config() == {}
    assert _bus([]).source == "the embedded default"
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "ff11::7068:beef")
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"port": 43210}))
    cfg = _bus([])
    assert cfg.kwargs()["channel"] == "ff11::7068:beef" and cfg.kwargs()["port"] == 43210
    assert "python-can" in cfg.source
    # options win over python-can's configuration
    assert _bus(["-c", "ff11::7068:1"]).kwargs()["channel"] == "ff11::7068:1"
    monkeypatch.setenv("CAN_CHANNEL", "ff15::1")        # python-can's site-scoped default: refused
    with pytest.raises(dbc.ParameterError, match="ff11"):
        _bus([])


def test_version_names_the_package_and_the_contract(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("pneumohil ") and dbc.database().version in out
    r = subprocess.run([sys.executable, "-m", "firmware_sim", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and dbc.database().version in r.stdout


@pytest.mark.parametrize("argv", [["-v", "simulate", "--t-max", "0.01"], ["simulate", "-v", "--t-max", "0.01"],
                                  ["simulate", "--t-max", "0.01", "--debug"]])
def test_common_options_go_before_or_after_the_subcommand(argv, capsys):
    assert main(argv) == 0


@pytest.mark.parametrize("body,needle", [("[param]\nm = 200\n", "param"), ("[params]\nm = 200\n[extra]\n", "extra")])
def test_a_cylinder_file_with_an_unknown_table_is_refused_by_name(tmp_path, capsys, body, needle):
    f = tmp_path / "c.toml"
    f.write_text(body)
    assert main(["simulate", "--config", str(f)]) == 2
    assert needle in capsys.readouterr().err


def test_a_coordinates_file_with_an_unknown_key_is_refused_by_name(tmp_path, capsys):
    from firmware_sim.node import main as fw
    f = tmp_path / "c.toml"
    f.write_text("extend = [355, 385]\nretract = [45, 15]\nextnd = [1, 2]\n")
    assert fw(["--coords", str(f), "--max-scans", "1"]) == 2
    assert "extnd" in capsys.readouterr().err


def test_a_bus_load_over_100_percent_is_refused_unless_forced(capsys):
    assert main(["bench", "--scan-period", "0.3", "-b", "125000", "-c", "ff11::7068:77", "--port", "45999"]) == 2
    assert "of the bus" in capsys.readouterr().err
    from tools.bench import Scenario
    assert Scenario(period=0.3e-3, bitrate=125_000, force_bus_load=True).validate().bus_load() > 5


@pytest.mark.parametrize("argv,needle", [
    (["bench", "--bitrate", "5"], "10000..1000000"),
    (["compare", "--dwell", "-1"], "within 0..60000 ms, got '-1'"),
    (["compare", "--scan-period", "0.01"], "within 0.1..100 ms"),
    (["compare", "--cycles", "0"], "--cycles"),
    (["simulate", "--stroke", "-1"], "mm (exclusive), got '-1'"),
    (["table", "generate", "--stroke", "1:5:1"], "10..2000 mm"),
])
def test_errors_speak_the_users_units(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "e+06" not in err, err


@pytest.mark.parametrize("argv,needle", [
    (["optimize", "--x1-range", "300:380:10"], "--x1-range is an option of --method grid, not of --method critical"),
    (["optimize", "--method", "nelder-mead", "--x2-range", "300:380:10"], "--x2-range is an option of --method grid"),
    (["optimize", "--method", "grid", "--x0", "355,385"], "--x0 is an option of --method nelder-mead"),
    (["optimize", "--method", "grid", "--target-velocity", "0.05"], "--target-velocity is an option of --method critical"),
    (["optimize", "--method", "nelder-mead", "--plot", "x.png"], "--plot is an option of --method grid or critical"),
    (["optimize", "--integrator", "rk38"], "unrecognized arguments: --integrator"),
    (["compare", "--step", "0.1"], "unrecognized arguments: --step"),
    (["compare", "--t-max", "2"], "unrecognized arguments: --t-max"),
    (["simulate", "--retract-x1", "20", "--retract-x2", "15"], "--retract-x1 and --retract-x2 are for --direction cycle"),
    (["simulate", "--direction", "cycle", "--retract-x1", "20"], "give both --retract-x1 and --retract-x2"),
])
def test_an_option_that_would_not_apply_is_refused_by_name(capsys, argv, needle):
    """An option the command (or the method chosen) would ignore is refused, naming it, before
    any work starts: a user who gives it means something by it."""
    assert main(argv + ["--no-progress"] if argv[0] == "optimize" else argv) == 2
    assert needle in capsys.readouterr().err


def test_the_integration_step_is_one_option_in_ms_for_the_commands_and_the_plant_node(capsys):
    """simulate --step and the plant node's --step (--plant-step its old name) are one option in
    ms: the same stroke at 0.05 ms is the one simulate_stroke gives at h = 5e-5 s."""
    from plant import CylinderParams, Solver, simulate_stroke
    from plant.node import add_arguments
    assert main(["simulate", "--step", "0.05", "--dwell", "0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ref = simulate_stroke(CylinderParams(), 0.355, 0.385, solver=Solver(h=5e-5), record=False)
    assert abs(doc["strokes"][0]["final_velocity_m_s"] - ref.final_velocity) <= 5e-6
    assert doc["strokes"][0]["steps"] == ref.steps            # 0.05 ms, not 0.05 s nor the default
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args(["--step", "0.05"]).plant_step == p.parse_args(["--plant-step", "0.05"]).plant_step == 0.05


def test_optimize_json_has_the_same_keys_whatever_the_method(capsys):
    keys = {}
    for argv in (["--method", "critical"], ["--method", "nelder-mead", "--t-max", "2"],
                 ["--method", "grid", "--x1-range", "360:380:10", "--x2-range", "385,390"]):
        assert main(["optimize", "--json", "--no-progress"] + argv) == 0
        doc = json.loads(capsys.readouterr().out)
        keys[argv[1]] = list(doc)
        assert doc["x1_mm"] is not None and doc["final_velocity_m_s"] is not None and doc["strokes"] > 0
    assert keys["critical"] == keys["nelder-mead"] == keys["grid"], keys


def test_the_controller_exits_non_zero_when_it_ends_in_fault(bus_cfg):
    """No plant on the bus: the input timeout trips; the node says so and exits 1."""
    args = ["--channel", bus_cfg.channel, "--port", str(bus_cfg.port), "--start", "extend", "--duration", "0.5"]
    r = subprocess.run([sys.executable, "-m", "firmware_sim", *args], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 1, r.stderr
    assert "FAULT" in r.stderr and "bus opened" in r.stderr


def test_a_lockstep_recording_on_simulated_time_on_request(bus_cfg, tmp_path):
    """--log-time simulated: every frame at its instant of simulated time (one scan per valve
    frame), whatever the wall clock did; and a .log names the bus's real channel."""
    import can
    import numpy as np
    from tools.bench import Scenario, run_bench
    log = tmp_path / "run.log"
    res = run_bench(Scenario(bus=bus_cfg, cycles=1, log_time="simulated"), log_path=str(log))
    frames = list(can.LogReader(str(log)))
    valve = [f for f in frames if f.arbitration_id == dbc.face.frame_id("ValveCommand")]
    t = np.array([f.timestamp for f in valve])
    scans = np.array([dbc.decode_message(f)[1]["ScanCounter"] for f in valve])
    # each valve frame at its scan's instant, whatever the wall clock did (a frame resent while
    # the plant is not answering yet has its scan's counter and instant again; the recorder may
    # miss a frame on a loaded machine: the next one is then two periods on, not one)
    steps = np.diff(scans)
    assert len(valve) > 1000 and np.all(steps >= 0)                  # one cycle: no wrap
    assert np.allclose(t - t[0], (scans - scans[0]) * 1e-3, rtol=0, atol=1e-9)
    assert np.sum(steps > 0) > 1000 and np.mean(steps[steps > 0] == 1) > 0.98
    assert frames[-1].timestamp == pytest.approx(res.report["wire"]["duration_simulated_s"], abs=0.05)
    assert {f.channel for f in frames} == {bus_cfg.channel}
    with pytest.raises(dbc.ParameterError, match="lockstep"):
        Scenario(clock="realtime", log_time="simulated").validate()
