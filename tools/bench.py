"""``pneumohil bench``: plant and controller as separate processes on the bus, N cycles,
recorded, and a report computed from the recorded frames.

The bench starts both nodes as child processes, waits until both are alive (their frames on the
bus), commands the cycles with a ControllerCommand frame, records every frame with python-can's
writers and stops everything it started, whatever happens.  With faults in the scenario the
nodes sit on two buses joined by a fault-injecting :class:`tools.relay.Relay`.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, replace

import can

import dbc
from plant import ParameterError, from_user_units
from tools.processes import NodeProcess, node_command
from tools.relay import Faults

__all__ = ["Scenario", "BenchError", "BenchResult", "run_bench", "analyse", "load_scenario"]

log = logging.getLogger(__name__)


class BenchError(RuntimeError):
    """The bench could not run (a node did not come up, bad scenario); the message says which."""


@dataclass(frozen=True)
class Scenario:
    params: dict = field(default_factory=dict)      #: cylinder parameters in user units
    period: float = 1e-3                             #: scan period [s]
    clock: str = "lockstep"
    extend: tuple = (0.355, 0.385)                   #: [m]
    retract: tuple = (0.045, 0.015)                  #: [m]
    cycles: int = 1
    dwell: float = 0.3                               #: [s]
    timeout: float = 120.0                           #: wall-clock limit of the whole run [s]
    bitrate: int = 500_000
    input_timeout: float = 0.05                      #: [s]
    watchdog_time: float | None = None               #: [s]; None: the controller's default
    flash_dir: str | None = None                     #: controller's emulated flash: coordinates from its table
    busy_wait: bool = False                          #: realtime: the controller never sleeps (own CPU)
    #: lockstep: the nodes busy-read the bus this long before blocking [s].  0 by default: the
    #: recorder must see every frame, and two spinning nodes starve it on a 2-core machine
    #: (at 12x real time it misses frames; at the 5x of blocking receives it keeps up)
    poll_spin: float = 0.0
    bus: dbc.BusConfig = field(default_factory=dbc.BusConfig)
    faults: Faults = field(default_factory=Faults)

    def validate(self) -> "Scenario":
        p = from_user_units(self.params)
        if not 1e-4 - 1e-12 <= self.period <= 0.1:
            raise ParameterError(f"scan period must be within 0.1..100 ms, got {self.period * 1e3:g} ms")
        if self.clock not in ("lockstep", "realtime"):
            raise ParameterError(f"clock must be lockstep or realtime, got {self.clock!r}")
        if not isinstance(self.cycles, int) or not 1 <= self.cycles <= 1000:
            raise ParameterError(f"cycles must be a whole number in 1..1000, got {self.cycles!r}")
        if not 0 <= self.dwell <= 60:
            raise ParameterError(f"dwell must be within 0..60 s, got {self.dwell!r}")
        if not self.timeout > 0:
            raise ParameterError(f"timeout must be > 0 s, got {self.timeout!r}")
        if self.bitrate <= 0:
            raise ParameterError(f"bitrate must be > 0, got {self.bitrate!r}")
        if self.busy_wait and self.clock != "realtime":
            raise ParameterError("busy_wait is for the realtime clock (lockstep waits on its inputs)")
        if not 0.0 <= self.poll_spin <= 0.1:
            raise ParameterError(f"poll spin must be within 0..100000 us, got {self.poll_spin * 1e6:g} us")
        p.validate_coordinates("extend", *self.extend)
        p.validate_coordinates("retract", *self.retract)
        self.faults.validate()
        self.bus.kwargs()
        return self


def load_scenario(path: str, base: Scenario | None = None) -> Scenario:
    """A scenario TOML: [bench] (clock, scan_period_ms, cycles, dwell_ms, timeout_s, extend,
    retract (mm), bitrate, input_timeout_ms), [params] (user units), [bus], [faults]
    (drop, delay_ms, corrupt, freeze_counter_at_s, kill_plant_at_s, kill_controller_at_s, seed);
    [bench] also takes busy_wait (true/false) and poll_spin_us."""
    from tools.commands.common import load_toml
    doc = load_toml(path)
    unknown = set(doc) - {"bench", "params", "bus", "faults"}
    if unknown:
        raise ParameterError(f"{path}: unknown table(s) {', '.join(sorted(unknown))}")
    s = base or Scenario()
    b = doc.get("bench", {})
    keys = {"clock", "scan_period_ms", "cycles", "dwell_ms", "timeout_s", "extend", "retract", "bitrate",
            "input_timeout_ms", "watchdog_time_ms", "busy_wait", "poll_spin_us"}
    if set(b) - keys:
        raise ParameterError(f"{path}: unknown [bench] key(s) {', '.join(sorted(set(b) - keys))}")
    ch = {}
    for k, (name, scale) in {"scan_period_ms": ("period", 1e-3), "dwell_ms": ("dwell", 1e-3),
                             "timeout_s": ("timeout", 1.0), "input_timeout_ms": ("input_timeout", 1e-3),
                             "watchdog_time_ms": ("watchdog_time", 1e-3), "poll_spin_us": ("poll_spin", 1e-6)}.items():
        if k in b:
            ch[name] = float(b[k]) * scale
    for k in ("clock", "cycles", "bitrate"):
        if k in b:
            ch[k] = b[k]
    if "busy_wait" in b:
        if not isinstance(b["busy_wait"], bool):
            raise ParameterError(f"{path}: [bench] busy_wait must be true or false")
        ch["busy_wait"] = b["busy_wait"]
    for k in ("extend", "retract"):
        if k in b:
            v = b[k]
            if not (isinstance(v, list) and len(v) == 2):
                raise ParameterError(f"{path}: [bench] {k} must be [x1, x2] in mm")
            ch[k] = (float(v[0]) * 1e-3, float(v[1]) * 1e-3)
    if "params" in doc:
        ch["params"] = dict(doc["params"])
    if "bus" in doc:
        extra = set(doc["bus"]) - {"interface", "channel", "bitrate", "port"}
        if extra:
            raise ParameterError(f"{path}: unknown [bus] key(s) {', '.join(sorted(extra))}")
        ch["bus"] = dbc.BusConfig(**doc["bus"])
    if "faults" in doc:
        f = doc["faults"]
        fk = {"drop": ("drop", 1.0), "corrupt": ("corrupt", 1.0), "delay_ms": ("delay", 1e-3),
              "freeze_counter_at_s": ("freeze_counter_at", 1.0), "kill_plant_at_s": ("kill_plant_at", 1.0),
              "kill_controller_at_s": ("kill_controller_at", 1.0), "seed": ("seed", None)}
        if set(f) - set(fk):
            raise ParameterError(f"{path}: unknown [faults] key(s) {', '.join(sorted(set(f) - set(fk)))}")
        ch["faults"] = Faults(**{fk[k][0]: (int(v) if fk[k][1] is None else float(v) * fk[k][1])
                                 for k, v in f.items()})
    return replace(s, **ch)


# -- recording -----------------------------------------------------------------------------------
class _Tap(can.Listener):
    """Keeps every frame, and follows the run live: strokes arrive when the end switch of the
    commanded direction closes after having been open during that stroke."""

    def __init__(self):
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[float, dict]] = {}
        self.strokes_done = 0
        self._dir = 0
        self._left = False
        self._counted = False

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append(msg)
        try:
            name, values = dbc.decode_message(msg)
        except dbc.DecodeError:
            return
        self.latest[name] = (msg.timestamp, values)
        if name == "ValveCommand" and values["Direction"] and values["Direction"] != self._dir:
            self._dir, self._left, self._counted = values["Direction"], False, False
        elif name == "PlantKinematics" and self._dir:
            at_end = values["EndExtended"] if self._dir == 1 else values["EndRetracted"]
            if not at_end:
                self._left = True
            elif self._left and not self._counted:
                self._counted = True
                self.strokes_done += 1


@dataclass
class BenchResult:
    scenario: Scenario
    report: dict
    log_path: str | None
    frames: list = field(repr=False, default_factory=list)


def _as_flashed(sc: Scenario) -> Scenario:
    """With a flashed table the controller brakes where the table says: report against that."""
    if not sc.flash_dir:
        return sc
    from firmware_sim.flash import FlashBanks
    t = FlashBanks(sc.flash_dir).table
    if t is None:
        return sc
    p = from_user_units(sc.params)
    try:
        e1, e2, r1, r2 = t.lookup(p.L, p.m, p.pm)
    except ValueError:
        return sc
    return replace(sc, extend=(e1, e2), retract=(r1, r2))


def _flash_args(sc: Scenario) -> list[str]:
    if not sc.flash_dir:
        return []
    p = from_user_units(sc.params)
    return ["--flash", sc.flash_dir, "--stroke", f"{p.L * 1e3:g}", "--mass", f"{p.m:g}",
            "--pressure", f"{p.pm * 1e-6:g}"]


def _cfg_dict(cfg: dbc.BusConfig) -> dict:
    return {k: getattr(cfg, k) for k in ("interface", "channel", "bitrate", "port") if getattr(cfg, k) is not None}


def _bus_args(cfg: dbc.BusConfig) -> list[str]:
    out = []
    for k in ("interface", "channel", "bitrate", "port"):
        v = getattr(cfg, k)
        if v is not None:
            out += [f"--{k}", str(v)]
    return out


def _plant_bus(cfg: dbc.BusConfig) -> dbc.BusConfig:
    """A second private bus beside ``cfg`` for the plant side of the relay."""
    import ipaddress
    kw = cfg.kwargs()
    if kw["interface"] != "udp_multicast":
        raise BenchError("faults on the wire need the embedded bus (the relay joins two udp_multicast groups)")
    group = ipaddress.IPv6Address(int(ipaddress.IPv6Address(kw["channel"])) ^ 0x8000)
    return dbc.BusConfig(channel=str(group), port=kw["port"] + 1 if kw["port"] < 65535 else kw["port"] - 1)


def _busy_wait_args(sc: Scenario) -> tuple[list, list]:
    """A busy-waiting controller gets a CPU of its own (the last one) and the plant another
    (the first), where there are two; otherwise they share what there is."""
    if not sc.busy_wait:
        return [], []
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return [], ["--busy-wait"]
    return ["--cpu", str(cpus[0])], ["--busy-wait", "--cpu", str(cpus[-1])]


def run_bench(sc: Scenario, log_path: str | None = None, progress=None) -> BenchResult:
    """Run the scenario; always stops every process it started."""
    sc.validate()
    params_args = [f"--param={k}={v}" for k, v in sc.params.items()]
    ctrl_cfg = sc.bus
    wire_faults = sc.faults.any_on_the_wire
    plant_cfg = _plant_bus(ctrl_cfg) if wire_faults else ctrl_cfg
    per_ms = f"{sc.period * 1e3:g}"
    spin = ["--poll-spin", f"{sc.poll_spin * 1e6:g}"]
    plant_cpu, fw_extra = _busy_wait_args(sc)
    plant = NodeProcess(node_command("plant", *_bus_args(plant_cfg), "--clock", sc.clock, "--period", per_ms,
                                     "--duration", str(sc.timeout + 10), *spin, *plant_cpu, *params_args), "plant")
    fw = NodeProcess(node_command(
        "firmware_sim", *_bus_args(ctrl_cfg), "--clock", sc.clock, "--period", per_ms, *spin, *fw_extra,
        "--extend", f"{sc.extend[0] * 1e3:g},{sc.extend[1] * 1e3:g}",
        "--retract", f"{sc.retract[0] * 1e3:g},{sc.retract[1] * 1e3:g}",
        "--dwell", f"{sc.dwell * 1e3:g}", "--input-timeout", f"{sc.input_timeout * 1e3:g}",
        *(["--watchdog-time", f"{sc.watchdog_time * 1e3:g}"] if sc.watchdog_time else []),
        *_flash_args(sc),
        "--duration", str(sc.timeout + 10)), "controller")
    tap = _Tap()
    events = []
    outcome = "incomplete"
    t0 = time.monotonic()
    bus = notifier = relay = None
    try:
        bus = dbc.open_bus(ctrl_cfg)
        writer = can.Logger(log_path) if log_path else None
        notifier = can.Notifier(bus, [tap] + ([writer] if writer else []), timeout=0.05)
        if wire_faults:
            relay_stats = tempfile.NamedTemporaryFile(prefix="pneumohil-relay-", suffix=".json", delete=False).name
            relay = NodeProcess(node_command(
                "tools.relay", "--controller-bus", json.dumps(_cfg_dict(ctrl_cfg)),
                "--plant-bus", json.dumps(_cfg_dict(plant_cfg)), "--faults", json.dumps(asdict(sc.faults)),
                "--stats", relay_stats, "--duration", str(sc.timeout + 10)), "relay").start()
        plant.start()
        fw.start()
        _wait_alive(tap, plant, fw, timeout=30.0)
        t_cmd = time.monotonic()
        seq = 1
        for _ in range(3):  # the command may be lost on a lossy wire; the controller de-duplicates
            _send(bus, "ControllerCommand", {"Command": 3, "CommandSeq": seq, "Cycles": sc.cycles,
                                             "PayloadMass": 0.0})
            time.sleep(0.01)
        killed = set()
        want = 2 * sc.cycles
        while True:
            now = time.monotonic()
            t_run = now - t_cmd
            if progress:
                progress(tap.strokes_done, want)
            for who, at, proc in (("plant", sc.faults.kill_plant_at, plant),
                                  ("controller", sc.faults.kill_controller_at, fw)):
                if at is not None and who not in killed and t_run >= at:
                    proc.proc.kill()
                    killed.add(who)
                    events.append(f"{who} killed by the scenario at {t_run:.3f} s")
            st = tap.latest.get("ControllerStatus")
            if st and st[1]["State"] == 2:
                outcome = "controller FAULT"
                break
            if tap.strokes_done >= want:
                outcome = "completed"
                break
            if not fw.alive():
                outcome = "controller process ended"
                break
            if not plant.alive() and "plant" not in killed:
                outcome = "plant process ended"
                break
            if now - t0 > sc.timeout:
                outcome = "timeout"
                break
            time.sleep(0.01)
        if outcome == "controller FAULT" or not plant.alive():
            time.sleep(0.15)   # let the status and last frames of the fault arrive
        if fw.alive():
            _send(bus, "ControllerCommand", {"Command": 4, "CommandSeq": 2, "Cycles": 0, "PayloadMass": 0.0})
            time.sleep(0.05)
    finally:
        fw.stop()
        plant.stop()
        if relay:
            relay.stop()
        if notifier:
            notifier.stop()   # also stops (flushes and closes) the log writer
        if bus:
            bus.shutdown()
    with tap.lock:
        frames = list(tap.frames)
    rep = analyse(frames, _as_flashed(sc))
    rep["outcome"] = outcome
    rep["events"] = events + [f"fault on the wire: {d}" for d in sc.faults.describe()
                              if not d.startswith("kill")]
    if relay:
        try:
            with open(relay_stats) as f:
                rep["relay"] = json.load(f)
        except (OSError, ValueError):
            rep["relay"] = {}
        finally:
            try:
                os.unlink(relay_stats)
            except OSError:
                pass
    rep["processes"] = {"plant": {"pid": plant.pid, "returncode": plant.proc.returncode, "alive": plant.alive()},
                        "controller": {"pid": fw.pid, "returncode": fw.proc.returncode, "alive": fw.alive()}}
    if relay:
        rep["processes"]["relay"] = {"pid": relay.pid, "returncode": relay.proc.returncode, "alive": relay.alive()}
    for name, proc in (("plant", plant), ("controller", fw)):
        err = proc.stderr.strip().splitlines()
        if err and proc.proc.returncode not in (0, -9, -15):
            rep["processes"][name]["stderr_tail"] = err[-5:]
    rep["explanation"] = _explain(rep, sc)
    return BenchResult(sc, rep, log_path, frames)


def _send(bus, name, signals):
    bus.send(dbc.make_message(name, signals))


def _wait_alive(tap: _Tap, plant: NodeProcess, fw: NodeProcess, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if "PlantKinematics" in tap.latest and "ControllerStatus" in tap.latest:
            return
        for proc, name in ((plant, "plant"), (fw, "controller")):
            if not proc.alive():
                proc.stop()
                raise BenchError(f"the {name} node exited with status {proc.proc.returncode} before it came up: "
                                 + (proc.stderr.strip().splitlines() or ["(no output)"])[-1])
        time.sleep(0.01)
    missing = [n for n, m in (("plant", "PlantKinematics"), ("controller", "ControllerStatus")) if m not in tap.latest]
    raise BenchError(f"no frames from the {' and the '.join(missing)} within {timeout:g} s: check the bus options")


# -- the report ------------------------------------------------------------------------------------
def _decode_all(frames):
    out, malformed, unknown = [], 0, 0
    ids = {m.frame_id for m in dbc.database().messages}
    for f in frames:
        try:
            name, v = dbc.decode_message(f)
        except dbc.DecodeError:
            if f.arbitration_id in ids:
                malformed += 1
            else:
                unknown += 1
            continue
        out.append((f.timestamp, name, v))
    return out, malformed, unknown


def analyse(frames: list, sc: Scenario) -> dict:
    """Everything the report says, from the recorded frames alone."""
    dec, malformed, unknown = _decode_all(frames)
    T = sc.period
    lock = sc.clock == "lockstep"
    valves = [(t, v) for t, n, v in dec if n == "ValveCommand"]
    kin = [(t, v) for t, n, v in dec if n == "PlantKinematics"]
    status = [(t, v) for t, n, v in dec if n == "ControllerStatus"]
    pstat = [(t, v) for t, n, v in dec if n == "PlantStatus"]
    t_first = frames[0].timestamp if frames else 0.0
    # a time base: the scan grid in lockstep (what the plant simulated), wall time in realtime
    if lock and valves:
        def tv(i):
            return valves[i][1]["ScanCounter"] * T
    else:
        def tv(i):
            return valves[i][0] - t_first
    strokes = []
    cur = None
    ki = 0
    last_pos = None
    for i, (t, v) in enumerate(valves):
        while ki < len(kin) and kin[ki][0] <= t:
            last_pos = kin[ki]
            ki += 1
        d = v["Direction"]
        if d and (cur is None or cur["dir"] != d):
            if cur is not None:
                strokes.append(cur)
            cur = {"dir": d, "i0": i, "t0": tv(i), "wall0": t, "brake": None, "end": None}
        if cur is None:
            continue
        if cur["brake"] is None and v["Phase"] == 2:
            cur["brake"] = (i, tv(i), t, last_pos)
    if cur is not None:
        strokes.append(cur)
    out = []
    for s in strokes:
        ext = s["dir"] == 1
        x1, x2 = sc.extend if ext else sc.retract
        t_next = None
        idx = strokes.index(s)
        if idx + 1 < len(strokes):
            t_next = strokes[idx + 1]["wall0"]
        ks = [(t, v) for t, v in kin if t >= s["wall0"] and (t_next is None or t < t_next)]
        xs = [v["Position"] * 1e-3 for _, v in ks]
        # rebound: the largest reverse travel while the stroke was under way
        reb, run = 0.0, None
        arrive_wall = None
        for (t, v), x in zip(ks, xs):
            u = x if ext else -x
            run = u if run is None else max(run, u)
            reb = max(reb, run - u)
            if arrive_wall is None and (v["EndExtended"] if ext else v["EndRetracted"]):
                arrive_wall = t
                break
        imp = None
        prev_count = None
        for t, v in pstat:
            if t < s["wall0"]:
                prev_count = v["ImpactCount"]
                continue
            if t_next is not None and t >= t_next:
                break
            if v["ImpactCount"] != prev_count and v["ImpactStop"] == (2 if ext else 1):
                imp = (t, v)
                break
            prev_count = v["ImpactCount"]
        row = {"direction": "extend" if ext else "retract", "x1_mm": x1 * 1e3, "x2_mm": x2 * 1e3,
               "reached": arrive_wall is not None,
               "impact_velocity_m_s": imp[1]["ImpactVelocity"] if imp else None,
               "rebound_mm": reb * 1e3}
        if arrive_wall is not None:
            if lock:
                j = next((k for k in range(s["i0"], len(valves)) if valves[k][0] >= arrive_wall), len(valves) - 1)
                row["stroke_time_s"] = tv(j) - s["t0"]
            else:
                row["stroke_time_s"] = arrive_wall - s["wall0"]
        if s["brake"] is not None:
            i, tb, wall_b, kpos = s["brake"]
            row["braking_start_time_s"] = tb - s["t0"]
            if kpos is not None:
                xb = kpos[1]["Position"] * 1e-3
                row["braking_start_position_mm"] = xb * 1e3
                row["switching_error_mm"] = (xb - x1) * 1e3 * (1 if ext else -1)
                # reaction: from the first kinematics frame past x1 to the valve frame that switched
                first_past = next((t for t, v in ks if (v["Position"] * 1e-3 >= x1 if ext else v["Position"] * 1e-3 <= x1)),
                                  None)
                if first_past is not None:
                    row["reaction_latency_ms"] = (wall_b - first_past) * 1e3
        out.append(row)
    # scan statistics, from the controller's status frames and the valve frames' arrival
    scan = {}
    if status:
        scan["max_scan_time_ms"] = max(v["MaxScanTime"] for _, v in status)
        scan["max_lateness_ms"] = max(v["MaxLateness"] for _, v in status)
        scan["overruns"] = status[-1][1]["OverrunCount"]
        last = status[-1][1]
        scan["final_state"] = ("STOP", "RUN", "FAULT")[last["State"]]
        scan["fault"] = _fault_name(last["FaultCode"])
        faults = [v for _, v in status if v["State"] == 2]
        if faults:
            scan["fault_seen"] = _fault_name(faults[0]["FaultCode"])
    if len(valves) > 1:
        gaps = sorted(valves[i + 1][0] - valves[i][0] for i in range(len(valves) - 1))
        scan["valve_interval_ms"] = {"p50": gaps[len(gaps) // 2] * 1e3, "p99": gaps[int(len(gaps) * 0.99)] * 1e3,
                                     "max": gaps[-1] * 1e3}
    # the wire
    dur = (frames[-1].timestamp - frames[0].timestamp) if len(frames) > 1 else 0.0
    bits = sum(dbc.frame_bits_worst_case(len(f.data), f.is_extended_id) for f in frames if len(f.data) <= 8)
    if lock and len(valves) > 1:
        # lockstep runs faster than real time: the load a real bus would carry is per simulated second
        dur = ((valves[-1][1]["ScanCounter"] - valves[0][1]["ScanCounter"]) & 0xFFFF) * T
    counters = [v["ScanCounter"] for _, v in valves]
    missing = sum(max(0, ((b - a) & 0xFFFF) - 1) for a, b in zip(counters, counters[1:]) if (b - a) & 0xFFFF < 0x8000)
    repeated = sum(1 for a, b in zip(counters, counters[1:]) if a == b)
    late = 0
    if not lock and len(valves) > 1:
        late = sum(1 for i in range(len(valves) - 1) if valves[i + 1][0] - valves[i][0] > 1.5 * T)
    wire = {"frames": len(frames), "duration_s": dur, "bitrate": sc.bitrate,
            "bus_load": (bits / dur / sc.bitrate) if dur > 0 else 0.0,
            "valve_frames_missing": missing, "valve_frames_repeated": repeated, "valve_frames_late": late,
            "malformed": malformed, "unknown": unknown,
            "plant_reported_malformed": pstat[-1][1]["MalformedCount"] if pstat else None}
    return {"clock": sc.clock, "scan_period_ms": T * 1e3, "cycles": sc.cycles, "strokes": out,
            "scan": scan, "wire": wire}


def _fault_name(code: int) -> str:
    from firmware_sim.states import FaultCode
    try:
        return FaultCode(code).name
    except ValueError:
        return f"code {code}"


def _explain(rep: dict, sc: Scenario) -> str:
    o = rep["outcome"]
    scan = rep.get("scan", {})
    if o == "completed":
        return f"{len(rep['strokes'])} strokes completed"
    if o == "controller FAULT":
        from firmware_sim.states import FaultCode
        name = scan.get("fault_seen", scan.get("fault", "?"))
        meaning = FaultCode[name].meaning if name in FaultCode.__members__ else name
        return f"the controller went to FAULT ({name}: {meaning}); the valve was de-energised"
    if o == "controller process ended":
        return "the controller process ended before the cycles were done" + (
            " (killed by the scenario)" if sc.faults.kill_controller_at is not None else "")
    if o == "plant process ended":
        return "the plant process ended before the cycles were done"
    if o == "timeout":
        return f"the cycles did not complete within {sc.timeout:g} s"
    return o
