"""Bad input from the user: refused before any work with ``error:`` naming the field, the
documented exit status (2: input refused, 3: the work failed), and nothing written."""
import os
import subprocess
import sys

import numpy as np
import pytest

import dbc
from dbc.errors import EXIT_FAILED, EXIT_INPUT
from tools.cli import main

# {tmp} in an argument is the test's own empty directory; {good} a valid image; {bad} one with a
# broken CRC; {empty_hex} an empty Intel HEX file; {junk_hex} binary junk named .hex
CASES = [
    # simulate: bounded steps, finite numbers, outputs checked first
    (["simulate", "--step", "1e-4"], "argument --step", EXIT_INPUT),
    (["simulate", "--step", "11"], "argument --step", EXIT_INPUT),
    (["simulate", "--step", "nan"], "argument --step", EXIT_INPUT),
    (["simulate", "--t-max", "inf"], "argument --t-max", EXIT_INPUT),
    (["simulate", "--scan-period", "1e9"], "argument --scan-period", EXIT_INPUT),
    (["simulate", "--direction", "cycle", "--cycles", "1000000"], "argument --cycles", EXIT_INPUT),
    (["simulate", "--direction", "cycle", "--cycles", "1000", "--step", "0.001"], "integration steps", EXIT_INPUT),
    (["simulate", "--step", "0.001", "--plot", "{tmp}/run.png"], "with --plot", EXIT_INPUT),
    (["simulate", "--cycles", "3"], "--cycles needs --direction cycle", EXIT_INPUT),
    (["simulate", "--x1", "nan"], "argument --x1", EXIT_INPUT),
    (["simulate", "--mass", "nan"], "argument --mass", EXIT_INPUT),
    (["simulate", "--stroke", "-1"], "got '-1'", EXIT_INPUT),
    (["simulate", "--param", "m=true"], "m must be a number", EXIT_INPUT),
    (["simulate", "--plot", "{tmp}/missing/run.png"], "--plot", EXIT_INPUT),
    (["simulate", "--plot", "{tmp}/run.xyz"], "--plot", EXIT_INPUT),
    (["simulate", "--plot", "/proc/run.png"], "--plot", EXIT_INPUT),
    (["simulate", "--config", "{tmp}/missing.toml"], "no such file", EXIT_INPUT),
    # optimize: the grid is counted before any array is made
    (["optimize", "--method", "grid", "--x1-range", "300:385:0.001", "--x2-range", "340:390:0.001"],
     "--x1-range '300:385:0.001' has 85001 values, more than 2000", EXIT_INPUT),
    (["optimize", "--method", "grid", "--x1-range", "200:385:0.0926", "--x2-range", "200:390:0.0951"],
     "integration steps", EXIT_INPUT),
    (["optimize", "--target-velocity", "nan"], "argument --target-velocity", EXIT_INPUT),
    (["optimize", "--method", "nelder-mead", "--x0", "nan,385"], "--x0", EXIT_INPUT),
    (["optimize", "--method", "grid", "--plot", "{tmp}/missing/s.png"], "--plot", EXIT_INPUT),
    # table generate: axes counted and plausible, every number finite, outputs checked first
    (["table", "generate", "--stroke", "200:500:0.0001", "--out", "{tmp}/t"], "--stroke", EXIT_INPUT),
    (["table", "generate", "--stroke", "200:inf:50", "--out", "{tmp}/t"], "--stroke", EXIT_INPUT),
    (["table", "generate", "--stroke", "1:5:1", "--out", "{tmp}/t"], "--stroke values must be within 10..2000 mm",
     EXIT_INPUT),
    (["table", "generate", "--pressure", "0.000001", "--out", "{tmp}/t"], "--pressure values must be within",
     EXIT_INPUT),
    (["table", "generate", "--stroke", "200:2000:20", "--mass", "100:350:10", "--out", "{tmp}/t"],
     "the grid has", EXIT_INPUT),
    (["table", "generate", "--load", "inf", "--out", "{tmp}/t"], "argument --load", EXIT_INPUT),
    (["table", "generate", "--target-velocity", "inf", "--out", "{tmp}/t"], "argument --target-velocity", EXIT_INPUT),
    (["table", "generate", "--sequence", "4294967295", "--out", "{tmp}/t"], "argument --sequence", EXIT_INPUT),
    (["table", "generate", "--out", "{tmp}/missing/t"], "--out", EXIT_INPUT),
    (["table", "generate", "--out", "{tmp}/t", "--plot-dir", "{good}"], "--plot-dir", EXIT_INPUT),
    (["table", "verify", "{empty_hex}"], "holds no data", EXIT_INPUT),
    (["table", "verify", "{junk_hex}"], "not a valid Intel HEX file", EXIT_INPUT),
    (["table", "verify", "{tmp}/missing.bin"], "no such file", EXIT_INPUT),
    (["table", "show", "{bad}"], "CRC mismatch", EXIT_INPUT),
    (["table", "install", "{bad}", "--flash", "{tmp}/flash"], "CRC mismatch", EXIT_INPUT),
    (["table", "install", "{good}", "--flash", "{good}"], "cannot be created", EXIT_FAILED),
    # bench: options and what they point to
    (["bench", "--bitrate", "0"], "--bitrate", EXIT_INPUT),
    (["bench", "--cycles", "0"], "argument --cycles", EXIT_INPUT),
    (["bench", "--cycles", "true"], "argument --cycles", EXIT_INPUT),
    (["bench", "--scan-period", "1e9"], "argument --scan-period", EXIT_INPUT),
    (["bench", "--timeout", "nan"], "argument --timeout", EXIT_INPUT),
    (["bench", "--port", "70000"], "argument --port", EXIT_INPUT),
    (["bench", "--param", "m=abc"], "m must be a number", EXIT_INPUT),
    (["bench", "--param", "m=nan"], "m must be finite", EXIT_INPUT),
    (["bench", "--extend", "355,nan"], "--extend", EXIT_INPUT),
    (["bench", "--channel", "ff15::1"], "must be an interface-local", EXIT_INPUT),
    (["bench", "--log", "{tmp}/run.mf4"], "needs the asammdf package", EXIT_INPUT),
    (["bench", "--log", "{tmp}/run.xyz"], "--log", EXIT_INPUT),
    (["bench", "--log", "{tmp}/missing/run.blf"], "--log", EXIT_INPUT),
    (["bench", "--plot", "{tmp}/missing/b.png"], "--plot", EXIT_INPUT),
    (["bench", "--scenario", "{tmp}/missing.toml"], "no such file", EXIT_INPUT),
    (["bench", "--interface", "nosuch", "--channel", "x"], "cannot open the CAN bus", EXIT_FAILED),
    (["bench", "--interface", "socketcan", "--channel", "vcan0"], "cannot open the CAN bus", EXIT_FAILED),
    # the nodes
    (["firmware", "--duration", "nan"], "argument --duration", EXIT_INPUT),
    (["firmware", "--rt-priority", "200"], "argument --rt-priority", EXIT_INPUT),
    (["firmware", "--watchdog-time", "nan"], "argument --watchdog-time", EXIT_INPUT),
    (["firmware", "--input-timeout", "inf"], "argument --input-timeout", EXIT_INPUT),
    (["firmware", "--scan-period", "0"], "argument --scan-period", EXIT_INPUT),
    (["firmware", "--extend", "nan,385"], "--extend", EXIT_INPUT),
    (["firmware", "--start", "cycles:0"], "--start", EXIT_INPUT),
    (["firmware", "--stats", "{tmp}/missing/fw.json", "--max-scans", "1"], "--stats", EXIT_INPUT),
    (["firmware", "--flash", "{tmp}/flash", "--stroke", "400", "--mass", "250", "--pressure", "0.6",
      "--x01", "300"], "--x01", EXIT_INPUT),
    (["firmware", "--flash", "{tmp}/flash", "--stroke", "400", "--mass", "250", "--pressure", "16"],
     "argument --pressure", EXIT_INPUT),
    (["firmware", "--secret-file", "{tmp}/missing.key", "--max-scans", "1"], "--secret-file", EXIT_INPUT),
    (["plant", "--duration", "nan"], "argument --duration", EXIT_INPUT),
    (["plant", "--scan-period", "1e9"], "argument --scan-period", EXIT_INPUT),
    (["plant", "--plant-step", "0"], "argument --step/--plant-step", EXIT_INPUT),
    (["plant", "--step", "0.2"], "argument --step/--plant-step", EXIT_INPUT),
    (["plant", "--param", "m=true", "--duration", "1"], "m must be a number", EXIT_INPUT),
    # flash
    (["flash", "{tmp}/missing.bin"], "no such file", EXIT_INPUT),
    (["flash", "{good}", "--secret-file", "{tmp}/missing.key"], "cannot be read", EXIT_INPUT),
    (["flash", "{good}", "--timeout", "nan"], "argument --timeout", EXIT_INPUT),
]


@pytest.fixture
def files(tmp_path_factory):
    """Inputs the cases point to, in a directory of their own (the case's directory stays empty)."""
    from firmware_sim.table import CoordinateTable, pack
    d = tmp_path_factory.mktemp("inputs")
    L = np.array([0.3, 0.4])
    t = CoordinateTable(L, np.array([100.0, 350.0]), np.array([0.4e6, 0.7e6]), np.zeros((2, 2, 2, 4)),
                        metadata={"params": {"x01": 0.01}})
    t.entries[..., 0], t.entries[..., 1] = 0.9 * L[:, None, None], L[:, None, None] - 0.01
    t.entries[..., 2], t.entries[..., 3] = 0.1 * L[:, None, None], 0.01
    img = pack(t)
    (d / "good.bin").write_bytes(img)
    bad = bytearray(img)
    bad[40] ^= 1
    (d / "bad.bin").write_bytes(bytes(bad))
    (d / "empty.hex").write_text("")
    (d / "junk.hex").write_bytes(os.urandom(64) + b"\xff\xfe")
    return {"good": str(d / "good.bin"), "bad": str(d / "bad.bin"), "empty_hex": str(d / "empty.hex"),
            "junk_hex": str(d / "junk.hex")}


def _listing(d):
    return sorted(os.path.relpath(os.path.join(r, f), d) for r, ds, fs in os.walk(d) for f in fs + ds)


@pytest.mark.parametrize("argv,needle,status", CASES, ids=[" ".join(a)[:60] for a, _, _ in CASES])
def test_a_bad_input_is_refused_with_error_naming_it_its_status_and_nothing_written(
        capsys, tmp_path, bus_cfg, files, argv, needle, status):
    argv = [a.format(tmp=tmp_path, **files) for a in argv]
    if argv[0] in ("bench", "firmware", "plant", "flash") and "--channel" not in argv:
        argv += ["--channel", bus_cfg.channel, "--port", str(bus_cfg.port)]
    before = _listing(tmp_path)
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == status, err
    assert err.startswith("error: ") and needle in err.splitlines()[0], err
    assert "Traceback" not in err
    assert _listing(tmp_path) == before, "something was written"


SCENARIOS = [
    ("bench = 5\n", "[bench] must be a table"),
    ("bus = [1]\n", "[bus] must be a table"),
    ("params = 'm=200'\n", "[params] must be a table"),
    ("[bench]\nwatchdog_time_ms = nan\n", "watchdog_time_ms must be finite"),
    ("[bench]\nscan_period_ms = inf\n", "scan_period_ms must be finite"),
    ("[bench]\ncycles = true\n", "cycles must be a whole number"),
    ("[bench]\ncycles = 2.5\n", "cycles must be a whole number"),
    ("[bench]\nclock = 5\n", "clock must be lockstep or realtime"),
    ("[bench]\nextend = [355, nan]\n", "extend must be finite"),
    ("[bench]\ninput_timeout_ms = -1\n", "input timeout"),
    ("[bench]\ntimeout_s = 1e9\n", "timeout must be"),
    ("[bench]\nbusy_wait = 1\n", "busy_wait must be true or false"),
    ("[params]\nm = true\n", "m must be a number"),
    ("[params]\nm = nan\n", "m must be finite"),
    ("[bus]\nbitrate = 0\n", "bitrate must be a whole number within"),
    ("[bus]\nport = 'x'\n", "port must be a whole number"),
    ("[bus]\nchannel = 7\n", "channel must be a name"),
    ("[faults]\ndrop = nan\n", "drop must be finite"),
    ("[faults]\ndelay_ms = 1e9\n", "faults.delay must be"),
    ("[faults]\nkill_plant_at_s = inf\n", "kill_plant_at_s must be finite"),
    ("[faults]\nseed = 1.5\n", "seed must be a whole number"),
    ("[bench\n", "not valid TOML"),
    ("\xff\xfe\x00", "not valid TOML"),
]


@pytest.mark.parametrize("text,needle", SCENARIOS, ids=[t[:30] for t, _ in SCENARIOS])
def test_a_bad_scenario_is_refused_naming_the_field(capsys, tmp_path, bus_cfg, text, needle):
    sc = tmp_path / "s.toml"
    sc.write_bytes(text.encode("latin-1"))
    log = tmp_path / "run.blf"
    rc = main(["bench", "--scenario", str(sc), "--channel", bus_cfg.channel, "--port", str(bus_cfg.port),
               "--log", str(log)])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and err.startswith("error: ") and needle in err, err
    assert _listing(tmp_path) == ["s.toml"]


@pytest.mark.parametrize("exc,status,needle", [
    (dbc.BenchError("the plant node exited"), 1, "the plant node exited"),
    (dbc.FlashError("bank b cannot be written"), EXIT_FAILED, "bank b cannot be written"),
    (dbc.NetworkError("receive thread failed"), EXIT_FAILED, "receive thread failed"),
    (dbc.BusError("cannot open the CAN bus"), EXIT_FAILED, "cannot open the CAN bus"),
    (None, EXIT_FAILED, "NRC 0x22"),                                  # UdsError, built below
    (None, EXIT_FAILED, "CAN bus: Unknown interface type"),           # CanInterfaceNotImplementedError
    (MemoryError("Unable to allocate 28.0 GiB for an array"), EXIT_FAILED, "not enough memory: Unable to allocate"),
    (dbc.ParameterError("m must be > 0"), EXIT_INPUT, "m must be > 0"),
    (dbc.TableError("CRC mismatch"), EXIT_INPUT, "CRC mismatch"),
    (ValueError("a plain ValueError"), EXIT_INPUT, "a plain ValueError"),
], ids=["BenchError", "FlashError", "NetworkError", "BusError", "UdsError", "CanInterfaceNotImplementedError",
        "MemoryError", "ParameterError", "TableError", "ValueError"])
def test_every_expected_error_class_is_printed_as_error_with_its_status(capsys, monkeypatch, exc, status, needle):
    import can
    from firmware_sim.uds import Nrc, UdsError
    if needle == "NRC 0x22":
        exc = UdsError(0x34, Nrc.CONDITIONS_NOT_CORRECT)
    elif exc is None:
        exc = can.CanInterfaceNotImplementedError('Unknown interface type "nosuch"')
    import tools.commands.simulate as sim

    def boom(args):
        raise exc
    monkeypatch.setattr(sim, "_do_simulate", boom)
    rc = main(["simulate"])
    err = capsys.readouterr().err
    assert rc == status and err.startswith("error: ") and needle in err, err
    assert isinstance(exc, (dbc.PneumohilError, ValueError, MemoryError, can.CanError))


def test_all_expected_errors_share_one_root_with_the_stdlib_meaning():
    from firmware_sim.table import TableError
    from firmware_sim.uds import UdsError
    from plant import ParameterError
    from tools.bench import BenchError
    from tools.flash import FlashFailed
    for cls in (ParameterError, TableError, BenchError, dbc.FlashError, FlashFailed, UdsError, dbc.NetworkError,
                dbc.BusError, dbc.EncodeError, dbc.DecodeError):
        assert issubclass(cls, dbc.PneumohilError), cls
    assert issubclass(ParameterError, ValueError) and issubclass(TableError, ValueError)
    assert issubclass(dbc.BusError, OSError) and issubclass(BenchError, RuntimeError)


def test_a_bug_still_shows_its_traceback(monkeypatch):
    import tools.commands.simulate as sim
    monkeypatch.setattr(sim, "_do_simulate", lambda args: {}["no such key"])
    with pytest.raises(KeyError):
        main(["simulate"])


@pytest.mark.parametrize("module,args,needle", [
    ("plant", ["--duration", "nan"], "argument --duration"),
    ("firmware_sim", ["--rt-priority", "200"], "argument --rt-priority"),
    ("tools.relay", ["--controller-bus", "{}", "--plant-bus", "{}", "--faults", "{}", "--duration", "nan"],
     "argument --duration"),
])
def test_the_node_processes_refuse_bad_options_with_error_and_status_2(module, args, needle):
    r = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and needle in r.stderr, r.stderr


def test_a_refused_option_names_what_was_typed_and_keeps_its_bounds(capsys):
    """The message replaces only the value after 'got ' (it once turned '0.05' into "'0'5")."""
    from tools.cli import main
    assert main(["flash", "x.bin", "--timeout", "0"]) == 2
    err = capsys.readouterr().err
    assert "must be within 0.05..60 s, got '0'" in err
