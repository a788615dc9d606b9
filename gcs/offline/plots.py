"""Figure 3 style plots of a run (paper panels (a)–(h)), and a side-by-side comparison.

matplotlib with the non-interactive Agg backend; PNG files only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gcs.offline.simulator import RunResult


def _snapshot(ax, result: RunResult, t: float, title: str) -> None:
    sc = result.scenario
    k = int(np.argmin(np.abs(result.record_times - t)))
    p = result.record_states[k]
    ax.scatter(p[:, 0], p[:, 1], c=[f"C{i % 10}" for i in range(sc.n)], zorder=3)
    for i, vid in enumerate(sc.vehicle_ids):
        ax.annotate(str(vid), (p[i, 0], p[i, 1]), textcoords="offset points", xytext=(4, 4))
    ax.set_title(f"{title} ({result.record_times[k]:.0f} s)")
    ax.set_xlabel("x / m")
    ax.set_ylabel("y / m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def figure3(result: RunResult, path: Path, snapshot_t: float = 5.0) -> Path:
    """The eight panels of the paper's Fig. 3 for one run, as one PNG."""
    if result.record_states is None:
        raise ValueError("the run kept no per-vehicle states to plot")
    sc = result.scenario
    t = result.record_times
    S = result.record_states
    speed = np.hypot(S[:, :, 3], S[:, :, 4])
    course = np.degrees(np.arctan2(S[:, :, 4], S[:, :, 3]))
    fig = plt.figure(figsize=(18, 9))
    title = f"{sc.name}: mode={result.mode}, projection={result.projection}"
    fig.suptitle(title)
    ax = fig.add_subplot(2, 4, 1)
    for i, vid in enumerate(sc.vehicle_ids):
        ax.plot(S[:, i, 0], S[:, i, 1], label=f"UAV{vid}", lw=1)
    ax.set_title("(a) positions, XOY plane")
    ax.set_xlabel("x / m")
    ax.set_ylabel("y / m")
    if sc.n <= 12:
        ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 4, 2)
    ax.plot(t, S[:, :, 2], lw=1)
    ax.set_title("(b) heights")
    ax.set_xlabel("t / s")
    ax.set_ylabel("z / m")
    ax = fig.add_subplot(2, 4, 3, projection="3d")
    for i in range(sc.n):
        ax.plot(S[:, i, 0], S[:, i, 1], S[:, i, 2], lw=1)
    ax.set_title("(c) positions, 3-D")
    ax = fig.add_subplot(2, 4, 4)
    ax.plot(t, speed, lw=1)
    ax.set_title("(d) speeds")
    ax.set_xlabel("t / s")
    ax.set_ylabel("v / (m/s)")
    ax = fig.add_subplot(2, 4, 5)
    ax.plot(t, course, lw=1)
    ax.set_title("(e) course angles")
    ax.set_xlabel("t / s")
    ax.set_ylabel("θ / deg")
    ax = fig.add_subplot(2, 4, 6)
    floor = 1e-9
    ax.semilogy(result.times, np.maximum(result.formation_error, floor), label="formation / m")
    ax.semilogy(result.times, np.maximum(result.velocity_error, floor), label="velocity / (m/s)")
    ax.semilogy(result.times, np.maximum(result.altitude_error, floor), label="altitude / m")
    ax.set_title("(f) errors")
    ax.set_xlabel("t / s")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    _snapshot(fig.add_subplot(2, 4, 7), result, snapshot_t, "(g) unorganised formation")
    _snapshot(fig.add_subplot(2, 4, 8), result, float(t[-1]), "(h) final formation")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def comparison(results: list[RunResult], path: Path) -> Path:
    """Formation, velocity and altitude errors of several runs on shared axes."""
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for r in results:
        lab = f"{r.mode} / {r.projection}"
        for ax, series in zip(
            axes, (r.formation_error, r.velocity_error, r.altitude_error), strict=True
        ):
            ax.semilogy(r.times, np.maximum(series, 1e-9), label=lab)
    for ax, name in zip(
        axes, ("formation error / m", "velocity error / (m/s)", "altitude error / m"), strict=True
    ):
        ax.set_title(name)
        ax.set_xlabel("t / s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(results[0].scenario.name + ": modes side by side")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
