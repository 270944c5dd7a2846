"""The controller CAN node: the scan engine wired to the bus through a :class:`dbc.Network`.

Run it with ``pneumohil firmware`` or ``python -m firmware_sim``.

A stroke command (extend, retract, cycles) that arrives while a table download is open is
refused and counted (``commands_refused`` in the report): the table under the stroke must not
change half-way, and the download cannot finish while the piston moves.  STOP, fault reset and a
payload mass (applied between strokes) are always taken.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
import json
import logging
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

from dbc import Network, add_bus_options, bus_config_from_args, open_bus, poll_spin_from_args
from dbc.face import Command, cycle_time, edge_microseconds, saturate, wrap
from dbc.errors import EXIT_INCOMPLETE, ParameterError
from dbc.valves import PORTS, VALVE_NAMES, VALVE_TYPES, port_name, port_signals, port_state
from dbc.nodecli import add_cpu_option, node_main, pin_to_cpus, stop_on_signals
from dbc.canopen import add_canopen_options, check_profile_options
from dbc.options import arg_number, arg_whole, check_directory, check_output, write_files

from .compensation import Compensation
from .engine import EngineConfig, ScanEngine, prepare_process_for_scanning
from .learning import CONSERVATIVE, OFF, RECORD_NAMES, LearnConfig, LearnedStore, Learner, encode_record
from .program import ControlProgram, Coordinates, Direction, InputImage, OutputImage, parse_program, program_plans
from .security import DEFAULT_SECRET
from .states import Event, State
from .table import DEFAULT_MAX_IMPACT, MIN_ACCELERATION, check_promise

__all__ = ["ControllerIO", "ControllerNode", "ControllerSettings", "add_arguments", "run_from_args",
           "settings_from_args", "main", "parse_pair_mm", "parse_coords_mm", "valve_signals"]

log = logging.getLogger(__name__)



#: valve types the controller drives (as plant.valve numbers them): name -> code


def solenoids(out: OutputImage, valve_type: int) -> tuple[int, int]:
    """(ValveY, ValveY2) for the wanted position: a monostable 4/2 has one solenoid (energised =
    retract); 5/2 and 5/3 valves one per position, held on while the position is wanted; the
    independent ports have neither (:func:`valve_signals`)."""
    if out.deenergised or valve_type == PORTS:
        return 0, 0
    if valve_type == 0:
        return int(out.valve), 0
    return (1, 0) if out.valve else (0, 1)


#: a position of a directional valve as the independent ports give it (the fault outputs
#: "extend" and "retract" on a 2/2 valve set): 0 extend (SE), 1 retract (ES)
_PORT_POSITIONS = {0: port_state("SE"), 1: port_state("ES")}


def valve_signals(out: OutputImage, valve_type: int) -> dict:
    """Every solenoid signal of the ValveCommand frame for the output image: ValveY/ValveY2 of a
    directional valve (:func:`solenoids`), the port solenoids ValveS1..ValveX of the independent
    ports (the state code of a program's output, or the position of a fault output; all off when
    de-energised: every valve closed); the others 0."""
    y_retract, y_extend = solenoids(out, valve_type)
    code = 0
    if valve_type == PORTS and not out.deenergised:
        code = int(out.valve) if out.ports else _PORT_POSITIONS[int(out.valve)]
    elif out.ports and not out.deenergised:
        raise ParameterError(f"a port state ({port_name(int(out.valve))}) for a {VALVE_NAMES[valve_type]} valve")
    return {"ValveY": y_retract, "ValveY2": y_extend, **port_signals(code)}


class ControllerIO:
    """Process image <-> frames.  Knows the DBC names; never touches python-can itself."""

    #: the wire's profile (its learned record is its own: firmware_sim.learning.RECORD_NAMES)
    PROFILE = "dbc"

    def __init__(self, network: Network, lockstep: bool, status_period: float = 0.1,
                 polling: bool = False):
        self.net = network
        self.lockstep = lockstep
        self.polling = polling      # realtime without a receive thread: read in idle(), read_inputs()
        self.valve_type = 0         # VALVE_TYPES: which solenoids the wanted position needs
        self.period = 1e-3          # the scan period: an edge lies within it
        self.learner = None         # firmware_sim.learning.Learner, reported in ControllerLearning
        self.compensating = False
        self.saturated: list = []   # the status signals that hit their limit in the last frame
        self.status_period = status_period
        self.commands: deque = deque(maxlen=64)
        self._last_cmd_seq = None
        self._last_valve = None
        self._sent_at = 0.0
        self._next_status = 0.0
        self.payload_mass = None
        self._last_status_state = None
        self._seq = None
        self._seq_at = 0.0
        self.table_id = 0
        self.on_housekeeping = None
        #: why the stroke command ``cmd`` must be refused now (None: it may start), e.g. a download
        #: open, or cycles with a table made for strokes from rest
        self.refuse_strokes = lambda cmd: None
        self.refused = Counter()    #: refused commands, by reason
        network.subscribe("ControllerCommand", self.commands.append)

    def seq_interval(self, period: float) -> float | None:
        """The time one count of the kinematics' alive counter (``InputImage.seq``) stands for
        [s], with which the program and the learner turn a velocity difference into an
        acceleration; None: one scan (lockstep answers every scan).  Realtime: the plant's
        PlantKinematics cycle (its own clock)."""
        return None if self.lockstep else cycle_time("PlantKinematics")

    def prepare(self) -> None:
        """Before the first scan: whatever the I/O needs set up (the CANopen master boots and
        configures its devices), so that it does not count against the first scans' input
        timeout.  Nothing on our contract."""

    def idle(self) -> None:
        """Busy wait between scans: process at most one frame that has arrived."""
        self.net.poll(0.0)

    def read_inputs(self) -> InputImage:
        if self.polling:
            self.net.drain()     # the input scan: everything that arrived up to the scan start
        r = self.net.latest("PlantKinematics")
        if r is None:
            return InputImage()
        v = r.values
        seq = int(v["Seq"])
        if seq != self._seq:       # the sensor's alive counter moved: the input is fresh
            self._seq = seq
            self._seq_at = r.timestamp
        # realtime: age since the alive counter last moved, so a frozen counter (a stuck sender
        # repeating its last frame) times out like a silent one
        age = time.monotonic() - (self._seq_at if not self.lockstep else r.timestamp)
        return InputImage(position=v["Position"] * 1e-3, velocity=v["Velocity"],
                          end_retracted=bool(v["EndRetracted"]), end_extended=bool(v["EndExtended"]),
                          kinematics_age=age, seq=seq, valid=True)

    def wait_inputs(self, k: int, timeout: float) -> bool:
        want = wrap("PlantKinematics", "Seq", k)
        since = self._sent_at if k > 0 else 0.0
        r = self.net.wait_for("PlantKinematics",
                              lambda r: r.values["Seq"] == want and r.timestamp >= since, timeout)
        return r is not None

    def write_outputs(self, out: OutputImage, state: State, counter: int) -> None:
        edge_us = edge_microseconds(out.edge, self.period)
        sig = {"Direction": int(out.direction), "Phase": int(out.phase),
               "CtrlState": int(state), "Lockstep": int(self.lockstep),
               "ScanCounter": wrap("ValveCommand", "ScanCounter", counter),
               "EdgeOffset": edge_us, **valve_signals(out, self.valve_type)}
        self._last_valve = sig
        self._sent_at = time.monotonic()
        self.net.send("ValveCommand", sig)

    def resend(self) -> None:
        if self._last_valve is not None:
            self._sent_at = time.monotonic()
            self.net.send("ValveCommand", self._last_valve)

    def housekeeping(self, engine: ScanEngine) -> None:
        while self.commands:
            self._command(engine, self.commands.popleft())
        if self.on_housekeeping is not None:
            self.on_housekeeping(engine)
        now = time.monotonic()
        changed = (engine.state, engine.reported_fault) != self._last_status_state
        if now >= self._next_status or changed:  # cyclic, and at once on a state change
            self._next_status = now + self.status_period
            self.send_status(engine)

    def send_status(self, engine: ScanEngine) -> None:
        self._last_status_state = (engine.state, engine.reported_fault)
        st = engine.stats
        sig, self.saturated = saturate("ControllerStatus", {
            "State": int(engine.state), "FaultCode": int(engine.reported_fault),
            "LastScanTime": round(st.scan_time.last * 1e3, 3), "MaxScanTime": round(st.scan_time.max * 1e3, 3),
            "MaxLateness": round(st.window_max_lateness * 1e3, 3), "OverrunCount": st.overruns,
            "ActiveTableId": wrap("ControllerStatus", "ActiveTableId", self.table_id)})
        self.net.send("ControllerStatus", sig)
        st.window_max_lateness = 0.0
        self.send_learning()        # with the status: what is learned (Off and 0 without learning)

    def send_learning(self) -> None:
        sig = {"ExtendCorrection": 0.0, "RetractCorrection": 0.0, "LastArrival": 0.0, "ExtendLearn": OFF,
               "RetractLearn": OFF, "Compensation": int(self.compensating), "LearnedStrokes": 0}
        lr = self.learner
        if lr is not None:
            n = 0
            for d, c_key, m_key in ((Direction.EXTEND, "ExtendCorrection", "ExtendLearn"),
                                    (Direction.RETRACT, "RetractCorrection", "RetractLearn")):
                # the strokes of a cycle (those from rest are learned apart; the report has both)
                stt = lr.states.get(lr.key(d, from_rest=False)) or lr.states.get(lr.key(d, from_rest=True))
                if stt is None:
                    sig[c_key], sig[m_key] = round(lr.config.start_offset * 1e3, 2), CONSERVATIVE
                    continue
                sig[c_key] = round(stt.correction * 1e3, 2)
                sig[m_key] = stt.mode
                n += stt.strokes
            last = lr.history[-1]["arrival_m_s"] if lr.history else 0.0
            sig["LastArrival"] = round(last if last == last else 0.0, 4)
            sig["LearnedStrokes"] = n
        self.net.send("ControllerLearning", saturate("ControllerLearning", sig)[0])

    def _command(self, engine: ScanEngine, r) -> None:
        v = r.values
        if self._last_cmd_seq == v["CommandSeq"]:
            return  # a repeated frame of the same command
        self._last_cmd_seq = v["CommandSeq"]
        cmd = int(v["Command"])
        if cmd in (Command.EXTEND, Command.RETRACT, Command.RUN_CYCLES):
            why = self.refuse_strokes(cmd)
            if why:
                self.refused[why] += 1
                engine.rejected_events += 1
                log.warning("stroke command %d refused: %s", cmd, why)
                return
        if cmd == Command.EXTEND:
            engine.start_stroke(Direction.EXTEND)
        elif cmd == Command.RETRACT:
            engine.start_stroke(Direction.RETRACT)
        elif cmd == Command.RUN_CYCLES:
            engine.start_stroke(Direction.EXTEND, max(1, int(v["Cycles"])))
        elif cmd == Command.STOP:
            engine.event(Event.STOP)
        elif cmd == Command.RESET_FAULT:
            engine.event(Event.RESET)
        elif cmd == Command.SET_PAYLOAD_MASS:
            self.payload_mass = float(v["PayloadMass"])   # applied between strokes (see node)
        else:
            engine.rejected_events += 1


@dataclass(frozen=True)
class ControllerSettings:
    """What a :class:`ControllerNode` is made of beside its bus, coordinates and scan engine."""
    dwell_scans: int = 0                          #: scans a cycle dwells at each end
    flash_dir: str | None = None                  #: emulated flash (two banks): coordinates from its table
    cylinder: tuple | None = None                 #: (stroke [m], mass [kg], pressure [Pa]) for the table
    secret: bytes | None = DEFAULT_SECRET         #: the security-access secret (None: access refused)
    dead_length: float = 0.01                     #: x01 [m]: the stroke runs x01 .. L - x01
    valve_type: int = 0                           #: the valve the outputs drive (dbc.valves)
    compensation: Compensation | None = None      #: dead-time compensation (None: edges at the scans)
    learn: LearnConfig | None = None              #: learning of the braking start (None: off)
    learned_dir: str | None = None                #: where the learned record is kept
    stroke_ends: tuple | None = None              #: the learner's stroke [m] (default x01 .. L - x01)
    #: the learner's first stroke starts at the table's braking start when the table is robust
    #: (made over an uncertainty set: late of the cliff for every plant of the set, by its
    #: proof), else the conservative offset later
    learn_start_auto: bool = False
    #: the largest promise of a table this controller takes [m/s] (firmware_sim.table.check_promise)
    max_impact: float = DEFAULT_MAX_IMPACT
    #: a switching program ({Direction: firmware_sim.program.PhasePlan}) in place of the 4/2 map
    plans: dict | None = None
    #: the process image's I/O: (network, lockstep, status period, polling=) -> an object like
    #: ControllerIO (None: ControllerIO, the DBC profile; firmware_sim.canopen.CanopenIO)
    io_factory: object = None


class ControllerNode:
    """Network + program + engine (+ the flashed table); a context manager that always shuts
    the bus down.  ``settings`` (:class:`ControllerSettings`), or its fields as keywords."""

    def __init__(self, network: Network, coordinates: Coordinates, config: EngineConfig,
                 settings: ControllerSettings | None = None, **fields):
        s = dataclasses.replace(settings or ControllerSettings(), **fields)
        self.settings = s
        self.network = network
        self.max_impact = s.max_impact
        self.io = (s.io_factory or ControllerIO)(network, config.clock == "lockstep", config.status_period,
                                                 polling=config.busy_wait)
        self.io.period = config.period
        self.learned_store = None
        learner = self._learner(config, s) if s.learn is not None else None
        compensation = s.compensation.validate() if s.compensation is not None else None
        self.io.learner = learner
        self.learn_start_auto = s.learn_start_auto
        self.io.compensating = compensation is not None
        if s.plans is not None and (s.flash_dir or learner is not None):
            raise ParameterError("a switching program given as an option runs with its own coordinates, without a "
                                 "table or learning (a table of programs brings its program: table generate "
                                 "--program)")
        self.program = ControlProgram(coordinates.validate() if coordinates is not None else None,
                                      dwell_scans=s.dwell_scans, compensation=compensation,
                                      period=config.period, learner=learner, plans=s.plans,
                                      rescue=s.plans is None and (compensation is not None or learner is not None),
                                      seq_interval=self.io.seq_interval(config.period))
        if s.flash_dir is None and learner is not None:
            self.io.on_housekeeping = self._payload_only   # a payload mass selects what is learned for it
        self.engine = ScanEngine(self.program, self.io, config)
        self.fallback = coordinates
        self.cylinder = s.cylinder          # (stroke [m], mass [kg], pressure [Pa]) for the table
        self.dead_length = s.dead_length    # x01 of this cylinder [m]: the stroke runs x01 .. L - x01
        self.io.valve_type = s.valve_type   # before the table is looked at: a table is for one valve
        self.banks = None
        self.table_note = "no table: coordinates from the options"
        self.uds = None
        self._link = None
        if s.flash_dir:
            self._attach_flash(s)

    def _learner(self, config: EngineConfig, s: ControllerSettings) -> Learner:
        """The learner of the braking start, with the record its directory holds (the store kept
        in :attr:`learned_store`)."""
        stroke_ends = s.stroke_ends
        if stroke_ends is None:
            if s.cylinder is None:
                raise ParameterError("learning needs the cylinder's stroke: --stroke (and --x01)")
            stroke_ends = (s.dead_length, s.cylinder[0] - s.dead_length)
        states = {}
        if s.learned_dir:
            check_directory(s.learned_dir, "--learned-dir")   # a file, unwritable, /proc/...: refused
            self.learned_store = LearnedStore(s.learned_dir, RECORD_NAMES[self.io.PROFILE])
            states = self.learned_store.load(s.learn)
            for slot, why in self.learned_store.errors.items():
                log.warning("learned record slot %s refused: %s", slot, why)
        # realtime: the plant sends kinematics at their DBC cycle (a CANopen encoder at each SYNC),
        # lockstep one per scan
        seq_interval = self.io.seq_interval(config.period) or config.period
        return Learner(s.learn, *stroke_ends, states=states, on_update=self._learned, seq_interval=seq_interval,
                       mass=s.cylinder[1] if s.cylinder is not None else 0.0)

    def _attach_flash(self, s: ControllerSettings) -> None:
        """The flash banks, their table applied, and the UDS server that downloads the next."""
        from .flash import FlashBanks
        from .uds import IsoTpLink, UdsServer
        if s.cylinder is None:
            raise ParameterError("a flashed table needs the cylinder: --stroke, --mass and --pressure")
        self.banks = FlashBanks(s.flash_dir, accept=self.fits)
        self.apply_table()
        self.uds = UdsServer(self.banks, busy=self._moving, on_activate=lambda t: self.apply_table(),
                             on_reset=self._ecu_reset, secret=s.secret)
        if self.program.learner is not None:
            self.uds.learned = _LearnedAccess(self)
        self._link = IsoTpLink(self.network, self.uds)
        self.io.on_housekeeping = self._between_strokes
        self.io.refuse_strokes = self._refuse_strokes

    def _refuse_strokes(self, cmd) -> str | None:
        """Why the flashed controller refuses the stroke command ``cmd`` now: a download open, or
        cycles with a table made for strokes from rest (only a cycle's first stroke starts from
        rest: the ones after it start from the state the stroke and the dwell before leave, for
        which that table has no proof; single strokes it takes)."""
        from .table import made_from_rest
        if self.uds.download_open:
            return "a table download is open"
        if cmd == Command.RUN_CYCLES and self.banks.table is not None and made_from_rest(self.banks.table.metadata):
            return "the table is made for strokes from rest, not for cycles"
        return None

    def fits(self, table, cylinder=None) -> tuple[float, float, float, float]:
        """The coordinates for this controller's cylinder, or TableError for a valid table that
        it must not use: one without an entry for its cylinder, made for another dead length or valve, or
        whose coordinates for this cylinder leave its real stroke [x01, L - x01].  Asked when a
        download ends (a table that does not fit is refused, the old one stays) and whenever a
        table is applied (one installed offline: no stroke starts, OUT_OF_TABLE says why)."""
        from .table import TableError
        L, m, p = cylinder or self.cylinder
        x01 = self.dead_length
        if table.valve != self.io.valve_type:
            raise TableError(f"made for a {VALVE_NAMES.get(table.valve, table.valve)} valve, this controller "
                             f"drives a {VALVE_NAMES.get(self.io.valve_type, self.io.valve_type)}")
        if abs(table.x01 - x01) > 1e-6:
            raise TableError(f"made for a dead length x01 = {table.x01 * 1e3:g} mm, this cylinder has "
                             f"{x01 * 1e3:g} mm")
        # the margin and the proof hold for the scan (and the cycle) the table was made for: a
        # slower scan switches later than its late window, another dwell starts the strokes
        # from other states
        md = table.metadata
        period = self.engine.config.period
        made_scan = md.get("scan_period")
        if isinstance(made_scan, (int, float)) and period > made_scan * (1 + 1e-6):
            raise TableError(f"made for a {made_scan * 1e3:g} ms scan, this controller scans every "
                             f"{period * 1e3:g} ms")
        cyc = md.get("cycle")
        if isinstance(cyc, dict) and not cyc.get("from_rest", True) and isinstance(cyc.get("dwell_s"), (int, float)):
            dwell = self.program.dwell_scans * period
            if abs(dwell - cyc["dwell_s"]) > max(period, 1e-3):
                raise TableError(f"made for cycles with a {cyc['dwell_s'] * 1e3:g} ms dwell, this controller "
                                 f"dwells {dwell * 1e3:g} ms")
        if md.get("compensated") is True and self.program.compensation is None:
            raise TableError("made for the compensating controller (timestamped edges: its late window is "
                             f"{md.get('late_window', 0) * 1e3:g} ms), this controller switches at its scans "
                             "(--compensate)")
        made_for = md.get("params") if isinstance(md.get("params"), dict) else {}
        taus = [made_for.get(k) for k in ("tau_on", "tau_off")]
        if self.program.compensation is not None and any(isinstance(t, (int, float)) and t > 0 for t in taus):
            raise TableError("made for a valve with dead times (its coordinates are where to command it); a "
                             "compensating controller needs a table made for on-time switching (tau_on = tau_off = 0): "
                             "it places the edges early itself")
        check_promise(table, self.max_impact)
        if table.program is not None:
            return self._program_fits(table, L, m, p)
        e1, e2, r1, r2 = table.lookup(L, m, p)
        for name, v in (("extend x1", e1), ("extend x2", e2), ("retract x1", r1), ("retract x2", r2)):
            if not x01 - 1e-9 <= v <= L - x01 + 1e-9:
                raise TableError(f"{name} = {v * 1e3:.3f} mm for this cylinder is outside its stroke "
                                 f"[{x01 * 1e3:.3f}, {(L - x01) * 1e3:.3f}] mm")
        try:
            Coordinates(e1, e2, r1, r2).validate()
        except ValueError as e:
            raise TableError(f"coordinates for this cylinder: {e}") from None
        return e1, e2, r1, r2

    def _program_fits(self, table, L: float, m: float, p: float) -> tuple:
        """A table of programs' coordinates for this cylinder (``fits``), checked as the plans it makes."""
        from .table import TableError
        spec = table.program_spec()
        if self.program.learner is not None:
            raise TableError(f"a table of switching programs ({spec.name or table.program}): learning runs the "
                             "4/2 program only (--learn)")
        coords = table.lookup(L, m, p)
        self._program_plans(table, coords, L)
        return coords

    def _program_plans(self, table, coords: tuple, L: float) -> dict:
        from .table import TableError
        k, x01 = table.coord_counts[0], self.dead_length
        for i, v in enumerate(coords):
            if not x01 - 1e-9 <= v <= L - x01 + 1e-9:
                d, j = ("extend", i) if i < k else ("retract", i - k)
                raise TableError(f"{d} coordinate {j + 1} = {v * 1e3:.3f} mm for this "
                                 f"cylinder is outside its stroke [{x01 * 1e3:.3f}, {(L - x01) * 1e3:.3f}] mm")
        try:
            return program_plans(table.program_spec(), coords[:k], coords[k:], stops=(x01, L - x01))
        except ParameterError as e:
            raise TableError(f"the table's program for this cylinder: {e}") from None

    def _payload_only(self, engine) -> None:
        """Without a flashed table a payload mass only selects the learned corrections."""
        m = self.io.payload_mass
        if m is not None and not self.program.busy and self.program._dwell_left == 0:
            self.io.payload_mass = None
            self.program.learner.mass_key = float(m)

    def _learned(self, learner) -> None:
        """After every learning update: the record to flash (power-cut safe), the frame out."""
        if self.learned_store is not None:
            self.learned_store.save_later(learner.states)   # in a writer thread, never in the scan
        self.io.send_learning()

    def _moving(self) -> bool:
        return self.program.busy or abs(self.engine.image.velocity) > 1e-4

    def _ecu_reset(self) -> None:
        """ECUReset: boot again from flash (the newest valid bank) and start in STOP."""
        self.banks.boot()
        self.apply_table()
        if self.engine.state == State.FAULT:
            self.engine.event(Event.RESET)
        else:
            self.engine.event(Event.STOP)

    def apply_table(self, mass: float | None = None) -> bool:
        """Coordinates for the configured cylinder from the active table, by interpolation."""
        from .states import FaultCode
        from .table import TableError
        t = self.banks.table if self.banks else None
        if t is None:
            # never the coordinates of the options instead: a controller with a flash runs its table
            self.engine.inhibit = FaultCode.TABLE_INVALID
            self.table_note = "no valid table in flash: " + ("; ".join(
                f"bank {b}: {e}" for b, e in sorted(self.banks.boot_errors.items())) or "both banks empty")
            log.warning("%s; no stroke will start", self.table_note)
            return False
        L, m, p = self.cylinder
        if mass is not None:
            m = mass
            if self.program.learner is not None:
                self.program.learner.mass_key = float(mass)   # corrections are kept per payload mass
        try:
            coords = self.fits(t, (L, m, p))
            if t.program is None:
                self.program.coordinates = Coordinates(*coords).validate()
                self.program.use_plans(None)
            else:
                self.program.use_plans(self._program_plans(t, coords, L))
        except (TableError, ValueError) as e:
            self.engine.inhibit = FaultCode.OUT_OF_TABLE
            self.table_note = f"table {t.sequence} cannot be used for this cylinder: {e}; no stroke will start"
            log.warning("%s", self.table_note)
            return False
        self.engine.inhibit = FaultCode.NONE
        self.cylinder = (L, m, p)
        lr = self.program.learner
        if lr is not None and self.learn_start_auto:
            import dataclasses
            robust = isinstance(t.metadata.get("uncertainty"), dict)
            start = 0.0 if robust else LearnConfig.start_offset
            if lr.config.start_offset != start:
                lr.config = dataclasses.replace(lr.config, start_offset=start)
                log.info("learning starts %s", "at the robust table's braking start (late of the cliff for "
                         "every plant of its uncertainty set)" if robust else f"{start * 1e3:g} mm later than the table")
        self.io.table_id = t.sequence
        k = t.coord_counts[0]
        mm = lambda c: "/".join(f"{v * 1e3:.3f}" for v in c)  # noqa: E731
        self.table_note = (f"table {t.sequence}: " + ("" if t.program is None else f"program {t.program}, ")
                           + f"extend {mm(coords[:k])} mm, retract {mm(coords[k:])} mm for L={L * 1e3:g} mm, "
                           f"m={m:g} kg, pm={p * 1e-6:g} MPa")
        log.info("%s", self.table_note)
        return True

    def _between_strokes(self, engine: ScanEngine) -> None:
        self._link.process()
        m = self.io.payload_mass
        # between strokes, and not in a cycle's dwell (the stroke before is learned from when it ends)
        if m is not None and not self.program.busy and self.program._dwell_left == 0:
            self.io.payload_mass = None
            self.apply_table(mass=m)

    def __enter__(self):
        # lockstep (and a busy-waiting realtime scan) reads the bus in the scan thread itself;
        # otherwise realtime snapshots the newest frames that a receive thread keeps
        self.network.start(thread=not (self.io.lockstep or self.io.polling))
        return self

    def __exit__(self, *exc):
        if self.program.learner is not None:
            self.program.stop()               # learn from the stroke under way, if it arrived
        if self.learned_store is not None and not self.learned_store.flush(5.0):
            log.error("the learned record was still being written at exit")
        try:
            # realtime: leave the valve de-energised; lockstep: a new frame would step the plant
            if self.network.bus is not None and not self.io.lockstep:
                self.io.write_outputs(OutputImage(deenergised=True), State.STOP if self.engine.state != State.FAULT
                                      else State.FAULT, self.engine.counter)
        except Exception:  # pragma: no cover - bus already gone
            pass
        self.network.shutdown()

    def report(self) -> dict:
        c, plans = self.program.coordinates, self.program.plans
        coords = [c.extend_x1 * 1e3, c.extend_x2 * 1e3, c.retract_x1 * 1e3, c.retract_x2 * 1e3] if plans is None \
            else [[v * 1e3 for v in plans[d].coords] for d in (Direction.EXTEND, Direction.RETRACT)]
        return {"state": self.engine.state.name, "fault": self.engine.fault.name,
                "inhibit": self.engine.inhibit.name,
                "coordinates_mm": coords,
                "program": None if plans is None else {d.name.lower(): {"name": plans[d].name, "phases": plans[d].describe(),
                                                                        "braking_phase": plans[d].brake}
                                                       for d in (Direction.EXTEND, Direction.RETRACT)},
                # the coordinates of the extend stroke a command begins (from rest), where it has its own
                "first_extend_mm": None if plans is None or plans[Direction.EXTEND].first_coords is None
                else [v * 1e3 for v in plans[Direction.EXTEND].first_coords],
                "table": self.table_note, "table_sequence": self.io.table_id,
                "fault_meaning": self.engine.fault.meaning, "strokes_done": self.program.strokes_done,
                "stats": self.engine.stats.as_dict(),
                "commands_refused": dict(self.io.refused), "rejected_events": self.engine.rejected_events,
                "compensation": None if self.program.compensation is None else {
                    "latency_ms": self.program.compensation.latency * 1e3,
                    "tau_on_ms": self.program.compensation.tau_on * 1e3,
                    "tau_off_ms": self.program.compensation.tau_off * 1e3},
                "learning": None if self.program.learner is None else {
                    "directions": self.program.learner.report(), "history": self.program.learner.history,
                    "record": None if self.learned_store is None else {
                        "directory": self.learned_store.dir, "sequence": self.learned_store.sequence,
                        # stored: the newest record is on flash (every write went through)
                        "stored": self.learned_store.slot is not None and not self.learned_store.write_errors,
                        "refused_slots": self.learned_store.errors, "write_errors": self.learned_store.write_errors,
                        "last_error": self.learned_store.last_error}},
                "uds": None if self.uds is None else {"refusals": self.uds.refusals, "last_error": self.uds.last_error,
                                                      "transport_errors": self._link.errors},
                "network": {"received": dict(self.network.counts), "sent": dict(self.network.sent),
                            "malformed_reasons": dict(self.network.malformed_reasons)},
                **({"canopen": self.io.report()} if hasattr(self.io, "report") else {})}


class _LearnedAccess:
    """The learned record as the UDS server reads and resets it."""

    def __init__(self, node: "ControllerNode"):
        self.node = node

    def read(self) -> bytes:
        lr = self.node.program.learner
        seq = self.node.learned_store.sequence if self.node.learned_store else 0
        return encode_record(lr.states, seq)

    @property
    def config(self):
        """What a written record is validated against (the learner's slope bounds)."""
        return self.node.program.learner.config

    def reset(self) -> None:
        lr = self.node.program.learner
        lr.reset()
        if self.node.learned_store is not None:
            self.node.learned_store.erase()
        log.warning("learned braking corrections reset over UDS")
        self.node.io.send_learning()

    def write(self, states: dict) -> None:
        """A whole learned record written by a tester (already validated as a stored one):
        stored first (FlashError: nothing changes), then the learner takes it."""
        lr = self.node.program.learner
        store = self.node.learned_store
        if store is not None:
            store.flush()
            store.save(states)
        lr.reset()
        for k, st in states.items():
            st.prev_c = st.prev_v = math.nan     # no secant across controllers
            lr.states[k] = st
        log.warning("learned braking corrections written over UDS (%d entries)", len(states))
        self.node.io.send_learning()


def parse_coords_mm(text: str, name: str) -> tuple:
    """'X1,X2,...' in mm -> the coordinates in m (1..7 of them); each finite, within 0..2000 mm."""
    try:
        vals = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        raise ParameterError(f"{name} must be coordinates in mm separated by commas (X1,X2,...), got {text!r}") \
            from None
    if not 1 <= len(vals) <= 7:
        raise ParameterError(f"{name} must be 1..7 coordinates in mm, got {text!r}")
    for v in vals:
        if not (v == v and 0.0 <= v <= 2000.0):
            raise ParameterError(f"{name} must be finite coordinates within 0..2000 mm, got {text!r}")
    return tuple(v * 1e-3 for v in vals)


def parse_pair_mm(text: str, name: str) -> tuple[float, float]:
    """'X1,X2' in mm -> (x1, x2) in m; both finite, within 0..2000 mm."""
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ParameterError(f"{name} must be X1,X2 in mm, got {text!r}") from None
    for v in (a, b):
        if not (v == v and 0.0 <= v <= 2000.0):
            raise ParameterError(f"{name} must be two finite coordinates within 0..2000 mm, got {text!r}")
    return a * 1e-3, b * 1e-3


def _counts_text(n: tuple) -> str:
    return f"{n[0]} coordinate(s)" if n[0] == n[1] else f"{n[0]} coordinate(s) extending and {n[1]} retracting"


def _coords_file(path: str, n: tuple | None = None, first: bool = False):
    """extend = [...], retract = [...] in mm (the 4/2's two each, or a program's ``n``: (extend,
    retract)); with
    ``first`` (a program's) also first_extend = [...], the coordinates of the extend stroke a
    command begins: then (extend, retract, first_extend or None)."""
    from dbc.options import load_toml, number
    doc = load_toml(path, "--coords")
    keys = ("extend", "retract", "first_extend") if first else ("extend", "retract")
    unknown = set(doc) - set(keys)
    if unknown:
        raise ParameterError(f"{path}: unknown key(s) {', '.join(sorted(map(str, unknown)))} ({', '.join(keys)})")
    out = []
    for key in keys:
        v = doc.get(key)
        if key == "first_extend" and v is None:
            out.append(None)
            continue
        want = None if n is None else n[1] if key == "retract" else n[0]
        if not (isinstance(v, list) and (len(v) == 2 if n is None else len(v) == want)):
            raise ParameterError(f"{path}: {key} must be [x1, x2] in mm" if n is None else
                                 f"{path}: {key} must be the program's {want} coordinate(s) in mm")
        out.append(tuple(number(f"{path}: {key}", a, 0.0, 2000.0, "mm") * 1e-3 for a in v))
    return out


#: what the controller accepts as its cylinder (the table image's plausible axes, in user units)
STROKE_MM, MASS_KG, PRESSURE_MPA = (10.0, 2000.0), (0.1, 10_000.0), (0.15, 1.6)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan-period", dest="period", type=arg_number(0.1, 100.0, "ms"), default=1.0, metavar="MS",
                   help="scan period [ms] (0.1..100)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--extend", default=None, metavar="X1,X2",
                   help="extend braking start,end [mm] (default 355,385); with --program the program's coordinates "
                        "of the extend stroke, as many as it has phases less one, in the order met")
    p.add_argument("--retract", default=None, metavar="X1,X2",
                   help="retract braking start,end [mm] (default 45,15); with --program those of the retract "
                        "stroke (descending)")
    p.add_argument("--first-extend", default=None, metavar="X1,...",
                   help="with --program: the coordinates of the extend stroke a command begins (EXTEND, the first "
                        "stroke of a cycles command: from rest) [mm], as many as --extend; the strokes begun "
                        "after a cycle's dwell run --extend's (default: --extend's for every extend)")
    p.add_argument("--coords", metavar="FILE.toml",
                   help="coordinates from a file: extend = [x1, x2], retract = [x1, x2] in mm (with --program: "
                        "the program's, and first_extend = [...] as --first-extend)")
    p.add_argument("--program", metavar="[NAME=]P1,...,Pk/HOLD",
                   help="a switching program for the independent ports (--valve 2/2) in place of the 4/2 map: "
                        "each phase's valve state for the extend stroke (SE, CE, CC, CCX, ...; the braking phase "
                        "marked *; a phase with a speed rule CE>CS@V:A[:LEAD]: CS while faster than the braking "
                        "curve to V m/s at the stop with A m/s^2, the speed taken LEAD s ahead, needs --stroke), / "
                        "the state held after the arrival, e.g. cutoff=SE,CE,*CC/CE; the retract stroke runs its "
                        "mirror, or after a | its own phases as the retract's valves take them (as many; e.g. "
                        "...|ES,EC,*EC>CC@0.015:0.7:0.02/EC).  pneumohil firmware also takes a "
                        "template's name (cutoff, cutoff-curve, ...; 4/2 on a directional valve: the paper's map).  "
                        "Not with --learn or --flash")
    p.add_argument("--watchdog-time", type=arg_number(0.0, 10_000.0, "ms", lo_open=True), metavar="MS",
                   help="scan time that counts towards the watchdog (default: 10 scan periods, at least 10 "
                        "ms, realtime; 100 ms lockstep)")
    p.add_argument("--watchdog-sensitivity", type=arg_whole(1, 1000), default=3, metavar="N")
    p.add_argument("--input-timeout", type=arg_number(0.0, 600_000.0, "ms", lo_open=True), default=20.0,
                   metavar="MS")
    p.add_argument("--spin", type=arg_number(0.0, 100_000.0, "us"), default=200.0, metavar="US",
                   help="busy-wait before a deadline")
    p.add_argument("--busy-wait", action="store_true",
                   help="realtime: never sleep; read the bus in the scan thread between scans and "
                        "spin (one core busy; no sleep wake-up latency, no receive thread)")
    p.add_argument("--dwell", type=arg_number(0.0, 60_000.0, "ms"), default=300.0, metavar="MS",
                   help="dwell between strokes of a cycle")
    p.add_argument("--start", metavar="extend|retract|cycles:N", help="go to RUN at once with this job")
    p.add_argument("--max-scans", type=arg_whole(1, 10 ** 9), help="stop after this many scans (1..1e9)")
    p.add_argument("--duration", type=arg_number(0.0, 1e6, "s", lo_open=True), metavar="S",
                   help="stop after this long")
    p.add_argument("--stats", metavar="FILE.json", help="write the final report here at exit")
    p.add_argument("--flash", metavar="DIR", help="emulated flash (two banks); coordinates from its table")
    p.add_argument("--max-impact", type=arg_number(0.0, 10.0, "m/s", lo_open=True), default=DEFAULT_MAX_IMPACT,
                   metavar="M/S", help="refuse a table whose promise (its bound on every impact) is above this "
                                       f"(default {DEFAULT_MAX_IMPACT:g} m/s)")
    p.add_argument("--stroke", type=arg_number(*STROKE_MM, "mm"), metavar="MM", help="the cylinder, for the table lookup")
    p.add_argument("--mass", type=arg_number(*MASS_KG, "kg"), metavar="KG")
    p.add_argument("--pressure", type=arg_number(*PRESSURE_MPA, "MPa"), metavar="MPA", help="supply, absolute")
    p.add_argument("--x01", type=arg_number(0.1, 1000.0, "mm"), default=10.0, metavar="MM",
                   help="the cylinder's dead length: its stroke runs x01 .. L - x01 (default 10, the paper's); "
                        "a table made for another is refused")
    p.add_argument("--secret-file", metavar="FILE",
                   help="the security-access secret, 16..64 bytes as hex (else $PNEUMOHIL_SECRET; without "
                        "either, security access is refused and nothing can be flashed); never on the command line")
    p.add_argument("--dev-secret", action="store_true",
                   help="use the public development secret (anyone can compute its keys; warns on stderr)")
    p.add_argument("--valve", choices=tuple(VALVE_TYPES), default="4/2", type=lambda s: s.strip().lower(),
                   help="the valve the outputs drive (default the paper's monostable 4/2)")
    p.add_argument("--fault-output", choices=("deenergise", "retract", "extend"), default="deenergise",
                   help="outputs in FAULT: every solenoid off (the valve's own safe state; a 4/2 then "
                        "EXTENDS unbraked), or drive to a position (default deenergise)")
    p.add_argument("--rt-priority", type=arg_whole(0, 99), default=0, metavar="N",
                   help="run the scan with SCHED_FIFO priority N (1..99; needs the right to)")
    p.add_argument("--extra-program-time", type=arg_number(0.0, 1000.0, "ms"), default=0.0, metavar="MS",
                   help="fault injection: make the program this much slower")
    g = p.add_argument_group("dead-time compensation and learning")
    g.add_argument("--compensate", action="store_true",
                   help="predict each coordinate's crossing and place the valve edge early by the valve's dead "
                        "time and the latency (a timestamped edge within the scan)")
    g.add_argument("--latency", type=arg_number(0.0, 200.0, "ms"), default=0.0, metavar="MS",
                   help="compensation: from the scan to the plant applying the frame (0 in lockstep)")
    g.add_argument("--tau-on", type=arg_number(0.0, 200.0, "ms"), default=0.0, metavar="MS",
                   help="compensation: the valve's dead time when a solenoid is energised (data sheet)")
    g.add_argument("--tau-off", type=arg_number(0.0, 200.0, "ms"), default=0.0, metavar="MS",
                   help="compensation: ... when it is de-energised")
    g.add_argument("--learn", action="store_true",
                   help="learn the braking start from stroke to stroke (kept per direction and payload mass in the "
                        "flash directory's learned record; needs --stroke)")
    g.add_argument("--learned-dir", metavar="DIR",
                   help="where the learned record is kept (default: the --flash directory; neither: not kept)")
    g.add_argument("--learn-start", type=arg_number(0.0, 20.0, "mm"), default=None,
                   metavar="MM", help="the first stroke of an untaught cylinder brakes this much later than "
                                      f"the table (default {LearnConfig.start_offset * 1e3:g}; 0 with a robust "
                                      "table: its braking start is late of the cliff for every plant of its set)")
    g.add_argument("--learn-target", type=arg_number(0.1, 900.0, "mm/s"), default=LearnConfig.target * 1e3,
                   metavar="MM/S", help=f"arrival velocity aimed at (default {LearnConfig.target * 1e3:g})")
    add_cpu_option(p)
    add_bus_options(p)
    add_canopen_options(p)
    p.add_argument("--eds", action="append", default=[], metavar="DEVICE=FILE",
                   help="CANopen: a real device's EDS file in place of ours (dbc/canopen/eds)")
    p.add_argument("--sync-cob-id", default=None, metavar="ID",
                   help="CANopen: the SYNC's COB-ID, written into each device's 0x1005 (default 0x080, CiA 301's; "
                        "our tool's ControllerCommand has that id too: with pneumohil bench or flash on the bus give "
                        "another, e.g. 0x200; refused: CiA 301's restricted ids, a device's own and our frames)")
    p.add_argument("--image-frame", action="store_true",
                   help="CANopen: also send the DBC profile's ValveCommand each scan (the output image, for a "
                        "recorder such as the bench's; its id 0x100 is CANopen's TIME: not on a bus with TIME consumers)")


#: the cylinder a controller without --stroke is checked against: the paper's, 400 mm [mm]
DEFAULT_STROKE_MM = 400.0


def _check_program_against_the_cylinder(args, plans: dict) -> None:
    """A program's coordinates within the stroke [x01, L - x01] of the cylinder (given or the
    default), named by option."""
    L = DEFAULT_STROKE_MM if args.stroke is None else args.stroke
    which = f"--stroke {L:g} mm" if args.stroke is not None else f"the default stroke {L:g} mm (give --stroke)"
    lo, hi = args.x01 * 1e-3, (L - args.x01) * 1e-3
    for coords, opt in ((plans[Direction.EXTEND].coords, "--extend"), (plans[Direction.RETRACT].coords, "--retract"),
                        (plans[Direction.EXTEND].first_coords or (), "--first-extend")):
        for j, v in enumerate(coords):
            if not lo - 1e-12 <= v <= hi + 1e-12:
                raise ParameterError(f"{opt} coordinate {j + 1} = {v * 1e3:g} mm is outside the stroke "
                                     f"[{lo * 1e3:g}, {hi * 1e3:g}] mm of {which}")


def _plans_from_args(args) -> dict | None:
    """--program (with --extend/--retract or --coords): the switching program's plans, or None
    for the paper's 4/2 map; every refusal names the option."""
    text = getattr(args, "program", None)
    valve = VALVE_TYPES[args.valve]
    if text is None or (text.strip() == "4/2" and valve != PORTS):
        if getattr(args, "first_extend", None) is not None:
            raise ParameterError("--first-extend is for --program (a switching program's first stroke from rest); "
                                 "the 4/2 map runs --extend on every extend stroke")
        if valve == PORTS and not args.flash:
            raise ParameterError("--valve 2/2 (independent ports) runs a switching program: give --program (e.g. "
                                 "cutoff=SE,CE,*CC/CE; pneumohil firmware also takes a template's name), or "
                                 "--flash a table of programs (table generate --program)")
        return None
    if "/" not in text or text.strip() == "4/2":
        raise ParameterError(f"--program {text!r} is no program of phases ([NAME=]P1,...,Pk/HOLD, e.g. "
                             "cutoff=SE,CE,*CC/CE): a template's name is resolved by pneumohil firmware and pneumohil "
                             "bench, python -m firmware_sim takes the phases")
    spec = parse_program(text)
    label = spec.name or text
    if valve != PORTS:
        raise ParameterError(f"--program {label!r} is made of independent-port states: it runs on --valve 2/2, this "
                             f"controller drives a {args.valve} valve")
    if args.learn:
        raise ParameterError(f"--learn runs the 4/2 program only (its two crossings): not with --program {label!r}")
    if args.flash:
        raise ParameterError(f"--flash: a flashed table brings its own program and coordinates (a table of "
                             f"programs: table generate --program): not with --program {label!r}")
    n = spec.counts
    given = getattr(args, "first_extend", None)
    first = None if given is None else parse_coords_mm(given, "--first-extend")
    if args.coords:
        ext, ret, in_file = _coords_file(args.coords, n, first=True)
        if in_file is not None and first is not None:
            raise ParameterError(f"--first-extend and {args.coords}'s first_extend: give one or the other")
        first = first if in_file is None else in_file
    else:
        if args.extend is None or args.retract is None:
            raise ParameterError(f"--program {label!r} takes {_counts_text(n)} a stroke: give --extend and "
                                 "--retract (or --coords)")
        ext, ret = parse_coords_mm(args.extend, "--extend"), parse_coords_mm(args.retract, "--retract")
    stops = None
    if any(r is not None for r in spec.all_rules):
        if args.stroke is None:
            raise ParameterError(f"--program {label!r} has a speed rule: its braking curve ends at the stroke's stop, "
                                 "give --stroke (and --x01) of the cylinder")
        stops = (args.x01 * 1e-3, (args.stroke - args.x01) * 1e-3)
    plans = program_plans(spec, ext, ret, first, stops)
    _check_program_against_the_cylinder(args, plans)
    return plans


def _check_against_the_cylinder(args, coords: Coordinates | None) -> None:
    """Every position against the cylinder it will be used with, given (--stroke) or the
    default (the paper's 400 mm): the dead length leaves a stroke, and each coordinate lies
    within that stroke, [x01, L - x01] (before, only with --stroke, --learn or --flash)."""
    L = DEFAULT_STROKE_MM if args.stroke is None else args.stroke
    which = f"--stroke {L:g} mm" if args.stroke is not None else f"the default stroke {L:g} mm (give --stroke)"
    if not 2 * args.x01 < L:
        raise ParameterError(f"--x01 {args.x01:g} mm leaves no stroke of {which}")
    if coords is None:
        return
    lo, hi = args.x01 * 1e-3, (L - args.x01) * 1e-3
    for name, v in (("--extend x1", coords.extend_x1), ("--extend x2", coords.extend_x2),
                    ("--retract x1", coords.retract_x1), ("--retract x2", coords.retract_x2)):
        if not lo - 1e-12 <= v <= hi + 1e-12:
            raise ParameterError(f"{name} = {v * 1e3:g} mm is outside the stroke [{lo * 1e3:g}, {hi * 1e3:g}] mm "
                                 f"of {which}")
    # the rule of the table image (firmware_sim.table.MIN_ACCELERATION): a braking start at the
    # stroke's own start leaves no acceleration, the piston would never get going
    for name, v, start in (("--extend x1", coords.extend_x1, lo + MIN_ACCELERATION),
                           ("--retract x1", coords.retract_x1, hi - MIN_ACCELERATION)):
        if (v <= start + 1e-12) if name.startswith("--extend") else (v >= start - 1e-12):
            raise ParameterError(f"{name} = {v * 1e3:g} mm is at the stroke's start ({(lo if name.startswith('--e') else hi) * 1e3:g} "
                                 f"mm) of {which}: no acceleration, the piston would never get going")


def _coordinates_from_args(args) -> Coordinates:
    """--extend/--retract (or --coords), checked against the cylinder they will be used with."""
    e1, e2 = parse_pair_mm("355,385" if args.extend is None else args.extend, "--extend")
    r1, r2 = parse_pair_mm("45,15" if args.retract is None else args.retract, "--retract")
    if args.coords:
        (e1, e2), (r1, r2) = _coords_file(args.coords)
    coords = Coordinates(e1, e2, r1, r2).validate()
    # a controller with a flash runs its table, never the options' coordinates (the bench's
    # defaults, 355,385, lie outside a 350 mm stroke): only the dead length is checked then
    _check_against_the_cylinder(args, None if args.flash else coords)
    return coords


def _engine_config_from_args(args) -> EngineConfig:
    return EngineConfig(period=args.period * 1e-3, clock=args.clock,
                        watchdog_time=None if args.watchdog_time is None else args.watchdog_time * 1e-3,
                        watchdog_sensitivity=args.watchdog_sensitivity, input_timeout=args.input_timeout * 1e-3,
                        spin=min(args.spin * 1e-6, args.period * 1e-3), busy_wait=args.busy_wait,
                        extra_program_time=args.extra_program_time * 1e-3,
                        fault_output=args.fault_output).validate()


def _job_from_args(args):
    """--start: (direction, cycles) to go to RUN with at once, or None."""
    if not args.start:
        return None
    if args.start in ("extend", "retract"):
        return (Direction.EXTEND if args.start == "extend" else Direction.RETRACT, 0)
    if args.start.startswith("cycles:") and args.start[7:].isdigit() and 0 < int(args.start[7:]) <= 1000:
        return (Direction.EXTEND, int(args.start[7:]))
    raise ParameterError(f"--start must be extend, retract or cycles:N (N 1..1000), got {args.start!r}")


def _compensation_from_args(args) -> Compensation | None:
    if args.compensate:
        return Compensation(latency=args.latency * 1e-3, tau_on=args.tau_on * 1e-3,
                            tau_off=args.tau_off * 1e-3, valve_type=VALVE_TYPES[args.valve]).validate()
    if args.latency or args.tau_on or args.tau_off:
        raise ParameterError("--latency, --tau-on and --tau-off are for --compensate")
    return None


def _learning_from_args(args) -> tuple[LearnConfig | None, tuple | None]:
    """(the learner's configuration, its stroke ends [m]), or (None, None) without --learn."""
    if not args.learn:
        if args.learned_dir:
            raise ParameterError("--learned-dir is for --learn")
        return None, None
    if args.stroke is None:
        raise ParameterError("--learn needs --stroke (the learner places x2 before the cap)")
    if not 2 * args.x01 < args.stroke:
        raise ParameterError(f"--x01 {args.x01:g} mm leaves no stroke of --stroke {args.stroke:g} mm")
    target = args.learn_target * 1e-3
    start = LearnConfig.start_offset if args.learn_start is None else args.learn_start * 1e-3
    learn = LearnConfig(start_offset=start, target=target,
                        accept=min(max(LearnConfig.accept, target + 0.01), 1.0)).validate()
    return learn, (args.x01 * 1e-3, (args.stroke - args.x01) * 1e-3)


def _cylinder_from_args(args) -> tuple | None:
    """The cylinder a flashed table is looked up for: (stroke [m], mass [kg], pressure [Pa])."""
    if not args.flash:
        return None
    if None in (args.stroke, args.mass, args.pressure):
        raise ParameterError("--flash needs --stroke, --mass and --pressure (the cylinder to look up)")
    if not 2 * args.x01 < args.stroke:
        raise ParameterError(f"--x01 {args.x01:g} mm leaves no stroke of --stroke {args.stroke:g} mm")
    return (args.stroke * 1e-3, args.mass, args.pressure * 1e6)


def settings_from_args(args) -> tuple[Coordinates, EngineConfig, ControllerSettings, tuple | None]:
    """The node the options describe: (coordinates, engine configuration, settings, the job of
    --start), every option checked (ParameterError naming it) before anything opens."""
    plans = _plans_from_args(args)
    coords = _coordinates_from_args(args) if plans is None else None
    cfg = _engine_config_from_args(args)
    job = _job_from_args(args)
    if args.stats:
        check_output(args.stats, "--stats")
    compensation = _compensation_from_args(args)
    learn, stroke_ends = _learning_from_args(args)
    cyl = _cylinder_from_args(args)
    from .security import load_secret
    secret, source = load_secret(args.secret_file, dev=args.dev_secret, required=False)
    if args.flash and secret is None:
        log.warning("%s: security access is refused, nothing can be flashed or written", source)
    settings = ControllerSettings(
        dwell_scans=int(round(args.dwell / args.period)), flash_dir=args.flash, cylinder=cyl, secret=secret,
        dead_length=args.x01 * 1e-3, valve_type=VALVE_TYPES[args.valve], compensation=compensation, learn=learn,
        learned_dir=args.learned_dir or args.flash if args.learn else None, stroke_ends=stroke_ends,
        learn_start_auto=args.learn and args.learn_start is None, max_impact=args.max_impact, plans=plans)
    return coords, cfg, settings, job


def run_from_args(args) -> int:
    coords, cfg, settings, job = settings_from_args(args)
    check_profile_options(args, (("node_id", "--node-id"), ("eds", "--eds"), ("image_frame", "--image-frame"),
                                 ("sync_cob_id", "--sync-cob-id")))
    if getattr(args, "profile", "dbc") == "canopen":
        from . import canopen
        settings = dataclasses.replace(settings, io_factory=functools.partial(
            canopen.CanopenIO, master=canopen.settings_from_args(args)))
    bus_cfg = bus_config_from_args(args)
    poll_spin = poll_spin_from_args(args)
    pin_to_cpus(args.cpu)
    prepared = prepare_process_for_scanning(args.rt_priority)
    log.info("process prepared: %s", prepared)
    stop = threading.Event()
    stop_on_signals(stop)
    net = Network(open_bus(bus_cfg), own_names=("ValveCommand", "ControllerStatus", "ControllerLearning"))
    net.poll_spin = poll_spin
    try:
        node = ControllerNode(net, coords, cfg, settings)
    except BaseException:
        net.shutdown()
        raise
    with node:
        node.io.prepare()
        if job:
            node.engine.start_stroke(*job)
        try:
            node.engine.run(max_scans=args.max_scans, duration=args.duration, stop=stop)
        finally:
            if node.program.learner is not None:
                # learn from the stroke under way before the report, as the exit does: a run that
                # ends in its last stroke's dwell (no next stroke closes it) reported one stroke
                # less than it learned from (a realtime test under load saw 3 of 4)
                node.program.stop()
            rep = node.report()
            if args.stats:
                write_files({args.stats: json.dumps(rep, indent=2)}, "--stats")
            net.check()
    if node.engine.state == State.FAULT:
        print(f"error: the controller ended in FAULT ({node.engine.fault.meaning})", file=sys.stderr)
        return EXIT_INCOMPLETE      # the run did not go through, like a bench run that ends in FAULT
    return 0


def main(argv=None) -> int:
    return node_main(argv, "python -m firmware_sim", "the PLC-style controller node", "firmware",
                     add_arguments, run_from_args)
