"""The uncertainty set of a robust table: bounds on what is known of the plant only within limits.

A table that is safe for the nominal cylinder is not yet safe for the one on the machine: its
moving mass, its supply pressure, its valve's dead times, its friction and its lines' critical
pressure ratio b are known only within bounds.  A *robust* table holds for every plant of the
set: each of its entries is chosen over every plant at once (the smallest cliff, the largest
target, the largest late travel; see :mod:`tools.table`), and the proof between the nodes
simulates every plant at every proof point.  The plants of the set are its corners (every
combination of the bounds of the dimensions that vary) plus the box's centre and ``samples``
points drawn uniformly inside it (seeded), in that order.

The file (TOML, every key optional; bounds as ``[lower, upper]``)::

    mass = [0.9, 1.1]          # factor on each grid point's moving mass
    pressure = [0.95, 1.05]    # factor on its supply pressure
    tau_on_ms = [0, 8]         # valve dead time of an energising edge [ms]
    tau_off_ms = [0, 12]       # ... of a releasing edge [ms]
    friction = [0.8, 1.25]     # factor on the cylinder's seal friction (F0, fc, cv)
    b = [0.25, 0.4]            # critical pressure ratio of both lines (ISO 6358 lines only)
    samples = 3                # points inside the box besides its corners and centre
    seed = 1

The mass and the pressure are factors because the grid varies them (the controller looks up
the nominal values, the plant has the factor on them); the other bounds are absolute.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from dbc.errors import ParameterError
from plant import CylinderParams

__all__ = ["UncertaintySet", "load_uncertainty", "DIMENSIONS", "MAX_PLANTS"]

#: name in the file -> (field of the set, factor to SI, what it is)
DIMENSIONS = {
    "mass": ("mass", 1.0, "factor on the moving mass"),
    "pressure": ("pressure", 1.0, "factor on the supply pressure"),
    "tau_on_ms": ("tau_on", 1e-3, "valve dead time, energising edge [ms]"),
    "tau_off_ms": ("tau_off", 1e-3, "valve dead time, releasing edge [ms]"),
    "friction": ("friction", 1.0, "factor on the seal friction F0, fc, cv"),
    "b": ("b", 1.0, "critical pressure ratio b1 = b2"),
}
#: field of the set -> its factor to SI (what a message divides by)
DIMENSIONS_SCALE = {field_: scale for field_, scale, _ in DIMENSIONS.values()}
#: bounds on the set (each plant multiplies the work of the whole table)
MAX_PLANTS = 128
MAX_SAMPLES = 64
_RANGES = {"mass": (0.1, 10.0), "pressure": (0.1, 10.0), "tau_on": (0.0, 1.0), "tau_off": (0.0, 1.0),
           "friction": (0.0, 100.0), "b": (0.0, 0.999)}


@dataclass(frozen=True)
class UncertaintySet:
    """Bounds (lower, upper) per dimension, SI; None: that dimension is not uncertain."""

    mass: tuple | None = None
    pressure: tuple | None = None
    tau_on: tuple | None = None        #: [s]
    tau_off: tuple | None = None       #: [s]
    friction: tuple | None = None
    b: tuple | None = None
    samples: int = 3
    seed: int = 1

    def validate(self, base: CylinderParams | None = None, axes=None) -> "UncertaintySet":
        """Refuse a set that cannot be, naming the key; with ``base`` (the nominal cylinder)
        what it needs of it, and with ``axes`` (the grid it is used with: stroke [m], mass [kg],
        supply pressure [Pa], as a mapping or in that order) every plant it makes at every
        grid point: each within the physical bounds an image has (firmware_sim.table.PLAUSIBLE:
        a pressure factor of 10 made a 6 MPa supply, and the table was written) and a cylinder
        the model takes (CylinderParams.validate)."""
        for name, (field_, scale, what) in DIMENSIONS.items():
            v = getattr(self, field_)
            if v is None:
                continue
            if not (isinstance(v, (tuple, list)) and len(v) == 2):
                raise ParameterError(f"uncertainty {name} must be [lower, upper], got {v!r}")
            for x in v:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ParameterError(f"uncertainty {name} bounds must be finite numbers, got {v!r}")
            lo, hi = v
            if lo > hi:
                raise ParameterError(f"uncertainty {name}: lower bound {lo / scale:g} is above the upper "
                                     f"bound {hi / scale:g}")
            rlo, rhi = _RANGES[field_]
            if lo < rlo or hi > rhi or (field_ in ("mass", "pressure") and lo <= 0):
                raise ParameterError(f"uncertainty {name} ({what}) must lie within {rlo / scale:g}..{rhi / scale:g}"
                                     f"{' (and above 0)' if field_ in ('mass', 'pressure') else ''}, "
                                     f"got [{lo / scale:g}, {hi / scale:g}]")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or not 0 <= self.samples <= MAX_SAMPLES:
            raise ParameterError(f"uncertainty samples must be a whole number in 0..{MAX_SAMPLES}, got {self.samples!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2 ** 63:
            raise ParameterError(f"uncertainty seed must be a whole number >= 0, got {self.seed!r}")
        if len(self.varying()) == 0:
            raise ParameterError("the uncertainty set has no dimension with lower < upper: nothing is uncertain")
        n = self.count()
        if n > MAX_PLANTS:
            raise ParameterError(f"the uncertainty set has {n} plants (corners, centre and samples), more than "
                                 f"{MAX_PLANTS}: fewer uncertain dimensions or samples")
        if base is not None:
            if self.friction is not None and not base.friction:
                raise ParameterError("uncertainty friction scales the cylinder's seal friction, but it has none "
                                     "(F0 = fc = cv = 0): give it friction (--param F0=..., --preset)")
            if self.b is not None and base.C1 == 0 and base.C2 == 0:
                raise ParameterError("uncertainty b is the critical pressure ratio of ISO 6358 lines, but the "
                                     "cylinder has the paper's orifices (C1 = C2 = 0): give it C1, C2")
        if axes is not None:
            self._check_plants(base or CylinderParams(), axes)
        return self

    def _check_plants(self, base: CylinderParams, axes) -> None:
        """Every plant of the set at every grid point inside what an image may hold: the mass and
        the supply the factors give at the grid's bounds (the plants lie inside the box: its
        corners are the extremes), then each plant at the grid's corners as the model takes it."""
        from firmware_sim.table import PLAUSIBLE
        if isinstance(axes, dict):
            axes = (axes["stroke"], axes["mass"], axes["pressure"])
        stroke, mass, pressure = (np.atleast_1d(np.asarray(a, dtype=float)) for a in axes)
        for name, field_, grid in (("mass", "mass", mass), ("pressure", "pressure", pressure)):
            v = getattr(self, field_)
            if v is None:
                continue
            unit, f, lo, hi = PLAUSIBLE[name]
            what = "moving mass" if name == "mass" else "supply pressure"
            for factor, node in ((v[0], float(grid.min())), (v[1], float(grid.max()))):
                x = factor * node
                if not lo * (1 - 1e-9) <= x <= hi * (1 + 1e-9):
                    raise ParameterError(
                        f"uncertainty {name} factor {factor:g} on the grid's {node * f:g} {unit} makes a plant "
                        f"with a {what} of {x * f:g} {unit}, outside the physical {lo * f:g}..{hi * f:g} {unit} "
                        f"an image holds (narrow the set's {name} bounds or the --{name} grid)")
        corners = [base.replace(L=float(L), m=float(m), pm=float(pm))
                   for L in (stroke.min(), stroke.max()) for m in (mass.min(), mass.max())
                   for pm in (pressure.min(), pressure.max())]
        for pt in self.points():
            for c in corners:
                try:
                    self.apply(c, pt).validate()
                except ParameterError as e:
                    shown = ", ".join(f"{k} {pt[k] / DIMENSIONS_SCALE[k]:g}" for k in sorted(pt))
                    raise ParameterError(f"uncertainty set: its plant ({shown}) at L {c.L * 1e3:g} mm, m {c.m:g} kg, "
                                         f"pm {c.pm * 1e-6:g} MPa is not a cylinder: {e}") from None

    def varying(self) -> list:
        return [f for f in ("mass", "pressure", "tau_on", "tau_off", "friction", "b")
                if getattr(self, f) is not None and getattr(self, f)[0] < getattr(self, f)[1]]

    def count(self) -> int:
        return 2 ** len(self.varying()) + 1 + self.samples

    def points(self) -> list:
        """The plants of the set as dicts {dimension: value}: corners, centre, samples."""
        dims = [f for f in ("mass", "pressure", "tau_on", "tau_off", "friction", "b") if getattr(self, f) is not None]
        var = self.varying()
        fixed = {f: float(getattr(self, f)[0]) for f in dims if f not in var}
        out = [dict(fixed, **{f: float(getattr(self, f)[c]) for f, c in zip(var, corner)})
               for corner in itertools.product((0, 1), repeat=len(var))]
        out.append(dict(fixed, **{f: 0.5 * (getattr(self, f)[0] + getattr(self, f)[1]) for f in var}))
        rng = np.random.default_rng(self.seed)
        for _ in range(self.samples):
            r = rng.random(len(var))
            out.append(dict(fixed, **{f: float(getattr(self, f)[0] + (getattr(self, f)[1] - getattr(self, f)[0]) * x)
                                      for f, x in zip(var, r)}))
        return out

    @staticmethod
    def apply(p: CylinderParams, point: dict) -> CylinderParams:
        """The plant ``point`` of the set around the nominal cylinder p."""
        ch = {}
        if "mass" in point:
            ch["m"] = p.m * point["mass"]
        if "pressure" in point:
            ch["pm"] = p.pm * point["pressure"]
        if "tau_on" in point:
            ch["tau_on"] = point["tau_on"]
        if "tau_off" in point:
            ch["tau_off"] = point["tau_off"]
        if "friction" in point:
            ch.update(F0=p.F0 * point["friction"], fc=p.fc * point["friction"], cv=p.cv * point["friction"])
        if "b" in point:
            ch.update(b1=point["b"], b2=point["b"])
        return p.replace(**ch)

    def plants(self, params: list) -> list:
        """Every plant of the set for every nominal cylinder, plant-major: [point][cylinder]."""
        return [self.apply(p, pt) for pt in self.points() for p in params]

    def to_dict(self) -> dict:
        """What the image records of the set (user units, as the file gives them)."""
        d = {}
        for name, (field_, scale, _) in DIMENSIONS.items():
            v = getattr(self, field_)
            if v is not None:
                d[name] = [round(v[0] / scale, 9), round(v[1] / scale, 9)]
        d.update(samples=self.samples, seed=self.seed, plants=self.count())
        return d

    @classmethod
    def from_dict(cls, doc: dict, where: str = "uncertainty") -> "UncertaintySet":
        """From the file's (or the image's) mapping; unknown keys are refused by name."""
        if not isinstance(doc, dict):
            raise ParameterError(f"{where}: must be a table of bounds, got {type(doc).__name__}")
        known = set(DIMENSIONS) | {"samples", "seed", "plants"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ParameterError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known - {'plants'}))})")
        kw = {}
        for name, (field_, scale, _) in DIMENSIONS.items():
            if name in doc:
                v = doc[name]
                if not (isinstance(v, (list, tuple)) and len(v) == 2):
                    raise ParameterError(f"{where}: {name} must be [lower, upper], got {v!r}")
                for x in v:
                    if isinstance(x, bool) or not isinstance(x, (int, float)):
                        raise ParameterError(f"{where}: {name} bounds must be numbers, got {v!r}")
                try:
                    kw[field_] = (float(v[0]) * scale, float(v[1]) * scale)
                except OverflowError:
                    raise ParameterError(f"{where}: {name} bounds must be finite numbers, got one of "
                                         f"{max(len(str(x)) for x in v)} digits") from None
        for name in ("samples", "seed"):
            if name in doc:
                kw[name] = doc[name]
        out = cls(**kw)
        if "plants" in doc:        # (what an image records: it must be the set's own count)
            out.validate()
            if type(doc["plants"]) is not int or doc["plants"] != out.count():
                raise ParameterError(f"{where}: plants {doc['plants']!r} is not the set's own count ({out.count()}: "
                                     f"2 ** {len(out.varying())} corners, the centre and {out.samples} samples)")
        return out


def load_uncertainty(path: str, base: CylinderParams | None = None, axes=None) -> UncertaintySet:
    """Read and check an uncertainty file (TOML); every fault names the key (with ``axes``, the
    grid it is used with: every plant it makes there, see :meth:`UncertaintySet.validate`)."""
    from dbc.options import load_toml
    doc = load_toml(path, "--uncertainty")
    try:
        return UncertaintySet.from_dict(doc, where=f"--uncertainty {path}").validate(base, axes)
    except ParameterError as e:
        msg = str(e)
        raise ParameterError(msg if msg.startswith("--uncertainty") else f"--uncertainty {path}: {msg}") from None

