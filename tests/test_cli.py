"""The pneumohil command line."""
import json
import subprocess
import sys

import pytest

from tools.cli import main


def run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_simulate_prints_a_table(capsys):
    rc, out, _ = run(capsys, "simulate")
    assert rc == 0
    assert "extend" in out and "v_end m/s" in out


def test_simulate_json_in_user_units(capsys):
    rc, out, _ = run(capsys, "simulate", "--json", "--x1", "360", "--x2", "380", "--mass", "200")
    assert rc == 0
    d = json.loads(out)
    (s,) = d["strokes"]
    assert s["x1_mm"] == pytest.approx(360.0) and s["reached"] is True
    assert 0 < s["final_velocity_m_s"] < 2


def test_simulate_cycle_with_scan_period_and_plot(capsys, tmp_path):
    png = tmp_path / "cycle.png"
    rc, out, _ = run(capsys, "simulate", "--direction", "cycle", "--scan-period", "1", "--plot", str(png),
                     "--json")
    assert rc == 0
    assert len(json.loads(out)["strokes"]) == 2
    assert png.stat().st_size > 10_000


def test_simulate_reads_a_toml_config(capsys, tmp_path):
    cfg = tmp_path / "cyl.toml"
    cfg.write_text("[params]\nL = 300\nm = 150\npm = 0.5\n")
    rc, out, _ = run(capsys, "simulate", "--config", str(cfg), "--x1", "270", "--x2", "290", "--json")
    assert rc == 0 and json.loads(out)["strokes"][0]["reached"]


@pytest.mark.parametrize("argv,needle", [
    (["simulate", "--x1", "395"], "outside the stroke"),
    (["simulate", "--pressure", "0.05"], "pm must be above pa"),
    (["simulate", "--param", "bore=3"], "unknown parameter 'bore'"),
    (["simulate", "--scan-period", "0"], "--scan-period"),
    (["optimize", "--method", "grid", "--x1-range", "1:2"], "START:STOP:STEP"),
    (["firmware", "--cpu", "4096", "--max-scans", "1"], "CPU(s) 4096 not available"),
    (["firmware", "--cpu", "1-x", "--max-scans", "1"], "--cpu must be a CPU list"),
    (["plant", "--poll-spin", "-5", "--duration", "0.1"], "argument --poll-spin: must be within"),
    (["firmware", "--busy-wait", "--clock", "lockstep", "--max-scans", "1"], "busy wait is a realtime"),
])
def test_errors_print_error_and_exit_non_zero(capsys, argv, needle):
    rc, _, err = run(capsys, *argv)
    assert rc == 2
    assert err.startswith("error: ") and needle in err


def test_optimize_critical_json(capsys):
    rc, out, _ = run(capsys, "optimize", "--json", "--no-progress")
    d = json.loads(out)
    assert rc == 0 and d["method"] == "critical"
    assert 360 < d["x1_mm"] < 390 and d["rebound_mm"] == 0.0


def test_optimize_grid_with_plot(capsys, tmp_path):
    png = tmp_path / "surface.png"
    rc, out, _ = run(capsys, "optimize", "--method", "grid", "--x1-range", "300:385:17",
                     "--x2-range", "340:390:12.5", "--plot", str(png), "--no-progress")
    assert rc == 0 and "zone" in out
    assert png.stat().st_size > 10_000


def test_console_script_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "tools", "simulate", "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["strokes"][0]["reached"]


def test_table_generate_show_verify_install(capsys, tmp_path):
    stem = str(tmp_path / "t")
    rc, out, _ = run(capsys, "table", "generate", "--stroke", "300,400", "--mass", "250,300", "--pressure", "0.6",
                     "--out", stem, "--no-progress", "--plot-dir", str(tmp_path / "figs"))
    assert rc == 0 and "fit error" in out and "wrote" in out
    assert len(list((tmp_path / "figs").glob("fig1*.png"))) == 3
    rc, out, _ = run(capsys, "table", "verify", stem + ".hex")
    assert rc == 0 and out.startswith("ok:")
    rc, out, _ = run(capsys, "table", "show", stem + ".bin", "--json")
    # the 2 x 2 grid, or finer where its bound needed it (each split's nodes are entries too)
    rows = open(stem + ".csv").read().splitlines()[1:]
    assert rc == 0 and len(json.loads(out)["entries"]) == len(rows) >= 4
    rc, out, _ = run(capsys, "table", "install", stem + ".bin", "--flash", str(tmp_path / "flash"))
    assert rc == 0 and "installed table sequence 1" in out
    broken = tmp_path / "bad.bin"
    data = bytearray(open(stem + ".bin", "rb").read())
    data[45] ^= 0x10
    broken.write_bytes(bytes(data))
    rc, _, err = run(capsys, "table", "verify", str(broken))
    assert rc == 2 and "CRC mismatch" in err


def test_flash_without_a_controller_says_so(capsys, tmp_path, bus_cfg):
    stem = str(tmp_path / "t")
    run(capsys, "table", "generate", "--stroke", "400", "--mass", "200", "--pressure", "0.6", "--out", stem,
        "--no-progress")
    rc, _, err = run(capsys, "flash", stem + ".bin", "--channel", bus_cfg.channel, "--port", str(bus_cfg.port),
                     "--no-progress", "--dev-secret")
    assert rc == 3 and "programming session: no answer from the controller" in err
