"""Scan timing of the controller node, measured on real processes on a private host bus.

Run:  python benchmarks/bench_scan.py [--seconds 60] [--quick]

Prints, side by side in one run:
* scan-start lateness p50 / p99 / max and overruns at a 1 ms scan, the controller alone and with
  the plant running, for the default wait (sleep, short spin), --busy-wait, and --busy-wait with
  the two nodes on their own CPUs (goal: p99 <= 50 us with the plant, no overrun in 60 s);
* stalls of a bare clock-reading loop in its own process: the overruns the machine itself
  imposes on any 1 ms scan;
* the lockstep speed at a 1 ms scan: simulated seconds per wall second, with blocking receives
  and with the default --poll-spin (goal: >= 10x), and the raw python-can udp_multicast round
  trip between two processes both ways, which bounds it.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import can  # noqa: E402

import dbc  # noqa: E402
from tools.processes import NodeProcess, node_command  # noqa: E402


def bus_args(cfg):
    return ["--channel", cfg.channel, "--port", str(cfg.port)]


def lateness_run(seconds: float, with_plant: bool, seed: int, fw_extra=(), plant_extra=()) -> dict:
    cfg = dbc.private_bus_config(seed)
    with tempfile.TemporaryDirectory() as d:
        fs = os.path.join(d, "fw.json")
        fw_args = ["--scan-period", "1", "--duration", str(seconds), "--stats", fs, "--input-timeout", "200",
                   *fw_extra]
        if with_plant:
            fw_args += ["--start", "cycles:1000", "--dwell", "300"]
        plant = NodeProcess(node_command("plant", *bus_args(cfg), *plant_extra, "--duration", str(seconds + 30)),
                            "plant")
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


def lockstep_run(scans: int, seed: int, poll_spin_us: float) -> tuple[float, dict]:
    cfg = dbc.private_bus_config(seed)
    spin = ["--poll-spin", str(poll_spin_us)]
    with tempfile.TemporaryDirectory() as d:
        fs = os.path.join(d, "fw.json")
        with NodeProcess(node_command("plant", *bus_args(cfg), *spin, "--clock", "lockstep", "--scan-period", "1",
                                      "--duration", "600"), "plant"):
            time.sleep(1.0)
            t = time.perf_counter()
            with NodeProcess(node_command("firmware_sim", *bus_args(cfg), *spin, "--clock", "lockstep", "--scan-period", "1",
                                          "--start", "cycles:100", "--dwell", "200", "--max-scans", str(scans),
                                          "--stats", fs), "firmware") as fw:
                fw.wait(600)
            wall = time.perf_counter() - t
        rep = json.load(open(fs))
    # the scanning itself, without process start-up: scans x mean cycle time
    cyc = rep["stats"]["cycle_time_ms"]["avg"] * 1e-3
    return (1e-3 / cyc if cyc else 0.0), {"wall_with_startup_s": wall, **rep["stats"]}


_BARE_LOOP = """
import json, os, sys, time
secs = float(sys.argv[1])
if len(sys.argv) > 2:
    os.sched_setaffinity(0, {int(sys.argv[2])})
now = time.perf_counter
end = now() + secs
last = now()
gaps = []
while last < end:
    t = now()
    if t - last > 5e-4:
        gaps.append(t - last)
    last = t
print(json.dumps(gaps))
"""


def bare_loop_stalls(seconds: float, cpu: int | None) -> list:
    """Gaps > 0.5 ms seen by a process doing nothing but read the clock: what the machine
    (scheduler, hypervisor) takes from a running process, whatever that process does."""
    argv = [sys.executable, "-c", _BARE_LOOP, str(seconds)] + ([str(cpu)] if cpu is not None else [])
    out = subprocess.run(argv, capture_output=True, text=True, timeout=seconds + 30, check=True)
    return json.loads(out.stdout)


def round_trip(n: int, seed: int, spin: bool) -> tuple[float, float]:
    """Echo between two processes with plain python-can: blocking recv, or recv(0) in a loop."""
    cfg = dbc.private_bus_config(seed)
    to = 0.0 if spin else 0.5
    code = ("import can,sys,time\n"
            f"b=can.Bus(**{cfg.kwargs()!r})\n"
            "end=time.time()+60\n"
            "while time.time()<end:\n"
            f"    m=b.recv({to})\n"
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
                give_up = t + 0.2
                while time.perf_counter() < give_up:
                    m = b.recv(0.0 if spin else 0.2)
                    if m is not None and m.arbitration_id == 2:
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
    print(f"scan-start lateness at a 1 ms scan, {secs:g} s each (goal: p99 <= 50 us with the plant, "
          f"no overrun)")
    i = 0
    pinned = len(os.sched_getaffinity(0)) >= 2
    modes = [("default: sleeps, then spins 200 us", (), (), (False, True)),
             ("--busy-wait --spin 50: reads the bus between scans, never sleeps", ("--busy-wait", "--spin", "50"),
              (), (False, True))]
    if pinned:
        cpus = sorted(os.sched_getaffinity(0))
        modes.append((f"--busy-wait --spin 50 --cpu {cpus[-1]}, plant --cpu {cpus[0]}",
                      ("--busy-wait", "--spin", "50", "--cpu", str(cpus[-1])), ("--cpu", str(cpus[0])), (True,)))
    for mode, fw_extra, plant_extra, plant_cases in modes:
        print(f"  {mode}")
        for with_plant in plant_cases:
            i += 1
            rep = lateness_run(secs, with_plant, seed + i, fw_extra, plant_extra)
            st = rep["stats"]
            pc = st["lateness_percentiles_ms"]
            label = "with the plant running" if with_plant else "controller alone      "
            print(f"    {label}: p50 {pc['p50'] * 1e3:6.1f} us  p99 {pc['p99'] * 1e3:6.1f} us  "
                  f"max {st['lateness_ms']['max'] * 1e3:8.1f} us  overruns {st['overruns']:3d}  "
                  f"scans {st['scans']}")
    cpu = sorted(os.sched_getaffinity(0))[-1]
    gaps = bare_loop_stalls(secs, cpu)
    over = [g for g in gaps if g > 1e-3]
    print(f"  the machine itself: a bare clock-reading loop on CPU {cpu}, no I/O, {secs:g} s: "
          f"{len(over)} stalls > 1 ms (max {max(gaps, default=0.0) * 1e3:.1f} ms), i.e. overruns "
          f"no scan engine on this machine can avoid")
    n = 2000 if args.quick else 10000
    print(f"lockstep at a 1 ms scan, {n} scans (goal >= 10 x real time)")
    for us in (0, 1000):
        speed, st = lockstep_run(n, seed + 10 + us // 1000, us)
        label = "--poll-spin 0    (blocking recv)" if us == 0 else f"--poll-spin {us} (default)     "
        print(f"  {label}: {speed:5.2f} x real time (mean cycle {st['cycle_time_ms']['avg'] * 1e3:.0f} us, "
              f"{st['lockstep_resends']} resends)")
    for spin in (False, True):
        p50, p99 = round_trip(2000, seed + 20 + spin, spin)
        label = "recv(0) in a loop" if spin else "blocking recv    "
        print(f"  raw python-can udp_multicast round trip, two processes, {label}: p50 {p50:4.0f} us, "
              f"p99 {p99:4.0f} us")


if __name__ == "__main__":
    main()
