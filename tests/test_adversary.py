"""The bench against someone else on its bus: spoofed commands, a jumping counter, malformed
datagrams, a flood; and a bench that is itself SIGKILLed."""
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import pytest

import dbc
from forge import MALFORMED, Forger, run_flooded
from tools.bench import Scenario, run_bench


@pytest.fixture
def scenario(bus_cfg):
    """A 200 mm stroke: nothing here is about the paper's cylinder, and a cycle takes two thirds
    of the 400 mm one's scans (the flood runs as long as the run)."""
    return Scenario(bus=bus_cfg, timeout=60.0, params={"L": 200.0})


class Spoofer(threading.Thread):
    """Listens on the bench's bus and, once ``ready(net)`` holds, sends ``frame(net)`` once."""

    def __init__(self, cfg, ready, frame, timeout=150.0):
        super().__init__(daemon=True)
        self.cfg, self.ready, self.frame, self.timeout = cfg, ready, frame, timeout
        self.sent = None

    def run(self):
        net = dbc.Network(dbc.open_bus(self.cfg)).start()
        try:
            end = time.monotonic() + self.timeout
            while time.monotonic() < end:
                if self.ready(net):
                    name, signals = self.frame(net)
                    net.send(name, signals)
                    self.sent = (name, signals)
                    self.sent_at = time.monotonic()
                    return
                time.sleep(0.0005)
        finally:
            net.shutdown()


def _impacts(rep):
    """The impacts of the strokes the bench commanded (junk commands in a flood may start one
    more after them, which the report lists as not commanded)."""
    return [s["impact_velocity_m_s"] for s in rep["strokes"] if s["commanded"]]


def _running_for(seconds):
    """ready(): the controller has been in RUN for ``seconds`` (after the bench's repeated commands)."""
    since = []

    def ready(net):
        st = net.latest("ControllerStatus")
        if st is None or st.values["State"] != 1:
            return False
        since.append(time.monotonic()) if not since else None
        return time.monotonic() - since[0] >= seconds
    return ready


@pytest.mark.timing
def test_a_spoofed_stop_ends_the_run_at_once_and_the_report_names_it(scenario):
    sc = replace(scenario, cycles=5)
    spoof = Spoofer(sc.bus, _running_for(0.3),
                    lambda net: ("ControllerCommand", {"Command": 4, "CommandSeq": 9, "Cycles": 0, "PayloadMass": 0.0}))
    spoof.start()
    rep = run_bench(sc).report
    assert spoof.sent is not None, "the spoofer never saw the controller in RUN (nodes slow to come up?)"
    took = time.monotonic() - spoof.sent_at       # from the spoofed frame to the report
    spoof.join(5)
    assert spoof.sent is not None
    assert rep["outcome"] == "controller stopped", rep["explanation"]
    assert "STOP (CommandSeq 9) that the bench did not send" in rep["explanation"]
    # the run ends within seconds (stopping the nodes included), not at the 60 s timeout
    assert took < 10, f"the bench noticed only after {took:.1f} s"
    ff = rep["foreign_frames"]
    stop = [f for f in ff["frames"] if f["kind"] == "command not sent by the bench"]
    assert len(stop) == 1 and stop[0]["what"] == "STOP (CommandSeq 9)"
    assert stop[0]["effect"] == "the controller went from RUN to STOP"


def test_the_bench_own_commands_are_not_foreign(scenario):
    rep = run_bench(replace(scenario, dwell=0.1)).report
    assert rep["outcome"] == "completed", rep["explanation"]
    assert rep["foreign_frames"]["count"] == 0, rep["foreign_frames"]


@pytest.mark.timing
def test_one_spoofed_valve_command_200_ahead_is_ignored_and_lockstep_goes_on_unchanged(scenario):
    sc = replace(scenario, cycles=1, dwell=0.2)
    clean = run_bench(sc).report
    assert clean["outcome"] == "completed", clean["explanation"]

    def ready(net):
        v = net.latest("ValveCommand")
        return v is not None and v.values["ScanCounter"] >= 300

    def frame(net):
        v = dict(net.latest("ValveCommand").values)
        v["ScanCounter"] = (v["ScanCounter"] + 200) & 0xFFFF
        v["ValveY"] = 1 - v["ValveY"]
        return "ValveCommand", v
    spoof = Spoofer(sc.bus, ready, frame)
    spoof.start()
    rep = run_bench(sc).report
    spoof.join(5)
    assert spoof.sent is not None
    assert rep["outcome"] == "completed", rep["explanation"]
    assert _impacts(rep) == _impacts(clean)                 # the plant never acted on it
    ff = rep["foreign_frames"]
    assert ff["by_kind"] == {"out of sequence": 1}, ff
    what = ff["frames"][0]["what"]
    assert what.startswith(f"ScanCounter {spoof.sent[1]['ScanCounter']}, ") and "ahead of the sequence" in what
    # 200 ahead of the frame the spoofer saw; the controller went on meanwhile (17 scans seen on
    # a loaded machine): far ahead still, never more than 200
    assert 100 <= int(what.split(", ")[1].split()[0]) <= 200, what
    assert rep["nodes"]["plant"]["stats"]["out_of_sequence"] == 1
    assert rep["nodes"]["plant"]["stats"]["resyncs"] == 0
    assert "the plant ignored 1 out-of-sequence valve frame" in ff["plant"]


@pytest.mark.timing
def test_malformed_datagrams_during_a_realtime_run_are_counted_everywhere_and_change_nothing(scenario):
    sc = replace(scenario, clock="realtime", dwell=0.2, input_timeout=0.3, watchdog_time=0.05)
    rounds = 3
    sent = []

    def forge_during_the_run():
        net = dbc.Network(dbc.open_bus(sc.bus)).start()
        try:
            if net.wait_for("ValveCommand", lambda r: r.values["Direction"] == 1, 30.0) is None:
                return
            with Forger(sc.bus) as f:
                for _ in range(rounds):
                    for _, d in MALFORMED:
                        f.send(d)
                        sent.append(1)
                        time.sleep(0.003)
        finally:
            net.shutdown()
    th = threading.Thread(target=forge_during_the_run, daemon=True)
    th.start()
    rep = run_bench(sc).report
    th.join(10)
    n = rounds * len(MALFORMED)
    assert len(sent) == n
    # a realtime run on a loaded machine may land a stroke above the impact limit whatever the
    # junk does (the report then says so); what must not change is that it runs and arrives
    assert rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
    assert rep["wire"]["malformed_datagrams"] == n, rep["wire"]
    for node in ("plant", "controller"):
        assert rep["nodes"][node]["network"]["received"].get("malformed", 0) == n, (node, rep["nodes"][node])
    assert all(s["reached"] for s in rep["strokes"]) and len(rep["strokes"]) == 2


def _state(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None


def _children(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


@pytest.mark.timing
@pytest.mark.parametrize("faults,nodes", [("", 2), ("[faults]\ndelay_ms = 1\n", 3)], ids=["two-nodes", "with-relay"])
def test_a_sigkilled_bench_leaves_no_process_behind(bus_cfg, tmp_path, faults, nodes):
    sc = tmp_path / "long.toml"
    sc.write_text("[bench]\ninput_timeout_ms = 3000\nwatchdog_time_ms = 1000\n" + faults)
    p = subprocess.Popen([sys.executable, "-m", "tools", "bench", "--channel", bus_cfg.channel, "--port",
                          str(bus_cfg.port), "--cycles", "50", "--clock", "realtime", "--scenario", str(sc)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    kids, work = [], set()
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end and len(kids) < nodes:
            kids = _children(p.pid)
            time.sleep(0.1)
        assert len(kids) == nodes, f"the bench started {kids}"
        for k in kids:                       # a killed bench cannot remove its work directory: we will
            args = open(f"/proc/{k}/cmdline", "rb").read().split(b"\0")
            if b"--stats" in args:
                work.add(os.path.dirname(args[args.index(b"--stats") + 1].decode()))
        time.sleep(1.5)                      # the nodes are up and running the cycles
        assert all(_state(k) not in (None, "Z") for k in kids)
        p.send_signal(signal.SIGKILL)        # no cleanup code of the bench runs now
        p.wait(10)
        end = time.monotonic() + 5
        while time.monotonic() < end and any(_state(k) not in (None, "Z") for k in kids):
            time.sleep(0.05)
        left = [k for k in kids if _state(k) not in (None, "Z")]
        assert not left, f"still running after the bench was killed: {left}"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for k in kids:                       # never leave one behind, even when the test fails
            if _state(k) not in (None, "Z"):
                os.kill(k, signal.SIGKILL)
        for d in work:
            if os.path.basename(d).startswith("pneumohil-bench-"):
                shutil.rmtree(d, ignore_errors=True)


def test_a_node_whose_parent_died_before_it_started_exits_at_once(tmp_path):
    """The window before PR_SET_PDEATHSIG is armed: the parent PID it was given is checked."""
    code = "import dbc.nodecli, time; dbc.nodecli.die_with_parent(); time.sleep(30)"
    env = dict(os.environ, PNEUMOHIL_PARENT_PID="1")     # not our parent: as if it had died
    r = subprocess.run([sys.executable, "-c", code], env=env, timeout=20, cwd=os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))))
    assert r.returncode == 3


@pytest.mark.timing
def test_fault_relay_scenarios_report_sane_numbers(scenario):
    from tools.relay import Faults
    sc = replace(scenario, clock="realtime", faults=Faults(drop=0.05, seed=3), timeout=20.0, input_timeout=0.3,
                 watchdog_time=0.2)
    rep = run_bench(sc).report
    # a realtime valve frame dropped near the braking start switches a scan late: on a slow
    # minute a stroke may land a little over the limit (0.157 m/s seen), which the report says
    assert rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
    assert len(rep["strokes"]) == 2 and all(s["reached"] for s in rep["strokes"])
    if rep["outcome"] == "completed":
        assert rep["explanation"].startswith("2 strokes arrived")
    else:
        assert "hit the cap at" in rep["explanation"] and all(s["max_impact_m_s"] < 0.3 for s in rep["strokes"])
    assert rep["wire"]["valve_frames_missing"] <= 5
    assert all(s["rebound_mm"] < 100 for s in rep["strokes"])
    kin = rep["nodes"]["plant"]["network"]["sent"]["PlantKinematics"]
    relay = rep["relay"]
    # every plant frame crosses once at most (the echoing relay delivered each ~400 times)
    assert relay["forwarded_to_controller"] <= sum(rep["nodes"]["plant"]["network"]["sent"].values())
    assert relay["echo_ignored_to_controller"] >= 0.95 * relay["forwarded_to_plant"]
    assert rep["wire"]["frames"] < 3 * (kin + rep["nodes"]["controller"]["network"]["sent"]["ValveCommand"])


#: datagrams/s of the flood: what the three receivers (plant, controller, the bench's recorder;
#: each reads the whole bus) and the flooder keep up with on a loaded 2-core machine.  At 10 kHz
#: a slow minute made the sockets overflow and lockstep crawl until the controller gave a scan up
#: after 2 s (INPUT_TIMEOUT, in CI): the capacity of the machine, which
#: benchmarks/bench_flood.py measures at 2, 5 and 10 kHz side by side
FLOOD_RATE = 3000


@pytest.mark.timing
@pytest.mark.slow
def test_a_flood_of_junk_and_malformed_datagrams_leaves_the_lockstep_impacts_unchanged(scenario, tmp_path):
    # the claim is about the data (the same impacts), not the wall clock: the dead-peer guards
    # are a second here
    sc = replace(scenario, cycles=1, dwell=0.2, timeout=120.0, input_timeout=1.0, watchdog_time=1.0)
    clean = run_bench(sc).report
    assert clean["outcome"] == "completed", clean["explanation"]
    rep, took, rate = run_flooded(sc, FLOOD_RATE, seconds=100, max_datagrams=1_000_000)
    assert rate >= 0.9 * FLOOD_RATE, f"the flooder managed only {rate:.0f} datagrams/s"
    assert rep["outcome"] == "completed", rep["explanation"]
    assert _impacts(rep) == _impacts(clean)
    w = rep["wire"]
    flooded = w["malformed_datagrams"] + w["unknown"] + w["malformed"]
    assert flooded >= 1000 * took, (flooded, took)   # the recorder heard the flood all along
    assert w["malformed_datagrams"] > 0 and w["unknown"] > 0 and w["malformed"] > 0
    for node in ("plant", "controller"):
        rx = rep["nodes"][node]["network"]["received"]
        assert rx.get("malformed", 0) > 0 and rx.get("unknown", 0) > 0
    print(f"flood {rate:.0f}/s; the run took {took:.1f} s; impacts {_impacts(rep)} (clean {_impacts(clean)}); "
          f"{flooded} junk datagrams recorded ({flooded / took:.0f}/s); valve frames missing {w['valve_frames_missing']}")


def test_a_bench_that_fails_to_start_leaves_no_work_directory(bus_cfg, monkeypatch):
    import tempfile
    import tools.bench as bench
    made = []
    real_mkdtemp, real_cmd = tempfile.mkdtemp, bench.node_command

    def mkdtemp(*a, **k):
        made.append(real_mkdtemp(*a, **k))
        return made[-1]
    monkeypatch.setattr(bench.tempfile, "mkdtemp", mkdtemp)
    monkeypatch.setattr(bench, "node_command", lambda module, *args: real_cmd(module, *args, "--param", "m=-1")
                        if module == "plant" else real_cmd(module, *args))
    with pytest.raises(dbc.BenchError, match="plant node exited"):
        run_bench(Scenario(bus=bus_cfg, timeout=30))
    assert made and not os.path.exists(made[0])
