"""The scan engine, the control program and the state machine, in-process with scripted I/O."""
import time

import pytest

from firmware_sim import (CONTROL_MAP, ControlProgram, Coordinates, Direction, EngineConfig, Event, FaultCode,
                          InputImage, Phase, ScanEngine, State, TransitionError, phase_of, transition)

#: wall-clock bounds (scan periods, timeouts, reaction): these tests run with no other beside them
pytestmark = pytest.mark.timing

C = Coordinates(0.355, 0.385, 0.045, 0.015)


class ScriptedIO:
    """Inputs from a list the test edits; outputs recorded."""

    def __init__(self, x=0.01, lockstep_drop=0):
        self.image = InputImage(position=x, kinematics_age=0.0, valid=True)
        self.out = []
        self.resends = 0
        self.drop = lockstep_drop
        self.waits = 0
        self.idles = 0

    def read_inputs(self):
        return self.image

    def write_outputs(self, out, state, counter):
        self.out.append((out, state, counter))

    def housekeeping(self, engine):
        pass

    def wait_inputs(self, k, timeout):
        self.waits += 1
        if self.drop > 0:
            self.drop -= 1
            time.sleep(timeout)
            return False
        return True

    def resend(self):
        self.resends += 1

    def idle(self):
        self.idles += 1


@pytest.mark.parametrize("x,phase", [(0.2, Phase.ACCELERATION), (0.355, Phase.BRAKING), (0.37, Phase.BRAKING),
                                     (0.385, Phase.POSITIONING), (0.39, Phase.POSITIONING)])
def test_extend_phase_is_a_function_of_the_current_position(x, phase):
    assert phase_of(Direction.EXTEND, x, C) == phase


@pytest.mark.parametrize("x,phase", [(0.3, Phase.ACCELERATION), (0.045, Phase.ACCELERATION), (0.03, Phase.BRAKING),
                                     (0.015, Phase.BRAKING), (0.0149, Phase.POSITIONING), (0.01, Phase.POSITIONING)])
def test_retract_phase_mirrors_the_extend(x, phase):
    assert phase_of(Direction.RETRACT, x, C) == phase


def test_control_map_is_the_papers_fig_1():
    assert [CONTROL_MAP[Direction.EXTEND][p] for p in (Phase.ACCELERATION, Phase.BRAKING, Phase.POSITIONING)] == [0, 1, 0]
    assert [CONTROL_MAP[Direction.RETRACT][p] for p in (Phase.ACCELERATION, Phase.BRAKING, Phase.POSITIONING)] == [1, 0, 1]


def test_rebound_below_the_braking_start_accelerates_again():
    prog = ControlProgram(C)
    prog.command(Direction.EXTEND)
    assert prog.run(InputImage(position=0.36, valid=True)).valve == 1
    assert prog.run(InputImage(position=0.34, valid=True)).phase == Phase.ACCELERATION   # rebounded


def test_cycles_sequence_extend_dwell_retract():
    prog = ControlProgram(C, dwell_scans=2)
    prog.command(Direction.EXTEND, cycles=1)
    prog.run(InputImage(position=0.2, valid=True))
    end = InputImage(position=0.39, end_extended=True, valid=True)
    dirs = [prog.run(end).direction for _ in range(3)]
    assert dirs == [Direction.EXTEND, Direction.RETRACT, Direction.RETRACT]
    home = InputImage(position=0.01, end_retracted=True, valid=True)
    for _ in range(3):
        prog.run(home)
    assert prog.strokes_done == 2 and prog.cycles_left == 0 and prog.direction == Direction.RETRACT


def test_coordinates_are_validated():
    with pytest.raises(ValueError, match="after its end"):
        Coordinates(0.39, 0.38, 0.045, 0.015).validate()
    with pytest.raises(ValueError, match="below its end"):
        Coordinates(0.35, 0.38, 0.015, 0.045).validate()


def test_transition_table():
    assert transition(State.STOP, Event.START) == State.RUN
    assert transition(State.RUN, Event.FAULT) == State.FAULT
    assert transition(State.FAULT, Event.RESET) == State.STOP
    with pytest.raises(TransitionError, match="START is not accepted in state FAULT"):
        transition(State.FAULT, Event.START)
    with pytest.raises(TransitionError):
        transition(State.RUN, Event.RESET)


def test_engine_config_rejects_bad_values():
    with pytest.raises(ValueError, match="0.1..100 ms"):
        EngineConfig(period=0.2).validate()
    with pytest.raises(ValueError, match="clock"):
        EngineConfig(clock="sundial").validate()
    with pytest.raises(ValueError, match="sensitivity"):
        EngineConfig(watchdog_sensitivity=0).validate()


def test_valve_goes_out_every_scan_and_follows_the_map():
    io = ScriptedIO(x=0.30)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=2e-4, spin=0))
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=5)
    io.image = InputImage(position=0.36, kinematics_age=0.0, valid=True)
    eng.run(max_scans=10)
    assert len(io.out) == 10
    assert [o.valve for o, _, _ in io.out] == [0] * 5 + [1] * 5
    assert [c for _, _, c in io.out] == list(range(10))


def test_watchdog_trips_after_sensitivity_consecutive_overruns():
    io = ScriptedIO(x=0.2)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=1e-3, spin=0, watchdog_sensitivity=3,
                                                         watchdog_time=1e-3, extra_program_time=1.5e-3))
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=2)
    assert eng.state == State.RUN and eng.stats.overruns == 2
    eng.run(max_scans=3)
    assert eng.state == State.FAULT and eng.fault == FaultCode.WATCHDOG
    out, state, _ = io.out[-1]
    assert out.valve == 0 and state == State.FAULT
    eng.run(max_scans=6)                     # stays in FAULT with the valve de-energised
    assert all(o.valve == 0 and s == State.FAULT for o, s, _ in io.out[-3:])
    assert not eng.start_stroke(Direction.EXTEND)
    assert eng.event(Event.RESET) and eng.state == State.STOP


class SlowWriteIO(ScriptedIO):
    """Writing the outputs takes ``write_time`` seconds (a bus that blocks)."""

    write_time = 0.0

    def write_outputs(self, out, state, counter):
        super().write_outputs(out, state, counter)
        end = time.monotonic() + self.write_time
        while time.monotonic() < end:
            pass


@pytest.mark.parametrize("where", ["program", "output"])
def test_a_watchdog_trip_sends_one_valve_frame_a_scan(where):
    """Whether the scans go over the watchdog time in the program (the trip is known before the
    outputs: the tripping scan's one frame carries the fault outputs) or while writing the outputs
    (known after: the next scan's frame does), every scan sends exactly one valve frame, with
    its own counter, and the fault outputs follow at once."""
    io = SlowWriteIO(x=0.2)
    cfg = dict(period=1e-3, spin=0, watchdog_sensitivity=3, watchdog_time=1e-3)
    if where == "program":
        cfg["extra_program_time"] = 1.5e-3
    else:
        io.write_time = 1.5e-3
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(**cfg))
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=6)
    counters = [c for _, _, c in io.out]
    assert counters == list(range(6))                            # one frame a scan, never a second
    assert eng.state == State.FAULT and eng.fault == FaultCode.WATCHDOG
    states = [s for _, s, _ in io.out]
    trip = 2 if where == "program" else 3                        # the frame that first carries FAULT
    assert states[:trip] == [State.RUN] * trip and all(s == State.FAULT for s in states[trip:])
    assert all(o.valve == 0 for o, _, _ in io.out[trip:])


def test_one_slow_scan_does_not_trip_the_watchdog():
    io = ScriptedIO(x=0.2)
    base = dict(period=5e-3, spin=0, watchdog_time=1e-3, watchdog_sensitivity=2)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(**base))
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=3)
    eng.config = EngineConfig(**base, extra_program_time=1.5e-3)   # one scan over the watchdog time
    eng.run(max_scans=4)
    eng.config = EngineConfig(**base)
    eng.run(max_scans=8)
    assert eng.state == State.RUN and eng.fault == FaultCode.NONE
    assert eng.stats.scan_time.max >= 1.5e-3


def test_the_default_watchdog_is_a_hang_not_an_overrun():
    """Realtime, no watchdog time given: scans of three periods each (a host that took the core)
    are overruns, counted, not a FAULT; scans over 10 periods (10 ms at least) trip it."""
    from firmware_sim.engine import default_watchdog_time
    assert default_watchdog_time(1e-3, "realtime") == pytest.approx(10e-3)
    assert default_watchdog_time(0.1e-3, "realtime") == pytest.approx(10e-3)
    assert default_watchdog_time(5e-3, "realtime") == pytest.approx(50e-3)
    assert default_watchdog_time(1e-3, "lockstep") == pytest.approx(0.1)
    io = ScriptedIO(x=0.2)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=1e-3, spin=0, extra_program_time=3e-3))
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=6)
    assert eng.state == State.RUN and eng.stats.overruns >= 5
    eng.config = EngineConfig(period=1e-3, spin=0, extra_program_time=12e-3)
    eng.run(max_scans=9)
    assert eng.state == State.FAULT and eng.fault == FaultCode.WATCHDOG


def test_input_timeout_faults_in_run_only():
    io = ScriptedIO(x=0.2)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=1e-3, spin=0, input_timeout=0.01))
    io.image = InputImage(position=0.2, kinematics_age=0.5, valid=True)
    eng.run(max_scans=3)
    assert eng.state == State.STOP           # STOP does not watch the inputs
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=4)
    assert eng.state == State.FAULT and eng.fault == FaultCode.INPUT_TIMEOUT


@pytest.mark.parametrize("busy", [False, True], ids=["sleep", "busy-wait"])
def test_absolute_deadlines_do_not_drift_in_process(busy):
    io = ScriptedIO()
    T = 2e-3
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=T, busy_wait=busy, spin=1e-4))
    t0 = time.monotonic()
    eng.run(max_scans=200)
    elapsed = time.monotonic() - t0
    # 200 scans start on the grid t0 + k*T; deadlines missed under load are skipped (and
    # counted), which moves the grid on by whole periods but never by a fraction
    k_last = 199 + eng.stats.skipped
    assert k_last * T - 1e-4 <= elapsed <= k_last * T + 5 * T
    assert eng.stats.skipped <= 20
    # a busy wait reads the bus between scans (many times a period), a sleeping one never
    assert (io.idles > 200 * 5) if busy else io.idles == 0


def test_lockstep_recovers_from_a_lost_reply_by_resending():
    io = ScriptedIO(x=0.2, lockstep_drop=0)
    eng = ScanEngine(ControlProgram(C), io, EngineConfig(period=1e-3, clock="lockstep"))
    eng.clock.resend_after = 0.005
    eng.start_stroke(Direction.EXTEND)
    eng.run(max_scans=3)
    io.drop = 2
    eng.run(max_scans=4)
    assert io.resends == 2 and eng.stats.lockstep_resends == 2
    assert eng.state == State.RUN and [c for _, _, c in io.out] == [0, 1, 2, 3]


def test_coordinates_from_a_file(tmp_path):
    from firmware_sim.node import _coords_file
    f = tmp_path / "c.toml"
    f.write_text("extend = [360, 384]\nretract = [40, 16]\n")
    (e, r) = _coords_file(str(f))
    assert e == pytest.approx((0.360, 0.384)) and r == pytest.approx((0.040, 0.016))
    f.write_text("extend = [360]\n")
    with pytest.raises(ValueError, match="extend must be"):
        _coords_file(str(f))
