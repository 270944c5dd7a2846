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


def _save(fig, path: str, option: str = "--plot") -> None:
    """The figure to ``path`` whole or not at all (:func:`dbc.options.write_files`: a full disk
    is an error naming the file, an old figure stays whole), its type from the suffix."""
    import io
    import os
    from dbc.options import write_files
    buf = io.BytesIO()
    fig.savefig(buf, format=os.path.splitext(path)[1].lstrip(".").lower() or "png", dpi=110)
    write_files({path: buf.getvalue()}, option)


def _finish(plt, fig, axes, path: str) -> None:
    """Grid on every axis, tight layout, save, close."""
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    try:
        _save(fig, path)
    finally:
        plt.close(fig)


def _shade_valve(ax, t, Y):
    """Shade the intervals in which the valve solenoid is energised (Y = 1)."""
    on = Y > 0.5
    if not np.any(on):
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", zorder=0, lw=0)


def plot_trajectory(traj, path: str, title: str = "", x1: float | None = None, x2: float | None = None,
                    held: str = "") -> None:
    """Pressures, temperatures, position and velocity (one axis each, labelled by chamber), the
    valve shaded, the braking coordinates x1/x2 [m] marked on the position; ``held`` names the
    values held fixed (the cylinder) for the title."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(8, 10.5), sharex=True)
    t = traj.t
    for ax in axes:
        _shade_valve(ax, t, traj.Y)
    ax = axes[0]
    ax.plot(t, traj.p1 / 1e6, "tab:red", label="p1, chamber 1 (piston side)")
    ax.plot(t, traj.p2 / 1e6, "tab:blue", label="p2, chamber 2 (rod side)")
    ax.set_ylabel("pressure [MPa]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title((title or "transient") + (f"\n{held}" if held else "") + "  (grey: valve energised, Y = 1)",
                 fontsize=10)
    ax = axes[1]
    ax.plot(t, traj.T1, "tab:red", label="T1, chamber 1")
    ax.plot(t, traj.T2, "tab:blue", label="T2, chamber 2")
    ax.set_ylabel("temperature [K]")
    ax.legend(loc="best", fontsize=8)
    ax = axes[2]
    ax.plot(t, traj.x * 1e3, "k", label="position x")
    for val, name, style in ((x1, "x1 braking start", "--"), (x2, "x2 braking end", ":")):
        if val is not None:
            ax.axhline(val * 1e3, color="tab:green", ls=style, lw=1, label=f"{name} {val * 1e3:.2f} mm")
    ax.set_ylabel("position [mm]")
    ax.legend(loc="best", fontsize=8)
    ax = axes[3]
    ax.plot(t, traj.v, "tab:purple", label="velocity v")
    ax.axhline(0.0, color="0.5", lw=0.5)
    ax.set_ylabel("velocity [m/s]")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")
    _finish(plt, fig, axes, path)


def plot_surface(grid, path: str, held: str = "") -> None:
    """Fig. 6: the final velocity over (x1, x2) as a map with a colourbar, the best point marked,
    the points that reverse before the end hatched out."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.5, 6.5))
    V = np.ma.masked_invalid(np.asarray(grid.final_velocity, dtype=float))
    X1, X2 = np.meshgrid(np.asarray(grid.x1) * 1e3, np.asarray(grid.x2) * 1e3, indexing="ij")
    im = ax.pcolormesh(X1, X2, V, shading="nearest", cmap="viridis")   # each cell centred on its point
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("final (impact) velocity [m/s]")
    try:
        b1, b2, bv = grid.best()
        ax.plot([b1 * 1e3], [b2 * 1e3], "r*", ms=14, label=f"best: x1 {b1 * 1e3:.1f} mm, x2 {b2 * 1e3:.1f} mm, "
                                                          f"{bv:.3f} m/s")
        ax.legend(loc="upper left", fontsize=8)
    except (ValueError, AttributeError):
        pass
    ax.set_xlabel("braking start x1 [mm]")
    ax.set_ylabel("braking end x2 [mm]")
    ax.set_title("final velocity over the braking coordinates (paper Fig. 6)" + (f"\n{held}" if held else ""),
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_critical(res, path: str, held: str = "") -> None:
    """Fig. 7: the final velocity against the braking start, no line drawn across the cliff, the
    target velocity and the chosen and critical starts marked, and a zoom on the cliff."""
    plt = _plt()
    xs, v, ok = res.curve
    order = np.argsort(xs)
    xs, v, ok = xs[order] * 1e3, v[order], ok[order]
    fig, (ax, az) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [3, 2]})
    for a in (ax, az):
        # a line only within runs of points that arrive: never across the cliff
        runs = np.split(np.arange(len(xs)), np.flatnonzero(np.diff(ok.astype(int))) + 1)
        for i, r in enumerate(runs):
            if ok[r[0]]:
                a.plot(xs[r], v[r], "o-", color="tab:blue", ms=3,
                       label="final velocity, braking to the end" if i == 0 or not ok[runs[0][0]] and i == 1 else None)
        a.plot(xs[~ok], v[~ok], "x", color="tab:red", label="turns back before the end")
        a.axvline(res.x_critical * 1e3, color="tab:red", ls="--", lw=1, label=f"cliff {res.x_critical * 1e3:.2f} mm")
        a.axvline(res.x1 * 1e3, color="tab:green", ls=":", lw=1.5, label=f"chosen {res.x1 * 1e3:.2f} mm "
                                                                        f"({res.final_velocity:.3f} m/s)")
        a.axhline(res.target_velocity, color="0.4", ls="-.", lw=1, label=f"target {res.target_velocity:g} m/s")
        a.set_xlabel("braking start x1 [mm]")
        a.set_ylabel("final velocity [m/s]")
        a.grid(True, alpha=0.3)
    lo, hi = res.x_critical * 1e3 - 3.0, res.x_critical * 1e3 + 6.0
    az.set_xlim(lo, hi)
    near = (xs >= lo) & (xs <= hi)
    if near.any():
        az.set_ylim(0, max(0.1, float(np.nanmax(v[near])) * 1.1))
    az.set_title("zoom on the cliff", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"critical braking start, {res.direction} (paper Fig. 7)" + (f"\n{held}" if held else ""),
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)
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
        axes[0].plot(conv(k[:, 0]), k[:, 1], "k", label="position x (PlantKinematics)")
        axes[1].plot(conv(k[:, 0]), k[:, 2], "tab:purple", label="velocity v")
    for coords, name in ((scenario.extend, "extend"), (scenario.retract, "retract")):
        if coords is None or any(c != c for c in coords):
            continue
        axes[0].axhline(coords[0] * 1e3, color="tab:green", ls="--", lw=1, label=f"{name} x1 {coords[0] * 1e3:.2f} mm")
        axes[0].axhline(coords[1] * 1e3, color="tab:green", ls=":", lw=1, label=f"{name} x2 {coords[1] * 1e3:.2f} mm")
    if pr:
        p = np.array(pr)
        axes[2].plot(conv(p[:, 0]), p[:, 1], "tab:red", label="p1, chamber 1 (piston side)")
        axes[2].plot(conv(p[:, 0]), p[:, 2], "tab:blue", label="p2, chamber 2 (rod side)")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=7)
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
    from tools.table.program import program_view
    t = program_view(res.table)       # a table of programs: its braking coordinate (xb) a direction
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
    _save(fig, paths[-1], "--plot-dir")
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
        _save(fig, paths[-1], "--plot-dir")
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
    axes[0].set_title(f"air bill: {b['air_supply_nl_per_cycle']:.2f} NL vs {c['air_supply_nl_per_cycle']:.2f} NL per "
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
    _save(fig, path)
    plt.close(fig)


def plot_air_front(res, path: str) -> None:
    """The air optimiser's trade-off: the least supply air per cycle for each cycle-time bound,
    with the cushioned drive, the 4/2 braking and the chosen program on the same axes."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    if res.front:
        t, a = zip(*res.front)
        ax.step(t, a, where="post", color="tab:green", label="least air on 2/2 valves (every impact and the hold met)")
        ax.plot(t, a, "o", color="tab:green", ms=3)
    for key, marker, colour, name in (("cushioned", "s", "tab:orange", "cushioned drive (4/2, end-switched)"),
                                      ("4/2", "^", "tab:blue", "position-switched braking (4/2)")):
        f = res.baseline[key]
        ax.plot([f["cycle_time_s"]], [f["air_supply_nl_per_cycle"]], marker, color=colour, ms=9,
                label=f"{name}: {f['air_supply_nl_per_cycle']:.2f} NL")
    if res.figures is not None:
        f = res.figures
        ax.plot([f["cycle_time_s"]], [f["air_supply_nl_per_cycle"]], "*", color="tab:red", ms=14,
                label=f"chosen: {res.best.name}, {f['air_supply_nl_per_cycle']:.2f} NL "
                      f"({100 * res.air_saved:+.1f} %), under the sampled controller")
    ax.axvline(res.max_cycle_time, color="grey", ls="--", lw=1, label=f"cycle-time bound {res.max_cycle_time:.3f} s")
    ax.set_xlabel("cycle time [s]")
    ax.set_ylabel("supply air per cycle [NL, ISO 8778]")
    ax.set_title(f"air against cycle time, every impact <= {res.spec.max_impact:g} m/s", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    _finish(plt, fig, [ax], path)
