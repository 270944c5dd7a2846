"""The bench's report: functions of the recorded frames (and the scenario they were recorded
for), nothing that starts, stops or waits.  :func:`analyse` makes the report of the frames alone;
:func:`bench_report` the whole report of a bench run, adding what only the processes know
(:class:`BenchRun`: their own statistics, which replace the wire's saturated counters, what the
controller learned, how the run ended)."""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import dbc
from dbc.face import ControllerState, ValvePhase, modulus, span

if TYPE_CHECKING:  # pragma: no cover
    from tools.bench import Scenario

__all__ = ["analyse", "bench_report", "BenchRun", "unwrap_counter", "simulated_times", "faults_not_fired",
           "APPROACH_SLACK", "DIRECTION_PERSISTS"]


@dataclass
class BenchRun:
    """What the bench knows of a run beside its recorded frames (:func:`bench_report`)."""
    outcome: str                                  #: how the watch ended: "completed", "timeout", ...
    t_end: float | None = None                    #: from the cycles' command to that end [s]
    events: list = field(default_factory=list)    #: what happened during the run, a line each
    killed: set = field(default_factory=set)      #: the nodes the scenario killed ("plant", "controller")
    nodes: dict = field(default_factory=dict)     #: each node's own statistics {"plant": .., "controller": ..}
    relay: dict | None = None                     #: the relay's statistics; None: no relay ran
    own: list = field(default_factory=list)       #: the frames the bench sent [(id, data)]
    malformed: dict = field(default_factory=dict)  #: the recorder's malformed datagrams, by reason
    coordinates: str = ""                         #: where the braking coordinates came from
    bus: str = ""                                 #: the bench's bus, described
    processes: dict = field(default_factory=dict)  #: {name: {"pid", "returncode", "alive"[, "stderr_tail"]}}


#: the keys of a node's statistics that the report keeps
_NODE_KEYS = ("stats", "network", "commands_refused", "uds", "state", "fault", "table")


def bench_report(frames: list, sc: Scenario, run: BenchRun) -> dict:
    """The report of a bench run: :func:`analyse` of the frames (against the flashed table's
    coordinates, where the controller ran one), its outcome judged (a stroke over the impact
    limit, a timed fault that never fired), the foreign frames, and what the processes reported."""
    from tools.recording import foreign_frames
    rep = analyse(frames, _as_flashed(sc))
    # a timed fault the scenario asked for that never came (its instant after the run's end:
    # lockstep runs faster than real time) is no clean run: the scenario did not happen as written.
    # What fired: the processes killed, the counters the relay froze
    fired = {f"kill_{who}_at" for who in run.killed} | (
        {"freeze_counter_at"} if (run.relay or {}).get("frozen") else set())
    unfired = faults_not_fired(sc.faults, fired, run.t_end)
    outcome = run.outcome
    if outcome == "completed" and not all(r["ok"] for r in rep["strokes"]):
        # every stroke arrived within the limit, yet one's hold let its piston leave its stop:
        # its own outcome (the same exit status)
        outcome = ("end not held" if all(r["ok"] or r["held"] is False and r["reached"] and
                                         (r["max_impact_m_s"] or 0.0) <= sc.max_impact for r in rep["strokes"])
                   else "impact limit exceeded")
    if outcome == "completed" and unfired:
        outcome = "fault not fired"
    rep["outcome"] = outcome
    rep["coordinates"] = run.coordinates
    rep["wire"]["bus"] = run.bus
    rep["wire"]["malformed_datagrams"] = sum(run.malformed.values())
    rep["wire"]["malformed_reasons"] = dict(run.malformed)
    rep["events"] = run.events + unfired + [f"fault on the wire: {d}" for d in sc.faults.describe()
                                            if not d.startswith("kill")]
    if run.relay is not None:
        rep["relay"] = run.relay
    rep["nodes"] = {n: {k: v for k, v in r.items() if k in _NODE_KEYS} for n, r in run.nodes.items() if r}
    rep["foreign_frames"] = foreign_frames(frames, run.own, sc.clock, run.nodes.get("plant"))
    ctl = run.nodes.get("controller") or {}
    _unsaturate_scan(rep["scan"], ctl.get("stats"))
    _learned_x1(rep["strokes"], ctl.get("learning"))
    rep["compensation"] = ctl.get("compensation")
    rep["learning"] = ctl.get("learning")
    rep["processes"] = run.processes
    rep["explanation"] = _explain(rep, sc)
    return rep


def _as_flashed(sc: Scenario) -> Scenario:
    """With a flashed table the controller brakes where the table says: report against that."""
    if not sc.flash_dir:
        return sc
    from firmware_sim.flash import FlashBanks
    t = FlashBanks(sc.flash_dir).table
    p = sc.cylinder
    try:
        c = t.lookup(p.L, p.m, p.pm)
    except (AttributeError, ValueError):   # no table, or outside its axes: the controller refuses
        return sc.replace(extend=(math.nan, math.nan), retract=(math.nan, math.nan))
    k = t.coord_counts[0]
    if t.program is not None:            # a table of programs: the controller runs its program
        return sc.replace(program=t.program, extend=c[:k], retract=c[k:])
    return sc.replace(extend=c[:k], retract=c[k:])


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


def simulated_times(frames, period: float) -> list[float]:
    """Lockstep: every frame's simulated time [s], from the valve frames' scan counters (each
    scan is one period; the counter unwrapped), interpolated between them by the wall clock."""
    import numpy as np
    fid = dbc.face.frame_id("ValveCommand")
    walls, counters = [], []
    for f in frames:
        if f.arbitration_id == fid and not f.is_error_frame:
            try:
                _, v = dbc.decode_message(f)
            except dbc.DecodeError:
                continue
            walls.append(f.timestamp)
            counters.append(v["ScanCounter"])
    if len(walls) < 2:
        return [f.timestamp - (frames[0].timestamp if frames else 0.0) for f in frames]
    sim = np.array(unwrap_counter(counters), dtype=float) * period
    return list(np.interp([f.timestamp for f in frames], np.array(walls), sim))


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

#: a stroke holds its end where, when the next stroke begins (or the run ends), its piston rests
#: within this of its stop [m] (what the air optimiser and the tables of programs call held:
#: tools.air.HELD_TRAVEL is this) ...
HELD_TRAVEL = 0.1e-3
#: ... judged where the hold has lasted this long after the arrival [s] (a piston that has just
#: arrived may still be coming back off its stop: the 0.07-0.7 mm bounce of a braking end before
#: the end, which the drive returns within tens of milliseconds)
HOLD_SEEN = 0.1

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


@dataclass(frozen=True)
class _Frames:
    """What every stroke of a report is read from: the frames that are in sequence and plausible,
    the time base, and the run's limits."""
    valves: list                    #: [(t, values)] of the ValveCommand frames
    kin: list                       #: ... PlantKinematics
    pstat: list                     #: ... PlantStatus
    tv: Callable                    #: a valve frame's index -> its time [s] (the scan grid in lockstep)
    lock: bool                      #: lockstep (else realtime: wall time)
    interval: float                 #: between two kinematics frames [s]
    max_impact: float               #: the limit a stroke's impacts are judged by [m/s]


@dataclass(frozen=True)
class _Stroke:
    """One stroke's window: valve frames i0..i1-1, towards the cap at ``cap`` [m]."""
    ext: bool
    x1: float
    x2: float
    cap: float
    i0: int
    i1: int
    status_before: int | None       #: the plant's impact count before the window


def _stroke_report(fr: _Frames, s: _Stroke) -> dict:
    """One stroke's row, from the frames of its window (valve frames i0..i1-1)."""
    valves = fr.valves
    wall0 = valves[s.i0][0]
    wall1 = valves[s.i1][0] if s.i1 < len(valves) else float("inf")
    ks = [(t, v) for t, v in fr.kin if wall0 <= t < wall1]
    sgn = 1.0 if s.ext else -1.0
    reb, arrive, back, approach = _travel(ks, s, sgn)
    impacts, vmax, first = _impacts(fr.pstat, wall0, wall1, s)
    first, vmax = _worst_impacts(first, vmax, arrive, approach, APPROACH_SLACK * max(1.0, fr.interval / 1e-3))
    row = {"direction": "extend" if s.ext else "retract", "x1_mm": s.x1 * 1e3, "x2_mm": s.x2 * 1e3,
           "reached": arrive is not None, "impact_velocity_m_s": first, "max_impact_m_s": vmax,
           "impacts": impacts, "rebound_mm": reb * 1e3,
           "travel_back_mm": back * 1e3 if arrive is not None else None,
           "end_off_stop_mm": None, "held": None,
           "stroke_time_s": None, "braking_start_time_s": None, "braking_start_position_mm": None,
           "switching_error_mm": None, "reaction_latency_ms": None}
    if arrive is not None:
        if fr.lock:
            j = next((k for k in range(s.i0, len(valves)) if valves[k][0] >= arrive[0]), len(valves) - 1)
            row["stroke_time_s"] = fr.tv(j) - fr.tv(s.i0)
        else:
            row["stroke_time_s"] = arrive[0] - wall0
    _braking(row, fr, s, ks, sgn)
    if arrive is not None and ks and _elapsed(fr, s.i0, arrive[0], ks[-1][0]) >= HOLD_SEEN:
        off = sgn * (s.cap - ks[-1][1]["Position"] * 1e-3)
        off = off if off > 0.0 else 0.0
        row["end_off_stop_mm"], row["held"] = off * 1e3, off <= HELD_TRAVEL + _position_resolution()
    why = None
    if arrive is None:
        why = "did not arrive at its end cap"
    elif vmax is not None and vmax > fr.max_impact:
        why = (f"hit the cap at {vmax:.3f} m/s, above the limit of {fr.max_impact:g} m/s"
               + (f" (it turned back {reb * 1e3:.1f} mm before it arrived)" if reb > 1e-3 else "")
               + (f" ({impacts} impacts)" if impacts > 1 else ""))
    elif row["held"] is False:
        why = (f"did not hold its end: {row['end_off_stop_mm']:.2f} mm off its stop "
               f"{'when the next stroke began' if s.i1 < len(valves) else 'when the run ended'} "
               f"(more than {HELD_TRAVEL * 1e3:g} mm; it went back up to {back * 1e3:.2f} mm during the hold)")
    row["ok"] = why is None
    row["failure"] = why
    return row


def _elapsed(fr: _Frames, i0: int, wall_a: float, wall_b: float) -> float:
    """The time from the frame received at ``wall_a`` to the one at ``wall_b`` (the wall clock of
    the recording, from valve frame ``i0`` on) [s]: in lockstep the simulated time between the
    scans of the valve frames then (lockstep runs faster than real time: 2.5 times here, and a
    300 ms dwell was 120 ms of wall time), in realtime the wall time."""
    if not fr.lock:
        return wall_b - wall_a
    valves = fr.valves
    a = next((k for k in range(i0, len(valves)) if valves[k][0] >= wall_a), len(valves) - 1)
    b = next((k for k in range(len(valves) - 1, a - 1, -1) if valves[k][0] <= wall_b), a)
    return fr.tv(b) - fr.tv(a)


def _position_resolution() -> float:
    """The resolution of PlantKinematics' Position [m] (the DBC's scale of it, in mm)."""
    return dbc.message("PlantKinematics").get_signal_by_name("Position").scale * 1e-3


def _travel(ks: list, s: _Stroke, sgn: float):
    """(rebound, arrival, travel back, approach speeds) of a stroke's kinematics frames ``ks``:
    before the arrival the largest reverse travel [m]; the arrival (t, values) or None; after it
    the travel back from the cap [m]; and, from the same frames, the speed with which the piston
    came to either cap each time: the last position frame before a switch closes (a cross-check
    of the plant's impact reports, which carry no counter of their own and can be forged or lost)."""
    own = (lambda v: v["EndExtended"]) if s.ext else (lambda v: v["EndRetracted"])
    reb, run, arrive, back = 0.0, None, None, 0.0
    approach = []
    prev_v = None
    prev_at = None
    fwd = False     # the piston has moved the stroke's way (before, it may still carry the last one's bounce)
    for t, v in ks:
        x = v["Position"] * 1e-3
        at = bool(v["EndExtended"] or v["EndRetracted"])
        if at and prev_at is False and prev_v is not None:
            approach.append(abs(prev_v["Velocity"]))
        prev_v, prev_at = v, at
        if arrive is None:
            u = sgn * x
            # as the simulator counts it (plant._track.stroke_track): the travel back before the
            # arrival from where the piston first moves the stroke's way
            run = u if run is None or not fwd else max(run, u)
            fwd = fwd or sgn * v["Velocity"] >= 0.0
            reb = max(reb, run - u)
            if own(v):
                arrive = (t, v)
        else:
            back = max(back, sgn * (s.cap - x))
    return reb, arrive, back, approach


def _impacts(pstat: list, wall0: float, wall1: float, s: _Stroke):
    """(count, fastest, first on the stroke's own cap) of the impacts on either stop in the
    window, from the plant's status frames (count deltas modulo the counter)."""
    prev = s.status_before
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
        if first is None and v["ImpactStop"] == (2 if s.ext else 1):
            first = vi
    return impacts, vmax, first


def _worst_impacts(first, vmax, arrive, approach: list, slack: float):
    """(arrival impact, largest impact) [m/s] as the report believes them: the plant's reports
    held against the approach speeds the position frames show."""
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
    return first, vmax


def _braking(row: dict, fr: _Frames, s: _Stroke, ks: list, sgn: float) -> None:
    """The braking start of a stroke's row: when and where, its switching error, the reaction
    latency (from the first kinematics frame past x1 to the braking frame)."""
    valves = fr.valves
    brake = next((k for k in range(s.i0, s.i1) if valves[k][1]["Phase"] == ValvePhase.BRAKING), None)
    if brake is None:
        return
    # a timestamped edge switches the valve EdgeOffset after its frame
    edge = valves[brake][1].get("EdgeOffset", 0) * 1e-6
    row["braking_start_time_s"] = fr.tv(brake) - fr.tv(s.i0) + edge
    seen = [(t, v) for t, v in ks if t <= valves[brake][0]]
    if seen:
        xb = seen[-1][1]["Position"] * 1e-3 + seen[-1][1]["Velocity"] * edge
        row["braking_start_position_mm"] = xb * 1e3
        row["switching_error_mm"] = (xb - s.x1) * 1e3 * sgn
        first_past = next((t for t, v in ks if sgn * (v["Position"] * 1e-3 - s.x1) >= 0), None)
        if first_past is not None:
            row["reaction_latency_ms"] = (valves[brake][0] - first_past) * 1e3


def _sequenced(dec, name, field, mod, clock, contested: dict | None = None):
    """[(t, values)] of the frames of ``name`` that are in their counter's sequence: the
    sender's own.  A counter that two frames of other content carry (someone raced the sender
    with its next counter) is contested: neither frame is known to be the sender's, and neither
    is used (the race used to take the first, so a spoofer that won it became the controller:
    136 strokes of a one-cycle run).  How many frames that left out goes to ``contested[name]``."""
    from tools.recording import in_sequence, sequence_window
    seq = [(t, v, tuple(sorted(v.items()))) for t, n, v in dec if n == name]
    keep, n = [], 0
    for i, verdict in in_sequence(seq, field, mod, sequence_window(clock, mod)):
        if verdict in (None, "counter jump"):
            keep.append(i)
        elif verdict == "same counter, other content":
            c = int(seq[i][1][field])
            while keep and int(seq[keep[-1]][1][field]) == c:   # the one taken first, too
                keep.pop()
                n += 1
            n += 1
    if contested is not None and n:
        contested[name] = contested.get(name, 0) + n
    return [(seq[i][0], seq[i][1]) for i in keep]


#: what a kinematics frame may say beyond its neighbours: a piston moves continuously, at most
#: the faster neighbour's speed plus KIN_SPEED_SLACK [m/s] between two frames, plus
#: KIN_POSITION_SLACK [m] (the wire's resolution and more)
KIN_SPEED_SLACK = 0.5
KIN_POSITION_SLACK = 1e-4
#: a velocity that differs from both neighbours' and from the travel between them by more than
#: this [m/s] plus half as much again as the fastest of them is not the piston's
KIN_VELOCITY_SLACK = 0.1
#: an impact report faster than any velocity frame of the IMPACT_LOOKBACK seconds before it by
#: more than IMPACT_SLACK [m/s] is not the plant's
IMPACT_SLACK = 0.1
IMPACT_LOOKBACK = 0.2
#: an end switch closes within 0.01 mm of its stop and a touch holds it END_SWITCH_HOLD [s]
#: (plant.node's, not imported: that loads the simulator); one closed further from its cap than
#: END_FLAG_SLACK [m] plus the travel of that hold is not the plant's
END_SWITCH_HOLD = 0.01
END_FLAG_SLACK = 2e-3


def _kin_step(ta, a, tb, b, interval) -> float:
    """The time between two kinematics frames [s]: their alive counters apart times the frame
    interval, or the recording's clock between them if longer (a realtime plant that falls behind
    sends one frame for the longer step: 4.4 ms of travel under Seq + 1 was seen on a loaded
    machine)."""
    n = ((int(b["Seq"]) - int(a["Seq"])) % modulus("PlantKinematics", "Seq")) or 1
    return max(n * interval, abs(tb - ta))


def _jump_ok(ta, a, tb, b, interval) -> bool:
    """Kinematics frame b can follow a: no faster than the faster of them plus the slack, over
    the time between them and one more frame interval (the recording's clock jitters)."""
    vmax = max(abs(a["Velocity"]), abs(b["Velocity"])) + KIN_SPEED_SLACK
    dt = _kin_step(ta, a, tb, b, interval) + interval
    return abs(b["Position"] - a["Position"]) * 1e-3 <= vmax * dt + KIN_POSITION_SLACK


def _implausible_kinematics(kin, length, interval, ends=None):
    """(kept, dropped): kinematics frames whose position lies outside the cylinder [0, L], that
    jump away from both neighbours faster than the piston moves, whose velocity both
    neighbours and the travel between them contradict (a flipped bit: "turned back 10485.4 mm"
    on a 400 mm stroke), or whose end switch the position contradicts (:func:`_implausible_end_flags`;
    ``ends``: the stops (x_start, x_end) [m], by default 0 and L).  dropped: [(t, what)]."""
    dropped, inside = [], []
    for t, v in kin:
        x = v["Position"] * 1e-3
        if not -KIN_POSITION_SLACK <= x <= length + KIN_POSITION_SLACK:
            dropped.append((t, f"position {v['Position']:.2f} mm, outside the cylinder's 0..{length * 1e3:g} mm"))
        else:
            inside.append((t, v))
    kept = []
    n = len(inside)
    for i, (t, v) in enumerate(inside):
        a = inside[i - 1] if i > 0 else None
        b = inside[i + 1] if i + 1 < n else None
        if (a is not None or b is not None) and not ((a is not None and _jump_ok(*a, t, v, interval))
                                                     or (b is not None and _jump_ok(t, v, *b, interval))):
            near = ", ".join(f"{w[1]['Position']:.2f}" for w in (a, b) if w is not None)
            dropped.append((t, f"position {v['Position']:.2f} mm, a jump from its neighbours' {near} mm"))
            continue
        if a is not None and b is not None:
            (ta, va), (tb, vb) = a, b
            c = (vb["Position"] - va["Position"]) * 1e-3 / _kin_step(ta, va, tb, vb, interval)
            lim = KIN_VELOCITY_SLACK + 1.5 * max(abs(va["Velocity"]), abs(vb["Velocity"]), abs(c))
            w = v["Velocity"]
            if min(abs(w - va["Velocity"]), abs(w - vb["Velocity"]), abs(w - c)) > lim:
                dropped.append((t, f"velocity {w:.4f} m/s between {va['Velocity']:.4f} and {vb['Velocity']:.4f} m/s"))
                continue
        kept.append((t, v))
    kept, de = _implausible_end_flags(kept, ends if ends is not None else (0.0, length), interval)
    return kept, sorted(dropped + de, key=lambda d: d[0])


def _implausible_end_flags(kin, ends, interval):
    """(kept, dropped): kinematics frames with an end switch closed where the piston cannot be at
    that cap: further from it than END_FLAG_SLACK plus the travel of a touch's hold at the
    fastest of the frame's and its neighbours' speeds, or closed for one frame with both
    neighbours open where a touch would still be held in the next frame (a flipped
    bit at 110 mm of a 200 mm stroke used to be its arrival: 0.201 s, 0.48 m/s, "turned back
    79 mm").  dropped: [(t, what)]."""
    kept, dropped = [], []
    n = len(kin)
    for i, (t, v) in enumerate(kin):
        a = kin[i - 1] if i > 0 else None
        b = kin[i + 1] if i + 1 < n else None
        speed = max(abs(w["Velocity"]) for _, w in [(t, v)] + [w for w in (a, b) if w is not None])
        reach = END_FLAG_SLACK + speed * (END_SWITCH_HOLD + interval)
        x = v["Position"] * 1e-3
        what = None
        for flag, cap, name in (("EndRetracted", ends[0], "retracted"), ("EndExtended", ends[1], "extended")):
            if not v[flag]:
                continue
            if abs(x - cap) > reach:
                what = (f"{flag} closed at {v['Position']:.2f} mm, {abs(x - cap) * 1e3:.1f} mm from the {name} "
                        f"cap at {cap * 1e3:g} mm")
            elif (a is not None and b is not None and not a[1][flag] and not b[1][flag]
                  and _kin_step(*a, t, v, interval) + interval <= END_SWITCH_HOLD):
                # the plant forgets a touch after a frame only once it is END_SWITCH_HOLD old: one
                # since the frame before is in the next frame too (one interval of jitter allowed)
                what = (f"{flag} closed for one frame at {v['Position']:.2f} mm, open in both neighbours "
                        f"(a touch holds it {END_SWITCH_HOLD * 1e3:g} ms)")
            if what:
                break
        if what:
            dropped.append((t, what))
        else:
            kept.append((t, v))
    return kept, dropped


def _implausible_valves(valves, period):
    """(kept, dropped): ValveCommand frames the controller cannot have sent: an EdgeOffset not
    below the scan period (the DBC: an edge lies between two scans; a flipped bit of 32768 us
    put the braking start past the cap), or a phase that disagrees with both neighbours of its
    direction and is no step of a stroke's acceleration -> braking -> positioning (one braking
    frame early in a stroke gave a braking start at 60 mm, a switching error of -120 mm and a
    reaction latency of -50 ms).  dropped: [(t, what)]."""
    kept, dropped = [], []
    n = len(valves)
    for i, (t, v) in enumerate(valves):
        edge = v.get("EdgeOffset", 0) * 1e-6
        if edge >= period - 1e-9:
            dropped.append((t, f"edge offset {v['EdgeOffset']} us, not below the scan period of "
                               f"{period * 1e6:g} us"))
            continue
        if 0 < i < n - 1:
            a, b = valves[i - 1][1], valves[i + 1][1]
            p = v["Phase"]
            if (a["Direction"] == v["Direction"] == b["Direction"] and p != a["Phase"] and p != b["Phase"]
                    and not a["Phase"] < p < b["Phase"]):
                dropped.append((t, f"phase {ValvePhase(p).name} for one scan between "
                                   f"{ValvePhase(a['Phase']).name} and {ValvePhase(b['Phase']).name}"))
                continue
        kept.append((t, v))
    return kept, dropped


def _implausible_status(pstat, kin):
    """(kept, dropped): PlantStatus frames whose impact count is a blip (both neighbours agree
    on another), or that report a new impact faster than any velocity frame of the
    IMPACT_LOOKBACK seconds before it shows."""
    mod = modulus("PlantStatus", "ImpactCount")
    kept, dropped = [], []
    prev = None
    n = len(pstat)
    for i, (t, v) in enumerate(pstat):
        c = v["ImpactCount"]
        if 0 < i < n - 1 and pstat[i - 1][1]["ImpactCount"] == pstat[i + 1][1]["ImpactCount"] != c:
            dropped.append((t, f"impact count {c} between two of {pstat[i - 1][1]['ImpactCount']}"))
            continue
        if prev is not None and (c - prev) % mod:
            seen = [abs(w["Velocity"]) for tk, w in kin if t - IMPACT_LOOKBACK <= tk <= t]
            if seen and v["ImpactVelocity"] > max(seen) + IMPACT_SLACK:
                dropped.append((t, f"an impact at {v['ImpactVelocity']:.4f} m/s where the piston moved at most "
                                   f"{max(seen):.4f} m/s"))
                continue
        prev = c
        kept.append((t, v))
    return kept, dropped


def _implausible_air(air):
    """(kept, dropped): PlantAir frames whose running totals do not lie between their
    neighbours' (they only grow, modulo their wrap)."""
    kept, dropped = [], []
    n = len(air)
    for i, (t, v) in enumerate(air):
        if 0 < i < n - 1:
            a, b = air[i - 1][1], air[i + 1][1]
            bad = [k for k in ("SupplyAir", "VentedAir")
                   if (v[k] - a[k]) % _AIR_WRAP > (b[k] - a[k]) % _AIR_WRAP + 1e-9]
            if bad:
                k = bad[0]
                dropped.append((t, f"{k} {v[k]:.7f} kg, not between its neighbours' {a[k]:.7f} and {b[k]:.7f} kg"))
                continue
        kept.append((t, v))
    return kept, dropped


def _implausible(valves, kin, pstat, air, cap, interval, period):
    """The frames a report may use, and what was dropped: {message: [(t, what)]}."""
    valves, dv = _implausible_valves(valves, period)
    kin, dk = _implausible_kinematics(kin, cap.L, interval, (cap.x_start, cap.x_end))
    pstat, ds = _implausible_status(pstat, kin)
    air, da = _implausible_air(air)
    return valves, kin, pstat, air, {k: d for k, d in (("ValveCommand", dv), ("PlantKinematics", dk),
                                                       ("PlantStatus", ds), ("PlantAir", da)) if d}


#: the PlantAir signals wrap (at 2**32 steps of 1e-7 kg)
_AIR_WRAP = span("PlantAir", "SupplyAir")


def _air_of_window(air, wall0, wall1, params, last: bool = False, end: float | None = None) -> dict:
    """Supply air over a stroke's window, from the plant's PlantAir frames: from the first frame
    in it to the first frame of the next window (the plant sends one at once when a valve frame
    begins a stroke, with the totals of that instant: then the window's air exactly, to the
    frame's resolution; from a plant that does not, up to one frame cycle, 10 ms, is off at each
    end); ``end``, the supply total at the window's end where it is known otherwise (the last
    stroke's in lockstep: :func:`_last_air_end`); else with ``last`` to the last frame of the run."""
    inside = [v for t, v in air if wall0 <= t < wall1]
    if end is None:
        after = None if last else next((v for t, v in air if t >= wall1), None)
        stop = after if after is not None else (inside[-1] if inside else None)
        if not inside or stop is None or (after is None and len(inside) < 2):
            return {"air_supply_kg": None, "air_supply_nl": None}
        end = stop["SupplyAir"]
    elif not inside:
        return {"air_supply_kg": None, "air_supply_nl": None}
    kg = (end - inside[0]["SupplyAir"]) % _AIR_WRAP
    rho = 100e3 / (params.R * 293.15)            # ISO 8778 normal conditions
    return {"air_supply_kg": round(kg, 7), "air_supply_nl": round(kg / rho * 1e3, 3)}


def analyse(frames: list, sc: Scenario) -> dict:
    """Everything the report says, from the recorded frames alone."""
    dec, malformed, unknown = _decode_all(frames)
    T = sc.period
    lock = sc.clock == "lockstep"
    # the controller's and the plant's own sequences: a foreign frame (listed by
    # tools.recording.foreign_frames) must not open a stroke or move the piston in the report
    contested: dict = {}
    valves = _sequenced(dec, "ValveCommand", "ScanCounter", modulus("ValveCommand", "ScanCounter"), sc.clock,
                        contested)
    kin = _sequenced(dec, "PlantKinematics", "Seq", modulus("PlantKinematics", "Seq"), sc.clock, contested)
    status = [(t, v) for t, n, v in dec if n == "ControllerStatus"]
    pstat = [(t, v) for t, n, v in dec if n == "PlantStatus"]
    air = [(t, v) for t, n, v in dec if n == "PlantAir"]
    cap = sc.cylinder
    interval = sc.period if lock else (dbc.face.cycle_time("PlantKinematics") or 1e-3)
    # a value the plant cannot have (a corrupted frame) never becomes a figure: dropped, counted
    # (the wire's own figures, below, are of every valve frame in sequence, kept or not)
    wire_valves = valves
    valves, kin, pstat, air, implausible = _implausible(valves, kin, pstat, air, cap, interval, T)
    t_first = frames[0].timestamp if frames else 0.0
    fr = _Frames(valves, kin, pstat, _time_base(valves, lock, T, t_first), lock, interval, sc.max_impact)
    out = _strokes(fr, air, sc)
    # lockstep runs on simulated time (the scan counters), realtime on the wall clock: one key each
    wire = {**_wire_figures(frames, wire_valves, sc),
            "malformed": malformed, "unknown": unknown,
            "plant_reported_malformed": pstat[-1][1]["MalformedCount"] if pstat else None,
            # frames left out: a counter two contents claim; values the plant cannot have
            "contested_frames": contested,
            "implausible_frames": {k: len(d) for k, d in implausible.items()},
            "implausible_examples": [{"t_s": round(t - t_first, 4), "message": k, "what": w}
                                     for k, d in implausible.items() for t, w in d[:3]]}
    nl = [r["air_supply_nl"] for r in out]
    kg = [r["air_supply_kg"] for r in out]
    whole = len(nl) == 2 * sc.cycles and None not in nl
    air_bill = {"air_supply_nl": round(sum(nl), 3) if nl and None not in nl else None,
                "air_supply_nl_per_cycle": round(sum(nl) / sc.cycles, 3) if whole else None,
                "air_supply_kg_per_cycle": round(sum(kg) / sc.cycles, 7) if whole else None,
                # each cycle's own (extend + retract), the PlantAir frames' resolution
                "cycle_air_supply_kg": [round(kg[2 * i] + kg[2 * i + 1], 7) for i in range(sc.cycles)]
                if whole else None}
    return {"clock": sc.clock, "scan_period_ms": T * 1e3, "cycles": sc.cycles, "strokes": out,
            "air": air_bill, "scan": _scan_figures(status, wire_valves), "wire": wire}


def _time_base(valves: list, lock: bool, period: float, t_first: float) -> Callable:
    """A valve frame's index -> its time [s]: the scan grid in lockstep (what the plant
    simulated), wall time from the first frame in realtime."""
    scan_no = unwrap_counter([v["ScanCounter"] for _, v in valves])
    if lock and valves:
        def tv(i):
            return scan_no[i] * period
    else:
        def tv(i):
            return valves[i][0] - t_first
    return tv


def _strokes(fr: _Frames, air: list, sc: Scenario) -> list:
    """A row per stroke (:func:`_stroke_report`), with its supply air; a stroke beyond those the
    bench commanded is reported, not judged, unless it hit hard."""
    valves, cap = fr.valves, sc.cylinder
    windows = _stroke_windows(valves)
    out = []
    for n, (d, i0) in enumerate(windows):
        i1 = windows[n + 1][1] if n + 1 < len(windows) else len(valves)
        ext = d == 1
        x1, x2 = sc.braking_coordinates("extend" if ext else "retract", first=n == 0)
        before = [v["ImpactCount"] for t, v in fr.pstat if t < valves[i0][0]]
        stroke = _Stroke(ext, x1, x2, cap.x_end if ext else cap.x_start, i0, i1, before[-1] if before else None)
        out.append(_stroke_report(fr, stroke))
        last = i1 >= len(valves)
        end = _last_air_end(fr, air, stroke, sc.settle) if last else None
        out[-1].update(_air_of_window(air, valves[i0][0], valves[i1][0] if not last else math.inf, cap,
                                      last=last, end=end))
        out[-1]["commanded"] = n < 2 * sc.cycles
        if not out[-1]["commanded"] and not out[-1]["reached"]:
            # a stroke the bench did not command (someone else's command: see foreign_frames),
            # cut short when the run ended: reported, not judged; one that hit hard still fails
            out[-1]["ok"], out[-1]["failure"] = True, None
    return out


def _last_air_end(fr: _Frames, air: list, s: _Stroke, settle: float) -> float | None:
    """In lockstep, the supply total [kg] the bench's settle after the last stroke's arrival, or
    None (realtime, a stroke that did not arrive, a run that ended sooner): then its air is to the
    end of the run.  The run goes on for the settle after the arrival, and longer by as many
    scans as the bench's stop takes, which differ run to run: to the end of the run, the last
    stroke's air differed between two lockstep runs by up to 8e-7 kg (the chamber filling).
    The settle is counted in the plant's steps (the kinematics frames' Seq, one a step; a frame
    answered again keeps its Seq) from its arrival frame, and the total interpolated between the
    two PlantAir frames about that step.  A plant sends a step's other frames before its
    kinematics (DBC and CANopen alike: the kinematics, the encoder's TPDO, is what the controller
    waits for), so a PlantAir frame is of the step of the next kinematics frame.  A valve frame's
    wall time is not when the plant got to its scan (it may lag the controller by several), and
    the PlantAir frames' 10 ms grid lies where the run's first command fell, not where the
    stroke began."""
    if not fr.lock:
        return None
    wall0 = fr.valves[s.i0][0]
    ks = [(t, v) for t, v in fr.kin if t >= wall0]
    arrive = _travel(ks, s, 1.0 if s.ext else -1.0)[1]
    if arrive is None:
        return None
    steps = unwrap_counter([v["Seq"] for _, v in ks], bits=modulus("PlantKinematics", "Seq").bit_length() - 1)
    times = [t for t, _ in ks]
    want = steps[next(i for i, (_, v) in enumerate(ks) if v is arrive[1])] + settle / fr.interval
    points = []                 # (the plant's step, the supply total) of each PlantAir frame in the window
    for t, v in air:
        if t < wall0:
            continue
        j = bisect.bisect_left(times, t)
        if j == len(times):
            break               # no kinematics frame after it: its step is not known
        points.append((steps[j], v["SupplyAir"]))
    for (n0, m0), (n1, m1) in zip(points, points[1:]):
        if n0 <= want <= n1 and n1 > n0:
            return m0 + ((m1 - m0) % _AIR_WRAP) * (want - n0) / (n1 - n0)
    return None


def _scan_figures(status: list, wire_valves: list) -> dict:
    """Scan statistics, from the controller's status frames and the valve frames' arrival."""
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
    if len(wire_valves) > 1:
        gaps = sorted(wire_valves[i + 1][0] - wire_valves[i][0] for i in range(len(wire_valves) - 1))
        scan["valve_interval_ms"] = {"p50": gaps[len(gaps) // 2] * 1e3, "p99": gaps[int(len(gaps) * 0.99)] * 1e3,
                                     "max": gaps[-1] * 1e3}
    return scan


def _wire_figures(frames: list, wire_valves: list, sc: Scenario) -> dict:
    """The wire: frames, duration (simulated in lockstep, wall in realtime), bus load, the valve
    frames missing, repeated and late."""
    T = sc.period
    lock = sc.clock == "lockstep"
    dur = (frames[-1].timestamp - frames[0].timestamp) if len(frames) > 1 else 0.0
    bits = sum(dbc.frame_bits_worst_case(len(f.data), f.is_extended_id) for f in frames if len(f.data) <= 8)
    counters = [v["ScanCounter"] for _, v in wire_valves]
    if lock and len(wire_valves) > 1:
        # lockstep runs faster than real time: the load a real bus would carry is per simulated second
        wire_scans = unwrap_counter(counters)
        dur = (wire_scans[-1] - wire_scans[0]) * T
    mod = modulus("ValveCommand", "ScanCounter")
    missing = sum(max(0, ((b - a) % mod) - 1) for a, b in zip(counters, counters[1:]) if (b - a) % mod < mod // 2)
    repeated = sum(1 for a, b in zip(counters, counters[1:]) if a == b)
    late = 0
    if not lock and len(wire_valves) > 1:
        late = sum(1 for i in range(len(wire_valves) - 1) if wire_valves[i + 1][0] - wire_valves[i][0] > 1.5 * T)
    return {"frames": len(frames), "duration_simulated_s": dur if lock else None,
            "duration_wall_s": None if lock else dur, "bitrate_bit_s": sc.bitrate,
            "bus_load_percent": 100.0 * (bits / dur / sc.bitrate) if dur > 0 else 0.0,
            "valve_frames_missing": missing, "valve_frames_repeated": repeated, "valve_frames_late": late}


def _learned_x1(strokes: list, learning: dict | None) -> None:
    """With learning the controller brakes at the table's x1 plus what it learned: each stroke
    shows the x1 it used (``x1_table_mm`` the table's) and its switching error against that."""
    for s in strokes:
        s.setdefault("x1_table_mm", s["x1_mm"])
        s.setdefault("x1_clamped", None)     # why the learned start was held (Learner.bounds), if it was
    if not learning:
        return
    hist = {d: [h for h in learning["history"] if h["direction"] == d] for d in ("extend", "retract")}
    for s in strokes:
        queue = hist[s["direction"]]
        if not queue or not s.get("commanded", True):
            continue
        h = queue.pop(0)
        sgn = 1.0 if s["direction"] == "extend" else -1.0
        # the start the controller used (held inside the stroke where the record asked more)
        used = h.get("x1_mm")
        s["x1_mm"] = used if used is not None else s["x1_table_mm"] + sgn * h["correction_mm"]
        s["x1_clamped"] = h.get("clamped")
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


def faults_not_fired(faults, fired: set, t_end: float | None) -> list[str]:
    """What a run must say of the scenario's timed faults (``Faults.TIMED``: the kills, the
    counter freeze) that never came: [one line per fault].  ``fired``: the fields of those that
    happened (a process killed, frames frozen by the relay); any other with an instant fell after
    the run's end (lockstep runs faster than real time)."""
    out = []
    for name, what in type(faults).TIMED.items():
        at = getattr(faults, name)
        if at is not None and name not in fired:
            out.append(f"the scenario's {what} at {at:g} s did not fire: "
                       + (f"the run ended at {t_end:.3f} s" if t_end is not None else "the run never got going"))
    return out


def _explain(rep: dict, sc: Scenario) -> str:
    text = _explain_outcome(rep, sc)
    w = rep.get("wire") or {}
    bad = w.get("implausible_frames") or {}
    if bad:
        ex = (w.get("implausible_examples") or [{}])[0]
        who = " and ".join(n for n, own in (("the controller", "ValveCommand" in bad),
                                             ("the plant", set(bad) - {"ValveCommand"})) if own)
        text += (f"; {sum(bad.values())} frame(s) held values {who} cannot have ("
                 + ", ".join(f"{n} {k}" for k, n in sorted(bad.items()))
                 + (f"; the first: {ex['message']} {ex['what']}" if ex else "") + "): dropped, no figure uses them")
    if rep.get("outcome") != "fault not fired":
        text += "".join(f"; {e}" for e in rep.get("events", []) if "did not fire" in e)
    raced = w.get("contested_frames") or {}
    if raced:
        text += (f"; {sum(raced.values())} frame(s) shared their counter with a frame of other content ("
                 + ", ".join(f"{n} {k}" for k, n in sorted(raced.items()))
                 + "; a race for the counter, or a corrupted one): neither was used")
    ff = rep.get("foreign_frames") or {}
    if ff.get("count"):
        kinds = ", ".join(f"{n} {k}" for k, n in sorted(ff["by_kind"].items()))
        text += f"; foreign frames on the bus: {kinds}"
    return text


def _explain_outcome(rep: dict, sc: Scenario) -> str:
    text = _outcome_text(rep, sc)
    plant = (rep.get("processes") or {}).get("plant") or {}
    if plant.get("stderr_tail") and rep["outcome"] not in ("completed", "impact limit exceeded", "end not held"):
        # a plant that failed by itself (an FMU's doStep, say): its own last word names the cause
        text += f"; the plant node failed (exit status {plant.get('returncode')}): {plant['stderr_tail'][-1]}"
    return text


def _outcome_text(rep: dict, sc: Scenario) -> str:
    o = rep["outcome"]
    scan = rep.get("scan", {})
    if o == "completed":
        return (f"{len(rep['strokes'])} strokes arrived, every impact at most "
                f"{max(r['max_impact_m_s'] or 0.0 for r in rep['strokes']):.3f} m/s "
                f"(limit {sc.max_impact:g} m/s)")
    if o == "fault not fired":
        return (f"{len(rep['strokes'])} strokes arrived, but not as the scenario said: "
                + "; ".join(e for e in rep.get("events", []) if "did not fire" in e)
                + (" (lockstep runs faster than real time: give the fault an earlier instant)"
                   if sc.clock == "lockstep" else ""))
    if o in ("impact limit exceeded", "end not held"):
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
        note = ((rep.get("nodes") or {}).get("controller") or {}).get("table")
        if name == "OUT_OF_TABLE" and isinstance(note, str) and note:
            meaning = note          # the controller's own words: which rule the table broke
        return f"the controller refused to start the cycles ({name}: {meaning})"
    if o == "controller process ended":
        return "the controller process ended before the cycles were done" + (
            " (killed by the scenario)" if sc.faults.kill_controller_at is not None else "")
    if o == "plant process ended":
        return "the plant process ended before the cycles were done"
    if o == "timeout":
        return f"the cycles did not complete within {sc.timeout:g} s"
    return o
