"""The machine floor stated beside each timing figure: what one RK4 step of the paper's model
costs on one thread right now (this VM's speed varies by the minute)."""
from __future__ import annotations

import time

import numpy as np


def rk4_step_us() -> float:
    """Microseconds per RK4 step (h = 0.1 ms), single-threaded, over 8 strokes of distinct cylinders."""
    import numba

    from plant import CylinderParams, simulate_strokes
    from plant.layout import M_STEPS
    ps = [CylinderParams(m=200.0 + 10 * i) for i in range(8)]
    x1 = np.full(8, 0.35)
    x2 = np.full(8, 0.39)
    simulate_strokes(ps[:2], x1[:2], x2[:2])
    n0 = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        t = time.perf_counter()
        b = simulate_strokes(ps, x1, x2)
        dt = time.perf_counter() - t
    finally:
        numba.set_num_threads(n0)
    return dt / float(np.sum(b.metrics[:, M_STEPS])) * 1e6
