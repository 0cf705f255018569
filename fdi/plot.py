"""Figures from a run record (PNG files in the run directory)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fdi.record import Record, load


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_velocities(rec: Record, path: Path) -> Path:
    """Every robot's speed over time (the paper's Figs. 3-4) and the velocity spread."""
    plt = _pyplot()
    faulty = {f["robot"]: f for f in rec.faults}
    speed = np.linalg.norm(rec.v, axis=2)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    for i in range(rec.n):
        style = {"ls": "--", "lw": 1.6} if i in faulty else {"ls": "-", "lw": 0.9}
        label = f"robot {i} ({faulty[i]['kind']})" if i in faulty else None
        ax.plot(rec.t, speed[:, i], label=label, **style)
    for f in faulty.values():
        for a in (ax, ax2):
            a.axvline(f["onset_s"], color="k", lw=0.7, ls=":")
    healthy = np.array([i not in faulty for i in range(rec.n)])
    vh = rec.v[:, healthy]
    spread = np.linalg.norm(vh - vh.mean(axis=1, keepdims=True), axis=2).max(axis=1) \
        if healthy.any() else np.zeros_like(rec.t)
    ax.set_ylabel("speed |v_i| (m/s)")
    ax.set_title(f"Robot velocities ({rec.n} robots, seed {rec.config.get('seed')})")
    if faulty:
        ax.legend(loc="best", fontsize=8)
    ax2.plot(rec.t, spread, color="C3")
    ax2.set_ylabel("spread (m/s)")
    ax2.set_xlabel("time (s)")
    ax2.set_yscale("symlog", linthresh=0.1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(rec: Record, path: Path) -> Path:
    """Robot paths in the plane, start (o) and end (x) marked."""
    plt = _pyplot()
    faulty = {f["robot"] for f in rec.faults}
    fig, ax = plt.subplots(figsize=(9, 5))
    for i in range(rec.n):
        xy = rec.p[:, i]
        ax.plot(xy[:, 0], xy[:, 1], lw=1.4 if i in faulty else 0.8,
                ls="--" if i in faulty else "-")
        if len(xy):
            ax.plot(*xy[0], "o", ms=3, color="gray")
            ax.plot(*xy[-1], "x", ms=4, color="k")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectories (o start, x end; dashed: faulty)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(run_dir: str | Path) -> list[Path]:
    """Draw every figure for a run directory; return the files written."""
    run_dir = Path(run_dir)
    rec = load(run_dir)
    if rec.t.size == 0:
        raise ValueError(f"{run_dir} has no frames to plot")
    return [
        plot_velocities(rec, run_dir / "velocities.png"),
        plot_trajectories(rec, run_dir / "trajectories.png"),
    ]
