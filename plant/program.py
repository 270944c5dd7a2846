"""Switching programs: a stroke's control map as an ordered list of phases.

A phase is a valve state held until the piston reaches a position (the last phase: until it
arrives at its stop); after the arrival the program's holding state is held through the dwell.
The paper's braking is the three-phase program of a 4/2 valve (:func:`four_two`): accelerate
up to x1, reverse up to x2, position.  On the independent-port topology (``valve`` 4, one 2/2
valve per chamber and reservoir and an optional cross-over, :mod:`dbc.valves`) a state is a
code such as ``"SE"`` (chamber 1 supplied, chamber 2 exhausted), ``"CE"`` (chamber 1 cut off
from the supply, its air expanding) or ``"CC"`` (both closed: braking on the trapped air), and a
program such as ``SE -> xc -> CE -> xb -> CC -> arrival, hold CE`` cuts the supply early and
brakes on the air the exhaust chamber traps (:data:`TEMPLATES`).

A program is written for one direction in the order of travel; :meth:`Program.mirror` is the same
program for the other direction (chambers swapped).  Its coordinates are the positions where
the phases but the last end (metres, in the order met: ascending extending, descending
retracting).

Usage::

    from plant import CylinderParams
    from plant.program import template, simulate_program
    p = CylinderParams(valve=4)
    prog = template("cutoff", "extend")
    r = simulate_program(p, prog, [0.25, 0.3644])[0]
    r.final_velocity, r.air_supply_nl
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dbc.errors import ParameterError
from dbc.valves import PORT_BITS, PORTS, SpeedRule, parse_phase, phase_text, port_name, port_state

from .layout import _L, _X01
from .params import CylinderParams

__all__ = ["Program", "four_two", "ports_program", "template", "TEMPLATES", "RETRACT_TEMPLATES",
           "simulate_program", "simulate_program_cycle", "mirror_state"]

_DIRECTIONS = ("extend", "retract")


def mirror_state(code: int) -> int:
    """A port state with the chambers swapped (the cross-over stays as it is)."""
    c = int(code)
    b = PORT_BITS
    swap = (("S1", "S2"), ("E1", "E2"), ("S2", "S1"), ("E2", "E1"), ("X", "X"))
    return sum(b[to] for frm, to in swap if c & b[frm])


@dataclass(frozen=True)
class Program:
    """A stroke's switching program (module docstring).

    ``states``: the valve signal of each phase in the order of travel (a spool position 0..1 for
    a directional valve, a state code of :func:`dbc.valves.port_state` for the independent
    ports); ``hold``: the signal held after the arrival; ``brake``: the phase whose start is
    reported as the braking start; ``ports``: the signals are port states (the program runs on
    valve 4 only), else spool positions (the other valve types)."""

    direction: str
    states: tuple
    hold: float
    brake: int = 1
    ports: bool = False
    name: str = ""
    #: a speed rule per phase (None: the phase's state throughout), or () for none at all: the
    #: phase's state, and the rule's state at each scan where the piston is faster than its
    #: braking curve (:class:`dbc.valves.SpeedRule`; the sampled controller only, ports only)
    rules: tuple = ()

    def __post_init__(self):
        if self.direction not in _DIRECTIONS:
            raise ParameterError(f"direction must be one of {_DIRECTIONS}, got {self.direction!r}")
        if not isinstance(self.states, tuple) or not 1 <= len(self.states) <= 8:
            raise ParameterError(f"a program has 1..8 phases (a tuple of valve states), got {self.states!r}")
        for s in self.states + (self.hold,):
            if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) or not np.isfinite(s):
                raise ParameterError(f"a program state is a number (a spool position, or a port state code: "
                                     f"plant.program.ports_program takes names), got {s!r}")
            if self.ports:
                if float(s) != int(s):
                    raise ParameterError(f"a port state is a whole code 0..31, got {s!r}")
                port_state(int(s), "program state")
            elif isinstance(s, bool) or not (isinstance(s, (int, float)) and 0.0 <= s <= 1.0):
                raise ParameterError(f"a directional valve's program state is a spool position 0..1, got {s!r}")
        if isinstance(self.brake, bool) or not isinstance(self.brake, int) or not 0 <= self.brake < len(self.states):
            raise ParameterError(f"brake must be the index of one of the {len(self.states)} phases, got {self.brake!r}")
        if not isinstance(self.rules, tuple) or (self.rules and len(self.rules) != len(self.states)):
            raise ParameterError(f"rules must be () or one entry (a speed rule or None) for each of the "
                                 f"{len(self.states)} phases, got {self.rules!r}")
        if any(r is not None for r in self.rules):
            if not self.ports:
                raise ParameterError("a speed rule switches independent-port states: a program of spool positions "
                                     "has none")
            rules = []
            for i, r in enumerate(self.rules):
                if r is not None and not isinstance(r, SpeedRule) and not (isinstance(r, (tuple, list)) and len(r) in (3, 4)):
                    raise ParameterError(f"rules: phase {i + 1}'s speed rule must be None or (state, speed at the "
                                         f"stop [m/s], deceleration [m/s^2][, lead [s]]), got {r!r}")
                rules.append(r if r is None or isinstance(r, SpeedRule)
                             else SpeedRule(*r, field=f"phase {i + 1}'s speed rule"))
            rules = tuple(rules)
            for i, (st, r) in enumerate(zip(self.states, rules)):
                if r is not None and r.state == int(st):
                    raise ParameterError(f"rules: phase {i + 1}'s speed rule switches to its own state "
                                         f"({port_name(int(st))}): it would do nothing")
            object.__setattr__(self, "rules", rules)
        elif self.rules:
            object.__setattr__(self, "rules", ())

    # -- what it is ----------------------------------------------------------------------------
    @property
    def ncoords(self) -> int:
        """How many coordinates the program takes (the ends of all phases but the last)."""
        return len(self.states) - 1

    @property
    def dsign(self) -> float:
        return 1.0 if self.direction == "extend" else -1.0

    def describe(self) -> str:
        """``SE -> CE -> CC, hold CE`` (ports; a phase with a speed rule ``CE>CS@0.03:1.5``) or
        ``0 -> 1 -> 0, hold 0`` (spool positions)."""
        name = (lambda s: port_name(int(s))) if self.ports else (lambda s: f"{s:g}")
        rules = self.rules or (None,) * len(self.states)
        return " -> ".join(name(s) if r is None else phase_text(int(s), r) for s, r in zip(self.states, rules)) \
            + f", hold {name(self.hold)}"

    @property
    def has_rules(self) -> bool:
        """A phase of it sees the speed (a sampled controller runs it)."""
        return bool(self.rules)

    def rule_map(self) -> np.ndarray:
        """The kernels' speed rules (k + 1, 4) in the regions of :meth:`maps` (rows: the rule's
        state, its speed at the stop, its deceleration, its lead; NaN: no rule, as the hold has
        none)."""
        k = len(self.states)
        out = np.full((k + 1, 4), np.nan)
        for i, r in enumerate(self.rules):
            if r is not None:
                out[i if self.direction == "extend" else k - i] = (float(r.state), r.v_stop, r.decel, r.lead)
        return out

    def uses_crossover(self) -> bool:
        """A state of it (a phase's, the hold's, a speed rule's) opens the cross-over valve."""
        rules = tuple(r.state for r in self.rules if r is not None)
        return self.ports and any(int(s) & PORT_BITS["X"] for s in self.states + (self.hold,) + rules)

    def mirror(self) -> "Program":
        """The same program for the other direction: chambers swapped (a spool position u becomes
        1 - u)."""
        flip = mirror_state if self.ports else (lambda u: 1.0 - u)
        return Program("retract" if self.direction == "extend" else "extend",
                       tuple(float(flip(s)) for s in self.states), float(flip(self.hold)), self.brake,
                       self.ports, self.name, tuple(None if r is None else r.mirror() for r in self.rules))

    def check_cylinder(self, params: CylinderParams) -> None:
        """The program runs on this cylinder's valve, or a ParameterError naming why not."""
        if self.ports != (params.valve == PORTS):
            what = "independent-port states" if self.ports else "spool positions"
            raise ParameterError(f"program {self.name or self.describe()!r} is made of {what}: it runs on "
                                 f"{'valve 2/2 (4)' if self.ports else 'a directional valve (0..3)'}, this "
                                 f"cylinder has valve {params.valve}")
        if self.uses_crossover() and not params.crossover:
            raise ParameterError(f"program {self.name or self.describe()!r} opens the cross-over valve: give the "
                                 "cylinder one (fx or Cx > 0)")

    # -- the kernels' control map ----------------------------------------------------------------
    def rows(self, coords, n=None) -> np.ndarray:
        """Coordinates [m] as rows (k, ncoords): one row, or one a stroke (a flat list is one row,
        unless the program takes one coordinate: then one a stroke); ``n``: the strokes there
        are (k must be 1 or n).  ParameterError naming what is wrong."""
        try:
            C = np.asarray(coords, dtype=np.float64)
        except (TypeError, ValueError):
            raise ParameterError(f"program coordinates must be numbers [m], got {coords!r}") from None
        if C.ndim == 0:
            C = C.reshape(1, 1)
        if C.ndim == 1:
            C = C[None, :] if self.ncoords != 1 or C.size == 1 else C[:, None]
        if C.ndim != 2 or C.shape[1] != self.ncoords or (n is not None and C.shape[0] not in (1, n)):
            each = "" if n is None else f", or one for each of the {n} strokes"
            raise ParameterError(f"program {self.name or self.describe()!r} takes {self.ncoords} coordinates a stroke "
                                 f"(one row{each}), got shape {np.shape(coords)}")
        return C

    def coordinates(self, Q: np.ndarray, coords) -> np.ndarray:
        """(n, ncoords) coordinates checked against the strokes of the parameter rows Q: each
        within the stroke, in the order of travel; ParameterError naming the first bad one."""
        n = Q.shape[0]
        C = np.ascontiguousarray(np.broadcast_to(self.rows(coords, n), (n, self.ncoords)))
        lo = Q[:, _X01]
        hi = Q[:, _L] - Q[:, _X01]
        tol = 1e-12
        for j in range(self.ncoords):
            c = C[:, j]
            bad = ~np.isfinite(c) | (c < lo - tol) | (c > hi + tol)
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ParameterError(f"{self.direction} coordinate {j + 1} of stroke {i} = {c[i] * 1e3:.3f} mm is "
                                     f"outside the stroke [{lo[i] * 1e3:.3f}, {hi[i] * 1e3:.3f}] mm")
        if self.ncoords > 1:
            d = np.diff(C, axis=1) * self.dsign
            bad = np.any(d < -tol, axis=1)
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ParameterError(f"{self.direction} coordinates of stroke {i} "
                                     f"({', '.join(f'{v * 1e3:.3f}' for v in C[i])} mm) are not in the order of "
                                     f"travel ({'ascending' if self.dsign > 0 else 'descending'})")
        return C

    def maps(self, Q: np.ndarray, C: np.ndarray):
        """The kernels' control map for coordinates C (n, ncoords): (surfaces (n, k) ascending,
        the signal per region (k + 1), the terminal region, the braking region, dsign), where k is
        the number of phases and region r holds the piston with r surfaces at or below it."""
        n, k = Q.shape[0], len(self.states)
        if self.direction == "extend":
            surf = np.concatenate([C, (Q[:, _L] - Q[:, _X01])[:, None]], axis=1)
            ymap = np.array(self.states + (self.hold,), dtype=np.float64)
            return np.ascontiguousarray(surf), ymap, k, self.brake, 1.0
        surf = np.concatenate([Q[:, _X01][:, None], C[:, ::-1]], axis=1)
        ymap = np.array((self.hold,) + self.states[::-1], dtype=np.float64)
        return np.ascontiguousarray(surf.reshape(n, k)), ymap, 0, k - self.brake, -1.0


def four_two(direction: str = "extend") -> Program:
    """The paper's program of a directional valve (its Fig. 1): accelerate to x1, reverse the
    chamber pressures to x2, position; hold the positioning signal."""
    acc, brake, pos = (0.0, 1.0, 0.0) if direction == "extend" else (1.0, 0.0, 1.0)
    return Program(direction, (acc, brake, pos), pos, 1, False, "4/2")


def ports_program(direction: str, states: Sequence, hold, *, brake: int = 1, name: str = "",
                  rules: Sequence = ()) -> Program:
    """A program of independent-port states given by name (``"SE"``; with a speed rule
    ``"CE>CS@0.03:1.5"``, :func:`dbc.valves.parse_phase`) or code, written for ``direction``;
    ``rules``: a speed rule (or None) per phase, for phases given as codes."""
    parsed = [parse_phase(s, f"program phase {i + 1}") for i, s in enumerate(states)]
    if isinstance(rules, str) or not isinstance(rules, (tuple, list)):
        raise ParameterError(f"rules must be a sequence with a speed rule (or None) for each phase, got {rules!r}")
    given = tuple(rules) or (None,) * len(parsed)
    if len(given) != len(parsed):
        raise ParameterError(f"rules: one entry (a speed rule or None) for each of the {len(parsed)} phases, "
                             f"got {len(given)}")
    both = [r if g is None else g if r is None else None for (_, r), g in zip(parsed, given)]
    for i, ((_, r), g) in enumerate(zip(parsed, given)):
        if r is not None and g is not None:
            raise ParameterError(f"program phase {i + 1} has a speed rule in its text and in rules: give one")
    return Program(direction, tuple(float(c) for c, _ in parsed), float(port_state(hold, "program hold")), brake,
                   True, name, tuple(both) if any(r is not None for r in both) else ())


#: The program templates of the independent ports, written for the extend stroke (the retract
#: stroke is the mirror): name -> (phases, hold, braking phase, what it does).
TEMPLATES = {
    "4/2": (("SE", "ES", "SE"), "SE", 1,
            "the paper's braking on 2/2 valves: reverse the chambers from x1 to x2"),
    "cutoff": (("SE", "CE", "CC"), "CE", 2,
               "cut chamber 1 off the supply at xc (its air expands), close chamber 2 at xb (brake on its "
               "trapped air); hold on chamber 1's trapped air"),
    "cutoff-creep": (("SE", "CE", "CC", "CE"), "CE", 2,
                     "cutoff, then open chamber 2 to the exhaust again at xe: the piston creeps in on chamber "
                     "1's expanding air"),
    "cutoff-push": (("SE", "CE", "CC", "SE"), "CE", 2,
                    "cutoff, then supply chamber 1 again from xe to the stop (a push over the last millimetres)"),
    "cutoff-counter": (("SE", "CE", "CS", "CE"), "CE", 2,
                       "cutoff, brake with supply air in chamber 2 from xb, exhaust it again at xe and creep in"),
    "expand": (("SE", "CE"), "CE", 1,
               "cut chamber 1 off the supply at xc and let its air expand to the stop (a cylinder whose "
               "cushions brake it; hold on the trapped air)"),
    "expand-push": (("SE", "CE", "SE"), "CE", 1,
                    "expand, then supply chamber 1 again from xe to the stop"),
    "cutoff-curve": (("SE", "CE", "CE>CS@0.03:1.5"), "CE", 2,
                     "cut chamber 1 off the supply at xc; from xr on, at every scan, supply chamber 2 while the "
                     "piston is faster than a braking curve (0.03 m/s at the stop, 1.5 m/s^2), else let it coast "
                     "on chamber 1's air; hold on chamber 1's trapped air (a sampled controller only)"),
    "cutoff-curve-trap": (("SE", "CE", "CE>CS@0.03:1.5"), "CE", 2,
                          "cutoff-curve extending (brake on supply air in chamber 2); retracting, where the load "
                          "drives the piston, brake on the air chamber 1 traps instead: from xr on close it while "
                          "the piston is faster than the curve, else let it vent (RETRACT_TEMPLATES)"),
    "crossover": (("CCX", "SE", "CE"), "CE", 2,
                  "let chamber 2's air over into chamber 1 up to xa (the cross-over valve), then expand"),
}

#: templates whose retract stroke is not the extend's mirror: the retract's own (phases, hold,
#: braking phase), written as for the extend stroke and mirrored like the others (so ``CE>CC``
#: here is the retract's ``EC>CC``: chamber 1 closed above the curve, vented below it)
RETRACT_TEMPLATES = {
    "cutoff-curve-trap": (("SE", "CE", "CE>CC@0.03:1.5"), "CE", 2),
}


def template(name: str, direction: str = "extend", hold=None, curve=None) -> Program:
    """A program of :data:`TEMPLATES` for a direction (the retract stroke's the mirror, or its own
    of :data:`RETRACT_TEMPLATES`); ``hold`` (a state, as the template writes
    it for the extend stroke; the retract stroke mirrors it too) in place of its own; ``curve``
    (speed at the stop [m/s], deceleration [m/s^2][, lead [s]]) in place of its speed rules'
    braking curve."""
    if direction not in _DIRECTIONS:
        raise ParameterError(f"direction must be one of {_DIRECTIONS}, got {direction!r}")
    try:
        states, own, brake, _ = TEMPLATES[name]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown program template {name!r} (known: {', '.join(TEMPLATES)})") from None
    if direction == "retract" and name in RETRACT_TEMPLATES:
        states, own, brake = RETRACT_TEMPLATES[name]
    p = ports_program("extend", states, own if hold is None else hold, brake=brake,
                      name=name if hold is None or port_state(hold) == port_state(own) else
                      f"{name}/hold {port_name(port_state(hold))}")
    if curve is not None:
        if not p.has_rules:
            raise ParameterError(f"curve: template {name!r} has no speed rule")
        if not (isinstance(curve, (tuple, list)) and len(curve) in (2, 3)):
            raise ParameterError(f"curve must be (speed at the stop [m/s], deceleration [m/s^2][, lead [s]]), "
                                 f"got {curve!r}")
        p = Program(p.direction, p.states, p.hold, p.brake, True, p.name,
                    tuple(None if r is None else SpeedRule(r.state, *curve, field="curve") for r in p.rules))
    return p if direction == "extend" else p.mirror()


# -- simulating programs ---------------------------------------------------------------------------
def simulate_program(params, program: Program, coords, *, solver=None, options=None, y0=None, controller=None,
                     valve0=None, progress=None):
    """:func:`plant.simulate_strokes` for a switching program: N strokes of ``program`` with
    coordinates ``coords`` ((ncoords,) or (N, ncoords) [m]); params, coords and y0 broadcast.
    ``valve0`` (sampled mode) defaults to the mirror program's hold.  Returns a
    :class:`plant.StrokeBatch` (its x1 and x2 are the first and last coordinates)."""
    from . import simulate as S
    if not isinstance(program, Program):
        raise ParameterError(f"program must be a plant.program.Program, got {program!r}")
    return S._simulate_program(params, program, coords, solver=S.DEFAULT_SOLVER if solver is None else solver,
                               options=S.NO_OPTIONS if options is None else options, y0=y0, controller=controller,
                               valve0=valve0, progress=progress)


def simulate_program_cycle(params: CylinderParams, extend: tuple, retract: tuple, *, cycles: int = 1,
                           dwell: float = 0.5, settle: float = 0.5, solver=None, controller=None,
                           record: bool = False, first=None):
    """:func:`plant.simulate_cycle` for switching programs: ``extend`` and ``retract`` are each
    (Program, coordinates); the first stroke starts from rest (:func:`plant.initial_state`).
    ``first``: the first stroke's own coordinates [m] (the extend from rest, the extend
    program's; the in-cycle extends run ``extend``'s), as a controller runs the stroke a
    command begins (``firmware --first-extend``); None: ``extend``'s, as before."""
    from . import simulate as S
    return S._program_cycle(params, extend, retract, cycles=cycles, dwell=dwell, settle=settle,
                            solver=S.DEFAULT_SOLVER if solver is None else solver, controller=controller,
                            record=record, first=first)
