"""``gcs serve --agents``: the daemon as supervisor of formation agents.

The agents (:mod:`gcs.agent.agent`) fly; the supervisor never commands a vehicle: it opens
no MAVLink socket at all, only its MQTT sessions (and the live view's HTTP port). It

* takes the mission the agents are to fly: the ``--mission`` file or an operator's upload,
  both through the service's :class:`gcs.service.intake.MissionIntake` (size, signature,
  UTF-8, parsing, checks and compiling in the time-bounded validation worker), over the
  service's own MQTT control plane (:class:`gcs.service.mqtt.MqttBridge`: uploads and
  acks, ``state`` and ``metrics`` topics);
* waits until every agent of the mission reports (its retained status), then publishes
  the mission with mission time 0 at ``start_lead`` seconds from now, retained, on
  ``formation/<fleet>/agents/mission`` (:mod:`gcs.agent.mission_msg`): every agent, also
  one (re)started later, applies it at the same mission time; an agent that flies another
  mission refuses it with a clear error, and the supervisor logs that from its status;
  with ``supervisor_key`` it also attests, signed and retained, every ``in_force_every``
  s and on every change, which mission time is in force (:mod:`gcs.agent.in_force`: an
  agent new to the flight takes a retained one only so, and an agent flying one the
  attestation no longer names holds), and publishes its own message, or attestation,
  again when it hears another on its topic; it attests none between a switch's time and
  its application;
* gathers the agents' published states (checked as an agent checks its neighbours': topic,
  format, id, mission tag, the service's plausibility gate) into the service's
  :class:`gcs.service.recorder.Recorder`: the formation, velocity and altitude error
  series, limit violations between consecutive states, summary.json, details.json (with
  every agent's last status: its measured per-edge delays, refusals, holds) and plots;
* logs every accepted state as a MAVLink LOCAL_POSITION_NED frame (system id = the
  vehicle's, NED in the common frame at the origin, not each vehicle's home) into
  ``flight.tlog``, which ``mavlogdump.py`` and QGroundControl read.

In flight another mission, validated against the flight, is switched to by every agent
at one mission time (:meth:`AgentSupervisor.request_switch`: published with its time,
acknowledged by every agent within a window sized from the measured delays, else
cancelled for all; the upload's ack waits for that, :class:`AgentsIntake`;
docs/agents.md, switching in flight), also one that changes who hears whom (the agents
concerned subscribe to their new in-neighbours before they acknowledge). Every switch,
cancel and retained mission message carries its issue time and, with ``supervisor_key``,
the supervisor's Ed25519 signature (:class:`gcs.agent.mission_msg.SwitchGate` and
``MissionGate`` are the agents' checks); with ``agent_keys`` an ack counts only signed by
its own agent's key, fresh and newer than that agent's last. Stopping
the supervisor (SIGINT/SIGTERM) ends the record and leaves the agents flying: they are
autonomous, and hold on their own when they lose their neighbours or the broker. After a
mission flown to its end, the retained mission message is cleared.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import random
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import aiomqtt
import numpy as np

from fcbase.errors import ConfigError
from fcbase.yamlsource import read_source
from gcs.agent.agent import TimeBase
from gcs.agent.in_force import IN_FORCE_EVERY, InForce, in_force_topic
from gcs.agent.local import fleet_reference, neighbourhood, switched_reference
from gcs.agent.mission_msg import (
    SWITCH_MAX_AGE,
    SWITCH_MAX_AHEAD,
    CancelMessage,
    MissionMessage,
    MissionRefusedError,
    SwitchMessage,
    body_sha256,
    check_sealed,
    decode_ack,
    decode_mission,
    switch_topic,
)
from gcs.agent.mission_msg import mission_topic as agents_mission_topic
from gcs.agent.neighbours import EdgeDelay
from gcs.agent.payload import PayloadError, decode
from gcs.core.result import RunResult
from gcs.core.scenario import Scenario
from gcs.core.tracks import TrackStore
from gcs.service.intake import MissionIntake
from gcs.service.link import LinkHealth
from gcs.service.mqtt import MqttSettings
from gcs.service.plausibility import GateBounds, TelemetryGate
from gcs.service.recorder import Recorder
from gcs.service.status import (
    EdgeDelays,
    FleetKinematics,
    FlightState,
    LinkReport,
    ServiceStatus,
    VehicleHealth,
)
from gcs.service.switching import check_fits
from gcs.service.taskgroup import EndingTaskGroup, end_tasks
from protocol.clock import Clock
from protocol.codec import Encoder
from protocol.messages import LocalPositionNed
from protocol.tlog import TlogWriter

log = logging.getLogger("gcs.supervisor")

MAX_STATUS_BYTES = 64 * 1024
"""Largest agent status taken (one with every refusal kind and 255 edges is ~20 KiB)."""
MAX_AGENT_VALIDATION = 30.0
"""Longest validation time (s) taken from an agent's status (not signed: a forged one
can widen the switch windows only this far)."""


@dataclass(frozen=True)
class SupervisorOptions:
    """How the supervisor runs. Times in seconds of its clock (the agents' time base)."""

    mqtt: MqttSettings
    run_dir: Path | None = None
    duration: float | None = None
    """Mission time to supervise; None: the mission's duration; inf: until stopped."""
    start_lead: float = 3.0
    """Mission time 0 is this long after the mission message is published (every agent
    must hear it before then)."""
    agents_timeout: float = 60.0
    """Publish the mission anyway when not every agent has reported within this long."""
    lost_after: float = 1.0
    rejoin_after: float = 1.0
    metrics_every: float = 0.05
    record_every: float = 0.1
    companions: tuple = ()
    """(name, factory) pairs run as tasks beside it (the live view, :mod:`gcs.web`)."""
    requested_speed: float | None = None
    switch_min_window: float = 1.0
    """Shortest time (s) the agents are given to acknowledge a switch, and again to hear
    a cancel, however fast the broker measured (docs/agents.md, switching in flight)."""
    switch_delay_factor: float = 8.0
    """The window holds this many times the largest mean one-way delay measured from an
    agent's state stamps to the supervisor (a round trip, 4 times over) ..."""
    switch_check_factor: float = 1.0
    """... plus this many times the time the supervisor took to validate the upload (an
    agent compiles the same text before it acknowledges; the supervisor's validation
    worker runs at lowered priority, so it is the slower of the two)."""
    switch_agent_check_factor: float = 2.0
    """... or, if longer, this many times the ``switch_agent_quantile`` of the validation
    times the agents report (``validation_s`` in their statuses: the mission's at start, a
    switch's since), so a loaded host whose agents compile slower than the supervisor
    still acknowledges in time."""
    switch_agent_quantile: float = 0.9
    supervisor_key: object = field(default=None, repr=False)
    """The supervisor's Ed25519 private key (``--supervisor-key FILE``): every switch,
    cancel and retained mission message is signed with it (agents with
    ``--supervisor-keys`` take only those), and a retained mission message found on the
    broker is resumed only if it verifies against it."""
    agent_keys: dict = field(default_factory=dict, repr=False)
    """The agents' raw Ed25519 public keys by vehicle id (``--agent-keys DIR``,
    :func:`gcs.agent.auth.load_agent_keys`): if any, a switch ack is taken only when signed
    by its vehicle's key, fresh and newer than that agent's last (else ignored, counted)."""
    in_force_every: float = IN_FORCE_EVERY
    """With ``supervisor_key``: attest the mission time in force this often (s;
    :mod:`gcs.agent.in_force`), so agents new to the flight take only the one in force."""
    resume: bool = True
    """The broker holds this mission, not yet flown to its end, retained: keep its mission
    time 0 (a restarted supervisor; the agents fly on). Off: always a new start (the demo,
    whose agents are new)."""


@dataclass(frozen=True)
class _Flown:
    """What :meth:`Recorder.metrics` reads of a controller: the leader and the mode."""

    reference: object
    mode: str


@dataclass
class _Switch:
    """A switch published and waiting for the agents' acks (or, once all came, its time)."""

    msg: SwitchMessage
    scenario: Scenario
    text: str
    ack_by: float
    """Supervisor clock time by which every agent must have acknowledged."""
    at: float
    """Supervisor clock time of the switch (the old mission's ``msg.apply_at_s``)."""
    window: float
    """The ack window (s)."""
    acks: dict = field(default_factory=dict)
    outcome: asyncio.Future | None = None


class SwitchCancelledError(ConfigError):
    """A switch the agents did not all acknowledge in time: cancelled for all of them."""


@dataclass
class _Vehicle:
    vehicle: int
    index: int
    gate: TelemetryGate
    delay: EdgeDelay = field(default_factory=EdgeDelay)
    encoder: Encoder | None = None


def _raw_public(key) -> bytes:
    """The raw public key of an Ed25519 private ``key``."""
    from cryptography.hazmat.primitives import serialization

    return key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def neighbour_changes(flying: Scenario, new: Scenario) -> dict[int, tuple[int, ...]]:
    """The vehicles whose in-neighbours (over every topology) differ in ``new``: their
    new in-neighbours (those agents subscribe to them before the switch)."""
    out = {}
    for v in new.vehicle_ids:
        after = neighbourhood(new, v).in_neighbours
        if neighbourhood(flying, v).in_neighbours != after:
            out[v] = after
    return out


class AgentsIntake(MissionIntake):
    """The service's intake (the same checks, in the same validation worker) whose ack of
    a switch in flight waits for the agents: accepted once every agent acknowledged it
    (``effective_at_s``: the switch's flight time), else refused (``agents``) with why."""

    async def handle(self, data, source, *, digest=None, size=None) -> dict:
        before = self.svc.switching
        self.svc.upload_began = self.svc.clock.now()
        try:
            ack = await super().handle(data, source, digest=digest, size=size)
        finally:
            self.svc.upload_began = None
        sw = self.svc.switching
        if not ack["accepted"] or sw is None or sw is before or sw.outcome is None:
            return ack
        try:
            at = await asyncio.shield(sw.outcome)
        except SwitchCancelledError as err:
            self.uploads["accepted"] -= 1
            return self._refuse(ack | {"accepted": False}, "agents", [f"{source}:0: agents: {err}"])
        return ack | {"effective_at_s": at - self.svc.t_first, "switch_id": sw.msg.switch_id}


class AgentSupervisor:
    """Supervises the agents of ``options.mqtt.fleet`` flying ``scenario`` (or the first
    accepted upload, when None). ``run()`` returns the record of the flight."""

    intake_class = AgentsIntake
    """The intake every upload channel uses (MQTT here, HTTP in the live view, which asks
    its service for it): an ack of a switch in flight waits for the agents."""

    def __init__(
        self,
        scenario: Scenario | None,
        options: SupervisorOptions,
        clock: Clock,
        unix=None,
        *,
        text: str | None = None,
    ) -> None:
        """``text``: the mission's text (None: read from the file ``scenario.source``)."""
        self.opt = options
        self.clock = clock
        self.unix = unix if unix is not None else clock.unix  # type: ignore[attr-defined]
        self.timebase = TimeBase(clock, self.unix)
        self.fleet = options.mqtt.fleet
        self._stop = asyncio.Event()
        self._changed = asyncio.Event()
        self.stopped_by: str | None = None
        self.t0: float | None = None
        """Supervisor clock time of mission time 0 (None until published)."""
        self.flown: MissionMessage | None = None
        self.retained: MissionMessage | None = None
        """The mission message the broker held when the supervisor connected."""
        self.agent_status: dict[int, dict] = {}
        self.refused: Counter[str] = Counter()
        self.accepted = 0
        self.early = 0
        """States heard before the mission was published (not recorded, not refusals)."""
        self.mqtt = None
        self._sc: Scenario | None = None
        self._told: set[tuple[str, int]] = set()
        self._t_start = clock.now()
        self._tlog: TlogWriter | None = None
        self._connected = asyncio.Event()
        self._publish = asyncio.Event()
        self._client: aiomqtt.Client | None = None
        self.switching: _Switch | None = None
        """The switch in progress (published, not yet applied or cancelled)."""
        self._switch_wake = asyncio.Event()
        self.switch_log: list[dict] = []
        """Every switch requested: its id, mission, outcome and the windows used."""
        self.t_first: float | None = None
        """Supervisor clock time of the first mission's time 0 (flight time 0)."""
        self.upload_began: float | None = None
        """When the upload being handled came to the intake (its validation time sizes
        the ack window)."""
        self._sent_unix = -math.inf
        """``sent_unix`` of the newest switch message issued (strictly increasing)."""
        self._prev_tag: int | None = None
        """The mission tag flown before the last switch (states still in flight carry it)."""
        self._ack_newest: dict[int, float] = {}
        self._announced: bytes | None = None
        """The retained mission message last published (another one heard: published again)."""
        self._attested = -math.inf
        """``sent_unix`` of the newest in-force attestation (strictly increasing)."""
        self._attestations: collections.deque[bytes] = collections.deque(maxlen=8)
        """The last attestations published: their echoes are not another's."""
        """``sent_unix`` of the newest signed ack taken per agent (with ``agent_keys``)."""
        key = options.supervisor_key
        self._own_keys: tuple[bytes, ...] = () if key is None else (_raw_public(key),)
        if scenario is not None:
            self._set_mission(scenario, read_source(scenario.source) if text is None else text)

    # -- the mission --------------------------------------------------------------------
    def _set_mission(self, sc: Scenario, text: str) -> None:
        self._sc = sc
        self._text = text
        n = sc.n
        self.tracks = TrackStore(n)
        self.health = LinkHealth(n, self.opt.lost_after, self.opt.rejoin_after)
        self.rec = Recorder(sc.limits, sc.dt, n, self.opt.record_every)
        bounds = GateBounds.from_limits(sc.limits)
        self.by_id = {
            v: _Vehicle(v, k, TelemetryGate(bounds), encoder=Encoder(v, 1))
            for k, v in enumerate(sc.vehicle_ids)
        }
        self._ref = _Flown(fleet_reference(sc), sc.mode)
        unkeyed = [v for v in sc.vehicle_ids if v not in self.opt.agent_keys]
        if self.opt.agent_keys and unkeyed:
            log.warning(
                "--agent-keys has no key for agents %s: their acks are not taken, so every "
                "switch of %s will be cancelled",
                unkeyed,
                sc.name,
            )
        self._changed.set()

    @property
    def scenario(self) -> Scenario | None:
        """The mission flown or to fly (None: waiting for an upload)."""
        return self._sc

    def switch_mission(self, sc: Scenario, text: str | None = None) -> float | None:
        """An accepted upload (:class:`gcs.service.intake.MissionIntake`, which validated
        it against the flight): before the mission is published it replaces the one to
        fly; in flight the same mission changes nothing, another is published as a switch
        (:meth:`request_switch`). Returns the flight time at which it takes effect.

        Raises:
            ConfigError: it does not fit the flight, or a switch is in progress.
        """
        text = read_source(sc.source) if text is None else text
        if self.flown is None:
            self._set_mission(sc, text)
            log.info("mission %s to fly: waiting for its agents", sc.name)
            return None
        if body_sha256(text) == self.flown.sha256:
            return self.flight_time()
        sw = self.request_switch(sc, text)
        assert self.t_first is not None
        return sw.at - self.t_first

    def switch_windows(self, check: float = 0.0, regroup: bool = False) -> tuple[float, float]:
        """(ack window, lead) in seconds: the agents have ``ack window`` to acknowledge
        and as long again to hear a cancel; the switch is ``lead`` ahead (both windows and
        two control steps). The window is ``switch_delay_factor`` times the largest mean
        one-way delay measured from the agents' state stamps plus ``switch_check_factor``
        times ``check`` (s, the upload's validation here), at least
        ``switch_min_window``; the check term is the longer of that and
        ``switch_agent_check_factor`` times the agents' own (:meth:`agents_validation`);
        with ``regroup`` (the switch changes some agent's in-neighbours) plus
        ``lost_after``, the longest an agent waits for a new in-neighbour's first state
        before it declares it stale and acknowledges."""
        means = [v.delay.total / v.delay.count for v in self.by_id.values() if v.delay.count]
        one_way = max([0.0, *means])
        checks = max(
            self.opt.switch_check_factor * check,
            self.opt.switch_agent_check_factor * self.agents_validation(),
        )
        window = max(
            self.opt.switch_min_window, self.opt.switch_delay_factor * one_way + checks
        ) + (self.opt.lost_after if regroup else 0.0)
        assert self._sc is not None
        return window, 2 * window + 2 * self._sc.dt

    def agents_validation(self) -> float:
        """The ``switch_agent_quantile`` (an observed value at or above it) of the
        validation times (s) the mission's agents last reported, each finite, >= 0 and at
        most :data:`MAX_AGENT_VALIDATION` (larger: that); 0 if none reported one."""
        got = []
        for vid in self.by_id:
            v = self.agent_status.get(vid, {}).get("validation_s")
            if isinstance(v, int | float) and not isinstance(v, bool) and v >= 0:
                got.append(min(float(v), MAX_AGENT_VALIDATION))  # NaN fails v >= 0
        if not got:
            return 0.0
        return float(np.quantile(got, self.opt.switch_agent_quantile, method="higher"))

    def request_switch(self, sc: Scenario, text: str) -> _Switch:
        """Publish a switch of the agents to ``sc`` (the supervisor's broker task sends
        it); its ``outcome`` resolves once every agent acknowledged (the switch time, in
        flight time) or with :class:`SwitchCancelledError` (cancelled for all).

        A switch that changes an agent's in-neighbours is acknowledged by that agent once
        it is subscribed to the new ones and has a state from each (or declared it stale):
        the ack window holds that wait (:meth:`switch_windows`).

        Raises:
            ConfigError: another fleet or Δt (:func:`gcs.service.switching.check_fits`),
                a switch already in progress, the mission not flying.
        """
        flying = self._sc
        tau = self.mission_time()
        if flying is None or self.flown is None or tau is None:
            raise ConfigError("the agents do not fly yet: a switch needs mission time 0 passed")
        if self.switching is not None:
            raise ConfigError(
                f"switch {self.switching.msg.switch_id} to {self.switching.scenario.name} is in "
                "progress: upload again once it is applied or cancelled"
            )
        check_fits(flying, sc)
        changes = neighbour_changes(flying, sc)
        now = self.clock.now()
        began = self.upload_began
        check = 0.0 if began is None else max(0.0, now - began)
        window, lead = self.switch_windows(check, regroup=bool(changes))
        dt = flying.dt
        apply_at = math.ceil((tau + lead) / dt - 1e-9) * dt
        msg = SwitchMessage(
            f"{random.randrange(1 << 48):012x}",
            sc.name,
            text,
            self.flown.sha256,
            apply_at,
            tau + window,
            self._issue(),
        )
        assert self.t0 is not None
        sw = _Switch(msg, sc, text, self.t0 + msg.ack_by_s, self.t0 + apply_at, window)
        sw.outcome = asyncio.get_running_loop().create_future()
        self.switching = sw
        self.switch_log.append(
            {
                "switch_id": msg.switch_id,
                "mission": sc.name,
                "requested_at_s": tau,
                "apply_at_s": apply_at,
                "ack_window_s": window,
                "validation_s": check,
                "agents_validation_s": self.agents_validation(),
                "lead_s": apply_at - tau,
                "in_neighbours": {str(v): list(c) for v, c in changes.items()},
                "outcome": "pending",
            }
        )
        self._switch_wake.set()
        log.info(
            "switch %s to %s: at mission time %.2f s (in %.2f s), acks within %.2f s%s",
            msg.switch_id,
            sc.name,
            apply_at,
            apply_at - tau,
            window,
            "".join(f"; agent {v} hears {list(c)}" for v, c in changes.items()),
        )
        return sw

    def _switch_ack(self, vid: int, data: bytes) -> str | None:
        sw = self.switching
        try:
            ack = decode_ack(bytes(data))
        except MissionRefusedError as err:
            return self._refuse("switch_ack", vid, str(err))
        if ack["vehicle"] != vid:
            return self._refuse("switch_ack", vid, f"the ack says vehicle {ack['vehicle']}")
        if self.opt.agent_keys:
            kind = self._ack_authentic(vid, bytes(data), ack)
            if kind is not None:
                return kind
        if sw is None or ack["switch_id"] != sw.msg.switch_id:
            return "stale"  # a late ack of a switch already decided
        if vid not in self.by_id:
            return self._refuse("switch_ack", vid, "not a vehicle of the mission")
        sw.acks[vid] = ack
        self._switch_wake.set()
        return None

    def _ack_authentic(self, vid: int, data: bytes, ack: dict) -> str | None:
        """With ``agent_keys``: None if the ack is signed by agent ``vid``'s key, at most
        SWITCH_MAX_AGE old and SWITCH_MAX_AHEAD ahead, newer than its last; else the kind
        of refusal (``ack_unsigned``, ``ack_bad_signature``, ``ack_stale``, ``ack_replay``),
        counted and logged: the ack is ignored, as if it never came."""
        keys = self.opt.agent_keys.get(vid, ())
        if not keys:
            return self._refuse(
                "ack_bad_signature", vid, f"--agent-keys has no {vid}.pub: its acks are not taken"
            )
        try:
            check_sealed(data, keys, f"agent {vid}")
        except MissionRefusedError as err:
            return self._refuse(f"ack_{err.kind}", vid, f"switch ack: {err}")
        sent = float(ack.get("sent_unix", -math.inf))
        age = self.timebase.to_wire(self.clock.now()) - sent
        if not -SWITCH_MAX_AHEAD <= age <= SWITCH_MAX_AGE:
            return self._refuse("ack_stale", vid, f"switch ack sent {age:+.3f} s from now")
        if sent <= self._ack_newest.get(vid, -math.inf):
            return self._refuse(
                "ack_replay", vid, f"switch ack sent {sent:.6f}, not newer than its last"
            )
        self._ack_newest[vid] = sent
        return None

    async def _switcher(self) -> None:
        """Each switch requested: published, its acks awaited until ``ack_by``; all ok:
        applied at its time; else a cancel published and the outcome an error."""
        while True:
            while self.switching is None or self.switching.outcome is None:
                self._switch_wake.clear()
                await self._switch_wake.wait()
            sw = self.switching
            error = await self._gather_acks(sw)
            entry = next(e for e in self.switch_log if e["switch_id"] == sw.msg.switch_id)
            entry["acks"] = {str(k): v["ok"] for k, v in sw.acks.items()}
            if error is not None:
                entry["outcome"] = "cancelled"
                entry["error"] = error
                cancel = CancelMessage(sw.msg.switch_id, self._issue())
                await self._send(cancel.encode(self.opt.supervisor_key))
                log.error("switch %s cancelled for every agent: %s", sw.msg.switch_id, error)
                self.switching = None
                if sw.outcome is not None and not sw.outcome.done():
                    sw.outcome.set_exception(SwitchCancelledError(error))
                continue
            if sw.outcome is not None and not sw.outcome.done():
                sw.outcome.set_result(sw.at)
            await self.clock.sleep_until(sw.at)
            self._apply_switch(sw)
            entry["outcome"] = "applied"

    def _issue(self) -> float:
        """``sent_unix`` of a new switch message: now on the shared time base, after every
        one issued before (agents refuse one not newer than the last they took)."""
        self._sent_unix = max(self.timebase.to_wire(self.clock.now()), self._sent_unix + 1e-6)
        return self._sent_unix

    async def _send(self, data: bytes) -> bool:
        client = self._client
        if client is None:
            return False
        try:
            async with asyncio.timeout(2.0):
                await client.publish(switch_topic(self.fleet), data, qos=1)
        except (aiomqtt.MqttError, OSError, TimeoutError) as err:
            log.warning("switch message not published: %s", err)
            return False
        return True

    async def _gather_acks(self, sw: _Switch) -> str | None:
        """None once every agent acknowledged ``sw`` by ``ack_by``, else why not."""
        assert self._sc is not None
        ids = self._sc.vehicle_ids
        if not await self._send(sw.msg.encode(self.opt.supervisor_key)):
            return "the broker is not connected: the switch was not published"
        while True:
            bad = {v: a["error"] for v, a in sw.acks.items() if not a["ok"]}
            if bad:
                return "; ".join(f"agent {v} refused it: {e}" for v, e in sorted(bad.items()))
            missing = [v for v in ids if v not in sw.acks]
            if not missing:
                return None
            left = sw.ack_by - self.clock.now()
            if left <= 0:
                return (
                    f"agents {missing} did not acknowledge switch {sw.msg.switch_id} within "
                    f"{sw.window:.2f} s: cancelled for every agent, the fleet flies "
                    f"{self._sc.name} on"
                )
            self._switch_wake.clear()
            await self._wake_or(sw.ack_by)

    async def _wake_or(self, t: float) -> None:
        """Until the switch is woken (an ack) or the supervisor's clock reads ``t``."""
        await self._event_or(self._switch_wake, t)

    def _apply_switch(self, sw: _Switch) -> None:
        """At the switch time: the record goes on with the new mission (mission time 0
        there, the leader as every agent switches it), and the retained mission message
        says so (an agent reconnecting hears the mission in force)."""
        assert self.flown is not None and self.t_first is not None and self._sc is not None
        old = self._sc
        ref = switched_reference(self._ref.reference, sw.msg.apply_at_s, sw.scenario)
        self._sc = sw.scenario
        self._text = sw.text
        self._ref = _Flown(ref, sw.scenario.mode)
        self._prev_tag = self.flown.tag
        self.rec.viol.limits = sw.scenario.limits
        self.rec.switches.append({"t": sw.at - self.t_first, "mission": sw.scenario.name})
        self.rec.events.append(
            {"t": sw.at - self.t_first, "event": "mission", "mission": sw.scenario.name}
        )
        self.flown = MissionMessage(
            sw.scenario.name, sw.text, self.flown.t0_unix + sw.msg.apply_at_s, self._issue()
        )
        self.t0 = sw.at
        self.switching = None
        self._publish.set()
        self._changed.set()
        log.info(
            "the agents fly %s from mission time %.2f s of %s on",
            sw.scenario.name,
            sw.msg.apply_at_s,
            old.name,
        )

    def mission_time(self) -> float | None:
        if self.t0 is None or self.clock.now() < self.t0:
            return None
        return self.clock.now() - self.t0

    def flight_time(self) -> float | None:
        if self.t_first is None or self.clock.now() < self.t_first:
            return None
        return self.clock.now() - self.t_first

    def when(self) -> str:
        tau = self.mission_time()
        return "before mission time 0" if tau is None else f"at mission time {tau:.2f} s"

    def request_stop(self, why: str = "stop requested") -> None:
        if self.stopped_by is None:
            self.stopped_by = why
        self._stop.set()

    # -- what the agents send -------------------------------------------------------------
    def _refuse(self, kind: str, who: int, detail: str, count: bool = True) -> str:
        if count:
            self.refused[kind] += 1
        if (kind, who) not in self._told:
            self._told.add((kind, who))
            log.warning("refused a message from agent %s (%s): %s", who, kind, detail)
        return kind

    def receive(self, topic: str, data: bytes, now: float) -> str | None:
        """One message of an agent's topic at ``now`` (supervisor clock): a state, a
        status or the retained mission; None when taken, else the refusal kind."""
        parts = topic.split("/")
        if len(parts) == 4 and topic == agents_mission_topic(self.fleet):
            return self._retained_mission(data)
        if len(parts) == 4 and topic == in_force_topic(self.fleet):
            if self.flown is not None and data not in self._attestations:
                # an old attestation retained again (or cleared): attest anew at once, so
                # an agent it gave the old mission time holds within a round trip
                self._publish.set()
            return None
        vid = int(parts[3]) if len(parts) == 5 and parts[3].isdigit() else -1
        if (
            len(parts) != 5
            or parts[:3] != ["formation", self.fleet, "agents"]
            or parts[4] not in ("state", "status", "switch_ack")
        ):
            return self._refuse("topic", vid, f"not an agent's topic: {topic!r}")
        if parts[4] == "status":
            return self._status(vid, data)
        if parts[4] == "switch_ack":
            return self._switch_ack(vid, data)
        return self._state(vid, data, now)

    def _state(self, vid: int, data: bytes, now: float) -> str | None:
        v = self.by_id.get(vid) if self._sc is not None else None
        if v is None:
            return self._refuse("topic", vid, "not a vehicle of the mission")
        try:
            msg = decode(bytes(data))
            if msg.vehicle != vid:
                raise PayloadError("vehicle", f"payload says vehicle {msg.vehicle}")
            if self.flown is not None and msg.mission not in (self.flown.tag, self._prev_tag):
                raise PayloadError("mission", f"mission tag {msg.mission:08x}")
        except PayloadError as err:
            return self._refuse(err.kind, vid, str(err))
        if self.flown is None:  # engaging agents publish before the mission is given
            self.early += 1
            return "early"
        t = self.timebase.to_local(msg.stamp)
        kind = v.gate.check(t, msg.state, now)
        if kind is not None:
            return self._refuse(kind, vid, f"stamp {msg.stamp:.3f}", False)
        if self.tracks.add(v.index, t, msg.state):
            v.delay.add(self.timebase.to_wire(now) - msg.stamp)
            self.rec.stats[v.index].arrived(t, now)
            self.rec.sample(v.index, t, msg.state, self.t0)
            self._log_state(v, t, msg.stamp, msg.state)
        self.health.arrived(v.index, now)
        self.accepted += 1
        return None

    def _status(self, vid: int, data: bytes) -> str | None:
        if not data:  # a cleared retained status
            self.agent_status.pop(vid, None)
            return None
        if len(data) > MAX_STATUS_BYTES:
            return self._refuse("status", vid, f"{len(data)} bytes")
        try:
            st = json.loads(bytes(data).decode())
        except (UnicodeDecodeError, ValueError):
            return self._refuse("status", vid, "not JSON")
        if not isinstance(st, dict):
            return self._refuse("status", vid, "not a JSON object")
        before = self.agent_status.get(vid, {}).get("mission_error")
        self.agent_status[vid] = st
        err = st.get("mission_error")
        if err and err != before:
            log.error("agent %d refused the mission: %s", vid, err)
        self._changed.set()
        return None

    def _retained_mission(self, data: bytes) -> str | None:
        if self.flown is not None and self._announced is not None and data != self._announced:
            # not what it published (an old one retained again, or cleared): again
            self._publish.set()
        if not data:
            return None
        try:
            msg = decode_mission(bytes(data))
            # with a key: only its own message may set the mission time it resumes
            check_sealed(bytes(data), self._own_keys, "this supervisor")
            self.retained = msg
        except MissionRefusedError as err:
            return self._refuse(err.kind, 0, f"the retained mission message: {err}")
        self._changed.set()
        return None

    def _log_state(self, v: _Vehicle, t: float, stamp: float, state: np.ndarray) -> None:
        """One accepted state into flight.tlog: LOCAL_POSITION_NED of the common frame."""
        if self._tlog is None or v.encoder is None:
            return
        x, y, z, vx, vy, vz = (float(a) for a in state)
        boot_ms = int(max(0.0, t - self._t_start) * 1000) & 0xFFFFFFFF
        frame = v.encoder.encode(
            LocalPositionNed(time_boot_ms=boot_ms, x=y, y=x, z=-z, vx=vy, vy=vx, vz=-vz)
        )
        self._tlog.write_frame(frame, stamp)

    # -- the faces the MQTT bridge and the live view read ---------------------------------
    def kinematics(self) -> FleetKinematics:
        """Every agent's newest reported state now (:meth:`FormationService.kinematics`);
        no vehicles before there is a mission."""
        sc = self._sc
        if sc is None:
            return FleetKinematics.of(self.clock.now(), (), np.zeros(0), np.zeros((0, 6)))
        return FleetKinematics.of(
            self.clock.now(), sc.vehicle_ids, self.tracks.latest_time, self.tracks.latest_state()
        )

    def link_report(self) -> LinkReport:
        """What the metrics message reads (:meth:`FormationService.link_report`): the
        agents' link ages and refused telemetry; no loss, reboots or edges are known here."""
        now = self.clock.now()
        sc = self._sc
        ids = () if sc is None else sc.vehicle_ids
        n = len(ids)
        times = np.zeros(0) if sc is None else np.asarray(self.tracks.latest_time, dtype=float)
        return LinkReport(
            metrics=None if sc is None else self.rec.latest(),
            topology=None,
            sysid=np.asarray(ids, dtype=np.int64),
            link_age_s=now - times,
            loss_fraction=np.zeros(n),
            rejected=np.array(
                [sum(self.by_id[vid].gate.counts.values()) for vid in ids], dtype=np.int64
            ),
            reboots=np.zeros(n, dtype=np.int64),
            edges=EdgeDelays((), (), ()),
            telemetry_rejected=tuple(self.rejected_totals().items()),
            setpoints_guarded=0,
        )

    def flight_state(self) -> FlightState:
        """What the retained state message reads (:meth:`FormationService.flight_state`)."""
        now = self.clock.now()
        sc = self._sc
        tau = self.mission_time()
        if sc is None:
            return FlightState(
                "", tau is not None, tau, None, None, np.zeros(0, np.int64), np.zeros(0, bool)
            )
        return FlightState(
            mission=sc.name,
            flying=tau is not None,
            mission_time_s=tau,
            phase_index=sc.phases.index(sc.phase_at(tau)) if tau is not None else None,
            topology=None,
            sysid=np.asarray(sc.vehicle_ids, dtype=np.int64),
            alive=np.asarray(self.health.peek(now), dtype=bool),
        )

    def status(self) -> ServiceStatus:
        now = self.clock.now()
        sc = self._sc
        tau = self.mission_time()
        vehicles = []
        if sc is not None:
            alive = self.health.peek(now)
            times = self.tracks.latest_time
            latest = self.tracks.latest_state()
            for i, vid in enumerate(sc.vehicle_ids):
                heard = math.isfinite(times[i])
                x = latest[i] if heard else None
                st = self.agent_status.get(vid, {})
                vehicles.append(
                    VehicleHealth(
                        sysid=vid,
                        alive=bool(alive[i]),
                        sample_time_s=float(times[i]),
                        position_m=tuple(float(a) for a in x[:3]) if heard else None,
                        velocity_mps=tuple(float(a) for a in x[3:]) if heard else None,
                        link_age_s=float(now - times[i]),
                        loss_fraction=0.0,
                        rejected=sum(self.by_id[vid].gate.counts.values()),
                        reboots=0,
                        mode=st.get("mode") if isinstance(st.get("mode"), str) else None,
                    )
                )
        leader, targets = None, ()
        if sc is not None and tau is not None:
            xi0 = self._ref.reference.leader(np.array([tau]))[0]
            leader = (float(xi0[0]), float(xi0[1]), float(xi0[2]))
            targets = tuple(map(tuple, (xi0 + sc.formations[sc.phase_at(tau).formation]).tolist()))
        return ServiceStatus(
            leader_m=leader,
            targets_m=targets,
            now_s=now,
            mission="" if sc is None else sc.name,
            flying=tau is not None,
            mission_time_s=tau,
            phase_index=sc.phases.index(sc.phase_at(tau)) if sc and tau is not None else None,
            topology=None,
            vehicles=tuple(vehicles),
            metrics=None if sc is None else self.rec.latest(),
            edges=(),
            telemetry_rejected=tuple(self.rejected_totals().items()),
            setpoints_guarded=0,
            control_ticks=0,
            skipped_ticks=0,
            stopped_by=self.stopped_by,
            events=tuple(self.rec.events[-16:]) if sc is not None else (),
            events_total=len(self.rec.events) if sc is not None else 0,
        )

    async def operator_hold(self) -> None:
        """The live view's HOLD: not the supervisor's to give (it commands no vehicle)."""
        log.warning("operator HOLD refused: the agents fly on their own (stop them to hold)")

    def operator_resume(self) -> None:
        pass

    def rejected_totals(self) -> dict[str, int]:
        out = dict(self.refused)
        for v in getattr(self, "by_id", {}).values():
            for k, c in v.gate.counts.items():
                out[k] = out.get(k, 0) + c
        return out

    # -- tasks ----------------------------------------------------------------------------
    async def _broker(self) -> None:
        """The supervisor's session with the agents: their states and statuses in, the
        retained mission message out (again after every reconnect)."""
        s = self.opt.mqtt
        backoff = 0.5
        while True:
            ident = f"supervisor-{s.fleet}-{random.randrange(1 << 30)}"
            try:
                async with s.client(ident, keepalive=2, timeout=2.0) as client:
                    await client.subscribe(f"formation/{s.fleet}/agents/+/state", qos=0)
                    await client.subscribe(f"formation/{s.fleet}/agents/+/status", qos=1)
                    await client.subscribe(agents_mission_topic(s.fleet), qos=1)
                    if self.opt.supervisor_key is not None:
                        await client.subscribe(in_force_topic(s.fleet), qos=1)
                    await client.subscribe(f"formation/{s.fleet}/agents/+/switch_ack", qos=1)
                    backoff = 0.5
                    self._client = client
                    self._connected.set()
                    log.info("supervising fleet %s on %s:%d", s.fleet, s.host, s.port)
                    # (ends for sure: a publish can swallow the group's one cancellation)
                    async with EndingTaskGroup() as tg:
                        tg.create_task(self._announce(client), name="announce")
                        async for m in client.messages:
                            payload = m.payload if isinstance(m.payload, bytes) else b""
                            self.receive(str(m.topic), payload, self.clock.now())
                        raise aiomqtt.MqttError("the message stream ended")
            except* (aiomqtt.MqttError, OSError) as group:
                log.warning("broker lost (%s)", group.exceptions[0])
            self._client = None
            self._connected.clear()
            await asyncio.sleep(backoff * (0.5 + random.random()))
            backoff = min(2 * backoff, 5.0)

    async def _announce(self, client: aiomqtt.Client) -> None:
        """The retained mission message (at connect and on every change, and again when
        another is heard on its topic) and, with a key, the in-force attestation of it
        (with each and every ``in_force_every`` s)."""
        topic = agents_mission_topic(self.fleet)
        key = self.opt.supervisor_key
        publish = True
        while True:
            flown = self.flown
            if flown is not None and publish:
                data = flown.encode(key)
                async with asyncio.timeout(5.0):
                    await client.publish(topic, data, qos=1, retain=True)
                self._announced = data
            flown = self.flown  # a switch may have been applied during the publish above
            if flown is not None and key is not None and not self._switch_due():
                self._attested = max(self.timebase.to_wire(self.clock.now()), self._attested + 1e-6)
                data = InForce(flown.sha256, flown.tag, flown.t0_unix, self._attested).encode(key)
                self._attestations.append(data)  # first: its echo may come before the ack
                async with asyncio.timeout(5.0):
                    await client.publish(in_force_topic(self.fleet), data, qos=1, retain=True)
            until = self.clock.now() + self.opt.in_force_every
            publish = await self._event_or(self._publish, until)
            self._publish.clear()

    def _switch_due(self) -> bool:
        """Whether a switch every agent acknowledged has reached its time and is not applied
        yet: the mission flown is then no longer the one in force, and is not attested
        (an agent that switched takes an attestation of its old mission dated after the
        switch time for a sign that the switch was cancelled, :mod:`gcs.agent.in_force`);
        the switcher applies it at once, and the new one is attested then."""
        sw = self.switching
        return (
            sw is not None
            and sw.outcome is not None
            and sw.outcome.done()
            and self.clock.now() >= sw.at
        )

    async def _event_or(self, event: asyncio.Event, t: float) -> bool:
        """Until ``event`` is set (True) or the supervisor's clock reads ``t`` (False)."""
        waiter = asyncio.ensure_future(event.wait())
        sleeper = asyncio.ensure_future(self.clock.sleep_until(t))
        try:
            await asyncio.wait((waiter, sleeper), return_when=asyncio.FIRST_COMPLETED)
        finally:
            await end_tasks([waiter, sleeper])
        return event.is_set()

    async def _uploads_ready(self) -> None:
        """Say once when uploads are taken (the bridge's child session is subscribed)."""
        # the bridge has no event for it: polled, 0.1 s
        while self.mqtt is None or not self.mqtt.connected:  # noqa: ASYNC110
            await asyncio.sleep(0.1)
        log.info("taking mission uploads on formation/%s/mission/upload", self.fleet)

    async def _start(self) -> None:
        """Publish the mission once every agent reports (or ``agents_timeout`` passed)."""
        await self._connected.wait()
        await self.clock.sleep(0.5)  # retained statuses and mission message come first
        while True:
            while self._sc is None:
                self._changed.clear()
                await self._changed.wait()
            sc = self._sc
            deadline = self.clock.now() + self.opt.agents_timeout
            told = False
            while self._sc is sc:
                missing = [
                    v
                    for v in sc.vehicle_ids
                    if self.agent_status.get(v, {}).get("status") != "online"
                ]
                if not missing or self.clock.now() > deadline:
                    break
                if not told:
                    told = True
                    log.info("mission %s: waiting for agents %s", sc.name, missing)
                self._changed.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.5):
                        await self._changed.wait()
            if self._sc is sc:
                break
        if missing:
            log.warning("agents %s have not reported: publishing the mission anyway", missing)
        msg = self.start_message(sc)
        t0 = msg.t0_unix
        self.flown = msg
        self.t0 = self.t_first = self.timebase.to_local(t0)
        self._publish.set()
        log.info(
            "published %s to the agents: mission time 0 at %.3f (in %.1f s)",
            sc.name,
            t0,
            self.t0 - self.clock.now(),
        )

    def start_message(self, sc: Scenario) -> MissionMessage:
        """The mission message to publish now: mission time 0 ``start_lead`` from now, or
        (``resume``) that of the same mission retained and not yet flown to its end."""
        old = self.retained
        duration = sc.duration if self.opt.duration is None else self.opt.duration
        if (
            self.opt.resume
            and old is not None
            and old.sha256 == body_sha256(self._text)
            and self.timebase.to_local(old.t0_unix) + duration > self.clock.now()
        ):
            log.info("resuming %s: mission time 0 was at %.3f", sc.name, old.t0_unix)
            # a restarted supervisor: the mission time in force, issued anew
            return MissionMessage(old.name, old.text, old.t0_unix, self._issue())
        t0 = self.timebase.to_wire(self.clock.now()) + self.opt.start_lead
        return MissionMessage(sc.name, self._text, t0, self._issue())

    async def _metrics(self) -> None:
        """The error series from the gathered states, every ``metrics_every``, until the
        mission's duration is flown."""
        while self.t0 is None:
            await self.clock.sleep(0.05)
        assert self._sc is not None and self.t_first is not None
        await self.clock.sleep_until(self.t0)
        self.rec.start_flight()
        t = self.t0
        while True:
            t += self.opt.metrics_every
            await self.clock.sleep_until(t)
            sc = self._sc  # a switch in flight changes it (and t0: its mission time 0)
            duration = sc.duration if self.opt.duration is None else self.opt.duration
            self.rec.metrics(self.tracks, sc, self._ref, self.t0, 0.0, self.t_first)
            self.rec.ticks = round((self.clock.now() - self.t_first) / sc.dt)
            if self.switching is None and self.clock.now() - self.t0 > duration + 1e-9:
                log.info("mission time %.1f s supervised", self.clock.now() - self.t0)
                return

    async def _clear_retained(self) -> None:
        """After a mission flown to its end: remove the retained mission message."""
        s = self.opt.mqtt
        with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
            async with s.client(f"supervisor-clear-{random.randrange(1 << 30)}", timeout=2.0) as c:
                async with asyncio.timeout(2.0):
                    await c.publish(agents_mission_topic(s.fleet), b"", qos=1, retain=True)
                    await c.publish(in_force_topic(s.fleet), b"", qos=1, retain=True)

    async def run(self) -> RunResult | None:
        """Supervise until the mission is flown or :meth:`request_stop`; the record (None
        if no mission was ever given)."""
        from gcs.service.mqtt import MqttBridge

        if self.opt.run_dir is not None:
            self._tlog = TlogWriter(Path(self.opt.run_dir) / "flight.tlog")
        try:
            async with asyncio.TaskGroup() as tg:
                self.mqtt = MqttBridge(self.opt.mqtt, self)
                intake = self.intake_class.from_settings(self, self.opt.mqtt, via="MQTT")
                self.mqtt.intake, self.mqtt.uploads = intake, intake.uploads
                self.mqtt.validator = intake.validator
                background = [
                    tg.create_task(self.mqtt.run(), name="mqtt"),
                    tg.create_task(self._broker(), name="agents-broker"),
                    tg.create_task(self._start(), name="start"),
                    tg.create_task(self._switcher(), name="switcher"),
                    tg.create_task(self._uploads_ready(), name="uploads-ready"),
                    *(tg.create_task(f(self), name=name) for name, f in self.opt.companions),
                ]
                done = tg.create_task(self._metrics(), name="metrics")
                stop = tg.create_task(self._stop.wait(), name="stop-request")
                await asyncio.wait((done, stop), return_when=asyncio.FIRST_COMPLETED)
                finished = done.done() and not done.cancelled() and done.exception() is None
                await end_tasks([done, stop, *background])
            if finished:
                await self._clear_retained()
        finally:
            if self._tlog is not None:
                self._tlog.close()
        return self.result()

    def result(self) -> RunResult | None:
        sc = self._sc
        if sc is None:
            return None
        extra = {
            "agents": {str(v): self.agent_status.get(v) for v in sc.vehicle_ids},
            "states_accepted": self.accepted,
            "states_before_start": self.early,
            "states_rejected": self.rejected_totals(),
            "telemetry_rejected": self.rejected_totals(),
            "setpoint_guard": {"total": {}},
            "state_delays_to_supervisor": {
                str(v.vehicle): v.delay.as_dict() for v in self.by_id.values()
            },
            "links": [],
            "events": self.rec.events,
            "supervisor": True,
            "mission_t0_unix": None if self.flown is None else self.flown.t0_unix,
            "mission_sha256": None if self.flown is None else self.flown.sha256,
            "mission_time_s": self.mission_time(),
            "stopped_by": self.stopped_by,
            "achieved_speed": self.rec.achieved_speed(),
            "requested_speed": self.opt.requested_speed,
            "uploads": {} if self.mqtt is None else dict(self.mqtt.uploads),
            "switches": list(self.switch_log),
        }
        return self.rec.result(sc, sc.mode, "tangential", extra)
