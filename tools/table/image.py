"""The table's files: its braking starts on the image's micrometre grid, the image as people and
flash tools read it (:func:`write_outputs`: Intel HEX, raw binary, CSV, JSON; all of them or
none) and read back (:func:`read_image`, :func:`load_image`), and its rows in user units."""
from __future__ import annotations

import csv
import io
import json

import numpy as np

from dbc.options import read_input, write_files
from firmware_sim.table import FLASH_ADDRESS, CoordinateTable, TableError, pack, unpack

from .spec import TableResult

__all__ = ["IMAGE_RESOLUTION", "table_rows", "write_outputs", "read_image", "load_image"]


#: the image's resolution of a coordinate [m]: firmware_sim.table stores micrometres
IMAGE_RESOLUTION = 1e-6


def _on_the_image_grid(e: np.ndarray) -> np.ndarray:
    """The braking starts (in place) on the image's micrometre grid, each rounded towards its end
    (braking later: the safe side of the cliff): the table the proof passes is then the image
    that is written and flashed.  (The image rounded to
    the nearest micrometre after the proof: an entry clamped to the clearance went 0.4 um towards
    the cliff, and ``table verify --simulate`` refused the generator's own image.)"""
    q = e / IMAGE_RESOLUTION
    # never past the braking end (kept as it is: the end of the stroke, which the searches'
    # braking distances are measured from)
    e[..., 0] = np.minimum(np.ceil(q[..., 0] - 1e-6), np.floor(q[..., 1] + 1e-6)) * IMAGE_RESOLUTION  # extend: later = larger x
    e[..., 2] = np.maximum(np.floor(q[..., 2] + 1e-6), np.ceil(q[..., 3] - 1e-6)) * IMAGE_RESOLUTION  # retract: later = smaller x
    # a braking start lowered onto a braking end off the grid stays on it (not a roundoff past it)
    e[..., 0] = np.minimum(e[..., 0], e[..., 1])
    e[..., 2] = np.maximum(e[..., 2], e[..., 3])
    return e


ENTRY_FIGURES = (("v_on_time_m_s", "on time"), ("v_late_m_s", "at the latest switching"),
                 ("max_impact_m_s", "largest impact"), ("air_supply_nl", "supply air of the stroke and its dwell"))


def table_rows(table: CoordinateTable) -> list[dict]:
    """One row per grid point, in user units, with the entry's figures where the image has them
    (final velocity on time and at the latest switching, largest impact; extend and retract); a
    table of programs' rows hold each direction's coordinates (``extend_c1_mm`` ...) and the
    holding force beyond the load."""
    figs = table.metadata.get("entries") if isinstance(table.metadata.get("entries"), dict) else {}
    if table.program is not None:
        return _program_rows(table, figs)
    rows = []
    n = 0
    for i, L in enumerate(table.stroke):
        for j, m in enumerate(table.mass):
            for k, p in enumerate(table.pressure):
                e = table.entries[i, j, k]
                row = {"stroke_mm": round(L * 1e3, 3), "mass_kg": round(m, 3), "pressure_mpa": round(p * 1e-6, 6),
                       "extend_x1_mm": round(e[0] * 1e3, 3), "extend_x2_mm": round(e[1] * 1e3, 3),
                       "retract_x1_mm": round(e[2] * 1e3, 3), "retract_x2_mm": round(e[3] * 1e3, 3),
                       "extend_x1_over_L": round(e[0] / L, 6)}
                for key, _ in ENTRY_FIGURES:
                    vals = figs.get(key)
                    ok = isinstance(vals, list) and len(vals) >= 2 * (n + 1)
                    row["extend_" + key] = vals[2 * n] if ok else None
                    row["retract_" + key] = vals[2 * n + 1] if ok else None
                rows.append(row)
                n += 1
    return rows


def _program_rows(table: CoordinateTable, figs: dict) -> list[dict]:
    ke, kr = table.coord_counts
    rows = []
    for n, (L, m, p, e) in enumerate((L, m, p, table.entries[i, j, k]) for i, L in enumerate(table.stroke)
                                      for j, m in enumerate(table.mass) for k, p in enumerate(table.pressure)):
        row = {"stroke_mm": round(L * 1e3, 3), "mass_kg": round(m, 3), "pressure_mpa": round(p * 1e-6, 6)}
        row |= {f"extend_c{c + 1}_mm": round(e[c] * 1e3, 3) for c in range(ke)}
        row |= {f"retract_c{c + 1}_mm": round(e[ke + c] * 1e3, 3) for c in range(kr)}
        for key, _ in ENTRY_FIGURES + (("hold_force_n", "holding force beyond the load"),):
            vals = figs.get(key)
            ok = isinstance(vals, list) and len(vals) >= 2 * (n + 1)
            row["extend_" + key] = vals[2 * n] if ok else None
            row["retract_" + key] = vals[2 * n + 1] if ok else None
        rows.append(row)
    return rows


def write_outputs(result: TableResult, stem: str) -> dict:
    """stem.bin (raw image), stem.hex (Intel HEX at FLASH_ADDRESS), stem.csv, stem.json: all four
    or none (:func:`dbc.options.write_files`)."""
    import bincopy
    image = pack(result.table)
    paths = {"bin": stem + ".bin", "hex": stem + ".hex", "csv": stem + ".csv", "json": stem + ".json"}
    bf = bincopy.BinFile()
    bf.add_binary(image, address=FLASH_ADDRESS)
    rows = table_rows(result.table)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    doc = {"sequence": result.table.sequence, "flash_address": f"0x{FLASH_ADDRESS:08X}",
           "image_bytes": len(image), "metadata": result.table.metadata, "fit": result.fit,
           "entries": rows, "x_critical_mm": np.round(result.x_critical * 1e3, 3).tolist(),
           "proof": None if result.proof is None else {"summary": result.proof.summary(),
                                                       **result.proof.metadata()},
           "seconds": round(result.seconds, 2), "proof_seconds": round(result.proof_seconds, 2)}
    # serialised whole before the file is opened; a value JSON cannot hold (NaN) is null
    text = json.dumps(_json_safe(doc), indent=1, allow_nan=False, default=lambda o: None)
    # the four files as one set: all of them or none (an old set stays whole on a full disk)
    write_files({paths["bin"]: image, paths["hex"]: bf.as_ihex(), paths["csv"]: buf.getvalue(),
                 paths["json"]: text}, "--out")
    return paths


def _json_safe(o):
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def read_image(path: str, option: str = "table") -> bytes:
    """The raw image from a .bin or an Intel HEX file (.hex/.ihex) written at FLASH_ADDRESS, read
    under the file rules (:func:`dbc.options.read_input`: a regular file, bounded)."""
    raw = read_input(path, option)
    if path.lower().endswith((".hex", ".ihex")):
        import bincopy
        bf = bincopy.BinFile()
        try:
            bf.add_ihex(raw.decode("ascii"))
        except Exception as e:
            raise TableError(f"{path}: not a valid Intel HEX file: {e}") from None
        if bf.minimum_address is None:
            raise TableError(f"{path}: the Intel HEX file holds no data")
        if bf.minimum_address != FLASH_ADDRESS:
            raise TableError(f"{path}: image starts at 0x{bf.minimum_address:08X}, expected 0x{FLASH_ADDRESS:08X}")
        from firmware_sim.table import MAX_IMAGE
        span = bf.maximum_address - bf.minimum_address
        if span > MAX_IMAGE:          # a sparse file: a few records far apart would fill memory
            raise TableError(f"{path}: the Intel HEX file spans {span} bytes from 0x{FLASH_ADDRESS:08X}, more than "
                             f"an image's {MAX_IMAGE}")
        return bytes(bf.as_binary())
    return raw


def load_image(path: str, option: str = "table") -> tuple[bytes, CoordinateTable]:
    """The raw image of ``path`` (:func:`read_image`) and the table it holds, checked as the
    controller checks it; a refusal names the file."""
    image = read_image(path, option)
    try:
        table = unpack(image)
        _check_uncertainty(table)
        return image, table
    except TableError as e:
        raise type(e)(f"{path}: {e}") from None


def image_params(table: CoordinateTable):
    """The model's cylinder an image was made for (its metadata ``params`` on the defaults)."""
    from plant import CylinderParams
    return CylinderParams().replace(**{k: float(v) for k, v in table.metadata.get("params", {}).items()
                                       if k in CylinderParams.__dataclass_fields__})


def _check_uncertainty(table: CoordinateTable) -> None:
    """A robust image's uncertainty set (its metadata ``uncertainty``) is checked as ``table
    generate`` checks a set file with the image's cylinder and grid
    (:meth:`tools.robust.UncertaintySet.validate`: every plant it makes at every node a cylinder
    the model takes; the plant count it records its own, and given): show, verify and install
    refuse an image whose set cannot be, naming it."""
    unc = table.metadata.get("uncertainty")
    if unc is None:
        return
    from dbc.errors import ParameterError
    from tools.robust import UncertaintySet
    try:
        if isinstance(unc, dict) and "plants" not in unc:
            raise ParameterError("it records no plant count (plants), as every image the generator writes does")
        UncertaintySet.from_dict(unc, where="metadata uncertainty").validate(
            image_params(table), (table.stroke, table.mass, table.pressure))
    except ParameterError as e:
        raise TableError(f"the image's uncertainty set: {e}") from None

