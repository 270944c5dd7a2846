"""Dead-time compensation: predict where the piston crosses a switching coordinate, and place
the valve edge early by the valve's dead time and the transport latency.

A controller that switches at its scan instants switches up to one scan period (plus the
latency) after the piston crossed the coordinate; a valve with a dead time switches later still.
A motion controller's cam switch instead predicts the crossing from the measured position,
velocity and an acceleration estimate and puts a *timestamped* edge between two scans
(``ValveCommand.EdgeOffset``).  The prediction here is the constant-acceleration one over the
horizon of one lead time and one scan, made monotone: it never runs through a zero velocity,
so a decelerating piston is predicted to stop, not to come back, and a piston that already
crossed is never predicted to cross again.

Pure arithmetic on floats (no numpy), so that the sampled simulator's compiled copy
(``plant._sampled.predict_crossing``) is the same expression, operation for operation;
``tests/test_learning.py`` holds the two together bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from dbc.errors import ParameterError
from dbc.valves import PORTS

__all__ = ["Compensation", "predict_crossing", "energises", "NO_CROSSING"]

#: what :func:`predict_crossing` returns when the coordinate is not reached within the horizon
NO_CROSSING = math.inf


def predict_crossing(x: float, v: float, a: float, target: float, dsign: float, horizon: float) -> float:
    """Time [s] until the piston at ``x`` [m] moving at ``v`` [m/s] with acceleration ``a``
    [m/s²] reaches ``target`` travelling in ``dsign`` (+1 extend, -1 retract): 0 if it is there
    or past it already, :data:`NO_CROSSING` if not within ``horizon`` seconds (or never: it
    stops short, or moves away without turning back)."""
    gap = dsign * (target - x)
    if gap <= 0.0:
        return 0.0
    w = dsign * v
    al = dsign * a
    disc = w * w + 2.0 * al * gap
    if disc < 0.0:
        return NO_CROSSING           # decelerates to a stop short of the target
    den = w + math.sqrt(disc)
    if den <= 0.0:
        return NO_CROSSING           # moving away and not turning back
    tau = 2.0 * gap / den            # the smaller root, free of cancellation
    if tau > horizon:
        return NO_CROSSING
    return tau


def energises(current: float, target: float, valve_type: int) -> bool:
    """Does moving the valve from ``current`` to ``target`` (spool positions, 0 extend, 1
    retract) energise a solenoid, so that its ``tau_on`` applies (else ``tau_off``)?  The rule
    of ``plant.valve``: on a two-position valve towards retract; on a 5/3 away from the centre."""
    if valve_type >= 2:
        return abs(target - 0.5) > abs(current - 0.5)
    return target > current


@dataclass(frozen=True)
class Compensation:
    """What the controller knows of the delay between its decision and the spool's move.

    latency: from the scan to the plant applying the frame [s] (the bus; 0 in lockstep, where
    the frame's period starts at the scan); tau_on / tau_off: the valve's dead times for an
    edge that energises / de-energises a solenoid [s] (the data sheet's response times);
    valve_type: as ``plant.valve`` numbers them (0: 4/2; 4: the independent ports, whose
    switching program's every coordinate is predicted).
    """

    latency: float = 0.0
    tau_on: float = 0.0
    tau_off: float = 0.0
    valve_type: int = 0

    def validate(self) -> "Compensation":
        for name in ("latency", "tau_on", "tau_off"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 <= v <= 0.2):
                raise ParameterError(f"compensation {name} must be within 0..200 ms, got {v!r} s")
        if self.valve_type not in (0, 1, 2, 3, PORTS):
            raise ParameterError(f"compensation valve type must be 0..{PORTS}, got {self.valve_type!r}")
        return self

    def lead(self, current: float, target: float) -> float:
        """How long before the spool should move the edge must be sent [s].  On the independent
        ports (valve type 4, ``current``/``target`` state codes): the slowest valve the transition
        moves, ``tau_on`` for those it opens, ``tau_off`` for those it closes
        (``plant._sampled._port_lead``, the same expression)."""
        if self.valve_type == PORTS:
            a, b = int(current), int(target)
            tau = 0.0
            if (b & ~a) != 0:
                tau = self.tau_on
            if (a & ~b) != 0 and self.tau_off > tau:
                tau = self.tau_off
            return self.latency + tau
        return self.latency + (self.tau_on if energises(current, target, self.valve_type) else self.tau_off)
