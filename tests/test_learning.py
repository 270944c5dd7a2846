"""Timestamped valve edges, dead-time compensation, learning from stroke to stroke, and the
learned record in flash: each off the nominal point (between scan phases, on plants that differ
from the table's, killed mid-write, CRC-valid nonsense)."""
import dataclasses as dc
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import dbc
from firmware_sim.compensation import NO_CROSSING, Compensation, energises, predict_crossing
from firmware_sim.learning import (APPROACHING, LearnConfig, LearnedStore, Learner, RecordError, decode_record,
                                   encode_record)
from firmware_sim.program import ControlProgram, Coordinates, Direction, InputImage, Phase
from plant.node import PlantModel, PlantNode
from plant.params import CylinderParams
from plant.options import StrokeOptions
from plant.simulate import simulate_stroke
from tools.closedloop import ClosedLoop, compensation_for, edge_on_wire

PAPER = CylinderParams()


@pytest.fixture(scope="module")
def table_coords():
    from tools.table import coordinates_for
    (e1, e2), (r1, r2), _ = coordinates_for(PAPER)
    return Coordinates(e1, e2, r1, r2)


# -- the predictor ---------------------------------------------------------------------------
def test_the_crossing_prediction_is_exact_for_constant_velocity_and_acceleration():
    assert predict_crossing(0.10, 0.5, 0.0, 0.101, 1.0, 1.0) == pytest.approx(2e-3, rel=1e-12)
    # x + v t + a t²/2 = target: 0.1 + 0.5 t + 5 t² = 0.101 -> t = 1.9298...e-3
    t = predict_crossing(0.10, 0.5, 10.0, 0.101, 1.0, 1.0)
    assert 0.10 + 0.5 * t + 5.0 * t * t == pytest.approx(0.101, abs=1e-15)
    # retract: mirror image
    assert predict_crossing(0.30, -0.5, 0.0, 0.299, -1.0, 1.0) == pytest.approx(2e-3, rel=1e-12)
    assert predict_crossing(0.30, 0.5, 0.0, 0.301, -1.0, 1.0) == 0.0      # already past


def test_the_prediction_never_runs_through_a_stop_or_away_from_the_target():
    # decelerating to a stop 1.25 mm ahead: a target 2 mm ahead is never reached
    assert predict_crossing(0.1, 0.5, -100.0, 0.102, 1.0, 10.0) == NO_CROSSING
    assert predict_crossing(0.1, -0.5, 0.0, 0.102, 1.0, 10.0) == NO_CROSSING   # moving away
    assert predict_crossing(0.1, 0.5, 0.0, 0.2, 1.0, 0.1) == NO_CROSSING       # beyond the horizon
    assert predict_crossing(0.1, 0.0, 0.0, 0.1, 1.0, 0.1) == 0.0               # at it
    assert math.isfinite(predict_crossing(0.1, -0.1, 50.0, 0.101, 1.0, 1.0))   # turned forward by the drive


def test_energising_follows_the_plant_valves_rule():
    assert energises(0.0, 1.0, 0) and not energises(1.0, 0.0, 0)
    assert energises(0.5, 1.0, 2) and not energises(1.0, 0.5, 2)
    c = Compensation(latency=2e-4, tau_on=0.012, tau_off=0.018).validate()
    assert c.lead(0.0, 1.0) == pytest.approx(0.0122) and c.lead(1.0, 0.0) == pytest.approx(0.0182)
    for bad in (dict(latency=-1e-3), dict(tau_on=math.nan), dict(tau_off=1.0), dict(tau_on="5")):
        with pytest.raises(dbc.ParameterError):
            Compensation(**bad).validate()


def test_the_compensating_program_places_the_edge_at_the_predicted_crossing():
    c = Coordinates(0.3, 0.35, 0.1, 0.05)
    prog = ControlProgram(c, compensation=Compensation(), period=1e-3)
    prog.command(Direction.EXTEND)
    img = lambda x, v, k: InputImage(position=x, velocity=v, seq=k, valid=True)  # noqa: E731
    prog.run(img(0.2994, 0.1, 0))
    prog.run(img(0.2995, 0.1, 1))
    o = prog.run(img(0.2996, 0.1, 2))        # 0.4 mm before x1 at 0.1 m/s: 4 ms, not in this scan
    assert o.phase == Phase.ACCELERATION and o.edge == 0.0
    o = prog.run(img(0.299966, 0.1, 3))       # 0.034 mm: crossed 0.34 ms into the coming scan
    assert o.phase == Phase.BRAKING and o.edge == pytest.approx(0.34e-3, abs=1e-9)
    o = prog.run(img(0.300066, 0.1, 4))
    assert o.phase == Phase.BRAKING and o.edge == 0.0   # no change: no edge
    # a valve with a 10 ms dead time and 0.2 ms latency is told 10.2 ms (10.2 mm) early
    prog = ControlProgram(c, compensation=Compensation(latency=2e-4, tau_on=0.01), period=1e-3)
    prog.command(Direction.EXTEND)
    o = prog.run(img(0.2885, 1.0, 0))        # crossing in 11.5 ms: sent next scan
    assert o.phase == Phase.ACCELERATION
    o = prog.run(img(0.2893, 1.0, 1))
    assert o.phase == Phase.BRAKING and o.edge == pytest.approx(0.5e-3, abs=1e-9)


# -- the edge in the plant -----------------------------------------------------------------------
@pytest.mark.parametrize("params", [PAPER, dc.replace(PAPER, tau_on=0.01, tau_off=0.012, t_open=0.003)],
                         ids=["paper-valve", "timed-valve"])
def test_an_edge_lands_at_its_instant_in_the_plant_model(params):
    """One lockstep period with the edge 0.37 ms in equals the period cut there by hand, and
    differs from the edge at once."""
    def fresh():
        m = PlantModel(params, direction="extend")
        m.command(0)
        m.advance(0.3)      # under way
        return m
    a, b, c = fresh(), fresh(), fresh()
    a.step(1e-3, 1, 0, 0.37e-3)
    b.advance(0.37e-3)
    b.command(1)
    b.advance(1e-3 - 0.37e-3)
    c.step(1e-3, 1, 0, 0.0)
    assert np.array_equal(a.y, b.y)
    assert not np.array_equal(a.y, c.y)


class _Net:
    """Just enough of dbc.Network for a PlantNode in one thread."""

    malformed = unknown = 0

    def __init__(self):
        self.sent = []

    def subscribe(self, name, fn):
        pass

    def send(self, name, sig):
        self.sent.append((name, dict(sig)))


class _Frame:
    def __init__(self, **v):
        self.values = v
        self.timestamp = time.monotonic()


def _valve(c, y, edge_us):
    return _Frame(ValveY=y, ValveY2=0, Direction=1, Phase=2, CtrlState=1, Lockstep=1, ScanCounter=c,
                  EdgeOffset=edge_us)


def test_the_lockstep_plant_applies_the_frames_edge_at_its_microsecond():
    runs = {}
    for edge_us in (0, 370, 999):
        m = PlantModel(PAPER, direction="extend")
        node = PlantNode(_Net(), m, "lockstep", 1e-3)
        for k in range(300):
            node.step_lockstep(_valve(k, 0, 0))
        node.step_lockstep(_valve(300, 1, edge_us))
        runs[edge_us] = m.y.copy()
        assert node.stats["edges"] == (1 if edge_us else 0)
    ref = PlantModel(PAPER, direction="extend")
    for k in range(300):
        ref.step(1e-3, 0)
    ref.step(1e-3, 1, 0, 370e-6)
    assert np.array_equal(runs[370], ref.y)
    assert len({r.tobytes() for r in runs.values()}) == 3
    assert edge_on_wire(0.3704e-3, 1e-3) == pytest.approx(370e-6) and edge_on_wire(5e-3, 1e-3) == pytest.approx(999e-6)


def test_the_edge_signal_is_in_the_dbc_and_the_frame_grew():
    m = dbc.message("ValveCommand")
    assert m.length == 6 and m.get_signal_by_name("EdgeOffset").unit == "us"
    assert dbc.database().version == "pneumohil 2"
    assert dbc.message("ControllerLearning").frame_id == 0x121


# -- compensation: the scan window closes -------------------------------------------------------------
def _first_extend(loop):
    return loop.run_cycles(1)[0]


def test_with_compensation_the_arrival_no_longer_depends_on_where_the_crossing_falls_in_the_scan(table_coords):
    """x1 moved in 12 steps over one scan of travel (~0.7 mm): every phase of the crossing within
    the scan.  With compensation each arrival is within 0.01 m/s of the stroke switched exactly at
    x1 (the event-accurate simulation); switching at the scan is not."""
    x2 = PAPER.x_end - 0.5e-3
    worst = {"comp": 0.0, "scan": 0.0}
    for dx in np.linspace(0.0, 0.7e-3, 12):
        x1 = table_coords.extend_x1 + 2e-3 + dx
        c = dc.replace(table_coords, extend_x1=x1, extend_x2=x2)
        on_time = simulate_stroke(PAPER, x1, x2, "extend", options=StrokeOptions(hold=0.3)).final_velocity
        for mode in worst:
            loop = ClosedLoop(PAPER, c, compensation=Compensation() if mode == "comp" else None)
            r = _first_extend(loop)
            worst[mode] = max(worst[mode], abs(r.arrival_m_s - on_time))
    assert worst["comp"] <= 0.01, worst
    assert worst["scan"] > 20 * worst["comp"] and worst["scan"] > 0.005, worst


def test_compensation_cancels_a_known_valve_dead_time(table_coords):
    """A 10 ms valve (12 ms off): compensated, it arrives as the same valve without dead times
    switched at x1; uncompensated it brakes ~6 mm late."""
    x2 = PAPER.x_end - 0.5e-3
    slow = dc.replace(PAPER, tau_on=0.010, tau_off=0.012, t_open=0.002)
    ideal = dc.replace(slow, tau_on=0.0, tau_off=0.0)
    for dx in (0.0, 0.35e-3):
        x1 = table_coords.extend_x1 + 2e-3 + dx
        c = dc.replace(table_coords, extend_x1=x1, extend_x2=x2)
        ref = simulate_stroke(ideal, x1, x2, "extend", options=StrokeOptions(hold=0.3)).final_velocity
        comp = _first_extend(ClosedLoop(slow, c, compensation=compensation_for(slow))).arrival_m_s
        late = _first_extend(ClosedLoop(slow, c)).arrival_m_s
        assert abs(comp - ref) <= 0.015, (comp, ref)
        assert late > ref + 0.05


# -- learning ------------------------------------------------------------------------------------
def test_learning_converges_on_a_plant_20_percent_heavier_than_the_tables(table_coords):
    heavy = dc.replace(PAPER, m=PAPER.m * 1.2)
    loop = ClosedLoop(heavy, table_coords, compensation=compensation_for(heavy), learn=LearnConfig())
    rs = loop.run_cycles(8)
    v = [r.max_impact_m_s for r in rs]
    assert all(r.reached for r in rs)
    assert not any(r.turned_back for r in rs[1:]), [(r.direction, r.turned_back) for r in rs]
    assert max(v) < 0.3, v
    assert max(v[10:]) <= 0.05, v
    # open loop, the same table brakes too late on every stroke
    ol = ClosedLoop(heavy, table_coords).run_cycles(3)
    assert min(r.max_impact_m_s for r in ol) > 0.1


def test_a_lighter_plant_with_more_friction_is_rescued_not_accelerated_into_the_cap(table_coords):
    """Mass -20 % and 20 % friction put the cliff past the conservative start: the first stroke
    turns back.  The rescue drives it on to the cap instead of letting it fall back below x1 and
    hit at ~0.65 m/s; the learner steps later and converges."""
    p = dc.replace(PAPER, m=PAPER.m * 0.8, F0=0.2 * PAPER.pm * PAPER.F1)
    rs = ClosedLoop(p, table_coords, compensation=compensation_for(p), learn=LearnConfig()).run_cycles(8)
    assert any(r.turned_back for r in rs)
    assert max(r.max_impact_m_s for r in rs) < 0.15
    assert max(r.max_impact_m_s for r in rs[10:]) <= 0.05, [round(r.max_impact_m_s, 3) for r in rs]


def test_the_learner_steps_back_after_a_turn_back_and_never_returns_there():
    lr = Learner(LearnConfig(), 0.01, 0.39)
    d = Direction.EXTEND

    def stroke(v, back=False):
        lr.begin(d)
        for k in range(5):
            lr.sample(d, InputImage(position=0.2 + k * 1e-3, velocity=0.5, seq=k, valid=True), False)
        if back:
            lr.sample(d, InputImage(position=0.37, velocity=-0.05, seq=6, valid=True), False)
        lr.sample(d, InputImage(position=0.3899, velocity=v, seq=7, valid=True), False)
        lr.sample(d, InputImage(position=0.39, velocity=0.0, seq=8, valid=True), True)
        return lr.close()

    c0 = lr.state(d).correction
    stroke(0.2)
    c1 = lr.state(d).correction
    assert c1 < c0                                  # too fast: earlier
    e = stroke(0.1, back=True)
    assert e["turned_back"] and lr.state(d).correction == pytest.approx(c1 + 1e-3)
    for _ in range(10):
        stroke(0.3)                                 # however fast: never within 0.5 mm of the turn-back
        assert lr.state(d).correction >= c1 + 0.5e-3 - 1e-12
    assert lr.state(d).mode == APPROACHING


def test_learning_options_are_checked_before_anything_starts():
    for bad in (dict(target=0.0), dict(accept=0.01, target=0.03), dict(start_offset=math.inf), dict(gap=-1e-3),
                dict(slope=1e6), dict(damping=2.0), dict(max_step=0.0)):
        with pytest.raises(dbc.ParameterError):
            LearnConfig(**bad).validate()
    with pytest.raises(dbc.ParameterError):
        Learner(LearnConfig(), 0.39, 0.01)


# -- the learned record ---------------------------------------------------------------------------------
def _states():
    lr = Learner(LearnConfig(), 0.01, 0.39)
    lr.state(Direction.EXTEND).correction = 1.5e-3
    lr.mass_key = 420.0
    lr.state(Direction.RETRACT).correction = -2.5e-3
    return lr.states


def test_the_record_round_trips_and_refuses_crc_valid_nonsense(tmp_path):
    st = _states()
    seq, back = decode_record(encode_record(st, 7))
    assert seq == 7 and back.keys() == st.keys()
    assert back[(420.0, 2, 1)].correction == -2.5e-3
    bad = dict(st)
    bad[(0.0, 1, 1)] = dc.replace(st[(0.0, 1, 1)], correction=1.0)            # a metre: absurd
    with pytest.raises(RecordError, match="absurd"):
        decode_record(encode_record(bad, 8))
    bad[(0.0, 1, 1)] = dc.replace(st[(0.0, 1, 1)], slope=math.nan)
    with pytest.raises(RecordError, match="slope"):
        decode_record(encode_record(bad, 8))
    raw = bytearray(encode_record(st, 9))
    raw[12] ^= 0xFF
    with pytest.raises(RecordError, match="CRC"):
        decode_record(bytes(raw))
    with pytest.raises(RecordError, match="truncated"):
        decode_record(b"PHLR")
    # the store: a good record, then a CRC-valid absurd one in the other slot: the good one stays
    store = LearnedStore(str(tmp_path))
    store.save(st)
    with open(store.path("b"), "wb") as f:
        f.write(encode_record(bad, 99))
    got = LearnedStore(str(tmp_path)).load()
    assert got[(0.0, 1, 1)].correction == 1.5e-3


def test_each_profile_keeps_its_own_learned_record_in_one_directory(tmp_path):
    """Corrections learned over CANopen hold the RPDO's lateness: a DBC-profile controller (exact
    edges) starting from them would brake earlier, nearer the cliff.  Each profile reads and
    writes only its own record (RECORD_NAMES); the other's stays as it was."""
    from firmware_sim.learning import RECORD_NAMES, DirectionState
    dbc_store, co_store = (LearnedStore(str(tmp_path), RECORD_NAMES[k]) for k in ("dbc", "canopen"))
    st = {(0.0, 1, 1): DirectionState(correction=1.5e-3)}
    co_store.save(st)
    assert sorted(os.listdir(tmp_path)) == ["learned-canopen_a.rec"]
    assert LearnedStore(str(tmp_path), RECORD_NAMES["dbc"]).load() == {}
    dbc_store.save({(0.0, 1, 1): DirectionState(correction=-0.5e-3)})
    got = {k: LearnedStore(str(tmp_path), RECORD_NAMES[k]).load()[(0.0, 1, 1)].correction for k in RECORD_NAMES}
    assert got == {"dbc": -0.5e-3, "canopen": 1.5e-3}


_WRITER = r"""
import sys, math
sys.path.insert(0, sys.argv[2])
from firmware_sim.learning import LearnedStore, DirectionState
store = LearnedStore(sys.argv[1]); store.load()
i = 0
print("ready", flush=True)
while True:
    i += 1
    st = {(float(m), d, 0): DirectionState(((i + m) % 4000) * 1e-6, strokes=i % 60000) for m in range(60) for d in (1, 2)}
    store.save(st)
"""


def test_the_learned_record_survives_a_sigkill_mid_write(tmp_path):
    d = str(tmp_path / "flash")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rng = np.random.default_rng(11)
    last = 0
    for _ in range(6):
        p = subprocess.Popen([sys.executable, "-c", _WRITER, d, root], stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() == "ready"
            time.sleep(float(rng.uniform(0.05, 0.3)))
        finally:
            p.send_signal(signal.SIGKILL)
            p.wait(10)
        store = LearnedStore(d)
        states = store.load()
        assert len(states) == 120, store.errors        # a whole record, never a torn one
        assert store.sequence >= last
        last = store.sequence
    assert last > 6


def test_the_learned_record_over_uds_reads_and_resets_only_when_allowed(tmp_path):
    from test_uds import nrc, server, unlock
    from firmware_sim.uds import LEARNED_DID, Nrc
    s, banks, busy, _ = server(tmp_path)
    states = _states()

    class Access:
        def read(self):
            return encode_record(states, 3)

        def reset(self):
            states.clear()
    s.learned = Access()
    r = s.handle(b"\x22" + LEARNED_DID.to_bytes(2, "big"))
    assert r[:3] == b"\x62\xF1\xA0" and decode_record(r[3:])[1].keys() == _states().keys()
    assert nrc(s.handle(b"\x22\x12\x34")) == Nrc.REQUEST_OUT_OF_RANGE
    assert nrc(s.handle(b"\x22\xF1")) == Nrc.INCORRECT_MESSAGE_LENGTH
    wr = b"\x2E\xF1\xA0\x00"
    assert nrc(s.handle(wr)) == Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION
    unlock(s)
    assert nrc(s.handle(b"\x2E\xF1\xA0\x05")) == Nrc.REQUEST_OUT_OF_RANGE
    busy.moving = True
    assert nrc(s.handle(wr)) == Nrc.CONDITIONS_NOT_CORRECT
    assert states
    busy.moving = False
    assert s.handle(wr) == b"\x6E\xF1\xA0"
    assert not states


# -- over the bus -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_lockstep_bench_run_with_learning_equals_the_in_process_loop(bus_cfg, tmp_path):
    """Controller and plant as processes on the bus, learning and compensating, against the same
    program and model in one process: the same corrections, the same impacts."""
    from tools.bench import Scenario, run_bench
    res = run_bench(Scenario(bus=bus_cfg, cycles=3, learn=True, learned_dir=str(tmp_path), timeout=90.0))
    rep = res.report
    assert rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
    sc = res.scenario
    c = Coordinates(sc.extend[0], sc.extend[1], sc.retract[0], sc.retract[1])
    loop = ClosedLoop(PAPER, c, compensation=Compensation(), learn=LearnConfig())
    rs = loop.run_cycles(3)
    hist = rep["learning"]["history"]
    assert [h["direction"] for h in hist] == [r.direction for r in rs]
    for h, r, s in zip(hist, rs, rep["strokes"]):
        assert h["correction_mm"] == pytest.approx(r.correction_mm, abs=1e-6)
        assert s["max_impact_m_s"] == pytest.approx(r.max_impact_m_s, abs=2e-4)
    # the record is in the directory, and the status frame said what was learned
    assert LearnedStore(str(tmp_path)).load()
    names = {dbc.decode_message(f)[0] for f in res.frames[-2000:] if f.arbitration_id == 0x121}
    assert names == {"ControllerLearning"}


def test_controller_learning_options_are_refused_before_anything_starts(capsys):
    from firmware_sim.node import main
    assert main(["--learn"]) == 2
    assert "--stroke" in capsys.readouterr().err
    assert main(["--tau-on", "5"]) == 2
    assert "--compensate" in capsys.readouterr().err


# -- the sampled simulation models the compensating controller ----------------------------------------
def test_the_kernels_predictor_is_the_controllers_bit_for_bit():
    from plant._kernels import predict_crossing as kernel_predict
    rng = np.random.default_rng(5)
    for _ in range(3000):
        x, target = rng.uniform(0.0, 0.4, 2)
        v, a = rng.normal(0, 1.0), rng.normal(0, 50.0)
        ds, hor = float(rng.choice([-1.0, 1.0])), float(rng.uniform(0, 0.05))
        assert kernel_predict(x, v, a, target, ds, hor) == predict_crossing(x, v, a, target, ds, hor)


@pytest.mark.parametrize("params", [PAPER, dc.replace(PAPER, tau_on=0.01, tau_off=0.012, t_open=0.002)],
                         ids=["paper-valve", "10-ms-valve"])
def test_the_sampled_simulation_with_compensation_equals_the_controllers_program_bit_for_bit(params):
    """Two cycles with a dwell, x1 at three phases of the scan: the kernel's compensating
    controller and the controller's own program against the plant's model, impact for impact:
    bit for bit on the paper's valve; with a timed valve to 1e-9 (the plant counts its dead-time
    instants from its accumulated time, the simulation from k * period)."""
    from plant.simulate import SampledController, simulate_cycle
    ctrl = SampledController(1e-3, compensate=True)
    for dx in (0.0, 0.2e-3, 0.45e-3):
        e, r = (0.3737 + dx, 0.3895), (0.025, 0.0105)
        cyc = simulate_cycle(params, e, r, cycles=2, dwell=0.3, settle=0.5, controller=ctrl, record=False)
        cl = ClosedLoop(params, Coordinates(*e, *r), compensation=compensation_for(params)).run_cycles(2)
        exact = not params.valve_timed
        sim, own = [s.max_impact for s in cyc.strokes], [c.max_impact_m_s for c in cl]
        assert sim == own if exact else sim == pytest.approx(own, rel=1e-9, abs=1e-12)
        assert [s.impacts for s in cyc.strokes] == [c.impacts for c in cl]


def test_in_the_sampled_simulation_the_edge_lands_between_the_scans_at_the_braking_start():
    """Compensated, the valve switches where the piston crosses x1 (a few micrometres), at an
    instant between two scans; switched at the scan it brakes up to one scan of travel late."""
    from plant.simulate import SampledController
    errs = {True: [], False: []}
    for dx in np.linspace(0, 0.6e-3, 7):
        x1 = 0.3737 + dx
        for comp in (True, False):
            r = simulate_stroke(PAPER, x1, 0.3895, "extend",
                                controller=SampledController(1e-3, 1e-5, compensate=comp),
                                options=StrokeOptions(hold=0.3), record=False)
            errs[comp].append(r.braking_start_position - x1)
            if comp:
                frac = (r.braking_start_time / 1e-3) % 1.0
                assert r.braking_start_time > 0 and 1e-4 < frac < 1 - 1e-4 or abs(r.braking_start_position - x1) < 1e-5
    assert max(abs(e) for e in errs[True]) < 20e-6, errs[True]
    assert max(errs[False]) > 0.3e-3 and min(errs[False]) >= 0


def test_a_lockstep_bench_run_with_compensation_equals_the_sampled_simulation(bus_cfg):
    from plant.simulate import SampledController, simulate_cycle
    from tools.bench import Scenario, run_bench
    e, r = (0.3739, 0.3895), (0.0252, 0.0105)
    res = run_bench(Scenario(bus=bus_cfg, cycles=2, compensate=True, extend=e, retract=r, timeout=90.0))
    rep = res.report
    assert rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
    cyc = simulate_cycle(PAPER, e, r, cycles=2, dwell=0.3, settle=0.5,
                         controller=SampledController(1e-3, compensate=True), record=False)
    got = [s["max_impact_m_s"] for s in rep["strokes"]]
    assert got == pytest.approx([round(s.max_impact, 4) for s in cyc.strokes], abs=1.5e-4)
    assert [s["impacts"] for s in rep["strokes"]] == [s.impacts for s in cyc.strokes]


# -- after the review: off the nominal commissioning -------------------------------------------------------
@pytest.mark.timing
def test_the_realtime_plant_applies_an_edge_at_its_instant_after_the_frame_arrived():
    """Realtime: a frame arriving at t with EdgeOffset e switches the valve at t + e (not at t,
    not at the next frame); an edge of a period or more is applied at once and counted."""
    m = PlantModel(PAPER, direction="extend")
    node = PlantNode(_Net(), m, "realtime", 1e-3)
    wall0 = 1000.0
    m.command(0)
    m.advance(0.3)
    f = _valve(1, 1, 400)
    f.timestamp = wall0 + 0.3002
    node._receive_realtime(f, wall0)
    assert node._pending and m.valve == 0.0         # not yet
    node._run_pending(0.3005)
    assert m.valve == 0.0                           # not due yet
    node._run_pending(0.3007)
    assert m.t == pytest.approx(0.3006) and m.valve == 1.0
    ref = PlantModel(PAPER, direction="extend")
    ref.command(0)
    ref.advance(0.3)
    ref.advance(m.t - 0.3)
    ref.command(1)
    assert np.allclose(m.y, ref.y, rtol=1e-12, atol=0)   # wall-clock timestamps: equal to float noise
    g = _valve(2, 0, 1500)                          # 1.5 ms: beyond the 1 ms period
    g.timestamp = wall0 + 0.301
    node._receive_realtime(g, wall0)
    assert node.stats["edges_beyond_period"] == 1 and not node._pending and m.valve == 0.0   # at once


def test_commissioning_split_over_runs_does_not_stick_above_the_goal(table_coords):
    """3, 2 and 8 cycles in three runs, each starting from the record the last one left (a
    power cycle between them: the first extend of each run from rest)."""
    states = None
    for n in (3, 2, 8):
        loop = ClosedLoop(PAPER, table_coords, compensation=Compensation(), learn=LearnConfig(),
                          learned=None if states is None else dc.replace and {k: dc.replace(v) for k, v in states.items()})
        rs = loop.run_cycles(n)
        states = loop.learner.states
    v = [r.max_impact_m_s for r in rs]
    assert max(v[4:]) <= 0.05, v             # not stuck above the goal (a floor set from rest did that)
    assert max(v) < 0.3


def test_a_payload_mass_set_during_a_stroke_files_the_stroke_under_its_own_mass():
    lr = Learner(LearnConfig(), 0.01, 0.39, mass=350.0)
    d = Direction.EXTEND
    lr.begin(d, from_rest=True)
    for k in range(5):
        lr.sample(d, InputImage(position=0.2 + k * 1e-3, velocity=0.5, seq=k, valid=True), False)
    lr.mass_key = 420.0                    # commanded meanwhile
    lr.sample(d, InputImage(position=0.39, velocity=0.0, seq=9, valid=True), True)
    lr.close()
    assert (350.0, 1, 1) in lr.states and lr.states[(350.0, 1, 1)].strokes == 1
    assert (420.0, 1, 1) not in lr.states


def test_a_stroke_that_never_moves_is_not_learned_from():
    lr = Learner(LearnConfig(), 0.01, 0.39)
    d = Direction.RETRACT
    lr.begin(d, from_rest=True)
    for k in range(5):
        lr.sample(d, InputImage(position=0.01, velocity=0.0, end_retracted=True, seq=k, valid=True), k > 0)
    e = lr.close()
    assert e["mode"].startswith("not learned") and not lr.states.get((0.0, 2, 1), None) or \
        lr.states[(0.0, 2, 1)].strokes == 0


def test_records_that_the_learner_could_not_have_written_are_refused(tmp_path):
    from firmware_sim.learning import DirectionState, MAX_ENTRIES
    good = {(0.0, 1, 0): DirectionState(-1e-3)}
    for bad, needle in (({(0.0, 1, 0): DirectionState(-0.03)}, "absurd"),           # -30 mm
                        ({(0.0, 1, 0): DirectionState(1e-3, floor=0.01)}, "floor"),  # floor above it
                        ({(0.0, 1, 0): DirectionState(1e-3, slope=1.0)}, "slope")):  # below the learner's
        store = LearnedStore(str(tmp_path / needle))
        store.save(good)
        with open(store.path("b"), "wb") as f:
            f.write(encode_record(bad, 5))
        fresh = LearnedStore(str(tmp_path / needle))
        assert fresh.load() == decode_record(encode_record(good, 1))[1] or fresh.load().keys() == good.keys()
        assert needle in fresh.errors["b"]
    with pytest.raises(RecordError, match="at most"):
        encode_record({(float(m), 1, 0): DirectionState(0.0) for m in range(MAX_ENTRIES + 1)}, 1)
    lr = Learner(LearnConfig(), 0.01, 0.39)
    for m in range(MAX_ENTRIES + 10):               # the least learned is evicted, never an unwritable record
        lr.mass_key = float(m)
        lr.state(Direction.EXTEND)
    assert len(lr.states) == MAX_ENTRIES and lr.evicted == 10
    encode_record(lr.states, 1)


def test_a_record_wrong_by_two_centimetres_is_left_in_a_few_strokes(table_coords):
    """The most a record may hold (20 mm too early): every stroke turns back and is rescued (at
    ~0.5 m/s: driven on from 20 mm before the cap), each turn-back in a row steps back twice as
    far, and the goal is met again within 12 cycles."""
    from firmware_sim.learning import DirectionState
    wrong = {(0.0, 1, 1): DirectionState(-0.02), (0.0, 1, 0): DirectionState(-0.02),
             (0.0, 2, 0): DirectionState(-0.02)}
    rs = ClosedLoop(PAPER, table_coords, compensation=Compensation(), learn=LearnConfig(),
                    learned=wrong).run_cycles(12)
    v = [r.max_impact_m_s for r in rs]
    assert max(v[-6:]) <= 0.05, v
    assert sum(r.turned_back for r in rs) <= 12


def test_a_compensating_bench_computes_coordinates_for_on_time_switching():
    from plant.presets import user_values
    from tools.bench import Scenario, resolve_coordinates
    from tools.table import coordinates_for
    from plant.params import from_user_units
    params = user_values("paper-valve")
    sc, _ = resolve_coordinates(Scenario(params=params, compensate=True))
    on_time = dc.replace(from_user_units(params), tau_on=0.0, tau_off=0.0)
    (e1, e2), (r1, r2), _ = coordinates_for(on_time)
    assert sc.extend[0] == pytest.approx(e1, abs=1e-6) and sc.retract[0] == pytest.approx(r1, abs=1e-6)
    sc2, _ = resolve_coordinates(Scenario(params=params))
    assert abs(sc2.extend[0] - sc.extend[0]) > 1e-3          # the real valve's rule has the dead time in it


def test_a_compensating_controller_refuses_a_table_made_for_a_valve_with_dead_times(tmp_path):
    from firmware_sim import EngineConfig
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import TableError
    from test_uds import table
    t = table(1)
    t.metadata["params"]["tau_on"] = 0.012
    node = ControllerNode.__new__(ControllerNode)
    node.io = type("IO", (), {"valve_type": 0})()
    node.dead_length = 0.01
    node.cylinder = (0.4, 350.0, 0.6e6)
    node.max_impact = 0.15
    node.engine = type("E", (), {"config": EngineConfig()})()
    node.program = ControlProgram(Coordinates(0.3, 0.35, 0.1, 0.05), compensation=Compensation())
    with pytest.raises(TableError, match="dead times"):
        node.fits(t)
    node.program = ControlProgram(Coordinates(0.3, 0.35, 0.1, 0.05))
    node.fits(t)


def test_at_a_10_ms_scan_the_bench_reports_the_plants_impacts(bus_cfg):
    from plant.simulate import SampledController, simulate_cycle
    from tools.bench import Scenario, run_bench
    e, r = (0.3737, 0.3895), (0.025, 0.0105)
    rep = run_bench(Scenario(bus=bus_cfg, cycles=2, period=10e-3, extend=e, retract=r, timeout=90.0,
                             max_impact=1.0)).report
    cyc = simulate_cycle(PAPER, e, r, cycles=2, dwell=0.3, settle=0.5,
                         controller=SampledController(10e-3, position_resolution=1e-5), record=False)
    assert [s["max_impact_m_s"] for s in rep["strokes"]] == pytest.approx([s.max_impact for s in cyc.strokes], abs=2e-4)


@pytest.mark.timing
def test_a_controller_killed_while_learning_leaves_a_record_it_boots_from(bus_cfg, tmp_path):
    """The controller process itself, learning over the bus, SIGKILLed at a random instant: the
    record in its directory is whole (the newest complete write), and a controller boots from it."""
    from tools.bench import Scenario, run_bench
    from tools.relay import Faults
    rng = np.random.default_rng()
    for attempt in range(3):
        d = str(tmp_path / f"learned-{attempt}")
        os.makedirs(d)
        # the instant is wall time after the run's command; on a slow minute the first strokes
        # take longer, and a kill before any stroke was learned leaves nothing to check: then
        # the directory must be as clean as before, and the next try kills later
        at = float(rng.uniform(1.5, 4.0)) * 2 ** attempt
        res = run_bench(Scenario(bus=bus_cfg, cycles=8, learn=True, learned_dir=d, timeout=60.0,
                                 faults=Faults(kill_controller_at=at)))
        assert any("controller killed" in e for e in res.report["events"]), res.report["events"]
        store = LearnedStore(d)
        states = store.load()
        if sum(s["reached"] for s in res.report["strokes"]) >= 2:
            break
        assert all("CRC" in why for why in store.errors.values()), store.errors
    assert store.sequence >= 1 and states, (at, store.errors, res.report["strokes"])
    assert all("CRC" in why for why in store.errors.values()), store.errors   # at most a torn newer slot
    # a controller boots from it: the first stroke of the next run uses what was learned
    lr = Learner(LearnConfig(), 0.01, 0.39, states=states)
    assert any(st.strokes > 0 for st in lr.states.values())


@pytest.fixture(scope="module")
def robust_mass_table(run_cache):
    """A robust table for the paper's cylinder over mass -20 % .. +20 % (one grid point)."""
    from tools.robust import UncertaintySet
    from tools.table import GridSpec, generate_table
    unc = UncertaintySet(mass=(0.8, 1.2), samples=2, seed=1)
    # one entry for masses 280..420 kg: the light plants, braking at the heavy ones' cliff, hit at
    # up to 0.24 m/s: the limit is named (and the controller below told it)
    spec = GridSpec((0.4,), (350.0,), (0.6e6,), load=PAPER.P, scan_period=1e-3, latency=0.0, dwell=0.3,
                    proof_points=1, uncertainty=unc, max_impact=0.3)
    return run_cache.get("learning-robust_mass_table", lambda _: generate_table(spec, PAPER).table)


def test_learning_from_a_robust_table_starts_late_of_the_cliff_for_every_plant_of_its_set(robust_mass_table):
    """The first stroke of an untaught cylinder at the robust table's braking start: on no plant
    of the set (its corners, and masses drawn inside it that the table never saw) does it turn
    back, and learning goes on from there."""
    e1, e2, r1, r2 = robust_mass_table.lookup(0.4, 350.0, 0.6e6)
    c = Coordinates(e1, e2, r1, r2)
    rng = np.random.default_rng(11)
    for f in [0.8, 1.2, *rng.uniform(0.8, 1.2, 4)]:
        p = dc.replace(PAPER, m=PAPER.m * float(f))
        rs = ClosedLoop(p, c, compensation=Compensation(), learn=LearnConfig(start_offset=0.0)).run_cycles(2)
        assert not any(r.turned_back for r in rs[:2]), (f, [r.max_impact_m_s for r in rs])
        assert all(r.reached for r in rs)


def test_a_learning_controller_starts_at_a_robust_tables_braking_start(robust_mass_table, tmp_path):
    from firmware_sim import EngineConfig
    from firmware_sim.flash import FlashBanks
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import pack
    robust = str(tmp_path / "robust")
    FlashBanks(robust).install(pack(robust_mass_table))
    for flash, want in ((robust, 0.0), (None, LearnConfig.start_offset)):
        net = dbc.Network(None)
        node = ControllerNode(net, Coordinates(0.37, 0.39, 0.03, 0.01), EngineConfig(clock="lockstep"),
                              dwell_scans=300, flash_dir=flash, cylinder=(0.4, 350.0, 0.6e6), learn=LearnConfig(),
                              learned_dir=str(tmp_path / "rec"), learn_start_auto=True, max_impact=0.3)
        assert node.program.learner.config.start_offset == want, (flash, node.table_note)


def test_write_data_by_identifier_checks_in_iso_14229_order():
    """ISO 14229-1's order for 0x2E: session (0x7F), minimum length (0x13), DID (0x31), security
    (0x33), total length (0x13), conditions (0x22), data range (0x31).  Before, the data were
    judged first: 0x31 in the default session, 0x31 locked, 0x31 with no data."""
    import tempfile
    from test_uds import Busy, nrc, unlock
    from firmware_sim.flash import FlashBanks
    from firmware_sim.uds import Nrc, UdsServer
    with tempfile.TemporaryDirectory() as d:
        busy = Busy()
        s = UdsServer(FlashBanks(d), busy=busy)

        class Access:
            def read(self):
                return b""

            def reset(self):
                pass
        s.learned = Access()
        assert nrc(s.handle(b"\x2E\xF1\xA0\x01")) == Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION
        assert s.handle(b"\x10\x03")[0] == 0x50                   # extended session, locked
        assert nrc(s.handle(b"\x2E\xF1\xA0")) == Nrc.INCORRECT_MESSAGE_LENGTH
        assert nrc(s.handle(b"\x2E\x12\x34\x00")) == Nrc.REQUEST_OUT_OF_RANGE
        assert nrc(s.handle(b"\x2E\xF1\xA0\x01")) == Nrc.SECURITY_ACCESS_DENIED
        unlock(s)
        assert nrc(s.handle(b"\x2E\xF1\xA0\x00\x00")) == Nrc.INCORRECT_MESSAGE_LENGTH
        busy.moving = True
        assert nrc(s.handle(b"\x2E\xF1\xA0\x01")) == Nrc.CONDITIONS_NOT_CORRECT
        busy.moving = False
        assert nrc(s.handle(b"\x2E\xF1\xA0\x01")) == Nrc.REQUEST_OUT_OF_RANGE


def test_a_whole_learned_record_copied_over_uds_is_validated_stored_and_used(tmp_path):
    """Commissioning copied from one controller to another: the record read from the first,
    written into the second, which stores it and learns on from it; a record that would not be
    accepted from flash (a bad CRC, an absurd correction) is refused with 0x31 and changes nothing."""
    from test_uds import nrc, server, unlock
    from firmware_sim.learning import LearnedStore
    from firmware_sim.uds import LEARNED_DID, Nrc
    first = encode_record(_states(), 5)
    s, _, _, _ = server(tmp_path)
    store = LearnedStore(str(tmp_path / "learned"))
    lr = Learner(LearnConfig(), 0.01, 0.39)

    class Access:
        config = lr.config

        def read(self):
            return encode_record(lr.states, store.sequence)

        def reset(self):
            lr.reset()

        def write(self, states):
            store.save(states)
            lr.states.clear()
            lr.states.update(states)
    s.learned = Access()
    unlock(s)
    did = LEARNED_DID.to_bytes(2, "big")
    bad = bytearray(first)
    bad[-1] ^= 0xFF
    assert nrc(s.handle(b"\x2E" + did + bytes(bad))) == Nrc.REQUEST_OUT_OF_RANGE
    absurd = {k: v for k, v in _states().items()}
    next(iter(absurd.values())).correction = 0.5               # 500 mm: no learner writes that
    assert nrc(s.handle(b"\x2E" + did + encode_record(absurd, 1))) == Nrc.REQUEST_OUT_OF_RANGE
    assert not lr.states and store.sequence == 0
    assert s.handle(b"\x2E" + did + first) == b"\x6E" + did
    assert {k: v.correction for k, v in lr.states.items()} == {k: v.correction for k, v in _states().items()}
    assert {k: v.correction for k, v in LearnedStore(store.dir).load().items()} == \
        {k: v.correction for k, v in _states().items()}
    r = s.handle(b"\x22" + did)
    assert decode_record(r[3:])[1].keys() == _states().keys()
