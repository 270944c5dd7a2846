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
from dbc.face import Command, ControllerState, ValvePhase, modulus, span
from dbc.errors import BenchError
from dbc.options import number, whole
from plant import ParameterError, from_user_units
from tools.processes import NodeProcess, node_command
from tools.recording import Recorder, check_log_path, foreign_frames, read_json
from tools.relay import Faults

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
            raise ParameterError(f"a {self.period * 1e3:g} ms scan at {self.bitrate // 1000:g} kbit/s needs "
                                 f"{load:.0%} of the bus (worst-case stuffing): it does not fit; a slower scan or a "
                                 "faster bitrate, or force_bus_load (--force-bus-load) to run it anyway")
        return self

    def bus_load(self) -> float:
        """The contract's worst-case bus load at this scan period and bitrate (a fraction)."""
        per = self.period * 1e3
        over = {"ValveCommand": per}
        if self.clock == "lockstep":
            over["PlantKinematics"] = per     # answered every scan
        return dbc.bus_load(self.bitrate, over)["total"]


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
    doc = load_toml(path)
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
        ch["params"] = dict(doc["params"])
    if "bus" in doc:
        ch["bus"] = dbc.BusConfig(**dbc.validate_bus_table(doc["bus"], path), source=path)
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
    return ["--flash", sc.flash_dir, "--stroke", f"{p.L * 1e3:g}", "--mass", f"{p.m:g}",
            "--pressure", f"{p.pm * 1e-6:g}", "--x01", f"{p.x01 * 1e3:g}"]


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
        out += ["--learn", "--stroke", f"{p.L * 1e3:g}", "--x01", f"{p.x01 * 1e3:g}"]
        d = sc.learned_dir or sc.flash_dir
        if d:
            out += ["--learned-dir", d]
    return out


def _valve_name(sc: Scenario) -> str:
    """The valve of the bench's cylinder, for the controller's outputs."""
    from plant.params import VALVE_CODES
    code = from_user_units(sc.params).valve
    return next(k for k, v in VALVE_CODES.items() if v == code)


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
        *_flash_args(sc), *_learning_args(sc), "--stats", stats["controller"],
        "--valve", _valve_name(sc), "--duration", str(sc.timeout + 10)), "controller")
    tap = _Tap()
    own: list[tuple[int, bytes]] = []   # the frames the bench sent: anything else is someone else's
    events = []
    outcome = "incomplete"
    t0 = time.monotonic()
    bus = recorder = relay = None
    ran = False
    try:
        bus = dbc.open_bus(ctrl_cfg)
        writer = None
        if log_path:
            # a candump .log names its channel: the bus's own (python-can writes "vcan0" on any bus)
            extra = {"channel": str(ctrl_cfg.kwargs()["channel"])} if log_path.lower().endswith(".log") else {}
            writer = can.Logger(log_path, **extra)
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
        killed = set()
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
    rep = analyse(frames, _as_flashed(sc))
    if outcome == "completed" and not all(r["ok"] for r in rep["strokes"]):
        outcome = "impact limit exceeded"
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


def unwrap_counter(values, bits: int = 16) -> list[int]:
    """A wrapping counter (``bits`` wide) as a count that keeps rising: each step is taken modulo
    2**bits (a step back of less than half the range counts as a repeat/stale frame, 0)."""
    out, total, prev = [], 0, None
    half = 1 << (bits - 1)
    mod = 1 << bits
    for v in values:
        if prev is not None:
            d = (v - prev) % mod
            total += d if d < half else 0
        out.append(total)
        prev = v
    return out


#: how much slower than its last position frame's speed a piston may hit a cap, per millisecond
#: between two position frames [m/s]: the braking of one frame interval (at most ~0.01 m/s in
#: 1 ms here; a 10 ms scan in lockstep allows 0.2 m/s, a weaker cross-check)
APPROACH_SLACK = 0.02

#: a new direction opens a stroke only when this many valve frames in a row say it (a stroke
#: lasts hundreds of scans; a foreign frame that slipped through the sequence check does not)
DIRECTION_PERSISTS = 3


def _stroke_windows(valves):
    """Strokes from the valve frames: a stroke begins with the first frame of a new direction
    and its window runs to the next stroke's first frame.  -> [(direction, first index)]"""
    out, cur = [], 0
    for i, (t, v) in enumerate(valves):
        d = v["Direction"]
        if d and d != cur and all(w["Direction"] == d for _, w in valves[i:i + DIRECTION_PERSISTS]):
            out.append((d, i))
            cur = d
    return out


def _stroke_report(ext, x1, x2, cap, valves, i0, i1, kin, pstat, status_before, tv, lock, max_impact,
                   frame_interval=1e-3):
    """One stroke's row, from the frames of its window (valve frames i0..i1-1)."""
    wall0 = valves[i0][0]
    wall1 = valves[i1][0] if i1 < len(valves) else float("inf")
    ks = [(t, v) for t, v in kin if wall0 <= t < wall1]
    own = (lambda v: v["EndExtended"]) if ext else (lambda v: v["EndRetracted"])
    sgn = 1.0 if ext else -1.0
    # before the arrival: the largest reverse travel; after it: the travel back from the cap
    # and, from the same frames, the speed with which the piston came to either cap each time:
    # the last position frame before a switch closes (a cross-check of the plant's impact
    # reports, which carry no counter of their own and can be forged or lost)
    reb, run, arrive, back = 0.0, None, None, 0.0
    approach = []
    slack = APPROACH_SLACK * max(1.0, frame_interval / 1e-3)
    prev_v = None
    prev_at = None
    for t, v in ks:
        x = v["Position"] * 1e-3
        at = bool(v["EndExtended"] or v["EndRetracted"])
        if at and prev_at is False and prev_v is not None:
            approach.append(abs(prev_v["Velocity"]))
        prev_v, prev_at = v, at
        if arrive is None:
            u = sgn * x
            run = u if run is None else max(run, u)
            reb = max(reb, run - u)
            if own(v):
                arrive = (t, v)
        else:
            back = max(back, sgn * (cap - x))
    # impacts on either stop, from the plant's status frames (count deltas modulo the counter)
    prev = status_before
    impacts, vmax, first = 0, None, None
    for t, v in pstat:
        if not wall0 <= t < wall1:
            continue
        n = v["ImpactCount"]
        d = 0 if prev is None else (n - prev) % modulus("PlantStatus", "ImpactCount")
        prev = n
        if d == 0:
            continue
        impacts += d
        vi = v["ImpactVelocity"]
        vmax = vi if vmax is None else max(vmax, vi)
        if first is None and v["ImpactStop"] == (2 if ext else 1):
            first = vi
    if first is None and arrive is not None:     # the switch closed before the piston touched
        first = abs(arrive[1]["Velocity"])
    if first is not None and approach:
        # an impact report slower than the approach the position frames show by more than the
        # last scan's braking could explain is not believed (a forged or stale PlantStatus)
        first = max(first, approach[0] - slack)
    if first is not None:
        vmax = first if vmax is None else max(vmax, first)
    if approach:
        vmax = max(vmax or 0.0, max(approach) - slack)
    row = {"direction": "extend" if ext else "retract", "x1_mm": x1 * 1e3, "x2_mm": x2 * 1e3,
           "reached": arrive is not None, "impact_velocity_m_s": first, "max_impact_m_s": vmax,
           "impacts": impacts, "rebound_mm": reb * 1e3,
           "travel_back_mm": back * 1e3 if arrive is not None else None,
           "stroke_time_s": None, "braking_start_time_s": None, "braking_start_position_mm": None,
           "switching_error_mm": None, "reaction_latency_ms": None}
    if arrive is not None:
        if lock:
            j = next((k for k in range(i0, len(valves)) if valves[k][0] >= arrive[0]), len(valves) - 1)
            row["stroke_time_s"] = tv(j) - tv(i0)
        else:
            row["stroke_time_s"] = arrive[0] - wall0
    brake = next((k for k in range(i0, i1) if valves[k][1]["Phase"] == ValvePhase.BRAKING), None)
    if brake is not None:
        # a timestamped edge switches the valve EdgeOffset after its frame
        edge = valves[brake][1].get("EdgeOffset", 0) * 1e-6
        row["braking_start_time_s"] = tv(brake) - tv(i0) + edge
        seen = [(t, v) for t, v in ks if t <= valves[brake][0]]
        if seen:
            xb = seen[-1][1]["Position"] * 1e-3 + seen[-1][1]["Velocity"] * edge
            row["braking_start_position_mm"] = xb * 1e3
            row["switching_error_mm"] = (xb - x1) * 1e3 * sgn
            first_past = next((t for t, v in ks if sgn * (v["Position"] * 1e-3 - x1) >= 0), None)
            if first_past is not None:
                row["reaction_latency_ms"] = (valves[brake][0] - first_past) * 1e3
    why = None
    if arrive is None:
        why = "did not arrive at its end cap"
    elif vmax is not None and vmax > max_impact:
        why = (f"hit the cap at {vmax:.3f} m/s, above the limit of {max_impact:g} m/s"
               + (f" (it turned back {reb * 1e3:.1f} mm before it arrived)" if reb > 1e-3 else "")
               + (f" ({impacts} impacts)" if impacts > 1 else ""))
    row["ok"] = why is None
    row["failure"] = why
    return row


def _sequenced(dec, name, field, mod, clock):
    """[(t, values)] of the frames of ``name`` that are in their counter's sequence."""
    from tools.recording import in_sequence, sequence_window
    seq = [(t, v, tuple(sorted(v.items()))) for t, n, v in dec if n == name]
    return [(seq[i][0], seq[i][1]) for i, verdict in in_sequence(seq, field, mod, sequence_window(clock, mod))
            if verdict in (None, "counter jump")]


#: the PlantAir signals wrap (at 2**32 steps of 1e-7 kg)
_AIR_WRAP = span("PlantAir", "SupplyAir")


def _air_of_window(air, wall0, wall1, params) -> dict:
    """Supply air over a stroke's window, from the plant's PlantAir frames in it (first to last:
    up to one frame cycle, 10 ms, of flow is left out at each end)."""
    inside = [v for t, v in air if wall0 <= t < wall1]
    if len(inside) < 2:
        return {"air_supply_kg": None, "air_supply_nl": None}
    kg = (inside[-1]["SupplyAir"] - inside[0]["SupplyAir"]) % _AIR_WRAP
    rho = 100e3 / (params.R * 293.15)            # ISO 8778 normal conditions
    return {"air_supply_kg": round(kg, 7), "air_supply_nl": round(kg / rho * 1e3, 3)}


def analyse(frames: list, sc: Scenario) -> dict:
    """Everything the report says, from the recorded frames alone."""
    dec, malformed, unknown = _decode_all(frames)
    T = sc.period
    lock = sc.clock == "lockstep"
    # the controller's and the plant's own sequences: a foreign frame (listed by
    # tools.recording.foreign_frames) must not open a stroke or move the piston in the report
    valves = _sequenced(dec, "ValveCommand", "ScanCounter", 1 << 16, sc.clock)
    kin = _sequenced(dec, "PlantKinematics", "Seq", modulus("PlantKinematics", "Seq"), sc.clock)
    status = [(t, v) for t, n, v in dec if n == "ControllerStatus"]
    pstat = [(t, v) for t, n, v in dec if n == "PlantStatus"]
    air = [(t, v) for t, n, v in dec if n == "PlantAir"]
    t_first = frames[0].timestamp if frames else 0.0
    # a time base: the scan grid in lockstep (what the plant simulated), wall time in realtime
    scan_no = unwrap_counter([v["ScanCounter"] for _, v in valves])
    if lock and valves:
        def tv(i):
            return scan_no[i] * T
    else:
        def tv(i):
            return valves[i][0] - t_first
    cap = from_user_units(sc.params)
    windows = _stroke_windows(valves)
    out = []
    for n, (d, i0) in enumerate(windows):
        i1 = windows[n + 1][1] if n + 1 < len(windows) else len(valves)
        ext = d == 1
        x1, x2 = sc.extend if ext else sc.retract
        before = [v["ImpactCount"] for t, v in pstat if t < valves[i0][0]]
        out.append(_stroke_report(ext, x1, x2, cap.x_end if ext else cap.x_start, valves, i0, i1, kin, pstat,
                                  before[-1] if before else None, tv, lock, sc.max_impact,
                                  frame_interval=sc.period if lock else (dbc.face.cycle_time("PlantKinematics") or 1e-3)))
        out[-1].update(_air_of_window(air, valves[i0][0], valves[i1][0] if i1 < len(valves) else math.inf, cap))
        out[-1]["commanded"] = n < 2 * sc.cycles
        if not out[-1]["commanded"] and not out[-1]["reached"]:
            # a stroke the bench did not command (someone else's command: see foreign_frames),
            # cut short when the run ended: reported, not judged; one that hit hard still fails
            out[-1]["ok"], out[-1]["failure"] = True, None
    # scan statistics, from the controller's status frames and the valve frames' arrival
    scan = {}
    if status:
        scan["max_scan_time_ms"] = max(v["MaxScanTime"] for _, v in status)
        scan["max_lateness_ms"] = max(v["MaxLateness"] for _, v in status)
        scan["overruns"] = status[-1][1]["OverrunCount"]
        last = status[-1][1]
        scan["final_state"] = ControllerState(last["State"]).name
        scan["fault"] = _fault_name(last["FaultCode"])
        faults = [v for _, v in status if v["State"] == ControllerState.FAULT]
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
        dur = (scan_no[-1] - scan_no[0]) * T
    counters = [v["ScanCounter"] for _, v in valves]
    mod = modulus("ValveCommand", "ScanCounter")
    missing = sum(max(0, ((b - a) % mod) - 1) for a, b in zip(counters, counters[1:]) if (b - a) % mod < mod // 2)
    repeated = sum(1 for a, b in zip(counters, counters[1:]) if a == b)
    late = 0
    if not lock and len(valves) > 1:
        late = sum(1 for i in range(len(valves) - 1) if valves[i + 1][0] - valves[i][0] > 1.5 * T)
    # lockstep runs on simulated time (the scan counters), realtime on the wall clock: one key each
    wire = {"frames": len(frames), "duration_simulated_s": dur if lock else None,
            "duration_wall_s": None if lock else dur, "bitrate_bit_s": sc.bitrate,
            "bus_load_percent": 100.0 * (bits / dur / sc.bitrate) if dur > 0 else 0.0,
            "valve_frames_missing": missing, "valve_frames_repeated": repeated, "valve_frames_late": late,
            "malformed": malformed, "unknown": unknown,
            "plant_reported_malformed": pstat[-1][1]["MalformedCount"] if pstat else None}
    nl = [r["air_supply_nl"] for r in out]
    air_bill = {"supply_air_nl": round(sum(nl), 3) if nl and None not in nl else None,
                "supply_air_nl_per_cycle": round(sum(nl) / sc.cycles, 3) if len(nl) == 2 * sc.cycles
                and None not in nl else None}
    return {"clock": sc.clock, "scan_period_ms": T * 1e3, "cycles": sc.cycles, "strokes": out,
            "air": air_bill, "scan": scan, "wire": wire}


def _learned_x1(strokes: list, learning: dict | None) -> None:
    """With learning the controller brakes at the table's x1 plus what it learned: each stroke
    shows the x1 it used (``x1_table_mm`` the table's) and its switching error against that."""
    for s in strokes:
        s.setdefault("x1_table_mm", s["x1_mm"])
    if not learning:
        return
    hist = {"extend": [h for h in learning["history"]], "retract": []}
    hist = {d: [h for h in learning["history"] if h["direction"] == d] for d in ("extend", "retract")}
    for s in strokes:
        queue = hist[s["direction"]]
        if not queue or not s.get("commanded", True):
            continue
        h = queue.pop(0)
        sgn = 1.0 if s["direction"] == "extend" else -1.0
        s["x1_mm"] = s["x1_table_mm"] + sgn * h["correction_mm"]
        if s["braking_start_position_mm"] is not None:
            s["switching_error_mm"] = (s["braking_start_position_mm"] - s["x1_mm"]) * sgn


#: scan figures of the report and the ControllerStatus signal each one is read from
_SCAN_SIGNALS = (("max_scan_time_ms", "MaxScanTime"), ("max_lateness_ms", "MaxLateness"), ("overruns", "OverrunCount"))


def _unsaturate_scan(scan: dict, stats: dict | None) -> None:
    """The wire's status counters saturate (OverrunCount at 63, MaxLateness at 4.095 ms): where
    the controller's own statistics exist their full figures replace the frames'; where not, a
    figure that hit its limit is None and named in ``saturated``, never shown as a value."""
    hit = [key for key, sig in _SCAN_SIGNALS
           if scan.get(key) is not None and scan[key] >= dbc.face.signal_range("ControllerStatus", sig)[1]]
    if stats:
        scan["max_scan_time_ms"] = stats["scan_time_ms"]["max"]
        scan["max_lateness_ms"] = stats["lateness_ms"]["max"]
        scan["overruns"] = stats["overruns"]
        scan["source"] = "the controller's own statistics"
    else:
        for key in hit:
            scan[key] = None
        scan["source"] = "the status frames"
    scan["saturated_on_the_wire"] = hit


def _fault_name(code: int) -> str:
    from firmware_sim.states import FaultCode
    try:
        return FaultCode(code).name
    except ValueError:
        return f"code {code}"


def _explain(rep: dict, sc: Scenario) -> str:
    text = _explain_outcome(rep, sc)
    ff = rep.get("foreign_frames") or {}
    if ff.get("count"):
        kinds = ", ".join(f"{n} {k}" for k, n in sorted(ff["by_kind"].items()))
        text += f"; foreign frames on the bus: {kinds}"
    return text


def _explain_outcome(rep: dict, sc: Scenario) -> str:
    o = rep["outcome"]
    scan = rep.get("scan", {})
    if o == "completed":
        return (f"{len(rep['strokes'])} strokes arrived, every impact at most "
                f"{max(r['max_impact_m_s'] or 0.0 for r in rep['strokes']):.3f} m/s "
                f"(limit {sc.max_impact:g} m/s)")
    if o == "impact limit exceeded":
        bad = [f"stroke {i + 1} ({r['direction']}) {r['failure']}" for i, r in enumerate(rep["strokes"])
               if not r["ok"]]
        return "; ".join(bad)
    if o == "controller stopped":
        stops = [f for f in (rep.get("foreign_frames") or {}).get("frames", [])
                 if f["message"] == "ControllerCommand" and f["what"].startswith("STOP")]
        if stops:
            return (f"the controller went to STOP before the cycles were done, after a ControllerCommand "
                    f"{stops[0]['what']} that the bench did not send (at {stops[0]['t_s']:.3f} s)")
        return "the controller went to STOP before the cycles were done"
    if o == "recorder failed":
        return "the bench's recorder failed: " + next((e for e in rep.get("events", []) if "recorder" in e), "")
    if o == "controller FAULT":
        from firmware_sim.states import FaultCode
        name = scan.get("fault_seen", scan.get("fault", "?"))
        meaning = FaultCode[name].meaning if name in FaultCode.__members__ else name
        return f"the controller went to FAULT ({name}: {meaning}); the valve was de-energised"
    if o == "controller refused":
        from firmware_sim.states import FaultCode
        name = scan.get("fault", "?")
        meaning = FaultCode[name].meaning if name in FaultCode.__members__ else name
        return f"the controller refused to start the cycles ({name}: {meaning})"
    if o == "controller process ended":
        return "the controller process ended before the cycles were done" + (
            " (killed by the scenario)" if sc.faults.kill_controller_at is not None else "")
    if o == "plant process ended":
        return "the plant process ended before the cycles were done"
    if o == "timeout":
        return f"the cycles did not complete within {sc.timeout:g} s"
    return o
