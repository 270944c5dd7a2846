"""pneumohil bench: lockstep and realtime runs against the simulator, recording, faults."""
import json
import os
import subprocess
import sys
from dataclasses import replace

import can
import pytest

import dbc
from conftest import realtime_envelope

from tools.bench import BenchError, Scenario, load_scenario, run_bench
from tools.cli import main
from tools.relay import Faults


@pytest.fixture
def scenario(bus_cfg):
    return Scenario(bus=bus_cfg, timeout=60.0)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes only once reaped; Popen.wait reaped it
    return True


def _all_gone(rep):
    return not any(_alive(p["pid"]) for p in rep["processes"].values())


@pytest.mark.timing
@pytest.mark.parametrize("busy", [False, True], ids=["sleep", "busy-wait"])
def test_short_realtime_bench(scenario, busy):
    # the paper's baseline (it hits hard, so the impact limit is lifted: this is about timing)
    sc = replace(scenario, clock="realtime", cycles=1, dwell=0.2, input_timeout=0.3, watchdog_time=0.05,
                 busy_wait=busy, extend=(0.355, 0.385), retract=(0.045, 0.015), max_impact=10.0)
    rep = run_bench(sc).report
    assert rep["outcome"] == "completed", rep["explanation"]
    ext = rep["strokes"][0]
    lo, hi = realtime_envelope()
    assert lo <= ext["impact_velocity_m_s"] <= hi
    assert ext["reaction_latency_ms"] < 1.0 + 10.0
    assert rep["scan"]["valve_interval_ms"]["p50"] == pytest.approx(1.0, abs=0.1)
    assert _all_gone(rep)


def _names_in_log(path):
    """The DBC messages python-can's reader finds in a recording."""
    seen = set()
    for msg in can.LogReader(str(path)):
        try:
            seen.add(dbc.decode_message(msg)[0])
        except dbc.DecodeError:
            pass
    return seen


def test_asc_recording_is_read_back(scenario, tmp_path):
    log = tmp_path / "run.asc"
    rep = run_bench(replace(scenario, cycles=1, dwell=0.1), log_path=str(log)).report
    assert rep["outcome"] == "completed"
    assert {"ValveCommand", "PlantKinematics", "PlantStatus", "ControllerStatus"} <= _names_in_log(log)


def test_recorded_log_is_read_by_python_can_and_cantools(scenario, tmp_path):
    log = tmp_path / "run.log"
    rep = run_bench(replace(scenario, cycles=1, dwell=0.1), log_path=str(log)).report
    assert rep["outcome"] == "completed"
    names = {m.name for m in dbc.database().messages}
    assert _names_in_log(log) == names
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", dbc.DBC_PATH], stdin=open(log),
                         capture_output=True, text=True, timeout=120).stdout
    for n in names:
        assert f"{n}(" in out, n


@pytest.mark.parametrize("faults,expect", [
    (Faults(kill_plant_at=0.3), "INPUT_TIMEOUT"),
    (Faults(kill_controller_at=0.3), "controller process ended"),
    (Faults(freeze_counter_at=0.3), "INPUT_TIMEOUT"),
    (Faults(drop=0.05, seed=3), "arrives"),
    (Faults(delay=0.002), "arrives"),
    (Faults(corrupt=0.02, seed=5), None),
])
@pytest.mark.timing
def test_fault_scenarios_end_in_an_explained_report(scenario, faults, expect):
    # the relay is a third process that sleeps; on a loaded 2-core VM a sleep can overshoot by
    # tens of ms, so a 50 ms input timeout would trip on a healthy but delayed wire now and then.
    # 300 ms still trips within a second on a dead plant or a frozen counter.
    sc = replace(scenario, clock="realtime", faults=faults, timeout=20.0, input_timeout=0.3, watchdog_time=0.2)
    rep = run_bench(sc).report
    assert rep["explanation"]
    if expect == "arrives":
        # every stroke arrives; a wire 2 ms late each way (or resending lost frames) switches the
        # valve later than the coordinates were made for, so a stroke may land above the impact
        # limit, which the report must then say (exit status 3), naming the stroke
        assert rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
        assert all(r["reached"] for r in rep["strokes"] if r["commanded"])
        if rep["outcome"] != "completed":
            assert "hit the cap at" in rep["explanation"] and "stroke " in rep["explanation"]
    elif expect == "INPUT_TIMEOUT":
        assert rep["outcome"] == "controller FAULT"
        assert rep["scan"]["fault_seen"] == "INPUT_TIMEOUT"
        assert "input timeout" in rep["explanation"]
    elif expect:
        assert rep["outcome"] == expect
    else:
        # a flipped bit in a valve or position frame may make a stroke hit harder: a report too
        assert rep["outcome"] in ("completed", "controller FAULT", "impact limit exceeded")
        assert rep["relay"].get("corrupted_to_controller", 0) + rep["relay"].get("corrupted_to_plant", 0) > 0
    if faults.drop:
        assert rep["relay"]["dropped_to_plant"] + rep["relay"]["dropped_to_controller"] > 0
    assert _all_gone(rep)


def test_lockstep_survives_a_lossy_wire_and_counts_the_recovery(scenario):
    sc = replace(scenario, faults=Faults(drop=0.02, seed=11), timeout=60.0)
    rep = run_bench(sc).report
    assert rep["outcome"] == "completed", rep["explanation"]
    assert rep["wire"]["valve_frames_repeated"] > 0          # resends after lost frames
    assert _all_gone(rep)


@pytest.mark.parametrize("period", [1e-3, 0.5e-3], ids=["1ms", "0.5ms"])
def test_the_last_strokes_air_is_to_the_settle_after_its_arrival_however_long_the_run_went_on(scenario, period):
    """The last stroke has no next stroke to end its air window: it ends the settle after the
    arrival, in the plant's steps, not at the last frame of the run (the bench's stop takes a few
    scans more or less run to run; the last stroke's air differed by up to 8e-7 kg between two
    lockstep runs, DBC and CANopen, and a CI run failed on it).  Read at 0.3 s, where the chamber
    still fills (6e-6 kg a step), from the same recording cut short at three places after it; at
    a 0.5 ms scan too (a kinematics frame a step: the settle counted in steps, not milliseconds)."""
    from tools.report import analyse
    res = run_bench(replace(scenario, cycles=1, period=period, bitrate=1_000_000))
    assert res.report["outcome"] == "completed", res.report["explanation"]
    kin = dbc.face.frame_id("PlantKinematics")
    ends = [i for i, m in enumerate(res.frames) if m.arbitration_id == kin]
    assert len(ends) > 2000
    # (and at the arrival itself, before the first PlantAir frame after it)
    for settle in (0.0, 0.3):
        at = replace(res.scenario, settle=settle)
        full = analyse(res.frames, at)["strokes"][-1]["air_supply_kg"]
        for cut in (ends[-1], ends[-60], ends[-150]):       # the run went on for 0.5 s after the arrival
            assert analyse(res.frames[:cut], at)["strokes"][-1]["air_supply_kg"] == full, (settle, cut)
    # at the run's settle (0.5 s) more: the filling went on; and a settle longer than the run
    # recorded: to the run's end, which a shorter recording moves
    assert res.report["strokes"][-1]["air_supply_kg"] > full + 1e-6
    longer = replace(res.scenario, settle=5.0)
    tail = [analyse(res.frames[:cut], longer)["strokes"][-1]["air_supply_kg"] for cut in (ends[-1], ends[-150])]
    assert tail[0] > tail[1]


def test_bad_scenarios_are_refused_before_anything_starts(tmp_path, bus_cfg):
    with pytest.raises(ValueError, match="cycles"):
        run_bench(Scenario(bus=bus_cfg, cycles=0))
    p = tmp_path / "s.toml"
    p.write_text("[faults]\ndrop = 1.5\n")
    with pytest.raises(ValueError, match="faults.drop"):
        load_scenario(str(p)).validate()
    p.write_text("[bench]\nscan_period = 1\n")
    with pytest.raises(ValueError, match="unknown \\[bench\\] key"):
        load_scenario(str(p))
    with pytest.raises(ValueError, match="busy_wait is for the realtime clock"):
        run_bench(Scenario(bus=bus_cfg, busy_wait=True))
    p.write_text("[bench]\nbusy_wait = 1\n")
    with pytest.raises(ValueError, match="busy_wait must be true or false"):
        load_scenario(str(p))


def test_scenario_file_round_trip(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[bench]\nclock = "realtime"\nscan_period_ms = 2\ncycles = 3\nextend = [360, 384]\n'
                 'busy_wait = true\npoll_spin_us = 250\n'
                 '[params]\nm = 200\n[faults]\ndelay_ms = 1.5\nkill_plant_at_s = 2\n')
    sc = load_scenario(str(p))
    assert sc.busy_wait is True and sc.poll_spin == pytest.approx(250e-6)
    assert sc.clock == "realtime" and sc.period == pytest.approx(2e-3) and sc.cycles == 3
    assert sc.extend == pytest.approx((0.360, 0.384)) and sc.params == {"m": 200}
    assert sc.faults.delay == pytest.approx(1.5e-3) and sc.faults.kill_plant_at == 2.0


def test_cli_bench_prints_the_report_and_writes_json_and_plot(bus_cfg, tmp_path, capsys):
    png = tmp_path / "b.png"
    rc = main(["bench", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port), "--json", "--plot", str(png),
               "--dwell", "100"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 0 and rep["outcome"] == "completed"
    assert png.stat().st_size > 10_000


def _children(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    out.append(int(d))
            except OSError:
                pass
    return out


@pytest.mark.timing
def test_ctrl_c_leaves_no_node_behind(bus_cfg, tmp_path):
    import signal
    import time
    # generous timeouts: a scheduler stall of the loaded VM must not end the run (in FAULT)
    # before the interrupt arrives; this test is about the interrupt
    sc = tmp_path / "long.toml"
    sc.write_text("[bench]\ninput_timeout_ms = 3000\nwatchdog_time_ms = 1000\n")
    p = subprocess.Popen([sys.executable, "-m", "tools", "bench", "--channel", bus_cfg.channel, "--port",
                          str(bus_cfg.port), "--cycles", "50", "--clock", "realtime", "--scenario", str(sc)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        kids = []
        end = time.monotonic() + 20
        while time.monotonic() < end and len(kids) < 2:
            kids = _children(p.pid)
            time.sleep(0.1)
        assert len(kids) == 2, "the bench did not start its two nodes"
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 130 and "interrupted" in err, err[-2000:]
        time.sleep(0.2)
        assert not [k for k in kids if os.path.exists(f"/proc/{k}") and
                    open(f"/proc/{k}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture
def started(monkeypatch):
    """The PIDs of the node processes the bench starts (NodeProcess.start watched), and a check
    that none of them is left running (a zombie is reaped by nobody but is no orphan)."""
    import tools.bench as bench
    pids = []
    orig_start = bench.NodeProcess.start

    def spy(self):
        r = orig_start(self)
        pids.append(self.pid)
        return r
    monkeypatch.setattr(bench.NodeProcess, "start", spy)
    return pids


def _none_running(pids) -> bool:
    return not any(os.path.exists(f"/proc/{p}") and open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
                   for p in pids)


def test_a_node_that_cannot_start_gives_a_clear_error_and_no_orphan(bus_cfg, monkeypatch, started):
    import tools.bench as bench
    real = bench.node_command

    def broken(module, *args):
        if module == "plant":   # a plant that dies at start-up: a bad parameter
            return real(module, *args, "--param", "m=-1")
        return real(module, *args)
    monkeypatch.setattr(bench, "node_command", broken)
    with pytest.raises(BenchError, match="plant node exited with status 2 before it came up: error: m must be > 0"):
        run_bench(Scenario(bus=bus_cfg, timeout=30))
    assert started and _none_running(started)


def test_the_bring_up_is_bounded_by_the_runs_timeout_and_stops_the_silent_nodes(bus_cfg, monkeypatch, started):
    """Nodes that start but never speak on the bus: the bench gives up within its --timeout (was:
    30 s whatever the timeout), names the timeout, and stops both processes."""
    import sys
    import time
    import tools.bench as bench

    def silent(module, *args):
        return [sys.executable, "-c", "import time; time.sleep(120)"]
    monkeypatch.setattr(bench, "node_command", silent)
    t0 = time.monotonic()
    with pytest.raises(BenchError, match=r"no frames from the plant and the controller within 2(\.\d+)? s "
                                         r"\(the run's --timeout\): check the bus options"):
        run_bench(Scenario(bus=bus_cfg, timeout=2.5))
    assert time.monotonic() - t0 < 20.0                 # not the 30 s of the bring-up's own limit
    assert len(started) == 2
    time.sleep(0.2)
    assert _none_running(started)


def test_the_live_counter_takes_no_single_flipped_end_bit_for_an_arrival():
    """A run ends 'completed' when the live counter has seen every stroke arrive: one corrupted
    kinematics frame whose end bit is set mid-stroke is no arrival (the run would end early)."""
    from tools.bench import _Tap
    tap = _Tap()

    def kin(x, ext=0, ret=0):
        tap.on_message_received(dbc.make_message("PlantKinematics", {"Position": x, "Velocity": 0.5, "EndRetracted": ret,
                                                                     "EndExtended": ext, "Seq": 0}))

    def valve(direction):
        tap.on_message_received(dbc.make_message("ValveCommand", {"ValveY": 0, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "Direction": direction,
                                                                  "Phase": 0, "CtrlState": 1, "Lockstep": 1,
                                                                  "EdgeOffset": 0, "ScanCounter": 0}))
    valve(1)
    kin(10.0, ret=1)
    kin(100.0)
    kin(110.0, ext=1)            # one flipped bit
    kin(120.0)
    assert tap.strokes_done == 0
    kin(390.0, ext=1)
    assert tap.strokes_done == 0
    kin(390.0, ext=1)            # held: the arrival
    kin(390.0, ext=1)
    assert tap.strokes_done == 1
    valve(2)                     # retract; no dwell: one frame at the cap, then the turn
    kin(300.0)
    kin(10.0, ret=1)
    valve(1)
    assert tap.strokes_done == 2
