"""Every refusal the command line can raise, reached from the command line (issue 22, item 3).

One row per ``raise ...Error("...")`` of tools/cli.py, tools/commands/*.py and dbc/options.py
(table.py's axes, outputs and grid size here; its image and verify refusals in tests/test_table.py
and tests/test_adversary.py): the argv that reaches it, the start of
the line it prints after ``error: `` and the exit status (2 bad input, 3 a failure).  A row's
``{tmp}`` is the test's own directory; ``{fifo}``, ``{sock}`` ... are files a fixture made there.

The raises no command line reaches, and why they stay, are listed at the end of the file.
"""
from __future__ import annotations

import glob
import os
import socket
import stat
import subprocess
import sys

import pytest

#: scenario files (bench --scenario) and cylinder files (--config) with one thing wrong each
_SCENARIO_BAD = {
    "dwell_text.toml": '[bench]\ndwell_ms = "x"\n',
    "dwell_nan.toml": "[bench]\ndwell_ms = nan\n",
    "extend_far.toml": "[bench]\nextend = [5000, 1]\n",
    "cycles_float.toml": "[bench]\ncycles = 1.5\n",
    "cycles_zero.toml": "[bench]\ncycles = 0\n",
    "not_toml.toml": "[bench\n",
}
_CONFIG_BAD = {
    "unknown.toml": "[foo]\nx = 1\n",
    "params_scalar.toml": "params = 3\n",
    "params_text.toml": '[params]\nm = "200"\n',
}


def _write_only_sysfs_file():
    """A regular file root cannot open for reading (a write-only sysfs attribute), or None."""
    for p in sorted(glob.glob("/sys/bus/*/drivers_probe")) + sorted(glob.glob("/sys/bus/*/rescan")):
        try:
            st = os.stat(p)
            fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
        except PermissionError:
            if stat.S_ISREG(st.st_mode):
                return p
            continue
        except OSError:
            continue
        os.close(fd)
    return None


def _big_proc_file():
    """A file that stat says is empty but that reads more than 1 MiB (/proc/kallsyms), or None."""
    p = "/proc/kallsyms"
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError:
        return None
    try:
        n = 0
        while n <= (1 << 20):
            b = os.read(fd, 1 << 20)
            if not b:
                break
            n += len(b)
    finally:
        os.close(fd)
    return p if n > (1 << 20) and os.stat(p).st_size == 0 else None


@pytest.fixture
def files(tmp_path):
    """The files the rows name, made in the test's directory; a bound socket kept open."""
    out = {"tmp": str(tmp_path)}
    for name, text in {**_SCENARIO_BAD, **_CONFIG_BAD}.items():
        (tmp_path / name).write_text(text)
        out[name.split(".")[0]] = str(tmp_path / name)
    (tmp_path / "latin1.toml").write_bytes(b"\xff[bench]\n")
    out["latin1"] = str(tmp_path / "latin1.toml")
    (tmp_path / "huge.toml").write_bytes(b"#" * ((1 << 20) + 1))
    out["huge"] = str(tmp_path / "huge.toml")
    (tmp_path / "plain").write_text("x")
    out["plain"] = str(tmp_path / "plain")
    os.mkfifo(tmp_path / "fifo.png")
    out["fifo"] = str(tmp_path / "fifo.png")
    (tmp_path / "dir.png").mkdir()
    out["dirpng"] = str(tmp_path / "dir.png")
    out["long"] = str(tmp_path / ("x" * 300 + ".png"))
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "sock.png"))
    out["sock"] = str(tmp_path / "sock.png")
    yield out
    sock.close()


#: (id, argv, what the line after "error: " starts with, exit status); {name} from the fixture
ROWS = [
    # tools/commands/bench.py
    ("bench --learned-dir without --learn", ["bench", "--learned-dir", "{tmp}/l"], "--learned-dir is for --learn", 2),
    # tools/commands/common.py
    ("check_work", ["simulate", "--step", "0.001", "--t-max", "60"],
     "simulate (1 stroke(s)) would take up to 6e+07 integration steps, more than the 2e+07 allowed", 2),
    ("config: unknown table", ["simulate", "--config", "{unknown}"], "{unknown}: unknown table(s) or key(s) foo", 2),
    ("config: [params] not a table", ["simulate", "--config", "{params_scalar}"],
     "{params_scalar}: [params] must be a table", 2),
    ("config: a number as text", ["simulate", "--config", "{params_text}"],
     "{params_text}: [params] m must be a number, got '200'", 2),
    ("--param without =", ["simulate", "--param", "m"], "--param expects NAME=VALUE, got 'm'", 2),
    ("range: not START:STOP:STEP", ["optimize", "--method", "grid", "--x1-range", "1:2"],
     "--x1-range must be START:STOP:STEP in mm (STEP > 0, STOP >= START) or a comma list, got '1:2'", 2),
    ("range: STOP before START", ["optimize", "--method", "grid", "--x1-range", "2:1:1"],
     "--x1-range must be START:STOP:STEP in mm (STEP > 0, STOP >= START) or a comma list, got '2:1:1'", 2),
    ("range: too many points", ["optimize", "--method", "grid", "--x1-range", "0:2000:0.0001"],
     "--x1-range '0:2000:0.0001' has 20000001 values, more than 2000", 2),
    ("range: a list of no numbers", ["optimize", "--method", "grid", "--x1-range", "a,b"],
     "--x1-range must be START:STOP:STEP in mm", 2),
    ("range: not increasing", ["optimize", "--method", "grid", "--x1-range", "3,2"],
     "--x1-range values must be finite and strictly increasing, got '3,2'", 2),
    ("range: out of bounds", ["optimize", "--method", "grid", "--x1-range", "100,3000"],
     "--x1-range values must be within 0..2000 mm, got '100,3000'", 2),
    # tools/commands/optimize.py
    ("optimize: over budget", ["optimize", "--method", "nelder-mead", "--step", "0.001", "--t-max", "60"],
     "nelder-mead: 400 strokes of up to 60 s at a 0.001 ms step is up to 2.4e+10 integration steps, more than 2e+09",
     2),
    ("optimize: option of another method", ["optimize", "--x0", "355,385"],
     "--x0 is an option of --method nelder-mead, not of --method critical", 2),
    ("optimize: --x0 not a pair", ["optimize", "--method", "nelder-mead", "--x0", "a"],
     "--x0 must be X1,X2 in mm (finite), got 'a'", 2),
    ("optimize: --x0 outside the stroke", ["optimize", "--method", "nelder-mead", "--x0", "500,385"],
     "--x0 x1 = 500 mm is outside the stroke [10, 390] mm", 2),
    # tools/commands/simulate.py
    ("simulate: --cycles of one stroke", ["simulate", "--cycles", "2"], "--cycles needs --direction cycle", 2),
    ("simulate: --compensate unsampled", ["simulate", "--compensate"],
     "--latency and --compensate are for a sampled controller: give --scan-period", 2),
    ("simulate: retract of one stroke", ["simulate", "--retract-x1", "40"],
     "--retract-x1 and --retract-x2 are for --direction cycle", 2),
    ("simulate: one retract coordinate", ["simulate", "--direction", "cycle", "--retract-x1", "40"],
     "give both --retract-x1 and --retract-x2", 2),
    # dbc/options.py: number, whole (a file's values)
    ("number: text", ["bench", "--scenario", "{dwell_text}"], "{dwell_text}: [bench] dwell_ms must be a number, got 'x'",
     2),
    ("number: nan", ["bench", "--scenario", "{dwell_nan}"], "{dwell_nan}: [bench] dwell_ms must be finite, got nan", 2),
    ("number: range", ["bench", "--scenario", "{extend_far}"],
     "{extend_far}: [bench] extend must be within 0..2000 mm, got 5000", 2),
    ("whole: a float", ["bench", "--scenario", "{cycles_float}"],
     "{cycles_float}: [bench] cycles must be a whole number, got 1.5", 2),
    ("whole: range", ["bench", "--scenario", "{cycles_zero}"], "cycles must be a whole number within 1..1000, got 0", 2),
    # dbc/options.py: arg_number, arg_whole (argparse names the option)
    ("arg_number: text", ["simulate", "--x1", "abc"], "argument --x1: must be a number, got 'abc'", 2),
    ("arg_number: range", ["simulate", "--x1", "5000"], "argument --x1: must be within 0..2000 mm, got '5000'", 2),
    ("arg_whole: text", ["bench", "--cycles", "x"], "argument --cycles: must be a whole number, got 'x'", 2),
    ("arg_whole: range", ["bench", "--cycles", "0"],
     "argument --cycles: must be a whole number within 1..1000, got '0'", 2),
    # dbc/options.py: check_output
    ("output: unknown suffix", ["simulate", "--plot", "{tmp}/x.xyz"], "--plot {tmp}/x.xyz: cannot write a .xyz (known:", 2),
    ("output: no suffix", ["simulate", "--plot", "{tmp}/x"], "--plot {tmp}/x: cannot write a file without a suffix", 2),
    ("output: a directory", ["simulate", "--plot", "{dirpng}"], "--plot {dirpng}: is a directory", 2),
    ("output: no directory", ["simulate", "--plot", "{tmp}/no/x.png"],
     "--plot {tmp}/no/x.png: directory {tmp}/no does not exist", 2),
    ("output: name too long", ["simulate", "--plot", "{long}"], "--plot {long}: the file name is longer than 255 bytes",
     2),
    ("output: a FIFO", ["simulate", "--plot", "{fifo}"], "--plot {fifo}: is a FIFO, not a file", 2),
    ("output: a socket", ["simulate", "--plot", "{sock}"], "--plot {sock}: cannot be written (", 2),
    ("output: a directory that takes no file", ["simulate", "--plot", "/proc/x.png"],
     "--plot /proc/x.png: directory /proc does not take a new file (", 2),
    # dbc/options.py: check_input, read_input, read_text, load_toml (_check_stat, _open_input)
    ("input: a directory", ["bench", "--scenario", "{tmp}"], "--scenario {tmp}: cannot be read: is a directory", 2),
    ("input: a FIFO", ["bench", "--scenario", "{fifo}"], "--scenario {fifo}: cannot be read: is a FIFO, not a regular file",
     2),
    ("input: too large", ["bench", "--scenario", "{huge}"], "--scenario {huge}: is 1048577 bytes, more than the 1048576 allowed",
     2),
    ("input: missing", ["bench", "--scenario", "{tmp}/none.toml"], "--scenario {tmp}/none.toml: cannot be read: no such file",
     2),
    ("input: under a file", ["bench", "--scenario", "{plain}/x.toml"],
     "--scenario {plain}/x.toml: cannot be read (Not a directory)", 2),
    ("input: unreadable to a read", ["bench", "--scenario", "/proc/self/mem"],
     "--scenario /proc/self/mem: cannot be read (Input/output error)", 2),
    ("input: not utf-8", ["bench", "--scenario", "{latin1}"], "--scenario {latin1}: not valid TOML: not utf-8 text (byte 0:",
     2),
    ("input: not TOML", ["bench", "--scenario", "{not_toml}"], "--scenario {not_toml}: not valid TOML: ", 2),
    ("simulate: dopri5 with --plot", ["simulate", "--integrator", "dopri5", "--plot", "{tmp}/a.png"],
     "--plot (it records every step) needs a fixed-step --integrator (rk4, rk38, heun), not dopri5", 2),
    ("simulate: dopri5 with --scan-period", ["simulate", "--integrator", "dopri5", "--scan-period", "1"],
     "--scan-period (a sampled controller) needs a fixed-step --integrator (rk4, rk38, heun), not dopri5", 2),
    # tools/commands/table.py: the axes, the outputs, the grid's size (before any work)
    ("table: an axis' form", ["table", "generate", "--stroke", "300:200:50", "--out", "{tmp}/t"],
     "--stroke must be START:STOP:STEP (finite, STEP > 0, STOP >= START) or a comma list, got '300:200:50'", 2),
    ("table: a range of too many", ["table", "generate", "--stroke", "300:500:0.1", "--out", "{tmp}/t"],
     "--stroke '300:500:0.1' has 2001 values, more than 100", 2),
    ("table: a list of too many", ["table", "generate", "--mass", ",".join(str(100 + i) for i in range(101)),
                                   "--out", "{tmp}/t"], "--mass has 101 values, more than 100", 2),
    ("table: not finite", ["table", "generate", "--pressure", "0.5,nan", "--out", "{tmp}/t"],
     "--pressure values must be finite, got '0.5,nan'", 2),
    ("table: not increasing", ["table", "generate", "--mass", "300,250", "--out", "{tmp}/t"],
     "--mass values must be strictly increasing, got '300,250'", 2),
    ("table: not a cylinder", ["table", "generate", "--stroke", "5000", "--out", "{tmp}/t"],
     "--stroke values must be within 10..2000 mm, got '5000'", 2),
    ("table: --out a directory", ["table", "generate", "--out", "{tmp}/"],
     "--out {tmp}/: a stem names the files (STEM.bin, ...), not a directory", 2),
    ("table: --plot-dir a file", ["table", "generate", "--out", "{tmp}/t", "--plot-dir", "{plain}"],
     "--plot-dir {plain}: not a directory", 2),
    ("table: --workers without local", ["table", "generate", "--out", "{tmp}/t", "--workers", "2"],
     "--workers 2 is for --scheduler local", 2),
    ("table: a grid too large", ["table", "generate", "--stroke", "100:1090:10", "--mass", "100:2100:100",
                                 "--pressure", "0.6", "--out", "{tmp}/t"],
     "the grid has 2100 points (cylinders), more than 2000: use coarser axes or several tables", 2),
    # dbc/options.py: check_directory
    ("directory: a file", ["bench", "--learn", "--learned-dir", "{plain}"], "--learned-dir {plain}: is a file, not a directory",
     2),
    ("directory: cannot be made", ["bench", "--learn", "--learned-dir", "{plain}/sub"],
     "--learned-dir {plain}/sub: cannot be created (Not a directory)", 2),
    ("directory: takes no file", ["bench", "--learn", "--learned-dir", "/proc/self"],
     "--learned-dir /proc/self: does not take a new file (", 2),
]


def _run(argv, capsys):
    from tools.cli import main
    rc = main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("argv, prefix, status", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_every_cli_refusal_is_reached_and_says_what_it_is(argv, prefix, status, files, bus_cfg, capsys):
    argv = [a.format(**files) for a in argv]
    if argv[0] == "bench":     # a bench that got past its checks would run on this test's own bus
        argv += ["--channel", bus_cfg.channel, "--port", str(bus_cfg.port)]
    rc, err = _run(argv, capsys)
    want = "error: " + prefix.format(**files)
    assert err.startswith(want), (argv, err)
    assert rc == status, (argv, rc, err)


@pytest.mark.parametrize("epoch", ["soon", "-1", "1e9", "\u00b2", "\uff11\uff12", "9" * 5000, ""])
def test_a_bad_source_date_epoch_is_refused_before_the_cluster_and_any_line(epoch, tmp_path, monkeypatch, capsys):
    """table generate: SOURCE_DATE_EPOCH (the image's created time) ASCII whole seconds, checked with
    the options: before a scheduler is reached (an unreachable one here) and before any line."""
    import time
    monkeypatch.setenv("SOURCE_DATE_EPOCH", epoch)
    t0 = time.monotonic()
    rc, err = _run(["table", "generate", "--out", str(tmp_path / "t"), "--scheduler", "tcp://127.0.0.1:1"], capsys)
    assert err.startswith("error: SOURCE_DATE_EPOCH must be whole seconds since 1970") and rc == 2, err
    assert capsys.readouterr().out == "" and time.monotonic() - t0 < 5.0


@pytest.mark.skipif(_write_only_sysfs_file() is None, reason="no write-only sysfs attribute here")
def test_an_input_that_cannot_be_opened_is_refused_naming_it(capsys):
    """_open_input: a regular file that stat takes and open refuses (even to root)."""
    p = _write_only_sysfs_file()
    rc, err = _run(["bench", "--scenario", p], capsys)
    assert err.startswith(f"error: --scenario {p}: cannot be read (Permission denied)") and rc == 2, err


@pytest.mark.skipif(_big_proc_file() is None, reason="no /proc/kallsyms larger than 1 MiB here")
def test_an_input_that_grows_past_its_size_is_refused_while_read(capsys):
    """read_input: stat says 0 bytes, the read finds more than the limit."""
    rc, err = _run(["bench", "--scenario", "/proc/kallsyms"], capsys)
    assert err.startswith("error: --scenario /proc/kallsyms: is more than the 1048576 bytes allowed") and rc == 2, err


def test_an_output_that_cannot_take_its_bytes_is_refused_after_the_run(bus_cfg):
    """write_files: --stats /dev/full passes check_output (a device is written in place) and the
    write itself fails: an OutputError, status 3, after the node's run."""
    env = {k: v for k, v in os.environ.items() if k != "PNEUMOHIL_SECRET"}
    p = subprocess.run([sys.executable, "-m", "tools", "firmware", "--stats", "/dev/full", "--max-scans", "1",
                        "--channel", bus_cfg.channel, "--port", str(bus_cfg.port)],
                       capture_output=True, text=True, timeout=120, env=env)
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("error: --stats /dev/full: cannot be written (No space left on device); "
                           "nothing of this output was written"), p.stderr
    assert p.returncode == 3, p.stderr


# -- the raises no command line reaches, and why they stay -----------------------------------------
# * dbc/options.py ``{option}: empty path`` (check_output, _open_input, check_directory) and
#   nonempty's ``empty value``: every parser of the project refuses an empty or blank value by
#   name first (dbc.nodecli.Parser; tests/test_adversary.py: test_an_empty_string_is_refused...);
#   they stay as the library's own guard (tools.bench.Scenario, plant.presets, the flash), tested
#   below the command line there (test_empty_names_are_refused_below_the_command_line_too).
# * write_files ``is a directory, not a file`` and ``the file name is longer than ...``: every
#   command's output is refused by check_output before the run for the same reasons (rows
#   above); write_files keeps them for a target that changed during the run and for callers
#   without check_output (tools/table/'s set of outputs) - tested directly below.  Its last
#   ``cannot be written`` (a rename that fails once every file is complete) needs a disk error
#   between two renames: no input makes one.
# * open_nofollow's OSError (a symbolic link, not a regular file): raised to the flash banks and
#   the learned store, which refuse by their own messages (tests/test_adversary.py: the symlink
#   tests).
# * tools/commands/common.py ``_default``'s TypeError: json.dump's contract for a type it cannot
#   write; every document the commands print is made of JSON's types and numpy's (a bug, shown as
#   a traceback, if it ever fires).
# * tools/cli.py raises nothing of its own (``raise`` there re-raises a bug for --debug).

def test_write_files_refuses_a_directory_and_an_overlong_name_before_writing(tmp_path):
    from dbc.errors import OutputError
    from dbc.options import write_files
    keep = tmp_path / "keep.txt"
    with pytest.raises(OutputError, match=r"^--out .*: is a directory, not a file; nothing of this output was written"):
        write_files({str(keep): "a", str(tmp_path): "b"}, "--out")
    with pytest.raises(OutputError, match=r"^--out .*: the file name is longer than the \d+ bytes its directory takes"):
        write_files({str(keep): "a", str(tmp_path / ("y" * 300)): "b"}, "--out")
    assert not keep.exists()
