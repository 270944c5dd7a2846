"""What a table is made for and what making it returns: :class:`GridSpec` (the grid, the
controller, the cycle, the kernel, the limit) and :class:`TableResult`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.table import CoordinateTable
from plant import CylinderParams, ParameterError
from tools.cliff import Braking
from tools.guarantee import SAFETY
from tools.robust import UncertaintySet

__all__ = ["GENERATOR", "COMPENSATED_WINDOW", "BRAKING_END_MAX", "GridSpec", "TableResult", "default_hold_margin"]


def default_hold_margin(load: float) -> float:
    """The holding force a drive keeps beyond the load where none is named [N]: 20 % of the
    load, at least 100 N (tables of programs, ``pneumohil optimize --objective air``)."""
    return max(0.2 * abs(load), 100.0)

GENERATOR = "pneumohil table 2"


#: the late window of a table made for the compensating controller [s]: its edge is placed at
#: the crossing it predicts from the wire's position (0.01 mm) and velocity, to the microsecond,
#: so it is late by the prediction's error only (tens of microseconds at 0.6 m/s), covered here
#: with a margin; early by less than the clearance's travel, which the proof and the search
#: check (braking the clearance nearer the cliff).  The Monte Carlo of
#: benchmarks/bench_table.py runs the compensating controller itself against the promise.
COMPENSATED_WINDOW = 0.1e-3
#: the largest braking end before the end of the stroke a table takes [m]: the piston crosses
#: it near rest and is driven again from there (tools.table.GridSpec.braking_end)
BRAKING_END_MAX = 5e-3


@dataclass(frozen=True)
class GridSpec:
    stroke: tuple          #: [m]
    mass: tuple            #: [kg]
    pressure: tuple        #: [Pa]
    load: float = 700.0    #: [N]
    target_velocity: float = 0.03    #: [m/s]
    scan_period: float = 1e-3        #: [s]
    latency: float = 0.2e-3          #: from the scan start to the valve [s]
    cliff_clearance: float = 0.05e-3  #: never closer to the critical braking start than this [m]
    resolution: float = 1e-5         #: of the critical braking start [m]
    #: the operating cycle: the dwell between strokes [s], or None for strokes from rest
    dwell: float | None = 0.3
    #: impacts are counted for this long after an arrival (at least), where no next stroke
    #: begins sooner [s]
    settle: float = 0.5
    proof_points: int = 10           #: random proof points per cell (besides its centre)
    seed: int = 1                    #: of the proof points
    #: a robust table: every entry holds for every plant of this set (tools.robust); None: the
    #: nominal cylinder only
    uncertainty: UncertaintySet | None = None
    #: the stroke kernel: "rk4" (fixed step h = 0.1 ms, the library's default) or "dopri5" (adaptive,
    #: to ``rtol``; ``table generate``'s default: the default grid in 39 s, not 10 minutes)
    method: str = "rk4"
    rtol: float = 1e-8
    #: the promise's limit: no image is made whose every impact is not bounded by this [m/s]
    max_impact: float = 0.15
    #: the bound over each cell (tools.guarantee): the safety factor on the curvature of the
    #: cliff found at the cells' edge midpoints
    safety: float = SAFETY
    #: rounds that split the cells whose bound is above max_impact, and the most nodes they may make
    refine: int = 4
    max_points: int = 1000
    #: strokes of the falsification's searches (tools.falsify); None: FALSIFY_PER_CELL a cell
    budget: int | None = None
    #: made for the compensating controller (timestamped edges, ``firmware --compensate``): it
    #: switches at the predicted crossing, so the late window is COMPENSATED_WINDOW, not one scan
    #: plus the latency; the controller takes such a table only with its compensation on
    compensate: bool = False
    #: the braking end x2 lies this far before the end of the stroke [m] (0: braking to the end).
    #: There the valve returns to driving: the driving chamber fills before the arrival, so that
    #: the piston is not pushed back off its stop by the braking air and returned onto it (the
    #: impact after the arrival that bounds a table braking to the end; docs/tables.md)
    braking_end: float = 0.0
    #: a table of switching programs (format version 2): the template (tools.table.program:
    #: ``cutoff``, or ``4/2`` on the independent ports) whose braking coordinate the table finds;
    #: None: the 4/2's braking coordinates (version 1)
    program: str | None = None
    #: the program's gaps (extend, retract), fractions of the travel from each coordinate before
    #: the braking coordinate to the next (tools.table.program.ProgramRule); None: the template's
    gap: tuple | None = None
    #: the retract stroke's template (None: the default of tools.table.program for ``program``, the 4/2)
    retract_program: str | None = None
    #: the retract's hold after its arrival, a port state as the retract runs it (``EC``: chamber 2
    #: closed on its air, no supply air through the dwell); None: its template's (the 4/2's ``ES``)
    retract_hold: str | None = None
    #: a table of programs holds each end with at least this force beyond the load [N] (None:
    #: 20 % of the load, at least 100 N, as ``pneumohil optimize --objective air``)
    hold_margin: float | None = None

    @property
    def margin(self) -> float:
        """The holding force a table of programs keeps beyond the load [N]."""
        return float(self.hold_margin) if self.hold_margin is not None else default_hold_margin(self.load)

    @property
    def rule(self):
        """The :class:`tools.table.program.ProgramRule` of a table of programs, or None."""
        if self.program is None:
            if self.gap is not None or self.retract_program is not None or self.retract_hold is not None:
                raise ParameterError("gap, retract_program and retract_hold (--gap, --retract-program, "
                                     "--retract-hold) are for a table of programs (program, --program)")
            return None
        from .program import ProgramRule
        return ProgramRule(self.program, self.gap, self.retract_program, self.retract_hold)

    def braking(self, params, direction: str):
        """:class:`tools.cliff.Braking` of ``params`` in ``direction``, to this table's braking end."""
        return Braking(params, direction, self.braking_end)

    @property
    def late_window(self) -> float:
        """How late after the piston crosses a coordinate the valve may switch [s]: one scan plus
        the latency, or for a compensating controller its residual :data:`COMPENSATED_WINDOW`."""
        return COMPENSATED_WINDOW if self.compensate else self.scan_period + self.latency

    def validate(self) -> "GridSpec":
        for name in ("stroke", "mass", "pressure"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ParameterError(f"{name} grid must be one or more positive values")
            if np.any(np.diff(a) <= 0):
                raise ParameterError(f"{name} grid must be strictly increasing")
        for name in ("target_velocity", "scan_period", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("latency", "cliff_clearance", "settle"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} must be finite and >= 0, got {v!r}")
        if self.dwell is not None and (isinstance(self.dwell, bool) or not (isinstance(self.dwell, (int, float))
                                                                            and math.isfinite(self.dwell)
                                                                            and 0 <= self.dwell <= 60)):
            raise ParameterError(f"dwell must be within 0..60 s (or None: from rest), got {self.dwell!r}")
        if isinstance(self.proof_points, bool) or not (isinstance(self.proof_points, int)
                                                       and 0 <= self.proof_points <= 1000):
            raise ParameterError(f"proof_points must be a whole number in 0..1000, got {self.proof_points!r}")
        if self.method not in ("rk4", "dopri5"):
            raise ParameterError(f"method must be rk4 or dopri5, got {self.method!r}")
        if isinstance(self.rtol, bool) or not (isinstance(self.rtol, (int, float)) and 1e-12 <= self.rtol <= 1e-3):
            raise ParameterError(f"rtol must be within 1e-12..1e-3, got {self.rtol!r}")
        if isinstance(self.max_impact, bool) or not (isinstance(self.max_impact, (int, float))
                                                     and 0 < self.max_impact <= 10):
            raise ParameterError(f"max_impact must be within 0..10 m/s (exclusive of 0), got {self.max_impact!r}")
        if isinstance(self.safety, bool) or not (isinstance(self.safety, (int, float)) and 1 <= self.safety <= 100):
            raise ParameterError(f"safety must be a factor within 1..100, got {self.safety!r}")
        for name, hi in (("refine", 20), ("max_points", 100_000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and 0 <= v <= hi):
                raise ParameterError(f"{name} must be a whole number in 0..{hi}, got {v!r}")
        if isinstance(self.braking_end, bool) or not (isinstance(self.braking_end, (int, float))
                                                      and 0 <= self.braking_end <= BRAKING_END_MAX):
            raise ParameterError(f"braking_end must be within 0..{BRAKING_END_MAX * 1e3:g} mm before the end of the "
                                 f"stroke, got {self.braking_end!r} m")
        if not isinstance(self.compensate, bool):
            raise ParameterError(f"compensate must be true or false, got {self.compensate!r}")
        if self.budget is not None and (isinstance(self.budget, bool) or not (isinstance(self.budget, int)
                                                                             and 0 <= self.budget <= 10 ** 8)):
            raise ParameterError(f"budget must be a whole number of strokes in 0..1e8, got {self.budget!r}")
        if self.uncertainty is not None:
            self.uncertainty.validate()
        if self.rule is not None:
            self.rule.check_spec(self)
        if self.hold_margin is not None and (isinstance(self.hold_margin, bool) or not (
                isinstance(self.hold_margin, (int, float)) and math.isfinite(self.hold_margin)
                and 0 <= self.hold_margin <= 1e6)):
            raise ParameterError(f"hold_margin must be within 0..1e6 N, got {self.hold_margin!r}")
        for p in self.cylinders():
            p.validate()
            travel = p.x_end - p.x_start
            if self.braking_end > travel / 10:
                raise ParameterError(f"braking_end {self.braking_end * 1e3:g} mm is more than a tenth of the travel "
                                     f"of the {p.L * 1e3:g} mm stroke ({travel * 1e3:g} mm): the braking must "
                                     "end near the end of the stroke")
        return self

    def cylinders(self, base: CylinderParams = CylinderParams()) -> list:
        return [base.replace(L=float(L), m=float(m), pm=float(p), P=float(self.load))
                for L in self.stroke for m in self.mass for p in self.pressure]

    @property
    def shape(self):
        return (len(self.stroke), len(self.mass), len(self.pressure))

    @property
    def cycle(self) -> dict:
        """What the image records of the operating cycle."""
        return {"from_rest": self.dwell is None, "dwell_s": self.dwell}


@dataclass
class TableResult:
    table: CoordinateTable
    spec: GridSpec
    x_critical: np.ndarray     # (nL, nm, np, 2) [m], extend and retract
    x_target: np.ndarray       # (nL, nm, np, 2) [m]: braking start for the target velocity
    v_on_time: np.ndarray      # (nL, nm, np, 2) [m/s]: final velocity switching at the table value
    v_worst: np.ndarray        # (nL, nm, np, 2) [m/s]: switching one scan + latency late
    impact_max: np.ndarray = None  # (nL, nm, np, 2) [m/s]: largest impact, on time or late, after arrival too
    proof: "ProofResult | None" = None
    corrections: int = 0       #: proof rounds that lowered cells
    fit: dict = field(default_factory=dict)
    strokes: int = 0
    seconds: float = 0.0
    proof_seconds: float = 0.0
    grid: "BoundedGrid | None" = None         #: what the bound over the cells settled on
    falsification: object = None              #: tools.falsify.Falsification of the image made

