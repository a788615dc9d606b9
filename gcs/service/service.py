"""The formation service daemon: reads every vehicle's telemetry, flies the consensus law.

One asyncio TaskGroup: a receive task (every link's datagrams), the GCS heartbeat, the
TIMESYNC exchanges, one acquisition task per vehicle (stream rates, home position), and
the control task. Each control tick (Δt of the mission) it

1. reads every row of the network (self reads and neighbour links) from the telemetry
   tracks at ``t − τ_ij(t)``, where τ_ij is the mission's inter-vehicle delay model: the
   service *is* the inter-vehicle network, so vehicle i's law sees neighbour j's state as
   of t − τ_ij, on top of whatever age the telemetry itself had;
2. drops vehicles from which no telemetry has arrived for ``link_timeout`` from their
   neighbours' sets, and takes them back after ``rejoin_after`` of steady telemetry
   (:class:`gcs.service.link.LinkHealth`; a topology switch, logged in mission time), and
   warns when the union of the graphs loses its spanning tree;
3. computes the commands with the same pure controller as the offline simulator and
   sends SET_POSITION_TARGET_LOCAL_NED (vx, vy, z; type_mask 0xDE3) to every engaged
   vehicle, in that vehicle's own LOCAL_NED frame.

Ticks follow the vehicles' own step grid (its phase is measured from the sample times):
a tick runs shortly after step k, with step k's telemetry in hand, and its setpoint is
applied over the vehicle's step k → k+1, as in the offline simulator. The state at step k
comes from the newest sample propagated with the Eq. 5 model under the references in
force, so an older sample still gives the exact state.

In lockstep (``ServiceOptions.lockstep``, simulated fleets only) time is the fleet's sim
time end to end: a tick for step k waits (bounded) until every live vehicle's telemetry of
step k − ``lockstep_horizon`` is in, stamps its setpoints with the step they are for
(``time_boot_ms`` = (k + ``lockstep_lead``)·Δt in ms), and the vehicles do not integrate
step k until that setpoint has arrived (:class:`vehicle_sim.engine.Lockstep`). Across
processes the service's :class:`SimClock` follows the vehicles' telemetry time
(``follow_vehicle_time``). The vehicle and service clocks are then one clock, so the
TIMESYNC offset is zero by construction (the exchanges still run and measure the RTT).

Sample times are on the service clock, mapped from each vehicle's clock through its
TIMESYNC offset. Positions go into one common ENU frame (origin ``options.origin``)
through each vehicle's HOME_POSITION, so vehicles with different homes agree.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gcs.core.climbrate import WALL_CLOCK_SLIP, SetpointForm
from gcs.core.controller import FormationController, Links
from gcs.core.graph import has_spanning_tree
from gcs.core.metrics import ViolationCounter, altitude_error, formation_error, velocity_error
from gcs.core.predict import LagEstimator, Predictor, RefsHistory, replay, steady_refs
from gcs.core.timesync import OffsetEstimator
from gcs.core.tracks import TrackStore
from gcs.errors import ConfigError, FormationError, LinkTimeoutError
from gcs.offline.simulator import RunResult
from gcs.scenario import Mode, Projection, Scenario
from gcs.service.link import GCS_COMPID, GCS_SYSID, LinkHealth, VehicleLink
from gcs.service.plausibility import GateBounds, SetpointGuard
from protocol.clock import Clock, SimClock, WallClock
from protocol.codec import BatchEncoder, Decoder, Encoder
from protocol.enums import MavAutopilot, MavFrame, MavState, MavType
from protocol.geo import LocalFrame
from protocol.messages import Heartbeat, HomePosition, LocalPositionNed, SetPositionTargetLocalNed
from protocol.px4 import Px4Mode
from protocol.setpoint import SetpointKind
from protocol.tlog import TlogWriter
from protocol.udp import Inbox, UdpEndpoint

log = logging.getLogger("gcs.service")

CONTROLLER_OPTIONS = {"timing_robust": "auto", "timing_slack": WALL_CLOCK_SLIP, "climb_rate": True}
"""How the service builds its controller on the wall clock: hold-safe climb-rate setpoints
whose every limit also holds when they take effect up to WALL_CLOCK_SLIP steps early or
late (tangential projection; gcs.core.robust, gcs.core.climbrate).
``simulate(sc, **CONTROLLER_OPTIONS)`` flies the same law offline. In lockstep a setpoint
takes effect exactly at the step it is for, so the service flies the plain law there
(:func:`controller_options`), the offline simulator's default."""


def controller_options(lockstep: bool) -> dict:
    """The controller options of a service run (:data:`CONTROLLER_OPTIONS` unless lockstep)."""
    return {} if lockstep else dict(CONTROLLER_OPTIONS)


STALL_WARNING = 0.25
"""A gap between two control ticks (s, service clock) worth a warning: half of PX4's
default offboard-loss timeout."""

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)
"""The common frame's origin (PX4 SITL's default home), lat°, lon°, alt m."""


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpin://HOST:PORT`` or ``udpout://HOST:PORT`` -> (kind, host, port)."""
    kind, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or kind not in ("udpin", "udpout") or not host or not port.isdigit():
        raise ConfigError(
            f"bad vehicle URL {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT"
        )
    if not 0 < int(port) < 65536:
        raise ConfigError(f"bad port in {url!r}")
    return kind, host, int(port)


@dataclass(frozen=True)
class ServiceOptions:
    """How the service connects and flies. Times in seconds on the service clock."""

    mode: Mode | None = None
    projection: Projection | None = None
    bind_host: str = "0.0.0.0"
    base_port: int = 14540
    ports: tuple[int, ...] | None = None
    vehicles: tuple[str, ...] | None = None
    """One MAVLink URL per vehicle, in fleet order: ``udpin://HOST:PORT`` (bind and answer
    whoever sends, PX4 SITL style) or ``udpout://HOST:PORT`` (send to a vehicle that
    listens). Default: ``udpin://bind_host:base_port + k − 1``."""
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    link_timeout: float = 2.0
    """A vehicle is lost (leaves its neighbours' sets, gets no setpoints) once this long
    passes with no telemetry arriving."""
    rejoin_after: float = 1.0
    """A lost vehicle rejoins only after this long of steady telemetry (hysteresis)."""
    telemetry_hz: float | None = None
    """Position stream rate to request; None: the control rate (1/Δt)."""
    connect_timeout: float = 60.0
    duration: float | None = None
    """Mission time to fly; None: the scenario's duration; inf: until stopped."""
    tick_offset: float | None = None
    """When a tick runs after the vehicles' step it commands, as a fraction of Δt: late
    enough for that step's telemetry to be in, early enough for the setpoint to reach the
    vehicle before its next step. None: 0 on a stepped :class:`SimClock` shared with the
    vehicles (it wakes exactly at their steps), 0.3 on any other clock."""
    inject_delays: bool = True
    reengage: bool = True
    hold_on_exit: bool = True
    """Command HOLD on every vehicle when the service stops (off: leave them to their
    offboard-loss failsafe, as after a crash)."""
    run_dir: Path | None = None
    record_every: float = 0.1
    settle_time: float = 1.0
    """Course-keeping time (s) after every vehicle is in OFFBOARD, to measure uplink lags."""
    signing_key: Path | str | None = None
    """A MAVLink 2 signing key file: sign everything, reject unsigned or replayed input."""
    signing_link_id: int = 0
    signing_state: Path | str | None = None
    """Where the signing timestamps persist across restarts; None: beside the key
    (``KEYFILE.gcs-state.json``)."""
    start_mission_time: float = 0.0
    """Mission time (s) at takeover: resume a persisted mission where it was."""
    mqtt: object | None = None
    """:class:`gcs.service.mqtt.MqttSettings` to run the MQTT control plane, or None."""
    metrics_every: float = 0.05
    """Period (s) of the formation-error series computed from telemetry."""
    guard_speed_band: bool = True
    """The last guard keeps speed references in the mission's band
    (:attr:`gcs.service.plausibility.SetpointBounds.speed_band`); off only for simulated
    plants without a setpoint clamp."""
    lockstep: bool = False
    """Couple the control ticks to a lockstep simulated fleet (see the module docstring);
    needs a :class:`SimClock` (shared with an in-process fleet, or followed)."""
    follow_vehicle_time: bool = False
    """Lockstep across processes: the service's SimClock is advanced by the telemetry
    time of the vehicles (it has no other driver)."""
    lockstep_lead: int = 0
    """Lockstep: steps between the tick that computes a setpoint and the step it is for
    (≥ the uplink delay in steps, e.g. an emulated one)."""
    lockstep_horizon: int = 0
    """Lockstep: a tick for step k waits for telemetry of step k − horizon (≥ the
    downlink delay in steps)."""
    lockstep_hold: bool = True
    """Lockstep with a horizon: use a sample only from tick (its time + horizon) on, so what
    a tick sees does not depend on arrival races (bit-reproducible runs). Off: use every
    sample as it arrives (fresher data under long delays, reproducible only statistically)."""
    lockstep_timeout: float = 5.0
    """Lockstep: longest wait (wall s) for a tick's telemetry; an expiry is an overrun."""
    requested_speed: float | None = None
    """The sim/wall speed asked for (for the achieved-speed warning); None: no check."""


class MissionTimeFilter(logging.Filter):
    """Gives every log record a ``mission_time`` field from ``service``: ``T+12.34`` (s
    of mission time) once it flies, ``T-`` before takeover. Attach it to a handler whose
    format uses ``%(mission_time)s``, so every line of the daemon speaks mission time."""

    def __init__(self, service: FormationService) -> None:
        super().__init__()
        self.service = service

    def filter(self, record: logging.LogRecord) -> bool:
        tau = self.service.mission_time()
        record.mission_time = "T-" if tau is None else f"T+{tau:.2f}"
        return True


@dataclass
class LinkStats:
    """Measured per-link figures (ages: arrival time − sample time, s)."""

    samples: int = 0
    ages: list[float] = field(default_factory=list)
    ahead: int = 0
    """Samples whose mapped time was after their arrival (a TIMESYNC offset error)."""
    ahead_max_s: float = 0.0
    """The largest such excess, s: a lower bound on the offset error."""

    def as_dict(self, link: VehicleLink) -> dict:
        a = np.array(self.ages[-5000:]) if self.ages else np.array([math.nan])
        total = link.unique_frames + link.lost
        return {
            "sysid": link.expected_sysid,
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
            "decode": link.decoder.counters.as_dict(),
            "rejected": link.rejected,
            "stream_rerequests": link.watchdog.requests,
            "reboots": len(link.reboot_times),
        }


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class _SharedTimeOffset(OffsetEstimator):
    """Lockstep: the vehicles' clock is the service's, so the offset is zero by
    construction (the exchanges still measure the round trip; the link neither refuses
    nor re-synchronises on them: in ``gcs serve --lockstep`` the followed clock lags the
    fleet by up to seconds before the fleet is coupled, and a raw offset that size was
    taken for a wrong estimate, a re-sync every 0.4 s that never converged)."""

    fixed = True

    @property
    def offset(self) -> float:
        if not self.ready:
            raise LookupError("no TIMESYNC exchange yet")
        return 0.0


_LOCKSTEP_TAKEOVER_GRID = 2.0
"""Lockstep: the mission starts at a multiple of this many seconds of sim time."""


class _KnownLag:
    """Lockstep's uplink lag: ``lead`` steps for every vehicle, by construction."""

    def __init__(self, n: int, lead: int) -> None:
        self.lag = np.full(n, int(lead), dtype=np.intp)

    def update(self, *args: object) -> None:
        """Nothing to learn (same signature as :meth:`LagEstimator.update`)."""


class FormationService:
    """Flies ``scenario``'s fleet over MAVLink. ``run()`` returns the flight's RunResult."""

    def __init__(
        self,
        scenario: Scenario,
        options: ServiceOptions,
        clock: Clock,
        unix_time=None,
    ) -> None:
        self.scenario = scenario
        self.opt = options
        self.clock = clock
        # UNIX time (tlog stamps, signing, progress.json) comes from the injected clock's
        # wall clock: WallClock.unix, or the wall a scaled or stepped clock paces on
        if unix_time is None:
            wall = clock if hasattr(clock, "unix") else getattr(clock, "wall", None)
            unix_time = wall.unix if hasattr(wall, "unix") else WallClock().unix
        self.unix_time = unix_time
        n = scenario.n
        self.n = n
        if options.vehicles is not None:
            self.urls = tuple(parse_url(u) for u in options.vehicles)
        else:
            ports = options.ports or tuple(options.base_port + k for k in range(n))
            self.urls = tuple(("udpin", options.bind_host, p) for p in ports)
        if len(self.urls) != n:
            raise ConfigError(f"{len(self.urls)} vehicle links given for {n} vehicles")
        self.frame = LocalFrame(*options.origin)
        self.tracks = TrackStore(n)
        self.health = LinkHealth(n, options.link_timeout, options.rejoin_after)
        self._stop = asyncio.Event()
        self.stopped_by: str | None = None
        """Why the flight ended early (a signal's name, "cancelled"), None if it did not."""
        self.links: list[VehicleLink] = []
        self.stats = [LinkStats() for _ in range(n)]
        self.signer = None
        self._key = None
        self._signing_state = None
        if options.signing_key is not None:
            from protocol.signing import Signer, SigningState, default_state_path, load_key

            self._key = load_key(options.signing_key)
            self._signing_state = SigningState(
                options.signing_state or default_state_path(options.signing_key, "gcs"), self._key
            )
            # one signer for everything we send, so timestamps to a vehicle always rise
            self.signer = Signer(
                self._key,
                link_id=options.signing_link_id,
                clock_unix=unix_time,
                state=self._signing_state,
            )
            log.info(
                "MAVLink 2 signing on (key %s, link id %d, state %s); unsigned input is rejected",
                self._key.fingerprint,
                options.signing_link_id,
                self._signing_state.path,
            )
        self.encoder = Encoder(GCS_SYSID, GCS_COMPID, signer=self.signer)
        self._sp_encoder = BatchEncoder(SetPositionTargetLocalNed, signer=self.signer)
        self._sysids = np.array(scenario.vehicle_ids)
        self.guard = SetpointGuard(scenario, log, speed_band=options.guard_speed_band)
        self.viol = ViolationCounter(scenario.limits, scenario.dt)
        self._pairs: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._last_sample: list[tuple[float, np.ndarray, float] | None] = [None] * n
        self.t0: float | None = None
        self.ctl: FormationController | None = None
        self.engaged = np.zeros(n, dtype=bool)
        self.events: list[dict] = []
        self._alive_prev: np.ndarray | None = None
        self._links_cache: dict[tuple[str, bytes], Links] = {}
        self._engaging: dict[int, asyncio.Task] = {}
        self.tlog: TlogWriter | None = None
        self.ticks = 0
        self.overruns = 0
        self.stalls = 0
        self.longest_tick_gap = 0.0
        """Control ticks that missed their deadline: skipped because the service fell
        behind, or (lockstep) run after their telemetry wait expired."""
        self.lockstep_waits_expired = 0
        self.offboard_losses = 0  # vehicles that left OFFBOARD during the mission (failsafes)
        self._speed_warned = False
        self._wall0: float | None = None
        self._flight_wall_s = 0.0
        self._sample_event = asyncio.Event()
        self._newest_sample = -math.inf
        self._ls_gave_up = np.zeros(n, dtype=bool)  # lockstep: waited out, until it sends
        self._arrived = np.full(n, -np.inf)  # newest sample time received, per vehicle
        self._buffering = (
            options.lockstep and options.lockstep_horizon > 0 and options.lockstep_hold
        )
        self._held: list[tuple[float, int, int, np.ndarray]] = []
        self._held_seq = 0
        self._ticking = False
        if options.lockstep and not isinstance(clock, SimClock):
            raise ConfigError("lockstep needs a SimClock (sim time shared with the fleet)")
        self.tick_seconds: list[float] = []
        self._inbox: Inbox | None = None
        self.t_first: float | None = None
        self.tau0 = 0.0
        self._pending: tuple[Scenario, str | None] | None = None
        self._mission_text: str | None = None
        self._next_persist = -math.inf
        self.switches: list[dict] = []
        self._topology: str | None = None
        self.topology_switches = 0
        # series (mission time)
        self._t: list[float] = []
        self._ef: list[float] = []
        self._ev: list[float] = []
        self._ez: list[float] = []
        self._rec_t: list[float] = []
        self._rec_s: list[np.ndarray] = []

    # ------------------------------------------------------------------ callbacks
    def _on_sample(self, i: int, t: float, state: np.ndarray) -> None:
        st = self.stats[i]
        st.samples += 1
        now = self.clock.now()
        self.health.arrived(i, now)
        age = now - t
        if age < 0:
            # mapped after its own arrival: the TIMESYNC offset is off by at least -age
            # (docs/service.md, "Clocks"); the age of a sample is never negative
            st.ahead += 1
            st.ahead_max_s = max(st.ahead_max_s, -age)
            age = 0.0
        st.ages.append(age)
        if len(st.ages) > 20000:
            del st.ages[:10000]
        self._newest_sample = max(self._newest_sample, t)
        self._arrived[i] = max(self._arrived[i], t)
        self._sample_event.set()
        self._ls_gave_up[i] = False
        if self._buffering:
            # lockstep with a delayed downlink: a sample is used from tick t + horizon on,
            # never earlier, whenever it happened to arrive (a jitter buffer of the bound)
            self._held_seq += 1
            heapq.heappush(self._held, (t, self._held_seq, i, state))
        else:
            self._ingest(i, t, state)

    def _release_samples(self, upto: float) -> None:
        """Lockstep: hand the held samples taken at or before ``upto`` to the tracks."""
        held = self._held
        while held and held[0][0] <= upto + 1e-9:
            t, _, i, state = heapq.heappop(held)
            self._ingest(i, t, state)

    def _ingest(self, i: int, t: float, state: np.ndarray) -> None:
        self.tracks.add(i, t, state)
        prev = self._last_sample[i]
        # realised rates over the vehicle's own sample interval (its clock, t + offset):
        # two samples mapped through different TIMESYNC offsets are not dt apart
        own = t + self.links[i].timesync.offset if self.links[i].timesync.ready else t
        started = self.t0 is not None and prev is not None and prev[0] >= self.t0
        if started and t > prev[0] and own > prev[2]:
            self._pairs.append((prev[1], state, own - prev[2]))
        if prev is None or t > prev[0]:
            self._last_sample[i] = (t, state, own)

    def _on_reset(self, i: int, keep_until: float) -> None:
        """Vehicle i's clock was re-synchronised (it rebooted): samples stamped through
        the stale offset (later than ``keep_until``) go, the history before stays."""
        self.tracks.drop_after(i, keep_until)
        self._last_sample[i] = None
        tau = self.mission_time()
        self.events.append({"t": tau, "event": "reboot", "vehicle": self.scenario.vehicle_ids[i]})

    # ------------------------------------------------------------------ tasks
    async def _receive(self, inbox: Inbox) -> None:
        while True:
            try:
                async with asyncio.timeout(1.0):
                    batch = await inbox.get()
            except TimeoutError:
                continue
            for dg in batch:
                link = self.links[dg.source]
                link.handle(dg)
            if self.opt.follow_vehicle_time:
                self._follow()

    def _on_stamp(self, t: float) -> None:
        """Lockstep across processes: a position stamp, before the gate judges it. The
        clock follows it at once, so the fleet's telemetry is never "future" to the
        clock that is meant to be the fleet's (before it is coupled the fleet runs at
        real time while the service clock waits for telemetry)."""
        self._newest_sample = max(self._newest_sample, t)
        self._follow()

    def _follow(self) -> None:
        """Lockstep across processes: move the service clock to the newest telemetry time."""
        clock = self.clock
        assert isinstance(clock, SimClock)
        if math.isfinite(self._newest_sample):
            ahead = clock.step_at(self._newest_sample - 0.5 * clock.dt) - clock.step
            if ahead > 0:
                self._followed_at = clock.wall.now()
                clock.advance(ahead)

    async def _follow_idle(self) -> None:
        """Lockstep across processes: with no telemetry for ``lockstep_timeout`` wall
        seconds (no fleet yet, or it is gone) the service clock runs on at wall speed, so
        connect and link timeouts still expire."""
        clock = self.clock
        assert isinstance(clock, SimClock)
        period = 0.1
        while True:
            await clock.wall.sleep(period)
            if clock.wall.now() - self._followed_at > self.opt.lockstep_timeout:
                clock.advance(max(1, round(period / clock.dt)))

    async def _heartbeats(self) -> None:
        hb = Heartbeat(
            type=MavType.GCS,
            autopilot=MavAutopilot.INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=MavState.ACTIVE,
            mavlink_version=3,
        )
        while True:
            for link in self.links:
                link.send(hb)
            await self.clock.sleep(1.0)

    async def _timesync(self) -> None:
        """TIMESYNC every 2 s per link; every 0.2 s on a link not (or no longer) in sync."""
        due = [-math.inf] * len(self.links)
        while True:
            now = self.clock.now()
            for k, link in enumerate(self.links):
                if now >= due[k] or (link.resync_wanted and now >= due[k] - 1.8):
                    link.send_timesync()
                    fast = not link.timesync.ready or link.resync_wanted
                    due[k] = now + (0.2 if fast else 2.0)
            await self.clock.sleep(0.2)

    async def _acquire(self, link: VehicleLink) -> None:
        """Ask a vehicle for its position stream at the control rate and for its home."""
        hz = self.opt.telemetry_hz or 1.0 / self.scenario.dt
        rate_ok = False
        while not rate_ok or link.status.home_enu is None:
            if link.status.last_heartbeat > -math.inf:
                try:
                    if not rate_ok:
                        rate_ok = await link.set_message_interval(LocalPositionNed.msg_id, hz)
                        if not rate_ok:
                            log.warning(
                                "vehicle %d refused a %g Hz position stream",
                                link.expected_sysid,
                                hz,
                            )
                            rate_ok = True  # fly with what it streams
                    if link.status.home_enu is None:
                        await link.request_message(HomePosition.msg_id)
                except LinkTimeoutError as err:
                    log.warning("%s", err)
            await self.clock.sleep(0.5)
        await self._keep_streaming(link, hz)

    async def _keep_streaming(self, link: VehicleLink, hz: float) -> None:
        """Re-request a position stream that stopped while heartbeats continue (e.g. a
        third party sent the vehicle SET_MESSAGE_INTERVAL(-1)), with backoff, and the home
        after a reboot."""
        while True:
            await self.clock.sleep(0.25)  # a few wake-ups per second: the loop is shared
            st = link.status
            now = self.clock.now()
            try:
                if link.watchdog.due(
                    now, st.last_heartbeat, link.last_position_rx, self.opt.link_timeout
                ):
                    log.warning(
                        "vehicle %d: position stream silent %.1f s, heartbeats flowing: "
                        "re-requesting it (%d)",
                        link.expected_sysid,
                        now - link.last_position_rx,
                        link.watchdog.requests,
                    )
                    await link.set_message_interval(
                        LocalPositionNed.msg_id, hz, timeout=0.3, retries=1
                    )
                if link.home_wanted:
                    await link.request_message(HomePosition.msg_id, timeout=0.3, retries=1)
                    await self.clock.sleep(0.5)
            except LinkTimeoutError as err:
                log.warning("%s", err)

    def ready(self) -> np.ndarray:
        now = self.clock.now()
        if self._buffering and not self._ticking:
            self._release_samples(now - self.opt.lockstep_horizon * self.scenario.dt)
        fresh = self.health.fresh(now)
        return np.array(
            [
                lk.status.home_enu is not None and lk.timesync.ready and bool(fresh[i])
                for i, lk in enumerate(self.links)
            ]
        )

    async def _engage(self, i: int) -> None:
        link = self.links[i]
        try:
            ok = await link.set_mode(Px4Mode.OFFBOARD)
            if not ok:
                log.warning("vehicle %d refused OFFBOARD", link.expected_sysid)
        except LinkTimeoutError as err:
            log.warning("%s", err)

    # ------------------------------------------------------------------ control
    def _links_now(self, tau: float, alive: np.ndarray) -> Links:
        ctl = self.ctl
        assert ctl is not None
        name = ctl.topology_at(tau)
        key = (name, alive.tobytes())
        got = self._links_cache.get(key)
        if got is None:
            base = ctl.links(tau).weights[:, 0]
            e = ctl.edges
            w = base * alive[e.src] * alive[e.dst]
            got = ctl.links_from_weights(w)
            if len(self._links_cache) > 256:
                self._links_cache.clear()
            self._links_cache[key] = got
        return got

    def _decoder(self) -> Decoder:
        if self._key is None:
            return Decoder()
        from protocol.signing import Verifier

        return Decoder(signing=Verifier(self._key, signer=self.signer, state=self._signing_state))

    def _signing_problem(self, i: int) -> str | None:
        """Why vehicle i's frames are refused by signing (e.g. a wrong key), or None."""
        policy = self.links[i].decoder.signing
        sysid = self.scenario.vehicle_ids[i]
        return None if policy is None else policy.explain(sysid, f"vehicle {sysid}")

    def _health_changed(self, tau: float, alive: np.ndarray) -> None:
        prev = self._alive_prev
        self._alive_prev = alive.copy()
        if prev is None or np.array_equal(prev, alive):
            return
        sc = self.scenario
        for i in np.nonzero(prev != alive)[0]:
            h = self.health
            what = (
                f"rejoined (after {h.rejoin_after:g} s of steady telemetry)"
                if alive[i]
                else f"lost (no telemetry for {h.lost_after:g} s)"
            )
            log.warning(
                "topology switch: vehicle %d %s at mission time %.2f s",
                sc.vehicle_ids[i],
                what,
                tau,
            )
            self.events.append(
                {"t": tau, "event": "link", "vehicle": sc.vehicle_ids[i], "alive": bool(alive[i])}
            )
        seq = sc.phase_at(tau).switching.sequence
        edges = {
            e for name in seq for e in sc.topologies[name].edges if alive[e[0]] and alive[e[1]]
        }
        live = [i for i in range(self.n) if alive[i]]
        idx = {v: k for k, v in enumerate(live)}
        sub = [(idx[a], idx[b]) for a, b in edges]
        if live and not has_spanning_tree(len(live), sub):
            log.warning(
                "the union of the live graphs has no directed spanning tree at mission time %.2f s",
                tau,
            )
            self.events.append({"t": tau, "event": "no-spanning-tree"})

    def _tick(self, t: float) -> None:
        ctl = self.ctl
        assert ctl is not None and self.t0 is not None
        opt = self.opt
        self._observe_lag()
        # a setpoint sent now takes effect `lead` steps later (the fleet's typical uplink
        # lag): command the state the vehicles will be in then
        lead = int(np.median(self._lag.lag)) * self.scenario.dt
        if self._pending is not None:
            self._apply_switch(t)
        tau = t - self.t0 + self.tau0
        t_cmd = t + lead
        tau_cmd = tau + lead
        alive = self.health.update(self.clock.now())
        self._health_changed(tau, alive)
        topo = ctl.topology_at(tau)
        if topo != self._topology:
            # scheduled switches are frequent (every dwell): logged at debug level and
            # counted; link-health switches are warnings (see _health_changed)
            log.debug("topology switch: %s -> %s at mission time %.2f s", self._topology, topo, tau)
            self._topology = topo
            self.topology_switches += 1
        e = ctl.edges
        ages = ctl.row_ages(tau_cmd) if opt.inject_delays else np.zeros(e.rows)
        s = t_cmd - ages
        reads, _ = self.tracks.read(e.src, s)
        reads = np.nan_to_num(reads)
        state = self._predict(t_cmd)
        cmd = ctl.command(tau_cmd, state, reads, s - self.t0, self._links_now(tau_cmd, alive))
        self._sent.push(t, self._form.history(cmd.refs, state))
        self._send_refs(t, cmd.refs, alive, at=state)
        if self.ticks % self._metrics_stride == 0:
            self._metrics(t, tau)
        self.ticks += 1

    def _predict(self, t_cmd: float) -> np.ndarray:
        """Every vehicle's state at step time t_cmd: its newest sample stepped forward with
        the Eq. 5 model under the references it was sent for each step since, shifted by
        its measured uplink lag (a vehicle not in OFFBOARD ignores them and keeps its
        velocity)."""
        newest = self.tracks.latest_state()
        t_s = self.tracks.latest_time
        steady = self._form.steady(newest)
        return replay(
            self._predictor, newest, t_s, t_cmd, self._sent, steady, self.engaged, self._lag.lag
        )

    def _observe_lag(self) -> None:
        """Feed every vehicle's newest step (two consecutive samples) to the lag estimator."""
        dt = self.scenario.dt
        T = self.tracks.times
        t_new, t_prev = T[:, -1], T[:, -2]
        fresh = (t_new > self._lag_last) & np.isclose(t_new - t_prev, dt) & self.engaged
        self._lag_last = np.where(np.isfinite(t_new), t_new, self._lag_last)
        if not fresh.any():
            return
        prev = self.tracks.states[:, -2]
        steady = self._form.steady(prev)
        self._lag.update(
            self._predictor, prev, t_prev, self.tracks.states[:, -1], self._sent, steady, fresh
        )

    def _metrics(self, t: float, tau: float) -> None:
        sc = self.scenario
        latest = self.tracks.latest_time
        t_eval = float(np.min(latest))
        if not np.isfinite(t_eval) or t_eval < self.t0:
            return
        tau_e = t_eval - self.t0 + self.tau0  # mission time, for the mission's references
        flight = t_eval - self.t_first  # the series' time axis
        st, _ = self.tracks.read(np.arange(self.n), np.full(self.n, t_eval))
        phase = sc.phase_at(tau_e)
        r = sc.formations[phase.formation]
        ref = self.ctl.reference
        if not self._t or flight > self._t[-1]:
            self._t.append(flight)
            self._ef.append(float(formation_error(st[None, :, :3], r)[0]))
            zeta = None if self.ctl.mode == "basic" else ref.velocity(tau_e)
            self._ev.append(float(velocity_error(st[None, :, 3:], zeta)[0]))
            self._ez.append(float(altitude_error(st[None, :, 2], ref.altitude(tau_e), r[:, 2])[0]))
            if not self._rec_t or flight - self._rec_t[-1] >= self.opt.record_every - 1e-9:
                self._rec_t.append(flight)
                self._rec_s.append(st.copy())
        if self._pairs:
            prev = np.array([p[0] for p in self._pairs])
            nxt = np.array([p[1] for p in self._pairs])
            dt = np.array([p[2] for p in self._pairs])
            self._pairs.clear()
            self.viol.update_pairs(prev, nxt, dt)

    def _send_refs(
        self, t: float, refs: np.ndarray, alive: np.ndarray, engage: bool = True, at=None
    ) -> None:
        """Send references (n, 3) ENU as velocity + altitude setpoints (one vectorised
        encode for the fleet); ask for OFFBOARD where a live vehicle is not in it yet
        (unless ``engage`` is False: while stopping)."""
        opt = self.opt
        home_up = self._home_up()
        send = alive & np.isfinite(home_up)
        # the last guard: nothing non-finite or outside the mission's limits goes out
        now_state, _ = self.tracks.read(np.arange(self.n), np.full(self.n, t))
        refs, ok = self.guard.check(refs, now_state, home_up, send)
        send &= ok
        idx = np.nonzero(send)[0]
        if idx.size:
            enc = self.encoder
            seq = (enc.seq + np.arange(idx.size)) & 0xFF
            enc.seq = enc.seq + idx.size
            batch = self._sp_encoder.encode(
                {
                    # the step the setpoint is for (lockstep: t + lead; else: sent at t)
                    "time_boot_ms": round((t + self._stamp_lead) * 1000) & 0xFFFFFFFF,
                    "target_system": self._sysids[idx],
                    "target_component": 1,
                    "coordinate_frame": MavFrame.LOCAL_NED,
                    "type_mask": (
                        SetpointKind.VELOCITY
                        if self._form.climb_rate
                        else SetpointKind.VELOCITY_ALTITUDE
                    ).mask,
                    # ENU (x east, y north, z up) -> the vehicle's LOCAL_NED
                    "vx": refs[idx, 1],
                    "vy": refs[idx, 0],
                    **self._form.wire(
                        refs[idx], (now_state if at is None else at)[idx], home_up[idx]
                    ),
                },
                system=GCS_SYSID,
                component=GCS_COMPID,
                seq=seq,
                n=idx.size,
                channels=idx,
            )
            for j, i in enumerate(idx.tolist()):
                self.links[i].send_frame(batch.frame(j))
        for i in idx.tolist() if engage else ():
            offboard = self.links[i].status.mode == Px4Mode.OFFBOARD
            self.offboard_losses += int(self.engaged[i] and not offboard and self.t0 is not None)
            self.engaged[i] = offboard
            busy = i in self._engaging and not self._engaging[i].done()
            if not offboard and not busy and (opt.reengage or self.t0 is None):
                self._engaging[i] = self._tg.create_task(self._engage(i), name=f"engage-{i}")

    def _home_up(self) -> np.ndarray:
        """Each vehicle's home height in the common frame (n,), NaN where unknown."""
        return np.array(
            [np.nan if lk.status.home_enu is None else lk.status.home_enu[2] for lk in self.links]
        )

    async def _fly(self) -> None:
        opt = self.opt
        sc = self.scenario
        dt = sc.dt
        ap = sc.autopilot
        # lockstep replays from a sample `horizon` (+ lost ones) steps old to `lead` ahead
        reach = opt.lockstep_lead + opt.lockstep_horizon + 50 if opt.lockstep else 0
        horizon_steps = max(100, reach)
        self._form = SetpointForm(not opt.lockstep, ap.tau_z, ap.tau_zdot, dt, self.n)
        self._predictor = Predictor(
            ap.tau_v, ap.tau_z, ap.tau_zdot, dt, self.n, horizon_steps, self._form.climb_rate
        )
        self._sent = RefsHistory(self.n, depth=max(128, horizon_steps + opt.lockstep_lead + 10))
        # lockstep: a setpoint takes effect exactly at the step it is stamped for, so the
        # uplink lag is known, not estimated (an estimate can flip on float32 telemetry)
        self._lag = (
            _KnownLag(self.n, opt.lockstep_lead)
            if opt.lockstep
            else LagEstimator(self.n, WALL_CLOCK_SLIP)
        )
        self._lag_last = np.full(self.n, -np.inf)
        self._metrics_stride = max(1, round(opt.metrics_every / dt))
        deadline = self.clock.now() + opt.connect_timeout
        while not self.ready().all():
            if self.clock.now() > deadline:
                missing = [sc.vehicle_ids[i] for i in np.nonzero(~self.ready())[0]]
                why = [self._signing_problem(i) for i in np.nonzero(~self.ready())[0]]
                raise LinkTimeoutError(
                    "; ".join(
                        [f"vehicles {missing} not ready after {opt.connect_timeout} s"]
                        + [w for w in why if w]
                    )
                )
            await self.clock.sleep(0.05)
        self._phi = self._grid_phase()
        # take control: stream setpoints that keep every vehicle on its course, switch
        # them all to OFFBOARD, and start the mission once the whole fleet follows
        log.info("all %d vehicles ready (step phase %.4f s); engaging OFFBOARD", self.n, self._phi)
        t = await self._next_tick(self.clock.now())
        settle_until = math.inf
        while not self.engaged.all() or t < settle_until:
            if self.clock.now() > deadline:
                missing = [sc.vehicle_ids[i] for i in np.nonzero(~self.engaged)[0]]
                raise LinkTimeoutError(f"vehicles {missing} did not enter OFFBOARD")
            if self.engaged.all() and settle_until == math.inf:
                # keep course a little longer so the uplink lag is measured before the
                # first real command (a wrong lag there costs one step of the limits)
                settle_until = t + opt.settle_time
                if opt.lockstep:
                    # start the mission on a coarse sim-time grid: the instant of
                    # readiness rests on command round trips in wall time, the grid
                    # makes the takeover (and so the whole flight) repeatable
                    g = _LOCKSTEP_TAKEOVER_GRID
                    settle_until = math.ceil(settle_until / g - 1e-9) * g
            self._observe_lag()
            hold = self._predict(t)
            refs = steady_refs(hold, ap.tau_z, ap.tau_zdot)
            self._sent.push(t, self._form.history(refs, hold))
            self._send_refs(t, refs, np.ones(self.n, dtype=bool), at=hold)
            t = await self._next_tick(t + dt)
        log.info("uplink lag per vehicle (steps): %s", self._lag.lag.tolist())
        t0 = t
        state0 = self._predict(t0)
        self.t0 = self.t_first = t0
        self.tau0 = opt.start_mission_time
        self.takeover_state = state0
        flown = replace(sc, initial_state=state0)
        self.ctl = FormationController(
            flown,
            opt.mode,
            opt.projection,
            self.tau0,
            **controller_options(opt.lockstep),
        )
        self._persist_mission(sc)
        log.info(
            "flying %s from mission time %.2f s, a tick every %g s (mode %s, projection %s)",
            sc.name,
            self.tau0,
            dt,
            self.ctl.mode,
            self.ctl.projection,
        )
        self._wall0 = time.perf_counter()
        self._flight_wall_s = 0.0
        while True:
            duration = self.scenario.duration if opt.duration is None else opt.duration
            if t - self.t0 + self.tau0 > duration + 1e-9:
                break
            w0 = time.perf_counter()
            self._tick(t)
            self.tick_seconds.append(time.perf_counter() - w0)
            if len(self.tick_seconds) > 100_000:
                del self.tick_seconds[:50_000]
            if t >= self._next_persist:
                self._persist_progress(t)
                self._check_speed(t)
            nxt = await self._next_tick(t + dt)
            skipped = round((nxt - t) / dt) - 1
            if skipped > 0:  # fell behind: continue from the present, do not burst
                self.overruns += skipped
            gap = nxt - t
            self.longest_tick_gap = max(self.longest_tick_gap, gap)
            if gap > STALL_WARNING:
                # the vehicles hold the last setpoint meanwhile; past their offboard-loss
                # timeout (PX4 COM_OF_LOSS_T, 0.5 s by default) they would fail safe
                self.stalls += 1
                log.warning(
                    "control stalled for %.2f s before mission time %.2f s "
                    "(vehicles hold their last setpoint; they fail safe after COM_OF_LOSS_T)",
                    gap,
                    nxt - self.t0 + self.tau0,
                )
            t = nxt

    def _grid_phase(self) -> float:
        """Where the vehicles' steps fall on the service clock: φ with samples at φ + kΔt.

        A circular mean of the sample times modulo Δt (the simulated vehicles step on
        one grid; a real autopilot's samples give the phase of its estimator).
        """
        dt = self.scenario.dt
        t = self.tracks.times[np.isfinite(self.tracks.times)]
        if t.size == 0:
            return 0.0
        ang = np.angle(np.mean(np.exp(2j * np.pi * t / dt)))
        return float((ang / (2 * np.pi) * dt) % dt)

    async def _next_tick(self, t_cmd: float) -> float:
        """Wait for the tick of step time ``t_cmd`` (a little after it, once its telemetry
        is in) and return the step time the wake-up belongs to (later if we fell behind).

        A setpoint computed then applies from that step on: the vehicle uses the newest
        setpoint it has when it integrates its next step.
        """
        dt = self.scenario.dt
        # back onto the grid: t accumulates as t + Δt, and after thousands of ticks its
        # float error would wake a stepped clock one step late (a skipped tick)
        t_cmd = self._phi + round((t_cmd - self._phi) / dt) * dt
        offset = self.opt.tick_offset
        if offset is None:
            offset = 0.0 if isinstance(self.clock, SimClock) else 0.3
        await self.clock.sleep_until(t_cmd + offset * dt)
        k = math.floor((self.clock.now() - self._phi) / dt + 1e-6)
        t = max(t_cmd, self._phi + k * dt)
        if self.opt.lockstep:
            await self._await_telemetry(t)
        return t

    async def _await_telemetry(self, t: float) -> None:
        """Lockstep: wait until every live vehicle's telemetry of step t − horizon is in,
        at most ``lockstep_timeout`` wall seconds (an expiry counts as an overrun)."""
        dt = self.scenario.dt
        # a vehicle that streams slower than every step (its rate not yet raised) is
        # waited for up to its own sample interval
        self._ticking = True
        T = self.tracks.times
        interval = np.clip(np.nan_to_num(T[:, -1] - T[:, -2], nan=dt), dt, 1.0)
        upto = t - self.opt.lockstep_horizon * dt
        need = upto - (interval - dt) - 1e-9
        wall = self.clock.wall  # type: ignore[attr-defined]
        deadline = None
        while True:
            latest = self._arrived
            live = ((t - latest) < self.opt.link_timeout) & ~self._ls_gave_up
            late = live & (latest < need)
            if not late.any():
                self._release_samples(upto)
                return
            if deadline is None:
                deadline = wall.now() + self.opt.lockstep_timeout
            left = deadline - wall.now()
            if left <= 0:
                # go on without them, and do not wait for them again until they send
                self._ls_gave_up |= late
                self.lockstep_waits_expired += 1
                log.warning(
                    "lockstep: no telemetry for the tick at %.2f s from vehicles %s within %.2f s",
                    t,
                    self._sysids[late].tolist(),
                    self.opt.lockstep_timeout,
                )
                if self.t0 is not None:
                    self.overruns += 1
                self._release_samples(upto)
                return
            self._sample_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self._sample_event.wait()

    @property
    def _stamp_lead(self) -> float:
        return self.opt.lockstep_lead * self.scenario.dt if self.opt.lockstep else 0.0

    def achieved_speed(self) -> float | None:
        """Flight (sim) seconds per wall second since takeover, or None before it."""
        if self._wall0 is None or self.t_first is None or not self._t:
            return None
        wall = time.perf_counter() - self._wall0
        return self._t[-1] / wall if wall > 0 else None

    def _check_speed(self, t: float) -> None:
        """Warn (once) when the flight runs below 90 % of the requested speed."""
        want = self.opt.requested_speed
        got = self.achieved_speed()
        if self._speed_warned or want is None or got is None or not math.isfinite(want):
            return
        if t - self.t_first >= 5.0 and got < 0.9 * want:
            self._speed_warned = True
            log.warning(
                "running at x%.2f of the requested x%.2f (%d control ticks overran): the "
                "machine cannot keep up%s",
                got,
                want,
                self.overruns,
                "; lockstep keeps the result exact, only slower"
                if self.opt.lockstep
                else "; try a lower --speed (or lockstep for a simulated fleet)",
            )

    # ------------------------------------------------------------------ missions
    def mission_time(self) -> float | None:
        """Time (s) in the current mission, or None before takeover."""
        if self.t0 is None:
            return None
        return self.clock.now() - self.t0 + self.tau0

    def alive_mask(self) -> np.ndarray:
        """(n,) link health now (see :class:`gcs.service.link.LinkHealth`)."""
        return self.health.update(self.clock.now())

    def switch_mission(self, sc: Scenario, text: str | None = None) -> float | None:
        """Fly ``sc`` from the next control tick on, without re-engaging any vehicle.

        The fleet (ids, order) and Δt must be those being flown. The new mission starts at
        its own t = 0 from the state the fleet is in, with the virtual leader centred on
        it, so formation, reference and topology change smoothly (the law converges to
        the new targets; no vehicle is re-armed or restarted). Returns the flight time
        at which it is requested.

        Raises:
            ConfigError: the mission does not fit the fleet in flight.
        """
        cur = self.scenario
        if tuple(sc.vehicle_ids) != tuple(cur.vehicle_ids):
            raise ConfigError(
                f"the uploaded fleet {list(sc.vehicle_ids)} is not the fleet in flight "
                f"{list(cur.vehicle_ids)}"
            )
        if abs(sc.dt - cur.dt) > 1e-12:
            raise ConfigError(f"simulation.dt {sc.dt} differs from the {cur.dt} s in flight")
        self._pending = (sc, text)
        return None if self.t_first is None else self.clock.now() - self.t_first

    def _apply_switch(self, t: float) -> None:
        sc, text = self._pending  # type: ignore[misc]
        self._pending = None
        if self.t0 is None:  # not flying yet: fly it from the start
            self.scenario = sc
            self._mission_text = text
            return
        state = self._predict(t)
        self.scenario = sc
        self.viol.limits = sc.limits
        self.guard.retarget(sc, speed_band=self.opt.guard_speed_band)
        self.t0 = t
        self.tau0 = 0.0
        self.ctl = FormationController(
            replace(sc, initial_state=state),
            self.opt.mode,
            self.opt.projection,
            0.0,
            **controller_options(self.opt.lockstep),
        )
        self._links_cache.clear()
        self.switches.append({"t": t - self.t_first, "mission": sc.name})
        self.events.append({"t": t - self.t_first, "event": "mission", "mission": sc.name})
        log.info(
            "now flying mission %s (switched at flight time %.2f s)", sc.name, t - self.t_first
        )
        self._persist_mission(sc, text)

    def _persist_mission(self, sc: Scenario, text: str | None = None) -> None:
        """Keep the mission in force in the run directory, for a restarted daemon."""
        if self.opt.run_dir is None:
            return
        if text is None:
            src = Path(sc.source)
            text = src.read_text() if src.is_file() else None
        if text is None:
            return
        self._mission_text = text
        run = Path(self.opt.run_dir)
        tmp = run / "mission.yaml.tmp"
        tmp.write_text(text)
        tmp.replace(run / "mission.yaml")

    def _persist_progress(self, t: float) -> None:
        self._next_persist = t + 1.0
        if self.opt.run_dir is None:
            return
        run = Path(self.opt.run_dir)
        doc = {
            "mission": self.scenario.name,
            "mission_time_s": t - self.t0 + self.tau0,
            "flight_time_s": t - self.t_first,
            "unix_time": self.unix_time(),
        }
        tmp = run / "progress.json.tmp"
        tmp.write_text(json.dumps(doc) + "\n")
        tmp.replace(run / "progress.json")

    def request_stop(self, why: str = "stop requested") -> None:
        """End the flight now: :meth:`run` commands HOLD and returns the record so far.

        Safe from a signal handler (``loop.add_signal_handler``) and in any state
        (connecting, engaging, flying); calling it again changes nothing.
        """
        if self.stopped_by is None:
            self.stopped_by = why
        self._stop.set()

    def when(self) -> str:
        """Where the flight is, for log lines: "at mission time 12.34 s" or "before takeover"."""
        tau = self.mission_time()
        return "before takeover" if tau is None else f"at mission time {tau:.2f} s"

    async def _hold_with_receiver(self, inbox: Inbox) -> None:
        """HOLD after the task group is gone: a receiver of its own collects the ACKs."""
        rx = asyncio.create_task(self._receive(inbox), name="receive-hold")
        keep = None
        if self.opt.lockstep and hasattr(self, "_phi"):
            keep = asyncio.create_task(self._lockstep_keepalive(), name="lockstep-keepalive")
        try:
            await self.hold_all()
        finally:
            for task in (rx, keep):
                if task is not None:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task

    async def _lockstep_keepalive(self) -> None:
        """Lockstep, while commanding HOLD: keep sending course-keeping setpoints every
        step. The fleet steps only on the service's setpoints, and the sim clock (with the
        in-process link emulator's sim-time delays, and the ACK waits) stood still for the
        fleet's whole lockstep wait once the control loop stopped: the HOLD commands were
        never delivered within the bound (gcs demo stopped by a signal held no vehicle)."""
        ap = self.scenario.autopilot
        t = await self._next_tick(self.clock.now())
        while True:
            hold = self._predict(t)
            refs = steady_refs(hold, ap.tau_z, ap.tau_zdot)
            self._sent.push(t, refs)
            self._send_refs(t, refs, np.ones(self.n, dtype=bool), engage=False)
            t = await self._next_tick(t + self.scenario.dt)

    async def hold_all(self, timeout: float = 1.5) -> None:
        """Command HOLD (loiter for fixed-wing) on every vehicle that was ever heard,
        bounded by ``timeout`` wall seconds (the per-attempt ACK waits are on the service
        clock; the bound holds even if that clock stops, e.g. a stepped clock whose fleet
        is gone)."""
        heard = [lk for lk in self.links if lk.status.last_heartbeat > -math.inf]
        if not heard:
            return

        async def one(link: VehicleLink) -> None:
            with contextlib.suppress(LinkTimeoutError):
                if not await link.set_mode(Px4Mode.HOLD, timeout=0.3, retries=2):
                    log.warning("vehicle %d refused HOLD", link.expected_sysid)

        try:
            async with asyncio.timeout(timeout):
                await asyncio.gather(*(one(lk) for lk in heard))
        except TimeoutError:
            log.warning("HOLD not confirmed by every vehicle within %.1f s", timeout)

    @staticmethod
    async def _end_tasks(tasks, grace: float = 1.0) -> None:
        """Cancel ``tasks`` and wait until every one has ended.

        A task that ignores one cancellation (Python 3.11's ``asyncio.wait_for`` can
        swallow one when its inner future completes at the same moment, CPython
        gh-86296; aiomqtt's publish runs in one) is cancelled again every 0.1 s, so a
        shutdown never waits on a single lost cancellation; after ``grace`` seconds the
        stragglers are named in the log.
        """
        loop = asyncio.get_running_loop()
        pending = {t for t in tasks if not t.done()}
        deadline = loop.time() + grace
        warned = False
        while pending:
            for t in pending:
                t.cancel()
            _, pending = await asyncio.wait(pending, timeout=0.1)
            if pending and not warned and loop.time() > deadline:
                warned = True
                names = ", ".join(sorted(t.get_name() for t in pending))
                log.warning("still waiting for task(s) %s to end", names)

    async def run(self) -> RunResult:
        """Connect, fly the mission, command HOLD, and return the flight's record.

        Ends when the mission is flown, on :meth:`request_stop` (in any state), or on
        cancellation; HOLD is commanded on every path (``hold_on_exit``), bounded in wall
        time, and the sockets and the tlog are closed. A stop request returns the record
        so far; a cancellation propagates (the record is then in :meth:`result`).
        """
        opt = self.opt
        inbox = self._inbox = Inbox(4096)
        if opt.run_dir is not None:
            self.tlog = TlogWriter(Path(opt.run_dir) / "flight.tlog")
        endpoints: list[UdpEndpoint] = []
        try:
            for k, (kind, host, port) in enumerate(self.urls):
                if kind == "udpin":
                    ep = await UdpEndpoint.open(
                        bind=(host, port), inbox=inbox, source=k, clock=self.clock
                    )
                else:
                    ep = await UdpEndpoint.open(
                        bind=("0.0.0.0", 0),
                        target=(host, port),
                        inbox=inbox,
                        source=k,
                        clock=self.clock,
                    )
                endpoints.append(ep)
                self.links.append(
                    VehicleLink(
                        k,
                        self.scenario.vehicle_ids[k],
                        ep,
                        self.encoder,
                        self.frame,
                        self.clock,
                        self._on_sample,
                        self.tlog,
                        self.unix_time,
                        self._decoder(),
                        bounds=GateBounds.from_limits(self.scenario.limits),
                        on_reset=self._on_reset,
                        on_stamp=self._on_stamp if opt.follow_vehicle_time else None,
                    )
                )
            if opt.lockstep:
                for lk in self.links:
                    lk.timesync = _SharedTimeOffset()
            log.info("links: %s", ", ".join(f"{k}://{h}:{p}" for k, h, p in self.urls))
            try:
                async with asyncio.TaskGroup() as tg:
                    self._tg = tg
                    background = [
                        tg.create_task(self._receive(inbox), name="receive"),
                        tg.create_task(self._heartbeats(), name="gcs-heartbeat"),
                        tg.create_task(self._timesync(), name="timesync"),
                    ]
                    background += [
                        tg.create_task(self._acquire(lk), name=f"acquire-{k}")
                        for k, lk in enumerate(self.links)
                    ]
                    if opt.follow_vehicle_time:
                        self._followed_at = self.clock.wall.now()  # type: ignore[attr-defined]
                        background.append(
                            tg.create_task(self._follow_idle(), name="lockstep-follow")
                        )
                    if opt.mqtt is not None:
                        from gcs.service.mqtt import MqttBridge

                        self.mqtt = MqttBridge(opt.mqtt, self)
                        background.append(tg.create_task(self.mqtt.run(), name="mqtt"))
                    fly = tg.create_task(self._fly(), name="control")
                    stop = tg.create_task(self._stop.wait(), name="stop-request")
                    await asyncio.wait((fly, stop), return_when=asyncio.FIRST_COMPLETED)
                    if not fly.done():
                        log.warning(
                            "stopping (%s) %s: commanding HOLD", self.stopped_by, self.when()
                        )
                    await self._end_tasks([fly, stop, *background, *self._engaging.values()])
            except asyncio.CancelledError:
                if self.stopped_by is None:
                    self.stopped_by = "cancelled"
                log.warning("cancelled %s", self.when())
                raise
            except BaseExceptionGroup as group:
                # surface the project's own error (e.g. vehicles that never became ready)
                # as itself, so callers and the CLI can report it plainly
                mine = [e for e in group.exceptions if isinstance(e, FormationError)]
                if mine and len(mine) == len(group.exceptions):
                    raise mine[0] from group
                raise
            finally:
                if opt.hold_on_exit:
                    # shielded: a second cancellation does not cut the (bounded) HOLD short
                    await asyncio.shield(self._hold_with_receiver(inbox))
        finally:
            for ep in endpoints:
                ep.close()
            if self.tlog is not None:
                self.tlog.close()
            if self._signing_state is not None:
                self._signing_state.close()
        return self.result()

    def rejected_totals(self) -> dict[str, int]:
        """Refused telemetry of all links by kind (per link: ``links[k]["rejected"]``)."""
        out: dict[str, int] = {}
        for lk in self.links:
            for kind, c in lk.rejected.items():
                out[kind] = out.get(kind, 0) + c
        return out

    def result(self) -> RunResult:
        sc = self.scenario
        ctl = self.ctl
        times = np.array(self._t) if self._t else np.zeros(1)
        rec = np.stack(self._rec_s) if self._rec_s else None
        return RunResult(
            scenario=sc,
            mode=ctl.mode if ctl else (self.opt.mode or sc.mode),
            projection=ctl.projection if ctl else "tangential",
            times=times,
            formation_error=np.array(self._ef) if self._ef else np.full(1, np.nan),
            velocity_error=np.array(self._ev) if self._ev else np.full(1, np.nan),
            altitude_error=np.array(self._ez) if self._ez else np.full(1, np.nan),
            record_times=np.array(self._rec_t),
            record_states=rec,
            violations=self.viol,
            final_state=rec[-1] if rec is not None else np.full((self.n, 6), np.nan),
            wall_time_s=0.0 if self._wall0 is None else time.perf_counter() - self._wall0,
            control_steps=self.ticks,
            extra={
                "links": [s.as_dict(lk) for s, lk in zip(self.stats, self.links, strict=True)],
                "events": self.events,
                "control_ticks": self.ticks,
                "tick_latency_p50_s": _pct(self.tick_seconds, 50),
                "tick_latency_p99_s": _pct(self.tick_seconds, 99),
                "inbox_dropped": self._inbox.dropped if self._inbox is not None else 0,
                "control_overruns": self.overruns,
                "control_stalls": self.stalls,
                "longest_tick_gap_s": self.longest_tick_gap,
                # summary.json keys of a networked run (see RunResult.summary)
                "overruns": self.overruns,
                "achieved_speed": self.achieved_speed(),
                # None: not given, or as fast as possible (JSON has no infinity)
                "requested_speed": self.opt.requested_speed
                if self.opt.requested_speed is not None and math.isfinite(self.opt.requested_speed)
                else None,
                "lockstep": self.opt.lockstep,
                "lockstep_waits_expired": self.lockstep_waits_expired,
                "offboard_losses": self.offboard_losses,
                "timing_robust_fallbacks": ctl.robust_fallbacks if ctl else 0,
                "late_samples": self.tracks.late,
                "takeover_time_s": self.t_first,
                "mission_switches": self.switches,
                "topology_switches": self.topology_switches,
                "takeover_state": None if self.t0 is None else self.takeover_state.tolist(),
                "stopped_by": self.stopped_by,
                "mission_time_s": self.mission_time(),
                "link_health_switches": self.health.switches,
                "link_lost_after_s": self.health.lost_after,
                "link_rejoin_after_s": self.health.rejoin_after,
                "unmatched_acks": sum(lk.unmatched_acks for lk in self.links),
                "telemetry_rejected": self.rejected_totals(),
                "setpoint_guard": self.guard.as_dict(self.scenario.vehicle_ids),
            },
        )
