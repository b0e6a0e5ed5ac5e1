"""Figures 2-7 of the paper from a run's log (matplotlib, written as PNG files)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from companion.sim import SETTLE_S, SimLog


def _plt():
    from companion.extras import require

    matplotlib = require("matplotlib", "the figures")

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(log: SimLog, summary: dict, params, out_dir: str | Path, tag: str | None = None) -> list[Path]:
    """Figures 2 (3D path), 3/6 (states and thrusts) and 4/5 (per-axis errors) of one run."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = tag or f"{summary['model']}-{summary['scenario']}"
    title_tag, tag = tag, re.sub(r"[^\w.+-]+", "_", tag)  # the files' names: no folders (a scenario file's path)
    t = log.column("t")
    pos = np.column_stack([log.column(c) for c in ("x", "y", "z")])
    ref = np.column_stack([log.column(c) for c in ("x_ref", "y_ref", "z_ref")])
    phase = log.column("phase").astype(int)
    files = []

    fig = plt.figure(figsize=(7, 6), layout="constrained")
    # computed_zorder off: drawn in the order given, the reference above the vehicle's line that hides it
    # wherever the tracking is good (that is, almost everywhere)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="tab:blue", lw=2.2, alpha=0.55, label="AUV", zorder=1)
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], color="tab:orange", ls=(0, (4, 3)), lw=1.2, label="reference",
            zorder=2)
    ax.invert_zaxis()
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m] (down)")
    ax.set_title(f"Fig. 2: path, {title_tag}")
    ax.legend()
    files.append(out / f"fig2-path-{tag}.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True, layout="constrained")
    for i, c in enumerate("xyz"):
        axes[0].plot(t, pos[:, i], label=c)
    axes[0].set_ylabel("position [m]")
    for c, lim in zip(("u", "v", "w", "r"), params.speed_limits, strict=True):
        line, = axes[1].plot(t, log.column(c), label=c)
        axes[1].axhline(lim, color=line.get_color(), ls=":", lw=0.8)
        axes[1].axhline(-lim, color=line.get_color(), ls=":", lw=0.8)
    axes[1].set_ylabel("velocity [m/s, rad/s]")
    for c, lim in zip(("tau_x", "tau_y", "tau_z", "tau_n"), params.thrust_limits, strict=True):
        line, = axes[2].plot(t, log.column(c), label=c)
        axes[2].axhline(lim, color=line.get_color(), ls=":", lw=0.8)
        axes[2].axhline(-lim, color=line.get_color(), ls=":", lw=0.8)
    axes[2].set_ylabel("thrust [N, N m]")
    axes[2].set_xlabel("t [s]")
    for a in axes:
        a.legend(loc="upper right", fontsize=8, ncol=4)
        a.grid(alpha=0.3)
    fig.suptitle(f"Fig. 3/6: states and thrusts (dotted: limits), {title_tag}")
    files.append(out / f"fig3-states-{tag}.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    traj = [i for i, p in enumerate(summary["phases"]) if p["kind"] == "trajectory"]
    fig, axes = plt.subplots(1, max(1, len(traj)), figsize=(5 * max(1, len(traj)), 4), squeeze=False,
                             layout="constrained")
    for ax, i in zip(axes[0], traj, strict=False):
        sel = phase == i
        tp = t[sel] - t[sel][0]
        keep = tp >= SETTLE_S
        for j, c in enumerate("xyz"):
            ax.plot(tp[keep], 100.0 * (pos[sel] - ref[sel])[keep, j], lw=0.9, label=f"$e_{c}$")
        ax.set_title(f"phase {i + 1}: {summary['phases'][i]['name']}", fontsize=10)
        ax.set_xlabel("phase time [s]")
        _plain_axis(ax)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("error [cm]")
    if traj:
        axes[0][0].legend(fontsize=8, ncol=3, loc="best")
    fig.suptitle(f"Fig. 4/5: tracking errors after {SETTLE_S:g} s, {title_tag}")
    files.append(out / f"fig4-errors-{tag}.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def _plain_axis(ax) -> None:
    """At most six ticks, plain numbers: no offset or 1e-4 multiplier in the axis corner."""
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(6))
    ax.ticklabel_format(axis="y", style="plain", useOffset=False)


def plot_scenarios(runs: dict[str, SimLog], model: str, out_dir: str | Path, phase_index: int = 2) -> Path:
    """Figure 7: the 3D error of one phase (default Phase 3) across scenarios."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4), layout="constrained")
    for name, log in runs.items():
        t = log.column("t")
        sel = log.column("phase").astype(int) == phase_index
        if not sel.any():
            continue
        e = np.linalg.norm(
            np.column_stack([log.column(c) - log.column(c + "_ref") for c in ("x", "y", "z")]), axis=1
        )
        tp = t[sel] - t[sel][0]
        keep = tp >= SETTLE_S
        ax.plot(tp[keep], 100.0 * e[sel][keep], label=name, lw=0.8)
    ax.set_xlabel("phase time [s]")
    ax.set_ylabel("3D error [cm]")
    _plain_axis(ax)
    ax.set_title(f"Fig. 7: 3D error in phase {phase_index + 1}, {model}")
    ax.grid(alpha=0.3)
    ax.legend()
    path = Path(out_dir) / f"fig7-3d-error-{model}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
