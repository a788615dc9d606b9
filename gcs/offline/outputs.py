"""Writing a run to disk: summary.json, details.json, timeseries.csv (no plotting here)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from gcs.core.result import RunResult


def write_run(result: RunResult, out: Path) -> dict[str, Path]:
    """Write the run's files into ``out`` (created) and return them by kind."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "summary": out / "summary.json",
        "details": out / "details.json",
        "timeseries": out / "timeseries.csv",
    }
    paths["summary"].write_text(json.dumps(result.summary(), indent=2) + "\n")
    paths["details"].write_text(json.dumps(result.details(), indent=2, default=_plain) + "\n")
    write_timeseries(result, paths["timeseries"])
    paths["series"] = out / "series.npz"
    write_series(result, paths["series"])
    return paths


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def write_series(result: RunResult, path: Path) -> None:
    """The run's series in one ``.npz`` (what ``python -m gcs report`` plots from)."""
    np.savez_compressed(
        path,
        times=result.times,
        formation_error=result.formation_error,
        velocity_error=result.velocity_error,
        altitude_error=result.altitude_error,
        record_times=result.record_times,
        record_states=(
            result.record_states if result.record_states is not None else np.zeros((0, 0, 6))
        ),
        final_state=result.final_state,
        mode=result.mode,
        projection=result.projection,
        mission=_mission_path(result.scenario.source),
        wall_time_s=result.wall_time_s,
    )


def _mission_path(source: str) -> str:
    p = Path(source)
    return str(p.resolve()) if p.exists() else source


def read_series(path: Path) -> RunResult:
    """A RunResult from ``series.npz`` (and its mission file, for names and limits)."""
    from gcs.core.metrics import ViolationCounter
    from gcs.mission import load_mission

    data = np.load(path, allow_pickle=False)
    # the run was flown: redraw it even if it needed --allow-disconnected
    sc = load_mission(str(data["mission"]), allow_disconnected=True)
    states = data["record_states"]
    return RunResult(
        scenario=sc,
        mode=str(data["mode"]),
        projection=str(data["projection"]),
        times=data["times"],
        formation_error=data["formation_error"],
        velocity_error=data["velocity_error"],
        altitude_error=data["altitude_error"],
        record_times=data["record_times"],
        record_states=states if states.size else None,
        violations=ViolationCounter(sc.limits, sc.dt),
        final_state=data["final_state"],
        wall_time_s=float(data["wall_time_s"]),
    )


def write_timeseries(result: RunResult, path: Path) -> None:
    """CSV at the recording rate: t, errors, topology, then x/y/z/vx/vy/vz per vehicle id.

    Units: s, m, m/s; frame as in the mission (x east, y north, z up).
    """
    sc = result.scenario
    idx = np.searchsorted(result.times, result.record_times - 1e-9)
    header = ["t_s", "formation_error_m", "velocity_error_mps", "altitude_error_m", "topology"]
    for vid in sc.vehicle_ids:
        header += [f"{q}_{vid}" for q in ("x", "y", "z", "vx", "vy", "vz")]
    from gcs.core.controller import FormationController  # local: only for the schedule

    ctl = FormationController(sc, result.mode, result.projection)
    with path.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(header)
        states = result.record_states
        for r, (t, k) in enumerate(zip(result.record_times, idx, strict=True)):
            row = [
                f"{t:.3f}",
                f"{result.formation_error[k]:.6g}",
                f"{result.velocity_error[k]:.6g}",
                f"{result.altitude_error[k]:.6g}",
                ctl.topology_at(float(t)),
            ]
            if states is not None:
                row += [f"{x:.6f}" for x in states[r].reshape(-1)]
            wr.writerow(row)
