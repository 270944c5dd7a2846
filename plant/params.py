"""Cylinder parameters: a frozen dataclass in SI units with the paper's defaults.

Every field is in SI (Pa, K, m, m², kg, N).  Millimetres and MPa appear only at the edges (CLI,
reports); :func:`from_user_units` is the one place that converts them.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from dbc.errors import ParameterError
from dbc.valves import PORTS, VALVE_NAMES, VALVE_TYPES, describe_valves, valve_code

__all__ = [
    "CylinderParams",
    "ParameterError",
    "PARAM_FIELDS",
    "USER_UNITS",
    "PAPER_FIELDS",
    "HARDWARE_FIELDS",
    "iso6358_area",
    "from_user_units",
    "to_user_units",
]


@dataclass(frozen=True)
class CylinderParams:
    """A double-acting cylinder driven by a monostable 4/2 valve (paper defaults).

    Chamber 1 is the piston (cap) side, chamber 2 the rod side; x grows as the piston extends.
    The piston travels from ``x_start = x01`` to ``x_end = L - x01`` (docs/model.md).
    """

    k: float = 1.4            #: adiabatic index of air [-]
    R: float = 288.0          #: gas constant [J/(kg K)]
    Tm: float = 293.0         #: supply temperature [K]
    Ta: float = 293.0         #: atmospheric temperature [K]
    pm: float = 0.6e6         #: supply pressure, absolute [Pa]
    pa: float = 0.1e6         #: atmospheric pressure [Pa]
    f1: float = 14e-6         #: effective flow area of the line to chamber 1 [m²]
    f2: float = 13e-6         #: effective flow area of the line to chamber 2 [m²]
    F1: float = 0.00785       #: piston area [m²]
    F2: float = 0.00659       #: rod-side annulus area [m²]
    x01: float = 0.01         #: dead length of chamber 1 [m]
    x02: float = 0.01         #: dead length of chamber 2 [m]
    L: float = 0.4            #: stroke [m]
    m: float = 350.0          #: moving mass reduced to the piston axis [kg]
    P: float = 700.0          #: constant load opposing extension [N]
    # -- a plant like real hardware (every effect off by default: the paper's ideal model) --
    #: ISO 6358 sonic conductance of the line to chamber 1 / 2 [m³/(s·Pa)]; 0: the paper's
    #: Saint-Venant orifice of area f1 / f2 instead.  1 dm³/(s·bar) = 1e-8 m³/(s·Pa) is about
    #: 5.0 mm² of effective area (see :func:`iso6358_area`).
    C1: float = 0.0
    C2: float = 0.0
    b1: float = 0.528         #: ISO 6358 critical pressure ratio of line 1 [-]
    b2: float = 0.528         #: ... of line 2 [-]
    m1: float = 0.5           #: ISO 6358 subsonic index of line 1 [-]
    m2: float = 0.5           #: ... of line 2 [-]
    #: seal friction: Coulomb level F_C = F0 + fc·(p1 + p2) [N], [N/Pa]; breakaway (stiction)
    #: level Fs_ratio·F_C at rest, falling to F_C with the Stribeck velocity vs [m/s]; viscous
    #: cv [N·s/m].  All 0: no friction.
    F0: float = 0.0
    fc: float = 0.0
    Fs_ratio: float = 1.0
    vs: float = 0.01
    cv: float = 0.0
    #: wall heat transfer: coefficient [W/(m²·K)] (0: adiabatic, the paper) and wall temperature [K]
    alpha: float = 0.0
    Tw: float = 293.0
    #: the valve (see :mod:`plant.valve`): dead time of an edge that energises a solenoid /
    #: one that releases it [s], and the time the spool takes between two positions [s]
    #: (all 0: it switches at once, the paper); the type code (0 4/2 monostable, 1 5/2
    #: bistable, 2 5/3 closed centre, 3 5/3 exhaust centre)
    tau_on: float = 0.0
    tau_off: float = 0.0
    t_open: float = 0.0
    valve: int = 0
    #: end-position cushions: over the last lc1 of the retract stroke (lc2 of the extend
    #: stroke) the air leaving chamber 1 (chamber 2) passes only the cushion throttle of
    #: effective area fc1 (fc2) [m], [m²]; air flowing in passes freely (the check valve).
    #: lc = 0: no cushion (the paper)
    lc1: float = 0.0
    lc2: float = 0.0
    fc1: float = 0.3e-6
    fc2: float = 0.3e-6
    #: the independent-port topology (``valve`` 4, "2/2"; :mod:`plant.valve`): the supply valve
    #: of chamber i is its line (f_i, or C_i, b_i, m_i); its exhaust valve has the effective area
    #: fe_i [m²] (lines by ISO 6358: the sonic conductance Ce_i [m³/(s·Pa)], with b_i, m_i); 0: the
    #: same as the supply valve's.  The cross-over valve between the chambers: fx [m²] or Cx
    #: (with b1, m1); both 0: there is none.  The other valve types ignore them.
    fe1: float = 0.0
    fe2: float = 0.0
    fx: float = 0.0
    Ce1: float = 0.0
    Ce2: float = 0.0
    Cx: float = 0.0

    # -- derived geometry -------------------------------------------------------------------
    @property
    def x_start(self) -> float:
        """Position of the piston at its start (retracted) stop [m]."""
        return self.x01

    @property
    def x_end(self) -> float:
        """Position at which the extend stroke ends (docs/model.md: L − x01) [m]."""
        return self.L - self.x01

    # -- validation -------------------------------------------------------------------------
    # -- the memos of a value that cannot change ---------------------------------------------
    # A batch of a million strokes asks each of its cylinders for its hash, its validity and its
    # vector again and again (the memo's keys, the kernels' groups): each is worked out once and
    # kept on the instance (never pickled: a worker works it out again).
    _MEMOS = ("_hash", "_valid", "_vector")

    def __hash__(self) -> int:
        h = self.__dict__.get("_hash")
        if h is None:
            h = hash(tuple(getattr(self, name) for name in PARAM_FIELDS))
            object.__setattr__(self, "_hash", h)
        return h

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._MEMOS}

    def validate(self) -> "CylinderParams":
        """Reject non-physical input before any work; return ``self`` for chaining (the
        checks run once: the fields cannot change)."""
        if self.__dict__.get("_valid"):
            return self
        self._check()
        object.__setattr__(self, "_valid", True)
        return self

    def _check(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ParameterError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ParameterError(f"{f.name} must be finite, got {value!r}")
        positive = ("R", "Tm", "Ta", "pm", "pa", "f1", "f2", "F1", "F2", "L", "m")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ParameterError(f"{name} must be > 0, got {getattr(self, name)!r}")
        # a cylinder that exists (what the table format takes, too): below 0.1 kg the model's
        # piston is a numerical artefact (impacts of thousands of m/s)
        if not 0.1 <= self.m <= 100_000.0:
            raise ParameterError(f"m must be within 0.1..100000 kg, got {self.m!r}")
        if self.k <= 1.0:
            raise ParameterError(f"k must be > 1 (adiabatic index), got {self.k!r}")
        if self.x01 <= 0 or self.x02 <= 0:
            bad = "x01" if self.x01 <= 0 else "x02"
            raise ParameterError(f"{bad} must be > 0 (dead length; a zero volume is singular), got {getattr(self, bad)!r}")
        if self.pm <= self.pa:
            raise ParameterError(f"pm must be above pa (supply {self.pm} Pa <= atmosphere {self.pa} Pa)")
        if self.F2 >= self.F1:
            raise ParameterError(f"F2 must be smaller than F1 (annulus {self.F2} m² >= piston {self.F1} m²)")
        if self.x_end <= self.x_start:
            raise ParameterError(f"L must exceed 2*x01 so that the piston can travel (L={self.L} m, x01={self.x01} m)")
        for name in ("C1", "C2", "F0", "fc", "cv", "alpha", "fe1", "fe2", "fx", "Ce1", "Ce2", "Cx"):
            if getattr(self, name) < 0:
                raise ParameterError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("b1", "b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ParameterError(f"{name} (critical pressure ratio) must be within [0, 1), got {getattr(self, name)!r}")
        for name in ("m1", "m2"):
            if not 0 < getattr(self, name) <= 1:
                raise ParameterError(f"{name} (subsonic index) must be within (0, 1], got {getattr(self, name)!r}")
        if self.Fs_ratio < 1:
            raise ParameterError(f"Fs_ratio (breakaway / Coulomb friction) must be >= 1, got {self.Fs_ratio!r}")
        if self.vs <= 0:
            raise ParameterError(f"vs (Stribeck velocity) must be > 0, got {self.vs!r}")
        if self.Tw <= 0:
            raise ParameterError(f"Tw must be > 0 K, got {self.Tw!r}")
        for name in ("tau_on", "tau_off", "t_open"):
            if not 0 <= getattr(self, name) <= 1.0:
                raise ParameterError(f"{name} must be within 0..1000 ms, got {getattr(self, name) * 1e3:g} ms")
        for name in ("lc1", "lc2"):
            if not 0 <= getattr(self, name) < self.x_end - self.x_start:
                raise ParameterError(f"{name} (cushion length) must be within 0 and the stroke's travel, "
                                     f"got {getattr(self, name) * 1e3:g} mm")
        for name in ("fc1", "fc2"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} (cushion throttle area) must be > 0, got {getattr(self, name)!r}")
        if isinstance(self.valve, bool) or self.valve not in VALVE_NAMES:
            raise ParameterError(f"valve must be one of {describe_valves()}, got {self.valve!r}")
        self._check_ports()
        if self.valve == PORTS and self.t_open > 0:
            raise ParameterError(f"t_open (a spool's travel) is a directional valve's: the 2/2 valves (valve 4) open "
                                 f"and close a dead time after their command, give t_open = 0, got "
                                 f"{self.t_open * 1e3:g} ms")

    def _check_ports(self) -> None:
        """The independent ports' valve areas: a 2/2 valve's only, each by the law its line takes
        (an orifice area with orifice lines, a conductance with ISO 6358 lines; the cross-over by
        one law or the other), none larger than the bore (Ce, Cx: 1000 dm³/(s·bar))."""
        given = [n for n in ("fe1", "fe2", "fx", "Ce1", "Ce2", "Cx") if getattr(self, n) > 0]
        if self.valve != PORTS and given:
            raise ParameterError(f"{given[0]} is a valve area of the 2/2 valves (valve 4), this cylinder has valve "
                                 f"{self.valve}")
        iso = self.C1 > 0 or self.C2 > 0
        for n in ("fe1", "fe2"):
            if iso and getattr(self, n) > 0:
                raise ParameterError(f"{n} is an orifice area, the lines are ISO 6358 (C1, C2): give "
                                     f"Ce{n[-1]} for the exhaust valve")
        for n in ("Ce1", "Ce2"):
            if not iso and getattr(self, n) > 0:
                raise ParameterError(f"{n} is an ISO 6358 conductance, the lines are orifices (f1, f2): give "
                                     f"fe{n[-1]} for the exhaust valve")
        if self.fx > 0 and self.Cx > 0:
            raise ParameterError("the cross-over valve takes one law: fx (an orifice area) or Cx (ISO 6358), not both")
        for n in ("fe1", "fe2", "fx"):
            if getattr(self, n) > self.F1:
                raise ParameterError(f"{n} must be at most the piston area F1 ({self.F1 * 1e6:g} mm²), got "
                                     f"{getattr(self, n) * 1e6:g} mm²")
        for n in ("Ce1", "Ce2", "Cx"):
            if getattr(self, n) > 1e-5:
                raise ParameterError(f"{n} must be at most 1000 dm³/(s·bar), got {getattr(self, n) * 1e8:g}")

    @property
    def crossover(self) -> bool:
        """The independent-port topology has a cross-over valve between the chambers."""
        return self.valve == PORTS and (self.fx > 0 or self.Cx > 0)

    @property
    def valve_timed(self) -> bool:
        """The valve has dead times or a spool that takes time to move."""
        return self.tau_on > 0 or self.tau_off > 0 or self.t_open > 0

    @property
    def friction(self) -> bool:
        """Seal friction is on."""
        return self.F0 > 0 or self.fc > 0 or self.cv > 0

    def validate_coordinates(self, direction: str, x1: float, x2: float) -> None:
        """Check a pair of braking coordinates (m) for one direction.

        Extend: ``x_start <= x1 <= x2 <= x_end``.  Retract: the braking start x1 is met first as x
        falls, so ``x_end >= x1 >= x2 >= x_start``.
        """
        for name, value in (("x1", x1), ("x2", x2)):
            if not math.isfinite(value):
                raise ParameterError(f"{direction} {name} must be finite, got {value!r}")
            if not (self.x_start - 1e-12 <= value <= self.x_end + 1e-12):
                raise ParameterError(
                    f"{direction} {name}={value * 1e3:.3f} mm is outside the stroke "
                    f"[{self.x_start * 1e3:.3f}, {self.x_end * 1e3:.3f}] mm"
                )
        if direction == "extend" and x1 > x2:
            raise ParameterError(f"extend braking start x1={x1 * 1e3:.3f} mm is after braking end x2={x2 * 1e3:.3f} mm")
        if direction == "retract" and x1 < x2:
            raise ParameterError(f"retract braking start x1={x1 * 1e3:.3f} mm is below braking end x2={x2 * 1e3:.3f} mm")

    # -- conversion -------------------------------------------------------------------------
    def to_vector(self) -> np.ndarray:
        """The kernels' parameter vector: the fields in declaration order, then derived
        constants (sqrt(k/(R Tm)), sqrt(k/(R Ta)), sqrt(k/R), k R), so that the right-hand
        side does not recompute them at every evaluation (a copy of the instance's memo)."""
        v = self.__dict__.get("_vector")
        if v is None:
            v = self._vector_of()
            object.__setattr__(self, "_vector", v)
        return v.copy()

    def _vector_of(self) -> np.ndarray:
        base = [float(getattr(self, name)) for name in PAPER_FIELDS]
        k, R = self.k, self.R
        derived = [math.sqrt(k / (R * self.Tm)), math.sqrt(k / (R * self.Ta)), math.sqrt(k / R), k * R]
        extra = [float(getattr(self, name)) for name in HARDWARE_FIELDS]
        bore = math.sqrt(4.0 * self.F1 / math.pi)
        return np.array(base + derived + extra + [math.pi * bore, 1.0 if self.friction else 0.0,
                                                  self.x_start + self.lc1 if self.lc1 > 0 else -1.0,
                                                  self.x_end - self.lc2 if self.lc2 > 0 else 1e9,
                                                  # the paper's model: derivs' fast path
                                                  1.0 if (self.C1 == 0 and self.C2 == 0 and self.lc1 == 0
                                                          and self.lc2 == 0 and self.valve in (0, 1)
                                                          and self.alpha == 0 and not self.friction) else 0.0],
                        dtype=np.float64)

    def replace(self, **changes: Any) -> "CylinderParams":
        unknown = set(changes) - set(PARAM_FIELDS)
        if unknown:
            raise ParameterError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


PARAM_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(CylinderParams))
#: the paper's parameters (the first 15 entries of the kernels' vector)
PAPER_FIELDS: tuple[str, ...] = PARAM_FIELDS[:15]
#: the effects of real hardware (after the derived constants in the vector)
HARDWARE_FIELDS: tuple[str, ...] = PARAM_FIELDS[15:]

#: ISO 6358 reference conditions (ANR): density [kg/m³] and temperature [K].
ISO6358_RHO0 = 1.185
ISO6358_T0 = 293.15


def iso6358_area(C: float, k: float = 1.4, R: float = 288.0) -> float:
    """The paper's effective orifice area [m²] with the same choked mass flow as an ISO 6358
    sonic conductance C [m³/(s·Pa)]: f = C·ρ0·sqrt(R·T0/k)/φ*, φ* = 0.579 (about 5.0 mm² per
    dm³/(s·bar)).  Below the choked range the two laws differ (b, m vs 0.528)."""
    return C * ISO6358_RHO0 * math.sqrt(R * ISO6358_T0 / k) / 0.579

#: Units people use at the edges: name -> (unit label, factor to SI).
USER_UNITS: dict[str, tuple[str, float]] = {
    "k": ("-", 1.0),
    "R": ("J/(kg K)", 1.0),
    "Tm": ("K", 1.0),
    "Ta": ("K", 1.0),
    "pm": ("MPa", 1e6),
    "pa": ("MPa", 1e6),
    "f1": ("mm²", 1e-6),
    "f2": ("mm²", 1e-6),
    "F1": ("mm²", 1e-6),
    "F2": ("mm²", 1e-6),
    "x01": ("mm", 1e-3),
    "x02": ("mm", 1e-3),
    "L": ("mm", 1e-3),
    "m": ("kg", 1.0),
    "P": ("N", 1.0),
    "C1": ("dm³/(s·bar)", 1e-8),
    "C2": ("dm³/(s·bar)", 1e-8),
    "b1": ("-", 1.0),
    "b2": ("-", 1.0),
    "m1": ("-", 1.0),
    "m2": ("-", 1.0),
    "F0": ("N", 1.0),
    "fc": ("N/MPa", 1e-6),
    "Fs_ratio": ("-", 1.0),
    "vs": ("m/s", 1.0),
    "cv": ("N·s/m", 1.0),
    "alpha": ("W/(m²·K)", 1.0),
    "Tw": ("K", 1.0),
    "tau_on": ("ms", 1e-3),
    "tau_off": ("ms", 1e-3),
    "t_open": ("ms", 1e-3),
    "valve": (", ".join(VALVE_TYPES), 1.0),
    "lc1": ("mm", 1e-3),
    "lc2": ("mm", 1e-3),
    "fc1": ("mm²", 1e-6),
    "fc2": ("mm²", 1e-6),
    "fe1": ("mm²", 1e-6),
    "fe2": ("mm²", 1e-6),
    "fx": ("mm²", 1e-6),
    "Ce1": ("dm³/(s·bar)", 1e-8),
    "Ce2": ("dm³/(s·bar)", 1e-8),
    "Cx": ("dm³/(s·bar)", 1e-8),
}


def from_user_units(values: Mapping[str, Any], base: CylinderParams | None = None) -> CylinderParams:
    """Build parameters from a mapping in user units (mm, MPa, mm²), e.g. a TOML table."""
    base = base or CylinderParams()
    changes = {}
    for name, value in values.items():
        if name not in USER_UNITS:
            raise ParameterError(f"unknown parameter {name!r} (known: {', '.join(PARAM_FIELDS)})")
        if name == "valve":
            changes[name] = valve_code(str(value))
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
            raise ParameterError(f"{name} must be a number, got {value!r}")   # TOML's true is not 1 kg
        try:
            changes[name] = float(value) * USER_UNITS[name][1]
        except (TypeError, ValueError):
            raise ParameterError(f"{name} must be a number, got {value!r}") from None
    return base.replace(**changes).validate()


def to_user_units(params: CylinderParams) -> dict[str, float]:
    return {name: getattr(params, name) / USER_UNITS[name][1] for name in PARAM_FIELDS}
