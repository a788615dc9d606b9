"""The formation service daemon: reads every vehicle's telemetry, flies the consensus law.

:class:`FormationService` is a composition of parts with one job each, every one
testable without sockets (docs/architecture.md walks one setpoint through them):
:class:`~gcs.service.fleet_links.FleetLinks` (links and transport),
:class:`~gcs.service.pacing.TickPacer` (when a tick runs),
:class:`~gcs.service.tick.ControlTick` (prediction, controller, last guard),
:class:`~gcs.service.recorder.Recorder` (series, metrics, the RunResult),
:class:`~gcs.service.persistence.RunFiles` (mission and progress for a restart),
:class:`~gcs.service.switching.MissionSwitch` (missions replaced in flight) and
:class:`~gcs.service.gcpolicy.FlightGc` (the garbage collector's passes between ticks,
not in one). The service owns one asyncio TaskGroup: a receive task (every link's
datagrams), the GCS heartbeat, the TIMESYNC exchanges, one acquisition task per vehicle
(stream rates, home position; woken by the stream watcher when a stream stops), and the
control task;
:meth:`FormationService.status` is its read-only face (the MQTT bridge, the demo).
Each control tick (Δt of the mission) it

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
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fcbase.errors import ConfigError, FormationError, LinkTimeoutError
from gcs.core.controller import FormationController
from gcs.core.kernels import SERVICE_MIN_VEHICLES
from gcs.core.kernels import select as select_kernels
from gcs.core.result import RunResult
from gcs.core.scenario import Mode, Projection, Scenario
from gcs.core.tracks import TrackStore
from gcs.service.failsafe_params import FailsafeTimeouts, link_dialect
from gcs.service.fleet_links import FleetLinks, parse_url
from gcs.service.gcpolicy import FlightGc
from gcs.service.link import LinkHealth, VehicleLink
from gcs.service.offloop import run_unless_stopped
from gcs.service.pacing import LOCKSTEP_TAKEOVER_GRID, TickPacer
from gcs.service.persistence import RunFiles
from gcs.service.recorder import Recorder
from gcs.service.rxbatch import compiled_kernels
from gcs.service.status import (
    EVENTS_KEPT,
    EdgeDelays,
    FleetHealth,
    FleetKinematics,
    FlightState,
    LinkReport,
    ServiceStatus,
)
from gcs.service.switching import MissionSwitch
from gcs.service.taskgroup import end_tasks
from gcs.service.tick import CONTROLLER_OPTIONS, ControlTick, controller_options
from protocol.clock import Clock, SimClock, WallClock
from protocol.px4 import Px4Mode
from protocol.udp import Inbox

log = logging.getLogger("gcs.service")
_MODE_NAMES = {m: m.name for m in Px4Mode}
_MODE_NAMES_BY_ID = {id(m): m.name for m in Px4Mode}  # members live as long as the class

__all__ = [
    "CONTROLLER_OPTIONS",
    "DEFAULT_ORIGIN",
    "FormationService",
    "MissionTimeFilter",
    "ServiceOptions",
    "controller_options",
    "parse_url",
]

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)
"""The common frame's origin (PX4 SITL's default home), lat°, lon°, alt m."""


KERNELS_LOADING = (
    "loading the compiled control kernels (numba): about a second from numba's cache; "
    "the first run after an install or an upgrade compiles them first, about 2 minutes "
    "of CPU, before any link opens"
)
"""What a daemon logs before its kernel warm-up, so that a first run's silent minutes
(measured: 110 CPU s for the service's warm-up on an empty cache, 2-core machine,
2026-12-17) are not taken for a hang."""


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
    listens); one URL for the whole fleet on that port (demultiplexed by system id);
    vehicles with the same URL share its port. Default: the mission's ``fleet.links``
    mapping if it has one, else ``udpin://bind_host:base_port + k − 1``."""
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
    companions: tuple = ()
    """(name, factory) pairs: ``factory(service)`` is a coroutine run as task ``name`` in
    the service's task group and cancelled when it stops (e.g. :mod:`gcs.web`)."""
    gc_between_ticks: bool = True
    """From the fleet's readiness to the end of the flight, the garbage collector's passes
    run between control ticks, never inside one, and the start-up state is frozen out of
    them (:class:`gcs.service.gcpolicy.FlightGc`); off: CPython's automatic collection."""
    timing_robust: bool | None = None
    """Setpoints feasible also one step early or late or held two steps
    (:data:`CONTROLLER_OPTIONS`); None: on the wall clock, not in lockstep. ``gcs demo``
    turns it on in lockstep with emulated loss."""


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


class FormationService:
    """Flies ``scenario``'s fleet over MAVLink. ``run()`` returns the flight's RunResult."""

    def __init__(
        self,
        scenario: Scenario,
        options: ServiceOptions,
        clock: Clock,
        unix_time=None,
    ) -> None:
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
            urls = tuple(parse_url(u) for u in options.vehicles)
        elif scenario.vehicle_links:
            urls = tuple(parse_url(u) for u in scenario.vehicle_links)
        else:
            ports = options.ports or tuple(options.base_port + k for k in range(n))
            urls = tuple(("udpin", options.bind_host, p) for p in ports)
        self.fleet = FleetLinks(
            scenario.vehicle_ids,
            urls,
            clock,
            unix_time,
            options.origin,
            signing_key=options.signing_key,
            signing_link_id=options.signing_link_id,
            signing_state=options.signing_state,
            sysids=scenario.sysids,
        )
        """The vehicles' MAVLink links: set-up, exchanges, setpoints out."""
        lim = scenario.limits
        # ArduPlane's GUIDED_CHANGE_HEADING centripetal limit: the mission's at full speed
        self.fleet.lateral_accel[:] = lim.v_max * max(abs(lim.omega_min), abs(lim.omega_max))
        # ArduPlane refuses a speed outside its airspeed band: send the guard's band (none
        # without the speed guard, for simulated planes whose band is set wide)
        self.fleet.speed_band = (
            (lim.v_min, lim.v_max) if options.guard_speed_band else (0.0, math.inf)
        )
        self.tracks = TrackStore(n)
        self.health = LinkHealth(n, options.link_timeout, options.rejoin_after)
        self._stop = asyncio.Event()
        self.stopped_by: str | None = None
        """Why the flight ended early (a signal's name, "cancelled"), None if it did not."""
        self.kernels = select_kernels(None, n, auto_min=SERVICE_MIN_VEHICLES)
        """The control step's backend (:mod:`gcs.core.kernels`): ``GCS_KERNELS``, else
        numba from :data:`gcs.core.kernels.SERVICE_MIN_VEHICLES` vehicles (the service
        pays numba's start-up once, before engaging), numpy below."""
        self.rec = Recorder(scenario.limits, scenario.dt, n, options.record_every)
        """The flight's series, counters and events (:meth:`result` builds the record)."""
        self.tick = self._control_tick(scenario, self.tracks, self.rec.events)
        """The control law over the tracks: prediction, controller, last guard (no I/O)."""
        self.timeouts = FailsafeTimeouts(
            n,
            link_dialect(self.fleet),
            self._timeouts_changed,
            scenario.vehicle_ids,
            interval=scenario.dt,
        )
        """Every vehicle's own COM_OF_LOSS_T / GUID_TIMEOUT, read before takeover and
        whenever a PARAM_VALUE of it arrives (gcs.service.failsafe_params)."""
        self._metrics_stride = max(1, round(options.metrics_every / scenario.dt))
        self._tg: asyncio.TaskGroup | None = None
        self.mqtt = None
        """The :class:`gcs.service.mqtt.MqttBridge` while it runs (``options.mqtt``)."""
        self._engaging: dict[int, asyncio.Task] = {}
        self._engage_busy = np.zeros(n, dtype=bool)
        """(n,) vehicles whose newest engage task (:attr:`_engaging`) has not ended."""
        self._speed_warned = False
        self.pacer = TickPacer(
            clock,
            self.tracks,
            scenario.dt,
            self._ingest,
            self._wait_expired,
            lockstep=options.lockstep,
            lead=options.lockstep_lead,
            horizon=options.lockstep_horizon,
            hold=options.lockstep_hold,
            follow=options.follow_vehicle_time,
            link_timeout=options.link_timeout,
            lockstep_timeout=options.lockstep_timeout,
            tick_offset=options.tick_offset,
            ingest_many=self._ingest_many,
        )
        """When ticks run: the step grid, lockstep's waits and jitter buffer."""
        if options.lockstep and not isinstance(clock, SimClock):
            raise ConfigError("lockstep needs a SimClock (sim time shared with the fleet)")
        self._inbox: Inbox | None = None
        self.switch = MissionSwitch()
        self.files = RunFiles(options.run_dir, self.unix_time)
        """The run directory's mission and progress (for ``gcs serve --resume``)."""
        self._next_persist = -math.inf
        self.gc = FlightGc(options.gc_between_ticks)
        """The garbage collector's policy in flight (:mod:`gcs.service.gcpolicy`)."""
        self.held = False
        """An operator's HOLD is in force: no vehicle is (re-)engaged until resumed."""

    # ------------------------------------------------------------------ read-only views
    @property
    def links(self) -> list[VehicleLink]:
        """The vehicles' links, in fleet order (empty until :meth:`run` opens them)."""
        return self.fleet.links

    @property
    def urls(self) -> tuple[tuple[str, str, int], ...]:
        """(kind, host, port) of every vehicle's link, in fleet order."""
        return self.fleet.urls

    @property
    def scenario(self) -> Scenario:
        """The mission in force (it changes on a mission switch)."""
        return self.tick.scenario

    @property
    def ctl(self) -> FormationController | None:
        """The controller flown, None before takeover."""
        return self.tick.ctl

    @property
    def t0(self) -> float | None:
        """Service time (s) of mission time :attr:`tau0`; None before takeover."""
        return self.tick.t0

    @property
    def tau0(self) -> float:
        return self.tick.tau0

    @property
    def t_first(self) -> float | None:
        """Service time (s) of the takeover; None before it."""
        return self.tick.t_first

    @property
    def engaged(self) -> np.ndarray:
        """(n,) vehicles in OFFBOARD."""
        return self.tick.engaged

    @property
    def guard(self):
        """The last setpoint guard (:class:`gcs.service.plausibility.SetpointGuard`)."""
        return self.tick.guard

    # ------------------------------------------------------------------ callbacks
    def _on_sample(self, i: int, t: float, state: np.ndarray) -> None:
        now = self.clock.now()
        self.health.arrived(i, now)
        self.rec.stats[i].arrived(t, now)
        self.pacer.sample(i, t, state)

    def _on_samples(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray, now: float) -> None:
        """Accepted samples of distinct vehicles from the batched receive path
        (:mod:`gcs.service.rxbatch`): :meth:`_on_sample` for all of them."""
        self.health.arrived_many(rows, now)
        self.rec.arrivals.arrived(rows, t, now)
        self.pacer.sample_many(rows, t, states)

    def _ingest_many(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray) -> None:
        self.tracks.add_many(rows, t, states)
        off = self.fleet.table.offset[rows]  # NaN where no offset (then its own t)
        own = np.where(np.isfinite(off), t + off, t)
        self.rec.sample_many(rows, t, states, self.t0, own)

    def _ingest(self, i: int, t: float, state: np.ndarray) -> None:
        self.tracks.add(i, t, state)
        # realised rates over the vehicle's own sample interval (its clock, t + offset):
        # two samples mapped through different TIMESYNC offsets are not dt apart
        ts = self.fleet.links[i].timesync
        self.rec.sample(i, t, state, self.t0, t + ts.offset if ts.ready else t)

    def _on_reset(self, i: int, keep_until: float) -> None:
        """Vehicle i's clock was re-synchronised (it rebooted): samples stamped through
        the stale offset (later than ``keep_until``) go, the history before stays."""
        self.tracks.drop_after(i, keep_until)
        self.rec.forget(i)
        tau = self.mission_time()
        vid = self.scenario.vehicle_ids[i]
        self.rec.events.append({"t": tau, "event": "reboot", "vehicle": vid})

    # ------------------------------------------------------------------ tasks
    async def _receive(self, inbox: Inbox) -> None:
        # large batches: the batched receive path's fixed cost per batch is spread wider
        # (one vehicle_sim datagram per vehicle and step: 1000 vehicles, 50,000 a second)
        await inbox.pump(self._received, max_items=2048, per_source=512)

    def _received(self, batch) -> None:
        self.fleet.dispatch(batch)
        if self.opt.follow_vehicle_time:
            self.pacer.follow()

    def _timeouts_changed(self, ft: FailsafeTimeouts) -> None:
        self.tick.set_failsafe_timeouts(ft.offboard_loss, ft.guided_timeout)

    def _setpoint_timeouts(self, t: float) -> int:
        """Before a tick at step time ``t``: the vehicles whose setpoint-loss timeout ran
        out (PX4: failed safe to HOLD; ArduCopter: stopped in GUIDED), as the tick
        predicts them; returns the PX4 failsafes found."""
        fleet = self.fleet
        lost = self.tick.offboard_timeouts(t, fleet.offboard_loss_applies())
        stops = self.tick.guided_timeouts(t, fleet.guided_timeout_applies())
        if stops and self.t0 is not None and not self.held:
            log.warning(
                "%d ArduCopter vehicles got no setpoint for more than their GUID_TIMEOUT: "
                "stopped (in GUIDED); predicted so",
                stops,
            )
        return lost

    def ready(self) -> np.ndarray:
        now = self.clock.now()
        self.pacer.release_before_ticking(now)
        return self.fleet.ready(self.health.fresh(now))

    def _tick(self, t: float) -> None:
        """One control tick at step time ``t``: the law's references out (the metric point
        is :meth:`_record`'s, once they are)."""
        pending = self.switch.take()
        alive = self.health.update(self.clock.now())
        # vehicles that got no setpoint for longer than their offboard-loss timeout (a
        # stall) have failed safe, whatever their last HEARTBEAT says: predicted holding
        lost = self._setpoint_timeouts(t)
        if lost and not self.held:
            self.rec.offboard_losses += lost
            log.warning(
                "%d vehicles got no setpoint for more than their COM_OF_LOSS_T: failed "
                "safe (HOLD); re-engaging from where they hold",
                lost,
            )
        refs = self.tick.step(t, alive, None if pending is None else pending.scenario)
        if pending is not None:
            self._switched(t, pending.scenario, pending.text)
        self._send_refs(t, refs, alive)

    def _record(self) -> None:
        """After a tick: a metric point every ``metrics_every`` (formation error, limits,
        the link report). Run once the tick's setpoints are out and its time taken, as the
        collector's passes are: no vehicle waits for it (0.5-0.6 ms of CPU at 1000
        vehicles, every other tick by default). It reads what the tick left, with nothing
        run between, so its values are those it had inside the tick."""
        tk = self.tick
        if self.rec.ticks % self._metrics_stride == 0:
            self.rec.metrics(self.tracks, tk.scenario, tk.ctl, tk.t0, tk.tau0, tk.t_first)
        self.rec.ticks += 1

    def _send_refs(
        self, t: float, refs: np.ndarray, alive: np.ndarray, engage: bool = True
    ) -> None:
        """Send references (n, 3) ENU as velocity + altitude setpoints (one vectorised
        encode for the fleet); ask for OFFBOARD where a live vehicle is not in it yet
        (unless ``engage`` is False: while stopping)."""
        opt = self.opt
        home_up = self.fleet.home_up()
        send = alive & np.isfinite(home_up)
        # the last guard: nothing non-finite or outside the mission's limits goes out
        refs, ok = self.tick.guarded(t, refs, home_up, send)
        send &= ok
        idx = np.nonzero(send)[0]
        # stamped with the step the setpoint is for (lockstep: t + lead; else: sent at t)
        climb_rate, vertical = self.tick.wire(refs, idx, home_up)
        # ArduCopter takes the altitude reference as the climb rate that reproduces it
        climb_up = self.tick.form.climb_rates(refs[idx], self.tick.at[idx])
        self.fleet.send_setpoints(
            t + self.pacer.stamp_lead, refs, idx, home_up, vertical, climb_rate, climb_up
        )
        if not engage:
            return
        # the modes of the vehicles' last HEARTBEATs (of those sent to): a vehicle that
        # left OFFBOARD during the mission is a failsafe; the tick dates every switch so
        # that its prediction knows which setpoints each vehicle flew (docs/service.md)
        offboard = self.fleet.offboard_mask()
        heard = self.fleet.heartbeat_times()
        if idx.size < self.n:  # (sent to every vehicle: the selects give these themselves)
            mine = np.zeros(self.n, dtype=bool)
            mine[idx] = True
            offboard = np.where(mine, offboard, self.engaged)
            heard = np.where(mine, heard, -np.inf)
        lost = self.tick.note_modes(t, offboard, heard)
        if self.t0 is not None and not self.held:
            self.rec.offboard_losses += lost
        if self.held or not (opt.reengage or self.t0 is None):
            return
        # a mask over the fleet, not a check per vehicle: Python runs only for the
        # vehicles whose engage command is due now (issue 12: while engaging, or after a
        # failsafe, the check per vehicle cost ~850 calls a tick at 1000 vehicles)
        due = send & ~self.engaged & ~self._engage_busy
        if not due.any():
            return
        assert self._tg is not None
        for i in np.flatnonzero(due).tolist():
            self._engage_busy[i] = True  # before create_task: an eager task may end in it
            task = self._tg.create_task(self._engage(i), name=f"engage-{i}")
            self._engaging[i] = task
            task.add_done_callback(self._engage_ended)

    def _engage_ended(self, task: asyncio.Task) -> None:
        """A task of :meth:`_engage` ended: covers one cancelled before it ran (its
        ``finally`` never did)."""
        i = int(task.get_name().removeprefix("engage-"))
        if self._engaging.get(i) is task:
            self._engage_busy[i] = False

    async def _engage(self, i: int) -> None:
        """Ask vehicle i for OFFBOARD; once it accepts, it flies the setpoints from then on
        (the tick's prediction follows it from its ACK's arrival)."""
        try:
            if await self.fleet.engage(i) and not self.held:
                self.tick.engage_accepted(i, self.clock.now())
        finally:
            # in the same step of the loop as the task becomes done: the mask is
            # ``not task.done()`` of the newest task of each vehicle at every instant
            if self._engaging.get(i) is asyncio.current_task():
                self._engage_busy[i] = False

    async def _fly(self) -> None:
        """Wait for the fleet, engage it and fly the mission (the kernels were loaded before
        the links opened), with the garbage collector's passes between ticks from the
        fleet's readiness on (:attr:`gc`)."""
        opt = self.opt
        sc = self.scenario
        deadline = self.clock.now() + opt.connect_timeout
        while not self.ready().all():
            if self.clock.now() > deadline:
                missing = [sc.vehicle_ids[i] for i in np.nonzero(~self.ready())[0]]
                why = [self.fleet.signing_problem(i) for i in np.nonzero(~self.ready())[0]]
                raise LinkTimeoutError(
                    "; ".join(
                        [f"vehicles {missing} not ready after {opt.connect_timeout} s"]
                        + [w for w in why if w]
                    )
                )
            await self.clock.sleep(0.05)
        self.gc.start()
        try:
            await self._engage_and_fly(deadline)
        finally:
            self.gc.stop()

    async def _engage_and_fly(self, deadline: float) -> None:
        """Engage every vehicle (course-keeping setpoints until the whole fleet is in
        OFFBOARD, by ``deadline`` on the service clock), take over and fly the mission."""
        opt = self.opt
        sc = self.scenario
        dt = sc.dt
        # every vehicle's own setpoint-loss timeout, asked while it is engaged (bounded:
        # the defaults stay for the vehicles that do not answer)
        assert self._tg is not None
        fetch = self._tg.create_task(
            self.timeouts.fetch(self.fleet.links, self.clock), name="failsafe-params"
        )
        phi = self.pacer.measure_phase()
        # take control: stream setpoints that keep every vehicle on its course, switch
        # them all to OFFBOARD, and start the mission once the whole fleet follows
        log.info("all %d vehicles ready (step phase %.4f s); engaging OFFBOARD", self.n, phi)
        t = await self.pacer.next_tick(self.clock.now())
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
                    g = LOCKSTEP_TAKEOVER_GRID
                    settle_until = math.ceil(settle_until / g - 1e-9) * g
            self._setpoint_timeouts(t)
            self.tick.observe_lag()
            refs = self.tick.hold(t)
            self._send_refs(t, refs, np.ones(self.n, dtype=bool))
            self.gc.between_ticks()
            t = await self.pacer.next_tick(t + dt)
        log.info("uplink lag per vehicle (steps): %s", self.tick.lag.lag.tolist())
        await fetch
        self.tick.take_over(t, opt.start_mission_time)
        self.files.keep_mission(sc.source)
        log.info(
            "flying %s from mission time %.2f s, a tick every %g s (mode %s, projection %s)",
            sc.name,
            self.tau0,
            dt,
            self.ctl.mode,
            self.ctl.projection,
        )
        self.rec.start_flight()
        while True:
            duration = self.scenario.duration if opt.duration is None else opt.duration
            if t - self.t0 + self.tau0 > duration + 1e-9:
                break
            w0 = self.rec.perf_counter()
            self._tick(t)
            self.rec.tick_took(self.rec.perf_counter() - w0)
            self._record()
            if t >= self._next_persist:
                self._next_persist = t + 1.0
                self.files.keep_progress(
                    self.scenario.name, t - self.t0 + self.tau0, t - self.t_first
                )
                self._check_speed(t)
            # the collector's pass, if one is due, now that the setpoints are out
            self.gc.between_ticks()
            nxt = await self.pacer.next_tick(t + dt)
            gap = nxt - t
            if self.rec.tick_gap(gap, round((nxt - t) / dt) - 1):
                # the vehicles hold the last setpoint meanwhile; past their offboard-loss
                # timeout (PX4 COM_OF_LOSS_T, 0.5 s by default) they would fail safe
                log.warning(
                    "control stalled for %.2f s before mission time %.2f s "
                    "(vehicles hold their last setpoint; they fail safe after COM_OF_LOSS_T)",
                    gap,
                    nxt - self.t0 + self.tau0,
                )
            t = nxt

    def _control_tick(self, sc: Scenario, tracks: TrackStore, events: list) -> ControlTick:
        """Mission ``sc``'s control law over ``tracks`` with this service's options (the
        flight's tick, and the warm-up's throwaway one: the same law, so the same
        kernels)."""
        opt = self.opt
        return ControlTick(
            sc,
            tracks,
            events,
            mode=opt.mode,
            projection=opt.projection,
            lockstep=opt.lockstep,
            lockstep_lead=opt.lockstep_lead,
            lockstep_horizon=opt.lockstep_horizon,
            inject_delays=opt.inject_delays,
            guard_speed_band=opt.guard_speed_band,
            lost_after=self.health.lost_after,
            rejoin_after=self.health.rejoin_after,
            timing_robust=opt.timing_robust,
            kernels=self.kernels,
        )

    def warm_kernels(self) -> None:
        """Before the links open: one control step of the mission on a throwaway copy of
        the tick (the fleet flying straight from the mission's initial state), so that
        the compiled kernels of a numba backend are loaded now, not in the first real
        tick: loading them took 1.4 s there at 1000 vehicles (numba's cache, its typing
        context), longer than the vehicles' offboard-loss timeout, and every vehicle
        failed safe at once. The receive path's and the setpoints' kernels too. Not with
        the sockets open: nothing reads them meanwhile (a stale cache compiles for tens
        of seconds). Nothing of it is kept; numpy backends need no warm-up."""
        sc = self.scenario
        if self.kernels.jit is None:
            return
        w0 = self.rec.perf_counter()
        log.info(KERNELS_LOADING)
        compiled_kernels()  # the receive path's (FleetLinks.open takes them, loaded)
        self.fleet.compile_setpoints()  # the setpoints' framing too (the same bytes)
        n, dt = sc.n, sc.dt
        tracks = TrackStore(n)
        opt = self.opt
        tick = self._control_tick(sc, tracks, [])
        rows = np.arange(n)
        state = np.asarray(sc.initial_state, dtype=float).copy()
        t = 0.0
        for _ in range(3):
            tracks.add_many(rows, np.full(n, t), state)
            state[:, :3] += state[:, 3:] * dt
            t += dt
        try:
            tick.engaged[:] = True
            tick.hold(t)
            tick.take_over(t, opt.start_mission_time)
            refs = tick.step(t + dt, np.ones(n, dtype=bool))
            # the last guard's compiled test and reads (every tick's, after the step)
            tick.guarded(t + dt, refs, np.zeros(n), np.ones(n, dtype=bool))
            tick.ctl.warm_kernels()  # what a step reaches only on some ticks (the back-off)
        except Exception as err:  # a warm-up only: the flight does not depend on it
            log.warning("control kernels not warmed up (%s); the first tick loads them", err)
            return
        log.info("control kernels loaded in %.2f s", self.rec.perf_counter() - w0)

    def _wait_expired(self, t: float, late: np.ndarray) -> None:
        """A lockstep wait for the tick at ``t`` expired without the ``late`` vehicles."""
        self.rec.lockstep_waits_expired += 1
        log.warning(
            "lockstep: no telemetry for the tick at %.2f s from vehicles %s within %.2f s",
            t,
            [v for v, w in zip(self.scenario.vehicle_ids, late, strict=True) if w],
            self.opt.lockstep_timeout,
        )

    def achieved_speed(self) -> float | None:
        """Flight (sim) seconds per wall second since takeover, or None before it."""
        return self.rec.achieved_speed()

    def _check_speed(self, t: float) -> None:
        """Warn (once) when the flight runs below 90 % of the requested speed."""
        want = self.opt.requested_speed
        got = self.achieved_speed()
        if self._speed_warned or want is None or got is None or not math.isfinite(want):
            return
        if t - self.t_first >= 5.0 and got < 0.9 * want:
            self._speed_warned = True
            log.warning(
                "running at x%.2f of the requested x%.2f (%d step slots skipped): the "
                "machine cannot keep up%s",
                got,
                want,
                self.rec.skipped_ticks,
                "; lockstep keeps the result exact, only slower"
                if self.opt.lockstep
                else "; try a lower --speed (or lockstep for a simulated fleet)",
            )

    # ------------------------------------------------------------------ missions
    def mission_time(self) -> float | None:
        """Time (s) in the current mission, or None before takeover."""
        return self.tick.mission_time(self.clock.now())

    def status(self) -> ServiceStatus:
        """A frozen snapshot of the service now (mission, health, errors, counters): the
        one interface of the MQTT bridge and of the demo's progress line."""
        now = self.clock.now()
        sc = self.scenario
        ctl = self.ctl
        tau = self.mission_time()
        alive = self.health.peek(now)  # read only: the ticks apply the hysteresis
        times = self.tracks.latest_time
        states = self.tracks.latest_state()
        links = self.links
        vehicles = FleetHealth(*self._vehicle_columns(now, alive, times, states, links))
        edges = self._edge_delays(tau)
        leader, targets = None, ()
        if ctl is not None and tau is not None:
            xi0 = ctl.reference.leader(np.array([tau]))[0]
            leader = (float(xi0[0]), float(xi0[1]), float(xi0[2]))
            tg = xi0 + sc.formations[sc.phase_at(tau).formation]
            targets = tuple(map(tuple, tg.tolist()))
        return ServiceStatus(
            now_s=now,
            mission=sc.name,
            flying=self.t0 is not None,
            mission_time_s=tau,
            phase_index=sc.phases.index(sc.phase_at(tau)) if tau is not None else None,
            topology=self._topology(tau),
            vehicles=vehicles,
            metrics=self.rec.latest(),
            edges=edges,
            telemetry_rejected=tuple(self.rejected_totals().items()),
            setpoints_guarded=self.guard.total(),
            control_ticks=self.rec.ticks,
            skipped_ticks=self.rec.skipped_ticks,
            stopped_by=self.stopped_by,
            operator_hold=self.held,
            leader_m=leader,
            targets_m=targets,
            events=tuple(dict(e) for e in self.rec.events[-EVENTS_KEPT:]),
            events_total=len(self.rec.events),
            offboard_losses=self.rec.offboard_losses,
        )

    def _edge_delays(self, tau: float | None) -> EdgeDelays:
        """The live links at mission time ``tau`` and their injected delays (none before
        takeover)."""
        ctl = self.ctl
        if ctl is None or tau is None:
            return EdgeDelays((), (), ())
        e = ctl.edges
        ages = ctl.row_ages(tau)
        w = ctl.links(tau).weights[:, 0]
        r = np.flatnonzero((w > 0) & ~e.is_self)
        ids = np.asarray(self.scenario.vehicle_ids)
        return EdgeDelays(ids[e.src[r]], ids[e.dst[r]], ages[r])

    def _topology(self, tau: float | None) -> str | None:
        ctl = self.ctl
        return ctl.topology_at(tau) if ctl is not None and tau is not None else None

    def link_report(self) -> LinkReport:
        """What the metrics message reads now: :meth:`status`'s link columns, edges and
        counters, without its modes, targets and events (issue 12)."""
        now = self.clock.now()
        tau = self.mission_time()
        loss, rejected, reboots = self._link_counts(self.links)
        return LinkReport(
            metrics=self.rec.latest(),
            topology=self._topology(tau),
            sysid=np.asarray(self.scenario.vehicle_ids, dtype=np.int64),
            link_age_s=now - np.asarray(self.tracks.latest_time, dtype=float),
            loss_fraction=np.asarray(loss, dtype=float),
            rejected=np.asarray(rejected, dtype=np.int64),
            reboots=np.asarray(reboots, dtype=np.int64),
            edges=self._edge_delays(tau),
            telemetry_rejected=tuple(self.rejected_totals().items()),
            setpoints_guarded=self.guard.total(),
        )

    def flight_state(self) -> FlightState:
        """What the retained state message reads now (:meth:`status`'s fields of it)."""
        now = self.clock.now()
        sc = self.scenario
        tau = self.mission_time()
        return FlightState(
            mission=sc.name,
            flying=self.t0 is not None,
            mission_time_s=tau,
            phase_index=sc.phases.index(sc.phase_at(tau)) if tau is not None else None,
            topology=self._topology(tau),
            sysid=np.asarray(sc.vehicle_ids, dtype=np.int64),
            alive=np.asarray(self.health.peek(now), dtype=bool),
        )

    def kinematics(self) -> FleetKinematics:
        """Every vehicle's newest tracked state now (the telemetry's read: the columns of
        :meth:`status`'s vehicles it needs, without the rest)."""
        return FleetKinematics.of(
            self.clock.now(),
            self.scenario.vehicle_ids,
            self.tracks.latest_time,
            self.tracks.latest_state(),
        )

    def _vehicle_columns(self, now, alive, times, states, links) -> tuple:
        """The columns of :class:`FleetHealth` (every vehicle's :class:`VehicleHealth`
        fields), from the fleet's arrays: no per-vehicle arithmetic, and no object per
        vehicle unless one is read (issue 12)."""
        n = self.n
        loss, rejected, reboots = self._link_counts(links)
        if len(links) == n and self.fleet.table is not None:
            # a mode's name from a dict by the member's id: Enum.name is a descriptor call
            # per vehicle, an Enum's hash another
            names = _MODE_NAMES_BY_ID
            modes = [
                None if (m := lk.status.mode) is None else names.get(id(m)) or m.name
                for lk in links
            ]
        else:
            modes = [None] * n
        heard = np.isfinite(times)[:, None]
        return (
            self.scenario.vehicle_ids,
            alive,
            times,
            heard[:, 0],
            np.where(heard, states[:, :3], np.nan),
            np.where(heard, states[:, 3:], np.nan),
            now - times,
            loss,
            rejected,
            reboots,
            modes,
        )

    def _link_counts(self, links) -> tuple:
        """Every vehicle's loss fraction, refused telemetry and reboots ((n,) each)."""
        n = self.n
        table = self.fleet.table
        if len(links) == n and table is not None:
            # VehicleLink.lost, unique_frames and rejected, read from the table for all
            sq = table.seq
            lost = np.where(sq.has, np.maximum(0, sq.newest - sq.first + 1 - sq.unique), 0)
            loss = lost / np.maximum(1, sq.unique + lost)
            rejected = table.gate.counts[:, 1:].sum(axis=1)
            reboots = [len(lk.reboot_times) for lk in links]
            return loss, rejected, reboots
        return np.zeros(n), np.zeros(n, int), [0] * n

    async def operator_hold(self) -> None:
        """HOLD every vehicle on an operator's request (bounded, :meth:`hold_all`); the
        control loop goes on (lockstep fleets keep stepping) but engages no vehicle until
        :meth:`operator_resume`. Leaving OFFBOARD is then not counted as a failsafe."""
        self.held = True
        self.rec.events.append({"t": self.mission_time(), "event": "operator-hold"})
        log.warning("operator HOLD %s", self.when())
        await self.hold_all()

    def operator_resume(self) -> None:
        """End an operator's HOLD: the next ticks engage OFFBOARD and fly the mission on."""
        if self.held:
            self.held = False
            self.rec.events.append({"t": self.mission_time(), "event": "operator-resume"})
            log.warning("operator resume %s", self.when())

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
        self.switch.request(self.scenario, sc, text)
        return None if self.t_first is None else self.clock.now() - self.t_first

    def _switched(self, t: float, sc: Scenario, text: str | None) -> None:
        """The tick at step time ``t`` switched to ``sc``: recorded, logged, persisted."""
        assert self.t_first is not None  # ticks run from takeover on
        self.rec.viol.limits = sc.limits
        self.rec.switches.append({"t": t - self.t_first, "mission": sc.name})
        log.info(
            "now flying mission %s (switched at flight time %.2f s)", sc.name, t - self.t_first
        )
        self.files.keep_mission(sc.source, text)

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
        if self.opt.lockstep and self.pacer.phi is not None:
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
        t = await self.pacer.next_tick(self.clock.now())
        while True:
            refs = self.tick.hold(t)
            self._send_refs(t, refs, np.ones(self.n, dtype=bool), engage=False)
            t = await self.pacer.next_tick(t + self.scenario.dt)

    async def hold_all(self, timeout: float = 1.5) -> None:
        """Command HOLD on every vehicle ever heard, bounded by ``timeout`` wall seconds
        (:meth:`gcs.service.fleet_links.FleetLinks.hold_all`)."""
        await self.fleet.hold_all(timeout)

    async def run(self) -> RunResult:
        """Connect, fly the mission, command HOLD, and return the flight's record.

        Ends when the mission is flown, on :meth:`request_stop` (in any state), or on
        cancellation; HOLD is commanded on every path (``hold_on_exit``), bounded in wall
        time, and the sockets and the tlog are closed. A stop request returns the record
        so far; a cancellation propagates (the record is then in :meth:`result`).
        """
        opt = self.opt
        # before the sockets open: loading (or, with a stale cache, compiling) the
        # kernels takes seconds of one synchronous call, while the fleet's telemetry
        # piles up in the socket buffers unread, past them (dropped) and past the
        # position watchdogs' timeouts (issue 12: the first flight of a process). In a
        # thread, so that a stop request (SIGINT, SIGTERM) is answered meanwhile: a first
        # run's compile takes minutes (gcs.service.offloop)
        warmed = await run_unless_stopped(self.warm_kernels, self._stop, "kernel-warm-up")
        if not warmed or self._stop.is_set():
            log.warning("stopping (%s) during the kernel warm-up: no link opened", self.stopped_by)
            return self.result()
        inbox = self._inbox = Inbox(4096)
        try:
            await self.fleet.open(
                inbox,
                self.scenario.limits,
                self._on_sample,
                self._on_reset,
                self.pacer.stamp if opt.follow_vehicle_time else None,
                tlog_path=None if opt.run_dir is None else Path(opt.run_dir) / "flight.tlog",
                shared_clock=opt.lockstep,
                on_samples=self._on_samples,
                # the receive path's byte loops compiled when the tick's kernels are
                rx_compiled=self.kernels.name == "numba",
            )
            for lk in self.fleet.links:
                lk.on_param = self.timeouts.accept
            try:
                async with asyncio.TaskGroup() as tg:
                    self._tg = tg
                    background = [
                        tg.create_task(self._receive(inbox), name="receive"),
                        tg.create_task(self.fleet.heartbeats(), name="gcs-heartbeat"),
                        tg.create_task(self.fleet.timesync(), name="timesync"),
                        tg.create_task(self.fleet.watch_streams(), name="stream-watch"),
                    ]
                    hz = opt.telemetry_hz or 1.0 / self.scenario.dt
                    background += [
                        tg.create_task(
                            self.fleet.acquire(lk, hz, opt.link_timeout), name=f"acquire-{k}"
                        )
                        for k, lk in enumerate(self.links)
                    ]
                    if opt.follow_vehicle_time:
                        background.append(
                            tg.create_task(self.pacer.follow_idle(), name="lockstep-follow")
                        )
                    if opt.mqtt is not None:
                        from gcs.service.mqtt import MqttBridge

                        self.mqtt = MqttBridge(opt.mqtt, self)
                        background.append(tg.create_task(self.mqtt.run(), name="mqtt"))
                    background += [
                        tg.create_task(factory(self), name=name) for name, factory in opt.companions
                    ]
                    fly = tg.create_task(self._fly(), name="control")
                    stop = tg.create_task(self._stop.wait(), name="stop-request")
                    await asyncio.wait((fly, stop), return_when=asyncio.FIRST_COMPLETED)
                    if not fly.done():
                        log.warning(
                            "stopping (%s) %s: commanding HOLD", self.stopped_by, self.when()
                        )
                    await end_tasks([fly, stop, *background, *self._engaging.values()], grace=1.0)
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
            self.fleet.close()
        return self.result()

    def rejected_totals(self) -> dict[str, int]:
        """Refused telemetry of all links by kind (per link: ``links[k]["rejected"]``)."""
        return self.fleet.rejected_totals()

    def result(self) -> RunResult:
        """The flight's record so far (complete once :meth:`run` has returned)."""
        sc = self.scenario
        ctl = self.ctl
        rec = self.rec
        return rec.result(
            sc,
            ctl.mode if ctl else (self.opt.mode or sc.mode),
            ctl.projection if ctl else "tangential",
            {
                # none before the links open (a run stopped during its kernel warm-up)
                "links": [s.as_dict(lk) for s, lk in zip(rec.stats, self.links, strict=True)]
                if self.links
                else [],
                "events": rec.events,
                "control_ticks": rec.ticks,
                "tick_latency_p50_s": rec.tick_latency(50),
                "tick_latency_p99_s": rec.tick_latency(99),
                "inbox_dropped": self._inbox.dropped if self._inbox is not None else 0,
                "rx_lost": sum(ep.stats.rx_lost for ep in self.fleet.endpoints),
                # datagrams the batched receive path took, and those it left per frame
                "rx_batched": self.fleet.rx.fast_datagrams if self.fleet.rx else 0,
                "rx_per_frame": self.fleet.rx.slow_datagrams if self.fleet.rx else 0,
                "shared_ports": self.fleet.port_counters(),
                "control_stalls": rec.stalls,
                "longest_tick_gap_s": rec.longest_tick_gap,
                # summary.json keys of a networked run (see RunResult.summary)
                "skipped_ticks": rec.skipped_ticks,
                "achieved_speed": self.achieved_speed(),
                # None: not given, or as fast as possible (JSON has no infinity)
                "requested_speed": self.opt.requested_speed
                if self.opt.requested_speed is not None and math.isfinite(self.opt.requested_speed)
                else None,
                "lockstep": self.opt.lockstep,
                "lockstep_waits_expired": rec.lockstep_waits_expired,
                "offboard_losses": rec.offboard_losses,
                "guided_timeout_stops": self.tick.guided_stops,
                "failsafe_timeouts": self.timeouts.as_dict(),
                "timing_robust_fallbacks": self.tick.ctl.robust_fallbacks if self.tick.ctl else 0,
                "late_samples": self.tracks.late,
                "takeover_time_s": self.t_first,
                "mission_switches": rec.switches,
                "topology_switches": self.tick.topology_switches,
                "takeover_state": None
                if self.tick.takeover_state is None
                else self.tick.takeover_state.tolist(),
                "takeover_past": None
                if self.tick.takeover_past is None
                else self.tick.takeover_past.tolist(),
                "homes_enu": [
                    None if lk.status.home_enu is None else lk.status.home_enu.tolist()
                    for lk in self.links
                ],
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
