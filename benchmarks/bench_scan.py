"""Scan timing of the controller node, measured on real processes on a private host bus.

Run:  python benchmarks/bench_scan.py [--seconds 60] [--quick]

Prints, side by side in one run:
* scan-start lateness p50 / p99 / max at a 1 ms scan, the controller alone and with the plant
  running (goal: p99 <= 50 us with the plant, no overrun in 60 s);
* the lockstep speed at a 1 ms scan: simulated seconds per wall second (goal: >= 10x), and the
  raw python-can udp_multicast round trip between two processes, which bounds it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import can  # noqa: E402

import dbc  # noqa: E402
from tools.processes import NodeProcess, node_command  # noqa: E402


def bus_args(cfg):
    return ["--channel", cfg.channel, "--port", str(cfg.port)]


def lateness_run(seconds: float, with_plant: bool, seed: int) -> dict:
    cfg = dbc.private_bus_config(seed)
    with tempfile.TemporaryDirectory() as d:
        fs = os.path.join(d, "fw.json")
        fw_args = ["--period", "1", "--duration", str(seconds), "--stats", fs, "--input-timeout", "200"]
        if with_plant:
            fw_args += ["--start", "cycles:1000", "--dwell", "300"]
        plant = NodeProcess(node_command("plant", *bus_args(cfg), "--duration", str(seconds + 30)), "plant")
        try:
            if with_plant:
                plant.start()
                time.sleep(1.0)
            fw = NodeProcess(node_command("firmware_sim", *bus_args(cfg), *fw_args), "firmware")
            with fw:
                fw.wait(seconds + 60)
        finally:
            plant.stop()
        return json.load(open(fs))


def lockstep_run(scans: int, seed: int) -> tuple[float, dict]:
    cfg = dbc.private_bus_config(seed)
    with tempfile.TemporaryDirectory() as d:
        fs = os.path.join(d, "fw.json")
        with NodeProcess(node_command("plant", *bus_args(cfg), "--clock", "lockstep", "--period", "1",
                                      "--duration", "600"), "plant"):
            time.sleep(1.0)
            t = time.perf_counter()
            with NodeProcess(node_command("firmware_sim", *bus_args(cfg), "--clock", "lockstep", "--period", "1",
                                          "--start", "cycles:100", "--dwell", "200", "--max-scans", str(scans),
                                          "--stats", fs), "firmware") as fw:
                fw.wait(600)
            wall = time.perf_counter() - t
        rep = json.load(open(fs))
    # the scanning itself, without process start-up: scans x mean cycle time
    cyc = rep["stats"]["cycle_time_ms"]["avg"] * 1e-3
    return (1e-3 / cyc if cyc else 0.0), {"wall_with_startup_s": wall, **rep["stats"]}


def round_trip(n: int, seed: int) -> tuple[float, float]:
    cfg = dbc.private_bus_config(seed)
    code = ("import can,sys,time\n"
            f"b=can.Bus(**{cfg.kwargs()!r})\n"
            "end=time.time()+60\n"
            "while time.time()<end:\n"
            "    m=b.recv(0.5)\n"
            "    if m is not None and m.arbitration_id==1:\n"
            "        b.send(can.Message(arbitration_id=2,data=m.data,is_extended_id=False))\n"
            "    elif m is not None and m.arbitration_id==3: break\n"
            "b.shutdown()\n")
    with NodeProcess([sys.executable, "-c", code], "echo"):
        b = can.Bus(**cfg.kwargs())
        try:
            time.sleep(1.0)
            rt = []
            for i in range(n):
                t = time.perf_counter()
                b.send(can.Message(arbitration_id=1, data=[i & 255], is_extended_id=False))
                while True:
                    m = b.recv(0.2)
                    if m is None or m.arbitration_id == 2:
                        break
                rt.append(time.perf_counter() - t)
            b.send(can.Message(arbitration_id=3, data=[], is_extended_id=False))
        finally:
            b.shutdown()
    rt.sort()
    return rt[len(rt) // 2] * 1e6, rt[int(len(rt) * 0.99)] * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s runs, 2000 lockstep scans")
    args = ap.parse_args()
    secs = 10.0 if args.quick else args.seconds
    seed = os.getpid() & 0x7FFF
    print(f"scan-start lateness at a 1 ms scan, {secs:g} s each")
    for with_plant in (False, True):
        rep = lateness_run(secs, with_plant, seed + (1 if with_plant else 0))
        st = rep["stats"]
        pc = st["lateness_percentiles_ms"]
        label = "with the plant running" if with_plant else "controller alone      "
        print(f"  {label}: p50 {pc['p50'] * 1e3:6.1f} us  p99 {pc['p99'] * 1e3:6.1f} us  "
              f"max {st['lateness_ms']['max'] * 1e3:8.1f} us  overruns {st['overruns']}  scans {st['scans']}  "
              f"(goal: p99 <= 50 us, no overrun)")
    n = 2000 if args.quick else 10000
    speed, st = lockstep_run(n, seed + 2)
    p50, p99 = round_trip(2000, seed + 3)
    print(f"lockstep at a 1 ms scan: {speed:5.2f} x real time over {st['scans']} scans "
          f"(mean cycle {st['cycle_time_ms']['avg'] * 1e3:.0f} us; goal >= 10 x)")
    print(f"  raw udp_multicast round trip between two processes: p50 {p50:.0f} us, p99 {p99:.0f} us "
          f"(10 x needs a whole scan, round trip included, in <= 100 us)")


if __name__ == "__main__":
    main()
