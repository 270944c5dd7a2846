"""The switching-coordinate table image: what the tools write and the controller flashes.

Layout (little-endian; all coordinates as integers in micrometres)::

    offset  size  field
    0       4     magic b"PNHT"
    4       2     format version (1)
    6       2     header length (32)
    8       4     total image length [bytes]
    12      4     sequence number (the newer valid bank wins at boot)
    16      4     CRC-32 (zlib/ISO-HDLC) of the whole image with this field set to 0
    20      2     n_stroke
    22      2     n_mass
    24      2     n_pressure
    26      2     reserved (0)
    28      4     reserved (0)
    32      ...   stroke axis: n_stroke x u32 [um]; mass axis: n_mass x u32 [g];
                  pressure axis: n_pressure x u32 [Pa] (each strictly increasing)
    ...     ...   entries: for every (stroke, mass, pressure), C order, 4 x u32 [um]:
                  extend x1, extend x2, retract x1, retract x2
    ...     6     control map: Y of (acceleration, braking, positioning), extend then retract
    ...     4+n   metadata: u32 length, then UTF-8 JSON (generator, model parameters, margins)

**Format version 2: a table of switching programs** (issue 21; :data:`PROGRAM_FORMAT`).  The
same header, its first reserved field (offset 26, u16) the numbers of coordinates a stroke,
the extend's ke in its low byte and the retract's kr in its high byte (1..7 each); the axes as
above; then for every grid point, C order, (ke + kr) x u32 [um]: the extend program's ke
coordinates in its order of travel (ascending), then the retract's kr (descending); then the
program itself, u16 length and its ASCII text as the controller's ``--program`` takes it
(:func:`firmware_sim.program.parse_program`, e.g. ``cutoff=SE,CE,*CC/CE``: phases, the braking
phase marked, the hold after the arrival; ke + 1 phases, and after a ``|`` the retract's own
kr + 1 where it is not the mirror); then the metadata as above.  There is
no control map: the program is the control map.  A 4/2 table is still written as version 1,
byte for byte as before, and both versions are read; a controller that cannot run a program
(one whose valve is not the independent ports, or that learns) refuses a version 2 image by name.

:func:`pack` and :func:`unpack` are the one pair that reads and writes it; :func:`unpack`
refuses anything malformed with a :class:`TableError` that names the fault, and raises nothing
else whatever the bytes (a CRC is no proof of sense: anyone can compute one).

What an image must be, beyond its layout (:meth:`CoordinateTable.validate`, for ``pack`` and
``unpack`` alike):

* axes of a cylinder that exists (:data:`PLAUSIBLE`): strokes 10 mm .. 2 m, moving masses
  0.1 .. 10 000 kg, supply pressures 0.15 .. 1.6 MPa absolute;
* every coordinate within its own stroke, [x01, L - x01], extend x1 <= x2, retract x1 >= x2, and
  each braking start at least 1 um past its stroke's start (else no acceleration: the piston
  never gets going, the controller starts no stroke and ``table verify`` could not simulate one);
* ``kernel.method`` one of rk4, dopri5 and ``kernel.rtol`` a number (the proof's stroke kernel,
  which ``table verify`` runs again);
* the control map exactly Fig. 1's ``0 1 0 1 0 1``: the controller's program wants the valve
  positions of that map (its ``--valve`` only decides which solenoids give a position) and takes
  no other, so an image that says anything else is refused rather than shown and ignored;
* a sequence number below 0xFFFFFFFF (the largest is reserved, so that a newer table can
  always follow);
* metadata: a JSON object (no NaN or infinity, at most :data:`MAX_JSON_DEPTH` deep, no
  repeated keys) whose known keys (:data:`META_KEYS`, :data:`PARAM_KEYS`) have the right type and
  a plausible value (``params.x01`` from 0.1 mm to below half the shortest stroke; every
  ``params`` value a number; ``params.valve``, where given, a valve type 0..3, and the
  controller takes only a table made for the valve it drives); keys this controller does not
  know are allowed, so that a newer generator can add some.
"""
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from dbc.errors import TableError
from dbc.valves import VALVE_NAMES, describe_valves

__all__ = ["MAGIC", "FORMAT_VERSION", "PROGRAM_FORMAT", "HEADER", "TableError", "CoordinateTable", "pack", "unpack", "check_promise",
           "late_window", "made_from_rest", "FLASH_ADDRESS", "FIG1_MAP"]

MAGIC = b"PNHT"
FORMAT_VERSION = 1
#: the format version of a table of switching programs (module docstring)
PROGRAM_FORMAT = 2
#: the most coordinates a program's stroke has (its phases but the last: firmware_sim.program.MAX_PHASES - 1)
MAX_PROGRAM_COORDS = 7
#: the longest program text an image holds [bytes]
MAX_PROGRAM_TEXT = 1024
HEADER = struct.Struct("<4sHHIIIHHHHI")
assert HEADER.size == 32
#: Where the image lives in the controller's flash (Intel HEX files are written at this address).
FLASH_ADDRESS = 0x0800_8000
#: The paper's Fig. 1: (acceleration, braking, positioning) for extend, then retract.
FIG1_MAP = (0, 1, 0, 1, 0, 1)
MAX_POINTS = 100_000
MAX_IMAGE = 16 * 1024 * 1024
#: the largest sequence number an image may carry (0xFFFFFFFF is reserved: a newer one must fit)
MAX_SEQUENCE = 0xFFFF_FFFE
MAX_JSON_DEPTH = 32
#: axis name -> (unit label, factor SI -> label, low, high [SI])
PLAUSIBLE = {"stroke": ("mm", 1e3, 0.01, 2.0), "mass": ("kg", 1.0, 0.1, 10_000.0),
             "pressure": ("MPa", 1e-6, 0.15e6, 1.6e6)}
#: metadata keys this controller knows: key -> (type, low, high) for numbers [SI], or a type
META_KEYS = {"generator": str, "created": str, "params": dict,
             "target_velocity": (float, 0.0, 10.0), "scan_period": (float, 1e-5, 1.0),
             "latency": (float, 0.0, 1.0), "cliff_clearance": (float, 0.0, 0.1), "settle": (float, 0.0, 60.0),
             "cycle": dict, "entries": dict, "proof": dict, "promise": dict, "guarantee": dict,
             "uncertainty": dict, "kernel": dict,
             # a table made for the compensating controller (timestamped edges): its late window [s]
             "compensated": bool, "late_window": (float, 0.0, 1.0),
             # a table that brakes to a point before the end of the stroke [m] (its entries' x2 say so too)
             "braking_end_before_end": (float, 0.0, 5e-3),
             # a table of programs: the rule that places its coordinates (tools.table.program)
             "program_rule": dict}
#: inside those objects: key -> bool, "whole" (an int >= 0), "list" (of numbers or null), or
#: (low, high) for a number that may also be null
META_NESTED = {"cycle": {"from_rest": bool, "dwell_s": (0.0, 60.0)},
               "proof": {"seed": "whole", "points": "whole", "checks": "whole", "points_per_cell": "whole",
                         "safe": bool, "worst_clearance_mm": (-1e6, 1e6)},
               "promise": {"v_on_time_max_m_s": (0.0, 100.0), "v_late_max_m_s": (0.0, 100.0),
                           "max_impact_m_s": (0.0, 100.0),
                           # a table of programs: the least holding force beyond the load at its nodes, the margin [N]
                           "min_hold_force_n": (-1e7, 1e7), "hold_margin_n": (0.0, 1e6)},
               "entries": {"v_on_time_m_s": "list", "v_late_m_s": "list", "max_impact_m_s": "list",
                           "air_supply_nl": "list", "hold_force_n": "list"},
               # the stroke kernel the proof used, for table verify to prove it again the same way
               "kernel": {"method": frozenset({"rk4", "dopri5"}), "rtol": ("number", 1e-14, 1e-1)}}
#: metadata ``params`` (the model's cylinder, SI): key -> (low, high); x01/x02 also below L/2
PARAM_KEYS = {"k": (1.0, 1.7), "R": (100.0, 1000.0), "Tm": (150.0, 500.0), "Ta": (150.0, 500.0),
              "pa": (0.05e6, 0.15e6), "pm": (0.15e6, 1.6e6), "f1": (1e-9, 1e-2), "f2": (1e-9, 1e-2),
              "F1": (1e-6, 1.0), "F2": (1e-6, 1.0), "x01": (1e-4, 1.0), "x02": (1e-4, 1.0),
              "L": (0.01, 2.0), "m": (0.1, 10_000.0), "P": (-1e6, 1e6)}


@dataclass
class CoordinateTable:
    """Braking coordinates over a grid of stroke, mass and supply pressure (SI: m, kg, Pa)."""

    stroke: np.ndarray         # (nL,) [m]
    mass: np.ndarray           # (nm,) [kg]
    pressure: np.ndarray       # (np,) [Pa]
    #: (nL, nm, np, 4) [m]: extend x1, x2, retract x1, x2; a table of programs (``program``
    #: given): (nL, nm, np, ke + kr), the extend program's ke coordinates, then the retract's kr
    entries: np.ndarray
    control_map: tuple = FIG1_MAP
    sequence: int = 1
    metadata: dict = field(default_factory=dict)
    #: a table of switching programs (format version 2): the program's text, as the controller's
    #: ``--program`` takes it (``NAME=P1,...,Pk/HOLD``); None: the paper's 4/2 (version 1)
    program: str | None = None

    @property
    def format_version(self) -> int:
        return FORMAT_VERSION if self.program is None else PROGRAM_FORMAT

    @property
    def coord_counts(self) -> tuple:
        """Coordinates a stroke, (extend, retract): the 4/2's two (x1, x2) each, or the program's
        (one fewer than each direction's phases)."""
        spec = self.program_spec()
        return (2, 2) if spec is None else spec.counts

    def program_spec(self):
        """The program (:class:`firmware_sim.program.ProgramSpec`) of a table of programs, or
        TableError naming what is wrong with its text; None for a 4/2 table."""
        if self.program is None:
            return None
        from .program import parse_program
        from dbc.errors import ParameterError
        if not isinstance(self.program, str) or not self.program.isascii() or not self.program.strip() \
                or len(self.program) > MAX_PROGRAM_TEXT:
            raise TableError(f"the table's program must be ASCII text of 1..{MAX_PROGRAM_TEXT} characters "
                             f"(NAME=P1,...,Pk/HOLD), got {str(self.program)[:80]!r}")
        try:
            spec = parse_program(self.program, "the table's program")
        except ParameterError as e:
            raise TableError(str(e)) from None
        if not all(c.isalnum() or c in "_+-./" for c in spec.name):
            raise TableError(f"the table's program name {spec.name!r} may hold letters, digits and _+-./ only")
        if spec.all_rules and any(r is not None for r in spec.all_rules):
            raise TableError(f"the table's program {spec.name or self.program!r} has a speed rule: a table holds "
                             "position-switched programs (no bound over a cell exists for a braking a sampled "
                             "controller decides)")
        return spec

    @property
    def valve(self) -> int:
        """The valve type the coordinates were made for (metadata ``params.valve``; 0, the
        paper's monostable 4/2, where the image does not say)."""
        params = self.metadata.get("params") if isinstance(self.metadata, dict) else None
        v = params.get("valve", 0) if isinstance(params, dict) else 0
        return v if type(v) is int else 0

    @property
    def x01(self) -> float:
        """The dead length of chamber 1 the coordinates were made for [m] (metadata
        ``params.x01``; the paper's 10 mm where the image does not say)."""
        params = self.metadata.get("params") if isinstance(self.metadata, dict) else None
        v = params.get("x01", 0.01) if isinstance(params, dict) else 0.01
        return float(v) if _is_number(v) else 0.01

    def validate(self) -> "CoordinateTable":
        axes = {"stroke": self.stroke, "mass": self.mass, "pressure": self.pressure}
        for name, a in axes.items():
            try:
                a = np.asarray(a, dtype=float)
            except (TypeError, ValueError):
                raise TableError(f"{name} axis must be a list of numbers") from None
            if a.ndim != 1 or a.size == 0:
                raise TableError(f"{name} axis must be a non-empty list")
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise TableError(f"{name} axis must hold finite positive values")
            if np.any(np.diff(a) <= 0):
                raise TableError(f"{name} axis must be strictly increasing")
            unit, f, lo, hi = PLAUSIBLE[name]
            bad = (a < lo * (1 - 1e-9)) | (a > hi * (1 + 1e-9))
            if np.any(bad):
                v = float(a[np.argmax(bad)])
                raise TableError(f"{name} axis value {v * f:g} {unit} is outside the plausible "
                                 f"{lo * f:g}..{hi * f:g} {unit}")
        self._validate_metadata()
        spec = self.program_spec()
        counts = (2, 2) if spec is None else spec.counts
        width = sum(counts)
        if spec is not None and not all(1 <= k <= MAX_PROGRAM_COORDS for k in counts):
            raise TableError(f"the table's program {self.program!r} has {counts[0] + 1} phase(s) extending and "
                             f"{counts[1] + 1} retracting: a table holds programs of 2..{MAX_PROGRAM_COORDS + 1} "
                             f"phases (1..{MAX_PROGRAM_COORDS} coordinates a stroke)")
        shape = (len(self.stroke), len(self.mass), len(self.pressure), width)
        e = np.asarray(self.entries, dtype=float)
        if e.shape != shape:
            raise TableError(f"entries have shape {e.shape}, the axes say {shape}"
                             + ("" if spec is None else f" (the program's {counts[0]} + {counts[1]} coordinates)"))
        if e.size // width > MAX_POINTS:
            raise TableError(f"{e.size // width} grid points is more than {MAX_POINTS}")
        if not np.all(np.isfinite(e)):
            i = np.argwhere(~np.isfinite(e))[0]
            raise TableError(f"entry {tuple(int(v) for v in i[:3])} holds a non-finite coordinate")
        x01 = self.x01
        L = np.asarray(self.stroke, dtype=float)[:, None, None]
        lo, hi = x01 - 1e-9, L - x01 + 1e-9
        if spec is not None:
            self._validate_program(counts, e, L, lo, hi)
            self._validate_hold(e.size // width)
            return self._validate_rest()
        names = ("extend x1", "extend x2", "retract x1", "retract x2")
        for j, name in enumerate(names):
            bad = (e[..., j] < lo) | (e[..., j] > hi)
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise TableError(f"{name} at grid point {i} = {e[i + (j,)] * 1e3:.3f} mm is outside the stroke "
                                 f"[{x01 * 1e3:.3f}, {(self.stroke[i[0]] - x01) * 1e3:.3f}] mm")
        # a braking start at the stroke's own start leaves no acceleration: the piston would
        # never get going (the controller starts no stroke, table verify cannot simulate one)
        for j, start, name in ((0, np.broadcast_to(lo + 1e-9 + MIN_ACCELERATION, e[..., 0].shape), "extend x1"),
                               (2, np.broadcast_to(hi - 1e-9 - MIN_ACCELERATION, e[..., 2].shape), "retract x1")):
            bad = (e[..., j] <= start) if j == 0 else (e[..., j] >= start)
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise TableError(f"{name} at grid point {i} = {e[i + (j,)] * 1e3:.3f} mm is at the stroke's start "
                                 f"({(x01 if j == 0 else self.stroke[i[0]] - x01) * 1e3:.3f} mm): no acceleration, "
                                 "the piston would never get going")
        if np.any(e[..., 0] > e[..., 1]):
            i = tuple(int(v) for v in np.argwhere(e[..., 0] > e[..., 1])[0])
            raise TableError(f"extend x1 after x2 at grid point {i}")
        if np.any(e[..., 2] < e[..., 3]):
            i = tuple(int(v) for v in np.argwhere(e[..., 2] < e[..., 3])[0])
            raise TableError(f"retract x1 below x2 at grid point {i}")
        be = self.metadata.get("braking_end_before_end")
        if be is not None:        # what the image says of its braking ends is what its entries hold
            short = np.stack([L - x01 - e[..., 1], e[..., 3] - x01], axis=-1)
            off = np.abs(short - be) > 1.5e-6             # (the image's micrometre grid)
            if np.any(off):
                i = tuple(int(v) for v in np.argwhere(off)[0])
                raise TableError(f"metadata braking_end_before_end = {be * 1e3:g} mm, but at grid point {i[:3]} the "
                                 f"{('extend', 'retract')[i[3]]} braking end is {short[i] * 1e3:.3f} mm before the end")
        return self._validate_rest()

    def _validate_program(self, counts, e, L, lo, hi) -> None:
        """A table of programs: made for the independent ports, each direction's coordinates
        within its stroke, in its order of travel, the first past the stroke's start."""
        from dbc.valves import PORTS
        if self.valve != PORTS:
            raise TableError(f"a table of switching programs is made for the independent ports (valve type {PORTS}, "
                             f"metadata params.valve), this one says {self.valve} "
                             f"({VALVE_NAMES.get(self.valve, '?')})")
        if self.metadata.get("braking_end_before_end") is not None:
            raise TableError("metadata braking_end_before_end is the 4/2 table's; a program's coordinates say "
                             "where its phases end")
        for d, name, sgn in ((0, "extend", 1.0), (1, "retract", -1.0)):
            c = e[..., :counts[0]] if d == 0 else e[..., counts[0]:]
            k = c.shape[-1]
            bad = (c < np.asarray(lo)[..., None]) | (c > np.asarray(hi)[..., None])
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise TableError(f"{name} coordinate {i[3] + 1} at grid point {i[:3]} = {c[i] * 1e3:.3f} mm is "
                                 f"outside the stroke [{self.x01 * 1e3:.3f}, "
                                 f"{(self.stroke[i[0]] - self.x01) * 1e3:.3f}] mm")
            if k > 1 and np.any(sgn * np.diff(c, axis=-1) < 0):
                i = tuple(int(v) for v in np.argwhere(sgn * np.diff(c, axis=-1) < 0)[0])
                raise TableError(f"{name} coordinates at grid point {i[:3]} are not in the order of travel "
                                 f"({'ascending' if sgn > 0 else 'descending'}): coordinate {i[3] + 2} is before "
                                 f"coordinate {i[3] + 1}")
            first = c[..., 0]
            start = np.broadcast_to((lo + 1e-9 + MIN_ACCELERATION) if sgn > 0 else (hi - 1e-9 - MIN_ACCELERATION),
                                    first.shape)
            bad = first <= start if sgn > 0 else first >= start
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise TableError(f"{name} coordinate 1 at grid point {i} = {first[i] * 1e3:.3f} mm is at the "
                                 "stroke's start: the first phase would end before the piston got going")

    def _validate_hold(self, n: int) -> None:
        """A table of programs' holding forces, where it states them: one a node and direction,
        and none below the margin it states (its own figures say it does not hold)."""
        ent = self.metadata.get("entries") if isinstance(self.metadata.get("entries"), dict) else {}
        hold = ent.get("hold_force_n")
        if hold is not None and len(hold) != 2 * n:
            raise TableError(f"metadata entries.hold_force_n has {len(hold)} values, the grid's {n} nodes need "
                             f"{2 * n} (extend and retract)")
        pr = self.metadata.get("promise") if isinstance(self.metadata.get("promise"), dict) else {}
        need = pr.get("hold_margin_n")
        if _is_number(need):
            low = [v for v in (hold or []) + [pr.get("min_hold_force_n")] if _is_number(v) and v < need]
            if low or (hold is not None and None in hold):
                raise TableError(f"the table of programs says it holds an end with "
                                 f"{min(low) if low else 'no'} N beyond the load, below its own margin of {need:g} N")

    def _validate_rest(self) -> "CoordinateTable":
        cmap = tuple(self.control_map)
        if cmap != FIG1_MAP:
            shown = " ".join(str(v) for v in cmap)
            raise TableError(f"control map {shown} is not this valve's: the controller's program wants the "
                             "valve positions of Fig. 1's map 0 1 0 1 0 1 (acceleration, braking, positioning; "
                             "extend then retract) on every valve it drives, and takes no other")
        seq = self.sequence
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= int(seq) <= MAX_SEQUENCE:
            raise TableError(f"sequence number {seq!r} must be a whole number 0..{MAX_SEQUENCE} "
                             "(0xFFFFFFFF is reserved, so that a newer table can always follow)")
        return self

    def _validate_metadata(self) -> None:
        """Types of the known keys, plausibility of their values, plain JSON everywhere."""
        meta = self.metadata
        if not isinstance(meta, dict):
            raise TableError(f"metadata must be a JSON object, got {type(meta).__name__}")
        _plain_json(meta, "metadata", 0)
        for key, rule in META_KEYS.items():
            if key not in meta:
                continue
            v = meta[key]
            if isinstance(rule, tuple):
                _, lo, hi = rule
                if not _is_number(v) or not lo <= v <= hi:
                    raise TableError(f"metadata {key} must be a number within {lo:g}..{hi:g}, got {v!r}")
            elif not isinstance(v, rule):
                raise TableError(f"metadata {key} must be a JSON {_JSON_NAME[rule]}, got {_json_type(v)}")
            for sub_key, sub_rule in META_NESTED.get(key, {}).items():
                if sub_key in v:
                    _check_nested(f"metadata {key}.{sub_key}", v[sub_key], sub_rule)
        params = meta.get("params", {})
        for key, v in params.items():    # the model's cylinder: numbers, every one of them
            if not _is_number(v):
                raise TableError(f"metadata params.{key} must be a number, got {_json_type(v)} {v!r}")
        valve = params.get("valve", 0)
        if isinstance(valve, bool) or not isinstance(valve, int) or valve not in VALVE_NAMES:
            raise TableError(f"metadata params.valve = {valve!r} is no valve type "
                             f"({describe_valves()})")
        L_min = float(np.min(self.stroke))
        for key, (lo, hi) in PARAM_KEYS.items():
            if key not in params:
                continue
            v = params[key]
            if not _is_number(v):
                raise TableError(f"metadata params.{key} must be a number, got {_json_type(v)} {v!r}")
            if key in ("x01", "x02"):
                hi = min(hi, L_min / 2)
            if not lo <= v <= hi or (key in ("x01", "x02") and v >= L_min / 2):
                raise TableError(f"metadata params.{key} = {v!r} is outside the plausible {lo:g}..{hi:g} "
                                 + ("(below half the shortest stroke)" if key in ("x01", "x02") else "(SI)"))
        if "F1" in params and "F2" in params and not params["F2"] < params["F1"]:
            raise TableError(f"metadata params.F2 = {params['F2']!r} must be smaller than F1 = {params['F1']!r}")
        pa = params.get("pa")
        if pa is not None and not float(np.min(self.pressure)) > pa:
            raise TableError(f"pressure axis starts at {float(np.min(self.pressure)) * 1e-6:g} MPa, not above "
                             f"the atmosphere params.pa = {pa * 1e-6:g} MPa")

    def lookup(self, stroke: float, mass: float, pressure: float) -> tuple:
        """Coordinates [m] for a cylinder between grid points: (extend x1, x2, retract x1, x2),
        or a table of programs' ke + kr (the extend's, then the retract's; :meth:`lookup_program`).

        Trilinear interpolation of each coordinate's distance from the end its stroke moves
        towards (extend: from L - x01, retract: from x01), so that braking "to the end" stays at
        the end and a braking distance is carried over to a stroke between the grid's.
        Outside the axes is an error."""
        q = (stroke, mass, pressure)
        for name, a, v in zip(("stroke", "mass", "pressure"), (self.stroke, self.mass, self.pressure), q):
            if not (a[0] - 1e-12 <= v <= a[-1] + 1e-12):
                raise TableError(f"{name} {v:g} is outside the table's axis {a[0]:g}..{a[-1]:g}")
        x01 = self.x01
        x_end = np.asarray(self.stroke, dtype=float)[:, None, None] - x01
        k = self.coord_counts[0]
        dist = np.empty_like(self.entries)
        dist[..., 0:k] = x_end[..., None] - self.entries[..., 0:k]
        dist[..., k:] = self.entries[..., k:] - x01
        idx, w = [], []
        for a, v in zip((self.stroke, self.mass, self.pressure), q):
            if len(a) == 1:
                idx.append((0, 0))
                w.append(0.0)
                continue
            i = int(np.clip(np.searchsorted(a, v) - 1, 0, len(a) - 2))
            idx.append((i, i + 1))
            w.append((v - a[i]) / (a[i + 1] - a[i]))
        out = np.zeros(dist.shape[-1])
        for a_ in (0, 1):
            for b_ in (0, 1):
                for c_ in (0, 1):
                    wt = (w[0] if a_ else 1 - w[0]) * (w[1] if b_ else 1 - w[1]) * (w[2] if c_ else 1 - w[2])
                    if wt:
                        out += wt * dist[idx[0][a_], idx[1][b_], idx[2][c_]]
        end = stroke - x01
        return tuple(float(end - v) for v in out[:k]) + tuple(float(x01 + v) for v in out[k:])

    def lookup_program(self, stroke: float, mass: float, pressure: float) -> tuple[tuple, tuple]:
        """A table of programs' coordinates [m] for a cylinder: (the extend's, the retract's)."""
        if self.program is None:
            raise TableError("a 4/2 table holds braking coordinates, not a program's (lookup)")
        c, k = self.lookup(stroke, mass, pressure), self.coord_counts[0]
        return c[:k], c[k:]


#: a braking start lies at least this far past its stroke's start [m] (else no acceleration: the
#: piston would never get going); the image and the controller's options alike
MIN_ACCELERATION = 1e-6
#: the controller's own limit on a table's promise where it is not told another [m/s] (the bench's)
DEFAULT_MAX_IMPACT = 0.15


def check_promise(table: CoordinateTable, limit: float = DEFAULT_MAX_IMPACT) -> CoordinateTable:
    """Refuse (:class:`dbc.errors.PromiseError`) a table whose promise, its bound on every impact
    (metadata ``promise.max_impact_m_s``), is above ``limit`` [m/s], or whose own proof says it
    is unsafe.  A table that states no promise (made by hand or by an older generator) promises
    nothing and is taken as it is."""
    from dbc.errors import PromiseError
    md = table.metadata if isinstance(table.metadata, dict) else {}
    proof = md.get("proof") if isinstance(md.get("proof"), dict) else {}
    if proof.get("safe") is False:
        raise PromiseError("the table's own proof says it is not safe between its nodes")
    pr = md.get("promise") if isinstance(md.get("promise"), dict) else {}
    v = pr.get("max_impact_m_s")
    if _is_number(v) and v > limit * (1 + 1e-9):
        raise PromiseError(f"the table promises impacts up to {v:g} m/s, above this controller's limit of "
                           f"{limit:g} m/s (--max-impact names another)")
    return table


def late_window(meta) -> float:
    """How late after the piston crosses a coordinate the valve may switch, as the table was made
    for [s]: its ``late_window`` (a table for the compensating controller), else one scan plus
    the latency (the open-loop controller's)."""
    meta = meta if isinstance(meta, dict) else {}
    w = meta.get("late_window")
    if _is_number(w):
        return float(w)
    return float(meta.get("scan_period", 1e-3)) + float(meta.get("latency", 0.2e-3))


def made_from_rest(meta) -> bool:
    """Whether the table was made for strokes from rest (``table generate --from-rest``): its
    proof covers a cycle's first stroke only, not the ones after it."""
    cyc = meta.get("cycle") if isinstance(meta, dict) else None
    return isinstance(cyc, dict) and cyc.get("from_rest") is True


_JSON_NAME = {str: "string", dict: "object", list: "array", bool: "boolean"}


def _is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and np.isfinite(v)


def _json_type(v) -> str:
    return {bool: "boolean", str: "string", dict: "object", list: "array", type(None): "null"}.get(
        type(v), "number" if isinstance(v, (int, float)) else type(v).__name__)


def _check_nested(where: str, v, rule) -> None:
    if rule is bool:
        ok, want = isinstance(v, bool), "true or false"
    elif rule == "whole":
        ok, want = not isinstance(v, bool) and isinstance(v, int) and v >= 0, "a whole number >= 0"
    elif rule == "list":
        ok, want = isinstance(v, list) and all(x is None or _is_number(x) for x in v), "a list of numbers or null"
    elif isinstance(rule, frozenset):
        ok, want = isinstance(v, str) and v in rule, "one of " + ", ".join(sorted(rule))
    elif rule[0] == "number":
        _, lo, hi = rule
        ok, want = _is_number(v) and lo <= v <= hi, f"a number within {lo:g}..{hi:g}"
    else:
        lo, hi = rule
        ok, want = v is None or (_is_number(v) and lo <= v <= hi), f"null or a number within {lo:g}..{hi:g}"
    if not ok:
        raise TableError(f"{where} must be {want}, got {v!r}")


def _plain_json(v, where: str, depth: int) -> None:
    """Plain JSON values only (what json.loads can give, without NaN or infinity), not too deep."""
    if depth > MAX_JSON_DEPTH:
        raise TableError(f"metadata is nested deeper than {MAX_JSON_DEPTH} levels (at {where[:60]})")
    if isinstance(v, dict):
        for k, x in v.items():
            if not isinstance(k, str):
                raise TableError(f"{where}: key {k!r} is not a string")
            _plain_json(x, f"{where}.{k}", depth + 1)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _plain_json(x, f"{where}[{i}]", depth + 1)
    elif isinstance(v, float):
        if not np.isfinite(v):
            raise TableError(f"{where} is {v!r}: JSON has no NaN or infinity")
    elif not (v is None or isinstance(v, (str, bool, int))):
        raise TableError(f"{where} is a {type(v).__name__}, not a JSON value")


def _json_object_pairs(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise TableError(f"metadata repeats the key {k!r}")
        d[k] = v
    return d


def _refuse_constant(name):
    raise TableError(f"metadata holds {name}: JSON has no NaN or infinity")


def _load_metadata(raw: bytes) -> dict:
    """The metadata JSON, strictly: UTF-8, an object, no NaN/Infinity, no repeated keys, not too
    deep (checked before parsing, so that no recursion limit is ever met)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise TableError(f"metadata is not UTF-8: {e}") from None
    depth = deepest = 0
    in_str = esc = False
    for ch in text:              # nesting depth outside strings
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:
                    raise TableError(f"metadata is nested deeper than {MAX_JSON_DEPTH} levels")
        elif ch in "]}":
            depth -= 1
    try:
        meta = json.loads(text, parse_constant=_refuse_constant, object_pairs_hook=_json_object_pairs)
    except TableError:
        raise
    except (ValueError, RecursionError) as e:
        raise TableError(f"metadata is not JSON: {e}") from None
    if not isinstance(meta, dict):
        raise TableError(f"metadata must be a JSON object, got {_json_type(meta)}")
    return meta


def _um(values_m) -> np.ndarray:
    return np.round(np.asarray(values_m, dtype=float) * 1e6).astype(np.int64)


def pack(table: CoordinateTable) -> bytes:
    """The image of a table (validated first; a bad table is refused, never written)."""
    table.validate()
    axes = [_um(table.stroke), np.round(np.asarray(table.mass, dtype=float) * 1e3).astype(np.int64),
            np.round(np.asarray(table.pressure, dtype=float)).astype(np.int64)]
    ent = _um(table.entries).reshape(-1)
    for a in axes + [ent]:
        if np.any(a < 0) or np.any(a > 0xFFFFFFFF):
            raise TableError("a value does not fit an unsigned 32-bit field")
    try:
        meta = json.dumps(table.metadata, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise TableError(f"metadata is not plain JSON: {e}") from None
    if table.program is None:
        middle = bytes(table.control_map)
    else:
        text = table.program.encode("ascii")
        middle = struct.pack("<H", len(text)) + text
    body = b"".join(a.astype("<u4").tobytes() for a in axes) + ent.astype("<u4").tobytes() \
        + middle + struct.pack("<I", len(meta)) + meta
    total = HEADER.size + len(body)
    head = HEADER.pack(MAGIC, table.format_version, HEADER.size, total, int(table.sequence), 0,
                       len(table.stroke), len(table.mass), len(table.pressure),
                       0 if table.program is None else table.coord_counts[0] | table.coord_counts[1] << 8, 0)
    crc = zlib.crc32(head + body)
    return head[:16] + struct.pack("<I", crc) + head[20:] + body


def unpack(image: bytes) -> CoordinateTable:
    """Parse and check an image; anything malformed raises :class:`TableError` naming it, and
    nothing else does (an error the checks below did not foresee is still a refusal)."""
    try:
        return _unpack(image)
    except TableError:
        raise
    except Exception as e:   # the checks are meant to leave none; never let one brick a boot
        raise TableError(f"malformed image ({type(e).__name__}: {e})") from None


def _unpack(image: bytes) -> CoordinateTable:
    image = bytes(image)
    if len(image) < HEADER.size:
        raise TableError(f"image is {len(image)} bytes, shorter than its {HEADER.size}-byte header")
    magic, ver, hlen, total, seq, crc, nL, nm, npr, r1, r2 = HEADER.unpack_from(image)
    if magic != MAGIC:
        raise TableError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if ver not in (FORMAT_VERSION, PROGRAM_FORMAT):
        raise TableError(f"format version {ver} is not supported (this controller reads {FORMAT_VERSION}, the 4/2's "
                         f"braking coordinates, and {PROGRAM_FORMAT}, switching programs)")
    if hlen != HEADER.size:
        raise TableError(f"header length {hlen}, expected {HEADER.size}")
    if total != len(image):
        raise TableError(f"length field says {total} bytes, the image has {len(image)}")
    if total > MAX_IMAGE:
        raise TableError(f"image of {total} bytes exceeds {MAX_IMAGE}")
    check = zlib.crc32(image[:16] + b"\0\0\0\0" + image[20:])
    if check != crc:
        raise TableError(f"CRC mismatch: stored 0x{crc:08X}, computed 0x{check:08X}")
    if r2 or (ver == FORMAT_VERSION and r1):
        raise TableError("reserved header fields are not zero")
    kr, ke = divmod(r1, 256)          # the extend's count in the low byte, the retract's in the high
    if ver == PROGRAM_FORMAT and not (1 <= ke <= MAX_PROGRAM_COORDS and 1 <= kr <= MAX_PROGRAM_COORDS):
        raise TableError(f"a table of programs (format version {PROGRAM_FORMAT}) has 1..{MAX_PROGRAM_COORDS} "
                         f"coordinates a stroke, the header says {ke} extending and {kr} retracting")
    width = 4 if ver == FORMAT_VERSION else ke + kr
    if min(nL, nm, npr) == 0:
        raise TableError("an axis is empty")
    n = nL * nm * npr
    if n > MAX_POINTS:
        raise TableError(f"{n} grid points is more than {MAX_POINTS}")
    off = HEADER.size
    need = off + 4 * (nL + nm + npr) + 4 * width * n + (6 if ver == FORMAT_VERSION else 2) + 4
    if len(image) < need:
        raise TableError(f"image is truncated: {len(image)} bytes, the axes need at least {need}")

    def take(count):
        nonlocal off
        a = np.frombuffer(image, dtype="<u4", count=count, offset=off).astype(np.float64)
        off += 4 * count
        return a
    stroke = take(nL) * 1e-6
    mass = take(nm) * 1e-3
    pressure = take(npr)
    entries = take(width * n).reshape(nL, nm, npr, width) * 1e-6
    program = None
    if ver == FORMAT_VERSION:
        cmap = tuple(image[off:off + 6])
        off += 6
    else:
        cmap = FIG1_MAP
        (plen,) = struct.unpack_from("<H", image, off)
        off += 2
        if not 0 < plen <= MAX_PROGRAM_TEXT or off + plen + 4 > len(image):
            raise TableError(f"program length {plen} is not 1..{MAX_PROGRAM_TEXT} bytes within the image")
        raw = image[off:off + plen]
        off += plen
        if not raw.isascii():
            raise TableError("the table's program text is not ASCII")
        program = raw.decode("ascii")
    (mlen,) = struct.unpack_from("<I", image, off)
    off += 4
    if off + mlen != len(image):
        raise TableError(f"metadata length {mlen} does not match the image's remaining {len(image) - off} bytes")
    meta = _load_metadata(image[off:off + mlen])
    t = CoordinateTable(stroke, mass, pressure, entries, cmap, seq, meta, program).validate()
    if program is not None and (ke, kr) != t.coord_counts:
        raise TableError(f"the header says {ke} coordinates extending and {kr} retracting, the program "
                         f"{program!r} takes {t.coord_counts[0]} and {t.coord_counts[1]}")
    return t
