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

:func:`pack` and :func:`unpack` are the one pair that reads and writes it; :func:`unpack`
refuses anything malformed with a :class:`TableError` that names the fault.
"""
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from dbc.errors import TableError

__all__ = ["MAGIC", "FORMAT_VERSION", "HEADER", "TableError", "CoordinateTable", "pack", "unpack",
           "FLASH_ADDRESS", "FIG1_MAP"]

MAGIC = b"PNHT"
FORMAT_VERSION = 1
HEADER = struct.Struct("<4sHHIIIHHHHI")
assert HEADER.size == 32
#: Where the image lives in the controller's flash (Intel HEX files are written at this address).
FLASH_ADDRESS = 0x0800_8000
#: The paper's Fig. 1: (acceleration, braking, positioning) for extend, then retract.
FIG1_MAP = (0, 1, 0, 1, 0, 1)
MAX_POINTS = 100_000
MAX_IMAGE = 16 * 1024 * 1024


@dataclass
class CoordinateTable:
    """Braking coordinates over a grid of stroke, mass and supply pressure (SI: m, kg, Pa)."""

    stroke: np.ndarray         # (nL,) [m]
    mass: np.ndarray           # (nm,) [kg]
    pressure: np.ndarray       # (np,) [Pa]
    entries: np.ndarray        # (nL, nm, np, 4) [m]: extend x1, x2, retract x1, x2
    control_map: tuple = FIG1_MAP
    sequence: int = 1
    metadata: dict = field(default_factory=dict)

    @property
    def x01(self) -> float:
        return float(self.metadata.get("params", {}).get("x01", 0.01))

    def validate(self) -> "CoordinateTable":
        axes = {"stroke": self.stroke, "mass": self.mass, "pressure": self.pressure}
        for name, a in axes.items():
            a = np.asarray(a, dtype=float)
            if a.ndim != 1 or a.size == 0:
                raise TableError(f"{name} axis must be a non-empty list")
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise TableError(f"{name} axis must hold finite positive values")
            if np.any(np.diff(a) <= 0):
                raise TableError(f"{name} axis must be strictly increasing")
        shape = (len(self.stroke), len(self.mass), len(self.pressure), 4)
        e = np.asarray(self.entries, dtype=float)
        if e.shape != shape:
            raise TableError(f"entries have shape {e.shape}, the axes say {shape}")
        if e.size // 4 > MAX_POINTS:
            raise TableError(f"{e.size // 4} grid points is more than {MAX_POINTS}")
        if not np.all(np.isfinite(e)):
            i = np.argwhere(~np.isfinite(e))[0]
            raise TableError(f"entry {tuple(int(v) for v in i[:3])} holds a non-finite coordinate")
        x01 = self.x01
        L = np.asarray(self.stroke, dtype=float)[:, None, None]
        lo, hi = x01 - 1e-9, L - x01 + 1e-9
        names = ("extend x1", "extend x2", "retract x1", "retract x2")
        for j, name in enumerate(names):
            bad = (e[..., j] < lo) | (e[..., j] > hi)
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise TableError(f"{name} at grid point {i} = {e[i + (j,)] * 1e3:.3f} mm is outside the stroke "
                                 f"[{x01 * 1e3:.3f}, {(self.stroke[i[0]] - x01) * 1e3:.3f}] mm")
        if np.any(e[..., 0] > e[..., 1]):
            i = tuple(int(v) for v in np.argwhere(e[..., 0] > e[..., 1])[0])
            raise TableError(f"extend x1 after x2 at grid point {i}")
        if np.any(e[..., 2] < e[..., 3]):
            i = tuple(int(v) for v in np.argwhere(e[..., 2] < e[..., 3])[0])
            raise TableError(f"retract x1 below x2 at grid point {i}")
        if len(self.control_map) != 6 or any(v not in (0, 1) for v in self.control_map):
            raise TableError(f"control map must be six values 0 or 1, got {self.control_map!r}")
        if not 0 <= int(self.sequence) <= 0xFFFFFFFF:
            raise TableError(f"sequence number {self.sequence} does not fit 32 bits")
        return self

    def lookup(self, stroke: float, mass: float, pressure: float) -> tuple[float, float, float, float]:
        """Coordinates [m] for a cylinder between grid points.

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
        dist = np.empty_like(self.entries)
        dist[..., 0:2] = x_end[..., None] - self.entries[..., 0:2]
        dist[..., 2:4] = self.entries[..., 2:4] - x01
        idx, w = [], []
        for a, v in zip((self.stroke, self.mass, self.pressure), q):
            if len(a) == 1:
                idx.append((0, 0))
                w.append(0.0)
                continue
            i = int(np.clip(np.searchsorted(a, v) - 1, 0, len(a) - 2))
            idx.append((i, i + 1))
            w.append((v - a[i]) / (a[i + 1] - a[i]))
        out = np.zeros(4)
        for a_ in (0, 1):
            for b_ in (0, 1):
                for c_ in (0, 1):
                    wt = (w[0] if a_ else 1 - w[0]) * (w[1] if b_ else 1 - w[1]) * (w[2] if c_ else 1 - w[2])
                    if wt:
                        out += wt * dist[idx[0][a_], idx[1][b_], idx[2][c_]]
        end = stroke - x01
        return float(end - out[0]), float(end - out[1]), float(x01 + out[2]), float(x01 + out[3])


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
    meta = json.dumps(table.metadata, sort_keys=True, separators=(",", ":")).encode()
    body = b"".join(a.astype("<u4").tobytes() for a in axes) + ent.astype("<u4").tobytes() \
        + bytes(table.control_map) + struct.pack("<I", len(meta)) + meta
    total = HEADER.size + len(body)
    head = HEADER.pack(MAGIC, FORMAT_VERSION, HEADER.size, total, int(table.sequence), 0,
                       len(table.stroke), len(table.mass), len(table.pressure), 0, 0)
    crc = zlib.crc32(head + body)
    return head[:16] + struct.pack("<I", crc) + head[20:] + body


def unpack(image: bytes) -> CoordinateTable:
    """Parse and check an image; anything malformed raises :class:`TableError` naming it."""
    image = bytes(image)
    if len(image) < HEADER.size:
        raise TableError(f"image is {len(image)} bytes, shorter than its {HEADER.size}-byte header")
    magic, ver, hlen, total, seq, crc, nL, nm, npr, r1, r2 = HEADER.unpack_from(image)
    if magic != MAGIC:
        raise TableError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if ver != FORMAT_VERSION:
        raise TableError(f"format version {ver} is not supported (this controller reads {FORMAT_VERSION})")
    if hlen != HEADER.size:
        raise TableError(f"header length {hlen}, expected {HEADER.size}")
    if total != len(image):
        raise TableError(f"length field says {total} bytes, the image has {len(image)}")
    if total > MAX_IMAGE:
        raise TableError(f"image of {total} bytes exceeds {MAX_IMAGE}")
    check = zlib.crc32(image[:16] + b"\0\0\0\0" + image[20:])
    if check != crc:
        raise TableError(f"CRC mismatch: stored 0x{crc:08X}, computed 0x{check:08X}")
    if r1 or r2:
        raise TableError("reserved header fields are not zero")
    if min(nL, nm, npr) == 0:
        raise TableError("an axis is empty")
    n = nL * nm * npr
    if n > MAX_POINTS:
        raise TableError(f"{n} grid points is more than {MAX_POINTS}")
    off = HEADER.size
    need = off + 4 * (nL + nm + npr) + 16 * n + 6 + 4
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
    entries = take(4 * n).reshape(nL, nm, npr, 4) * 1e-6
    cmap = tuple(image[off:off + 6])
    off += 6
    (mlen,) = struct.unpack_from("<I", image, off)
    off += 4
    if off + mlen != len(image):
        raise TableError(f"metadata length {mlen} does not match the image's remaining {len(image) - off} bytes")
    try:
        meta = json.loads(image[off:off + mlen].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise TableError(f"metadata is not JSON: {e}") from None
    if not isinstance(meta, dict):
        raise TableError("metadata must be a JSON object")
    t = CoordinateTable(stroke, mass, pressure, entries, cmap, seq, meta)
    return t.validate()
