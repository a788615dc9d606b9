"""Sim time that runs ``speed`` times faster than the wall clock, for the emulator.

:class:`protocol.clock.SimClock` is stepped by the owner of a simulation; the link emulator
usually has no such owner (it runs beside the fleet, often in its own process), so it
derives sim time from the wall clock instead: ``now() = start + speed · (wall − wall₀)``.
An 80 ms delay at ``speed = 4`` then waits 20 ms of wall time.
"""

from __future__ import annotations

import math

from fcbase.errors import ConfigError
from protocol.clock import Clock, WallClock

__all__ = ["ScaledClock"]


class ScaledClock:
    """``speed`` × wall time, seconds; satisfies :class:`protocol.clock.Clock`.

    Args:
        speed: sim seconds per wall second (finite, > 0).
        wall: the wall clock (injected for tests; a :class:`WallClock` by default).
        start: sim time at construction, s.
    """

    def __init__(
        self, speed: float = 1.0, *, wall: Clock | None = None, start: float = 0.0
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        self.speed = float(speed)
        self.wall = wall if wall is not None else WallClock()
        self._wall0 = self.wall.now()
        self._start = float(start)

    def now(self) -> float:
        """Sim time, s."""
        return self._start + (self.wall.now() - self._wall0) * self.speed

    def wall_at(self, t: float) -> float:
        """Wall-clock time at which sim time reaches ``t``."""
        return self._wall0 + (t - self._start) / self.speed

    async def sleep_until(self, t: float) -> None:
        """Return once sim time reaches ``t``."""
        await self.wall.sleep_until(self.wall_at(t))

    async def sleep(self, duration: float) -> None:
        """Return once ``duration`` sim seconds have passed."""
        await self.sleep_until(self.now() + duration)
