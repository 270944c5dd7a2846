"""What a simulation is asked: the solver's settings and the stroke's options, each one value.

:class:`Solver` is how the strokes are integrated (the method, its step or tolerance, the time
limit and the batch's chunk); :class:`StrokeOptions` is what a stroke does after it arrives and
how it may end early (the hold, the latch, turn_back, impacts_only).  Both are frozen and checked
once, when they are made: a bad value is a :class:`ParameterError` naming it before any work
starts, and every function from the CLI down to the kernels' entry passes the value on whole.

Usage::

    from plant import Solver, StrokeOptions, simulate_strokes
    b = simulate_strokes(p, x1, x2, solver=Solver("dopri5", rtol=1e-8),
                         options=StrokeOptions(hold=0.3, latch=1.2e-3))
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from dbc.errors import ParameterError

from .integrate import TABLEAUS

__all__ = ["Solver", "StrokeOptions", "ADAPTIVE_METHODS", "METHODS"]

#: adaptive methods (plant._adaptive; the module is compiled only when one is asked for)
ADAPTIVE_METHODS = ("dopri5",)
#: every method a Solver takes: the fixed-step tableaus and the adaptive pairs
METHODS = tuple(TABLEAUS) + ADAPTIVE_METHODS


def _number(name, v, lo, hi, what) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(v) and lo <= v <= hi):
        raise ParameterError(f"{what}, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class Solver:
    """How strokes are integrated.

    ``method``: a fixed-step tableau (``"rk4"``, the default, with step ``h`` [s]) or an adaptive
    embedded pair (``"dopri5"``: error-controlled steps to the relative tolerance ``rtol``, ``h``
    unused; event mode only, see :mod:`plant._adaptive`).  ``t_max`` [s]: a stroke that has not
    arrived by then ends not arrived.  ``chunk``: strokes per parallel batch (a progress call
    after each)."""

    method: str = "rk4"
    h: float = 1e-4
    rtol: float = 1e-6
    t_max: float = 5.0
    chunk: int = 512

    def __post_init__(self):
        if self.method not in METHODS:
            raise ParameterError(f"unknown integration method {self.method!r} (known: {', '.join(METHODS)})")
        object.__setattr__(self, "method", str(self.method))
        self._number("h", 1e-7, 1e-2, "step h must be within 1e-07..0.01 s")
        self._number("t_max", 1e-6, 600.0, "t_max must be within 0..600 s (a stroke that has not arrived by then ends)")
        self._number("rtol", 1e-12, 1e-2, "rtol must be within 1e-12..1e-2")
        c = self.chunk
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)) or not 1 <= c <= 1_000_000:
            raise ParameterError(f"chunk must be a whole number within 1..1000000, got {c!r}")
        object.__setattr__(self, "chunk", int(c))

    def _number(self, name, lo, hi, what) -> None:
        """Field ``name`` a number within lo..hi (a numpy scalar or 0-d array its one value),
        stored as a float."""
        v = _one(getattr(self, name))
        object.__setattr__(self, name, _number(name, v, lo, hi, f"{what}"))

    @property
    def adaptive(self) -> bool:
        return self.method in ADAPTIVE_METHODS

    def but(self, **changes) -> "Solver":
        """A copy with ``changes`` (checked as a new one is)."""
        return _but(self, changes)


#: (field, what a value must be, lo, hi) for the numeric options
_RANGES = (("hold", "hold after the arrival must be within 0..600 s", 0.0, 600.0),
           ("latch", "latch delay must be within 0..10 s", 0.0, 10.0),
           ("turn_back", "turn_back must be a distance within 0..1 m", 0.0, 1.0))


def _but(value, changes):
    """``value`` (a frozen dataclass) with ``changes``, an unknown field refused by name."""
    known = [f.name for f in fields(value)]
    unknown = sorted(set(changes) - set(known))
    if unknown:
        raise ParameterError(f"{type(value).__name__} has no {', '.join(unknown)} (its fields: {', '.join(known)})")
    return replace(value, **changes)


def _one(v):
    """A numpy scalar or a 0-d array is its one value."""
    return v.item() if isinstance(v, (np.generic, np.ndarray)) and np.ndim(v) == 0 else v


@dataclass(frozen=True)
class StrokeOptions:
    """What a stroke does after it arrives, and how it may end early.

    ``hold`` [s]: after the arrival the positioning signal is held this long and every impact on
    either stop is counted (``impacts``, ``max_impact``, ``travel_back``).  ``latch`` [s] (event
    mode): for the first ``latch`` seconds of the hold the valve stays as it was (a sampled
    controller sees the arrival only at its next scan: its period plus its latency is the latest).
    ``turn_back`` [m] > 0 (adaptive methods): a stroke that has travelled back that far before
    arriving stops there, not arrived.  ``impacts_only`` (adaptive methods): of the hold only its
    impacts are wanted; it ends once the piston rests pinned on its stop.

    With an adaptive method each may be one value a stroke (a sequence; stored as a tuple): the
    strokes of one cylinder from one start state then share their steps whatever they ask of the
    hold.  A fixed-step method takes one value for the whole batch (one a stroke, all equal, is
    that value).  ``latch`` is the event mode's: with a sampled controller it is refused (the
    controller's scan is its latch)."""

    hold: float | tuple = 0.0
    latch: float | tuple = 0.0
    turn_back: float | tuple = 0.0
    impacts_only: bool | tuple = False

    def __post_init__(self):
        vals = {name: _one(getattr(self, name)) for name in ("hold", "latch", "turn_back", "impacts_only")}
        per = any(np.ndim(v) > 0 for v in vals.values())
        for name, what, lo, hi in _RANGES:
            v = vals[name]
            if per and np.ndim(v) > 0:
                a = np.asarray(v)
                if a.ndim > 1 or a.dtype.kind not in "iuf":
                    raise ParameterError(f"{name} per stroke must be numbers (one value or one a stroke), got {v!r}")
                a = a.astype(np.float64).reshape(-1)
                bad = ~(np.isfinite(a) & (a >= lo) & (a <= hi))
                if bad.any():
                    _number(name, float(a[np.argmax(bad)]), lo, hi, what)
                vals[name] = tuple(a.tolist())
            else:
                vals[name] = _number(name, v, lo, hi, what)
        v = vals["impacts_only"]
        if per and np.ndim(v) > 0:
            a = np.asarray(v)
            if a.ndim > 1 or a.dtype.kind != "b":
                raise ParameterError(f"impacts_only per stroke must be True or False (one value or one a stroke), "
                                     f"got {v!r}")
            vals["impacts_only"] = tuple(a.reshape(-1).tolist())
        elif not isinstance(v, (bool, np.bool_)):
            raise ParameterError(f"impacts_only must be True or False, got {v!r}")
        else:
            vals["impacts_only"] = bool(v)
        for name, v in vals.items():
            object.__setattr__(self, name, v)

    @property
    def per_stroke(self) -> bool:
        """True where any option is given one value a stroke."""
        return any(isinstance(getattr(self, n), tuple) for n in ("hold", "latch", "turn_back", "impacts_only"))

    def but(self, **changes) -> "StrokeOptions":
        """A copy with ``changes`` (checked as a new one is)."""
        return _but(self, changes)

    def values(self) -> tuple:
        """(hold, latch, turn_back, impacts_only)."""
        return (self.hold, self.latch, self.turn_back, self.impacts_only)

    def broadcast(self, n: int) -> "StrokeOptions":
        """One value a stroke for n strokes (each option refused by name where it has another
        length than 1 or n)."""
        return StrokeOptions(*self.arrays(n))

    def take(self, rows) -> "StrokeOptions":
        """The strokes ``rows`` of options given one a stroke, as one value where they are all the
        same (every kernel takes that), one a stroke otherwise (the adaptive kernel's)."""
        out = []
        for v in self.values():
            if not isinstance(v, tuple):
                out.append(v)
                continue
            a = np.asarray(v)[rows]
            out.append(a[0].item() if a.size and np.all(a == a[0]) else a)
        return StrokeOptions(*out)

    def part(self, a: int, b: int) -> "StrokeOptions":
        """Strokes a..b of options that are one value or one a stroke."""
        return StrokeOptions(*(v[a:b] if isinstance(v, tuple) else v for v in self.values()))

    def arrays(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """hold, latch, turn_back and impacts_only broadcast to n strokes (float, float, float, bool
        arrays), each refused by name where it has another length than 1 or n."""
        out = []
        for name, dt in (("hold", np.float64), ("latch", np.float64), ("turn_back", np.float64),
                         ("impacts_only", np.bool_)):
            a = np.asarray(getattr(self, name), dtype=dt).reshape(-1)
            if a.size not in (1, n):
                raise ParameterError(f"{name} takes one value or one for each of the {n} strokes, got {a.size}")
            out.append(np.ascontiguousarray(np.broadcast_to(a, (n,))))
        return tuple(out)

    def rows(self, n: int) -> np.ndarray:
        """The options as the kernels' entries take them: an (n, NOPT) array, a row a stroke
        (columns plant.layout.OP_*: hold, latch, turn_back, impacts_only as 0 or 1)."""
        from .layout import NOPT, OP_HOLD, OP_IMPACTS_ONLY, OP_LATCH, OP_TURN_BACK
        hold, latch, turn_back, impacts_only = self.arrays(n)
        out = np.empty((n, NOPT))
        out[:, OP_HOLD], out[:, OP_LATCH], out[:, OP_TURN_BACK] = hold, latch, turn_back
        out[:, OP_IMPACTS_ONLY] = impacts_only
        return out

    def for_fixed_step(self, method: str) -> "StrokeOptions":
        """The one value of each option for a fixed-step method's batch: several values a stroke,
        or a turn_back or impacts_only at all, are refused by name (they are the adaptive methods')."""
        one = {}
        for name in ("hold", "latch", "turn_back", "impacts_only"):
            v = getattr(self, name)
            if isinstance(v, tuple):
                if len(set(v)) > 1:
                    raise ParameterError(f"{name} per stroke is a feature of the adaptive methods "
                                         f"({', '.join(ADAPTIVE_METHODS)}), not of {method!r}: one value for the batch")
                v = v[0]
            one[name] = v
        for name in ("turn_back", "impacts_only"):
            if one[name]:
                raise ParameterError(f"{name} is a feature of the adaptive methods ({', '.join(ADAPTIVE_METHODS)}), "
                                     f"not of {method!r}")
        return StrokeOptions(**one)


#: the defaults, one object each
DEFAULT_SOLVER = Solver()
NO_OPTIONS = StrokeOptions()
