"""Mission switching in flight: which missions may replace the one flown, and when.

A mission uploaded (or handed over) while the fleet flies is checked against the flight
here: it must name the same fleet in the same order and fly the same Δt (the vehicles
are not re-engaged, their links are not re-made, the control grid does not move). An
accepted mission waits in :class:`MissionSwitch` until the next control tick takes it;
a newer request before that replaces it (the last upload wins).

No I/O and no clock: the service decides when the tick is and how the controller
restarts from the fleet's state (:meth:`gcs.service.tick.ControlTick.retarget`).
"""

from __future__ import annotations

from dataclasses import dataclass

from fcbase.errors import ConfigError
from gcs.core.scenario import Scenario


def check_fits(flying: Scenario, new: Scenario) -> None:
    """Refuse ``new`` unless it can replace ``flying`` in flight.

    Raises:
        ConfigError: another fleet (ids or order), or another Δt.
    """
    if tuple(new.vehicle_ids) != tuple(flying.vehicle_ids):
        raise ConfigError(
            f"the uploaded fleet {list(new.vehicle_ids)} is not the fleet in flight "
            f"{list(flying.vehicle_ids)}"
        )
    if abs(new.dt - flying.dt) > 1e-12:
        raise ConfigError(f"simulation.dt {new.dt} differs from the {flying.dt} s in flight")


@dataclass(frozen=True)
class PendingMission:
    """A mission accepted for the next tick, with its YAML text (None: its file)."""

    scenario: Scenario
    text: str | None = None


class MissionSwitch:
    """Holds the mission that the next control tick switches to."""

    def __init__(self) -> None:
        self.pending: PendingMission | None = None

    def request(self, flying: Scenario, new: Scenario, text: str | None = None) -> None:
        """Accept ``new`` (checked with :func:`check_fits`) for the next tick."""
        check_fits(flying, new)
        self.pending = PendingMission(new, text)

    def take(self) -> PendingMission | None:
        """The mission to switch to now, if one waits (it no longer does after)."""
        got, self.pending = self.pending, None
        return got
