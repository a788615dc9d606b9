"""Writing a run to disk: summary.json, details.json, timeseries.csv (no plotting here)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from gcs.offline.simulator import RunResult


def write_run(result: RunResult, out: Path) -> dict[str, Path]:
    """Write the run's files into ``out`` (created) and return them by kind."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "summary": out / "summary.json",
        "details": out / "details.json",
        "timeseries": out / "timeseries.csv",
    }
    paths["summary"].write_text(json.dumps(result.summary(), indent=2) + "\n")
    paths["details"].write_text(json.dumps(result.details(), indent=2) + "\n")
    write_timeseries(result, paths["timeseries"])
    return paths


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
