"""Figure 3 style plots of a run (paper panels (a)–(h)), and a side-by-side comparison.

matplotlib with the non-interactive Agg backend; PNG files only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from gcs.core.result import RunResult


def _wanted_at(result: RunResult, t: float) -> np.ndarray:
    """The XOY places the formation in force at t asks for, about its centroid: (n, 2)."""
    sc = result.scenario
    r = sc.formations[sc.phase_at(t).formation][:, :2]
    return r - r.mean(axis=0)


def _formation_frame(positions: np.ndarray) -> np.ndarray:
    """XOY positions (..., n, ≥2) relative to the fleet's centroid at the same time.

    A fleet in formation sits exactly on the places ``_wanted_at`` gives, so the shape and
    each vehicle's error are visible whatever distance the fleet flew.
    """
    xy = positions[..., :2]
    return xy - xy.mean(axis=-2, keepdims=True)


def _snapshot(ax, result: RunResult, t: float, title: str) -> None:
    """The formation at time t in the formation frame, with the desired places hollow."""
    sc = result.scenario
    k = int(np.argmin(np.abs(result.record_times - t)))
    tk = float(result.record_times[k])
    wanted = _wanted_at(result, tk)
    rel = _formation_frame(result.record_states[k])
    colors = [f"C{i % 10}" for i in range(sc.n)]
    ax.scatter(wanted[:, 0], wanted[:, 1], s=120, facecolors="none", edgecolors="0.5", zorder=2)
    ax.scatter(rel[:, 0], rel[:, 1], c=colors, zorder=3)
    for i, vid in enumerate(sc.vehicle_ids):
        ax.annotate(str(vid), (rel[i, 0], rel[i, 1]), textcoords="offset points", xytext=(4, 4))
    error = float(np.max(np.linalg.norm(rel - wanted, axis=1)))
    ax.set_title(f"{title}, t = {tk:.0f} s\nlargest distance to its place {error:.3g} m")
    _formation_axes(ax)


def _formation_axes(ax) -> None:
    ax.set_xlabel("x − centroid / m")
    ax.set_ylabel("y − centroid / m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def run_kind(result: RunResult, path: Path) -> str:
    """``network`` for a run of the formation service (demo or serve), else ``offline``."""
    if result.control_steps is not None or "links" in result.extra:
        return "network"
    return "network" if (Path(path).parent / "flight.tlog").exists() else "offline"


def figure3(
    result: RunResult, path: Path, snapshot_t: float = 5.0, kind: str | None = None
) -> Path:
    """Write ``draw_figure3`` of a run to the PNG ``path``, in the run directory."""
    fig = draw_figure3(result, Path(path).parent, snapshot_t, kind or run_kind(result, path))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def draw_figure3(
    result: RunResult, run_dir: Path, snapshot_t: float = 5.0, kind: str = "offline"
) -> plt.Figure:
    """The paper's Fig. 3 panels (a)–(h) for one run, plus (i), as one figure.

    (g), (h) and (i) show the formation in its own frame (positions relative to the
    fleet's centroid, equal aspect) beside the ground track (a), whose kilometres of
    flight along x would otherwise flatten the shape. The title names the mission, whether
    the run was offline or over the network (``kind``), the mode and the run directory.
    """
    if result.record_states is None:
        raise ValueError("the run kept no per-vehicle states to plot")
    sc = result.scenario
    t = result.record_times
    S = result.record_states
    speed = np.hypot(S[:, :, 3], S[:, :, 4])
    course = np.degrees(np.arctan2(S[:, :, 4], S[:, :, 3]))
    colors = [f"C{i % 10}" for i in range(sc.n)]
    labels = [f"UAV{vid}" for vid in sc.vehicle_ids]
    fig = plt.figure(figsize=(18, 14))
    grid = fig.add_gridspec(3, 4, height_ratios=(1.1, 1, 1.1))
    fig.suptitle(
        f"{sc.name} — {kind}, mode {result.mode}, projection {result.projection}, "
        f"{sc.n} vehicles, {float(result.times[-1]):.0f} s\nrun directory: {run_dir}",
        fontsize=13,
    )

    track = fig.add_subplot(grid[0, :2])
    for i in range(sc.n):
        track.plot(S[:, i, 0], S[:, i, 1], color=colors[i], label=labels[i], lw=1)
    track.set_xlabel("x / m")
    track.set_ylabel("y / m")
    track.grid(True, alpha=0.3)

    ax = fig.add_subplot(grid[0, 2:], projection="3d")
    for i in range(sc.n):
        ax.plot(S[:, i, 0], S[:, i, 1], S[:, i, 2], color=colors[i], lw=1)
    ax.set_title("(c) positions, 3-D")
    ax.set_xlabel("x / m", labelpad=12)
    ax.set_ylabel("y / m", labelpad=8)
    ax.set_zlabel("z / m", labelpad=6)
    ax.set_box_aspect((3, 1, 0.8), zoom=1.3)
    ax.tick_params(labelsize=7)
    ax.yaxis.set_major_locator(MaxNLocator(4))

    ax = fig.add_subplot(grid[1, 0])
    ax.plot(t, S[:, :, 2], lw=1)
    ax.set_title("(b) heights")
    ax.set_xlabel("t / s")
    ax.set_ylabel("z / m")
    ax = fig.add_subplot(grid[1, 1])
    ax.plot(t, speed, lw=1)
    ax.set_title("(d) speeds")
    ax.set_xlabel("t / s")
    ax.set_ylabel("v / (m/s)")
    ax = fig.add_subplot(grid[1, 2])
    ax.plot(t, course, lw=1)
    ax.set_title("(e) course angles")
    ax.set_xlabel("t / s")
    ax.set_ylabel("θ / deg")
    ax = fig.add_subplot(grid[1, 3])
    floor = 1e-9
    ax.semilogy(result.times, np.maximum(result.formation_error, floor), label="formation / m")
    ax.semilogy(result.times, np.maximum(result.velocity_error, floor), label="velocity / (m/s)")
    ax.semilogy(result.times, np.maximum(result.altitude_error, floor), label="altitude / m")
    ax.set_title("(f) errors")
    ax.set_xlabel("t / s")
    ax.set_ylabel("error (units in the legend)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)

    _snapshot(fig.add_subplot(grid[2, 0]), result, snapshot_t, "(g) unorganised formation")
    _snapshot(fig.add_subplot(grid[2, 1]), result, float(t[-1]), "(h) final formation")
    ax = fig.add_subplot(grid[2, 2])
    rel = _formation_frame(S)
    for i in range(sc.n):
        ax.plot(rel[:, i, 0], rel[:, i, 1], color=colors[i], lw=1)
        ax.plot(rel[0, i, 0], rel[0, i, 1], "x", color=colors[i])
        ax.plot(rel[-1, i, 0], rel[-1, i, 1], "o", color=colors[i])
    ax.set_title("(i) paths in the formation frame\n(x: start, o: end)")
    _formation_axes(ax)
    info = fig.add_subplot(grid[2, 3])
    info.axis("off")
    info.text(0.0, 1.0, _caption(result, kind), va="top", fontsize=9, family="monospace")
    if sc.n <= 12:
        info.legend(*track.get_legend_handles_labels(), loc="lower left", ncols=3, fontsize=8)

    fig.tight_layout()
    fig.canvas.draw()
    track.set_title(f"(a) ground track, XOY plane{_stretch_note(track)}")
    return fig


def _stretch_note(ax) -> str:
    """How much more y is magnified than x on ``ax`` (a track is kilometres long)."""
    box = ax.get_window_extent()
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    ratio = ((x1 - x0) / box.width) / max((y1 - y0) / box.height, 1e-12)
    return f" (y magnified {ratio:.0f}× against x)" if ratio >= 1.5 else ""


def _caption(result: RunResult, kind: str) -> str:
    s = result.summary()
    conv = s["convergence_time_s"]
    lines = [
        f"{kind} run, {s['vehicles']} vehicles",
        f"mode {s['mode']}, projection {s['projection']}",
        "",
        "at the end:",
        f"  formation error {s['formation_error_m']:.3g} m",
        f"  velocity error  {s['velocity_error_mps']:.3g} m/s",
        f"  altitude error  {s['altitude_error_m']:.3g} m",
        "converged (< 0.5 m) " + ("never" if conv is None else f"at {conv:.1f} s"),
        "(limit exceedances: summary.json)",
        "",
        "(g), (h), (i): positions minus the",
        "fleet's centroid, equal aspect;",
        "hollow circles: the places the",
        "formation in force asks for",
    ]
    return "\n".join(lines)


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
    fig.suptitle(f"{results[0].scenario.name} — offline, modes side by side: {path.parent}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
