"""Tables of switching programs (issue 21 item 4): a program template's coordinates over the
grid, found by the 4/2 table's own search, bound, proof and falsification.

**The rule.**  A program's braking coordinate (the start of its braking phase: ``cutoff``'s xb,
where chamber 2 is closed and the piston brakes on the air it traps) has the knife edge that the
4/2's braking start has: a few tenths of a millimetre early and the piston stops short and turns
back.  The table finds it per node exactly as it finds the 4/2's x1 (the cliff, the target
velocity, the late window, the clearance; :mod:`tools.table.entries`).  Every coordinate before
it (``cutoff``'s xc, where chamber 1 is cut off the supply) lies a stated fraction of the travel
before it (:attr:`ProgramRule.gap`, one per direction); a coordinate after it, where the
template has one (the ``4/2`` template's braking end), is the braking end, to the end of the
stroke or ``GridSpec.braking_end`` before it.  The whole program therefore moves with its braking
coordinate: the bound's and the search's strokes (braking earlier, later, nearer the cliff) move
every coordinate together.  The controller, which sees each coordinate in a scan of its own,
switches each late on its own: the proof's and the falsification's late strokes are every
corner of that lateness (each coordinate on time or late by the late window times its speed: the
stroke's top speed up to the braking coordinate, the braking end's own crossing speed after it;
:meth:`ProgramRule.shifted`), and a point that turns back at a corner lowers its cell by that
corner's cliff.

**Between the nodes.**  The controller interpolates each coordinate's distance from the end its
stroke runs to.  The cutoff's distance is the braking coordinate's plus ``gap`` times the travel,
which is linear in the stroke, so its interpolation is the rule's value at the interpolated
braking coordinate (trilinear interpolation is exact for what is linear in each axis), up to the
image's micrometre rounding of each node (under 1 um): the guarantee over the braking coordinate
is the program's.  The proof and the falsification run the program with that rule.

**Robust tables of programs** (an uncertainty set, :mod:`tools.robust`) are the 4/2's robust
tables with this rule: each node's braking coordinate the latest cliff over the set's plants,
the bound, the proof and the falsification over every plant; their strokes run as program tasks
of :mod:`tools.distribute` (here or on a cluster).

**What is not in it (yet).**  Templates with a speed rule (``cutoff-curve``,
``cutoff-curve-trap``: a sampled controller decides their braking) are refused by name; the
cutoff's gap is the user's (``--gap``), not optimised per node for the air (the per-node air
optimisation, ``pneumohil optimize --objective air``, takes 25-50 min a cylinder).  The hold after the arrival is checked by the impacts the proof counts over the settle
and by its holding force, bounded over each cell from the nodes and the proof's points with a
stated safety factor on their departure from the interpolation (:func:`tools.table.proof.hold_bound`:
an estimate from samples, as the cliff's curvature is, not a proof).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dbc.errors import ParameterError, TableError
from dbc.valves import PORTS, port_name, port_state
from firmware_sim.table import CoordinateTable

__all__ = ["ProgramRule", "TABLE_TEMPLATES", "ProgramView", "program_view", "program_image"]

#: the templates a table can hold: (template, its default gap, the retract's template where none
#: is given).  The gap is a fraction of the travel, from each coordinate before the braking
#: coordinate to the next: ``cutoff`` cuts chamber 1 off the supply a fifth of the travel before
#: it closes chamber 2.  Measured on the paper's cylinder from rest, braking at its cliff:
#: 11.3 NL an extend at 0.2 and 9.5 NL at 0.3, the trapped air holding 1100 and 560 N beyond the
#: load.  ``cutoff`` (braking to the arrival) at 0.3: the extend's own entries on L 350 and 450 mm
#: (m 350 kg, pm 0.6 MPa, a 300 ms dwell) hit 0.16 and 0.19 m/s, above the 0.15 limit; at 0.2,
#: 0.14 and 0.15; ``cutoff-creep`` at 0.2 with a 0.75 mm braking end, 0.08 and 0.09.  On the
#: default grid cutoff-creep at 0.2 hits 0.172 m/s at L 500 mm, m 250 kg, pm 0.7 MPa at its own
#: entry; at 0.15, 0.123.  The retract's default is the 4/2's: the
#: cutoff's mirror brakes a retract on the air chamber 1 traps, a steep cliff (0.24 m/s at the
#: clearance from it on a 350 mm stroke).
_TEMPLATES = (("cutoff-creep", 0.2, "4/2"), ("cutoff", 0.2, "4/2"), ("4/2", (), "4/2"))
TABLE_TEMPLATES = tuple(t for t, _, _ in _TEMPLATES)


def _default(name: str, column: int):
    return next(row[column] for row in _TEMPLATES if row[0] == name)


def _gap_of(template: str, gap, direction: str, before: int) -> tuple:
    g = _default(template, 1) if gap is None else gap
    g = (g,) if isinstance(g, (int, float)) and not isinstance(g, bool) else g
    if not isinstance(g, (tuple, list)):
        raise ParameterError(f"the {direction} gap must be fractions of the travel, got {gap!r}")
    g = tuple(g)
    if len(g) != before:
        raise ParameterError(f"the {direction} program {template!r} has {before} coordinate(s) before its braking "
                             f"coordinate: its gap takes {before} fraction(s) of the travel, got {g!r}")
    for v in g:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= 0.9:
            raise ParameterError(f"the {direction} gap must be fractions of the travel within 0..0.9, got {v!r}")
    if sum(g) > 0.9:
        raise ParameterError(f"the {direction} gaps add up to {sum(g):g} of the travel: more than 0.9 leaves the "
                             "piston no acceleration")
    return tuple(float(v) for v in g)


def _table_template(name, direction: str):
    from plant.program import TEMPLATES, template
    if not isinstance(name, str) or name not in TEMPLATES:
        raise ParameterError(f"{direction} program {name!r} is no template ({', '.join(TEMPLATES)})")
    p = template(name, direction)
    if p.has_rules:
        raise ParameterError(f"program {name!r} has a speed rule (a sampled controller decides its braking): a table "
                             f"holds position-switched templates only ({', '.join(TABLE_TEMPLATES)})")
    if name not in TABLE_TEMPLATES:
        raise ParameterError(f"program {name!r}: a table holds the templates {', '.join(TABLE_TEMPLATES)} (its "
                             "braking coordinate found as the 4/2's braking start is, the others by a rule from it)")
    return p


@dataclass(frozen=True)
class ProgramRule:
    """Program templates (the extend's, the retract's) and the rule that places their
    coordinates from each braking coordinate (module docstring): ``gap`` (extend, retract), the
    fractions of the travel from each coordinate before the braking coordinate to the next, in
    the order of travel."""

    template: str
    gap: tuple = None             #: (extend, retract): each a fraction or a tuple of them; None: the templates'
    #: the retract stroke's template (None: the template's default, :data:`TABLE_TEMPLATES`); the extend template's
    #: own mirror is named by its own name
    retract: str | None = None
    #: the retract stroke's hold after its arrival, a port state as the retract runs it (chamber 1
    #: first: ``EC``, chamber 1 exhausted, chamber 2 closed on the air it arrived with); None: its
    #: template's (the 4/2's ``ES``, chamber 2 filled to the supply through the dwell)
    retract_hold: str | None = None

    def __post_init__(self):
        _table_template(self.template, "extend")
        retract = _default(self.template, 2) if self.retract is None else self.retract
        _table_template(retract, "retract")
        object.__setattr__(self, "retract", retract)
        if self.retract_hold is not None:
            from dbc.valves import PORT_BITS
            from plant.program import template
            if not isinstance(self.retract_hold, str):
                raise ParameterError(f"retract_hold must be a port state's letters (e.g. EC), got {self.retract_hold!r}")
            code = port_state(self.retract_hold, "retract_hold")
            if code & PORT_BITS["X"]:
                raise ParameterError(f"retract_hold {self.retract_hold!r}: a hold with the cross-over open leaves "
                                     "the chambers to each other, not the end to the air (a hold is S, E or C a "
                                     "chamber)")
            own = int(template(retract, "retract").hold)
            object.__setattr__(self, "retract_hold", None if code == own else port_name(code))
        gap = (None, None) if self.gap is None else self.gap
        if not (isinstance(gap, (tuple, list)) and len(gap) == 2):
            raise ParameterError(f"gap must be (extend, retract), got {gap!r}")
        pe, pr = self.program("extend"), self.program("retract")
        object.__setattr__(self, "gap", (_gap_of(self.template, gap[0], "extend", pe.brake - 1),
                                         _gap_of(retract, gap[1], "retract", pr.brake - 1)))

    @classmethod
    def from_metadata(cls, meta, where: str = "the image") -> "ProgramRule":
        r = meta.get("program_rule") if isinstance(meta, dict) else None
        if not isinstance(r, dict) or not isinstance(r.get("template"), str):
            raise TableError(f"{where} is a table of programs without its rule (metadata program_rule: template, "
                             "gap): it cannot be proved again")
        try:
            return cls(r["template"], (tuple(r.get("gap_extend", ())), tuple(r.get("gap_retract", ()))),
                       r.get("retract_template"), r.get("retract_hold"))
        except (ParameterError, TypeError) as e:
            raise TableError(f"{where}'s program_rule: {e}") from None

    def metadata(self) -> dict:
        return {"template": self.template, "retract_template": self.retract, "gap_extend": list(self.gap[0]),
                "gap_retract": list(self.gap[1]),
                "rule": "each coordinate before the braking coordinate lies gap x travel before the next; "
                        "the braking coordinate is found as the 4/2's braking start; one after it is the braking end"} | (
            {} if self.retract_hold is None else {"retract_hold": self.retract_hold})

    def program(self, direction: str):
        from plant.program import template
        if direction == "retract" and self.retract_hold is not None:
            # template() takes a hold as the template writes it, for the extend stroke: the mirror
            from plant.program import mirror_state
            hold = port_name(mirror_state(port_state(self.retract_hold)))
            return template(self.retract, direction, hold=hold)
        return template(self.template if direction == "extend" else self.retract, direction)

    @property
    def name(self) -> str:
        return self.template if self.retract == self.template else f"{self.template}+{self.retract}"

    @property
    def text(self) -> str:
        """The program as the controller's ``--program`` takes it (the image's program): the
        extend's phases, and after a ``|`` the retract's own where it is not the mirror."""
        from dbc.valves import phase_text, port_name
        from tools.programs import program_text
        if self.retract == self.template and self.retract_hold is None:
            return program_text(self.template, PORTS)
        r = self.program("retract")
        phases = ",".join(("*" if i == r.brake else "") + phase_text(int(c)) for i, c in enumerate(r.states))
        return f"{self.name}={program_text(self.template, PORTS).split('=', 1)[1]}|{phases}/{port_name(int(r.hold))}"

    @property
    def counts(self) -> tuple:
        """Coordinates a stroke: (the extend's, the retract's)."""
        return self.program("extend").ncoords, self.program("retract").ncoords

    def after(self, direction: str = "extend") -> bool:
        """The direction's template has a coordinate after its braking coordinate (the braking end)."""
        p = self.program(direction)
        return p.ncoords > p.brake

    def coords(self, params, direction: str, x1, x2) -> np.ndarray:
        """(n, ncoords) [m]: the program's coordinates for braking coordinates x1 and braking ends
        x2 (n,) of the cylinders ``params`` (a list of CylinderParams, or the strokes' (start, end)
        arrays): the coordinates before x1 by the gaps, clipped to the stroke; the one after,
        where the template has one, x2."""
        x1 = np.asarray(x1, dtype=float).reshape(-1)
        x2 = np.asarray(x2, dtype=float).reshape(-1)
        ext = direction == "extend"
        lo, hi = _ends(params)
        travel = hi - lo
        sgn = 1.0 if ext else -1.0
        cols, c = [], x1.copy()
        for g in reversed(self.gap[0 if ext else 1]):
            c = np.clip(c - sgn * g * travel, lo, hi)
            cols.insert(0, c)
        cols.append(x1)
        if self.after(direction):
            cols.append(x2)
        return np.stack(cols, axis=1)

    def shifted(self, params, direction: str, coords, shift) -> np.ndarray:
        """Program coordinates (n, ncoords) [m] each moved ``shift`` (n, ncoords) [m] later in the
        direction of travel (a sampled controller's lateness, each coordinate's its own: the scan
        it sees a coordinate in is its own), clipped to the stroke and kept in the order of
        travel (a coordinate moved past the next one: the controller switches through both at
        once, the phase between them lasting no travel)."""
        return shifted(params, direction, coords, shift)

    def entries(self, view, params) -> np.ndarray:
        """A table's program entries (.., ke + kr) of its 4/2 view's (.., 4): x1 the braking
        coordinate, x2 the braking end, of the nodes' strokes ``params`` (C order)."""
        shape = view.shape[:3]
        e = view.reshape(-1, 4)
        ce = self.coords(params, "extend", e[:, 0], e[:, 1])
        cr = self.coords(params, "retract", e[:, 2], e[:, 3])
        return np.concatenate([ce, cr], axis=1).reshape(shape + (sum(self.counts),))

    def view_entries(self, entries, params) -> np.ndarray:
        """The 4/2 view (.., 4) of program entries: (braking coordinate, braking end) a direction."""
        k = self.counts[0]
        be, br = self.program("extend").brake - 1, self.program("retract").brake - 1
        shape = entries.shape[:3]
        e = entries.reshape(-1, sum(self.counts))
        lo, hi = _ends(params)
        x2e = e[:, be + 1] if self.after("extend") else hi
        x2r = e[:, k + br + 1] if self.after("retract") else lo
        return np.stack([e[:, be], x2e, e[:, k + br], x2r], axis=1).reshape(shape + (4,))

    def check_spec(self, spec) -> None:
        """What a table of this program cannot be made with, refused by name."""
        for d, name in (("extend", self.template), ("retract", self.retract)):
            if spec.braking_end and not self.after(d):
                raise ParameterError(f"braking_end: the {d} program {name!r} brakes to the arrival (it has no "
                                     "braking end before it; cutoff-creep's xe and the 4/2's x2 are one)")


def shifted(params, direction: str, coords, shift) -> np.ndarray:
    """Switching coordinates (n, ncoords) [m] in the order of travel (a program's, or the 4/2's
    braking start and end) each moved ``shift`` (n, ncoords) [m] later in the direction of
    travel, clipped to the stroke and kept in order (:meth:`ProgramRule.shifted`)."""
    coords = np.asarray(coords, dtype=float)
    shift = np.asarray(shift, dtype=float).reshape(coords.shape)
    if np.any(shift < 0) or not np.all(np.isfinite(shift)):
        raise ParameterError("shift: each coordinate's lateness must be a finite distance >= 0 [m]")
    lo, hi = _ends(params)
    if direction == "extend":
        c = np.minimum(coords + shift, hi[:, None])
        return np.maximum.accumulate(c, axis=1)
    c = np.maximum(coords - shift, lo[:, None])
    return np.minimum.accumulate(c, axis=1)


def program_view(table, rule: "ProgramRule | None" = None):
    """The 4/2 view of a table of programs (a :class:`ProgramView`: x1 each direction's braking
    coordinate, x2 its braking end), which the proof, the bound and the falsification take, or
    the table itself where it is the 4/2's."""
    if table.program is None:
        return table
    rule = ProgramRule.from_metadata(table.metadata) if rule is None else rule
    if rule.text != table.program.strip():
        raise TableError(f"the image's program {table.program!r} is not its rule's template {rule.template!r} "
                         f"({rule.text})")
    params = _node_ends(table)
    view = rule.view_entries(np.asarray(table.entries), params)
    # the proof runs the rule's coordinates: the image's own must be those (to its micrometre
    # rounding), or what the controller runs is not what is proved
    want = rule.entries(view, params)
    off = np.abs(np.asarray(table.entries) - want) > 1.5e-6
    if np.any(off):
        i = tuple(int(v) for v in np.argwhere(off)[0])
        ke = rule.counts[0]
        d, c = ("extend", i[3]) if i[3] < ke else ("retract", i[3] - ke)
        raise TableError(f"the image's {d} coordinate {c + 1} at grid point {i[:3]} is "
                         f"{table.entries[i] * 1e3:.3f} mm, its rule ({rule.template}/{rule.retract}, gaps "
                         f"{list(rule.gap[0])}/{list(rule.gap[1])}) places it at {want[i] * 1e3:.3f} mm: the proof "
                         "would not be of the coordinates the controller runs")
    return ProgramView(table.stroke, table.mass, table.pressure, view, table.control_map, table.sequence,
                       table.metadata, None, rule)


def program_image(view):
    """The table of programs (format version 2) of a :class:`ProgramView` as it now stands."""
    from .image import IMAGE_RESOLUTION
    rule = view.rule
    params = _node_ends(view)
    meta = dict(view.metadata)
    be = meta.pop("braking_end_before_end", None)      # (the 4/2's key: here the entries hold the braking end)
    if be is not None:
        meta["program_rule"] = dict(meta.get("program_rule", {}), braking_end_before_end_m=be)
    # the braking coordinates and ends are the view's, on the image's micrometre grid already (the
    # proof passed them); the coordinates before them, by the rule, to the nearest micrometre
    e = np.round(rule.entries(np.asarray(view.entries), params) / IMAGE_RESOLUTION) * IMAGE_RESOLUTION
    return CoordinateTable(view.stroke, view.mass, view.pressure, e, view.control_map, view.sequence, meta,
                           rule.text).validate()


def _node_ends(table) -> tuple:
    """The nodes' strokes (C order): (start, end) arrays, x01 .. L - x01."""
    x01 = table.x01
    L = np.repeat(np.asarray(table.stroke, dtype=float), len(table.mass) * len(table.pressure))
    return np.full(L.shape, x01), L - x01


def _ends(params) -> tuple:
    if isinstance(params, tuple) and len(params) == 2 and isinstance(params[0], np.ndarray):
        return params
    return (np.array([p.x_start for p in params], dtype=float), np.array([p.x_end for p in params], dtype=float))


@dataclass
class ProgramView(CoordinateTable):
    """A table of programs seen as the 4/2's (x1 the braking coordinate, x2 the braking end a
    direction), with the rule that makes the program of it (:func:`program_view`)."""
    rule: ProgramRule = None
