"""What a flight leaves behind: its series, counters, events and the RunResult (no I/O).

:class:`Recorder` is fed by the service (a sample arrived, a tick ran, a metric instant
came) and builds the :class:`RunResult` at the end or at any moment. It reads no socket
and no clock of its own: times are handed in (service clock, s); the wall time of ticks
and of the flight is measured with the injected ``perf_counter`` (a monotonic wall
clock, s), only for the figures about speed and latency.

The series are on the flight's time axis (s since takeover, ``flight``); the mission's
references are read at mission time (``tau``). Positions ENU in the common frame (m).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.core.metrics import ViolationCounter, altitude_error, formation_error, velocity_error
from gcs.core.predict import read_ahead
from gcs.core.result import RunResult
from gcs.core.tracks import is_every_row
from gcs.service.dialect import dialect

STALL_WARNING = 0.25
"""A gap between two control ticks (s, service clock) worth a warning: half of PX4's
default offboard-loss timeout."""


AGE_DEPTH = 1024
"""Sample ages kept per link for the record's age percentiles (the newest ones)."""

_NO_PATH = np.zeros((0, 1, 6))
"""No predicted path: :meth:`Recorder.metrics` reads within the samples only."""


class Arrivals:
    """Per-link arrival figures of ``n`` links as arrays (ages: arrival − sample time, s)."""

    def __init__(self, n: int, depth: int = AGE_DEPTH) -> None:
        self.depth = depth
        self.samples = np.zeros(n, dtype=np.int64)
        self.ahead = np.zeros(n, dtype=np.int64)
        """Samples whose mapped time was after their arrival (a TIMESYNC offset error)."""
        self.ahead_max = np.zeros(n)
        """The largest such excess, s: a lower bound on the offset error."""
        self.ring = np.zeros((n, depth))

    def arrived(self, rows: np.ndarray, t: np.ndarray, now: float) -> None:
        """Samples of times ``t`` (k,) of the distinct links ``rows`` arrived at ``now``."""
        age = now - np.asarray(t, dtype=float)
        ahead = age < 0
        if ahead.any():
            # mapped after its own arrival: the TIMESYNC offset is off by at least -age
            # (docs/service.md, "Clocks"); the age of a sample is never negative
            r = rows[ahead]
            self.ahead[r] += 1
            self.ahead_max[r] = np.maximum(self.ahead_max[r], -age[ahead])
            age = np.maximum(age, 0.0)
        self.ring[rows, self.samples[rows] % self.depth] = age
        self.samples[rows] += 1

    def ages(self, row: int) -> np.ndarray:
        """Row's newest ages (up to ``depth``), oldest first."""
        k = int(self.samples[row])
        if k <= self.depth:
            return self.ring[row, :k].copy()
        return np.roll(self.ring[row], -(k % self.depth))


class LinkStats:
    """Measured figures of one link: row ``row`` of ``arrivals`` (default: its own)."""

    def __init__(self, arrivals: Arrivals | None = None, row: int = 0) -> None:
        self.arrivals = arrivals if arrivals is not None else Arrivals(1)
        self.row = row

    @property
    def samples(self) -> int:
        return int(self.arrivals.samples[self.row])

    @property
    def ahead(self) -> int:
        return int(self.arrivals.ahead[self.row])

    @property
    def ahead_max_s(self) -> float:
        return float(self.arrivals.ahead_max[self.row])

    @property
    def ages(self) -> list[float]:
        return self.arrivals.ages(self.row).tolist()

    def arrived(self, t: float, now: float) -> None:
        """A sample of time ``t`` arrived at ``now`` (service clock, s)."""
        self.arrivals.arrived(np.array([self.row]), np.array([t]), now)

    def as_dict(self, link) -> dict:
        """The figures with ``link``'s (a :class:`gcs.service.link.VehicleLink`)."""
        a = self.arrivals.ages(self.row)
        if not a.size:
            a = np.array([math.nan])
        total = link.unique_frames + link.lost
        return {
            "sysid": link.expected_sysid,
            "dialect": dialect(link.status).value,
            "reference_acks": {
                "accepted": link.reference_acks.accepted,
                "refused": dict(link.reference_acks.refused),
            },
            "position_samples": self.samples,
            "lost_estimate": link.lost,
            "loss_fraction": link.lost / total if total else 0.0,
            "age_mean_s": float(np.nanmean(a)),
            "age_p50_s": float(np.nanpercentile(a, 50)),
            "age_p99_s": float(np.nanpercentile(a, 99)),
            "samples_ahead_of_arrival": self.ahead,
            "clock_offset_error_min_s": self.ahead_max_s,
            "timesync_rtt_s": link.timesync.rtt if link.timesync.ready else None,
            "timesync_jumps": link.timesync.jumps,
            "decode": link.decode_counts(),
            "rejected": link.rejected,
            "stream_rerequests": link.watchdog.requests,
            "reboots": len(link.reboot_times),
            # STATUSTEXTs received, and those beyond the log's rate (gcs.service.vehicle_texts)
            "statustext": {
                "received": link.texts.received.get(link.index, 0),
                "not_logged": link.texts.unlogged.get(link.index, 0),
            },
        }


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


@dataclass(frozen=True)
class MetricSample:
    """The newest point of the metric series."""

    t_s: float
    """Flight time (s since takeover) of the telemetry it was computed from."""
    formation_error_m: float
    velocity_error_mps: float
    altitude_error_m: float


class Recorder:
    """Series (formation, velocity, altitude errors; recorded states), limit violations
    between consecutive samples, per-link figures, tick counters and events of one flight,
    for ``n`` vehicles flying ``limits`` at step ``dt`` s."""

    def __init__(
        self,
        limits,
        dt: float,
        n: int,
        record_every: float,
        perf_counter: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.n = n
        self.record_every = record_every
        self.perf_counter = perf_counter
        self.viol = ViolationCounter(limits, dt)
        self.arrivals = Arrivals(n)
        self.stats = [LinkStats(self.arrivals, i) for i in range(n)]
        self.events: list[dict] = []
        """Link-health changes, reboots, mission switches, lost spanning trees (mission
        or flight time ``t``)."""
        self.switches: list[dict] = []
        """Mission switches: flight time and the mission flown from then on."""
        self.ticks = 0
        self.skipped_ticks = 0
        """Step slots with no control tick: the service woke too late for them and went
        on from the present step (no burst to catch up); each is one step more of the
        previous setpoint at every vehicle. Not a tick that ran late or long (those are
        ``tick_seconds``, ``stalls``), not a lockstep wait (``lockstep_waits_expired``)."""
        self.stalls = 0
        self.longest_tick_gap = 0.0
        self.lockstep_waits_expired = 0
        self.offboard_losses = 0
        """Vehicles that left OFFBOARD during the mission (failsafe trips)."""
        self.tick_seconds: list[float] = []
        self.wall0: float | None = None
        """perf_counter at takeover (None before)."""
        self._pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        # each vehicle's newest sample in the tracks: time, state, own-clock time (NaN: none)
        self._last_t = np.full(n, np.nan)
        self._last_s = np.zeros((n, 6))
        self._last_own = np.full(n, np.nan)
        self._t: list[float] = []
        self._ef: list[float] = []
        self._ev: list[float] = []
        self._ez: list[float] = []
        self._rec_t: list[float] = []
        self._rec_s: list[np.ndarray] = []

    # -- samples -----------------------------------------------------------------------
    def sample(
        self, i: int, t: float, state: np.ndarray, t0: float | None, own: float | None = None
    ) -> None:
        """Vehicle i's sample of time ``t`` went into the tracks: from takeover ``t0`` on,
        each step between two consecutive samples is checked against the limits, over the
        interval of the vehicle's own clock (``own``: t + its TIMESYNC offset; two samples
        mapped through different offsets are not dt apart on the service clock)."""
        own = t if own is None else own
        self.sample_many(np.array([i]), np.array([t]), np.asarray(state)[None], t0, np.array([own]))

    def sample_many(
        self,
        rows: np.ndarray,
        t: np.ndarray,
        states: np.ndarray,
        t0: float | None,
        own: np.ndarray | None = None,
    ) -> None:
        """:meth:`sample` for the distinct vehicles ``rows`` (k,) at once."""
        own = t if own is None else own
        if is_every_row(rows, self.n):  # every vehicle in order: whole arrays, no gathers
            self._sample_all(t, states, t0, own)
            return
        prev_t = self._last_t[rows]
        if t0 is not None:
            pair = (prev_t >= t0) & (t > prev_t) & (own > self._last_own[rows])
            if pair.any():
                r = rows[pair]
                self._pairs.append(
                    (self._last_s[r].copy(), states[pair].copy(), own[pair] - self._last_own[r])
                )
        newer = np.isnan(prev_t) | (t > prev_t)
        r = rows[newer]
        self._last_t[r] = t[newer]
        self._last_s[r] = states[newer]
        self._last_own[r] = own[newer]

    def _sample_all(self, t, states, t0, own) -> None:
        """:meth:`sample_many` of rows 0 … n − 1: the same arrays, by slices."""
        prev_t = self._last_t
        if t0 is not None:
            pair = (prev_t >= t0) & (t > prev_t) & (own > self._last_own)
            if pair.all():
                self._pairs.append((self._last_s.copy(), np.array(states), own - self._last_own))
            elif pair.any():
                self._pairs.append(
                    (self._last_s[pair], states[pair].copy(), own[pair] - self._last_own[pair])
                )
        newer = np.isnan(prev_t) | (t > prev_t)
        if newer.all():
            self._last_t[:] = t
            self._last_s[:] = states
            self._last_own[:] = own
            return
        self._last_t[newer] = t[newer]
        self._last_s[newer] = states[newer]
        self._last_own[newer] = own[newer]

    def forget(self, i: int) -> None:
        """Vehicle i's samples so far no longer pair with the next (its clock was reset)."""
        self._last_t[i] = np.nan
        self._last_own[i] = np.nan

    # -- ticks -------------------------------------------------------------------------
    def start_flight(self) -> None:
        """Takeover: the wall time of the flight is measured from now."""
        self.wall0 = self.perf_counter()

    def tick_took(self, seconds: float) -> None:
        """One control tick's wall time (s)."""
        self.tick_seconds.append(seconds)
        if len(self.tick_seconds) > 100_000:
            del self.tick_seconds[:50_000]

    def tick_gap(self, gap: float, skipped: int) -> bool:
        """The gap (s, service clock) to the next tick, with ``skipped`` ticks missed;
        True if it is a stall worth a warning (:data:`STALL_WARNING`)."""
        if skipped > 0:  # fell behind: continue from the present, do not burst
            self.skipped_ticks += skipped
        self.longest_tick_gap = max(self.longest_tick_gap, gap)
        if gap > STALL_WARNING:
            self.stalls += 1
            return True
        return False

    # -- metrics -----------------------------------------------------------------------
    def metrics(
        self,
        tracks,
        scenario,
        ctl,
        t0: float,
        tau0: float,
        t_first: float,
    ) -> None:
        """One point of the series from the tracks (a :class:`gcs.core.tracks.TrackStore`),
        at the newest time every vehicle has a sample for; and the violation check of the
        sample pairs since the last point. ``ctl`` gives the references flown; ``t0`` is
        the service time of mission time ``tau0``, ``t_first`` that of takeover."""
        latest = tracks.latest_time
        t_eval = float(np.min(latest))
        if not np.isfinite(t_eval) or t_eval < t0:
            return
        tau_e = t_eval - t0 + tau0  # mission time, for the mission's references
        flight = t_eval - t_first  # the series' time axis
        kern = getattr(ctl, "kernels", None)  # the controller's backend (none: numpy)
        jit = kern.jit if kern is not None else None
        every = np.arange(self.n)
        if jit is not None:  # the same reads compiled (gcs.core.kernels.replay.track_reads)
            from gcs.core.kernels import replay

            # (every read at or before the vehicle's newest sample: no path past it needed)
            st = read_ahead(tracks, _NO_PATH, 1.0, every, np.full(self.n, t_eval), replay)
        else:
            st, _ = tracks.read(every, np.full(self.n, t_eval))
        phase = scenario.phase_at(tau_e)
        r = scenario.formations[phase.formation]
        ref = ctl.reference
        if not self._t or flight > self._t[-1]:
            self._t.append(flight)
            self._ef.append(float(formation_error(st[None, :, :3], r, jit)[0]))
            zeta = None if ctl.mode == "basic" else ref.velocity(tau_e)
            self._ev.append(float(velocity_error(st[None, :, 3:], zeta)[0]))
            self._ez.append(float(altitude_error(st[None, :, 2], ref.altitude(tau_e), r[:, 2])[0]))
            if not self._rec_t or flight - self._rec_t[-1] >= self.record_every - 1e-9:
                self._rec_t.append(flight)
                self._rec_s.append(st.copy())
        if self._pairs:
            # with numba, pairs proven to keep every limit change no count (no numpy pass)
            over = -1 if jit is None else self._pairs_quiet()
            if over >= 0:
                self.viol.total_accel_over += over
            else:
                prev = np.concatenate([p[0] for p in self._pairs])
                nxt = np.concatenate([p[1] for p in self._pairs])
                dt = np.concatenate([p[2] for p in self._pairs])
                self.viol.update_pairs(prev, nxt, dt)
            self._pairs.clear()

    def _pairs_quiet(self) -> int:
        """If every pair kept since the last point provably keeps every limit, so that
        :meth:`gcs.core.metrics.ViolationCounter.update_pairs` would change no count or
        worst value, how many of them it would count in ``total_accel_over``; else −1
        (:func:`gcs.core.kernels.pairs.pairs_quiet`)."""
        from gcs.core.kernels import pairs

        v = self.viol
        lim = v.limits
        bounds = (
            float(lim.v_min), float(lim.v_max), float(lim.a_min), float(lim.a_max),
            float(lim.omega_min), float(lim.omega_max), float(lim.zdot_min),
            float(lim.zdot_max), float(lim.zddot_min), float(lim.zddot_max),
            float(v.min_speed_for_heading),
            max(abs(lim.a_min), abs(lim.a_max)) * (1 + v.tol),  # (update_pairs's bound)
        )  # fmt: skip
        total = 0
        for p0, p1, dt in self._pairs:
            a0 = np.ascontiguousarray(p0, dtype=float)
            a1 = np.ascontiguousarray(p1, dtype=float)
            got = pairs.pairs_quiet(a0, a1, np.ascontiguousarray(dt, dtype=float), *bounds)
            if got < 0:
                return -1
            total += got
        return total

    def latest(self) -> MetricSample | None:
        """The newest point of the series, or None before the first."""
        if not self._t:
            return None
        return MetricSample(self._t[-1], self._ef[-1], self._ev[-1], self._ez[-1])

    def achieved_speed(self) -> float | None:
        """Flight (sim) seconds per wall second since takeover, or None before it."""
        if self.wall0 is None or not self._t:
            return None
        wall = self.perf_counter() - self.wall0
        return self._t[-1] / wall if wall > 0 else None

    # -- the record --------------------------------------------------------------------
    def tick_latency(self, q: float) -> float | None:
        """The q-th percentile of the ticks' wall time (s), None before the first tick."""
        return _pct(self.tick_seconds, q)

    def result(self, scenario, mode: str, projection: str, extra: dict) -> RunResult:
        """The flight's record so far; ``extra`` as :attr:`RunResult.extra`."""
        times = np.array(self._t) if self._t else np.zeros(1)
        rec = np.stack(self._rec_s) if self._rec_s else None
        return RunResult(
            scenario=scenario,
            mode=mode,
            projection=projection,
            times=times,
            formation_error=np.array(self._ef) if self._ef else np.full(1, np.nan),
            velocity_error=np.array(self._ev) if self._ev else np.full(1, np.nan),
            altitude_error=np.array(self._ez) if self._ez else np.full(1, np.nan),
            record_times=np.array(self._rec_t),
            record_states=rec,
            violations=self.viol,
            final_state=rec[-1] if rec is not None else np.full((self.n, 6), np.nan),
            wall_time_s=0.0 if self.wall0 is None else self.perf_counter() - self.wall0,
            control_steps=self.ticks,
            extra=extra,
        )
