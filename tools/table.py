"""The switching-coordinate table: generation over a grid of cylinders, the generalised
relation, and the files people and flash tools read (Intel HEX, raw binary, CSV, JSON).

For every grid point and both directions the braking start is the one that gives the requested
final velocity with braking to the end of the stroke, moved back by the distance the piston
covers in one scan period plus the transport latency, so that a real controller that switches
late still arrives at no more than the target, and never closer to the cliff of MODEL.md than
``cliff_clearance``.  The whole grid runs batched: every bisection round is one batch over all
grid points.
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.table import FIG1_MAP, FLASH_ADDRESS, CoordinateTable, pack
from plant import CylinderParams, ParameterError, simulate_strokes

__all__ = ["GridSpec", "TableResult", "generate_table", "fit_relation", "write_outputs", "read_image",
           "GENERATOR"]

GENERATOR = "pneumohil table 1"
NO_REBOUND = 1e-6


@dataclass(frozen=True)
class GridSpec:
    stroke: tuple          #: [m]
    mass: tuple            #: [kg]
    pressure: tuple        #: [Pa]
    load: float = 700.0    #: [N]
    target_velocity: float = 0.03    #: [m/s]
    scan_period: float = 1e-3        #: [s]
    latency: float = 0.2e-3          #: from the scan start to the valve [s]
    cliff_clearance: float = 0.05e-3  #: never closer to the critical braking start than this [m]
    resolution: float = 1e-5         #: of the critical braking start [m]

    def validate(self) -> "GridSpec":
        for name in ("stroke", "mass", "pressure"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ParameterError(f"{name} grid must be one or more positive values")
            if np.any(np.diff(a) <= 0):
                raise ParameterError(f"{name} grid must be strictly increasing")
        for name in ("target_velocity", "scan_period", "resolution"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("latency", "cliff_clearance"):
            if not getattr(self, name) >= 0:
                raise ParameterError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for p in self.cylinders():
            p.validate()
        return self

    def cylinders(self, base: CylinderParams = CylinderParams()) -> list:
        return [base.replace(L=float(L), m=float(m), pm=float(p), P=float(self.load))
                for L in self.stroke for m in self.mass for p in self.pressure]

    @property
    def shape(self):
        return (len(self.stroke), len(self.mass), len(self.pressure))


@dataclass
class TableResult:
    table: CoordinateTable
    spec: GridSpec
    x_critical: np.ndarray     # (nL, nm, np, 2) [m], extend and retract
    x_target: np.ndarray       # (nL, nm, np, 2) [m]: braking start for the target velocity
    v_on_time: np.ndarray      # (nL, nm, np, 2) [m/s]: final velocity switching at the table value
    v_worst: np.ndarray        # (nL, nm, np, 2) [m/s]: switching one scan + latency late
    fit: dict = field(default_factory=dict)
    strokes: int = 0
    seconds: float = 0.0


def _batched_critical(params: list, direction: str, spec: GridSpec, progress, counter):
    """Critical braking start and target braking start for every cylinder, in batched rounds."""
    ext = direction == "extend"
    n = len(params)
    far = np.array([p.x_end if ext else p.x_start for p in params])
    travel = np.array([p.x_end - p.x_start for p in params])
    x2 = far.copy()
    sgn = -1.0 if ext else 1.0   # x1 = far + sgn * u, u = braking distance

    def run(U):
        """U (n, k) braking distances -> (ok, v, vmax) arrays (n, k)."""
        k = U.shape[1]
        P = [p for p in params for _ in range(k)]
        X1 = (far[:, None] + sgn * U).reshape(-1)
        lo = np.array([p.x_start for p in P])
        hi = np.array([p.x_end for p in P])
        X1 = np.clip(X1, lo, hi)
        b = simulate_strokes(P, X1, np.repeat(x2, k), direction, t_max=5.0)
        counter[0] += len(b)
        if progress:
            progress(len(b))
        ok = (b.reached & (b.rebound < NO_REBOUND)).reshape(n, k)
        v = np.where(b.reached, b.final_velocity, np.nan).reshape(n, k)
        vmax = b.metrics[:, 9].reshape(n, k)
        return ok, v, vmax

    # 1. a coarse scan of the braking distance from 0 (no braking) over the last part of the stroke
    S = 24
    frac = np.linspace(0.0, 0.2, S)   # the cliff lies in the last 15 % for the paper's ranges
    U = travel[:, None] * frac[None, :]
    ok, v, _ = run(U)
    if np.any(ok.all(axis=1)):         # not found there: look over the rest of the stroke
        frac = np.linspace(0.0, 0.6, 3 * S)
        U = travel[:, None] * frac[None, :]
        ok, v, _ = run(U)
    if not np.all(ok[:, 0]):
        i = int(np.argmin(ok[:, 0]))
        raise ParameterError(f"cylinder {_describe(params[i])} does not arrive even without braking")
    first_bad = np.where(~ok, np.arange(S)[None, :], S).min(axis=1)
    if np.any(first_bad == S):
        i = int(np.argmax(first_bad == S))
        raise ParameterError(f"cylinder {_describe(params[i])}: no cliff within the last 60 % of the stroke")
    lo = U[np.arange(n), first_bad - 1]   # ok
    hi = U[np.arange(n), first_bad]       # not ok
    k = 15
    # 2. bisect the cliff: largest braking distance that still arrives without reversing
    while np.any(hi - lo > spec.resolution):
        f = np.linspace(0, 1, k + 2)[1:-1]
        Uk = lo[:, None] + (hi - lo)[:, None] * f[None, :]
        okk, _, _ = run(Uk)
        bad = np.where(~okk, np.arange(k)[None, :], k).min(axis=1)
        new_lo = np.where(bad > 0, Uk[np.arange(n), np.maximum(bad - 1, 0)], lo)
        new_hi = np.where(bad < k, Uk[np.arange(n), np.minimum(bad, k - 1)], hi)
        lo, hi = new_lo, new_hi
    u_crit = lo
    # 3. the braking distance for the target velocity: v falls as u grows towards the cliff
    # the target lies just above the cliff: bracket it within 5 % of the travel, widen if not
    _, vc, _ = run(np.stack([u_crit, np.maximum(u_crit - 0.05 * travel, 0.0)], axis=1))
    reach_target = vc[:, 0] < spec.target_velocity
    wide = ~(vc[:, 1] >= spec.target_velocity)
    tlo = np.where(wide, 0.0, np.maximum(u_crit - 0.05 * travel, 0.0))
    thi = u_crit.copy()
    fine = spec.resolution
    while np.any((thi - tlo > fine) & reach_target):
        f = np.linspace(0, 1, k + 2)[1:-1]
        Uk = tlo[:, None] + (thi - tlo)[:, None] * f[None, :]
        okk, vk, _ = run(Uk)
        slow = ~(okk & (vk >= spec.target_velocity))
        first = np.where(slow, np.arange(k)[None, :], k).min(axis=1)
        new_lo = np.where(first > 0, Uk[np.arange(n), np.maximum(first - 1, 0)], tlo)
        new_hi = np.where(first < k, Uk[np.arange(n), np.minimum(first, k - 1)], thi)
        tlo = np.where(reach_target, new_lo, tlo)
        thi = np.where(reach_target, new_hi, thi)
    u_target = np.where(reach_target, tlo, u_crit)
    _, vt, vmax = run(u_target[:, None])
    # 4. the margin: move the braking start back by what one scan and the latency cost
    delta = vmax[:, 0] * (spec.scan_period + spec.latency)
    u_table = np.minimum(u_target + delta, u_crit - spec.cliff_clearance)
    u_table = np.maximum(u_table, 0.0)
    both = np.stack([u_table, np.maximum(u_table - delta, 0.0)], axis=1)
    okb, vb, _ = run(both)
    x = lambda u: far + sgn * u  # noqa: E731
    return {"x_critical": x(u_crit), "x_target": x(u_target), "x1": x(u_table), "x2": x2,
            "v_on_time": np.where(okb[:, 0], vb[:, 0], np.nan), "v_worst": np.where(okb[:, 1], vb[:, 1], np.nan)}


def _describe(p: CylinderParams) -> str:
    return f"L={p.L * 1e3:g} mm, m={p.m:g} kg, pm={p.pm * 1e-6:g} MPa"


def generate_table(spec: GridSpec, base: CylinderParams = CylinderParams(), sequence: int = 1,
                   progress=None) -> TableResult:
    spec.validate()
    t0 = time.perf_counter()
    params = spec.cylinders(base)
    counter = [0]
    res = {d: _batched_critical(params, d, spec, progress, counter) for d in ("extend", "retract")}
    shape = spec.shape
    entries = np.stack([res["extend"]["x1"], res["extend"]["x2"], res["retract"]["x1"], res["retract"]["x2"]],
                       axis=1).reshape(shape + (4,))
    both = lambda key: np.stack([res["extend"][key], res["retract"][key]], axis=1).reshape(shape + (2,))  # noqa
    meta = {"generator": GENERATOR,
            "params": {k: v for k, v in base.to_dict().items() if k not in ("L", "m", "pm", "P")} | {"P": spec.load},
            "target_velocity": spec.target_velocity, "scan_period": spec.scan_period, "latency": spec.latency,
            "cliff_clearance": spec.cliff_clearance, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    table = CoordinateTable(np.array(spec.stroke, float), np.array(spec.mass, float), np.array(spec.pressure, float),
                            entries, FIG1_MAP, sequence, meta).validate()
    out = TableResult(table, spec, both("x_critical"), both("x_target"), both("v_on_time"), both("v_worst"),
                      strokes=counter[0])
    out.fit = fit_relation(table)
    out.seconds = time.perf_counter() - t0
    return out


FEATURES = ("1", "L", "m", "p", "L*m", "L^2", "m^2")


def _features(L, m, p):
    return np.stack([np.ones_like(L), L, m, p, L * m, L * L, m * m], axis=-1)


def fit_relation(table: CoordinateTable) -> dict:
    """x1/L of the extend stroke as a quadratic in L [m], m [kg], p [MPa]; coefficients and error."""
    L, M, P = np.meshgrid(table.stroke, table.mass, table.pressure * 1e-6, indexing="ij")
    y = (table.entries[..., 0] / table.stroke[:, None, None]).reshape(-1)
    X = _features(L.reshape(-1), M.reshape(-1), P.reshape(-1))
    used = [i for i in range(X.shape[1]) if np.ptp(X[:, i]) > 0 or i == 0]
    # keep the system well posed on small grids: no more terms than points
    used = used[:max(1, min(len(used), len(y)))]
    coef, *_ = np.linalg.lstsq(X[:, used], y, rcond=None)
    pred = X[:, used] @ coef
    err = pred - y
    return {"target": "extend x1/L", "units": "L in m, m in kg, p in MPa",
            "terms": [FEATURES[i] for i in used], "coefficients": [float(c) for c in coef],
            "rms_error": float(np.sqrt(np.mean(err ** 2))), "max_error": float(np.max(np.abs(err))),
            "points": int(len(y))}


def table_rows(table: CoordinateTable) -> list[dict]:
    rows = []
    for i, L in enumerate(table.stroke):
        for j, m in enumerate(table.mass):
            for k, p in enumerate(table.pressure):
                e = table.entries[i, j, k]
                rows.append({"stroke_mm": L * 1e3, "mass_kg": m, "pressure_mpa": p * 1e-6,
                             "extend_x1_mm": e[0] * 1e3, "extend_x2_mm": e[1] * 1e3,
                             "retract_x1_mm": e[2] * 1e3, "retract_x2_mm": e[3] * 1e3,
                             "extend_x1_over_L": e[0] / L})
    return rows


def write_outputs(result: TableResult, stem: str) -> dict:
    """stem.bin (raw image), stem.hex (Intel HEX at FLASH_ADDRESS), stem.csv, stem.json."""
    import bincopy
    image = pack(result.table)
    paths = {"bin": stem + ".bin", "hex": stem + ".hex", "csv": stem + ".csv", "json": stem + ".json"}
    with open(paths["bin"], "wb") as f:
        f.write(image)
    bf = bincopy.BinFile()
    bf.add_binary(image, address=FLASH_ADDRESS)
    with open(paths["hex"], "w") as f:
        f.write(bf.as_ihex())
    rows = table_rows(result.table)
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    doc = {"sequence": result.table.sequence, "flash_address": f"0x{FLASH_ADDRESS:08X}",
           "image_bytes": len(image), "metadata": result.table.metadata, "fit": result.fit,
           "entries": rows,
           "v_on_time_m_s": result.v_on_time.tolist(), "v_worst_m_s": result.v_worst.tolist(),
           "x_critical_mm": (result.x_critical * 1e3).tolist()}
    with open(paths["json"], "w") as f:
        json.dump(doc, f, indent=1, allow_nan=False, default=lambda o: None)
    return paths


def read_image(path: str) -> bytes:
    """The raw image from a .bin or an Intel HEX file (.hex/.ihex) written at FLASH_ADDRESS."""
    if path.lower().endswith((".hex", ".ihex")):
        import bincopy
        bf = bincopy.BinFile()
        with open(path) as f:
            try:
                bf.add_ihex(f.read())
            except Exception as e:
                raise ValueError(f"{path}: not a valid Intel HEX file: {e}") from None
        if bf.minimum_address != FLASH_ADDRESS:
            raise ValueError(f"{path}: image starts at 0x{bf.minimum_address:08X}, expected 0x{FLASH_ADDRESS:08X}")
        return bytes(bf.as_binary())
    with open(path, "rb") as f:
        return f.read()
