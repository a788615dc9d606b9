"""One formation agent: its vehicle's link, the broker, and the control loop.

:class:`FormationAgent` runs as named tasks of one asyncio TaskGroup:

* the vehicle's MAVLink link, exactly the service's (:class:`gcs.service.fleet_links.
  FleetLinks` over one vehicle: decoding, peer lock, plausibility gate, TIMESYNC, the
  GCS heartbeat, stream and home acquisition, OFFBOARD and HOLD commands, the batch
  setpoint encoder);
* the broker session (aiomqtt): it subscribes to the in-neighbours' state topics (and,
  without ``start_at``, to the retained start message), publishes every accepted own
  sample as a state payload (QoS 0, :mod:`gcs.agent.payload`), and the agent's status
  once a second (retained; the last will says ``offline``); a lost broker is reconnected
  with backoff (0.5 s doubling to 5 s);
* the control loop: a tick every Δt of the mission (``tick_offset``·Δt after the step
  grid, as the service), :class:`gcs.agent.law.AgentTick` computes the own row of the
  law, the service's last guard checks it and the link sends it.

What it does when things go (docs/agents.md): a neighbour silent for ``lost_after`` drops
out of the law (its edges' weights cut, as the service's live-link switching) and
rejoins after ``rejoin_after`` of steady states; with *no* live in-neighbour, or the
broker lost, the agent holds: it sends course-keeping setpoints at once (the vehicle
keeps its velocity and altitude) and commands the autopilot's HOLD after ``hold_after``
s; once neighbours and broker are back it re-engages OFFBOARD and flies the law again,
on the same mission time. On exit it commands HOLD.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import random
from dataclasses import dataclass

import aiomqtt
import numpy as np

from fcbase.errors import ConfigError, LinkTimeoutError
from fcbase.yamlsource import read_source
from gcs.agent.auth import ReplayMarks
from gcs.agent.in_force import IN_FORCE_MAX_AGE, Flown, InForce, InForceGate, in_force_topic
from gcs.agent.law import AgentTick
from gcs.agent.local import fleet_reference, neighbourhood, switched_reference
from gcs.agent.mission_msg import (
    SWITCH_MAX_AHEAD,
    CancelMessage,
    MissionGate,
    MissionRefusedError,
    SwitchGate,
    SwitchMessage,
    body_sha256,
    check_start,
    check_switch,
    encode_ack,
    mission_topic,
    switch_ack_topic,
    switch_topic,
)
from gcs.agent.neighbours import NeighbourTable, state_topic, status_topic
from gcs.agent.payload import AgentState, encode, mission_tag
from gcs.agent.regroup import regroup_tick
from gcs.agent.stamps import OwnStamps
from gcs.core.kernels import AGENT_MIN_VEHICLES
from gcs.core.kernels import select as select_kernels
from gcs.core.scenario import Mode, Projection, Scenario
from gcs.core.tracks import TrackStore
from gcs.service.fleet_links import FleetLinks, parse_url
from gcs.service.gcpolicy import FlightGc
from gcs.service.link import LinkHealth
from gcs.service.mqtt import MqttSettings
from gcs.service.offloop import run_unless_stopped
from gcs.service.plausibility import GUARD_KINDS
from gcs.service.service import DEFAULT_ORIGIN, KERNELS_LOADING
from gcs.service.switching import check_fits
from gcs.service.taskgroup import EndingTaskGroup, end_tasks
from protocol.clock import Clock, ScaledClock, WallClock
from protocol.udp import Inbox

log = logging.getLogger("gcs.agent")


def start_topic(fleet: str) -> str:
    return f"formation/{fleet}/agents/start"


@dataclass(frozen=True)
class AgentOptions:
    """How one agent connects and flies. Times in seconds."""

    vehicle: int
    mqtt: MqttSettings
    mavlink: str = "udpin://0.0.0.0:14540"
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    mode: Mode | None = None
    projection: Projection | None = None
    start_at: float | None = None
    """UNIX time of mission time 0 (every agent the same); None: from the retained start
    message on ``formation/<fleet>/agents/start`` or the supervisor's retained mission
    message (:mod:`gcs.agent.mission_msg`, ``gcs serve --agents``)."""
    mission_keys: tuple[bytes, ...] = ()
    """Raw Ed25519 operator keys: take the supervisor's mission only when signed by one."""
    supervisor_keys: tuple[bytes, ...] = ()
    """Raw Ed25519 keys of the supervisor: take a switch or cancel, the retained mission
    message and the start message only when signed by one
    (:class:`gcs.agent.mission_msg.SwitchGate`, :class:`~gcs.agent.mission_msg.MissionGate`,
    :func:`~gcs.agent.mission_msg.check_start`)."""
    agent_key: object = None
    """The agent's own Ed25519 private key: its switch acks are signed with it."""
    in_force_max_age: float = IN_FORCE_MAX_AGE
    """With ``supervisor_keys``: a retained mission or start message sets mission time 0
    only with the supervisor's attestation that it is in force, at most this old
    (:mod:`gcs.agent.in_force`)."""
    replay_state: str | None = None
    """State file of the newest ``sent_unix`` taken per stream of the supervisor
    (:class:`gcs.agent.auth.ReplayMarks`): kept across restarts; None: in memory only."""
    inject_delays: bool = False
    """Read neighbours at least the mission's τ_ij old (a fast network flies the
    mission's delays); off: exactly the measured delays."""
    lost_after: float = 1.0
    rejoin_after: float = 1.0
    link_timeout: float = 2.0
    """The own vehicle is lost after this long without telemetry."""
    hold_after: float = 2.0
    """After this long without live neighbours or broker, command the autopilot's HOLD."""
    tick_offset: float = 0.3
    settle_time: float = 1.0
    duration: float | None = None
    """Mission time to fly; None: the mission's duration; inf: until stopped."""
    connect_timeout: float = 60.0
    status_every: float = 1.0
    timing_slip: float = 0.2
    """Seconds a setpoint may take effect early or late, or be held, and still keep every
    limit (the timing-robust projection, :mod:`gcs.core.robust`; in steps: at most the
    service's ``WALL_CLOCK_SLIP``)."""
    gc_between_ticks: bool = True
    """The garbage collector's passes between control ticks, not inside one, from the
    first tick to the end of the flight (:class:`gcs.service.gcpolicy.FlightGc`, as the
    service's ``ServiceOptions.gc_between_ticks``); off: CPython's automatic collection.
    One policy per process: of several agents in one process the first one's loop runs
    the passes (between its ticks, so never inside another's: the ticks are
    synchronous)."""


SCALED_EPOCH = 1.7e9
"""UNIX time at which the scaled time base of sped-up (or slowed) simulated fleets meets
UNIX time: at ``--speed X`` every agent's clock reads E + (UNIX − E)·X (:func:`agent_clock`),
so agents started at different moments share it without any exchange."""


def agent_clock(speed: float = 1.0, unix=None):
    """The agent's clock and its UNIX-time function: the wall clock at speed 1, else the
    scaled time base of :data:`SCALED_EPOCH` (for simulated fleets run at ``speed``)."""
    wall = WallClock()
    if speed == 1.0:
        return wall, wall.unix
    now_unix = (unix or wall.unix)()
    clock = ScaledClock(speed, wall=wall, start=SCALED_EPOCH + (now_unix - SCALED_EPOCH) * speed)
    return clock, clock.now


class TimeBase:
    """The shared time base of the wire stamps: UNIX time (the host's NTP- or
    GPS-disciplined clock), mapped onto the agent's monotonic clock by one offset sampled
    at start (docs/agents.md, clocks): the UNIX reading between the two clock readings
    closest together of ``tries``, so a process preempted between two reads does not
    keep that preemption as a clock error for its life."""

    def __init__(self, clock: Clock, unix, tries: int = 5) -> None:
        best = (math.inf, 0.0)
        for _ in range(max(1, tries)):
            a = clock.now()
            u = float(unix())
            b = clock.now()
            best = min(best, (b - a, u - 0.5 * (a + b)))
        self.offset = best[1]

    def to_wire(self, t: float) -> float:
        return t + self.offset

    def to_local(self, stamp: float) -> float:
        return stamp - self.offset


@dataclass(frozen=True)
class _PendingSwitch:
    msg: SwitchMessage
    scenario: Scenario
    local: object
    reference: object


class FormationAgent:
    """Flies vehicle ``options.vehicle`` of ``scenario`` as one agent of the fleet."""

    def __init__(
        self,
        scenario: Scenario,
        options: AgentOptions,
        clock: Clock | None = None,
        unix=None,
        *,
        tag: int | None = None,
        text: str | None = None,
    ) -> None:
        self.opt = options
        self.clock = clock = clock if clock is not None else WallClock()
        self.gc = FlightGc(options.gc_between_ticks)
        """The collector's policy in flight (``AgentOptions.gc_between_ticks``)."""
        if unix is None:
            unix = clock.unix if hasattr(clock, "unix") else WallClock().unix
        self.unix = unix
        self.fleet_scenario = scenario
        self.local = neighbourhood(scenario, options.vehicle)
        sc = self.local.scenario
        self.m = m = sc.n
        self.tag = mission_tag(scenario.source) if tag is None else int(tag)
        """The mission tag of the payloads (:func:`gcs.agent.payload.mission_tag` of the
        mission's text: every agent of the fleet must fly the same file)."""
        self.timebase = TimeBase(clock, unix)
        self.links = FleetLinks(
            (options.vehicle,), (parse_url(options.mavlink),), clock, unix, options.origin
        )
        self.tracks = TrackStore(m)
        self.own_clock = OwnStamps()
        """The own vehicle's samples on this agent's clock (:mod:`gcs.agent.stamps`)."""
        self._own_shift = 0.0
        self.health = LinkHealth(m, options.lost_after, options.rejoin_after)
        self.events: list = []
        self.kernels = select_kernels(None, m, auto_min=AGENT_MIN_VEHICLES)
        """The control step's backend (:mod:`gcs.core.kernels`): ``GCS_KERNELS``, else
        numba whenever it imports (:data:`gcs.core.kernels.AGENT_MIN_VEHICLES`), loaded
        before the link opens (:meth:`warm_kernels`)."""
        self.tick = self._new_tick(sc, self.tracks, self.events, fleet_reference(scenario))
        self.table = NeighbourTable(
            options.mqtt.fleet,
            options.vehicle,
            self.local.in_neighbours,
            self.tracks,
            self.health,
            sc.limits,
            (self.tag,),
            self.timebase.to_local,
        )
        self.start_local: float | None = (
            None if options.start_at is None else self.timebase.to_local(options.start_at)
        )
        self.broker_up = False
        self.mode = "connecting"
        self.hold_reason: str | None = None
        self._hold_since: float | None = None
        self._hold_commanded = False
        self._own_last = -math.inf
        self._seq = 0
        self._outbox: bytes | None = None
        self._out_event = asyncio.Event()
        self._engaging: asyncio.Task | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._settle_until = math.inf
        self._stop = asyncio.Event()
        self.ticks = 0
        self.overruns = 0
        self.published = 0
        self.publish_dropped = 0
        self.broker_losses = 0
        self.start_refused = 0
        self.start_error: str | None = None
        self.marks = ReplayMarks(options.mqtt.fleet, options.replay_state)
        """The replay marks of the supervisor's messages (a state file: kept on restart)."""
        self._warn_marks_ahead()
        self._ack_sent = -math.inf
        self.mission_gate = MissionGate(
            options.vehicle,
            read_source(scenario.source) if text is None else text,
            options.mission_keys,
            options.supervisor_keys,
            self.marks,
        )
        """The check of the supervisor's mission messages against ``text``, the mission
        this agent flies (None: the file ``scenario.source``)."""
        self.switch_gate = SwitchGate(self.mission_gate, options.supervisor_keys)
        self.in_force = InForceGate(
            options.vehicle, options.supervisor_keys, options.in_force_max_age
        )
        """The supervisor's attestations of the mission time in force (with keys)."""
        self._offers: dict[str, dict] = {}
        """The newest retained mission time 0 that passed its checks, by kind (``mission``,
        ``start``): waiting for its attestation, or kept in case the one flown is
        superseded."""
        self.flown: list[Flown] = []
        """The missions flown on the time base, oldest first (each until the next one's
        mission time 0): the retained one taken, then one per switch applied."""
        if options.start_at is not None:
            self.flown.append(Flown(self.mission_gate.own_sha, self.tag, options.start_at))
        self.superseded: dict | None = None
        """While the mission flown is superseded (:meth:`_supersede`) and no mission time
        in force is taken yet: what and why (None otherwise)."""
        self.supersessions = 0
        self.start_waiting: str | None = None
        """Why a retained mission time 0 is not taken yet (None: not waiting for one)."""
        self.validation_s: float | None = None
        """Seconds (of its clock) the last mission validation took: at start (set by the
        CLI) or a switch's; the supervisor sizes its ack window from these."""
        """Who sent a switch or cancel, and when (signature, freshness, replay)."""
        self.pending: _PendingSwitch | None = None
        """A switch acknowledged, to apply at its mission time unless cancelled."""
        self.switches: list[dict] = []
        """Switches applied: the mission time of the old mission and the mission flown."""
        self.switches_cancelled = 0
        self._cancelled: dict[str, None] = {}
        """Ids of the switches cancelled (the newest 64)."""
        self._answering: set[asyncio.Task] = set()

    # -- own vehicle ------------------------------------------------------------------
    def _on_sample(self, i: int, t: float, state: np.ndarray) -> None:
        now = self.clock.now()
        self.health.arrived(0, now)
        # the link mapped the vehicle's time through its TIMESYNC offset: map it again
        # through the steady, causal one (gcs.agent.stamps)
        est = self.links.links[0].timesync.offset
        mapped = self.own_clock.map(t + est, est, now)
        self._own_shift = mapped - t
        t = mapped
        if not self.tracks.add(0, t, state) or t <= self._own_last:
            return
        self._own_last = t
        holding = self._hold_since is not None or self.superseded is not None
        msg = AgentState(
            self.opt.vehicle,
            self.tag,
            self._seq,
            self.timebase.to_wire(t),
            state,
            flying=self.tick.t0 is not None and not holding,
            holding=holding,
        )
        self._seq += 1
        if self._outbox is not None:
            self.publish_dropped += 1  # not yet sent: the newer state replaces it
        self._outbox = encode(msg)
        self._out_event.set()

    def _on_reset(self, i: int, keep_until: float) -> None:
        keep_until += self._own_shift  # the link's time line onto the agent's stamps
        self.own_clock.reset()
        self.tracks.drop_after(0, keep_until)
        self._own_last = min(self._own_last, keep_until)

    async def _receive(self, inbox: Inbox) -> None:
        await inbox.pump(self.links.dispatch)

    # -- broker -------------------------------------------------------------------------
    async def _broker(self) -> None:
        s = self.opt.mqtt
        backoff = 0.5
        status = status_topic(s.fleet, self.opt.vehicle)
        while True:
            will = aiomqtt.Will(status, json.dumps({"status": "offline"}), qos=1, retain=True)
            ident = f"agent-{s.fleet}-{self.opt.vehicle}-{os.getpid()}"
            try:
                async with s.client(ident, will=will, keepalive=2, timeout=2.0) as client:
                    await self.table.subscribe_all(client)
                    if self.opt.start_at is None:  # also in flight: a mission superseded
                        await client.subscribe(start_topic(s.fleet), qos=1)
                        await client.subscribe(mission_topic(s.fleet), qos=1)
                        if self.in_force.required:
                            await client.subscribe(in_force_topic(s.fleet), qos=1)
                    await client.subscribe(switch_topic(s.fleet), qos=1)
                    self.broker_up = True
                    backoff = 0.5
                    log.info("agent %d: broker %s:%d up", self.opt.vehicle, s.host, s.port)
                    # (ends for sure: a publish can swallow the group's one cancellation)
                    async with EndingTaskGroup() as tg:
                        tg.create_task(self._publish(client))
                        tg.create_task(self._status(client, status))
                        tg.create_task(self.table.keep_subscribed(client))
                        await self._listen(client)
            except* (aiomqtt.MqttError, OSError) as group:
                err = group.exceptions[0]
                if self.broker_up:
                    self.broker_losses += 1
                    log.warning("agent %d: broker lost (%s)", self.opt.vehicle, err)
            self.broker_up = False
            await asyncio.sleep(backoff * (0.5 + random.random()))
            backoff = min(2 * backoff, 5.0)

    async def _listen(self, client: aiomqtt.Client) -> None:
        start = start_topic(self.opt.mqtt.fleet)
        mission = mission_topic(self.opt.mqtt.fleet)
        switch = switch_topic(self.opt.mqtt.fleet)
        in_force = in_force_topic(self.opt.mqtt.fleet)
        async for message in client.messages:
            topic = str(message.topic)
            payload = message.payload
            if not isinstance(payload, bytes | bytearray):
                payload = b""
            if topic == start:
                self._start_message(bytes(payload))
                continue
            if topic == mission:
                self._mission_message(bytes(payload))
                continue
            if topic == in_force:
                self._in_force_message(bytes(payload))
                continue
            if topic == switch:
                # parsed off the listener: the neighbours' states keep flowing meanwhile
                task = asyncio.create_task(self._answer_switch(client, bytes(payload)))
                self._answering.add(task)
                task.add_done_callback(self._answering.discard)
                continue
            now = self.clock.now()
            self.table.receive(topic, payload, now, self.timebase.to_wire(now))
        raise aiomqtt.MqttError("the message stream ended")

    def _start_message(self, payload: bytes) -> None:
        """The retained start message: ``{"t0_unix": S, "mission_tag": "xxxxxxxx"}`` (with
        ``--supervisor-keys``: signed, :func:`gcs.agent.mission_msg.check_start`)."""
        if not payload:
            return  # a cleared retained message
        try:
            t0 = check_start(payload, self.tag, self.opt.supervisor_keys, self.marks)
        except MissionRefusedError as err:
            self.start_refused += 1
            self.start_error = f"{err.kind}: {err}"
            log.warning("agent %d: refused a start message (%s)", self.opt.vehicle, err)
            return
        self._offer("start", {"t0_unix": t0, "tag": self.tag, "what": "start message"})

    def _mission_message(self, payload: bytes) -> None:
        """The supervisor's retained mission message: applied only if it is the mission
        this agent flies (:class:`gcs.agent.mission_msg.MissionGate`); an empty payload
        is a cleared retained message."""
        if not payload:
            return
        try:
            msg = self.mission_gate.check(payload)
        except MissionRefusedError:
            return
        what = f"the supervisor's mission {msg.name}"
        self._offer("mission", {"t0_unix": msg.t0_unix, "sha256": msg.sha256, "what": what})

    def _in_force_message(self, payload: bytes) -> None:
        """The supervisor's retained attestation of the mission time in force
        (:mod:`gcs.agent.in_force`): it may let a retained message wait no longer, or say
        that the mission flown is superseded."""
        if not payload or not self.in_force.required:
            return  # cleared, or nothing to check it with (not subscribed then)
        before = self.in_force.newest
        try:
            att = self.in_force.check(payload)
        except MissionRefusedError:
            return
        if self.start_local is None:
            for offer in list(self._offers.values()):
                self._offer(None, offer)
            return
        p = self.pending
        nxt = None
        if p is not None and self.flown:
            nxt = Flown(p.msg.sha256, p.msg.tag, self.flown[-1].t0_unix + p.msg.apply_at_s)
        now = self.timebase.to_wire(self.clock.now())
        why = self.in_force.supersedes(att, before, now, self.flown, nxt)
        if why is not None:
            self._supersede(att, why)

    def _supersede(self, att: InForce, why: str) -> None:
        """The mission flown is no longer in force (``att`` says another is): drop its
        mission time and any switch pending, command the autopilot's HOLD (no setpoints
        are sent meanwhile) unless the mission time in force is taken at once, and take
        it as an agent new to the flight does: from a retained mission or start message
        it attests, after OFFBOARD and ``settle_time`` again."""
        now = self.clock.now()
        tau = self.tick.mission_time(now)
        log.error(
            "agent %d: %s superseded: %s; holding, taking the mission time in force",
            self.opt.vehicle,
            self.fleet_scenario.name,
            why,
        )
        self.supersessions += 1
        self.superseded = {
            "why": why,
            "t_unix": self.timebase.to_wire(now),
            "mission_time_s": tau,
            "in_force": {"sha256": att.sha256, "t0_unix": att.t0_unix, "sent_unix": att.sent_unix},
        }
        self.events.append({"t": tau, "event": "superseded", "why": why})
        if self.pending is not None:
            self.pending = None
            self.mission_gate.next_sha = None
            self.table.drop_next()
        self.start_local = None
        self.tick.t0 = None  # no mission time: the control loop waits, as before a start
        self._settle_until = math.inf
        self._hold_since = None
        self.hold_reason = None
        self._hold_commanded = False
        self.flown = []
        for offer in list(self._offers.values()):
            self._offer(None, offer)
        if self.start_local is None and self._tg is not None:
            self.tick.engaged[0] = False  # out of OFFBOARD: engaged anew before the takeover
            self._tg.create_task(self.links.hold_all(), name="hold")

    def _offer(self, kind: str | None, offer: dict) -> None:
        """A retained mission time 0 that passed its checks (kept by ``kind``): taken if
        none is yet and (with ``supervisor_keys``) the supervisor attests it in force now,
        else held until an attestation comes, and why said (``start_waiting``, logged
        once per reason)."""
        if kind is not None:
            self._offers[kind] = offer
        if self.start_local is not None:
            return
        t0 = offer["t0_unix"]
        now = self.timebase.to_wire(self.clock.now())
        why = self.in_force.why_not(now, t0, sha256=offer.get("sha256"), tag=offer.get("tag"))
        if why is not None:
            if why != self.start_waiting:
                log.warning("agent %d: %s not taken: %s", self.opt.vehicle, offer["what"], why)
            self.start_waiting = why
            return
        self.start_waiting = None
        self.start_local = self.timebase.to_local(t0)
        self.flown = [Flown(offer.get("sha256"), self.tag, t0)]
        self.superseded = None
        log.info("agent %d: %s, mission time 0 at %.3f", self.opt.vehicle, offer["what"], t0)

    async def _answer_switch(self, client: aiomqtt.Client, payload: bytes) -> None:
        ack = await self.switch_message(payload)
        if ack is not None:
            topic = switch_ack_topic(self.opt.mqtt.fleet, self.opt.vehicle)
            with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
                async with asyncio.timeout(2.0):
                    await client.publish(topic, ack, qos=1)

    async def switch_message(self, payload: bytes) -> bytes | None:
        """A switch or cancel from the supervisor; the ack to publish (None: nothing to
        answer: a cancel, or a message too malformed to name its switch)."""
        try:
            msg = self.switch_gate.check(payload, self.timebase.to_wire(self.clock.now()))
        except MissionRefusedError:
            return None  # counted and logged; not answered: it may not be the supervisor's
        if isinstance(msg, CancelMessage):
            self._cancelled[msg.switch_id] = None  # also one still being checked
            while len(self._cancelled) > 64:
                del self._cancelled[next(iter(self._cancelled))]
            p = self.pending
            if p is not None and p.msg.switch_id == msg.switch_id:
                self.pending = None
                self.mission_gate.next_sha = None
                self.table.drop_next()
                self.switches_cancelled += 1
                log.warning(
                    "agent %d: switch %s to %s cancelled by the supervisor",
                    self.opt.vehicle,
                    msg.switch_id,
                    p.msg.name,
                )
            return None
        try:
            check_switch(self.mission_gate, msg)
            began = self.clock.now()
            try:
                pending = await asyncio.to_thread(self._prepare, msg)
            finally:
                self.validation_s = self.clock.now() - began
        except MissionRefusedError as err:
            return self._ack(msg.switch_id, f"{err.kind}: {err}")
        err = None
        if msg.switch_id not in self._cancelled and (
            pending.local.in_neighbours != self.local.in_neighbours
        ):
            # subscribed to the new in-neighbours, their states coming, before the ack
            self.table.prepare(pending.local.in_neighbours, msg.tag)
            err = await self._neighbours_ready(msg)
        start = self.start_local
        tau = None if start is None else self.clock.now() - start
        if err is None and tau is not None and tau > msg.ack_by_s:
            # the supervisor has cancelled it, or will: taking it could split the fleet
            err = (
                f"late: ready at mission time {tau:.3f} s, after the ack deadline "
                f"{msg.ack_by_s:.3f} s"
            )
        if msg.switch_id in self._cancelled or err is not None:
            self.table.drop_next()
            if msg.switch_id in self._cancelled:
                return None  # cancelled while it was checked: decided already
            log.error("agent %d: refused switch %s (%s)", self.opt.vehicle, msg.switch_id, err)
            return self._ack(msg.switch_id, err)
        self.pending = pending
        self.mission_gate.next_sha = msg.sha256
        log.info(
            "agent %d: switch %s to %s at mission time %.3f s acknowledged",
            self.opt.vehicle,
            msg.switch_id,
            msg.name,
            msg.apply_at_s,
        )
        return self._ack(msg.switch_id, None)

    def _ack(self, switch_id: str, error: str | None) -> bytes:
        """The ack, signed with ``agent_key`` if given (its ``sent_unix`` after the last)."""
        if self.opt.agent_key is None:
            return encode_ack(switch_id, self.opt.vehicle, error)
        now = self.timebase.to_wire(self.clock.now())
        self._ack_sent = max(now, self._ack_sent + 1e-6)
        return encode_ack(switch_id, self.opt.vehicle, error, self.opt.agent_key, self._ack_sent)

    def _warn_marks_ahead(self) -> None:
        """A replay mark ahead of this clock (another time base, e.g. ``--speed``) refuses
        the supervisor's messages until the clock passes it: say so."""
        now = self.timebase.to_wire(self.clock.now())
        for stream, mark in self.marks.marks.items():
            if mark > now + SWITCH_MAX_AHEAD:
                log.warning(
                    "agent %d: replay state %s: the %s mark is %.1f s ahead of this clock: "
                    "older messages are refused until then (remove the file if the time "
                    "base changed)",
                    self.opt.vehicle,
                    self.opt.replay_state,
                    stream,
                    mark - now,
                )

    async def _neighbours_ready(self, msg: SwitchMessage) -> str | None:
        """Wait for the new in-neighbours of a switch (subscribed, a state from each or
        declared stale) until its ack deadline; None when ready, else why not."""
        start = self.start_local
        deadline = math.inf if start is None else start + msg.ack_by_s
        return await self.table.ready(
            self.clock, deadline, lambda: msg.switch_id in self._cancelled
        )

    def _prepare(self, msg: SwitchMessage) -> _PendingSwitch:
        """Parse and check the switch's mission (signature and hashes were checked):
        ``invalid`` (it does not compile), ``fleet`` (it does not fit the flight)."""
        from fcbase.errors import MissionError
        from gcs.mission.compile import load_mission_text

        try:
            sc = load_mission_text(msg.text, f"switch {msg.switch_id}")
        except MissionError as err:
            raise MissionRefusedError("invalid", "; ".join(err.issues[:3])) from None
        try:
            check_fits(self.fleet_scenario, sc)
        except ConfigError as err:
            raise MissionRefusedError("fleet", str(err)) from None
        ref = switched_reference(self.tick.reference, msg.apply_at_s, sc)
        return _PendingSwitch(msg, sc, neighbourhood(sc, self.opt.vehicle), ref)

    def switch_due(self, t: float) -> bool:
        """Apply the pending switch if the tick at step time ``t`` is at or after its
        mission time (the first such tick does); whether it did."""
        p, start = self.pending, self.start_local
        if p is None or start is None or t - start < p.msg.apply_at_s - 1e-9:
            return False
        self._apply_switch(t)
        return True

    def _apply_switch(self, t: float) -> None:
        """The tick at step time ``t`` is the first at or after the pending switch's
        mission time: fly its mission from there (the service's retarget), with mission
        time 0 at the switch time every agent shares."""
        p, self.pending = self.pending, None
        assert p is not None and self.start_local is not None
        at = self.start_local + p.msg.apply_at_s
        old = self.fleet_scenario.name
        tau_old = t - self.start_local
        if p.local.in_neighbours != self.local.in_neighbours:
            # other in-neighbours: the rows laid out anew (subscribed since the ack; if
            # that set went, e.g. replaced by a later switch that failed, from now on)
            nx = self.table.next
            if nx is None or nx.ids != p.local.in_neighbours:
                self.table.prepare(p.local.in_neighbours, p.msg.tag)
            self.tracks, self.health, rows = self.table.regroup()
            self.tick = regroup_tick(self.tick, p.local.scenario, self.tracks, rows)
            self.m = p.local.scenario.n
        self.tick.retarget(p.local.scenario, t, p.reference, tau0=t - at)
        self.start_local = at
        self.local = p.local
        self.fleet_scenario = p.scenario
        self.tag = p.msg.tag
        self.table.tags = (*self.table.tags[-1:], self.tag)
        self.mission_gate.own_sha = body_sha256(p.msg.text)
        self.mission_gate.next_sha = None
        self._offers.clear()  # of the old mission: never to be taken again
        if self.flown:
            t0 = self.flown[-1].t0_unix + p.msg.apply_at_s  # as the supervisor's
            self.flown = [*self.flown[-7:], Flown(p.msg.sha256, p.msg.tag, t0)]
        self.switches.append(
            {"t": tau_old, "mission": p.scenario.name, "switch_id": p.msg.switch_id}
        )
        log.info(
            "agent %d: switched from %s to %s at mission time %.3f s (tick %.3f s late)",
            self.opt.vehicle,
            old,
            p.scenario.name,
            p.msg.apply_at_s,
            t - at,
        )

    async def _publish(self, client: aiomqtt.Client) -> None:
        topic = state_topic(self.opt.mqtt.fleet, self.opt.vehicle)
        while True:
            await self._out_event.wait()
            self._out_event.clear()
            data, self._outbox = self._outbox, None
            if data is not None:
                await client.publish(topic, data, qos=0)
                self.published += 1

    async def _status(self, client: aiomqtt.Client, topic: str) -> None:
        while True:
            await client.publish(topic, json.dumps(self.status()), qos=0, retain=True)
            await self.clock.sleep(self.opt.status_every)

    def status(self) -> dict:
        """The agent's status (the retained ``.../status`` payload, docs/agents.md)."""
        now = self.clock.now()
        alive = self.health.peek(now)
        tau = self.tick.mission_time(now)
        return {
            "status": "online",
            "vehicle": self.opt.vehicle,
            "mission": self.fleet_scenario.name,
            "mission_tag": f"{self.tag:08x}",
            "mode": "holding" if self.superseded is not None else self.mode,
            "hold_reason": "superseded" if self.superseded is not None else self.hold_reason,
            "mission_time_s": tau,
            "t_unix": self.timebase.to_wire(now),
            "engaged": bool(self.tick.engaged[0]),
            "neighbours_alive": self.table.live(alive),
            "edges": self.table.delays(),
            "rejected": self.table.rejected_totals(),
            "own_rejected": self.links.rejected_totals(),
            "own_clock": {**self.own_clock.as_dict(), "timesync_offset_s": self._timesync()},
            "ticks": self.ticks,
            "overruns": self.overruns,
            "published": self.published,
            "publish_dropped": self.publish_dropped,
            "broker_losses": self.broker_losses,
            "mission_refused": dict(self.mission_gate.refused),
            "start_refused": self.start_refused,
            "start_error": self.start_error,
            "start_waiting": self.start_waiting,
            "in_force_refused": dict(self.in_force.refused),
            "superseded": self.superseded,
            "supersessions": self.supersessions,
            "validation_s": self.validation_s,
            "mission_error": self.mission_gate.last_error,
            "switch_pending": None if self.pending is None else self.pending.msg.switch_id,
            "switches": list(self.switches),
            "switches_cancelled": self.switches_cancelled,
            "guarded": dict(zip(GUARD_KINDS, self.tick.guard.counts[0].tolist(), strict=True)),
        }

    def _timesync(self) -> float | None:
        ts = self.links.links[0].timesync if self.links.links else None
        return ts.offset if ts is not None and ts.ready else None

    # -- control ------------------------------------------------------------------------
    def _send(self, t: float, refs: np.ndarray, engage: bool = True) -> None:
        if self.superseded is not None:
            return  # the autopilot holds (_supersede) until the mission time in force
        home = self.links.home_up()
        hu = np.full(self.m, np.nan)
        hu[0] = home[0]
        send = np.zeros(self.m, dtype=bool)
        send[0] = bool(np.isfinite(home[0]))
        out, ok = self.tick.guarded(t, refs, hu, send)
        if not (send[0] and ok[0]):
            return
        idx = np.array([0])
        climb_rate, vertical = self.tick.wire(out, idx, hu)
        self.links.send_setpoints(t, out[:1], idx, home, vertical, climb_rate)
        offboard = self.links.offboard(0)
        self.tick.engaged[0] = offboard
        busy = self._engaging is not None and not self._engaging.done()
        if engage and not offboard and not busy and self._tg is not None:
            self._engaging = self._tg.create_task(self.links.engage(0), name="engage")

    def _tick(self, t: float) -> None:
        self.switch_due(t)  # first: a switch may lay out the rows anew
        now = self.clock.now()
        alive = self.health.update(now)
        own_ready = bool(self.links.ready(self.health.fresh(now)[:1])[0])
        alive[0] = own_ready
        self.ticks += 1
        if not own_ready:
            self.mode = "waiting"
            return
        tk = self.tick
        if tk.t0 is None:
            tk.observe_lag()
            self._send(t, tk.hold(t))
            self.mode = "engaging"
            if tk.engaged[0] and self._settle_until == math.inf:
                self._settle_until = t + self.opt.settle_time
            start = self.start_local
            if start is not None and t >= max(start, self._settle_until):
                tk.take_over(t, t - start)
                self.own_clock.hold_steady()
                log.info(
                    "agent %d: flying %s from mission time %.2f s (in-neighbours %s)",
                    self.opt.vehicle,
                    self.fleet_scenario.name,
                    t - start,
                    list(self.local.in_neighbours),
                )
            return
        why = None
        if not self.broker_up:
            why = "broker"
        elif self.m > 1 and not alive[1:].any():
            why = "neighbours"
        if why is not None:
            self._hold(t, now, why)
            return
        if self._hold_since is not None:
            log.warning(
                "agent %d: %s back, flying the law again", self.opt.vehicle, self.hold_reason
            )
            self._hold_since = None
            self.hold_reason = None
            self._hold_commanded = False
        self.mode = "flying"
        self._send(t, tk.step(t, alive))

    def _hold(self, t: float, now: float, why: str) -> None:
        tk = self.tick
        if self._hold_since is None:
            self._hold_since = now
            self.hold_reason = why
            log.warning(
                "agent %d: %s lost: keeping course, HOLD in %.1f s",
                self.opt.vehicle,
                "all neighbours" if why == "neighbours" else "the broker",
                self.opt.hold_after,
            )
            self.events.append({"t": tk.mission_time(t), "event": "hold", "why": why})
        self.mode = "holding"
        if self._hold_commanded:
            tk.observe_lag()
            tk.hold(t)  # keeps the history of what the vehicle flies going
            return
        tk.observe_lag()
        self._send(t, tk.hold(t), engage=False)
        if now - self._hold_since >= self.opt.hold_after and self._tg is not None:
            self._hold_commanded = True
            log.warning("agent %d: commanding HOLD", self.opt.vehicle)
            self._tg.create_task(self.links.hold_all(), name="hold")

    async def _control(self) -> None:
        self.gc.start()  # after the kernel warm-up (run()): its garbage is frozen with it
        try:
            await self._control_loop()
        finally:
            self.gc.stop()

    async def _control_loop(self) -> None:
        dt = self.local.scenario.dt
        opt = self.opt
        deadline = self.clock.now() + opt.connect_timeout
        t = math.ceil(self.clock.now() / dt) * dt
        while True:
            await self.clock.sleep_until(t + opt.tick_offset * dt)
            now = self.clock.now()
            late = int((now - t) / dt - opt.tick_offset)
            if late >= 1:  # fell behind: skip to the newest step, counted
                self.overruns += late
                t += late * dt
            if self.tick.t0 is None and now > deadline and self.mode in ("waiting", "connecting"):
                raise LinkTimeoutError(
                    f"vehicle {opt.vehicle} not ready after {opt.connect_timeout} s"
                )
            self._tick(t)
            self.gc.between_ticks()  # the tick's setpoint is out: the pass it would have had
            tau = self.tick.mission_time(t)
            sc = self.local.scenario  # a switch in flight changes it
            duration = sc.duration if opt.duration is None else opt.duration
            if tau is not None and tau > duration + 1e-9:
                log.info("agent %d: mission time %.1f s flown", opt.vehicle, tau)
                return
            if self._stop.is_set():
                return
            t += dt

    def _new_tick(self, sc, tracks: TrackStore, events: list, reference) -> AgentTick:
        """The law of neighbourhood ``sc`` over ``tracks`` with this agent's options (the
        flight's tick, and the warm-up's throwaway one: the same law, so the same
        kernels)."""
        opt = self.opt
        return AgentTick(
            sc,
            tracks,
            events,
            reference,
            mode=opt.mode,
            projection=opt.projection,
            inject_delays=opt.inject_delays,
            lost_after=opt.lost_after,
            rejoin_after=opt.rejoin_after,
            slip_steps=max(1, round(opt.timing_slip / sc.dt)),
            kernels=self.kernels,
        )

    def warm_kernels(self) -> None:
        """Before the link opens: a few control steps of the neighbourhood on a throwaway
        tick (every vehicle flying straight from the mission's initial state), so that the
        compiled kernels of a numba backend are loaded now (0.3 s of CPU from numba's
        cache), not in the first ticks of the flight, where the load held the control
        loop for tens of ticks. Nothing of it is kept; numpy backends need no warm-up.
        The service does the same (``FormationService.warm_kernels``)."""
        if self.kernels.jit is None:
            return
        w0 = self.clock.now()
        log.info("agent %d: %s", self.opt.vehicle, KERNELS_LOADING)
        sc = self.local.scenario
        n, dt = sc.n, sc.dt
        tracks = TrackStore(n)
        tick = self._new_tick(sc, tracks, [], self.tick.reference)
        rows = np.arange(n)
        alive = np.ones(n, dtype=bool)
        state = np.asarray(sc.initial_state, dtype=float).copy()
        t = 0.0
        try:
            for _ in range(3):
                tracks.add_many(rows, np.full(n, t), state)
                state[:, :3] += state[:, 3:] * dt
                t += dt
            tick.engaged[:] = True
            tick.hold(t)
            tick.take_over(t, 0.0)
            for _ in range(3):
                t += dt
                tracks.add_many(rows, np.full(n, t - dt), tick.predict(t - dt))
                refs = tick.step(t, alive)
                tick.guarded(t, refs, np.zeros(n), alive)
            tick.ctl.warm_kernels()  # what a step reaches only on some ticks (the back-off)
        except Exception as err:  # a warm-up only: the flight does not depend on it
            log.warning("control kernels not warmed up (%s); the first tick loads them", err)
            return
        log.info(
            "agent %d: control kernels (%s) loaded in %.2f s",
            self.opt.vehicle,
            self.kernels.name,
            self.clock.now() - w0,
        )

    def request_stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        """Connect, fly until the mission's end (or :meth:`request_stop`), command HOLD."""
        if self.opt.tick_offset < 0 or self.opt.tick_offset >= 1:
            raise ConfigError("tick_offset must be in [0, 1)")
        # in a thread: a first run's compile takes minutes, and a stop request (SIGINT,
        # SIGTERM) is answered meanwhile (gcs.service.offloop)
        warmed = await run_unless_stopped(self.warm_kernels, self._stop, "kernel-warm-up")
        if not warmed or self._stop.is_set():
            log.warning("agent %d: stopped during the kernel warm-up", self.opt.vehicle)
            return
        inbox = Inbox(4096)
        try:
            await self.links.open(
                inbox, self.local.scenario.limits, self._on_sample, self._on_reset
            )
            try:
                async with asyncio.TaskGroup() as tg:
                    self._tg = tg
                    hz = 1.0 / self.local.scenario.dt
                    background = [
                        tg.create_task(self._receive(inbox), name="receive"),
                        tg.create_task(self.links.heartbeats(), name="gcs-heartbeat"),
                        tg.create_task(self.links.timesync(), name="timesync"),
                        tg.create_task(
                            self.links.acquire(self.links.links[0], hz, self.opt.link_timeout),
                            name="acquire",
                        ),
                        tg.create_task(self._broker(), name="broker"),
                    ]
                    control = tg.create_task(self._control(), name="control")
                    stop = tg.create_task(self._stop.wait(), name="stop")
                    await asyncio.wait((control, stop), return_when=asyncio.FIRST_COMPLETED)
                    engaging = [] if self._engaging is None else [self._engaging]
                    await end_tasks((control, stop, *background, *engaging))
            finally:
                self._tg = None
                with contextlib.suppress(Exception):
                    await asyncio.shield(self.links.hold_all())
        finally:
            self.links.close()
