"""The scan engine: a PLC runtime around the control program.

Each scan: wait for the scan start (the clock), snapshot the inputs into the input image, run
the program, write the output image (the valve frame goes out every scan), housekeeping.  The
public :meth:`ScanEngine.scan` owns the policy (timing, watchdog, input timeout, state machine);
the program supplies only the logic, the I/O object only the transport.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

from dbc.errors import ParameterError
from dbc.face import cycle_time

from .program import ControlProgram, Direction, InputImage, OutputImage, Phase
from .states import Event, FaultCode, State, TransitionError, transition

__all__ = ["ScanStats", "ScanEngine", "RealtimeClock", "LockstepClock", "CLOCKS",
           "reduce_timer_slack", "prepare_process_for_scanning", "EngineConfig"]

log = logging.getLogger(__name__)


def prepare_process_for_scanning(rt_priority: int = 0) -> dict:
    """What a soft-PLC runtime does to its process before it scans: small timer slack, a short
    GIL switch interval (so the scan thread is not kept waiting behind the receive thread), the
    garbage collector frozen and made rare, optionally a real-time scheduling priority.
    Returns what was applied."""
    import gc
    import os
    import sys
    done = {"timer_slack": reduce_timer_slack()}
    sys.setswitchinterval(2e-4)
    gc.collect()
    gc.freeze()
    gc.set_threshold(100_000, 50, 100)
    done["gc"] = "frozen"
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            done["sched"] = f"SCHED_FIFO {rt_priority}"
        except (OSError, AttributeError) as e:
            done["sched"] = f"not applied: {e}"
    return done


def reduce_timer_slack(ns: int = 1000) -> bool:
    """Ask Linux for a small timer slack (PR_SET_TIMERSLACK), so sleeps end close to their
    deadline; returns False where that is not possible."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK = 29
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return False


@dataclass
class _MinAvgMax:
    n: int = 0
    total: float = 0.0
    min: float = math.inf
    max: float = 0.0
    last: float = 0.0

    def add(self, v: float) -> None:
        self.n += 1
        self.total += v
        self.last = v
        if v < self.min:
            self.min = v
        if v > self.max:
            self.max = v

    @property
    def avg(self) -> float:
        return self.total / self.n if self.n else 0.0

    def as_dict(self, scale: float = 1e3) -> dict:
        return {"min": (self.min if self.n else 0.0) * scale, "avg": self.avg * scale,
                "max": self.max * scale, "last": self.last * scale}


@dataclass
class ScanStats:
    """Per-scan statistics as a PLC runtime keeps them (seconds inside, ms in as_dict)."""

    scans: int = 0
    scan_time: _MinAvgMax = field(default_factory=_MinAvgMax)   #: scan start to end of output
    cycle_time: _MinAvgMax = field(default_factory=_MinAvgMax)  #: start to start
    lateness: _MinAvgMax = field(default_factory=_MinAvgMax)    #: actual start - deadline
    overruns: int = 0        #: scans that ran past the next deadline (skipped and counted)
    skipped: int = 0         #: deadlines skipped because of overruns
    lockstep_resends: int = 0
    lockstep_waits: int = 0
    window_max_lateness: float = 0.0
    lateness_samples: deque = field(default_factory=lambda: deque(maxlen=200_000), repr=False)

    def percentiles(self, ps=(50, 99, 99.9)) -> dict:
        """Scan-start lateness percentiles over the last 200 000 scans [ms]."""
        if not self.lateness_samples:
            return {}
        xs = sorted(self.lateness_samples)
        return {f"p{p:g}": xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))] * 1e3 for p in ps}

    def as_dict(self) -> dict:
        return {"scans": self.scans, "scan_time_ms": self.scan_time.as_dict(),
                "cycle_time_ms": self.cycle_time.as_dict(), "lateness_ms": self.lateness.as_dict(),
                "lateness_percentiles_ms": self.percentiles(),
                "overruns": self.overruns, "skipped_deadlines": self.skipped,
                "lockstep_resends": self.lockstep_resends}


class RealtimeClock:
    """Absolute deadlines t0 + k·T (no drift); sleep, then an optional short spin.

    ``busy=True`` never sleeps: until ``spin`` before the deadline the wait reads the bus
    (``io.idle()``, one frame at a time, in this thread), then it spins.  A soft PLC on a
    dedicated core works this way; it costs that core, and it removes the wake-up latency of a
    sleep, which on a virtual machine is milliseconds now and then (``benchmarks/bench_scan.py``).
    """

    name = "realtime"

    def __init__(self, period: float, spin: float = 0.0, busy: bool = False):
        self.period = period
        self.spin = spin
        self.busy = busy
        self.t0 = None
        self.k = 0

    def start(self, now: float) -> None:
        self.t0 = now
        self.k = 0

    def deadline(self) -> float:
        return self.t0 + self.k * self.period

    def wait(self, engine: "ScanEngine") -> float:
        """Block until the next deadline; return the lateness [s]."""
        dl = self.deadline()
        if self.busy:
            idle = engine.io.idle
            quiet = dl - self.spin
            while time.monotonic() < quiet:
                idle()
        else:
            left = dl - time.monotonic() - self.spin
            if left > 0:
                time.sleep(left)
        while time.monotonic() < dl:
            pass
        return time.monotonic() - dl

    def advance(self, engine: "ScanEngine", end: float) -> None:
        """After a scan ending at ``end``: next deadline; skip (and count) any that were missed."""
        self.k += 1
        dl = self.deadline()
        if end > dl:
            engine.stats.overruns += 1
            missed = int((end - dl) // self.period) + 1
            engine.stats.skipped += missed
            self.k += missed


class LockstepClock:
    """The scan starts when the plant's frames for this instant have arrived (DESIGN.md).

    If they do not arrive within ``resend_after`` the last valve frame is sent again (the plant
    answers a repeated counter without stepping); after ``give_up`` the input timeout trips.
    """

    name = "lockstep"

    def __init__(self, period: float, resend_after: float = 0.02, give_up: float = 2.0):
        self.period = period
        self.resend_after = resend_after
        self.give_up = give_up
        self.k = 0

    def start(self, now: float) -> None:
        self.k = 0

    def wait(self, engine: "ScanEngine") -> float:
        io = engine.io
        t_start = time.monotonic()
        while not io.wait_inputs(self.k, self.resend_after):
            engine.stats.lockstep_waits += 1
            if time.monotonic() - t_start > self.give_up:
                engine.input_lost()
                return 0.0
            if self.k > 0:
                io.resend()
                engine.stats.lockstep_resends += 1
        return 0.0

    def advance(self, engine: "ScanEngine", end: float) -> None:
        self.k += 1


CLOCKS = {"realtime": RealtimeClock, "lockstep": LockstepClock}

#: the output image in FAULT, by EngineConfig.fault_output
FAULT_OUTPUTS = {
    "deenergise": OutputImage(0, Direction.NONE, Phase.IDLE, deenergised=True),
    "retract": OutputImage(1, Direction.NONE, Phase.IDLE),
    "extend": OutputImage(0, Direction.NONE, Phase.IDLE),
}


def _num(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def default_watchdog_time(period: float, clock: str) -> float:
    """The watchdog time when none is given [s].

    Realtime: 10 scan periods, at least 10 ms.  A scan over its period is an overrun (counted,
    reported, the deadline grid moved on); the watchdog is for a program that hangs or a host that
    cannot keep up at all, as a PLC's maximum cycle time is (an S7-1500's default is 150 ms
    whatever its cycle).  It was the period itself: a controller on a non-realtime host went to
    FAULT, idle, whenever the scheduler took its core for three scans in a row (the flash
    example of docs/tables.md on a loaded 2-core machine).  Lockstep runs as fast as it can and only a program that
    hangs (100 ms of wall time) is a watchdog matter."""
    return max(10.0 * period, 10e-3) if clock == "realtime" else 0.1


@dataclass(frozen=True)
class EngineConfig:
    period: float = 1e-3                 #: scan period [s], 0.1 ms .. 100 ms
    clock: str = "realtime"
    #: [s]; default :func:`default_watchdog_time`: 10 periods, at least 10 ms (realtime), 100 ms
    #: (lockstep)
    watchdog_time: float | None = None
    watchdog_sensitivity: int = 3        #: consecutive scans over the watchdog time to trip
    input_timeout: float = 0.02          #: no kinematics frame for this long in RUN trips [s]
    spin: float = 2e-4                   #: busy-wait this long before each deadline [s]
    busy_wait: bool = False              #: realtime: never sleep; read the bus while waiting
    status_period: float = cycle_time("ControllerStatus")   #: ControllerStatus every [s] (the DBC's cycle)
    extra_program_time: float = 0.0      #: fault injection: make the program slower [s]
    #: the outputs in FAULT: "deenergise" (every solenoid off: the valve's own safe state; for
    #: the paper's monostable 4/2 that is its spring position, which EXTENDS the cylinder
    #: unbraked; a 5/3 closed centre stops the piston where it is, a 5/2 holds), or drive to
    #: the "retract" or "extend" position
    fault_output: str = "deenergise"

    def validate(self) -> "EngineConfig":
        """Every field finite and in range (a NaN watchdog time would switch the watchdog off)."""
        if self.fault_output not in FAULT_OUTPUTS:
            raise ParameterError(f"fault output must be one of {', '.join(FAULT_OUTPUTS)}, got {self.fault_output!r}")
        if not _num(self.period) or not (1e-4 - 1e-12 <= self.period <= 0.1):
            raise ParameterError(f"scan period must be within 0.1..100 ms, got {self.period!r} s")
        if self.clock not in CLOCKS:
            raise ParameterError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if isinstance(self.watchdog_sensitivity, bool) or not isinstance(self.watchdog_sensitivity, int) \
                or not 1 <= self.watchdog_sensitivity <= 1000:
            raise ParameterError(f"watchdog sensitivity must be a whole number 1..1000, got {self.watchdog_sensitivity!r}")
        if self.watchdog_time is not None and not (_num(self.watchdog_time) and 0 < self.watchdog_time <= 10.0):
            raise ParameterError(f"watchdog time must be within (0, 10] s, got {self.watchdog_time!r}")
        if not (_num(self.input_timeout) and 0 < self.input_timeout <= 600.0):
            raise ParameterError(f"input timeout must be within (0, 600] s, got {self.input_timeout!r}")
        if not (_num(self.spin) and 0 <= self.spin <= self.period):
            raise ParameterError(f"spin must be within 0..period, got {self.spin!r}")
        if not (_num(self.status_period) and 1e-3 <= self.status_period <= 10.0):
            raise ParameterError(f"status period must be within 1 ms..10 s, got {self.status_period!r}")
        if self.busy_wait and self.clock != "realtime":
            raise ParameterError("busy wait is a realtime-clock option (lockstep waits on its inputs)")
        if not (_num(self.extra_program_time) and 0 <= self.extra_program_time <= 1.0):
            raise ParameterError(f"extra program time must be within 0..1 s, got {self.extra_program_time!r}")
        return self


class ScanEngine:
    """Cyclic scan around a :class:`ControlProgram` and an I/O object.

    The I/O object provides ``read_inputs() -> InputImage``, ``write_outputs(out, state, k)``,
    ``housekeeping(engine)`` (status frame, commands), for lockstep ``wait_inputs(k, timeout)``
    and ``resend()``, and for a busy-waiting realtime clock ``idle()`` (read what arrived).
    """

    def __init__(self, program: ControlProgram, io, config: EngineConfig = EngineConfig()):
        self.config = config.validate()
        self.program = program
        self.io = io
        self.clock = LockstepClock(config.period) if config.clock == "lockstep" \
            else RealtimeClock(config.period, config.spin, config.busy_wait)
        self.state = State.STOP
        self.fault = FaultCode.NONE
        self.stats = ScanStats()
        self.counter = 0
        self._over = 0
        self._last_start = None
        self._started = False
        self._run_since = None
        self.image = InputImage()
        self.output = OutputImage()
        self.rejected_events = 0
        #: why no stroke may start (the controller stays in STOP, its valve held, and reports it
        #: in ControllerStatus.FaultCode): e.g. no valid table, or a cylinder outside its axes.
        #: Not a FAULT: for the monostable 4/2 valve FAULT's spring position would itself drive
        #: the piston unbraked into the far cap.
        self.inhibit = FaultCode.NONE

    # -- state machine ---------------------------------------------------------------------------
    def event(self, ev: Event, fault: FaultCode = FaultCode.NONE) -> bool:
        try:
            new = transition(self.state, ev)
        except TransitionError as e:
            self.rejected_events += 1
            log.info("%s", e)
            return False
        if ev == Event.FAULT and self.state != State.FAULT:
            self.fault = fault
            log.warning("FAULT: %s", fault.meaning)
            self.program.stop()
        if ev == Event.RESET:
            self.fault = FaultCode.NONE
        if new == State.RUN and self.state != State.RUN:
            self._run_since = time.monotonic()
        if new == State.STOP:
            self.program.stop()
        self.state = new
        return True

    @property
    def reported_fault(self) -> FaultCode:
        """What ControllerStatus.FaultCode says: the fault in FAULT, else a start inhibit."""
        return self.fault if self.state == State.FAULT else self.inhibit

    def start_stroke(self, direction: Direction, cycles: int = 0) -> bool:
        if self.inhibit != FaultCode.NONE:
            self.rejected_events += 1
            log.warning("stroke refused: %s", self.inhibit.meaning)
            return False
        if not self.event(Event.START):
            return False
        self.program.command(direction, cycles)
        return True

    def input_lost(self) -> None:
        if self.state == State.RUN:
            self.event(Event.FAULT, FaultCode.INPUT_TIMEOUT)

    # -- the scan --------------------------------------------------------------------------------
    def scan(self) -> None:
        cfg = self.config
        if not self._started:
            self.clock.start(time.monotonic())
            self._started = True
        lateness = self.clock.wait(self)
        t0 = time.monotonic()
        if self._last_start is not None:
            self.stats.cycle_time.add(t0 - self._last_start)
        self._last_start = t0
        self.stats.lateness.add(lateness)
        self.stats.lateness_samples.append(lateness)
        self.stats.window_max_lateness = max(self.stats.window_max_lateness, lateness)
        # 1. input image
        img = self.io.read_inputs()
        self.image = img
        if self.state == State.RUN:
            age = img.kinematics_age
            if not img.valid and self._run_since is not None:
                age = t0 - self._run_since
            if age > cfg.input_timeout and cfg.clock == "realtime":
                self.event(Event.FAULT, FaultCode.INPUT_TIMEOUT)
        # 2. program
        if self.state == State.RUN:
            out = self.program.run(img)
            if cfg.extra_program_time > 0:
                end = time.monotonic() + cfg.extra_program_time
                while time.monotonic() < end:
                    pass
        elif self.state == State.STOP:
            # outputs in STOP hold their last value (the cylinder stays where the last stroke
            # left it); only FAULT forces the spring position
            out = self.program.idle_output()
        else:
            out = FAULT_OUTPUTS[cfg.fault_output]
        # watchdog: consecutive scans over the watchdog time.  A scan already over it before its
        # outputs trips here and sends the fault outputs as its one valve frame; one that goes
        # over while writing them trips after, and its fault outputs are the next scan's frame
        # (one valve frame a scan, whatever happens: a second one would carry the same counter)
        wd = cfg.watchdog_time
        if wd is None:
            wd = default_watchdog_time(cfg.period, cfg.clock)
        over_before = time.monotonic() - t0 > wd
        if over_before and self._watchdog_over():
            out = FAULT_OUTPUTS[cfg.fault_output]
        self.output = out
        # 3. output image: the valve frame goes out every scan, once
        self.io.write_outputs(out, self.state, self.counter)
        t_end = time.monotonic()
        dt = t_end - t0
        self.stats.scan_time.add(dt)
        if not over_before:
            if dt > wd:
                self._watchdog_over()
            else:
                self._over = 0
        # 4. housekeeping
        self.io.housekeeping(self)
        self.stats.scans += 1
        self.counter += 1
        self.clock.advance(self, time.monotonic())

    def _watchdog_over(self) -> bool:
        """One more consecutive scan over the watchdog time; True where it trips the watchdog now."""
        self._over += 1
        if self._over >= self.config.watchdog_sensitivity and self.state != State.FAULT:
            self.event(Event.FAULT, FaultCode.WATCHDOG)
            return True
        return False

    def run(self, max_scans: int | None = None, duration: float | None = None, stop=None) -> None:
        """Scan until ``max_scans``, ``duration`` seconds or ``stop`` (an Event) is set."""
        t_end = None if duration is None else time.monotonic() + duration
        while True:
            if max_scans is not None and self.stats.scans >= max_scans:
                return
            if t_end is not None and time.monotonic() >= t_end:
                return
            if stop is not None and stop.is_set():
                return
            self.scan()
