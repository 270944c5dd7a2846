"""The bench against someone else on its bus: spoofed commands, a jumping counter, malformed
datagrams, a flood; and a bench that is itself SIGKILLed."""
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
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


# -- the files the project reads and writes, empty strings, the secret (issue 25) -------------
def _limit_memory():
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))   # /dev/zero read whole ends here


def _cli(*argv, timeout=60.0):
    """``pneumohil ARGV`` in a process of its own, bounded: a command that hangs (a FIFO opened
    for reading blocks until a writer comes) is killed by subprocess.run at ``timeout`` and the
    test fails; nothing is left behind."""
    env = {k: v for k, v in os.environ.items() if k != "PNEUMOHIL_SECRET"}
    try:
        p = subprocess.run([sys.executable, "-m", "tools", *argv], capture_output=True, text=True,
                           timeout=timeout, env=env, stdin=subprocess.DEVNULL, preexec_fn=_limit_memory)
    except subprocess.TimeoutExpired:
        pytest.fail(f"pneumohil {' '.join(argv)} did not return within {timeout:g} s")
    return p.returncode, p.stdout, p.stderr


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "fifo"
    os.mkfifo(path)
    return str(path)


FIFO_INPUTS = [
    ("firmware", "--coords", "{f}", "--max-scans", "1"),
    ("firmware", "--bus-config", "{f}", "--max-scans", "1"),
    ("firmware", "--secret-file", "{f}", "--max-scans", "1"),
    ("flash", "{f}", "--dev-secret"),
    ("flash", "{good}", "--secret-file", "{f}"),
    ("table", "generate", "--uncertainty", "{f}", "--stroke", "400", "--mass", "200", "--pressure", "0.6",
     "--out", "{tmp}/t"),
    ("bench", "--scenario", "{f}"),
    ("simulate", "--config", "{f}"),
    ("table", "show", "{f}"),
]


@pytest.mark.parametrize("argv", FIFO_INPUTS, ids=lambda a: " ".join(a[:3]))
def test_a_fifo_given_as_any_input_is_refused_by_name_at_once(argv, fifo, tmp_path, bus_cfg):
    good = tmp_path / "good.bin"
    good.write_bytes(b"\0" * 64)
    args = [a.format(f=fifo, tmp=tmp_path, good=good) for a in argv]
    if args[0] in ("firmware", "flash", "bench"):
        args += ["--channel", bus_cfg.channel, "--port", str(bus_cfg.port)]
    rc, _, err = _cli(*args, timeout=45.0)
    assert rc == 2 and err.startswith("error: ") and "a FIFO, not a regular file" in err and fifo in err, err


@pytest.mark.parametrize("argv", [("table", "show", "/dev/zero"), ("simulate", "--config", "/dev/urandom"),
                                  ("table", "install", "/dev/zero", "--flash", "{tmp}/flash"),
                                  ("bench", "--scenario", "/dev/zero")], ids=lambda a: " ".join(a[:3]))
def test_a_device_given_as_an_input_is_refused_and_never_read(argv, tmp_path):
    rc, _, err = _cli(*[a.format(tmp=tmp_path) for a in argv], timeout=45.0)
    assert rc == 2 and "a character device, not a regular file" in err, err


def test_an_input_over_its_size_limit_is_refused_without_reading_it(tmp_path):
    from dbc.options import MAX_TEXT_BYTES, check_input, load_toml, read_input
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(MAX_TEXT_BYTES + 1)          # sparse: nothing is written, and nothing read
    with pytest.raises(dbc.ParameterError, match=r"--scenario .*big.toml: is 1048577 bytes, more than the 1048576"):
        load_toml(str(big), "--scenario")
    with pytest.raises(dbc.ParameterError, match="more than the 10 allowed"):
        read_input(str(big), "x", 10)
    assert check_input(str(big), "table") == str(big)   # an image may be larger than a text (16 MiB)
    with pytest.raises(dbc.ParameterError, match="empty path"):
        check_input("", "table")


def test_a_binary_uncertainty_set_is_refused_naming_the_file(tmp_path):
    from tools.robust import load_uncertainty
    f = tmp_path / "set.toml"
    f.write_bytes(b"pressure = [\xff\xfe]\n")
    with pytest.raises(dbc.ParameterError, match=r"--uncertainty .*set.toml: not valid TOML: not utf-8 text"):
        load_uncertainty(str(f))


def test_a_learned_record_slot_that_is_a_symlink_is_never_written_through(tmp_path):
    from dbc.errors import FlashError
    from firmware_sim.learning import LearnedStore
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    d = tmp_path / "learned"
    store = LearnedStore(str(d))
    os.symlink(victim, store.path("a"))
    with pytest.raises(FlashError, match="symbolic link"):
        store.save({})
    assert victim.read_text() == "precious\n"
    assert store.load() == {} and "learned record slot a" in store.errors["a"]   # nor read through


def test_a_flash_bank_that_is_a_symlink_is_never_written_through(tmp_path):
    from dbc.errors import FlashError
    from firmware_sim.flash import FlashBanks
    from firmware_sim.table import pack
    from test_acceptance import good_table
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    banks = FlashBanks(str(tmp_path / "flash"))
    os.symlink(victim, banks.path("a"))
    with pytest.raises(FlashError, match="symbolic link"):
        banks.install(pack(good_table(seq=1)))
    assert victim.read_text() == "precious\n"
    assert "symbolic link" in FlashBanks(str(tmp_path / "flash")).boot_errors["a"]


@pytest.mark.parametrize("where", ["file", "under a file", "/proc", "unwritable"])
def test_every_learned_dir_refusal_is_an_error_line_with_status_2(where, tmp_path, bus_cfg):
    f = tmp_path / "plain"
    f.write_text("x")
    d = {"file": str(f), "under a file": str(f / "sub"), "/proc": "/proc/self/learned",
         "unwritable": "/proc/self/fdinfo/learned"}[where]
    from tools.cli import main
    for argv in (["bench", "--learn", "--learned-dir", d, "--param", "L=200"],
                 ["firmware", "--learn", "--stroke", "400", "--learned-dir", d, "--max-scans", "1"]):
        with _captured() as err:
            rc = main(argv + ["--channel", bus_cfg.channel, "--port", str(bus_cfg.port)])
        assert rc == 2 and err.getvalue().startswith("error: --learned-dir"), (argv, err.getvalue())


class _captured:
    """stderr of an in-process command (argparse and main print there)."""

    def __enter__(self):
        import io
        self.old, sys.stderr = sys.stderr, io.StringIO()
        return sys.stderr

    def __exit__(self, *exc):
        sys.stderr = self.old


def test_a_learning_report_says_stored_only_when_the_record_was_written():
    from tools.commands.bench import _record_line
    assert "stored in d (record 3)" in _record_line({"directory": "d", "sequence": 3, "stored": True, "write_errors": 0})
    line = _record_line({"directory": "d", "sequence": 0, "stored": False, "write_errors": 2,
                         "last_error": "Permission denied"})
    assert line.strip().startswith("NOT stored in d: 2 write(s) failed") and "stored in d (" not in line
    assert "nothing stored" in _record_line({"directory": "d", "sequence": 0, "stored": False, "write_errors": 0})


EMPTY = [["simulate", "--preset", ""], ["compare", "--preset", ""], ["optimize", "--preset", ""],
         ["table", "generate", "--preset", ""], ["bench", "--preset", ""], ["bench", "--channel", ""],
         ["plant", "--cpu", ""], ["bench", "--learn", "--learned-dir", ""], ["firmware", "--secret-file", ""],
         ["flash", "x.bin", "--secret-file", ""], ["flash", ""], ["firmware", "--channel", " "]]


@pytest.mark.parametrize("argv", EMPTY, ids=" ".join)
def test_an_empty_string_is_refused_by_name_never_taken_as_the_default(argv):
    from tools.cli import main
    with _captured() as err:
        rc = main(argv)
    assert rc == 2 and "empty value" in err.getvalue(), err.getvalue()
    opt = next((a for a in argv if a.startswith("--")), None)
    assert opt is None or opt in err.getvalue()


def test_empty_names_are_refused_below_the_command_line_too():
    from tools.commands.common import preset_base
    with pytest.raises(dbc.ParameterError, match="--preset: empty"):
        preset_base("")
    with pytest.raises(dbc.ParameterError, match="bus channel must be a name"):
        dbc.open_bus(dbc.BusConfig(channel=""))


@pytest.mark.parametrize("table", ["speed = 1", "faults = 5"])
def test_bus_keys_python_can_does_not_know_are_refused_not_passed_on(table, tmp_path):
    cfg = tmp_path / "bus.toml"
    cfg.write_text(f"[bus]\n{table}\n")
    rc, _, err = _cli("firmware", "--bus-config", str(cfg), "--max-scans", "1", timeout=45.0)
    key = table.split()[0]
    assert rc == 2 and f"bus keyword(s) {key} unknown to python-can's udp_multicast interface" in err, err
    sc = tmp_path / "sc.toml"
    sc.write_text(f"[bus]\nchannel = 'ff11::7068:77'\n{table}\n")
    from tools.bench import load_scenario
    with pytest.raises(dbc.ParameterError, match=f"{key} unknown"):
        load_scenario(str(sc)).validate()
    assert dbc.BusConfig(extra={"receive_own_messages": True}).kwargs()["receive_own_messages"] is True


def test_the_public_secret_only_by_name_and_every_use_warns(tmp_path, bus_cfg, capsys):
    from firmware_sim.security import DEFAULT_SECRET, load_secret
    with pytest.raises(dbc.ParameterError, match="no security secret: give --secret-file"):
        load_secret(None, env={})
    assert load_secret(None, env={}, dev=True)[0] == DEFAULT_SECRET
    assert "warning: security access uses the public development secret" in capsys.readouterr().err
    with pytest.raises(dbc.ParameterError, match="PNEUMOHIL_SECRET is set but empty"):
        load_secret(None, env={"PNEUMOHIL_SECRET": ""})
    # the environment's secret is never overridden silently by the public one (nor checked away)
    for value in ("ab" * 16, "abab"):
        with pytest.raises(dbc.ParameterError, match=r"PNEUMOHIL_SECRET and --dev-secret: choose one"):
            load_secret(None, env={"PNEUMOHIL_SECRET": value}, dev=True)
    img = tmp_path / "t.bin"
    img.write_bytes(b"\0" * 64)
    from tools.cli import main
    with _captured() as err:
        rc = main(["flash", str(img), "--channel", bus_cfg.channel, "--port", str(bus_cfg.port)])
    assert rc == 2 and "no security secret" in err.getvalue(), err.getvalue()   # flash: no silent default


def test_a_secret_file_over_its_limit_is_refused_not_cut(tmp_path):
    from firmware_sim.security import load_secret
    f = tmp_path / "key"
    f.write_text(" " * 4064 + "ab" * 32)           # was cut at 4096 characters: a 16-byte secret
    os.chmod(f, 0o600)
    with pytest.raises(dbc.ParameterError, match=r"--secret-file .*: is 4128 bytes, more than the 512 allowed"):
        load_secret(str(f), env={})


def test_a_controller_without_a_secret_refuses_security_access(tmp_path):
    from firmware_sim.flash import FlashBanks
    from firmware_sim.uds import Nrc, UdsServer
    s = UdsServer(FlashBanks(str(tmp_path)), secret=None)
    assert s.handle(b"\x10\x02")[0] == 0x50
    assert s.handle(b"\x27\x01") == bytes([0x7F, 0x27, Nrc.CONDITIONS_NOT_CORRECT])


# -- one acceptance rule for the controller, table install and table verify (issue 25, item 7) --
def _one_point_table(meta, entries=(0.27, 0.29, 0.03, 0.01)):
    import numpy as np
    from firmware_sim.table import CoordinateTable
    t = CoordinateTable(np.array([0.3]), np.array([100.0]), np.array([0.6e6]), np.zeros((1, 1, 1, 4)),
                        sequence=2, metadata=meta)
    t.entries[0, 0, 0] = entries
    return t


@pytest.mark.parametrize("meta, entries, needle", [
    ({"params": {"x01": 0.01}, "kernel": {"method": "dopri5", "rtol": "abc"}}, None,
     "metadata kernel.rtol must be a number"),
    ({"params": {"x01": 0.01}, "kernel": {"method": "euler", "rtol": 1e-8}}, None,
     "metadata kernel.method must be one of dopri5, rk4"),
    ({"params": {"x01": 0.01}}, (0.01, 0.01, 0.03, 0.01), "extend x1 at grid point (0, 0, 0) = 10.000 mm is at the "
                                                          "stroke's start"),
    ({"params": {"x01": 0.01}}, (0.27, 0.29, 0.29, 0.01), "retract x1 at grid point (0, 0, 0) = 290.000 mm is at the "
                                                          "stroke's start"),
])
def test_an_image_the_controller_could_not_run_is_refused_by_install_verify_and_the_controller(
        meta, entries, needle, tmp_path):
    from firmware_sim.flash import FlashBanks
    from firmware_sim.table import TableError, pack, unpack
    t = _one_point_table({"params": {"x01": 0.01}})
    good = pack(t)
    bad_t = _one_point_table(meta, entries or (0.27, 0.29, 0.03, 0.01))
    with pytest.raises(TableError, match=re.escape(needle)):
        pack(bad_t)                                           # the generator cannot write it
    # the same image built by hand, CRC and all: every reader refuses it through unpack
    object.__setattr__(bad_t, "validate", lambda: bad_t)
    raw = pack(bad_t)
    with pytest.raises(TableError, match=re.escape(needle)):
        unpack(raw)
    img = tmp_path / "bad.bin"
    img.write_bytes(raw)
    from tools.cli import main
    for argv in (["table", "install", str(img), "--flash", str(tmp_path / "flash")], ["table", "verify", str(img)]):
        with _captured() as err:
            assert main(argv) == 2, err.getvalue()
        assert needle in err.getvalue(), err.getvalue()
    banks = FlashBanks(str(tmp_path / "flash2"))
    banks.install(good)
    with pytest.raises(TableError, match=re.escape(needle)):
        banks.install(raw)                                     # a download: refused, the old one stays
    assert FlashBanks(str(tmp_path / "flash2")).table.sequence == 2


@pytest.mark.parametrize("argv, needle", [
    (["--extend", "355,395"], "--extend x2 = 395 mm is outside the stroke [10, 390] mm of the default stroke 400 mm"),
    (["--retract", "45,5"], "--retract x2 = 5 mm is outside the stroke"),
    (["--x01", "500"], "--x01 500 mm leaves no stroke of the default stroke 400 mm"),
    (["--stroke", "200", "--extend", "355,385"], "outside the stroke [10, 190] mm of --stroke 200 mm"),
    (["--max-scans", "0"], "argument --max-scans"),
])
def test_firmware_checks_every_value_against_its_cylinder_given_or_default(argv, needle, bus_cfg):
    from tools.cli import main
    with _captured() as err:
        rc = main(["firmware", *argv, "--max-scans", "1", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port)]
                  if "--max-scans" not in argv else ["firmware", *argv])
    assert rc == 2 and needle in err.getvalue(), err.getvalue()


# -- a learned record at its limit (issue 25, item 6) ---------------------------------------------
def test_a_learned_record_at_its_limit_keeps_the_braking_start_inside_the_stroke_and_braking():
    """A valid record of +20 mm (its limit) on the paper's cylinder, whose braking zone is ~18 mm:
    the start it asks for lies past the extend cap (391.671 mm) and below the retract one
    (7.033 mm).  It used to be held at x2 itself: no braking, impacts of 0.374 / 0.349 m/s.  Now
    it is held where the piston still brakes, inside the stroke, and the history, the learner's
    report and the bench report say so."""
    from firmware_sim.learning import LIMIT, DirectionState, LearnConfig, decode_record, encode_record
    from firmware_sim.program import Coordinates, Direction
    from plant.params import CylinderParams
    from tools.closedloop import ClosedLoop, compensation_for
    from tools.report import _learned_x1
    from tools.table import coordinates_for
    p = CylinderParams()
    (e1, e2), (r1, r2), _ = coordinates_for(p)
    table = Coordinates(e1, e2, r1, r2)
    record = encode_record({(0.0, int(Direction.EXTEND), 1): DirectionState(LIMIT),
                            (0.0, int(Direction.RETRACT), 0): DirectionState(LIMIT)}, 1)
    _, states = decode_record(record)                  # valid: a controller would load it
    loop = ClosedLoop(p, table, compensation=compensation_for(p), learn=LearnConfig(), learned=states)
    assert (e1 + LIMIT) * 1e3 > p.x_end * 1e3 and (r1 - LIMIT) < p.x_start     # what it asks for
    rs = loop.run_cycles(1)
    for r in rs:
        assert p.x_start * 1e3 < r.x1_mm < p.x_end * 1e3, r
        # the braking zone is never empty: half of the table's to x2 is kept
        assert abs(r.x2_mm - r.x1_mm) >= 0.5 * abs(r.x2_mm - (e1 if r.direction == "extend" else r1) * 1e3) - 1e-6
        assert r.reached and r.max_impact_m_s < 0.3, r      # braked (unbraked: 0.374 / 0.349 m/s)
    hist = loop.learner.history
    assert all(h["clamped"] and "held at" in h["clamped"] for h in hist), hist
    assert [round(h["x1_mm"], 3) for h in hist] == [round(r.x1_mm, 3) for r in rs]
    assert all(d["clamped"] for d in loop.learner.report().values())
    # the bench report shows the x1 used, not the table's plus the record (391.671 mm)
    strokes = [{"direction": r.direction, "x1_mm": (e1 if r.direction == "extend" else r1) * 1e3,
                "braking_start_position_mm": None} for r in rs]
    _learned_x1(strokes, {"history": hist})
    assert [s["x1_mm"] for s in strokes] == [h["x1_mm"] for h in hist]
    assert all(s["x1_clamped"] for s in strokes)


# -- silent peers (issue 25, item 8) --------------------------------------------------------------
class _SilentListener:
    """A TCP listener on 127.0.0.1 that accepts every connection and never sends a byte."""

    def __init__(self):
        import socket
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.accepted = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                c, _ = self.sock.accept()
            except OSError:
                continue
            self.accepted.append(c)

    def close(self):
        self._stop.set()
        self._thread.join(5)
        for c in self.accepted:
            c.close()
        self.sock.close()


@pytest.fixture
def silent_port():
    s = _SilentListener()
    try:
        yield s
    finally:
        s.close()


def test_a_scheduler_that_accepts_and_never_speaks_is_refused_within_the_connect_timeout(silent_port, tmp_path):
    """dask bounds only the TCP connect by Client(timeout=...), not the handshake after it: the
    command waited for ever (past 120 s with a 10 s timeout).  Now: error: and 2 in about 10 s."""
    t0 = time.monotonic()
    rc, out, err = _cli("table", "generate", "--scheduler", f"tcp://127.0.0.1:{silent_port.port}", "--stroke", "400",
                        "--mass", "250", "--pressure", "0.6", "--out", str(tmp_path / "t"), "--no-progress",
                        timeout=90.0)
    took = time.monotonic() - t0
    assert rc == 2 and "error: --scheduler" in err and "handshake" in err, err
    assert silent_port.accepted, "the listener was never reached"
    assert took < 60.0, took
    assert not list(tmp_path.iterdir())


def test_the_dask_engine_bounds_its_connection_as_a_whole(silent_port):
    """In this process, bounded by the test: the attempt runs in a thread given 30 s (were it to
    hang, closing the listener's sockets at the fixture's end lets it go)."""
    from tools.distribute import DaskEngine, SchedulerError
    got = []

    def attempt():
        try:
            DaskEngine(f"tcp://127.0.0.1:{silent_port.port}", connect_timeout=2.0).close()
            got.append(None)
        except BaseException as e:
            got.append(e)

    t0 = time.monotonic()
    th = threading.Thread(target=attempt, daemon=True)
    th.start()
    th.join(30.0)
    assert not th.is_alive(), "the connection attempt to a silent peer was still waiting after 30 s"
    assert isinstance(got[0], SchedulerError) and "never answered" in str(got[0]), got
    assert time.monotonic() - t0 < 20.0


_RELEASE = threading.Event()


def _stuck_task(args):
    """A task that never finishes (until the test lets it go)."""
    _RELEASE.wait(30.0)


def test_a_round_in_which_no_task_finishes_ends_at_the_stall_timeout(monkeypatch):
    """A cluster whose workers never finish (hung, or a scheduler gone quiet): the round ends in
    SchedulerError after stall_timeout with no finished task, never waits for ever."""
    distributed = pytest.importorskip("distributed")
    import tools.distribute as td
    release = _RELEASE
    release.clear()
    monkeypatch.setattr(td, "run_task", _stuck_task)
    cluster = distributed.LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=1, threads_per_worker=1,
                                       processes=False, protocol="tcp")
    try:
        with td.DaskEngine(cluster.scheduler_address, stall_timeout=2.0) as eng:
            t0 = time.monotonic()
            with pytest.raises(td.SchedulerError, match="no task finished for 2 s"):
                eng.map([(i,) for i in range(3)])
            assert time.monotonic() - t0 < 20.0
    finally:
        release.set()
        cluster.close()


@pytest.mark.parametrize("more", [(), ("--scheduler", "tcp://127.0.0.1:9")], ids=["no scheduler", "remote"])
def test_workers_without_a_local_cluster_are_refused_not_ignored(more, tmp_path):
    rc, out, err = _cli("table", "generate", "--workers", "3", *more, "--stroke", "400", "--mass", "250",
                        "--pressure", "0.6", "--out", str(tmp_path / "t"), "--no-progress")
    assert rc == 2 and err.startswith("error: --workers 3 is for --scheduler local"), err
    assert not list(tmp_path.iterdir())


# -- an uncertainty set against the grid it is used with (issue 25, item 11) -----------------------
def test_an_uncertainty_set_beyond_what_an_image_holds_is_refused_before_any_work(tmp_path):
    """A pressure factor of 10 made a 6 MPa supply at the grid's 0.6 MPa (the image's bound is
    1.6 MPa): accepted, worked on and written.  Now refused by name, exit 2, nothing written."""
    unc = tmp_path / "unc.toml"
    unc.write_text("pressure = [1.0, 10.0]\n")
    t0 = time.monotonic()
    rc, out, err = _cli("table", "generate", "--uncertainty", str(unc), "--stroke", "400", "--mass", "250",
                        "--pressure", "0.6", "--out", str(tmp_path / "t"), "--no-progress")
    assert rc == 2 and "error: uncertainty pressure factor 10" in err and "6 MPa" in err and "1.6 MPa" in err, err
    assert "grid points" not in err, err                     # before any work
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unc.toml"]
    assert time.monotonic() - t0 < 30.0


def test_every_plant_of_an_uncertainty_set_is_checked_against_the_grid_it_is_used_with():
    import numpy as np
    from plant.params import CylinderParams
    from tools.robust import UncertaintySet
    base = CylinderParams()
    axes = (np.array([0.4]), np.array([100.0, 250.0]), np.array([0.4e6, 0.6e6]))
    UncertaintySet(mass=(0.9, 1.1), pressure=(0.95, 1.05)).validate(base, axes)      # examples/plant-set.toml's (docs/tables.md): fine
    heavy = (np.array([0.4]), np.array([2000.0]), np.array([0.6e6]))
    for kw, grid, needle in ((dict(pressure=(1.0, 10.0)), axes, "supply pressure of 6 MPa"),
                             (dict(pressure=(0.3, 1.0)), axes, "supply pressure of 0.12 MPa"),
                             (dict(mass=(1.0, 10.0)), heavy, "moving mass of 20000 kg")):
        with pytest.raises(dbc.errors.ParameterError, match=needle):
            UncertaintySet(**kw).validate(base, grid)
        UncertaintySet(**kw).validate(base)                  # without the grid: the factors alone


# -- reports under corruption (issue 25, item 10) ----------------------------------------------------
def _forged_run(spoof=None):
    """A lockstep one-cycle run on a 200 mm stroke, frame by frame as the bench records it: scan
    k's valve frame (extend for k < 600, then retract), the plant's answer, a PlantStatus every
    10 scans (an impact at 0.05 m/s at each arrival).  ``spoof(k, valve_values)`` may return the
    values of a frame a spoofer slipped in before the controller's (raced with its counter)."""
    import can
    fid = {n: dbc.face.frame_id(n) for n in ("ValveCommand", "PlantKinematics", "PlantStatus")}
    frames, t = [], 0.0
    impacts = 0

    def put(name, v):
        nonlocal t
        t += 1e-4
        frames.append(can.Message(timestamp=t, arbitration_id=fid[name], is_extended_id=False,
                                  data=dbc.encode(name, v)))

    x, arrived = 10.0, []
    for k in range(1200):
        ext = k < 600
        d = 1 if ext else 2
        if k == 600:
            x = 190.0
        u = 190.0 - x if ext else x - 10.0            # left to the cap [mm]
        w = 0.0 if u <= 0 else (0.5 if u > 10.0 else 0.04)   # braked for the last 10 mm [m/s]
        x = min(x + w, 190.0) if ext else max(x - w, 10.0)
        moving = w > 0
        phase = 1 if u > 10.0 else (2 if moving else 3)
        valve = {"ValveY": int(not ext), "Direction": d, "Phase": phase, "CtrlState": 1, "Lockstep": 1,
                 "ScanCounter": k, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0}
        if spoof is not None:
            fake = spoof(k, valve)
            if fake is not None:
                put("ValveCommand", fake)
        put("ValveCommand", valve)
        at = x >= 190.0 if ext else x <= 10.0
        put("PlantKinematics", {"Position": x, "Velocity": 0.0 if at else (w if ext else -w),
                                "EndRetracted": int(x <= 10.0), "EndExtended": int(x >= 190.0), "Seq": k % 256})
        if at and d not in arrived:
            arrived.append(d)
            impacts += 1
        if k % 10 == 1:
            put("PlantStatus", {"SimTime": k * 1e-3, "ImpactVelocity": 0.05, "ImpactStop": 2 if k < 600 else 1,
                                "ImpactCount": impacts, "MalformedCount": 0})
    return frames


def _corrupt(frames, name, which, **values):
    """The ``which``-th frame of ``name`` with some signals changed (its counter kept)."""
    import can
    fid = dbc.face.frame_id(name)
    idx = [i for i, f in enumerate(frames) if f.arbitration_id == fid][which]
    f = frames[idx]
    v = dict(dbc.decode(name, f.data), **values)
    frames[idx] = can.Message(timestamp=f.timestamp, arbitration_id=fid, is_extended_id=False,
                              data=dbc.encode(name, v))
    return frames


def _forged_scenario():
    return Scenario(params={"L": 200.0}, cycles=1, extend=(0.18, 0.19), retract=(0.02, 0.01))


def test_the_forged_run_reports_two_clean_strokes():
    from tools.report import analyse
    rep = analyse(_forged_run(), _forged_scenario())
    assert [(s["direction"], s["reached"]) for s in rep["strokes"]] == [("extend", True), ("retract", True)]
    assert all(s["rebound_mm"] < 0.01 and s["max_impact_m_s"] < 0.06 for s in rep["strokes"]), rep["strokes"]
    assert rep["wire"]["implausible_frames"] == {} and rep["wire"]["contested_frames"] == {}


@pytest.mark.parametrize("name, which, values, figure", [
    # a flipped bit in the position's top byte: 10485.76 mm on a 200 mm cylinder ("turned back 10485.4 mm")
    ("PlantKinematics", 200, {"Position": 10485.76 + 110.0}, "rebound_mm"),
    ("PlantKinematics", 200, {"Position": 20971.52 + 110.0}, "rebound_mm"),
    # inside the cylinder, but 60 mm from where the piston was a millisecond before and after
    ("PlantKinematics", 200, {"Position": 50.0}, "rebound_mm"),
    # a velocity the positions around it contradict: an approach of 3 m/s to the cap
    ("PlantKinematics", 588, {"Velocity": 3.0}, "max_impact_m_s"),
    # an impact report faster than the piston ever moved
    ("PlantStatus", 37, {"ImpactVelocity": 6.5, "ImpactCount": 2}, "max_impact_m_s"),
])
def test_a_value_the_plant_cannot_have_is_dropped_counted_and_said_never_a_figure(name, which, values, figure):
    from tools.report import _explain, analyse
    sc = _forged_scenario()
    clean = analyse(_forged_run(), sc)
    rep = analyse(_corrupt(_forged_run(), name, which, **values), sc)
    for s, c in zip(rep["strokes"], clean["strokes"]):
        assert s[figure] == pytest.approx(c[figure], abs=1e-9), (s, c)
        assert s["ok"], s["failure"]
    assert rep["wire"]["implausible_frames"] == {name: 1}, rep["wire"]
    rep["outcome"] = "completed"
    text = _explain(rep, sc)
    assert "1 frame(s) held values the plant cannot have" in text and "dropped" in text, text


def _kin_index_at(frames, mm):
    """The index (among the kinematics frames) of the first one at ``mm`` or past it (extend)."""
    fid = dbc.face.frame_id("PlantKinematics")
    pos = [dbc.decode("PlantKinematics", f.data)["Position"] for f in frames if f.arbitration_id == fid]
    return next(i for i, x in enumerate(pos) if x >= mm)


@pytest.mark.parametrize("which, values", [
    # one flipped end-switch bit at ~110 mm of the 200 mm cylinder's extend stroke: it used to be
    # the arrival (0.201 s against 0.591 s, 0.48 m/s, "turned back 79 mm", ok False)
    (200, {"EndExtended": 1}),
    # the same on the retract stroke
    (800, {"EndRetracted": 1}),
    # 2 mm from the cap (within the slack of the position rule), but open in both neighbours where
    # a touch holds the switch for 10 ms: a blip, not an arrival 2 mm early
    ("188 mm", {"EndExtended": 1}),
])
def test_an_end_switch_the_piston_contradicts_is_never_an_arrival(which, values):
    from tools.report import _explain, analyse
    sc = _forged_scenario()
    clean = analyse(_forged_run(), sc)
    frames = _forged_run()
    if which == "188 mm":
        which = _kin_index_at(frames, 188.0)
    rep = analyse(_corrupt(frames, "PlantKinematics", which, **values), sc)
    for s, c in zip(rep["strokes"], clean["strokes"]):
        for k in ("stroke_time_s", "impact_velocity_m_s", "max_impact_m_s", "travel_back_mm", "rebound_mm"):
            assert s[k] == pytest.approx(c[k], abs=1e-9), (k, s, c)
        assert s["ok"], s["failure"]
    assert rep["wire"]["implausible_frames"] == {"PlantKinematics": 1}, rep["wire"]
    assert "End" in rep["wire"]["implausible_examples"][0]["what"], rep["wire"]["implausible_examples"]
    rep["outcome"] = "completed"
    text = _explain(rep, sc)
    assert "1 frame(s) held values the plant cannot have" in text and "dropped" in text, text


def test_the_reports_end_switch_hold_is_the_plants():
    from plant.node import END_SWITCH_HOLD
    from tools import report
    assert report.END_SWITCH_HOLD == END_SWITCH_HOLD


def _first_braking(frames):
    fid = dbc.face.frame_id("ValveCommand")
    ph = [dbc.decode("ValveCommand", f.data)["Phase"] for f in frames if f.arbitration_id == fid]
    return ph.index(2)


@pytest.mark.parametrize("which, values", [
    # a braking frame early in the extend stroke: it used to be the braking start (60 mm, a
    # switching error of -120 mm, a reaction latency of -50 ms), the stroke still ok
    (100, {"Phase": 2}),
    # positioning for one scan in the middle of the acceleration
    (100, {"Phase": 3}),
    # one flipped bit in the braking frame's edge offset: 32768 us, more than the 1 ms scan (the
    # braking start 196.4 mm, past the braking end, 16.4 mm of switching error)
    ("first braking", {"EdgeOffset": 32768}),
])
def test_a_valve_frame_the_controller_cannot_send_is_dropped_counted_and_said(which, values):
    from tools.report import _explain, analyse
    sc = _forged_scenario()
    clean = analyse(_forged_run(), sc)
    frames = _forged_run()
    if which == "first braking":
        which = _first_braking(frames)
    rep = analyse(_corrupt(frames, "ValveCommand", which, **values), sc)
    for s, c in zip(rep["strokes"], clean["strokes"]):
        # at most one scan later (0.04 mm of braking travel) where the braking frame itself is dropped
        assert s["braking_start_position_mm"] == pytest.approx(c["braking_start_position_mm"], abs=0.05), (s, c)
        assert s["switching_error_mm"] == pytest.approx(c["switching_error_mm"], abs=0.05), (s, c)
        assert 0.0 <= s["reaction_latency_ms"] <= c["reaction_latency_ms"] + 1.0, (s, c)
        assert s["stroke_time_s"] == pytest.approx(c["stroke_time_s"], abs=1e-9)
        assert s["ok"], s["failure"]
    assert rep["wire"]["implausible_frames"] == {"ValveCommand": 1}, rep["wire"]
    # the wire's own figures are of every frame in sequence: a dropped one is not also missing
    assert rep["wire"]["valve_frames_missing"] == 0 and rep["wire"]["valve_frames_repeated"] == 0
    rep["outcome"] = "completed"
    text = _explain(rep, sc)
    assert "1 frame(s) held values the controller cannot have (1 ValveCommand" in text and "dropped" in text, text


def test_a_stroke_that_brakes_for_one_scan_only_keeps_its_braking_frame():
    """acceleration -> braking -> positioning in three scans is a stroke's own order, no blip."""
    from tools.report import _implausible_valves
    v = [(k * 1e-3, {"Direction": 1, "Phase": p, "EdgeOffset": 0}) for k, p in enumerate([1, 1, 2, 3, 3])]
    kept, dropped = _implausible_valves(v, 1e-3)
    assert dropped == [] and len(kept) == 5


def test_strokes_come_only_from_the_controllers_own_sequence_when_a_spoofer_races_it():
    """A spoofer sends each counter from 100 to 400 before the controller does, with the other
    direction; it wins the race at every other counter.  The first frame of a counter used to
    be taken: the report followed the spoofer (a one-cycle bench run listed 136 strokes).  A
    counter two contents claim is used for neither: the controller's two strokes, and the
    contest counted and said."""
    from tools.report import _explain, analyse

    def spoof(k, valve):
        if 100 <= k <= 400:
            return dict(valve, Direction=3 - valve["Direction"], ValveY=1 - valve["ValveY"])
        return None

    frames = _forged_run(spoof)
    # the race is lost at every other counter: the spoofer's frame comes after the controller's
    fid = dbc.face.frame_id("ValveCommand")
    vi = [i for i, f in enumerate(frames) if f.arbitration_id == fid]
    for a, b in zip(vi, vi[1:]):
        va, vb = dbc.decode("ValveCommand", frames[a].data), dbc.decode("ValveCommand", frames[b].data)
        if va["ScanCounter"] == vb["ScanCounter"] and va["ScanCounter"] % 2:
            frames[a], frames[b] = frames[b], frames[a]
            frames[a].timestamp, frames[b].timestamp = frames[b].timestamp, frames[a].timestamp
    sc = _forged_scenario()
    rep = analyse(frames, sc)
    assert [(s["direction"], s["commanded"]) for s in rep["strokes"]] == [("extend", True), ("retract", True)], \
        [(s["direction"], s["commanded"]) for s in rep["strokes"]]
    assert rep["wire"]["contested_frames"] == {"ValveCommand": 2 * 301}, rep["wire"]["contested_frames"]
    rep["outcome"] = "completed"
    assert "602 frame(s) shared their counter with a frame of other content" in _explain(rep, sc)


def test_timed_faults_after_the_run_are_reported_as_not_fired():
    """Every timed fault of a scenario (Faults.TIMED: the kills and the counter freeze), not the
    kills alone: a freeze at 100 s of a run that ended at 3.35 s was a clean 'completed'."""
    from tools.relay import Faults
    from tools.report import faults_not_fired
    f = Faults(kill_plant_at=1.0, kill_controller_at=2.0)
    assert faults_not_fired(f, {"kill_plant_at"}, 0.8) == [
        "the scenario's kill of the controller at 2 s did not fire: the run ended at 0.800 s"]
    assert faults_not_fired(f, {"kill_plant_at", "kill_controller_at"}, 3.0) == []
    assert faults_not_fired(Faults(), set(), 0.5) == []
    assert faults_not_fired(Faults(freeze_counter_at=100.0), set(), 3.35) == [
        "the scenario's freeze of the alive counters (ScanCounter, Seq) at 100 s did not fire: "
        "the run ended at 3.350 s"]
    assert faults_not_fired(Faults(freeze_counter_at=1.0), {"freeze_counter_at"}, 3.35) == []
    assert set(Faults.TIMED) == {n for n in Faults.__dataclass_fields__ if n.endswith("_at")}


@pytest.mark.parametrize("faults, said", [
    ({"kill_controller_at": 30.0}, "kill of the controller at 30 s did not fire: the run ended at"),
    ({"freeze_counter_at": 100.0}, "freeze of the alive counters (ScanCounter, Seq) at 100 s did not fire: "
                                   "the run ended at"),
])
def test_a_lockstep_run_that_ends_before_its_timed_fault_is_not_a_clean_completed(scenario, faults, said):
    from tools.commands.bench import EXIT_STATUS
    from tools.relay import Faults
    rep = run_bench(replace(scenario, faults=Faults(**faults))).report
    assert rep["outcome"] == "fault not fired", rep["explanation"]
    assert said in rep["explanation"], rep["explanation"]
    assert EXIT_STATUS.get(rep["outcome"], 1) == 1
    assert not any(p["alive"] for p in rep["processes"].values()), rep["processes"]


def test_a_realtime_plant_that_falls_behind_is_not_taken_for_corruption():
    """A realtime plant on a loaded machine sent one kinematics frame for 4.4 ms of travel under
    Seq + 1 (1.2 mm at 0.345 m/s): the time between frames is the recording's where it is
    longer than the counters say; such a frame is kept, a real jump is still dropped."""
    from tools.report import _implausible_kinematics
    kin, t, x = [], 0.0, 30.0
    for k in range(20):
        dt = 4.4e-3 if k == 10 else 1e-3
        t += dt
        x -= 0.345 * dt * 1e3
        kin.append((t, {"Position": round(x, 2), "Velocity": -0.345, "EndRetracted": 0, "EndExtended": 0,
                        "Seq": k}))
    kept, dropped = _implausible_kinematics(kin, 0.4, 1e-3)
    assert dropped == [] and len(kept) == 20
    kin[5] = (kin[5][0], dict(kin[5][1], Position=kin[5][1]["Position"] + 5.0))
    kept, dropped = _implausible_kinematics(kin, 0.4, 1e-3)
    assert len(dropped) == 1 and "a jump from its neighbours" in dropped[0][1]


def test_a_braking_start_at_the_strokes_start_is_refused_on_the_command_line_as_in_an_image(capsys):
    """The image's rule (firmware_sim.table.MIN_ACCELERATION) for the controller's options too: a
    bench with --extend 10,390 ran until its timeout, the piston never getting going."""
    from firmware_sim.node import main as firmware_main
    for argv, needle in ((["--extend", "10,390"], "--extend x1 = 10 mm is at the stroke's start"),
                         (["--retract", "390,10"], "--retract x1 = 390 mm is at the stroke's start"),
                         (["--stroke", "300", "--extend", "10,290"], "--extend x1 = 10 mm is at the stroke's start")):
        rc = firmware_main(argv + ["--max-scans", "1", "--channel", "ff11::1:2", "--port", "1"])
        assert rc == 2 and needle in capsys.readouterr().err, argv


def test_an_image_whose_braking_ends_are_not_its_strokes_ends_is_judged_by_verify(tmp_path, capsys):
    """Metadata x01 = 1 mm on entries made for 10 mm: the braking ends lie 9 mm before the ends.
    Install takes it (a controller with --x01 1 runs it) and table verify --simulate judges it
    (its late strokes brake over nothing, never past x2): exit 3 with the failure named, not 2
    with 'x1 = 299.000 is after x2 = 290.000' about a braking start that is in no image."""
    from firmware_sim.table import CoordinateTable, pack
    from tools.cli import main
    t = CoordinateTable(np.array([0.3]), np.array([100.0]), np.array([0.6e6]), np.zeros((1, 1, 1, 4)), sequence=2,
                        metadata={"params": {"x01": 0.001}})
    t.entries[0, 0, 0] = (0.27, 0.29, 0.03, 0.01)
    img = tmp_path / "x01.bin"
    img.write_bytes(pack(t))
    assert main(["table", "install", str(img), "--flash", str(tmp_path / "fl")]) == 0
    capsys.readouterr()
    rc = main(["table", "verify", str(img), "--simulate", "--budget", "40", "--proof-points", "1", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 3 and out.startswith("UNSAFE:") and "is after" not in err, (out, err)


# -- outputs: whole or not at all, named when they cannot be written -----------------------------

def _a_result():
    from test_acceptance import good_table
    from tools.table import GridSpec, TableResult
    t = good_table(seq=1)
    shape = (len(t.stroke), len(t.mass), len(t.pressure), 2)
    spec = GridSpec(np.asarray(t.stroke), np.asarray(t.mass), np.asarray(t.pressure))
    return TableResult(t, spec, np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros(shape))


def test_a_full_device_as_an_output_is_an_error_naming_the_file():
    from dbc.errors import OutputError
    from dbc.options import write_files
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    with pytest.raises(OutputError, match=r"--stats /dev/full: cannot be written \(No space left on device\)"):
        write_files({"/dev/full": "{}"}, "--stats")
    assert write_files({os.devnull: b"x"}, "--stats") == [os.devnull]     # /dev/null stays usable


def test_a_table_output_that_fails_midway_leaves_the_old_set_whole_and_no_part_files(tmp_path, monkeypatch):
    import dbc.options
    from dbc.errors import OutputError
    from tools.table import write_outputs
    stem = str(tmp_path / "t")
    write_outputs(_a_result(), stem)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == ["t.bin", "t.csv", "t.hex", "t.json"]
    real = os.fsync
    calls = []

    def full(fd):          # the third file of the set meets a full disk
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(fd)
    monkeypatch.setattr(dbc.options.os, "fsync", full)
    with pytest.raises(OutputError, match=r"--out .*t\.csv: cannot be written \(No space left on device\); "
                                          r"nothing of this output was written"):
        write_outputs(_a_result(), stem)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_an_output_that_is_a_symlink_is_replaced_never_written_through(tmp_path):
    from tools.table import write_outputs
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.symlink(victim, tmp_path / "t.json")
    write_outputs(_a_result(), str(tmp_path / "t"))
    assert victim.read_text() == "precious\n"
    assert not os.path.islink(tmp_path / "t.json") and b'"entries"' in (tmp_path / "t.json").read_bytes()


def test_a_node_stats_file_on_a_full_disk_is_named(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    from dbc.options import write_files
    from dbc.errors import OutputError, exit_status
    with pytest.raises(OutputError) as e:
        write_files({"/dev/full": b"{}"}, "--stats")
    assert exit_status(e.value) == 3 and "/dev/full" in str(e.value)


@pytest.mark.parametrize("cmd", [["table", "show"], ["table", "install", "--flash", "FL"], ["flash", "--dev-secret"]])
def test_a_refused_image_names_its_file(cmd, tmp_path, capsys):
    from tools.cli import main
    bad = tmp_path / "junk.bin"
    bad.write_bytes(b"\x89PNG" + bytes(60))
    argv = [str(tmp_path / "fl") if a == "FL" else a for a in cmd] + [str(bad)]
    assert main(argv) == 2
    assert re.search(r"^error: .*junk\.bin: bad magic .*expected b'PNHT'", capsys.readouterr().err, re.M)
    assert not (tmp_path / "fl").exists()          # refused before the flash is touched


def test_a_sparse_hex_file_is_refused_by_its_span_before_it_fills_memory(tmp_path, capsys):
    import bincopy
    from firmware_sim.table import pack
    from test_acceptance import good_table
    from tools.cli import main
    b = bincopy.BinFile()
    b.add_binary(pack(good_table(seq=1)), address=0x08008000)
    b.add_binary(b"\0", address=0xFFFFFF00)          # 5 kB of text, 4 GB of image
    f = tmp_path / "sparse.hex"
    f.write_text(b.as_ihex())
    t = time.perf_counter()
    assert main(["table", "show", str(f)]) == 2
    assert time.perf_counter() - t < 10
    assert re.search(r"sparse\.hex: the Intel HEX file spans \d+ bytes .* more than an image's 16777216",
                     capsys.readouterr().err)


def test_an_output_set_with_a_target_no_rename_can_take_writes_nothing(tmp_path):
    from dbc.errors import OutputError
    from dbc.options import write_files
    (tmp_path / "a").write_text("old a")
    (tmp_path / "dir").mkdir()
    with pytest.raises(OutputError, match=r"dir: is a directory, not a file; nothing of this output was written"):
        write_files({str(tmp_path / "a"): "new", str(tmp_path / "dir"): "new"}, "--out")
    long = str(tmp_path / ("t" * 300))
    with pytest.raises(OutputError, match=r"the file name is longer than the \d+ bytes its directory takes"):
        write_files({str(tmp_path / "a"): "new", long: "new"}, "--out")
    assert (tmp_path / "a").read_text() == "old a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "dir"]      # no part files either


def test_an_out_stem_that_names_a_directory_is_refused_before_the_work(tmp_path, capsys):
    from tools.cli import main
    assert main(["table", "generate", "--stroke", "400", "--mass", "300", "--pressure", "0.6",
                 "--out", str(tmp_path) + os.sep]) == 2
    assert "a stem names the files (STEM.bin, ...), not a directory" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_closed_pipe_ends_the_command_quietly_with_sigpipes_status(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "pneumohil")
    # the reader is gone long before the simulation writes (a reader that has read what it wanted)
    p = subprocess.run(f"'{exe}' simulate --json | true; exit ${{PIPESTATUS[0]}}",
                       shell=True, capture_output=True, text=True, timeout=120, executable="/bin/bash")
    assert "Broken pipe" not in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert p.returncode == 141


def test_a_budget_of_nothing_searches_nothing():
    from tools.falsify import falsify
    calls = []
    fz = falsify([np.array([0.3, 0.4]), np.array([200.0]), np.array([0.5e6])],
                 lambda *a: calls.append(a), budget=0)
    assert calls == [] and fz.strokes == 0 and fz.exhausted


def test_firmware_takes_a_valve_name_as_plant_params_do():
    import argparse
    from firmware_sim.node import add_arguments
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args(["--valve", " 5/3-Closed"]).valve == "5/3-closed"


def test_table_show_names_the_valve_and_dead_length_the_controller_checks(tmp_path, capsys):
    from firmware_sim.table import pack
    from test_acceptance import good_table
    from tools.cli import main
    f = tmp_path / "t.bin"
    f.write_bytes(pack(good_table(seq=1)))
    assert main(["table", "show", str(f)]) == 0
    assert re.search(r"made for a 4/2 valve and a dead length x01 = \d+(\.\d+)? mm", capsys.readouterr().out)
