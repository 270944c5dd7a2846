"""Figures like the paper's: transients (Figs. 3-5, 8-10), the surface (Fig. 6), the curve (Fig. 7)."""
from __future__ import annotations

import numpy as np

from dbc.face import modulus

__all__ = ["plot_trajectory", "plot_surface", "plot_critical", "plot_bench", "plot_table", "plot_compare", "plot_learning"]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _finish(plt, fig, axes, path: str) -> None:
    """Grid on every axis, tight layout, save, close."""
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    _finish(plt, fig, axes, path)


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


def plot_bench(frames, scenario, path: str) -> None:
    """Position, velocity, both pressures and the valve signal of a bench run, from its frames."""
    import dbc
    plt = _plt()
    kin, pr, vv, counters = [], [], [], []
    for f in frames:
        try:
            name, v = dbc.decode_message(f)
        except dbc.DecodeError:
            continue
        if name == "PlantKinematics":
            kin.append((f.timestamp, v["Position"], v["Velocity"]))
        elif name == "PlantPressures":
            pr.append((f.timestamp, v["P1"], v["P2"]))
        elif name == "ValveCommand":
            vv.append((f.timestamp, v["ValveY"]))
            counters.append(v["ScanCounter"])
    t0 = frames[0].timestamp if frames else 0.0
    xlabel = "time since the first frame [s]"
    if scenario.clock == "lockstep" and len(vv) > 1:
        # lockstep runs faster than real time: put every frame on the simulated time axis
        wall = np.array([a for a, _ in vv])
        sim = np.array(counters, dtype=float) * scenario.period
        wrap = modulus("ValveCommand", "ScanCounter")
        sim = sim[0] + np.concatenate([[0.0], np.cumsum(np.mod(np.diff(sim / scenario.period), wrap))]) * scenario.period
        conv = lambda t: np.interp(t, wall, sim) - sim[0]  # noqa: E731
        xlabel = "simulated time [s]"
    else:
        conv = lambda t: np.asarray(t) - t0  # noqa: E731
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    if vv:
        t = conv(np.array([a for a, _ in vv]))
        Y = np.array([b for _, b in vv], dtype=float)
        for ax in axes:
            _shade_valve(ax, t, Y)
    if kin:
        k = np.array(kin)
        axes[0].plot(conv(k[:, 0]), k[:, 1], "r")
        axes[1].plot(conv(k[:, 0]), k[:, 2], "b")
    if pr:
        p = np.array(pr)
        axes[2].plot(conv(p[:, 0]), p[:, 1], "r", label="p1")
        axes[2].plot(conv(p[:, 0]), p[:, 2], "b", label="p2")
        axes[2].legend(loc="best")
    axes[0].set_ylabel("position [mm]")
    axes[1].set_ylabel("velocity [m/s]")
    axes[2].set_ylabel("pressure [MPa]")
    axes[2].set_xlabel(xlabel + " (grey: valve energised)")
    axes[0].set_title(f"bench: {scenario.clock}, scan {scenario.period * 1e3:g} ms")
    _finish(plt, fig, axes, path)


def plot_table(res, directory: str) -> list:
    """Figs. 11-13 of the paper: x1/L over (L, m), and against L per pressure and per mass."""
    import os
    plt = _plt()
    os.makedirs(directory, exist_ok=True)
    t = res.table
    ratio = t.entries[..., 0] / t.stroke[:, None, None]
    k = len(t.pressure) // 2
    paths = []
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(111, projection="3d")
    Lg, Mg = np.meshgrid(t.stroke * 1e3, t.mass, indexing="ij")
    ax.plot_surface(Lg, Mg, ratio[:, :, k], cmap="viridis")
    ax.set_xlabel("stroke L [mm]")
    ax.set_ylabel("mass m [kg]")
    ax.set_zlabel("x1 / L")
    ax.set_title(f"braking start ratio at pm = {t.pressure[k] * 1e-6:g} MPa (Fig. 11)")
    paths.append(os.path.join(directory, "fig11_ratio_surface.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    for fig_no, (axis_vals, label, pick) in ((12, (t.pressure * 1e-6, "pm = {:g} MPa", lambda i: ratio[:, -1, i])),
                                             (13, (t.mass, "m = {:g} kg", lambda i: ratio[:, i, k]))):
        fig, ax = plt.subplots(figsize=(8, 5))
        for i, v in enumerate(axis_vals):
            ax.plot(t.stroke * 1e3, 100 * pick(i), "o-", label=label.format(v))
        ax.set_xlabel("stroke L [mm]")
        ax.set_ylabel("x1 / L [%]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        ax.set_title(f"braking start ratio (Fig. {fig_no})")
        paths.append(os.path.join(directory, f"fig{fig_no}_ratio.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def plot_compare(comp, path: str) -> None:
    """The air bill: both drives' position and cumulative supply air over the same cycles."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    T, p = 293.15, 100e3
    rho = p / (comp.params.R * T)
    for (c, name, colour) in ((comp.cycles[0], "position-switched braking", "tab:blue"),
                              (comp.cycles[1], "cushions, switched at the ends", "tab:orange")):
        tr = c.trajectory
        axes[0].plot(tr.t, tr.x * 1e3, color=colour, label=name)
        axes[1].plot(tr.t, (tr.m_sup_in - tr.m_sup_in[0]) / rho * 1e3, color=colour, label=name)
    axes[0].set_ylabel("position x [mm]")
    axes[0].legend(loc="best")
    b, c = comp.braking, comp.cushioned
    axes[0].set_title(f"air bill: {b['supply_air_nl_per_cycle']:.2f} NL vs {c['supply_air_nl_per_cycle']:.2f} NL per "
                      f"cycle ({100 * comp.air_saved:+.1f} % saved by braking); cycle {b['cycle_time_s']:.3f} s vs "
                      f"{c['cycle_time_s']:.3f} s", fontsize=9)
    axes[1].set_ylabel("supply air [NL, ISO 8778]")
    axes[1].set_xlabel("time [s]")
    axes[1].legend(loc="best")
    _finish(plt, fig, axes, path)


def plot_learning(rep: dict, path: str, goal: float = 0.05) -> None:
    """Commissioning: per stroke the arrival velocity (the plant's largest impact and what the
    controller measured) and the learned braking-start correction, per direction."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    hist = rep["learning"]["history"]
    strokes = rep.get("strokes", [])
    for d, colour in (("extend", "tab:blue"), ("retract", "tab:orange")):
        idx = [i + 1 for i, h in enumerate(hist) if h["direction"] == d]
        meas = [h["arrival_m_s"] for h in hist if h["direction"] == d]
        corr = [h["correction_mm"] for h in hist if h["direction"] == d]
        tb = [i + 1 for i, h in enumerate(hist) if h["direction"] == d and h["turned_back"]]
        a1.plot(idx, meas, "o--", color=colour, label=f"{d}: measured by the controller")
        imp = [s["max_impact_m_s"] for s in strokes if s["direction"] == d]
        if len(imp) == len(idx):
            a1.plot(idx, imp, "s-", color=colour, alpha=0.5, label=f"{d}: largest impact (plant)")
        if tb:
            a1.plot(tb, [meas[idx.index(i)] for i in tb], "x", color="red", ms=10, label=f"{d}: turned back")
        a2.plot(idx, corr, "o-", color=colour, label=d)
    a1.axhline(goal, color="green", ls=":", label=f"goal {goal:g} m/s")
    a1.set_ylabel("arrival velocity [m/s]")
    a1.set_title("learning the braking start, stroke by stroke")
    a2.set_ylabel("braking start correction [mm] (+ later)")
    a2.set_xlabel("stroke")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
