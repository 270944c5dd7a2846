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
import math
import os
import shutil
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, replace

import can

import dbc
from dbc.face import Command, ControllerState, modulus
from dbc.errors import BenchError
from dbc.options import number, whole
from plant import ParameterError, from_user_units
from tools.processes import NodeProcess, node_command
from tools.recording import Recorder, check_log_path, foreign_frames, read_json
from tools.relay import Faults
from tools.report import (APPROACH_SLACK, DIRECTION_PERSISTS, _decode_all, _explain, _learned_x1, faults_not_fired,  # noqa: F401
                          _unsaturate_scan, analyse, unwrap_counter)

__all__ = ["Scenario", "BenchError", "BenchResult", "run_bench", "analyse", "load_scenario"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Scenario:
    params: dict = field(default_factory=dict)      #: cylinder parameters in user units
    period: float = 1e-3                             #: scan period [s]
    clock: str = "lockstep"
    #: braking start, end [m]; None: the table generator's rule for this cylinder, scan period
    #: and dwell (:func:`tools.table.coordinates_for`), so a run shows what the project computes
    extend: tuple | None = None
    retract: tuple | None = None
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
    #: a stroke whose largest impact on either cap (until the next stroke begins) exceeds this
    #: fails the run [m/s]
    max_impact: float = 0.15
    #: after the last arrival the run goes on this long (simulated time in lockstep), so that the
    #: last stroke's impacts after its arrival are in the report too [s]
    settle: float = 0.5
    #: the controller places its valve edges early by the valve's dead times (the cylinder's
    #: tau_on / tau_off, as a data sheet gives them) and the latency
    compensate: bool = False
    #: the controller learns the braking start from stroke to stroke (compensating as well); the
    #: record is kept in ``learned_dir`` (default: the flash directory)
    learn: bool = False
    learned_dir: str | None = None
    #: the timestamps of a recording (--log): "wall" (when the bench received each frame) or, in
    #: lockstep, "simulated" (each frame at its instant of simulated time, from the scan counters)
    log_time: str = "wall"
    #: run even when the contract's worst-case bus load at this scan and bitrate exceeds 100 %
    #: (a lockstep run on a virtual bus does not care; a real bus would lose frames)
    force_bus_load: bool = False

    def validate(self) -> "Scenario":
        """Every field of the right type, finite and in range, before anything starts."""
        if not isinstance(self.params, dict):
            raise ParameterError(f"params must be a table of cylinder parameters, got {self.params!r}")
        p = from_user_units(self.params)
        number("scan period", self.period, 1e-4 - 1e-12, 0.1, "s")
        if self.clock not in ("lockstep", "realtime"):
            raise ParameterError(f"clock must be lockstep or realtime, got {self.clock!r}")
        whole("cycles", self.cycles, 1, 1000)
        number("dwell", self.dwell, 0.0, 60.0, "s")
        number("timeout", self.timeout, 0.0, 3600.0, "s", lo_open=True)
        whole("bitrate", self.bitrate, *dbc.BITRATE_RANGE)
        number("input timeout", self.input_timeout, 0.0, 600.0, "s", lo_open=True)
        if self.watchdog_time is not None:
            number("watchdog time", self.watchdog_time, 0.0, 10.0, "s", lo_open=True)
        if not isinstance(self.busy_wait, bool):
            raise ParameterError(f"busy_wait must be true or false, got {self.busy_wait!r}")
        if self.busy_wait and self.clock != "realtime":
            raise ParameterError("busy_wait is for the realtime clock (lockstep waits on its inputs)")
        number("max impact", self.max_impact, 0.0, 10.0, "m/s", lo_open=True)
        number("settle", self.settle, 0.0, 60.0, "s")
        number("poll spin", self.poll_spin, 0.0, 0.1, "s")
        if self.log_time not in ("wall", "simulated"):
            raise ParameterError(f"log_time must be wall or simulated, got {self.log_time!r}")
        if self.log_time == "simulated" and self.clock != "lockstep":
            raise ParameterError("simulated-time recordings are for the lockstep clock (realtime is wall time)")
        for name in ("compensate", "learn", "force_bus_load"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.learned_dir is not None and not (isinstance(self.learned_dir, str) and self.learned_dir):
            raise ParameterError(f"learned_dir must be a directory name, got {self.learned_dir!r}")
        if self.learned_dir and not self.learn:
            raise ParameterError("learned_dir is for learn = true")
        if self.flash_dir is not None and not isinstance(self.flash_dir, str):
            raise ParameterError(f"flash_dir must be a directory name, got {self.flash_dir!r}")
        if self.flash_dir and not os.path.isdir(self.flash_dir):
            raise ParameterError(f"flash directory {self.flash_dir!r} does not exist (install a table into it "
                                 "first: pneumohil table install IMAGE --flash DIR)")
        for name in ("extend", "retract"):
            v = getattr(self, name)
            if v is None:               # computed for the cylinder (resolve_coordinates)
                continue
            if not (isinstance(v, (tuple, list)) and len(v) == 2):
                raise ParameterError(f"{name} must be (x1, x2), got {v!r}")
            for a in v:
                number(f"{name} coordinate", a, 0.0, 2.0, "m")
            if not self.flash_dir:   # with a flashed table the controller's coordinates are the table's
                p.validate_coordinates(name, *v)
        self.faults.validate()
        self.bus.kwargs()
        load = self.bus_load()
        if load > 1.0 and not self.force_bus_load:
            raise ParameterError(f"a {self.period * 1e3:g} ms scan at {(self.bus.bitrate or self.bitrate) // 1000:g} kbit/s needs "
                                 f"{load:.0%} of the bus (worst-case stuffing): it does not fit; a slower scan or a "
                                 "faster bitrate, or force_bus_load (--force-bus-load) to run it anyway")
        return self

    def bus_load(self) -> float:
        """The contract's worst-case bus load at this scan period and bitrate (a fraction)."""
        per = self.period * 1e3
        over = {"ValveCommand": per}
        bitrate = self.bus.bitrate or self.bitrate
        if self.clock == "lockstep":
            over["PlantKinematics"] = per     # answered every scan
        return dbc.bus_load(bitrate, over)["total"]


def resolve_coordinates(sc: Scenario) -> tuple[Scenario, str]:
    """The scenario with its coordinates filled in, and a sentence saying where they come from."""
    if sc.flash_dir:
        return sc, "from the controller's flashed table"
    if sc.extend is not None and sc.retract is not None:
        return sc, "as given"
    given = "extend" if sc.extend is not None else "retract" if sc.retract is not None else None
    from tools.table import coordinates_for
    p = from_user_units(sc.params)
    latency = 0.0 if sc.clock == "lockstep" else 0.2e-3
    if sc.compensate or sc.learn:
        # the controller places its edges early by the valve's dead times itself: it needs the
        # coordinates where the spool should move, i.e. those of the same valve switching at once
        # (the generator's rule for the real valve has the dead times in them already)
        p = replace(p, tau_on=0.0, tau_off=0.0)
    e, r, info = coordinates_for(p, scan_period=sc.period, latency=latency, dwell=sc.dwell)
    um = lambda c: tuple(round(v * 1e3, 3) * 1e-3 for v in c)  # noqa: E731  (what the controller is told)
    sc = replace(sc, extend=sc.extend or um(e), retract=sc.retract or um(r))
    if given:
        other = "retract" if given == "extend" else "extend"
        k = 1 if other == "retract" else 0
        note = (f"{given} as given; {other} computed for this cylinder by the table generator's rule (it "
                f"promises at most {info['max_impact_m_s'][k]:.3f} m/s for that stroke)")
    else:
        note = (f"computed for this cylinder by the table generator's rule (cycles with a {sc.dwell * 1e3:g} ms "
                f"dwell, {sc.period * 1e3:g} ms scan): it promises at most "
                f"{max(info['max_impact_m_s']):.3f} m/s at either cap")
    return sc, note


def load_scenario(path: str, base: Scenario | None = None) -> Scenario:
    """A scenario TOML: [bench] (clock, scan_period_ms, cycles, dwell_ms, timeout_s, extend,
    retract (mm), bitrate, input_timeout_ms), [params] (user units), [bus], [faults]
    (drop, delay_ms, corrupt, freeze_counter_at_s, kill_plant_at_s, kill_controller_at_s, seed);
    [bench] also takes busy_wait (true/false) and poll_spin_us."""
    from tools.commands.common import load_toml
    doc = load_toml(path, "--scenario")
    unknown = set(doc) - {"bench", "params", "bus", "faults"}
    if unknown:
        raise ParameterError(f"{path}: unknown table(s) {', '.join(sorted(unknown))}")
    for t in ("bench", "params", "bus", "faults"):
        if t in doc and not isinstance(doc[t], dict):
            raise ParameterError(f"{path}: [{t}] must be a table, got {doc[t]!r}")
    s = base or Scenario()
    b = doc.get("bench", {})
    keys = {"clock", "scan_period_ms", "cycles", "dwell_ms", "timeout_s", "extend", "retract", "bitrate",
            "input_timeout_ms", "watchdog_time_ms", "busy_wait", "poll_spin_us", "max_impact_m_s", "settle_s"}
    if set(b) - keys:
        raise ParameterError(f"{path}: unknown [bench] key(s) {', '.join(sorted(set(b) - keys))}")
    ch = {}
    for k, (name, scale) in {"scan_period_ms": ("period", 1e-3), "dwell_ms": ("dwell", 1e-3),
                             "timeout_s": ("timeout", 1.0), "input_timeout_ms": ("input_timeout", 1e-3),
                             "watchdog_time_ms": ("watchdog_time", 1e-3), "poll_spin_us": ("poll_spin", 1e-6),
                             "max_impact_m_s": ("max_impact", 1.0), "settle_s": ("settle", 1.0)}.items():
        if k in b:
            ch[name] = number(f"{path}: [bench] {k}", b[k]) * scale
    if "clock" in b:
        ch["clock"] = b["clock"]
    for k in ("cycles", "bitrate"):
        if k in b:
            ch[k] = whole(f"{path}: [bench] {k}", b[k])
    if "busy_wait" in b:
        if not isinstance(b["busy_wait"], bool):
            raise ParameterError(f"{path}: [bench] busy_wait must be true or false")
        ch["busy_wait"] = b["busy_wait"]
    for k in ("extend", "retract"):
        if k in b:
            v = b[k]
            if not (isinstance(v, list) and len(v) == 2):
                raise ParameterError(f"{path}: [bench] {k} must be [x1, x2] in mm")
            ch[k] = tuple(number(f"{path}: [bench] {k}", a, 0.0, 2000.0, "mm") * 1e-3 for a in v)
    if "params" in doc:
        from tools.commands.common import _numbers_from_file
        if not isinstance(doc["params"], dict):
            raise ParameterError(f"{path}: [params] must be a table")
        _numbers_from_file(doc["params"], f"{path}: [params]")
        ch["params"] = dict(doc["params"])
    if "bus" in doc:
        ch["bus"] = dbc.BusConfig(**dbc.validate_bus_table(doc["bus"], path), source=path)
        if ch["bus"].bitrate is not None:
            ch["bitrate"] = ch["bus"].bitrate        # one bitrate: the bus's (the report and the load use it)
    if "faults" in doc:
        f = doc["faults"]
        fk = {"drop": ("drop", 1.0), "corrupt": ("corrupt", 1.0), "delay_ms": ("delay", 1e-3),
              "freeze_counter_at_s": ("freeze_counter_at", 1.0), "kill_plant_at_s": ("kill_plant_at", 1.0),
              "kill_controller_at_s": ("kill_controller_at", 1.0), "seed": ("seed", None)}
        if set(f) - set(fk):
            raise ParameterError(f"{path}: unknown [faults] key(s) {', '.join(sorted(set(f) - set(fk)))}")
        ch["faults"] = Faults(**{fk[k][0]: (whole(f"{path}: [faults] {k}", v) if fk[k][1] is None
                                            else number(f"{path}: [faults] {k}", v) * fk[k][1])
                                 for k, v in f.items()})
    return replace(s, **ch)


# -- recording -----------------------------------------------------------------------------------
class _Tap(can.Listener):
    """Keeps every frame, and follows the run live: strokes arrive when the end switch of the
    commanded direction closes after having been open during that stroke, and stays closed for
    :attr:`HOLD` kinematics frames in a row (a piston at its cap stays there for the dwell; one
    corrupted frame with its end bit flipped is no arrival, so it never ends a run early); a
    stroke the controller turns from at once (no dwell) arrived if its end switch was closed
    in the frame before the turn."""

    #: kinematics frames in a row with the end switch closed that make an arrival
    HOLD = 2

    def __init__(self):
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[float, dict]] = {}
        self.strokes_done = 0
        self._dir = 0
        self._left = False
        self._counted = False
        self._closed = 0

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append(msg)
        try:
            name, values = dbc.decode_message(msg)
        except dbc.DecodeError:
            return
        self.latest[name] = (msg.timestamp, values)
        if name == "ValveCommand" and values["Direction"] and values["Direction"] != self._dir:
            if self._dir and self._left and not self._counted and self._closed:
                self.strokes_done += 1      # the controller turned at once (no dwell): it had arrived
            self._dir, self._left, self._counted, self._closed = values["Direction"], False, False, 0
        elif name == "PlantKinematics" and self._dir:
            at_end = values["EndExtended"] if self._dir == 1 else values["EndRetracted"]
            if not at_end:
                self._left, self._closed = True, 0
            elif self._left and not self._counted:
                self._closed += 1
                if self._closed >= self.HOLD:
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
    p = from_user_units(sc.params)
    try:
        e1, e2, r1, r2 = t.lookup(p.L, p.m, p.pm)
    except (AttributeError, ValueError):   # no table, or outside its axes: the controller refuses
        return replace(sc, extend=(math.nan, math.nan), retract=(math.nan, math.nan))
    return replace(sc, extend=(e1, e2), retract=(r1, r2))


def _flash_args(sc: Scenario) -> list[str]:
    if not sc.flash_dir:
        return []
    p = from_user_units(sc.params)
    # the bench's impact limit is the controller's for a table's promise too
    return ["--flash", sc.flash_dir, "--mass", f"{p.m:g}", "--pressure", f"{p.pm * 1e-6:g}",
            "--max-impact", f"{sc.max_impact:g}"]


def _cylinder_args(sc: Scenario) -> list[str]:
    """The stroke and dead length the controller checks every coordinate against (always: a
    controller without them checks against the paper's 400 mm)."""
    p = from_user_units(sc.params)
    return ["--stroke", f"{p.L * 1e3:g}", "--x01", f"{p.x01 * 1e3:g}"]


def _learning_args(sc: Scenario) -> list[str]:
    """The controller's compensation and learning options: the valve's dead times as its data
    sheet gives them (the cylinder's), the latency of the bench's bus (none in lockstep)."""
    if not (sc.compensate or sc.learn):
        return []
    p = from_user_units(sc.params)
    latency = 0.0 if sc.clock == "lockstep" else 0.2
    out = ["--compensate", "--latency", f"{latency:g}", "--tau-on", f"{p.tau_on * 1e3:g}",
           "--tau-off", f"{p.tau_off * 1e3:g}"]
    if sc.learn:
        out += ["--learn"]
        d = sc.learned_dir or sc.flash_dir
        if d:
            out += ["--learned-dir", d]
    return out


def _valve_name(sc: Scenario) -> str:
    """The valve of the bench's cylinder, for the controller's outputs."""
    from dbc.valves import VALVE_NAMES
    return VALVE_NAMES[from_user_units(sc.params).valve]


def _coordinate_args(sc: Scenario) -> list[str]:
    if sc.flash_dir:
        return []
    return ["--extend", f"{sc.extend[0] * 1e3:.6f},{sc.extend[1] * 1e3:.6f}",
            "--retract", f"{sc.retract[0] * 1e3:.6f},{sc.retract[1] * 1e3:.6f}"]


def _cfg_dict(cfg: dbc.BusConfig) -> dict:
    out = {k: getattr(cfg, k) for k in dbc.bus.BUS_FIELDS if getattr(cfg, k) is not None}
    if cfg.extra:
        out["extra"] = dict(cfg.extra)
    return out


def _bus_args(cfg: dbc.BusConfig) -> list[str]:
    """The options that open the same bus in a node process (python-can's spelling)."""
    out = []
    for k in dbc.bus.BUS_FIELDS:
        v = getattr(cfg, k)
        if v is not None:
            out += [f"--{k}", str(v)]
    if cfg.extra:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in sorted(cfg.extra.items()))]
    if not out:
        # the bench resolved the bus (python-can's configuration, or the embedded default): the
        # nodes must open that one, not look again
        kw = cfg.kwargs()
        out = ["--interface", kw["interface"], "--channel", str(kw["channel"])]
        if "port" in kw:
            out += ["--port", str(kw["port"])]
    return out


def _plant_bus(cfg: dbc.BusConfig) -> dbc.BusConfig:
    """A second private bus beside ``cfg`` for the plant side of the relay."""
    import ipaddress
    kw = cfg.kwargs()
    if kw["interface"] != "udp_multicast":
        raise ParameterError("faults on the wire need the embedded bus (the relay joins two udp_multicast groups)")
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
    """Run the scenario; always stops every process it started (and a bench that is itself
    killed takes them with it: :func:`dbc.nodecli.die_with_parent`)."""
    sc.validate()
    if log_path:
        check_log_path(log_path)
    sc, coords_note = resolve_coordinates(sc)
    params_args = [f"--param={k}={v}" for k, v in sc.params.items()]
    ctrl_cfg = sc.bus
    wire_faults = sc.faults.any_on_the_wire
    plant_cfg = _plant_bus(ctrl_cfg) if wire_faults else ctrl_cfg
    per_ms = f"{sc.period * 1e3:g}"
    spin = ["--poll-spin", f"{sc.poll_spin * 1e6:g}"]
    plant_cpu, fw_extra = _busy_wait_args(sc)
    work = tempfile.mkdtemp(prefix="pneumohil-bench-")
    stats = {n: os.path.join(work, f"{n}.json") for n in ("plant", "controller", "relay")}
    plant = NodeProcess(node_command("plant", *_bus_args(plant_cfg), "--clock", sc.clock, "--scan-period", per_ms,
                                     "--duration", str(sc.timeout + 10), "--stats", stats["plant"], *spin,
                                     *plant_cpu, *params_args), "plant")
    fw = NodeProcess(node_command(
        "firmware_sim", *_bus_args(ctrl_cfg), "--clock", sc.clock, "--scan-period", per_ms, *spin, *fw_extra,
        *_coordinate_args(sc),
        "--dwell", f"{sc.dwell * 1e3:g}", "--input-timeout", f"{sc.input_timeout * 1e3:g}",
        *(["--watchdog-time", f"{sc.watchdog_time * 1e3:g}"] if sc.watchdog_time else []),
        *_cylinder_args(sc), *_flash_args(sc), *_learning_args(sc), "--stats", stats["controller"],
        "--valve", _valve_name(sc), "--duration", str(sc.timeout + 10)), "controller")
    tap = _Tap()
    own: list[tuple[int, bytes]] = []   # the frames the bench sent: anything else is someone else's
    events = []
    outcome = "incomplete"
    t0 = time.monotonic()
    bus = recorder = relay = None
    ran = False
    killed = set()
    t_cmd, t_end = t0, None
    try:
        bus = dbc.open_bus(ctrl_cfg)
        writer = None
        # a candump .log names its channel: the bus's own (python-can writes "vcan0" on any bus)
        log_extra = {"channel": str(ctrl_cfg.kwargs()["channel"])} if log_path and log_path.lower().endswith(".log") \
            else {}
        if log_path and sc.log_time == "wall":
            writer = can.Logger(log_path, **log_extra)
        recorder = Recorder(bus, [tap] + ([writer] if writer else [])).start()
        if wire_faults:
            relay = NodeProcess(node_command(
                "tools.relay", "--controller-bus", json.dumps(_cfg_dict(ctrl_cfg)),
                "--plant-bus", json.dumps(_cfg_dict(plant_cfg)), "--faults", json.dumps(asdict(sc.faults)),
                "--stats", stats["relay"], "--duration", str(sc.timeout + 10)), "relay").start()
        plant.start()
        fw.start()
        _wait_alive(tap, plant, fw, timeout=30.0, recorder=recorder)
        t_cmd = time.monotonic()
        seq = 1
        for _ in range(3):  # the command may be lost on a lossy wire; the controller de-duplicates
            own.append(_send(bus, "ControllerCommand", {"Command": int(Command.RUN_CYCLES), "CommandSeq": seq, "Cycles": sc.cycles,
                                                        "PayloadMass": 0.0}))
            time.sleep(0.01)
        want = 2 * sc.cycles
        seen_run = False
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
            if recorder.error is not None:
                outcome = "recorder failed"
                events.append(f"the recorder failed: {type(recorder.error).__name__}: {recorder.error}")
                break
            st = tap.latest.get("ControllerStatus")
            if st and st[1]["State"] == ControllerState.FAULT:
                outcome = "controller FAULT"
                break
            if st and st[1]["State"] == ControllerState.STOP and st[1]["FaultCode"] and t_run > 0.2 and tap.strokes_done == 0:
                outcome = "controller refused"
                break
            if tap.strokes_done >= want:
                outcome = "completed"
                _settle(tap, sc, fw, plant)
                break
            if st and st[1]["State"] == ControllerState.RUN:
                seen_run = True
            elif st and st[1]["State"] == ControllerState.STOP and seen_run:
                outcome = "controller stopped"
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
        t_end = time.monotonic() - t_cmd
        if outcome in ("controller FAULT", "controller stopped") or not plant.alive():
            time.sleep(0.15)   # let the status and last frames of the fault arrive
        if fw.alive():
            own.append(_send(bus, "ControllerCommand", {"Command": int(Command.STOP), "CommandSeq": 2, "Cycles": 0,
                                                        "PayloadMass": 0.0}))
            time.sleep(0.05)
        ran = True
    finally:
        fw.stop()
        plant.stop()
        if relay:
            relay.stop()
        if recorder:
            recorder.stop()   # also stops (flushes and closes) the log writer
        if bus:
            bus.shutdown()
        if not ran:           # an error or Ctrl-C: the nodes' statistics are of no use now
            shutil.rmtree(work, ignore_errors=True)
    # the nodes' statistics, read before anything else can fail: the directory never stays behind
    nodes = {n: read_json(stats[n]) for n in ("plant", "controller")}
    relay_stats = read_json(stats["relay"]) if relay else None
    shutil.rmtree(work, ignore_errors=True)
    with tap.lock:
        frames = list(tap.frames)
    if log_path and sc.log_time == "simulated":
        _write_simulated(log_path, frames, sc.period, log_extra)
    rep = analyse(frames, _as_flashed(sc))
    # a timed fault the scenario asked for that never came (its instant after the run's end:
    # lockstep runs faster than real time) is no clean run: the scenario did not happen as written.
    # What fired: the processes killed, the counters the relay froze
    fired = {f"kill_{who}_at" for who in killed} | (
        {"freeze_counter_at"} if (relay_stats or {}).get("frozen") else set())
    unfired = faults_not_fired(sc.faults, fired, t_end)
    events += unfired
    if outcome == "completed" and not all(r["ok"] for r in rep["strokes"]):
        outcome = "impact limit exceeded"
    if outcome == "completed" and unfired:
        outcome = "fault not fired"
    rep["outcome"] = outcome
    rep["coordinates"] = coords_note
    rep["wire"]["bus"] = ctrl_cfg.describe()
    rep["wire"]["malformed_datagrams"] = sum(recorder.malformed.values())
    rep["wire"]["malformed_reasons"] = dict(recorder.malformed)
    rep["events"] = events + [f"fault on the wire: {d}" for d in sc.faults.describe()
                              if not d.startswith("kill")]
    if relay:
        rep["relay"] = relay_stats
    rep["nodes"] = {n: {k: v for k, v in r.items() if k in ("stats", "network", "commands_refused", "uds",
                                                            "state", "fault", "table")}
                    for n, r in nodes.items() if r}
    rep["foreign_frames"] = foreign_frames(frames, own, sc.clock, nodes.get("plant"))
    ctl = nodes.get("controller") or {}
    _unsaturate_scan(rep["scan"], ctl.get("stats"))
    _learned_x1(rep["strokes"], ctl.get("learning"))
    rep["compensation"] = ctl.get("compensation")
    rep["learning"] = ctl.get("learning")
    rep["processes"] = {"plant": {"pid": plant.pid, "returncode": plant.proc.returncode, "alive": plant.alive()},
                        "controller": {"pid": fw.pid, "returncode": fw.proc.returncode, "alive": fw.alive()}}
    if relay:
        rep["processes"]["relay"] = {"pid": relay.pid, "returncode": relay.proc.returncode, "alive": relay.alive()}
    for name, proc in (("plant", plant), ("controller", fw)):
        err = proc.stderr.strip().splitlines()
        if err and proc.proc.returncode not in (0, -9, -15):
            rep["processes"][name]["stderr_tail"] = err[-5:]
    rep["explanation"] = _explain(rep, sc)
    return BenchResult(sc, rep, log_path, frames)   # the scenario as run: its coordinates filled in


def _write_simulated(path: str, frames: list, period: float, extra: dict) -> None:
    """The recording with every frame at its simulated time (lockstep), written after the run."""
    from tools.report import simulated_times
    with can.Logger(path, **extra) as w:
        for f, t in zip(frames, simulated_times(frames, period)):
            w.on_message_received(can.Message(timestamp=float(t), arbitration_id=f.arbitration_id,
                                              is_extended_id=f.is_extended_id, data=f.data, dlc=f.dlc,
                                              channel=f.channel, is_error_frame=f.is_error_frame))


def _settle(tap: "_Tap", sc: Scenario, fw: NodeProcess, plant: NodeProcess) -> None:
    """Let the run go on for ``sc.settle`` after the last arrival (simulated time in lockstep:
    the scan counter), so that the impacts after it are recorded; bounded in wall time."""
    if sc.settle <= 0:
        return
    start = tap.latest.get("ValveCommand")
    end_wall = time.monotonic() + (sc.settle if sc.clock == "realtime" else sc.settle + 5.0)
    while time.monotonic() < end_wall and fw.alive() and plant.alive():
        if sc.clock == "lockstep" and start is not None:
            now = tap.latest["ValveCommand"][1]["ScanCounter"]
            if ((now - start[1]["ScanCounter"]) % modulus("ValveCommand", "ScanCounter")) * sc.period >= sc.settle:
                return
        time.sleep(0.005)


def _send(bus, name, signals) -> tuple[int, bytes]:
    msg = dbc.make_message(name, signals)
    bus.send(msg)
    return msg.arbitration_id, bytes(msg.data)


def _wait_alive(tap: _Tap, plant: NodeProcess, fw: NodeProcess, timeout: float, recorder=None) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if "PlantKinematics" in tap.latest and "ControllerStatus" in tap.latest:
            return
        if recorder is not None and recorder.error is not None:
            raise BenchError(f"the recorder failed: {type(recorder.error).__name__}: {recorder.error}")
        for proc, name in ((plant, "plant"), (fw, "controller")):
            if not proc.alive():
                proc.stop()
                raise BenchError(f"the {name} node exited with status {proc.proc.returncode} before it came up: "
                                 + (proc.stderr.strip().splitlines() or ["(no output)"])[-1])
        time.sleep(0.01)
    missing = [n for n, m in (("plant", "PlantKinematics"), ("controller", "ControllerStatus")) if m not in tap.latest]
    raise BenchError(f"no frames from the {' and the '.join(missing)} within {timeout:g} s: check the bus options")


# -- the report ------------------------------------------------------------------------------------
