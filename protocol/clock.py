"""The one clock interface, injected everywhere that needs time.

Three implementations:

* :class:`WallClock` reads the monotonic wall clock (and, for the rare field that needs
  it, UNIX time). It is the only place in the project that calls :mod:`time`.
* :class:`ScaledClock` is ``speed`` × wall time, for a process that runs beside a
  simulation without owning it (the link emulator, ``gcs serve --speed X``): an 80 ms
  delay at ``speed = 4`` then waits 20 ms of wall time.
* :class:`SimClock` is simulated time derived from an integer step count,
  ``now() == step * dt`` exactly, so runs are reproducible and timestamps never drift.
  Whoever owns the simulation calls :meth:`SimClock.advance`; other coroutines wait on
  sim time with :meth:`SimClock.sleep_until`. Pacing against the wall clock is
  separate: :meth:`SimClock.steps_due` and :meth:`SimClock.pace` keep sim time ``speed``
  times faster than wall time (``speed = inf`` free-runs).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
import time
from typing import Protocol, runtime_checkable

from fcbase.errors import ConfigError

__all__ = ["Clock", "ScaledClock", "SimClock", "WallClock"]


@runtime_checkable
class Clock(Protocol):
    """What the project needs from a clock: a monotonic ``now()`` in seconds and waits on it."""

    def now(self) -> float:
        """Current time on this clock, seconds (monotonic; the epoch is the clock's own)."""
        ...

    async def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t``."""
        ...

    async def sleep(self, duration: float) -> None:
        """Return once ``duration`` seconds of this clock have passed."""
        ...


class WallClock:
    """Monotonic wall time (``time.monotonic``); ``unix()`` for UNIX-epoch fields only."""

    def now(self) -> float:
        return time.monotonic()

    def unix(self) -> float:
        """Seconds since the UNIX epoch (for SYSTEM_TIME-like fields, never for intervals)."""
        return time.time()

    async def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        await asyncio.sleep(delay if delay > 0 else 0)

    async def sleep(self, duration: float) -> None:
        await asyncio.sleep(duration if duration > 0 else 0)


class ScaledClock:
    """``speed`` × wall time, seconds; satisfies :class:`Clock`.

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


class SimClock:
    """Simulated time: ``now() = step × dt`` with an integer step count.

    Args:
        dt: the step, s (> 0).
        speed: sim seconds per wall second for pacing; ``math.inf`` free-runs.
        wall: the wall clock used for pacing (injected for tests).
        step: the initial step count.

    :meth:`advance` is called by the simulation's owner; :meth:`sleep_until` waits for
    it (it never returns by itself). :meth:`steps_due` / :meth:`pace` derive how many
    steps the owner should run to keep up with ``speed`` × wall time.
    """

    def __init__(
        self,
        dt: float,
        *,
        speed: float = 1.0,
        wall: WallClock | None = None,
        step: int = 0,
    ) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        if not speed > 0:
            raise ValueError(f"speed must be > 0 (or inf), got {speed!r}")
        self.dt = float(dt)
        self.speed = float(speed)
        self.wall = wall if wall is not None else WallClock()
        self._step = int(step)
        self._waiters: list[tuple[int, int, asyncio.Future[None]]] = []
        self._tiebreak = itertools.count()
        self._anchor_wall: float | None = None
        self._anchor_step = 0
        self._stepped_at: float | None = None
        self.overruns = 0
        """How many times pacing gave up catching up and re-anchored (see :meth:`steps_due`)."""

    # -- sim time -----------------------------------------------------------------
    @property
    def step(self) -> int:
        """Steps taken so far."""
        return self._step

    def now(self) -> float:
        """Sim time, s (``step × dt``)."""
        return self._step * self.dt

    def reading(self) -> float:
        """What a real autopilot's clock reads now, s: ``now()`` plus the wall time since the
        last :meth:`advance` × ``speed``, capped at one step (the next step has not run).

        ``now()`` moves in steps of dt; a clock answered between steps (TIMESYNC) would
        read up to dt low, and a peer estimating its offset from such answers would see
        the offset wander by up to dt as the answers fall at different points between
        steps. Free-running (``speed = inf``), unpaced (never anchored: a test or a lockstep
        owner stepping it), or before the first paced step: ``now()``.
        """
        t = self._step * self.dt
        if self._stepped_at is None:
            return t
        since = (self.wall.now() - self._stepped_at) * self.speed
        return t + min(max(since, 0.0), self.dt)

    def step_at(self, t: float) -> int:
        """The first step whose time is ``>= t`` (with a nanosecond tolerance)."""
        return max(0, math.ceil(t / self.dt - 1e-9))

    def advance(self, n: int = 1) -> float:
        """Advance sim time by ``n`` steps, wake every waiter that is due; return ``now()``."""
        self._step += n
        if self._anchor_wall is not None and not math.isinf(self.speed):
            self._stepped_at = self.wall.now()  # paced: the wall time of this step
        w = self._waiters
        while w and w[0][0] <= self._step:
            _, _, fut = heapq.heappop(w)
            if not fut.done():
                fut.set_result(None)
        return self.now()

    async def sleep_until(self, t: float) -> None:
        """Return once sim time reaches ``t`` (driven by :meth:`advance`)."""
        target = self.step_at(t)
        if target <= self._step:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiters, (target, next(self._tiebreak), fut))
        await fut

    async def sleep(self, duration: float) -> None:
        await self.sleep_until(self.now() + duration)

    # -- pacing against the wall clock --------------------------------------------
    def anchor(self) -> None:
        """Tie the current sim time to the current wall time (start of pacing)."""
        self._anchor_wall = self.wall.now()
        self._anchor_step = self._step

    def wall_deadline(self, step: int) -> float:
        """Wall time at which ``step`` is due under the current anchor."""
        if self._anchor_wall is None:
            self.anchor()
        assert self._anchor_wall is not None
        if math.isinf(self.speed):
            return self._anchor_wall
        return self._anchor_wall + (step - self._anchor_step) * self.dt / self.speed

    def lag(self) -> float:
        """How far sim time is behind its pacing target, in wall seconds (< 0: ahead)."""
        if math.isinf(self.speed):
            return 0.0
        return self.wall.now() - self.wall_deadline(self._step)

    def steps_due(self, max_steps: int = 1_000, max_lag: float = 0.5) -> int:
        """Steps that should run now to keep pace (0 if the next one is not yet due).

        The step from ``s`` to ``s + 1`` is due once the wall clock reaches
        ``wall_deadline(s + 1)``, so sim time never runs ahead of ``speed`` × wall time.
        Free-running (``speed = inf``) always returns 1. If the next step has been due for
        more than ``max_lag`` wall seconds (an overloaded machine), pacing re-anchors so it
        does not try to catch up in a burst; each such event is counted in ``overruns``.
        The lag is counted from the next step's deadline, not the current step's: in slow
        motion a step lasts ``dt / speed`` of wall time (0.5 s at Δt = 0.05 s and speed 0.1),
        and counted from the current step every due step was "behind" by that much, so
        pacing re-anchored forever and sim time never moved (a 100-agent benchmark at speed
        0.1 never got a vehicle's first packet).
        """
        if math.isinf(self.speed):
            return 1
        now = self.wall.now()
        if now - self.wall_deadline(self._step + 1) > max_lag:
            self.overruns += 1
            self._anchor_wall = now
            self._anchor_step = self._step
        due_until = self._anchor_step + math.floor(
            (now - self._anchor_wall) * self.speed / self.dt + 1e-9  # type: ignore[operator]
        )
        return max(0, min(max_steps, due_until - self._step))

    async def pace(self) -> None:
        """Sleep on the wall clock until the next step is due (returns at once if free-running)."""
        if math.isinf(self.speed):
            await asyncio.sleep(0)
            return
        await self.wall.sleep_until(self.wall_deadline(self._step + 1))
