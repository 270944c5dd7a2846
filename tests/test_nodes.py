"""Scan-cycle timing and the nodes on a real bus: real processes, one private bus per test.

The bounds hold on a loaded 2-core machine and still fail on a broken engine: a relative-sleep
scan loop drifts by the sleep overshoot every scan (tens of ms over these runs), a missing
watchdog or input timeout never faults, a slow loop reacts late by whole periods.
"""
import json
import math
import time

import pytest

from conftest import bus_args, realtime_envelope
from firmware_sim import FaultCode, State
from plant import CylinderParams, SampledController, simulate_stroke
from tools.processes import NodeProcess, node_command

#: wall-clock bounds (scan periods, timeouts, reaction): these tests run with no other beside them
pytestmark = pytest.mark.timing

KIN = {"Velocity": 0.0, "EndRetracted": 0, "EndExtended": 0}
_seq = iter(range(10 ** 9))


def kin(position_mm):
    """A kinematics frame whose alive counter moves, as a live plant's does."""
    return {**KIN, "Position": position_mm, "Seq": next(_seq) & 0xFF}


def firmware(cfg, *args):
    return NodeProcess(node_command("firmware_sim", *bus_args(cfg), *args), "firmware")


def plant(cfg, *args):
    return NodeProcess(node_command("plant", *bus_args(cfg), *args), "plant")


def valve_frames(rec):
    return rec.of("ValveCommand")


def feed(rec, seconds, position_mm=200.0, up_timeout=60.0, since=-math.inf):
    """Send kinematics frames every 2 ms from before the controller's first scan (a node on a slow
    machine takes seconds to come up: a feeder started with it may be over before it scans) until
    it has scanned (a valve frame after ``since``) for `seconds`; returns the send times of those
    `seconds` (at least two)."""
    sends, end = [], None
    give_up = time.monotonic() + up_timeout
    while end is None or time.monotonic() < end or len(sends) < 2:
        rec.send("PlantKinematics", kin(position_mm))
        now = time.monotonic()
        if end is None:
            if any(r.timestamp >= since for r in rec.of("ValveCommand")):
                end = now + seconds
            elif now > give_up:
                raise AssertionError(f"the controller sent no ValveCommand within {up_timeout:g} s")
        else:
            sends.append(now)
        time.sleep(0.002)
    return sends


def early_trip(rec, sends, until, gap):
    """Why a trial's controller may have faulted before ``until`` for a reason of the machine,
    not the controller: the feeder stalled for ``gap``, or a FAULT frame came before ``until``
    (None: neither)."""
    worst = max(b - a for a, b in zip(sends, sends[1:]))
    if worst > gap:
        return f"the feeder stalled for {worst * 1e3:.1f} ms"
    early = [r for r in valve_frames(rec) if r.values["CtrlState"] == State.FAULT and r.timestamp < until]
    if early:
        return f"FAULT at scan {early[0].values['ScanCounter']}, {(until - early[0].timestamp) * 1e3:.0f} ms early"
    return None


# the default wait (sleep, then a short spin, a receive thread) and --busy-wait (no sleep, the
# bus read between scans in the scan thread) must both keep time and react
WAITS = pytest.mark.parametrize("wait", [(), ("--busy-wait",)], ids=["sleep", "busy-wait"])


@WAITS
def test_n_scans_take_n_periods_without_drift(bus_cfg, recorder, tmp_path, wait):
    T, n = 5e-3, 400
    stats = tmp_path / "fw.json"
    with firmware(bus_cfg, "--scan-period", "5", "--max-scans", str(n), "--stats", stats, *wait) as fw:
        assert fw.wait(30) == 0, fw.stderr
    time.sleep(0.1)
    skipped = json.loads(stats.read_text())["stats"]["skipped_deadlines"]
    fr = [r for r in valve_frames(recorder) if r.values["ScanCounter"] < n]
    assert len(fr) >= 0.9 * n, "frames lost on a quiet host bus"
    # offsets of arrival against the ideal grid; the least delayed frames of each end of the
    # run see the grid best (the receiving thread may be late on a loaded machine)
    off = [r.timestamp - r.values["ScanCounter"] * T for r in fr]
    start = min(off[:40])
    end = min(off[-40:]) - skipped * T   # skipped deadlines (overrun policy) move the grid on
    assert abs(end - start) < 3 * T, f"drift {(end - start) * 1e3:.2f} ms over {n} scans"


def test_slow_program_overruns_then_trips_the_watchdog_and_the_wire_shows_it(bus_cfg, recorder, tmp_path):
    stats = tmp_path / "fw.json"
    with firmware(bus_cfg, "--scan-period", "2", "--extra-program-time", "3", "--watchdog-sensitivity", "4",
                  "--watchdog-time", "2",
                  "--input-timeout", "10000", "--start", "extend", "--max-scans", "40", "--stats", stats) as fw:
        assert fw.wait(30) == 1, fw.stderr          # it ended in FAULT: the run did not go through
    time.sleep(0.1)
    rep = json.loads(stats.read_text())
    assert rep["state"] == "FAULT" and rep["fault"] == "WATCHDOG"
    assert rep["stats"]["overruns"] >= 4
    fr = valve_frames(recorder)
    first = next(r for r in fr if r.values["CtrlState"] == State.FAULT)
    # tripped on the 4th consecutive overrun (scan 3), not before, not much later
    assert 3 <= first.values["ScanCounter"] <= 4
    assert all(r.values["ValveY"] == 0 for r in fr if r.values["CtrlState"] == State.FAULT)
    assert all(r.values["CtrlState"] == State.RUN for r in fr if r.values["ScanCounter"] < 3)
    st = recorder.wait("ControllerStatus", lambda r: r.values["State"] == State.FAULT, 2.0)
    assert st is not None and st.values["FaultCode"] == FaultCode.WATCHDOG


@WAITS
def test_silenced_plant_trips_the_input_timeout_within_timeout_plus_a_scan(bus_cfg, recorder, wait):
    T, timeout = 2e-3, 20e-3
    for attempt in range(3):
        recorder.clear()                       # each trial judged on its own controller's frames
        t_trial = time.monotonic()
        with firmware(bus_cfg, "--scan-period", "2", "--input-timeout", "20", "--start", "extend", "--duration", "3",
                      *wait):
            sends = feed(recorder, 0.6, since=t_trial)
            last = sends[-1]
            first = recorder.wait("ValveCommand", lambda r: r.values["CtrlState"] == State.FAULT
                                  and r.timestamp > sends[0], 2.0)
            assert first is not None
            # a feeder that itself stalled for the timeout (a sleep on a loaded VM can overshoot
            # by tens of ms), or a node whose receive thread came up later than that after its job
            # went to RUN, rightly trips the controller early: that trial proves nothing
            early = early_trip(recorder, sends, last, timeout - T)
            if early and attempt < 2:
                continue
            assert not early, f"in every attempt: {early}"
            before = [r for r in valve_frames(recorder) if sends[0] + 0.1 < r.timestamp < last]
            assert before and all(r.values["CtrlState"] == State.RUN for r in before[-50:])
            dt = first.timestamp - last
            # slack for scheduler stalls of a loaded 2-core VM (up to ~80 ms seen in a full run); a
            # controller without the timeout never faults, one that checks once a second is far later
            assert timeout - T <= dt <= timeout + T + 100e-3, f"input timeout after {dt * 1e3:.1f} ms"
            assert first.values["ValveY"] == 0
            st = recorder.wait("ControllerStatus", lambda r: r.values["FaultCode"] == FaultCode.INPUT_TIMEOUT, 2.0)
            assert st is not None
            break


@WAITS
def test_valve_reacts_to_a_sensor_change_within_one_scan_plus_transport(bus_cfg, recorder, wait):
    T = 5e-3
    with firmware(bus_cfg, "--scan-period", "5", "--input-timeout", "1000", "--start", "extend", "--duration", "4",
                  *wait):
        feed(recorder, 0.3, 300.0)
        assert recorder.wait("ValveCommand", lambda r: r.values["ValveY"] == 0 and r.values["CtrlState"] == 1, 2)
        delays = []
        for trial in range(5):
            t0 = time.monotonic()
            recorder.send("PlantKinematics", kin(360.0))
            r = recorder.wait("ValveCommand", lambda r: r.timestamp > t0 and r.values["ValveY"] == 1, 2.0)
            assert r is not None
            delays.append(r.timestamp - t0)
            recorder.send("PlantKinematics", kin(300.0))
            time.sleep(0.03)
        delays.sort()
        assert delays[2] <= T + 10e-3, f"median reaction {delays[2] * 1e3:.1f} ms"
        assert delays[-1] <= T + 25e-3


@pytest.mark.parametrize("spin", ["0", "1000"], ids=["blocking-recv", "poll-spin"])
def test_lockstep_extend_stroke_over_the_bus_equals_the_sampled_simulation(bus_cfg, tmp_path, spin):
    ps, fs = tmp_path / "plant.json", tmp_path / "fw.json"
    with plant(bus_cfg, "--clock", "lockstep", "--scan-period", "1", "--duration", "60", "--stats", ps,
               "--poll-spin", spin) as pl:
        with firmware(bus_cfg, "--clock", "lockstep", "--scan-period", "1", "--start", "extend",
                      "--max-scans", "1700", "--stats", fs, "--poll-spin", spin) as fw:
            assert fw.wait(60) == 0, fw.stderr
        pl.stop()
    prep, frep = json.loads(ps.read_text()), json.loads(fs.read_text())
    ref = simulate_stroke(CylinderParams(), 0.355, 0.385,
                          controller=SampledController(1e-3, position_resolution=1e-5), record=False)
    assert frep["strokes_done"] == 1 and frep["state"] == "RUN"
    first = next(i for i in prep["impact_log"] if i["stop"] == "extended")
    # same instants, same decisions from the same 0.01 mm position: the same stroke
    assert first["velocity"] == pytest.approx(ref.final_velocity, abs=1e-9)
    assert first["t"] == pytest.approx(ref.stroke_time, abs=1e-9)
    assert prep["stats"]["steps"] == 1700


def test_lockstep_does_not_stall_or_step_twice_on_lost_and_repeated_frames(bus_cfg, recorder, tmp_path):
    """The test injects duplicates of the valve frame; the plant must answer without stepping.
    Each counter is repeated once: the recorder's newest frame can lag the controller by a scan,
    and the same old counter sent three times in a row is what a restarted controller waiting
    for its answer sends (RESYNC_REPEATS: the plant then resyncs to it, by design; CI saw 401
    steps when the injector repeated a lagging frame every 5 ms)."""
    ps, fs = tmp_path / "plant.json", tmp_path / "fw.json"
    with plant(bus_cfg, "--clock", "lockstep", "--scan-period", "1", "--duration", "60", "--stats", ps) as pl:
        with firmware(bus_cfg, "--clock", "lockstep", "--scan-period", "1", "--start", "extend",
                      "--max-scans", "400", "--stats", fs) as fw:
            sent, last = 0, None
            while fw.alive() and sent < 30:
                vc = recorder.of("ValveCommand")
                if vc and vc[-1].values["ScanCounter"] != last:
                    last = vc[-1].values["ScanCounter"]
                    recorder.send("ValveCommand", vc[-1].values)   # a repeated frame
                    sent += 1
                time.sleep(0.005)
            assert fw.wait(60) == 0, fw.stderr
        pl.stop()
    prep = json.loads(ps.read_text())
    assert prep["stats"]["steps"] == 400          # never stepped twice
    assert prep["stats"]["duplicates"] >= 1       # and counted what it recovered from


def test_running_nodes_count_malformed_and_unknown_frames_and_keep_going(bus_cfg, recorder, tmp_path):
    import random
    import can
    import dbc
    rng = random.Random(7)
    ps, fs = tmp_path / "plant.json", tmp_path / "fw.json"
    ids = [m.frame_id for m in dbc.database().messages]
    with plant(bus_cfg, "--duration", "20", "--stats", ps) as pl, \
            firmware(bus_cfg, "--scan-period", "2", "--duration", "20", "--stats", fs) as fw:
        assert recorder.wait("PlantKinematics", timeout=10) and recorder.wait("ValveCommand", timeout=10)
        bus = recorder.net.bus
        sent_bad = 0
        for i in range(120):
            if i % 3 == 0:
                f = can.Message(arbitration_id=rng.choice([0x123, 0x7DF, 0x555]), data=bytes(rng.randrange(9)),
                                is_extended_id=False)
            else:   # one of ours with a wrong length
                mid = rng.choice(ids)
                n = dbc.message(mid).length
                f = can.Message(arbitration_id=mid, data=bytes((n + 1 + rng.randrange(3)) % 9 or 1),
                                is_extended_id=False)
                if len(f.data) == n:
                    continue
            bus.send(f)
            sent_bad += 1
            time.sleep(0.003)
        time.sleep(0.2)
        assert pl.alive() and fw.alive()
        pl.stop()
        fw.stop()
    for path in (ps, fs):
        rx = json.loads(path.read_text())["network"]["received"]
        assert rx.get("malformed", 0) + rx.get("unknown", 0) == sent_bad, (path.name, rx)


def test_short_realtime_run_arrives_like_the_sampled_simulation(bus_cfg, recorder, tmp_path):
    ps = tmp_path / "plant.json"
    with plant(bus_cfg, "--duration", "30", "--stats", ps) as pl:
        assert recorder.wait("PlantKinematics", timeout=20)   # the plant is up before the stroke starts
        # a generous input timeout: this test is about the stroke, not about a loaded machine's
        # scheduling (the input timeout has its own test above)
        with firmware(bus_cfg, "--scan-period", "1", "--start", "extend", "--duration", "2.2",
                      "--input-timeout", "300", "--watchdog-time", "50") as fw:
            assert fw.wait(30) == 0, fw.stderr
        pl.stop()
    rep = json.loads(ps.read_text())
    ext = [i for i in rep["impact_log"] if i["stop"] == "extended"]
    assert ext, rep
    lo, hi = realtime_envelope()
    assert lo <= ext[0]["velocity"] <= hi


FROZEN_FOR = 1.5     # s the frozen frame is sent for, unless the controller trips first


def test_a_frozen_alive_counter_trips_the_input_timeout_like_silence(bus_cfg, recorder):
    T, timeout = 2e-3, 20e-3
    for attempt in range(3):
        recorder.clear()                            # each trial judged on its own controller's frames
        t_trial = time.monotonic()
        with firmware(bus_cfg, "--scan-period", "2", "--input-timeout", "20", "--start", "extend", "--duration", "5"):
            sends = feed(recorder, 0.2, since=t_trial)   # fresh frames while the controller scans
            stuck = kin(200.0)
            t_freeze = time.monotonic()
            end = t_freeze + FROZEN_FOR

            def faulted(r):
                return r.values["CtrlState"] == State.FAULT and r.timestamp > t_trial

            while time.monotonic() < end and not any(faulted(r) for r in valve_frames(recorder)):
                recorder.send("PlantKinematics", stuck)   # the same frame again and again
                time.sleep(0.002)
            first = recorder.wait("ValveCommand", faulted, 2.0)
            assert first is not None
            # a feeder stalled for the timeout before the freeze, or a node slow to receive after
            # its job went to RUN, rightly tripped it early (see the silenced-plant test)
            early = early_trip(recorder, sends + [t_freeze], t_freeze, timeout - T)
            if early and attempt < 2:
                continue
            assert not early, f"in every attempt: {early}"
            # not before the input timeout has run since the counter froze (the frames kept coming:
            # only the frozen counter can have tripped it), and while the frozen frames still came:
            # a controller that saw only silence trips no sooner than FROZEN_FOR + timeout after the
            # freeze; the slack between is for a loaded machine (CI saw one trip 203 ms after it)
            assert first.timestamp - t_freeze >= timeout - T
            assert first.timestamp - t_freeze <= FROZEN_FOR - 0.5, "tripped by the silence after the freeze"
            break
