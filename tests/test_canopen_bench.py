"""pneumohil bench --profile canopen: the same cycle and the same report over CANopen; in lockstep
the SYNC paces the plant and every impact equals the DBC profile's to 0.1 mm/s."""
import json
import os
from dataclasses import replace

import pytest

from conftest import bus_args

from dbc.canopen.translate import ContractView
from tools.bench import Scenario, run_bench
from tools.cli import main

pytestmark = pytest.mark.slow


def _impacts(rep):
    return [(s["direction"], s["impact_velocity_m_s"], s["max_impact_m_s"], s["impacts"]) for s in rep["strokes"]]


PORTS = dict(params={"valve": "2/2"}, program="cutoff", extend=(0.250, 0.3644), retract=(0.080, 0.030), max_impact=1.0)


@pytest.mark.parametrize("kind", [{}, PORTS], ids=["4/2", "2/2 cutoff"])
def test_lockstep_bench_over_canopen_equals_the_dbc_profile_to_a_tenth_of_a_mm_per_s(bus_cfg, kind):
    base = Scenario(bus=bus_cfg, timeout=90.0, **kind)
    dbc_run = run_bench(base)
    co_run = run_bench(replace(base, profile="canopen"))
    dbc_rep, co = dbc_run.report, co_run.report
    assert dbc_rep["outcome"] == co["outcome"] == "completed", co["explanation"]
    assert co["profile"] == "canopen" and "profile" not in dbc_rep
    assert len(co["strokes"]) == len(dbc_rep["strokes"]) == 2
    for a, b in zip(dbc_rep["strokes"], co["strokes"]):
        assert a["direction"] == b["direction"] and a["impacts"] == b["impacts"]
        assert b["impact_velocity_m_s"] == pytest.approx(a["impact_velocity_m_s"], abs=1e-4)
        assert b["max_impact_m_s"] == pytest.approx(a["max_impact_m_s"], abs=1e-4)
        assert b["stroke_time_s"] == pytest.approx(a["stroke_time_s"], abs=2e-3)
    # the air bill from the pressure inputs' TPDO2 (the air totals), as the DBC plant's PlantAir
    for a, b in zip(dbc_rep["strokes"], co["strokes"]):
        assert b["air_supply_kg"] == pytest.approx(a["air_supply_kg"], abs=2.01e-7)
    assert co["air"]["air_supply_nl"] == pytest.approx(dbc_rep["air"]["air_supply_nl"], abs=2e-3)
    # the last stroke's air to the settle after its arrival, counted in the plant's steps: read at
    # 0.3 s, where the 4/2's chamber still fills (6e-6 kg a step: a step's skew between the
    # profiles' frames would show; the cutoff's holds closed), from the same recordings.  Within
    # 1e-6 kg: the interpolation between PlantAir frames 10 steps apart, whose phase differs run to
    # run, is off by up to an eighth of the flow's change over them, about 6e-7 kg there (CI: 4e-7)
    from tools.report import analyse
    at = [analyse(r.frames, replace(r.scenario, settle=0.3))["strokes"][-1]["air_supply_kg"] for r in (dbc_run, co_run)]
    assert at[1] == pytest.approx(at[0], abs=1e-6) and at[0] <= dbc_rep["strokes"][-1]["air_supply_kg"]
    devices = co["nodes"]["plant"]["devices"]
    assert {d["state"] for d in devices.values()} == {"OPERATIONAL"}
    assert all(not d["emcy"] for d in devices.values()), devices     # the bench's commands are no SYNC
    assert devices["valves"]["stats"]["rpdo"] > 1000
    w = co["wire"]["canopen"]
    assert w["image_frames"] > 1000 and 40.0 < w["bus_load_percent"] < 70.0


def test_canopen_bench_refuses_what_the_profile_cannot_do(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "--profile", "canopen", "--compensate"]) == 2      # (lockstep, the bench's default)
    assert "--compensate in lockstep" in capsys.readouterr().err
    # the bench's learning compensates: in lockstep refused with its reason, before anything is made
    assert main(["bench", "--profile", "canopen", "--learn"]) == 2
    err = capsys.readouterr().err
    assert "--learn (the bench's learning compensates) in lockstep is not on the CANopen profile" in err
    assert "switches when its RPDO arrives" in err and "--clock realtime" in err
    assert main(["bench", "--profile", "canopen", "--clock", "lockstep", "--learn", "--learned-dir", "rec"]) == 2
    assert "--learn (the bench's learning compensates) in lockstep" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []                                          # no learned directory made
    assert main(["bench", "--profile", "canopen", "--latency", "1"]) == 2


@pytest.mark.timing
def test_the_realtime_bench_learns_over_canopen_and_keeps_what_it_learned_in_learned_dir(bus_cfg, tmp_path, capsys):
    """``bench --profile canopen --clock realtime --learn``, twice on one --learned-dir (two
    cycles each): every stroke is learned from (its arrival measured from the encoder's TPDO1),
    each stroke brakes where the stroke before it of its kind (direction, and from rest or in a
    cycle) left the correction, across the two runs too (the second controller is a new process:
    only the record carries it), the braking start moves earlier from the untaught +5 mm, and the
    arrivals get softer.  Bounds for realtime on a loaded machine, from 12 runs of 4 cycles here
    (load average 2.3 to 5.1 on the 2 cores, 6 to 38 % of the scans overrun): the untaught first
    stroke arrives at 0.21 to 0.37 m/s, the best of the three after it 0.03 to 0.32 m/s softer;
    the correction got to 2.1 mm or earlier in every direction; at least 7 of 8 measured
    arrivals within 0.03 m/s of the plant's impact."""
    from firmware_sim.learning import LearnConfig, LearnedStore
    from firmware_sim.program import Direction
    cfg = LearnConfig()
    d = tmp_path / "learned"
    reps = []
    for _ in range(2):
        rc = main(["bench", "--profile", "canopen", "--clock", "realtime", "--learn", "--learned-dir", str(d),
                   "--cycles", "2", "--timeout", "60", "--json", *bus_args(bus_cfg)])
        rep = json.loads(capsys.readouterr().out)
        # the first strokes of an untaught cylinder may pass the learning bench's 0.3 m/s (exit 3)
        assert rc in (0, 3) and rep["outcome"] in ("completed", "impact limit exceeded"), rep["explanation"]
        assert rep["profile"] == "canopen" and rep["clock"] == "realtime"
        assert [s["reached"] for s in rep["strokes"]] == [True] * 4
        assert [h["direction"] for h in rep["learning"]["history"]] == ["extend", "retract"] * 2
        rec = rep["learning"]["record"]
        assert rec and rec["directory"] == str(d) and rec["stored"] and rec["write_errors"] == 0, rec
        reps.append(rep)
    hist = [h for rep in reps for h in rep["learning"]["history"]]
    strokes = [s for rep in reps for s in rep["strokes"]]
    # every stroke learned from, its arrival the controller's own measurement of the encoder's
    # samples, close to the impact the plant reported (its TPDO2), which the learner never reads
    assert all(h["arrival_m_s"] is not None and 0.0 <= h["arrival_m_s"] < 1.0 for h in hist), hist
    # (a stroke whose last samples straddle an overrun is carried to the cap from further off:
    # 0.151 for 0.284 once, with 27 % of the scans overrun)
    diffs = sorted(abs(h["arrival_m_s"] - s["impact_velocity_m_s"]) for h, s in zip(hist, strokes))
    assert diffs[len(diffs) // 2] < 0.02 and sum(x < 0.03 for x in diffs) >= 0.75 * len(diffs), diffs
    # each stroke uses the correction its kind's last stroke left (Learner.state: a kind's first
    # stroke starts at +5 mm, or one back step behind the other start state of its direction)
    left, backs = {}, {}
    for i, h in enumerate(hist):
        k = (h["direction"], h["from_rest"])
        other = (h["direction"], not h["from_rest"])
        if k in left:
            want = left[k]
        elif other in left and not backs[other]:
            want = min(cfg.start_offset * 1e3, left[other] + cfg.back_step * 1e3)
        else:
            want = cfg.start_offset * 1e3
        assert h["correction_mm"] == pytest.approx(want, abs=1e-3), (i, hist)
        left[k], backs[k] = h["next_correction_mm"], backs.get(k, 0) + h["turned_back"]
    assert hist[0]["correction_mm"] == hist[1]["correction_mm"] == pytest.approx(5.0)
    # what the second run started from is the record the first left in the directory
    stored = {(Direction(dr).name.lower(), bool(fr)): st.correction * 1e3
              for (_, dr, fr), st in LearnedStore(str(d), "learned-canopen").load().items()}
    assert stored == pytest.approx(left, abs=1e-3)          # (the JSON: mm to 4 decimals)
    # the profile's own record: a DBC-profile controller does not read it (it holds the RPDO's lateness)
    assert sorted(os.listdir(d)) == ["learned-canopen_a.rec", "learned-canopen_b.rec"] and \
        LearnedStore(str(d)).load() == {}
    # the braking start moves: at least 2 mm earlier than the untaught start, in both directions
    # (the first step alone is 0.7 (v^2 - 0.025^2) / 10 m^2/s^2/m: 3 mm at 0.21 m/s)
    for direction in ("extend", "retract"):
        mine = [(h, s) for h, s in zip(hist, strokes) if h["direction"] == direction]
        assert min(h["correction_mm"] for h, _ in mine) <= 5.0 - 2.0, mine
        assert mine[-1][0]["correction_mm"] < 5.0
        # and arrives softer: the best learned stroke (of three) below the untaught first by 0.02 m/s
        first = mine[0][1]["impact_velocity_m_s"]
        assert min(s["impact_velocity_m_s"] for _, s in mine[1:]) < first - 0.02, mine
        for h, s in mine:                 # the report's x1: the table's plus what was learned
            sgn = 1.0 if direction == "extend" else -1.0
            # (to the table image's 1 um: CI saw 25.118 against 25.1179 mm once, the x1 the
            # controller used against the table's entry plus the correction, each as the reports
            # round them; a learned step is millimetres)
            assert s["x1_mm"] == pytest.approx(s["x1_table_mm"] + sgn * h["correction_mm"], abs=1e-3)


def test_compensating_over_canopen_the_rpdo_goes_out_at_the_edges_instant():
    """Realtime, compensating: the SYNC at the scan, the valve terminal's RPDO ``edge`` later
    (the terminal switches when it arrives); a later scan's output takes the place of an RPDO
    still waiting; without an edge both at once, the RPDO first."""
    import threading
    import time

    from firmware_sim.canopen import CanopenIO
    sent = []

    class Co:
        class sync:
            cob_id = 0x200

        def send_message(self, cob, data):
            sent.append((cob, bytes(data), time.monotonic()))
    io = CanopenIO.__new__(CanopenIO)
    io.co, io._cond, io._answers, io._timer, io._rpdo_cob = Co(), threading.Condition(), 0, None, 0x211
    io.lockstep, io.period, io._sync_tick, io._sync_t0 = False, 1e-3, -1, None
    io._last = (b"\x01", b"")
    t0 = time.monotonic()
    io._send(0.0)
    assert [c for c, _, _ in sent] == [0x211, 0x200]
    sent.clear()
    io._last = (b"\x02", b"")
    t0 = time.monotonic()
    io._send(0.004)
    assert [c for c, _, _ in sent] == [0x200]                    # the SYNC at once, the RPDO waits
    deadline = time.monotonic() + 2.0
    while len(sent) < 2 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert sent[1][:2] == (0x211, b"\x02") and sent[1][2] - t0 >= 0.004
    sent.clear()
    io._last = (b"\x04", b"")
    io._send(0.5)                                                 # waits half a second ...
    io._last = (b"\x08", b"")
    io._send(0.0)                                                 # ... the next scan's output replaces it
    time.sleep(0.6)
    assert [(c, d) for c, d, _ in sent] == [(0x200, b""), (0x211, b"\x08"), (0x200, b"")]


def test_the_contract_view_answers_the_lockstep_counter_and_ignores_canopen_services():
    import can
    import dbc
    from dbc.valves import port_signals
    v = ContractView(lockstep=True)
    enc = can.Message(arbitration_id=0x181, data=bytes.fromhex("e8030000640004"), is_extended_id=False)
    (k,) = v.feed(enc)
    assert dbc.decode_message(k)[1]["Seq"] == 0 and dbc.decode_message(k)[1]["Position"] == 10.0
    img = can.Message(arbitration_id=dbc.message("ValveCommand").frame_id, is_extended_id=False,
                      data=dbc.encode("ValveCommand", {"ValveY": 1, "ValveY2": 0, "Direction": 1, "Phase": 1,
                                                       "CtrlState": 1, "Lockstep": 1, "ScanCounter": 41, "EdgeOffset": 0,
                                                       **port_signals(0)}))
    assert v.feed(img) == [img]
    name, values = dbc.decode_message(v.feed(enc)[0])
    assert name == "PlantKinematics" and values["Seq"] == 42 and values["EndRetracted"] == 1
    for cob, data in ((0x200, b"\x01"), (0x202, b"\x01"), (0x701, b"\x05"), (0x581, bytes(8)), (0x181, b"\x00")):
        assert v.feed(can.Message(arbitration_id=cob, data=data, is_extended_id=False)) == []


def test_a_recorded_lockstep_bench_decodes_with_the_shipped_lockstep_dbc(bus_cfg, tmp_path, capsys):
    """F5: every encoder TPDO1 of a lockstep recording has 8 bytes (the SYNC echo): cantools said
    "Wrong data size" for each with the realtime DBC.  Also F8 (the profile from the scenario
    file, the report's header naming it, the air line) and F4 (the EMCY count in the report)."""
    import subprocess
    import sys
    from dbc.canopen.export import DBC_PATH, LOCKSTEP_DBC_PATH
    log = tmp_path / "run.log"
    scen = tmp_path / "co.toml"
    scen.write_text('[bench]\nprofile = "canopen"\ncycles = 1\n')
    assert main(["bench", "--scenario", str(scen), "--log", str(log), "--channel", bus_cfg.channel,
                 "--port", str(bus_cfg.port)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("bench: canopen profile, lockstep clock")
    assert "\nair: " in out and " NL from the supply" in out
    assert "canopen: EMCY 0 frames, 0 errors" in out
    text = log.read_text()
    n = sum(1 for line in text.splitlines() if " 181#" in line)
    assert n > 1000
    run = [sys.executable, "-m", "cantools", "decode", "--single-line"]
    dec = subprocess.run(run + [LOCKSTEP_DBC_PATH], input=text, capture_output=True, text=True, timeout=60)
    assert dec.returncode == 0, dec.stderr
    assert "Wrong data size" not in dec.stdout
    enc = [line for line in dec.stdout.splitlines() if "encoder_TxPDO1_node1(" in line]
    assert len(enc) == n and "SYNC_counter_answered: " in enc[-1] and " mm" in enc[-1]
    assert sum("pressures_TxPDO2_node3(" in line for line in dec.stdout.splitlines()) > 10
    rt = subprocess.run(run + [DBC_PATH], input=text, capture_output=True, text=True, timeout=60)
    assert rt.stdout.count("Wrong data size") == n               # why the lockstep map is its own file
