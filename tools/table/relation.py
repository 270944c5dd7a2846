"""The generalised relation: a table's extend braking starts over the stroke as a quadratic in
stroke, mass and pressure (:func:`fit_relation`), the paper's closed-form summary of a grid."""
from __future__ import annotations

import numpy as np

from firmware_sim.table import CoordinateTable

__all__ = ["FEATURES", "fit_relation"]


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

