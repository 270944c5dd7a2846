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
from functools import cached_property
from typing import Callable

import can

import dbc
from dbc.face import Command, ControllerState
from dbc.errors import BenchError
from dbc.options import number, whole
from plant import CylinderParams, ParameterError, from_user_units
from tools import canopen_bench as _canopen_bench
from tools.processes import NodeProcess, node_command
from tools.recording import Recorder, check_log_path, read_json
from tools.relay import Faults
from tools.report import BenchRun, analyse, bench_report

__all__ = ["Scenario", "BenchError", "BenchResult", "run_bench", "analyse", "load_scenario", "resolve_coordinates",
           "NodeFlag", "NODE_FLAGS", "node_args", "REALTIME_LATENCY"]

log = logging.getLogger(__name__)


#: the bus latency the realtime bench assumes, scan to valve [s] (the coordinates' rule and the
#: compensating controller take it; lockstep has none)
REALTIME_LATENCY = 0.2e-3
#: the longest the bench waits for both nodes to be heard on the bus after it starts them [s]
#: (a node's first run on a cold numba cache compiles its kernels first); never past the run's
#: own --timeout
STARTUP_TIMEOUT = 30.0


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
    #: a switching program in place of the 4/2 map: a template's name (plant.program.TEMPLATES)
    #: or its phases ([NAME=]P1,...,Pk/HOLD); ``extend``/``retract`` are then its coordinates
    #: (as many as it has phases less one, in the order met) and must be given
    program: str | None = None
    #: with a program: the coordinates of a cycle's first stroke, the extend from rest [m] (the
    #: controller's --first-extend); None: ``extend``'s, as every later extend
    first_extend: tuple | None = None
    #: lockstep: the plant applies each valve frame this long after its scan, as a bus would
    #: deliver it (the simulator's SampledController.delay) [s]; realtime has the bus's own
    lockstep_latency: float = 0.0
    #: the wire: "dbc" (our contract) or "canopen" (the nodes as CANopen master and devices; the
    #: report reads the recording through dbc.canopen.translate; docs/canopen.md)
    profile: str = "dbc"
    #: an FMU in our model's place (the plant node's --fmu, docs/fmi.md), with its map (--map)
    fmu: str | None = None
    fmu_map: str | None = None

    @cached_property
    def cylinder(self) -> CylinderParams:
        """The cylinder of ``params`` in SI units: converted (and checked, naming the field) here
        only, once per scenario; every helper of the bench and the report uses this."""
        if not isinstance(self.params, dict):
            raise ParameterError(f"params must be a table of cylinder parameters, got {self.params!r}")
        return from_user_units(self.params)

    @property
    def latency(self) -> float:
        """From the controller's scan to the plant applying its frame, on the bench's bus [s]:
        none in lockstep (the plant steps on each frame), :data:`REALTIME_LATENCY` in realtime."""
        return self.lockstep_latency if self.clock == "lockstep" else REALTIME_LATENCY

    @cached_property
    def programs(self):
        """(extend, retract) :class:`plant.program.Program` of ``program``, or None for the 4/2 map
        (no program, or 4/2 on a directional valve)."""
        from tools.programs import is_four_two, plant_program
        if is_four_two(self.program, self.cylinder.valve):
            return None
        return plant_program(self.program, self.cylinder.valve, "extend"), \
            plant_program(self.program, self.cylinder.valve, "retract")

    def braking_coordinates(self, direction: str, first: bool = False) -> tuple:
        """(braking start, last coordinate) of a direction [m], as the report judges a stroke: the
        4/2's (x1, x2), a program's start of its braking phase (the stroke's start where that is
        the first) and its last coordinate; ``first``: of the cycle's first stroke (a program's
        ``first_extend`` where it has them)."""
        c = self.extend if direction == "extend" else self.retract
        if first and direction == "extend" and self.first_extend is not None and self.programs is not None:
            c = self.first_extend
        progs = self.programs
        if progs is None:
            return tuple(c)
        prog = progs[0] if direction == "extend" else progs[1]
        start = self.cylinder.x_start if direction == "extend" else self.cylinder.x_end
        x1 = c[prog.brake - 1] if prog.brake > 0 else start
        return x1, (c[-1] if c else x1)

    def replace(self, **changes) -> "Scenario":
        """:func:`dataclasses.replace`, the converted cylinder kept while ``params`` stay."""
        new = replace(self, **changes)
        if "params" not in changes and "cylinder" in self.__dict__:
            new.__dict__["cylinder"] = self.__dict__["cylinder"]
            if "program" not in changes and "programs" in self.__dict__:
                new.__dict__["programs"] = self.__dict__["programs"]
        return new

    def validate(self) -> "Scenario":
        """Every field of the right type, finite and in range, before anything starts."""
        p = self.cylinder
        number("scan period", self.period, 1e-4 - 1e-12, 0.1, "s")
        if self.clock not in ("lockstep", "realtime"):
            raise ParameterError(f"clock must be lockstep or realtime, got {self.clock!r}")
        _canopen_bench.check(self)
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
        if self.flash_dir:
            _check_flashed_cycle(self.flash_dir)
        number("lockstep latency", self.lockstep_latency, 0.0, 0.1, "s")
        self._validate_fmu()
        if self.lockstep_latency and self.clock != "lockstep":
            raise ParameterError("lockstep_latency is for the lockstep clock (realtime has the bus's own)")
        if not self._validate_program():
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

    def _validate_fmu(self) -> None:
        """An FMU plant, checked as the plant node will load it (every refusal names it)."""
        if self.fmu_map is not None and self.fmu is None:
            raise ParameterError("fmu_map (--map) is for an FMU plant (--fmu)")
        if self.fmu is not None:
            from plant.fmu_map import load_fmu
            load_fmu(self.fmu, self.cylinder, self.fmu_map)

    def _validate_program(self) -> bool:
        """A switching program and its coordinates, checked (every refusal names it); False: the
        4/2 map runs (and the cylinder's valve can run it)."""
        import numpy as np
        from dbc.valves import PORTS
        if self.program is not None and not isinstance(self.program, str):
            raise ParameterError(f"program must be a template's name or phases, got {self.program!r}")
        progs = self.programs
        p = self.cylinder
        if progs is None:
            if self.first_extend is not None:
                raise ParameterError("first_extend (--first-extend) is for a switching program (program, "
                                     "--program): the 4/2 map runs extend on every extend stroke")
            if p.valve == PORTS and not self.flash_dir:
                raise ParameterError("valve 2/2 (independent ports) runs a switching program: give program "
                                     "(--program cutoff, ...), or flash a table of programs (flash_dir, --flash)")
            return False
        name = progs[0].name or self.program
        progs[0].check_cylinder(p)
        progs[1].check_cylinder(p)          # (a retract of its own may open the cross-over alone)
        if self.learn:
            raise ParameterError(f"learn runs the 4/2 program only (its two crossings): not with program {name!r}")
        if self.flash_dir:
            raise ParameterError(f"flash: a flashed table brings its own program and coordinates (a table of "
                                 f"programs, table generate --program): not with program {name!r}")
        Q = p.to_vector()[None, :]
        for prog, key in zip(progs + progs[:1], ("extend", "retract", "first_extend")):
            v = getattr(self, key)
            if v is None and key == "first_extend":
                continue
            if v is None:
                raise ParameterError(f"program {name!r} takes {prog.ncoords} coordinate(s) a stroke: give {key} "
                                     f"(--{key})")
            if not (isinstance(v, (tuple, list)) and len(v) == prog.ncoords):
                raise ParameterError(f"program {name!r} takes {prog.ncoords} {key} coordinate(s), got {v!r}")
            for a in v:
                number(f"{key} coordinate", a, 0.0, 2.0, "m")
            try:           # the order of travel and the stroke, named by the option that gave them
                prog.coordinates(Q, np.asarray(v, dtype=float)[None, :])
            except ParameterError as e:
                raise ParameterError(f"{key} (--{key.replace('_', '-')}): {e}") from None
        return True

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
        if sc.programs is not None:   # the program and every coordinate it switches at, named
            mm = (lambda v: ", ".join(f"{x * 1e3:g}" for x in v))
            first = "" if sc.first_extend is None else f", the first extend (from rest) {mm(sc.first_extend)} mm"
            return sc, (f"as given, program {sc.program}: extend {mm(sc.extend)} mm, retract {mm(sc.retract)} mm"
                        f"{first} (x1 below: where its braking phase starts)")
        return sc, "as given"
    if sc.programs is not None:
        raise ParameterError(f"program {sc.program!r}: its coordinates must be given (extend, retract)")
    given = "extend" if sc.extend is not None else "retract" if sc.retract is not None else None
    from tools.table import coordinates_for
    p = sc.cylinder
    if sc.compensate or sc.learn:
        # the controller places its edges early by the valve's dead times itself: it needs the
        # coordinates where the spool should move, i.e. those of the same valve switching at once
        # (the generator's rule for the real valve has the dead times in them already)
        p = replace(p, tau_on=0.0, tau_off=0.0)
    e, r, info = coordinates_for(p, scan_period=sc.period, latency=sc.latency, dwell=sc.dwell)
    um = lambda c: tuple(round(v * 1e3, 3) * 1e-3 for v in c)  # noqa: E731  (what the controller is told)
    sc = sc.replace(extend=sc.extend or um(e), retract=sc.retract or um(r))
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
    [bench] also takes busy_wait (true/false), poll_spin_us, program (a switching program:
    extend and retract are then its coordinates, first_extend those of the first stroke from
    rest), latency_ms (lockstep) and profile ("dbc" or "canopen", as --profile; the command
    line's wins)."""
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
            "input_timeout_ms", "watchdog_time_ms", "busy_wait", "poll_spin_us", "max_impact_m_s", "settle_s",
            "program", "latency_ms", "profile", "first_extend"}
    if set(b) - keys:
        raise ParameterError(f"{path}: unknown [bench] key(s) {', '.join(sorted(set(b) - keys))}")
    ch = {}
    for k, (name, scale) in {"scan_period_ms": ("period", 1e-3), "dwell_ms": ("dwell", 1e-3),
                             "timeout_s": ("timeout", 1.0), "input_timeout_ms": ("input_timeout", 1e-3),
                             "watchdog_time_ms": ("watchdog_time", 1e-3), "poll_spin_us": ("poll_spin", 1e-6),
                             "max_impact_m_s": ("max_impact", 1.0), "settle_s": ("settle", 1.0),
                             "latency_ms": ("lockstep_latency", 1e-3)}.items():
        if k in b:
            ch[name] = number(f"{path}: [bench] {k}", b[k]) * scale
    if "clock" in b:
        ch["clock"] = b["clock"]
    if "profile" in b:
        from tools.canopen_bench import PROFILES
        if b["profile"] not in PROFILES:
            raise ParameterError(f"{path}: [bench] profile must be one of {', '.join(PROFILES)}, got {b['profile']!r}")
        ch["profile"] = b["profile"]
    for k in ("cycles", "bitrate"):
        if k in b:
            ch[k] = whole(f"{path}: [bench] {k}", b[k])
    if "busy_wait" in b:
        if not isinstance(b["busy_wait"], bool):
            raise ParameterError(f"{path}: [bench] busy_wait must be true or false")
        ch["busy_wait"] = b["busy_wait"]
    if "program" in b:
        if not isinstance(b["program"], str):
            raise ParameterError(f"{path}: [bench] program must be a template's name or phases (a string)")
        ch["program"] = b["program"]
    if "first_extend" in b and "program" not in b:
        raise ParameterError(f"{path}: [bench] first_extend is for a switching program (give program)")
    for k in ("extend", "retract", "first_extend"):
        if k in b:
            v = b[k]
            if "program" in b and not (isinstance(v, list) and 1 <= len(v) <= 7):
                raise ParameterError(f"{path}: [bench] {k} must be the program's coordinates in mm, [x1, ...]")
            if "program" not in b and not (isinstance(v, list) and len(v) == 2):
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


#: the kinematics frames' Seq wraps here
_KIN_SEQ = dbc.face.modulus("PlantKinematics", "Seq")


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

    def __init__(self, view=None):
        #: the recording read as the contract's frames (dbc.canopen.translate.ContractView), or None
        self.view = view
        self.raw: list[can.Message] = []    #: with a view: the frames as they were on the wire
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[float, dict]] = {}
        self.strokes_done = 0
        self._dir = 0
        self._left = False
        self._counted = False
        self._closed = 0
        self.plant_steps = 0                #: the plant's steps so far (its kinematics frames' Seq, unwrapped)
        self._seq = None

    def on_message_received(self, msg: can.Message) -> None:
        if self.view is not None:
            with self.lock:
                self.raw.append(msg)
            for m in self.view.feed(msg):
                self._received(m)
            return
        self._received(msg)

    def _received(self, msg: can.Message) -> None:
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
        elif name == "PlantKinematics":
            # a frame answered again keeps its Seq (no step); one that goes back is stale
            if self._seq is not None:
                d = (values["Seq"] - self._seq) % _KIN_SEQ
                self.plant_steps += d if d < _KIN_SEQ // 2 else 0
            self._seq = values["Seq"]
            if not self._dir:
                return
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


# -- the nodes' command lines ----------------------------------------------------------------------
@dataclass(frozen=True)
class NodeFlag:
    """One row of :data:`NODE_FLAGS`: a node option and how the scenario gives its value, in the
    option's unit.  ``value(sc)``: None leaves the option out, True gives it alone, a list gives
    ``--flag=item`` once per item, anything else ``--flag text``."""
    nodes: tuple                                  #: "plant", "controller" or both
    flag: str
    value: Callable[[Scenario], object]


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:g}"


def _mm_pair(pair) -> str:
    """Coordinates [m] as the controller's option takes them (mm; two for the 4/2, a program's
    as many as it has)."""
    return ",".join(f"{v * 1e3:.6f}" for v in pair)


def _program_text(sc: Scenario) -> str:
    from tools.programs import program_text
    return program_text(sc.program, sc.cylinder.valve)


def _cpu(sc: Scenario, node: str) -> str | None:
    """A busy-waiting controller gets a CPU of its own (the last one) and the plant another (the
    first), where there are two; otherwise they share what there is."""
    cpus = sorted(os.sched_getaffinity(0)) if sc.busy_wait else []
    if len(cpus) < 2:
        return None
    return str(cpus[0] if node == "plant" else cpus[-1])


def _compensating(sc: Scenario) -> bool:
    """The controller compensates the valve's dead times (learning does too)."""
    return sc.compensate or sc.learn


def _check_flashed_cycle(flash_dir: str) -> None:
    """The bench runs cycles: a flashed table made for strokes from rest (whose proof covers a
    cycle's first stroke only) is refused before anything starts, as the controller refuses the
    cycles command with it."""
    from firmware_sim.flash import FlashBanks, FlashError
    from firmware_sim.table import TableError, made_from_rest
    try:
        t = FlashBanks(flash_dir).table
    except (FlashError, TableError, OSError, ValueError):
        return                      # the controller names what is wrong with its flash
    if t is not None and made_from_rest(t.metadata):
        raise ParameterError(f"the table in {flash_dir} (sequence {t.sequence}) is made for strokes from rest, the "
                             "bench runs cycles: each stroke after the first starts from the state the one before "
                             "and the dwell leave, which its proof does not cover (make it for the bench's dwell: "
                             "table generate --dwell MS)")


def _if_flash(text):
    """With a flashed table only: the cylinder the controller looks up in it, and the bench's
    impact limit as the largest promise it takes."""
    return lambda sc: text(sc) if sc.flash_dir else None


def _if_compensating(text):
    """The valve's dead times as its data sheet gives them (the cylinder's) and the latency of
    the bench's bus, for a compensating controller only."""
    return lambda sc: text(sc) if _compensating(sc) else None


_PLANT, _CONTROLLER, _BOTH = ("plant",), ("controller",), ("plant", "controller")

#: every scenario field a node is told, and the option it becomes (the nodes' units: ms, mm,
#: MPa, us); the bus and the statistics file are the run's, not the scenario's (:func:`_start`)
NODE_FLAGS: tuple[NodeFlag, ...] = (
    NodeFlag(_BOTH, "--clock", lambda sc: sc.clock),
    NodeFlag(_BOTH, "--scan-period", lambda sc: _ms(sc.period)),
    NodeFlag(_BOTH, "--poll-spin", lambda sc: f"{sc.poll_spin * 1e6:g}"),
    # a node outlives a bench that could not stop it by no more than this
    NodeFlag(_BOTH, "--duration", lambda sc: str(sc.timeout + 10)),
    NodeFlag(_CONTROLLER, "--busy-wait", lambda sc: sc.busy_wait or None),
    NodeFlag(_PLANT, "--cpu", lambda sc: _cpu(sc, "plant")),
    NodeFlag(_CONTROLLER, "--cpu", lambda sc: _cpu(sc, "controller")),
    # with a flashed table the controller's coordinates are the table's
    NodeFlag(_CONTROLLER, "--extend", lambda sc: None if sc.flash_dir else _mm_pair(sc.extend)),
    NodeFlag(_CONTROLLER, "--retract", lambda sc: None if sc.flash_dir else _mm_pair(sc.retract)),
    # a switching program, its phases written out (the controller does not know the templates)
    # (with a flashed table the controller runs the table's program, or its 4/2 map)
    NodeFlag(_CONTROLLER, "--program", lambda sc: None if sc.programs is None or sc.flash_dir else _program_text(sc)),
    NodeFlag(_CONTROLLER, "--first-extend", lambda sc: None if sc.first_extend is None else _mm_pair(sc.first_extend)),
    NodeFlag(_PLANT, "--latency", lambda sc: _ms(sc.lockstep_latency) if sc.lockstep_latency else None),
    NodeFlag(_CONTROLLER, "--dwell", lambda sc: _ms(sc.dwell)),
    NodeFlag(_CONTROLLER, "--input-timeout", lambda sc: _ms(sc.input_timeout)),
    NodeFlag(_CONTROLLER, "--watchdog-time", lambda sc: _ms(sc.watchdog_time) if sc.watchdog_time else None),
    # the stroke and dead length the controller checks every coordinate against (always: a
    # controller without them checks against the paper's 400 mm), the valve its outputs drive
    # (to 12 digits: a speed rule's braking curve ends at L - x01, where the simulator's does)
    NodeFlag(_CONTROLLER, "--stroke", lambda sc: f"{sc.cylinder.L * 1e3:.12g}"),
    NodeFlag(_CONTROLLER, "--x01", lambda sc: f"{sc.cylinder.x01 * 1e3:.12g}"),
    NodeFlag(_CONTROLLER, "--valve", lambda sc: _valve_name(sc.cylinder.valve)),
    NodeFlag(_CONTROLLER, "--flash", _if_flash(lambda sc: sc.flash_dir)),
    NodeFlag(_CONTROLLER, "--mass", _if_flash(lambda sc: f"{sc.cylinder.m:g}")),
    NodeFlag(_CONTROLLER, "--pressure", _if_flash(lambda sc: f"{sc.cylinder.pm * 1e-6:g}")),
    NodeFlag(_CONTROLLER, "--max-impact", _if_flash(lambda sc: f"{sc.max_impact:g}")),
    NodeFlag(_CONTROLLER, "--compensate", _if_compensating(lambda sc: True)),
    NodeFlag(_CONTROLLER, "--latency", _if_compensating(lambda sc: _ms(sc.latency))),
    NodeFlag(_CONTROLLER, "--tau-on", _if_compensating(lambda sc: _ms(sc.cylinder.tau_on))),
    NodeFlag(_CONTROLLER, "--tau-off", _if_compensating(lambda sc: _ms(sc.cylinder.tau_off))),
    NodeFlag(_CONTROLLER, "--learn", lambda sc: sc.learn or None),
    # the learned record: its own directory, else the flash's (validate: learned_dir needs learn)
    NodeFlag(_CONTROLLER, "--learned-dir", lambda sc: (sc.learned_dir or sc.flash_dir or None) if sc.learn else None),
    NodeFlag(_PLANT, "--param", lambda sc: [f"{k}={v}" for k, v in sc.params.items()]),
    *(NodeFlag(*row) for row in _canopen_bench.NODE_FLAGS),
    NodeFlag(_PLANT, "--fmu", lambda sc: sc.fmu and os.path.abspath(sc.fmu)),
    NodeFlag(_PLANT, "--map", lambda sc: sc.fmu_map and os.path.abspath(sc.fmu_map)),
)


def _valve_name(code: int) -> str:
    from dbc.valves import VALVE_NAMES
    return VALVE_NAMES[code]


def node_args(sc: Scenario, node: str) -> list[str]:
    """The options that tell ``node`` ("plant" or "controller") the scenario, by :data:`NODE_FLAGS`
    (the controller's: the scenario's coordinates resolved, :func:`resolve_coordinates`)."""
    if node not in ("plant", "controller"):
        raise ParameterError(f"node must be 'plant' or 'controller', got {node!r}")
    if node == "controller" and sc.flash_dir is None and (sc.extend is None or sc.retract is None):
        raise ParameterError("the controller's options need the scenario's coordinates: resolve_coordinates(sc) "
                             "first")
    out = []
    for row in NODE_FLAGS:
        if node not in row.nodes:
            continue
        v = row.value(sc)
        if v is None:
            continue
        if v is True:
            out.append(row.flag)
        elif isinstance(v, list):
            out += [f"{row.flag}={item}" for item in v]
        else:
            out += [row.flag, str(v)]
    return out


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


# -- the run ---------------------------------------------------------------------------------------
@dataclass
class _Run:
    """What a run starts, and :func:`_stop` stops: the node processes (the relay with faults on
    the wire), the bench's bus and recorder, the nodes' statistics directory."""
    sc: Scenario
    ctrl_cfg: dbc.BusConfig
    plant_cfg: dbc.BusConfig
    work: str                                     #: the nodes' statistics files
    stats: dict
    plant: NodeProcess
    fw: NodeProcess
    relay: NodeProcess | None = None              #: made (and started) by :func:`_start`
    log_path: str | None = None
    log_extra: dict = field(default_factory=dict)
    tap: _Tap = field(default_factory=lambda: _Tap())
    own: list = field(default_factory=list)       #: the frames the bench sent: anything else is someone else's
    bus: object = None
    recorder: Recorder | None = None
    t0: float = 0.0


@dataclass
class _Watch:
    """How the watch of a run went (:func:`_supervise`)."""
    outcome: str = "incomplete"
    events: list = field(default_factory=list)
    killed: set = field(default_factory=set)      #: the nodes the scenario killed
    t_end: float | None = None                    #: from the cycles' command to the end [s]
    seen_run: bool = False


def _prepare(sc: Scenario, log_path: str | None) -> _Run:
    """The command lines of both nodes (:data:`NODE_FLAGS`) and their statistics directory;
    nothing started yet."""
    ctrl_cfg = sc.bus
    plant_cfg = _plant_bus(ctrl_cfg) if sc.faults.any_on_the_wire else ctrl_cfg
    # a candump .log names its channel: the bus's own (python-can writes "vcan0" on any bus)
    log_extra = {"channel": str(ctrl_cfg.kwargs()["channel"])} if log_path and log_path.lower().endswith(".log") \
        else {}
    plant_args = [*_bus_args(plant_cfg), *node_args(sc, "plant")]
    fw_args = [*_bus_args(ctrl_cfg), *node_args(sc, "controller")]
    work = tempfile.mkdtemp(prefix="pneumohil-bench-")
    stats = {n: os.path.join(work, f"{n}.json") for n in ("plant", "controller", "relay")}
    plant = NodeProcess(node_command("plant", *plant_args, "--stats", stats["plant"]), "plant")
    fw = NodeProcess(node_command("firmware_sim", *fw_args, "--stats", stats["controller"]), "controller")
    return _Run(sc, ctrl_cfg, plant_cfg, work, stats, plant, fw, log_path=log_path, log_extra=log_extra,
                tap=_Tap(_canopen_bench.view(sc)))


def _start(run: _Run) -> None:
    """The bus, the recorder (and the log writer), the relay and both nodes, until both are
    heard on the bus (:func:`_wait_alive`).  Whatever it started, :func:`_stop` stops."""
    sc = run.sc
    run.t0 = time.monotonic()
    run.bus = dbc.open_bus(run.ctrl_cfg)
    writer = None
    if run.log_path and sc.log_time == "wall":
        writer = can.Logger(run.log_path, **run.log_extra)
    run.recorder = Recorder(run.bus, [run.tap] + ([writer] if writer else [])).start()
    if sc.faults.any_on_the_wire:
        run.relay = NodeProcess(node_command(
            "tools.relay", "--controller-bus", json.dumps(_cfg_dict(run.ctrl_cfg)),
            "--plant-bus", json.dumps(_cfg_dict(run.plant_cfg)), "--faults", json.dumps(asdict(sc.faults)),
            "--stats", run.stats["relay"], "--duration", str(sc.timeout + 10)), "relay").start()
    run.plant.start()
    run.fw.start()
    # the bring-up is part of the run: within its --timeout too
    left = sc.timeout - (time.monotonic() - run.t0)
    _wait_alive(run.tap, run.plant, run.fw, timeout=max(0.0, min(STARTUP_TIMEOUT, left)), recorder=run.recorder,
                what="" if left >= STARTUP_TIMEOUT else " (the run's --timeout)")


def _supervise(run: _Run, progress=None) -> _Watch:
    """Command the cycles, watch the run to its end (:func:`_watch`), then stop the controller
    over the bus."""
    sc = run.sc
    w = _Watch()
    t_cmd = time.monotonic()
    for _ in range(3):  # the command may be lost on a lossy wire; the controller de-duplicates
        run.own.append(_send(run.bus, "ControllerCommand", {"Command": int(Command.RUN_CYCLES), "CommandSeq": 1,
                                                            "Cycles": sc.cycles, "PayloadMass": 0.0}))
        time.sleep(0.01)
    while w.outcome == "incomplete":
        _watch(run, w, t_cmd, progress)
    w.t_end = time.monotonic() - t_cmd
    if w.outcome in ("controller FAULT", "controller stopped") or not run.plant.alive():
        time.sleep(0.15)   # let the status and last frames of the fault arrive
    if run.fw.alive():
        run.own.append(_send(run.bus, "ControllerCommand", {"Command": int(Command.STOP), "CommandSeq": 2,
                                                            "Cycles": 0, "PayloadMass": 0.0}))
        time.sleep(0.05)
    return w


def _watch(run: _Run, w: _Watch, t_cmd: float, progress=None) -> None:
    """One look at the run: the scenario's kills when due, then the first of its ends that has
    come into ``w.outcome`` (else it stays "incomplete", after a short sleep)."""
    sc, tap, fw, plant = run.sc, run.tap, run.fw, run.plant
    now = time.monotonic()
    t_run = now - t_cmd
    want = 2 * sc.cycles
    if progress:
        progress(tap.strokes_done, want)
    for who, at, proc in (("plant", sc.faults.kill_plant_at, plant), ("controller", sc.faults.kill_controller_at, fw)):
        if at is not None and who not in w.killed and t_run >= at:
            proc.proc.kill()
            w.killed.add(who)
            w.events.append(f"{who} killed by the scenario at {t_run:.3f} s")
    st = tap.latest.get("ControllerStatus")
    state = st[1]["State"] if st else None
    if run.recorder.error is not None:
        w.outcome = "recorder failed"
        w.events.append(f"the recorder failed: {type(run.recorder.error).__name__}: {run.recorder.error}")
    elif state == ControllerState.FAULT:
        w.outcome = "controller FAULT"
    elif state == ControllerState.STOP and st[1]["FaultCode"] and t_run > 0.2 and tap.strokes_done == 0:
        w.outcome = "controller refused"
    elif tap.strokes_done >= want:
        w.outcome = "completed"
        _settle(tap, sc, fw, plant)
    elif state == ControllerState.STOP and w.seen_run:
        w.outcome = "controller stopped"
    elif not fw.alive():
        w.outcome = "controller process ended"
    elif not plant.alive() and "plant" not in w.killed:
        w.outcome = "plant process ended"
    elif now - run.t0 > sc.timeout:
        w.outcome = "timeout"
    else:
        w.seen_run = w.seen_run or state == ControllerState.RUN
        time.sleep(0.01)


def _stop(run: _Run, ran: bool) -> None:
    """Stop everything the run started, by its PID (always: after an error and Ctrl-C too);
    without a run (``ran`` False) the nodes' statistics go with their directory."""
    run.fw.stop()
    run.plant.stop()
    if run.relay:
        run.relay.stop()
    if run.recorder:
        run.recorder.stop()   # also stops (flushes and closes) the log writer
    if run.bus:
        run.bus.shutdown()
    if not ran:               # an error or Ctrl-C: the nodes' statistics are of no use now
        shutil.rmtree(run.work, ignore_errors=True)


def _processes(run: _Run) -> dict:
    """Each process the run started: its PID, exit status, whether it still runs, and the tail of
    what a node that failed said."""
    procs = {"plant": run.plant, "controller": run.fw, **({"relay": run.relay} if run.relay else {})}
    out = {name: {"pid": p.pid, "returncode": p.proc.returncode, "alive": p.alive()} for name, p in procs.items()}
    for name in ("plant", "controller"):
        err = procs[name].stderr.strip().splitlines()
        if err and procs[name].proc.returncode not in (0, -9, -15):
            out[name]["stderr_tail"] = err[-5:]
    return out


def run_bench(sc: Scenario, log_path: str | None = None, progress=None) -> BenchResult:
    """Run the scenario: start, supervise, stop (always: every process it started is stopped by
    its PID, and a bench that is itself killed takes them with it:
    :func:`dbc.nodecli.die_with_parent`), then the report of the recording
    (:func:`tools.report.bench_report`)."""
    sc.validate()
    if log_path:
        check_log_path(log_path)
    sc, coords_note = resolve_coordinates(sc)
    run = _prepare(sc, log_path)
    ran = False
    try:
        _start(run)
        w = _supervise(run, progress)
        ran = True
    finally:
        _stop(run, ran)
    # the nodes' statistics, read before anything else can fail: the directory never stays behind
    nodes = {n: read_json(run.stats[n]) for n in ("plant", "controller")}
    relay_stats = read_json(run.stats["relay"]) if run.relay else None
    shutil.rmtree(run.work, ignore_errors=True)
    with run.tap.lock:
        frames = list(run.tap.frames)
    if log_path and sc.log_time == "simulated":
        _write_simulated(log_path, frames, sc.period, run.log_extra)
    rep = bench_report(frames, sc, BenchRun(
        outcome=w.outcome, t_end=w.t_end, events=w.events, killed=w.killed, nodes=nodes, relay=relay_stats,
        own=run.own, malformed=dict(run.recorder.malformed), coordinates=coords_note,
        bus=run.ctrl_cfg.describe(), processes=_processes(run)))
    if run.tap.view is not None:
        with run.tap.lock:
            _canopen_bench.amend(rep, sc, list(run.tap.raw), nodes)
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
    the plant's steps, its kinematics frames' Seq, so that what the plant did in the settle is
    recorded, the last stroke's air to its end too: :func:`tools.report._last_air_end`; the
    controller's scan counter runs ahead of the plant by as many scans as the plant lags), so
    that the impacts after it are recorded; bounded in wall time."""
    if sc.settle <= 0:
        return
    k0 = tap.plant_steps
    # and a PlantAir cycle more: the report interpolates between the PlantAir frames about it
    steps = math.ceil((sc.settle + (dbc.face.cycle_time("PlantAir") or 0.01)) / sc.period) + 1
    end_wall = time.monotonic() + (sc.settle if sc.clock == "realtime" else sc.settle + 5.0)
    while time.monotonic() < end_wall and fw.alive() and plant.alive():
        if sc.clock == "lockstep" and tap.plant_steps - k0 >= steps:
            return
        time.sleep(0.005)


def _send(bus, name, signals) -> tuple[int, bytes]:
    msg = dbc.make_message(name, signals)
    bus.send(msg)
    return msg.arbitration_id, bytes(msg.data)


def _wait_alive(tap: _Tap, plant: NodeProcess, fw: NodeProcess, timeout: float, recorder=None,
                what: str = "") -> None:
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
    raise BenchError(f"no frames from the {' and the '.join(missing)} within {timeout:g} s{what}: check the bus "
                     "options")


# -- the report ------------------------------------------------------------------------------------
