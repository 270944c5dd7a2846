"""The plant CAN node: the RK4 model of a cylinder behind the frames of ``pneumohil.dbc``.

Receives the valve command, integrates the model at its own step (<= 0.1 ms) and publishes the
sensor frames at their DBC rates.  ``realtime``: the model runs in step with the wall clock and
a valve command takes effect the moment it arrives.  ``lockstep``: every valve command advances
the model by exactly one scan period and is answered with the frames of that instant; a repeated
command (same counter) is answered again without stepping, so a lost frame costs a resend, not a
step.  Run it with ``pneumohil plant`` or ``python -m plant``.

CAN has no sender authentication, so the valve command's ScanCounter is what tells the
controller's frames from anyone else's: a frame whose counter does not continue the sequence
(another sender, an old frame arriving late, a controller that restarted) is *out of sequence*
and is not acted upon.  The plant follows a new sequence only when its sender shows that it
means it: in lockstep by sending the same counter again (a lockstep controller resends until it
is answered), in realtime by continuing from it with the next frame.  A single spoofed frame
with its counter 200 ahead is therefore counted and ignored, and the controller's next frame is
answered as if it had not been there.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import threading
import time

import numpy as np

from dbc import Network, add_bus_options, bus_config_from_args, database, open_bus, poll_spin_from_args
from dbc.face import ImpactStop, modulus, saturate, span, wrap
from dbc.errors import ParameterError
from dbc.nodecli import add_cpu_option, node_main, pin_to_cpus, stop_on_signals
from dbc.options import arg_number, check_output, write_files
from dbc.valves import PORT_SIGNALS, PORTS, port_state_of_signals
from dbc.canopen import add_canopen_options, check_profile_options

from . import _kernels as K
from . import valve as VALVE
from .integrate import get_tableau
from .layout import MSI, MVE, P1, P2, T1, T2, V, X
from .model import initial_state
from .params import CylinderParams
from . import canopen as _canopen

__all__ = ["PlantModel", "PlantNode", "add_arguments", "run_from_args", "main"]

log = logging.getLogger(__name__)


#: lockstep: an out-of-sequence counter is followed (a restarted controller) once it came this
#: many times in a row: a waiting controller resends every 20 ms, while a frame replayed twice
#: (a recorder's stale copy, a spoofer) must not make the plant step again
RESYNC_REPEATS = 3

#: a touch of a cap keeps its end switch closed in at least the next kinematics frame and for
#: this long [s]: a controller scanning more slowly than the frames still sees it
END_SWITCH_HOLD = 0.01

#: the valve frame's ScanCounter wraps at this (the DBC's 16 bits)
_SCAN_MOD = modulus("ValveCommand", "ScanCounter")


class PlantModel:
    """One cylinder, advanced in time with the same kernel as the simulator's sampled mode."""

    def __init__(self, params: CylinderParams, h: float = 1e-4, method: str = "rk4",
                 direction: str = "extend"):
        params.validate()
        if not 0 < h <= 1e-4 + 1e-15:
            raise ValueError(f"plant step must be in (0, 0.1] ms, got {h * 1e3:g} ms")
        self.params = params
        self.q = params.to_vector()
        self.h = h
        self.tab = get_tableau(method)
        self.y = initial_state(params, direction)
        self.t = 0.0
        #: the commanded spool position (the independent ports: the state code; at power-up every
        #: valve closed, their solenoids' rest state)
        self.valve = 0.0 if params.valve == PORTS else 1.0 if direction == "extend" else 0.0
        self.vs = VALVE.new_valve(self.valve)                 #: the valve's schedule (plant.valve)
        self.timed = params.valve_timed
        self.trk = K.new_track(1.0, self.y)
        self._rec = np.empty((0, K.RECW))
        self.impact_log: list[tuple[float, int, float]] = []  #: (time [s], stop 1/2, |v| [m/s])
        self._touched: dict[int, float] = {}                  #: stop 1/2 -> time of its last touch
        # compile (or load from numba's cache) the kernel now, before the node announces itself
        # on the bus: a first compile takes seconds, longer than a lockstep peer waits
        K.advance(self.y.copy(), self.valve, self.q, 0.0, self.h, self.tab.A, self.tab.b, self.trk.copy(),
                  self._rec, 0, 0.0)

    def close(self) -> None:
        """Nothing to free (an FMU in the model's place has: :class:`plant.fmu.FmuPlant`)."""

    def advance(self, duration: float) -> None:
        if duration <= 0:
            return
        n0 = self.impacts
        if self.timed:
            K.advance_timed(self.y, self.vs, self.q, duration, self.h, self.tab.A, self.tab.b,
                            self.trk, self._rec, 0, self.t)
        else:
            K.advance(self.y, float(self.valve), self.q, duration, self.h, self.tab.A, self.tab.b,
                      self.trk, self._rec, 0, self.t)
        self.t += duration
        if self.impacts != n0:
            self.impact_log.append((float(self.trk[K.TK_IMPT]), self.impact_stop, self.impact_velocity))
            self._touched[self.impact_stop] = float(self.trk[K.TK_IMPT])

    def step(self, duration: float, y_retract: int, y_extend: int = 0, edge: float = 0.0, ports=None) -> None:
        """One scan period of lockstep: the solenoids of the valve frame take effect ``edge``
        seconds into it (a timestamped edge; 0: at once), then the model runs to its end."""
        self.run_period(duration, [(edge if 0.0 < edge < duration else 0.0, (y_retract, y_extend, ports))])

    def run_period(self, duration: float, changes) -> None:
        """One period of ``duration`` [s] with the valve commands ``changes`` = [(when into the
        period [s], (ValveY, ValveY2, port state or None))] applied in that order at their
        instants, as the simulator's sampled controller splits its period (plant._sampled)."""
        pos = 0.0
        for rel, cmd in changes:
            if rel - pos > 0.0:
                self.advance(rel - pos)
            self.command(*cmd)
            pos = rel
        if duration - pos > 0.0:
            self.advance(duration - pos)

    def command(self, y_retract: int, y_extend: int = 0, ports=None) -> None:
        """The controller's solenoid outputs, now: the valve moves as its type and timing say
        (``ports``: the state code the port solenoids command, for the independent ports)."""
        if self.params.valve == PORTS:
            self.valve = float(0 if ports is None else ports)
        else:
            self.valve = float(VALVE.target_of_solenoids(bool(y_retract), bool(y_extend), self.valve,
                                                         float(self.params.valve)))
        if self.timed:
            VALVE.command(self.vs, self.t, self.valve, self.q)

    @property
    def spool(self) -> float:
        """Where the spool is now (the commanded position where the valve switches at once)."""
        return float(self.vs[VALVE.VS_U]) if self.timed else self.valve

    @property
    def impacts(self) -> int:
        return int(self.trk[K.TK_NIMPACT])

    @property
    def impact_velocity(self) -> float:
        return abs(float(self.trk[K.TK_IMPV]))

    @property
    def impact_stop(self) -> int:
        s = int(self.trk[K.TK_IMPSTOP])
        return {0: ImpactStop.NONE, -1: ImpactStop.RETRACTED, 1: ImpactStop.EXTENDED}[s]

    def end_switches(self) -> tuple[bool, bool]:
        """(retracted, extended): closed within the band of its stop, or touched since the last
        kinematics frame and less than END_SWITCH_HOLD ago (a pulse-stretched input: a piston
        that hits a cap and leaves it within one scan is still seen, as the simulator's sampled
        controller sees it)."""
        x = self.y[X]
        return (x <= self.params.x_start + K.END_SWITCH_BAND or 1 in self._touched,
                x >= self.params.x_end - K.END_SWITCH_BAND or 2 in self._touched)

    def switches_reported(self) -> None:
        """A kinematics frame went out: touches older than END_SWITCH_HOLD are forgotten."""
        self._touched = {k: t for k, t in self._touched.items() if self.t - t < END_SWITCH_HOLD}


class PlantNode:
    """The model on the bus.  Context manager; ``run()`` returns on ``stop`` or the duration."""

    def __init__(self, network: Network, model: PlantModel, clock: str = "realtime",
                 period: float = 1e-3, latency: float = 0.0):
        if clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock must be realtime or lockstep, got {clock!r}")
        if not (latency == latency and 0.0 <= latency <= 0.1) or (latency and clock != "lockstep"):
            raise ParameterError(f"latency must be within 0..100 ms and is for the lockstep clock (realtime has the "
                                 f"bus's own), got {latency * 1e3:g} ms with {clock}")
        #: lockstep: a valve frame acts this long after the start of the period it advances [s],
        #: as a bus between the controller and the valve would delay it (the simulator's
        #: SampledController.delay: whole periods late, then the rest into a period)
        self.latency = latency
        self._late_scans = int(latency / period + 1e-12)
        self._late_rest = latency - self._late_scans * period
        if self._late_rest < 1e-15:
            self._late_rest = 0.0
        self._pipe: list = []           #: lockstep with a latency: (edge, command) of frames still on their way
        self._spill = None              #: (when into the next period, command): an effect past this period's end
        self._direction = None          #: the Direction of the last valve frame acted upon
        self.net = network
        self.model = model
        self.clock = clock
        self.period = period
        self.cycles = {m.name: (m.cycle_time or 0) * 1e-3 for m in database().messages}
        self.commands: queue.Queue = queue.Queue()
        self.last_counter = None
        self._candidate = None          #: an out-of-sequence counter, followed if its sender confirms it
        self._candidate_n = 0           #: how often it came in a row
        self.stats = {"steps": 0, "duplicates": 0, "stale": 0, "resyncs": 0, "clock_mismatch": 0,
                      "commands": 0, "out_of_sequence": 0, "edges": 0, "edges_beyond_period": 0,
                      "refused_frames": 0}
        self._pending: list = []        #: realtime: (instant [s], frame) of edges still to come
        #: frames whose value hit its signal's limit (sent saturated), by message.signal
        self.saturated: dict[str, int] = {}
        #: realtime: how far ahead a counter may be and still continue the sequence (lost frames)
        self.realtime_window = 64
        self._seq = 0
        self._next_pub = {}
        self._impacts_sent = 0
        network.subscribe("ValveCommand", self._on_valve)

    def _on_valve(self, r) -> None:
        if self.clock == "lockstep":
            self.step_lockstep(r)     # poll mode: we are in the node's own thread
        elif self._follows_realtime(int(r.values["ScanCounter"])):
            self.commands.put(r)

    def _out_of_sequence(self, c: int) -> None:
        self._candidate = c
        self.stats["out_of_sequence"] += 1
        if (self.last_counter - c) % _SCAN_MOD < _SCAN_MOD // 2:
            self.stats["stale"] += 1            # behind: an old frame arriving late (or a restart)

    def _follows_realtime(self, c: int) -> bool:
        """Realtime: does a frame with counter ``c`` continue the controller's sequence?"""
        last, w = self.last_counter, self.realtime_window
        if last is None or (c - last) % _SCAN_MOD <= w:
            self.last_counter, self._candidate = c, None
            return True
        cand = self._candidate
        if cand is not None and (c - cand) % _SCAN_MOD <= w:
            self.stats["resyncs"] += 1          # the new sequence goes on: its sender means it
            self.last_counter, self._candidate = c, None
            return True
        self._out_of_sequence(c)
        return False

    def __enter__(self):
        self.net.start(thread=self.clock != "lockstep")
        return self

    def __exit__(self, *exc):
        self.net.shutdown()

    # -- frames ----------------------------------------------------------------------------------
    def publish(self, names) -> None:
        # Python floats: round() of a numpy float64 goes through numpy and cost a fifth of the
        # plant's time in a lockstep scan
        m, y = self.model, self.model.y.tolist()
        seq = wrap("PlantKinematics", "Seq", self._seq)
        for name in names:
            if name == "PlantKinematics":
                lo, hi = m.end_switches()
                sig = {"Position": round(y[X] * 1e3, 2), "Velocity": round(y[V], 4),
                       "EndRetracted": int(lo), "EndExtended": int(hi), "Seq": seq}
                m.switches_reported()
            elif name == "PlantPressures":
                sig = {"P1": round(y[P1] * 1e-6, 4), "P2": round(y[P2] * 1e-6, 4),
                       "Psupply": round(m.params.pm * 1e-6, 4), "Seq": seq}
            elif name == "PlantTemperatures":
                sig = {"T1": round(y[T1], 2), "T2": round(y[T2], 2), "Seq": seq}
            elif name == "PlantStatus":
                self._impacts_sent = m.impacts
                sig = {"SimTime": round(float(m.t), 4), "ImpactVelocity": round(float(m.impact_velocity), 4),
                       "ImpactStop": int(m.impact_stop), "ImpactCount": wrap("PlantStatus", "ImpactCount", m.impacts),
                       "MalformedCount": self.net.malformed + self.net.unknown}
            elif name == "PlantAir":
                # since the plant started; the wire wraps, and the bench unwraps
                sig = {"SupplyAir": round(y[MSI] % span("PlantAir", "SupplyAir"), 7),
                       "VentedAir": round(y[MVE] % span("PlantAir", "VentedAir"), 7)}
            else:
                continue
            sig, hit = saturate(name, sig)
            for h in hit:
                self.saturated[f"{name}.{h}"] = self.saturated.get(f"{name}.{h}", 0) + 1
            self.net.send(name, sig)

    def _due(self, t: float) -> list:
        """Frames due at simulated time t (their DBC cycle), plus an impact report."""
        out = []
        for name in ("PlantKinematics", "PlantPressures", "PlantTemperatures", "PlantStatus", "PlantAir"):
            cyc = self.cycles[name]
            nxt = self._next_pub.get(name, 0.0)
            if t + 1e-12 >= nxt:
                out.append(name)
                self._next_pub[name] = nxt + cyc if nxt + cyc > t else t + cyc
        if self.model.impacts != self._impacts_sent and "PlantStatus" not in out:
            out.append("PlantStatus")
        return out

    # -- realtime --------------------------------------------------------------------------------
    def run_realtime(self, stop: threading.Event, duration: float | None) -> None:
        wall0 = time.monotonic()
        tick = self.cycles["PlantKinematics"] or 1e-3
        while not stop.is_set():
            now = time.monotonic()
            if duration is not None and now - wall0 >= duration:
                return
            t_next = self.model.t + tick
            if self._pending:
                t_next = min(t_next, self._pending[0][0])
            try:
                cmd = self.commands.get(timeout=max(0.0, wall0 + t_next - now))
            except queue.Empty:
                cmd = None
            if cmd is not None:
                # the valve moves when the command arrived (or at its edge after that), even if
                # this loop is late to it
                self._receive_realtime(cmd, wall0)
                while True:   # commands that queued up meanwhile, each at its own instant
                    try:
                        nxt = self.commands.get_nowait()
                    except queue.Empty:
                        break
                    self._receive_realtime(nxt, wall0)
            now = time.monotonic()
            self._run_pending(now - wall0)
            self.model.advance((now - wall0) - self.model.t)
            names = self._due(self.model.t)
            if names:
                self.publish(names)
                if "PlantKinematics" in names:
                    self._seq += 1

    def _count(self, cmd) -> None:
        self.stats["commands"] += 1
        if bool(cmd.values["Lockstep"]) != (self.clock == "lockstep"):
            self.stats["clock_mismatch"] += 1

    def _valve_command(self, cmd):
        """(ValveY, ValveY2, port state or None) of a valve frame, or None: a frame whose solenoids
        contradict themselves (supply and exhaust of one chamber both on) or this plant's valve
        (port solenoids on for a directional valve, ValveY/ValveY2 for the independent ports) is
        refused and counted as malformed, and never acted upon."""
        v = cmd.values
        try:
            if self.model.params.valve == PORTS:
                if int(v["ValveY"]) or int(v.get("ValveY2", 0)):
                    raise ParameterError("ValveY/ValveY2 on for the independent ports (a directional valve's "
                                         "controller?)")
                return (0, 0, port_state_of_signals(v))
            on = [s for s in PORT_SIGNALS if int(v.get(s, 0))]
            if on:
                raise ParameterError(f"{', '.join(on)} on for a directional valve (an independent ports' controller?)")
        except ParameterError as e:
            self.stats["refused_frames"] += 1
            self.net.refuse("ValveCommand", str(e))
            return None
        return (int(v["ValveY"]), int(v.get("ValveY2", 0)), None)

    def _stroke_begins(self, cmd) -> None:
        """A valve frame that begins a stroke (its Direction changes to one): the air totals of
        the instant before it acts, at once (the air bill of each stroke from its two starts)."""
        d = int(cmd.values["Direction"])
        if d and d != self._direction:
            self.publish(["PlantAir"])
        self._direction = d

    def _apply(self, cmd) -> None:
        c = self._valve_command(cmd)
        if c is None:
            return
        self._count(cmd)
        self._stroke_begins(cmd)
        self.model.command(*c)

    def _receive_realtime(self, cmd, wall0: float) -> None:
        """A valve frame in realtime: at once, or at its timestamped edge after it arrived."""
        edge = int(cmd.values.get("EdgeOffset", 0)) * 1e-6
        if edge >= self.period:
            self.stats["edges_beyond_period"] += 1   # as in lockstep: an edge lies within its scan
            edge = 0.0
        at = (cmd.timestamp - wall0) + edge
        if edge > 0:
            self.stats["edges"] += 1
            # a later frame supersedes an edge still pending (the controller decided again)
            self._pending = [(t, c) for t, c in self._pending if t < at]
            self._pending.append((at, cmd))
            return
        self._pending = [(t, c) for t, c in self._pending if t < at]
        self._run_pending(at)
        self.model.advance(at - self.model.t)
        self._apply(cmd)

    def _run_pending(self, until: float) -> None:
        """Apply every pending edge due by ``until``, each at its instant."""
        while self._pending and self._pending[0][0] <= until:
            at, cmd = self._pending.pop(0)
            self.model.advance(at - self.model.t)
            self._apply(cmd)

    # -- lockstep --------------------------------------------------------------------------------
    def run_lockstep(self, stop: threading.Event, duration: float | None, idle_repeat: float = 0.02) -> None:
        wall0 = time.monotonic()
        self.publish(["PlantKinematics", "PlantPressures", "PlantTemperatures", "PlantStatus", "PlantAir"])
        last_offer = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if duration is not None and now - wall0 >= duration:
                return
            if not self.net.poll(idle_repeat) and self.last_counter is None \
                    and time.monotonic() - last_offer >= idle_repeat:
                self.publish(["PlantKinematics"])   # nobody scanning yet: keep offering instant 0
                last_offer = time.monotonic()

    def step_lockstep(self, cmd) -> None:
        c = int(cmd.values["ScanCounter"])
        if self.last_counter is not None:
            ahead = (c - self.last_counter) % _SCAN_MOD
            if ahead == 0:
                self.stats["duplicates"] += 1
                self._candidate = None
                self.publish(["PlantKinematics"])   # answer again, do not step twice
                return
            if ahead != 1:
                if self._candidate != c:
                    self._out_of_sequence(c)        # not answered: a waiting sender will repeat it
                    self._candidate_n = 1
                    return
                self._candidate_n += 1
                if self._candidate_n < RESYNC_REPEATS:
                    self.stats["out_of_sequence"] += 1
                    return
                self.stats["resyncs"] += 1          # repeated: a controller that restarted or skipped
        valve = self._valve_command(cmd)
        if valve is None:
            return                                  # refused: not answered, as a frame that did not decode
        self._candidate = None
        self.last_counter = c
        self._count(cmd)
        self._stroke_begins(cmd)
        v = cmd.values
        edge = int(v.get("EdgeOffset", 0)) * 1e-6
        if edge >= self.period:
            self.stats["edges_beyond_period"] += 1
            edge = 0.0
        elif edge > 0:
            self.stats["edges"] += 1
        self.model.run_period(self.period, self._changes(edge, valve))
        self.stats["steps"] += 1
        self._seq = (c + 1) % _SCAN_MOD
        names = [n for n in self._due(self.model.t) if n != "PlantKinematics"]
        # the kinematics frame last: it is what the controller waits for, so every other frame
        # of this instant (an impact report above all) is on the bus before the next scan's
        # valve frame, and a recorder sees them in the order of the simulated time
        self.publish(names + ["PlantKinematics"])

    def _changes(self, edge: float, valve) -> list:
        """Lockstep: the valve commands that act in the period this frame advances, [(when into
        it, command)]: an effect of the frame before that spilled past its period's end first,
        then the frame ``_late_scans`` periods back at the latency's rest plus its edge (past the
        period's end: in the next), as plant._sampled.cycle_sampled places them."""
        out = []
        if self._spill is not None:
            out.append(self._spill)
            self._spill = None
        self._pipe.append((edge, valve))
        if len(self._pipe) > self._late_scans:
            e, cmd = self._pipe.pop(0)
            rel = self._late_rest + e
            if rel < self.period:
                out.append((rel, cmd))
            else:
                self._spill = (rel - self.period, cmd)
        return out

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        stop = stop or threading.Event()
        if self.clock == "lockstep":
            self.run_lockstep(stop, duration)
        else:
            self.run_realtime(stop, duration)
        self.net.check()

    def report(self) -> dict:
        m = self.model
        return {"t": m.t, "x": float(m.y[X]), "v": float(m.y[V]), "impacts": m.impacts,
                "impact_velocity": m.impact_velocity,
                "impact_log": [{"t": t, "stop": ("retracted", "extended")[s - 1], "velocity": v}
                               for t, s, v in m.impact_log],
                "stats": dict(self.stats), "saturated_on_the_wire": dict(self.saturated),
                "network": {"received": dict(self.net.counts), "sent": dict(self.net.sent),
                            "malformed_reasons": dict(self.net.malformed_reasons)}}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--scan-period", dest="period", type=arg_number(0.1, 100.0, "ms"), default=1.0, metavar="MS",
                   help="the controller's scan period [ms] (0.1..100): lockstep advances one per valve frame; a timestamped edge lies within it")
    p.add_argument("--step", "--plant-step", dest="plant_step", type=arg_number(0.001, 0.1, "ms"), default=0.1,
                   metavar="MS", help="integration step [ms] (0.001..0.1; no more than a scan period), as simulate and "
                                      "optimize take it (--plant-step: the same option by its old name)")
    p.add_argument("--latency", type=arg_number(0.0, 100.0, "ms"), default=0.0, metavar="MS",
                   help="lockstep: each valve frame acts this long after the start of the period it advances, as a "
                        "bus would deliver it (the simulator's SampledController delay; default 0)")
    p.add_argument("--direction", choices=("extend", "retract"), default="extend",
                   help="start at the stop this stroke leaves from")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="cylinder parameter in user units (mm, MPa, kg, N), e.g. m=200")
    p.add_argument("--duration", type=arg_number(0.0, 1e6, "s", lo_open=True), metavar="S",
                   help="stop after this long")
    p.add_argument("--stats", metavar="FILE.json", help="write the final report here at exit")
    p.add_argument("--fmu", metavar="FILE.fmu", help="run this FMU (FMI 2.0, co-simulation or model exchange) as the "
                                                    "plant: docs/fmi.md")
    p.add_argument("--map", dest="fmu_map", metavar="FILE.toml",
                   help="with --fmu: which FMU variable is which signal (default: the names of fmu export)")
    add_cpu_option(p)
    add_bus_options(p)
    add_canopen_options(p, devices=True)


def run_from_args(args, params: CylinderParams | None = None) -> int:
    from .params import from_user_units
    if params is None:
        values = {}
        for item in args.param:
            if "=" not in item:
                raise ParameterError(f"--param expects NAME=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            values[k.strip()] = v.strip()
        params = from_user_units(values)
    if args.stats:
        check_output(args.stats, "--stats")
    if args.latency and args.clock != "lockstep":
        raise ParameterError("--latency is for the lockstep clock (realtime has the bus's own)")
    check_profile_options(args, (("node_id", "--node-id"), ("eds_default", "--eds-default")))
    canopen = _canopen.settings_from_args(args) if getattr(args, "profile", "dbc") == "canopen" else None
    model = _plant_model(args, params)
    bus_cfg = bus_config_from_args(args)
    poll_spin = poll_spin_from_args(args)
    pin_to_cpus(args.cpu)
    stop = threading.Event()
    stop_on_signals(stop)
    if canopen is not None:
        node = _canopen.node_of(canopen, args, model, open_bus(bus_cfg))
    else:
        net = Network(open_bus(bus_cfg), own_names=("PlantKinematics", "PlantPressures",
                                                     "PlantTemperatures", "PlantStatus", "PlantAir"))
        net.poll_spin = poll_spin
        node = PlantNode(net, model, args.clock, args.period * 1e-3, args.latency / 1000.0)
    with node, contextlib.closing(model):     # an FMU is freed, its files removed
        try:
            node.run(stop, args.duration)
        finally:
            if args.stats:
                write_files({args.stats: json.dumps(node.report(), indent=2)}, "--stats")
    return 0


def _plant_model(args, params: CylinderParams):
    """Our model, or with --fmu an FMU in its place (plant.fmu: FMPy, imported only then)."""
    if args.fmu is None:
        if args.fmu_map:
            raise ParameterError("--map is for --fmu (which FMU variable is which signal)")
        return PlantModel(params, h=args.plant_step * 1e-3, direction=args.direction)
    from .fmu import FmuPlant
    return FmuPlant(args.fmu, params, args.fmu_map, direction=args.direction)


def main(argv=None) -> int:
    return node_main(argv, "python -m plant", "the plant node (RK4 cylinder model)", "plant",
                     add_arguments, run_from_args)
