"""The valve types, one home for their names and codes.

Every layer speaks of the same valves: the plant's model (``CylinderParams.valve``, the
kernels' connections), the controller's outputs (which solenoids a wanted position needs) and a
table image (made for one valve, ``metadata.params.valve``).  The codes are the numbers the
model and the image hold; the names are what a user writes (``--valve``, ``--param valve=5/2``).
"""
from __future__ import annotations

import math
import numbers

from .errors import ParameterError

__all__ = ["VALVE_TYPES", "VALVE_NAMES", "valve_code", "describe_valves", "PORT_VALVES", "PORTS", "PORT_BITS",
           "port_state", "port_name", "port_valves", "PORT_SIGNALS", "port_mirror", "port_signals",
           "port_state_of_signals", "SpeedRule", "parse_phase", "phase_text", "braking_curve"]

#: valve type name -> code.  Codes 0-3 are one directional valve (a spool); 4 is the
#: independent-port topology: a 2/2 valve from each chamber to the supply and to the exhaust,
#: and an optional cross-over 2/2 valve between the chambers.
VALVE_TYPES = {"4/2": 0, "5/2": 1, "5/3-closed": 2, "5/3-exhaust": 3, "2/2": 4}
#: the independent-port topology's code
PORTS = 4
#: its valves, in the order of their bits in a state (chamber 1 to the supply, chamber 1 to the
#: exhaust, chamber 2 to the supply, chamber 2 to the exhaust, chamber 1 to chamber 2)
PORT_VALVES = ("S1", "E1", "S2", "E2", "X")
#: valve name -> its bit in a state (the state is the sum of the open valves' bits)
PORT_BITS = {name: 1 << i for i, name in enumerate(PORT_VALVES)}
_CHAMBER = {"S": 0, "E": 1, "C": None}
#: code -> valve type name
VALVE_NAMES = {v: k for k, v in VALVE_TYPES.items()}


def describe_valves() -> str:
    """'0 (4/2), 1 (5/2), 2 (5/3-closed), 3 (5/3-exhaust)', for messages."""
    return ", ".join(f"{code} ({name})" for code, name in VALVE_NAMES.items())


def valve_code(value, field: str = "valve") -> int:
    """The code of a valve given by name (case and spaces aside) or by code; ParameterError
    naming ``field`` otherwise."""
    if isinstance(value, int) and not isinstance(value, bool) and value in VALVE_NAMES:
        return value
    code = VALVE_TYPES.get(str(value).strip().lower()) if isinstance(value, str) else None
    if code is None:
        raise ParameterError(f"{field} must be one of {', '.join(VALVE_TYPES)}, got {value!r}")
    return code


def port_state(value, field: str = "state") -> int:
    """The code of an independent-port valve state: two letters, one a chamber (chamber 1
    first), ``S`` supplied, ``E`` exhausted, ``C`` closed, then ``X`` if the cross-over valve
    is open: ``"SE"`` is a 4/2's extend position, ``"CE"`` chamber 1 cut off with chamber 2 to
    the exhaust, ``"CCX"`` both closed to the reservoirs and connected to each other.  A code
    (0..31) is taken as it is, unless it opens a chamber to the supply and the exhaust at once."""
    if isinstance(value, int) and not isinstance(value, bool):
        code = value
    elif isinstance(value, str):
        t = value.strip().upper()
        if not (len(t) in (2, 3) and t[0] in _CHAMBER and t[1] in _CHAMBER and (len(t) == 2 or t[2] == "X")):
            raise ParameterError(f"{field} must be two letters of S (supplied), E (exhausted), C (closed), chamber 1 "
                                 f"first, then X if the cross-over is open (e.g. SE, CE, CCX), got {value!r}")
        code = 0
        for i, letter in enumerate(t[:2]):
            k = _CHAMBER[letter]
            if k is not None:
                code |= 1 << (2 * i + k)
        if len(t) == 3:
            code |= PORT_BITS["X"]
    else:
        raise ParameterError(f"{field} must be a state name (e.g. SE, CE, CCX) or a code, got {value!r}")
    if not 0 <= code < 32:
        raise ParameterError(f"{field} must be a state code within 0..31, got {value!r}")
    for i in (1, 2):
        if code & PORT_BITS[f"S{i}"] and code & PORT_BITS[f"E{i}"]:
            raise ParameterError(f"{field} {value!r} opens chamber {i} to the supply and the exhaust at once "
                                 "(it blows supply air straight to the exhaust)")
    return code


def port_name(code: int) -> str:
    """The name of a state code (:func:`port_state`'s inverse)."""
    code = int(code)
    out = ""
    for i in (1, 2):
        out += "S" if code & PORT_BITS[f"S{i}"] else "E" if code & PORT_BITS[f"E{i}"] else "C"
    return out + ("X" if code & PORT_BITS["X"] else "")


def port_valves(code: int) -> tuple[bool, ...]:
    """Which of :data:`PORT_VALVES` a state opens (the solenoid outputs, in that order)."""
    return tuple(bool(int(code) & (1 << i)) for i in range(len(PORT_VALVES)))


#: the ValveCommand signal of each of :data:`PORT_VALVES` (its solenoid output)
PORT_SIGNALS = tuple(f"Valve{name}" for name in PORT_VALVES)


def port_mirror(code: int) -> int:
    """A port state with the chambers swapped (S1 <-> S2, E1 <-> E2; the cross-over stays): the
    state of the other direction's program."""
    c = int(code)
    return ((c >> 2) & 3) | ((c & 3) << 2) | (c & PORT_BITS["X"])


def port_signals(code: int) -> dict:
    """The solenoid signals of a state code (the ValveCommand frame's ``Valve*`` outputs)."""
    return {sig: int(on) for sig, on in zip(PORT_SIGNALS, port_valves(code))}


def port_state_of_signals(values: dict) -> int:
    """The state code the ``Valve*`` solenoid signals of a ValveCommand frame command; a
    ParameterError naming the chamber whose supply and exhaust valves are both on."""
    code = sum(PORT_BITS[name] for name, sig in zip(PORT_VALVES, PORT_SIGNALS) if int(values.get(sig, 0)))
    for i in (1, 2):
        if code & PORT_BITS[f"S{i}"] and code & PORT_BITS[f"E{i}"]:
            raise ParameterError(f"ValveS{i} and ValveE{i} both on (chamber {i} to the supply and the exhaust at once)")
    return code


# -- a phase that sees the speed -------------------------------------------------------------------
#: the limits of a speed rule's braking curve: the speed at the stop [m/s], the deceleration
#: [m/s^2], the lead [s] (how far ahead it takes the speed, at the acceleration estimate)
RULE_SPEED = (1e-3, 5.0)
RULE_DECEL = (0.0, 200.0)
RULE_LEAD = (0.0, 0.1)


class SpeedRule(tuple):
    """A phase's speed rule: at each scan of the phase the valve takes ``state`` while the piston
    is faster (along its travel) than the braking curve ``sqrt(v_stop^2 + 2 decel d)`` (d: the
    distance left to the stroke's stop; 0 past it), and the phase's own state otherwise: the
    controller brakes on a curve that ends at ``v_stop`` on the stop, decided from the
    kinematics frame's position and velocity.  With a ``lead`` [s] the speed it compares is the
    one ``lead`` ahead at the controller's acceleration estimate (``v + lead * a``, ``a`` from
    the velocities of the last two kinematics frames, as the compensating controller estimates
    it): a valve whose chamber takes milliseconds to build or lose its pressure is switched back
    before the piston has been braked below the curve, not after.  Written ``CE>CS@0.03:1.5``
    (phase CE; CS above the curve to 0.03 m/s with 1.5 m/s^2) or ``CE>CS@0.03:1.5:0.01`` (a
    10 ms lead)."""

    __slots__ = ()

    def __new__(cls, state, v_stop, decel, lead=0.0, *, field: str = "speed rule"):
        if isinstance(state, str) and state.strip().isascii() and state.strip().isdigit():
            state = int(state.strip())
        code = port_state(state, f"{field} state")
        from .face import signal_range
        top = min(RULE_SPEED[1], signal_range("PlantKinematics", "Velocity")[1])   # (above the wire's: never fires)
        for name, v, (lo, hi), unit in (("speed at the stop", v_stop, (RULE_SPEED[0], top), "m/s"),
                                        ("deceleration", decel, RULE_DECEL, "m/s^2"),
                                        ("lead", lead, RULE_LEAD, "s")):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (v == v and lo <= float(v) <= hi):
                raise ParameterError(f"{field}: the braking curve's {name} must be a number within {lo:g}..{hi:g} "
                                     f"{unit}, got {v!r}")
        return super().__new__(cls, (code, float(v_stop), float(decel), float(lead)))

    def __getnewargs__(self):
        # pickle and copy rebuild it from its four fields (a tuple's default passes the tuple
        # whole, which __new__ refuses): a rule travels to Dask workers and node processes
        return tuple(self)

    @property
    def state(self) -> int:
        return self[0]

    @property
    def v_stop(self) -> float:
        return self[1]

    @property
    def decel(self) -> float:
        return self[2]

    @property
    def lead(self) -> float:
        return self[3]

    def mirror(self) -> "SpeedRule":
        """The rule of the other direction's program (its state's chambers swapped)."""
        return SpeedRule(port_mirror(self.state), self.v_stop, self.decel, self.lead)

    def fires(self, ds: float, position: float, velocity: float, accel: float, stop: float) -> bool:
        """Whether the rule's state is taken at a scan: the piston at ``position`` [m] moving at
        ``velocity`` [m/s] with the acceleration estimate ``accel`` [m/s^2], travelling in the
        sense ``ds`` (+1 extending, -1 retracting) to ``stop`` [m], is faster along its travel
        than the curve (``plant._sampled._rule_signal`` decides the same, in the same order of
        operations)."""
        return ds * (velocity + self.lead * accel) > braking_curve(self.v_stop, self.decel, ds * (stop - position))

    def text(self) -> str:
        """``CS@0.03:1.5`` (``CS@0.03:1.5:0.01`` with a lead): the numbers as Python writes them
        back exactly (a controller given the text runs the same curve to the bit)."""
        return f"{port_name(self.state)}@{_short(self.v_stop)}:{_short(self.decel)}" + \
            (f":{_short(self.lead)}" if self.lead else "")


def _short(v: float) -> str:
    """A float written back exactly, without a trailing ``.0`` (1.5 -> '1.5', 2.0 -> '2')."""
    r = repr(float(v))
    return r[:-2] if r.endswith(".0") else r


def braking_curve(v_stop: float, decel: float, dist: float) -> float:
    """The speed a speed rule allows at ``dist`` [m] before the stop (:class:`SpeedRule`); the
    sampled kernel (``plant._sampled._rule_signal``) computes the same expression."""
    return math.sqrt(v_stop * v_stop + 2.0 * decel * max(dist, 0.0))


def parse_phase(value, field: str = "phase"):
    """(state code, SpeedRule or None) of a phase written ``SE``, a code, or ``CE>CS@0.03:1.5``
    (:class:`SpeedRule`); ParameterError naming ``field`` and what is wrong."""
    if isinstance(value, str) and value.strip().isascii() and value.strip().isdigit():
        value = int(value.strip())
    if not isinstance(value, str) or ">" not in value:
        return port_state(value, field), None
    own, _, rule = value.partition(">")
    state, at, curve = rule.partition("@")
    nums = curve.split(":")
    if not at or len(nums) not in (2, 3):
        raise ParameterError(f"{field} {value!r}: a speed rule is STATE>BRAKE@V_STOP:DECEL[:LEAD] (e.g. CE>CS@0.03:1.5: "
                             "CE, and CS while faster than the curve to 0.03 m/s at the stop with 1.5 m/s^2; "
                             "CE>CS@0.03:1.5:0.01 compares the speed 10 ms ahead)")
    try:
        v_stop, decel, lead = (_number(n) for n in nums + ["0"] * (3 - len(nums)))
    except ValueError:
        raise ParameterError(f"{field} {value!r}: the speed at the stop, the deceleration and the lead are numbers "
                             "(m/s, m/s^2, s)") from None
    own = own.strip()
    code, r = port_state(int(own) if own.isascii() and own.isdigit() else own, field), \
        SpeedRule(state.strip(), v_stop, decel, lead, field=f"{field} {value!r}")
    if r.state == code:
        raise ParameterError(f"{field} {value!r}: the speed rule's state is the phase's own ({port_name(code)}): "
                             "it would do nothing")
    return code, r


def _number(text: str) -> float:
    """A number of a rule's text: a decimal as written (no digit-group underscores, which
    ``float`` would take)."""
    t = text.strip()
    if "_" in t:
        raise ValueError(t)
    return float(t)


def phase_text(state: int, rule=None) -> str:
    """A phase as :func:`parse_phase` reads it."""
    return port_name(state) + ("" if rule is None else ">" + SpeedRule(*rule).text())
