"""When a control tick runs: the vehicles' step grid, lockstep's waits, the followed clock.

Ticks follow the vehicles' own step grid (:meth:`TickPacer.measure_phase`: its phase φ
from the sample times): the tick for step k wakes ``tick_offset``·Δt after it, with
step k's telemetry in hand (:meth:`TickPacer.next_tick`).

In lockstep (simulated fleets, a :class:`protocol.clock.SimClock`) a tick for step k
also waits, bounded in wall time, until every live vehicle's telemetry of step
k − ``horizon`` is in; with ``hold`` the samples are held back until then (a jitter
buffer of the downlink bound), so what a tick sees does not depend on arrival races.
Across processes (``follow``) the service's SimClock is moved by the fleet's telemetry
times (:meth:`TickPacer.follow`) and runs on at wall speed when none comes.

No sockets; the clock is the injected one.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable

import numpy as np

from gcs.core.tracks import TrackStore
from protocol.clock import Clock, SimClock

LOCKSTEP_TAKEOVER_GRID = 2.0
"""Lockstep: the mission starts at a multiple of this many seconds of sim time."""


class TickPacer:
    """The tick schedule of ``n`` vehicles stepping every ``dt`` s on ``clock``.

    ``ingest(i, t, state)`` puts a sample into the tracks (at once, or when lockstep
    releases it); ``on_expired(t, late)`` is told of a lockstep wait for the tick at
    ``t`` that expired without the vehicles ``late`` (n,) mask.
    """

    def __init__(
        self,
        clock: Clock,
        tracks: TrackStore,
        dt: float,
        ingest: Callable[[int, float, np.ndarray], None],
        on_expired: Callable[[float, np.ndarray], None],
        *,
        lockstep: bool = False,
        lead: int = 0,
        horizon: int = 0,
        hold: bool = True,
        follow: bool = False,
        link_timeout: float = 2.0,
        lockstep_timeout: float = 5.0,
        tick_offset: float | None = None,
        ingest_many: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None,
    ) -> None:
        n = tracks.n
        self.ingest_many = ingest_many
        self.clock = clock
        self.tracks = tracks
        self.dt = dt
        self.ingest = ingest
        self.on_expired = on_expired
        self.lockstep = lockstep
        self.lead = lead
        self.horizon = horizon
        self.follow_clock = follow
        self.link_timeout = link_timeout
        self.lockstep_timeout = lockstep_timeout
        if tick_offset is None:
            tick_offset = 0.0 if isinstance(clock, SimClock) else 0.3
        self.tick_offset = tick_offset
        self.phi: float | None = None
        """Where the vehicles' steps fall on the service clock (s), once measured."""
        self._sample_event = asyncio.Event()
        self._newest_sample = -math.inf
        self._gave_up = np.zeros(n, dtype=bool)  # lockstep: waited out, until it sends
        self._arrived = np.full(n, -np.inf)  # newest sample time received, per vehicle
        self.buffering = lockstep and horizon > 0 and hold
        self._held: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        """Held samples: (times, arrival numbers, vehicles, states) per arrival batch."""
        self._held_first = math.inf  # the earliest held time
        self._held_seq = 0
        self._ticking = False
        self._followed_at = -math.inf

    @property
    def stamp_lead(self) -> float:
        """What a setpoint's stamp is ahead of the tick that computes it (s): the step it
        is for (lockstep: ``lead`` steps on; otherwise the tick's own)."""
        return self.lead * self.dt if self.lockstep else 0.0

    # -- samples -----------------------------------------------------------------------
    def sample(self, i: int, t: float, state: np.ndarray) -> None:
        """Vehicle i's sample of time ``t`` arrived (accepted by its link)."""
        self._newest_sample = max(self._newest_sample, t)
        self._arrived[i] = max(self._arrived[i], t)
        self._sample_event.set()
        self._gave_up[i] = False
        if self.buffering:
            # lockstep with a delayed downlink: a sample is used from tick t + horizon on,
            # never earlier, whenever it happened to arrive (a jitter buffer of the bound)
            self._held_seq += 1
            self._hold(
                np.array([t], dtype=float),
                np.array([self._held_seq], dtype=np.int64),
                np.array([i], dtype=np.int64),
                np.asarray(state, dtype=float)[None],
            )
        else:
            self.ingest(i, t, state)

    def sample_many(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray) -> None:
        """Samples of the distinct vehicles ``rows`` (k,) at times ``t``: :meth:`sample`
        for all of them (``ingest_many(rows, t, states)`` takes them to the tracks)."""
        if not rows.size:
            return
        if self.buffering:
            # :meth:`sample` for each, as masks (Python's max() there skips a NaN: fmax)
            self._newest_sample = max(self._newest_sample, float(np.fmax.reduce(t)))
            self._arrived[rows] = np.fmax(self._arrived[rows], t)
            self._sample_event.set()
            self._gave_up[rows] = False
            seq = self._held_seq + 1 + np.arange(rows.size, dtype=np.int64)
            self._held_seq += rows.size
            self._hold(
                np.asarray(t, dtype=float).copy(),
                seq,
                np.asarray(rows, dtype=np.int64).copy(),
                np.asarray(states, dtype=float).copy(),
            )
            return
        self._newest_sample = max(self._newest_sample, float(t.max()))
        self._arrived[rows] = np.maximum(self._arrived[rows], t)
        self._sample_event.set()
        self._gave_up[rows] = False
        assert self.ingest_many is not None
        self.ingest_many(rows, t, states)

    def _hold(self, t: np.ndarray, seq: np.ndarray, rows: np.ndarray, states: np.ndarray):
        """Keep samples (arrays of one arrival batch) until their tick releases them."""
        self._held.append((t, seq, rows, states))
        self._held_first = min(self._held_first, float(np.fmin.reduce(t)))

    @property
    def held(self) -> int:
        """Samples held back (lockstep's jitter buffer)."""
        return sum(c[0].size for c in self._held)

    def release(self, upto: float) -> None:
        """Lockstep: hand the held samples taken at or before ``upto`` to the tracks, in
        (time, arrival) order; with ``ingest_many`` in runs of distinct vehicles, greedy
        in that order (one run per step of the fleet), which is ingesting them one by
        one (issue 12: no Python per sample). Times are finite (the plausibility gate
        refuses others); a NaN time would be held for ever."""
        lim = upto + 1e-9
        if not self._held or not self._held_first <= lim:
            return
        chunks = self._held
        if len(chunks) == 1:
            t, seq, rows, states = chunks[0]
        else:
            t, seq, rows, states = (np.concatenate([c[j] for c in chunks]) for j in range(4))
        due = t <= lim
        keep = ~due
        self._held = [(t[keep], seq[keep], rows[keep], states[keep])] if keep.any() else []
        self._held_first = float(np.fmin.reduce(t[keep])) if keep.any() else math.inf
        order = np.flatnonzero(due)
        order = order[np.lexsort((seq[order], t[order]))]
        t, rows, states = t[order], rows[order], states[order]
        if self.ingest_many is None:
            for k in range(rows.size):
                self.ingest(int(rows[k]), float(t[k]), states[k])
            return
        # a run ends before the first vehicle it has already (prev: the position of that
        # vehicle's previous sample in the order, or -1)
        by = np.argsort(rows, kind="stable")
        prev = np.full(rows.size, -1, dtype=np.int64)
        same = rows[by[1:]] == rows[by[:-1]]
        prev[by[1:][same]] = by[:-1][same]
        a = 0
        while a < rows.size:
            again = np.flatnonzero(prev[a + 1 :] >= a)
            b = rows.size if not again.size else a + 1 + int(again[0])
            self.ingest_many(rows[a:b], t[a:b], states[a:b])
            a = b

    def release_before_ticking(self, now: float) -> None:
        """Before the first tick: samples held ``horizon`` steps reach the tracks (so the
        readiness checks and the grid phase see them)."""
        if self.buffering and not self._ticking:
            self.release(now - self.horizon * self.dt)

    # -- the followed clock --------------------------------------------------------------
    def stamp(self, t: float) -> None:
        """Lockstep across processes: a position stamp, before the gate judges it. The
        clock follows it at once, so the fleet's telemetry is never "future" to the
        clock that is meant to be the fleet's (before it is coupled the fleet runs at
        real time while the service clock waits for telemetry)."""
        self._newest_sample = max(self._newest_sample, t)
        self.follow()

    def follow(self) -> None:
        """Lockstep across processes: move the service clock to the newest telemetry time."""
        clock = self.clock
        assert isinstance(clock, SimClock)
        if math.isfinite(self._newest_sample):
            ahead = clock.step_at(self._newest_sample - 0.5 * clock.dt) - clock.step
            if ahead > 0:
                self._followed_at = clock.wall.now()
                clock.advance(ahead)

    async def follow_idle(self) -> None:
        """Lockstep across processes: with no telemetry for ``lockstep_timeout`` wall
        seconds (no fleet yet, or it is gone) the service clock runs on at wall speed, so
        connect and link timeouts still expire."""
        clock = self.clock
        assert isinstance(clock, SimClock)
        self._followed_at = clock.wall.now()
        period = 0.1
        while True:
            await clock.wall.sleep(period)
            if clock.wall.now() - self._followed_at > self.lockstep_timeout:
                clock.advance(max(1, round(period / clock.dt)))

    # -- ticks -------------------------------------------------------------------------
    def measure_phase(self) -> float:
        """Where the vehicles' steps fall on the service clock: φ with samples at φ + kΔt.

        A circular mean of the sample times modulo Δt (the simulated vehicles step on
        one grid; a real autopilot's samples give the phase of its estimator).
        """
        dt = self.dt
        t = self.tracks.times[np.isfinite(self.tracks.times)]
        if t.size == 0:
            self.phi = 0.0
        else:
            ang = np.angle(np.mean(np.exp(2j * np.pi * t / dt)))
            self.phi = float((ang / (2 * np.pi) * dt) % dt)
        return self.phi

    async def next_tick(self, t_cmd: float) -> float:
        """Wait for the tick of step time ``t_cmd`` (a little after it, once its telemetry
        is in) and return the step time the wake-up belongs to (later if we fell behind).

        A setpoint computed then applies from that step on: the vehicle uses the newest
        setpoint it has when it integrates its next step. Needs :meth:`measure_phase`.
        """
        dt = self.dt
        phi = self.phi
        assert phi is not None
        # back onto the grid: t accumulates as t + Δt, and after thousands of ticks its
        # float error would wake a stepped clock one step late (a skipped tick)
        t_cmd = phi + round((t_cmd - phi) / dt) * dt
        await self.clock.sleep_until(t_cmd + self.tick_offset * dt)
        k = math.floor((self.clock.now() - phi) / dt + 1e-6)
        t = max(t_cmd, phi + k * dt)
        if self.lockstep:
            await self.await_telemetry(t)
        return t

    async def await_telemetry(self, t: float) -> None:
        """Lockstep: wait until every live vehicle's telemetry of step t − horizon is in,
        at most ``lockstep_timeout`` wall seconds (an expiry is reported to
        ``on_expired``; those vehicles are not waited for again until they send)."""
        dt = self.dt
        # a vehicle that streams slower than every step (its rate not yet raised) is
        # waited for up to its own sample interval
        self._ticking = True
        T = self.tracks.times
        t_new, t_prev = T[:, -1], T[:, -2]
        both = np.isfinite(t_new) & np.isfinite(t_prev)
        # one sample only: up to 1 s (its rate unknown); none: one step
        interval = np.where(
            both,
            np.clip(np.where(both, t_new, 0.0) - np.where(both, t_prev, 0.0), dt, 1.0),
            np.where(np.isfinite(t_new), 1.0, dt),
        )
        upto = t - self.horizon * dt
        need = upto - (interval - dt) - 1e-9
        wall = self.clock.wall  # type: ignore[attr-defined]
        deadline = None
        while True:
            latest = self._arrived
            live = ((t - latest) < self.link_timeout) & ~self._gave_up
            late = live & (latest < need)
            if not late.any():
                self.release(upto)
                return
            if deadline is None:
                deadline = wall.now() + self.lockstep_timeout
            left = deadline - wall.now()
            if left <= 0:
                # go on without them, and do not wait for them again until they send
                self._gave_up |= late
                self.on_expired(t, late)
                self.release(upto)
                return
            self._sample_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self._sample_event.wait()
