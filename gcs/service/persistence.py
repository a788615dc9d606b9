"""The run directory's mission and progress: what a restarted daemon resumes from.

A daemon keeps the mission in force in ``RUN_DIR/mission.yaml`` (rewritten on every
switch) and where it is in ``RUN_DIR/progress.json`` (about once a second of the
service clock); ``gcs serve --resume`` reads both back (:func:`resume_point`). Every
write goes to a temporary file first and replaces the old one, so a crash mid-write
leaves the previous version, never half of one.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

MISSION_FILE = "mission.yaml"
PROGRESS_FILE = "progress.json"


def _replace(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


class RunFiles:
    """Writes the mission and progress of a flight into ``run_dir`` (None: nowhere).

    ``unix_time`` is the injected clock's UNIX time, for the progress stamp."""

    def __init__(self, run_dir: Path | str | None, unix_time: Callable[[], float]) -> None:
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.unix_time = unix_time
        self.mission_text: str | None = None
        """The text of the mission last kept (None: none yet, or its file is gone)."""

    def keep_mission(self, source: str | Path, text: str | None = None) -> None:
        """Keep a mission (``text``, or the file it was loaded from) as the one in force."""
        if self.run_dir is None:
            return
        if text is None:
            src = Path(source)
            text = src.read_text() if src.is_file() else None
        if text is None:
            return
        self.mission_text = text
        _replace(self.run_dir / MISSION_FILE, text)

    def keep_progress(self, mission: str, mission_time_s: float, flight_time_s: float) -> None:
        """Record how far the flight is: mission name, mission and flight time (s)."""
        if self.run_dir is None:
            return
        doc = {
            "mission": mission,
            "mission_time_s": mission_time_s,
            "flight_time_s": flight_time_s,
            "unix_time": self.unix_time(),
        }
        _replace(self.run_dir / PROGRESS_FILE, json.dumps(doc) + "\n")


@dataclass(frozen=True)
class ResumePoint:
    """Where a persisted flight resumes: the mission file and the mission time (s)."""

    mission: Path
    mission_time_s: float


def resume_point(run_dir: Path | str) -> ResumePoint | None:
    """The persisted mission of ``run_dir`` and its progress (0 s if none was written);
    None if no mission was persisted there."""
    run = Path(run_dir)
    mission = run / MISSION_FILE
    if not mission.exists():
        return None
    progress = run / PROGRESS_FILE
    start = 0.0
    if progress.exists():
        start = float(json.loads(progress.read_text())["mission_time_s"])
    return ResumePoint(mission, start)
