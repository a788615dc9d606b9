"""Running a scenario offline with a progress bar and writing its report files."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from gcs.core.result import RunResult
from gcs.core.scenario import Mode, Projection, Scenario
from gcs.offline.outputs import write_run
from gcs.offline.plots import comparison, figure3
from gcs.offline.simulator import simulate


def run_and_write(
    sc: Scenario,
    out: Path,
    mode: Mode | None = None,
    projection: Projection | None = None,
    *,
    progress: bool = True,
    plots: bool = True,
    label: str | None = None,
) -> tuple[RunResult, dict[str, Path]]:
    """Simulate with a tqdm bar on stderr, then write summary, details, CSV and plots."""
    steps = round(sc.duration / sc.dt)
    desc = label or f"{sc.name} [{mode or sc.mode}]"
    with tqdm(total=steps, desc=desc, unit="step", disable=not progress, leave=False) as bar:
        result = simulate(sc, mode, projection, progress=bar.update)
    paths = write_run(result, out)
    if plots and result.record_states is not None:
        paths["figure3"] = figure3(result, out / "figure3.png")
    return result, paths


def compare_plot(results: list[RunResult], out: Path) -> Path:
    return comparison(results, out / "comparison.png")
