"""The controller's own program against the plant's own model, scan by scan, in one process.

What a lockstep bench run does without the bus and the processes: every scan the plant's
kinematics frame is encoded and decoded with the DBC (so the controller sees the wire's
resolution), the controller's :class:`~firmware_sim.program.ControlProgram` (with its dead-time
compensation and its :class:`~firmware_sim.learning.Learner`) decides, and the plant's
:class:`~plant.node.PlantModel` runs one scan period with the valve frame's solenoids and its
timestamped edge (quantised to the DBC's microseconds).  It exists for what needs hundreds of
strokes on dozens of plants (``benchmarks/bench_learning.py``, the learning tests); the bench
(``tools.bench``) runs the same objects as two processes on a CAN bus, and
``tests/test_learning.py`` holds the two together.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from dbc import decode, encode
from dbc.face import edge_microseconds, saturate, wrap
from dbc.errors import ParameterError
from firmware_sim.compensation import Compensation
from firmware_sim.learning import LearnConfig, Learner
from firmware_sim.node import solenoids
from firmware_sim.program import ControlProgram, Coordinates, Direction, InputImage
from plant.model import V as _V, X as _X
from plant.node import PlantModel
from plant.params import CylinderParams

__all__ = ["StrokeRecord", "ClosedLoop", "edge_on_wire"]


def edge_on_wire(edge: float, period: float) -> float:
    """The edge as the plant receives it: whole microseconds, within the scan period [s]."""
    return edge_microseconds(edge, period) * 1e-6


@dataclass
class StrokeRecord:
    """One stroke as the plant saw it (impacts) and as the controller measured it."""

    direction: str
    correction_mm: float              #: the learner's x1 shift used for it (0 without learning)
    x1_mm: float
    x2_mm: float
    arrival_m_s: float                #: the plant's first impact on the stroke's own cap (nan: none)
    max_impact_m_s: float             #: the largest impact on either cap until the next stroke
    impacts: int
    measured_m_s: float = math.nan    #: what the controller measured (nan without learning)
    turned_back: bool = False
    reached: bool = False


@dataclass
class ClosedLoop:
    """A controller (coordinates, scan, compensation, learner) and a plant, ready to run cycles.

    ``plant`` is the cylinder as it is; the controller knows only ``coordinates`` (the table's
    for its nominal cylinder), ``compensation`` (None: switch at the scan) and ``learn`` (None:
    open loop)."""

    plant: CylinderParams
    coordinates: Coordinates
    period: float = 1e-3
    dwell: float = 0.3
    compensation: Compensation | None = None
    learn: LearnConfig | None = None
    learned: dict | None = None       #: a learner's states to start from
    h: float = 1e-4
    strokes: list = field(default_factory=list)

    def __post_init__(self):
        self.plant.validate()
        self.coordinates.validate()
        if not (math.isfinite(self.period) and 1e-4 - 1e-12 <= self.period <= 0.1):
            raise ParameterError(f"scan period must be within 0.1..100 ms, got {self.period!r} s")
        self.model = PlantModel(self.plant, h=self.h, direction="extend")
        self.valve_type = int(self.plant.valve)
        self.learner = None
        if self.learn is not None:
            self.learner = Learner(self.learn, self.plant.x_start, self.plant.x_end, states=self.learned,
                                   seq_interval=self.period)
        self.program = ControlProgram(self.coordinates, dwell_scans=int(round(self.dwell / self.period)),
                                      compensation=self.compensation, period=self.period, learner=self.learner,
                                      rescue=self.compensation is not None or self.learner is not None)
        self.k = 0

    def _image(self) -> InputImage:
        m, y = self.model, self.model.y
        lo, hi = m.end_switches()
        sig, _ = saturate("PlantKinematics", {"Position": round(y[_X] * 1e3, 2), "Velocity": round(y[_V], 4),
                                              "EndRetracted": int(lo), "EndExtended": int(hi),
                                              "Seq": wrap("PlantKinematics", "Seq", self.k)})
        raw = encode("PlantKinematics", sig)
        m.switches_reported()
        v = decode("PlantKinematics", raw)
        return InputImage(position=v["Position"] * 1e-3, velocity=v["Velocity"], end_retracted=bool(v["EndRetracted"]),
                          end_extended=bool(v["EndExtended"]), kinematics_age=0.0, seq=int(v["Seq"]), valid=True)

    def run_cycles(self, cycles: int, settle: float = 0.5, t_max: float = 5.0) -> list[StrokeRecord]:
        """``cycles`` extend/retract cycles from where the piston is; one record per stroke."""
        if isinstance(cycles, bool) or not isinstance(cycles, int) or not 1 <= cycles <= 10_000:
            raise ParameterError(f"cycles must be a whole number in 1..10000, got {cycles!r}")
        prog, model = self.program, self.model
        prog.command(Direction.EXTEND, cycles)
        out: list[StrokeRecord] = []
        cur = None
        n_hist = len(self.learner.history) if self.learner else 0
        settle_scans = int(round(settle / self.period))
        t_stroke_max = int(round(t_max / self.period))
        after = None
        k_stroke = 0
        while True:
            img = self._image()
            d_before = prog.direction
            o = prog.run(img)
            if prog.direction != d_before or cur is None:
                if cur is not None:
                    out.append(self._close(cur))
                d = prog.direction
                x1, x2 = prog.coordinates_of(d)
                c = self.learner.state(d).correction if self.learner else 0.0
                cur = {"d": d, "x1": x1, "x2": x2, "c": c, "n0": model.impacts, "arr": math.nan, "max": 0.0}
                k_stroke = 0
            y1, y2 = solenoids(o, self.valve_type)
            n0 = model.impacts
            model.step(self.period, y1, y2, edge_on_wire(o.edge, self.period))
            self.k += 1
            k_stroke += 1
            if model.impacts != n0:
                v = model.impact_velocity
                cur["max"] = max(cur["max"], v)
                own = 2 if cur["d"] == Direction.EXTEND else 1
                if cur["arr"] != cur["arr"] and model.impact_stop == own:
                    cur["arr"] = v
            last = prog.cycles_left == 0 and prog.direction == Direction.RETRACT
            if last and not prog.busy:
                after = 0 if after is None else after + 1
                if after >= settle_scans:
                    break
            if k_stroke > t_stroke_max + 10 * settle_scans:
                break
        prog.stop()         # the learner learns from the last stroke
        out.append(self._close(cur))
        if self.learner:
            hist = self.learner.history[n_hist:]
            byd = {"extend": [], "retract": []}
            for h in hist:
                byd[h["direction"]].append(h)
            for r in out:
                if byd[r.direction]:
                    h = byd[r.direction].pop(0)
                    r.measured_m_s = h["arrival_m_s"]
                    r.turned_back = h["turned_back"]
        self.strokes.extend(out)
        return out

    def _close(self, cur) -> StrokeRecord:
        m = self.model
        return StrokeRecord(cur["d"].name.lower(), cur["c"] * 1e3, cur["x1"] * 1e3, cur["x2"] * 1e3, cur["arr"],
                            max(cur["max"], cur["arr"] if cur["arr"] == cur["arr"] else 0.0),
                            m.impacts - cur["n0"], reached=cur["arr"] == cur["arr"])


def compensation_for(params: CylinderParams, latency: float = 0.0) -> Compensation:
    """Compensation from what a data sheet says of this valve (its dead times)."""
    return Compensation(latency=latency, tau_on=params.tau_on, tau_off=params.tau_off,
                        valve_type=int(params.valve)).validate()

