"""Mission files: YAML -> validated, frozen -> compiled :class:`gcs.core.scenario.Scenario`.

The format is described in ``missions/README.md``. Every problem in a file is reported
in one :class:`MissionError` whose ``issues`` read ``file:line: key.path: message``.
"""

from fcbase.errors import MissionError
from gcs.mission.compile import load_mission, load_mission_text
from gcs.mission.safety import FlightConstraints

__all__ = ["FlightConstraints", "MissionError", "load_mission", "load_mission_text"]
