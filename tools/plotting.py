"""Figures like the paper's: transients (Figs. 3-5, 8-10), the surface (Fig. 6), the curve (Fig. 7)."""
from __future__ import annotations

import numpy as np

__all__ = ["plot_trajectory", "plot_surface", "plot_critical"]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _shade_valve(ax, t, Y):
    """Shade the intervals in which the valve solenoid is energised (Y = 1)."""
    on = Y > 0.5
    if not np.any(on):
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", zorder=0, lw=0)


def plot_trajectory(traj, path: str, title: str = "") -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    t = traj.t
    ax = axes[0]
    _shade_valve(ax, t, traj.Y)
    ax.plot(t, traj.p1 / 1e6, "r", label="p1 (piston side)")
    ax.plot(t, traj.p2 / 1e6, "b", label="p2 (rod side)")
    ax.set_ylabel("pressure [MPa]")
    ax.legend(loc="best")
    ax.set_title(title or "transient (grey: valve energised, Y = 1)")
    ax = axes[1]
    _shade_valve(ax, t, traj.Y)
    ax.plot(t, traj.T1, "r", label="T1")
    ax.plot(t, traj.T2, "b", label="T2")
    ax.set_ylabel("temperature [K]")
    ax.legend(loc="best")
    ax = axes[2]
    _shade_valve(ax, t, traj.Y)
    ax.plot(t, traj.x * 1e3, "r", label="x")
    ax.set_ylabel("position [mm]")
    ax2 = ax.twinx()
    ax2.plot(t, traj.v, "b", label="v")
    ax2.set_ylabel("velocity [m/s]")
    ax.set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_surface(grid, path: str) -> None:
    plt = _plt()
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(111, projection="3d")
    X1, X2 = np.meshgrid(grid.x1 * 1e3, grid.x2 * 1e3, indexing="ij")
    V = np.ma.masked_invalid(grid.final_velocity)
    ax.plot_surface(X1, X2, V, cmap="viridis", linewidth=0, antialiased=True)
    ax.set_xlabel("braking start x1 [mm]")
    ax.set_ylabel("braking end x2 [mm]")
    ax.set_zlabel("final velocity [m/s]")
    ax.set_title("final velocity over the braking coordinates")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_critical(res, path: str) -> None:
    plt = _plt()
    xs, v, ok = res.curve
    fig, ax = plt.subplots(figsize=(8, 5))
    order = np.argsort(xs)
    ax.plot(xs[order] * 1e3, v[order], "o-", ms=3, label="final velocity (braking to the end)")
    ax.plot(xs[~ok] * 1e3, v[~ok], "x", color="r", label="reverses before the end")
    ax.axvline(res.x_critical * 1e3, color="r", ls="--", lw=1, label=f"critical {res.x_critical * 1e3:.2f} mm")
    ax.axvline(res.x1 * 1e3, color="g", ls=":", lw=1, label=f"chosen {res.x1 * 1e3:.2f} mm")
    ax.set_xlabel("braking start x1 [mm]")
    ax.set_ylabel("final velocity [m/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
