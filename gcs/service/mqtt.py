"""The MQTT control plane of the formation service (aiomqtt).

Topics, with ``P = formation/<fleet>`` (payloads JSON unless said; full schema in
docs/mqtt.md):

* ``P/mission/upload`` (in, QoS 1): a mission YAML document.
* ``P/mission/ack`` (out, QoS 1): ``accepted``, ``mission``, ``sha256`` of the upload,
  ``errors`` (each ``file:line: key.path: message``), ``effective_at_s``.
* ``P/state`` (out, retained, QoS 1): ``status`` (``online``; the last will sets
  ``offline``), ``mission``, ``phase``, ``topology``, ``vehicles_online``,
  ``mission_time_s``.
* ``P/telemetry/<sysid>`` (out, QoS 0, 5 Hz): ``t_s``, ``sysid``, ``position_m`` and
  ``velocity_mps`` (ENU), ``heading_deg``, ``speed_mps``, ``link_age_s``.
* ``P/metrics`` (out, QoS 0, 2 Hz): ``t_s``, ``formation_error_m``,
  ``velocity_error_mps``, ``altitude_error_m``, ``topology``, ``links`` (per vehicle
  ``sysid``, ``age_s``, ``loss_fraction``, ``rejected``, ``reboots``), ``edges``
  (``from``, ``to``, ``delay_s``), ``telemetry_rejected`` (per kind), ``setpoints_guarded``.

MQTT is optional and never on the flight's critical path: the bridge runs beside the
control loop, every broker wait is bounded, and a lost broker is reconnected with
jittered exponential backoff (0.5 s doubling to 30 s). Policy while the broker is away:
telemetry and metrics are *dropped*, not queued (counted in ``dropped``); the retained
state is re-published on every reconnect, so a dashboard sees the present, not a backlog.
An upload is acknowledged only once validated; an invalid one changes nothing.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import math
import random
import ssl
from dataclasses import dataclass
from urllib.parse import urlparse

import aiomqtt
import numpy as np

from gcs.errors import ConfigError, MissionError
from gcs.mission import load_mission_text

log = logging.getLogger("gcs.mqtt")


@dataclass(frozen=True)
class MqttSettings:
    host: str
    port: int = 1883
    fleet: str = "default"
    username: str | None = None
    password: str | None = None
    tls: bool = False
    ca_file: str | None = None
    telemetry_hz: float = 5.0
    metrics_hz: float = 2.0

    @property
    def prefix(self) -> str:
        return f"formation/{self.fleet}"

    @staticmethod
    def from_url(url: str, fleet: str = "default", **kw) -> MqttSettings:
        """``mqtt://[user:pass@]host[:port]`` or ``mqtts://...`` (TLS, default port 8883)."""
        u = urlparse(url)
        if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
            raise ConfigError(f"bad MQTT URL {url!r}: expected mqtt://HOST[:PORT]")
        tls = u.scheme == "mqtts"
        return MqttSettings(
            host=u.hostname,
            port=u.port or (8883 if tls else 1883),
            fleet=fleet,
            username=u.username or kw.pop("username", None),
            password=u.password or kw.pop("password", None),
            tls=tls,
            **kw,
        )


class MqttBridge:
    """Publishes the service's state and takes mission uploads. ``run()`` never returns on
    its own; cancel it. ``service`` is a :class:`gcs.service.service.FormationService`."""

    def __init__(self, settings: MqttSettings, service, *, seed: int = 0) -> None:
        self.s = settings
        self.svc = service
        self.rng = random.Random(seed)
        self.connected = False
        self.connects = 0
        self.dropped = 0
        self.published = 0
        self.acks: list[dict] = []

    def _client(self) -> aiomqtt.Client:
        s = self.s
        will = aiomqtt.Will(
            f"{s.prefix}/state", json.dumps({"status": "offline"}), qos=1, retain=True
        )
        tls_context = None
        if s.tls:
            tls_context = ssl.create_default_context(cafile=s.ca_file)
        return aiomqtt.Client(
            s.host,
            s.port,
            username=s.username,
            password=s.password,
            will=will,
            tls_context=tls_context,
            timeout=5.0,
            keepalive=10,
            identifier=f"formation-service-{s.fleet}-{self.rng.randrange(1 << 30)}",
        )

    async def run(self) -> None:
        backoff = 0.5
        while True:
            try:
                async with self._client() as client:
                    self.connected = True
                    self.connects += 1
                    backoff = 0.5
                    log.info(
                        "MQTT connected to %s:%d (fleet %s)", self.s.host, self.s.port, self.s.fleet
                    )
                    await client.subscribe(f"{self.s.prefix}/mission/upload", qos=1)
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._publish_loop(client), name="mqtt-publish")
                        tg.create_task(self._receive_loop(client), name="mqtt-receive")
            except* (aiomqtt.MqttError, OSError, TimeoutError) as eg:
                self.connected = False
                delay = backoff * (0.5 + self.rng.random())
                log.warning("MQTT link down (%s); retrying in %.1f s", eg.exceptions[0], delay)
                await asyncio.sleep(delay)
                backoff = min(30.0, backoff * 2)

    # -- outgoing --------------------------------------------------------------------
    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        tele_dt = 1.0 / self.s.telemetry_hz
        metr_dt = 1.0 / self.s.metrics_hz
        loop = asyncio.get_running_loop()
        next_t = next_m = next_s = loop.time()
        while True:
            now = loop.time()
            if now >= next_s:
                await self._pub(client, f"{self.s.prefix}/state", self.state(), qos=1, retain=True)
                next_s = now + 1.0
            if now >= next_t:
                for sysid, msg in self.telemetry():
                    await self._pub(client, f"{self.s.prefix}/telemetry/{sysid}", msg)
                next_t += tele_dt
            if now >= next_m:
                m = self.metrics()
                if m is not None:
                    await self._pub(client, f"{self.s.prefix}/metrics", m)
                next_m += metr_dt
            await asyncio.sleep(max(0.0, min(next_t, next_m, next_s) - loop.time()))

    async def _pub(
        self, client, topic: str, payload: dict, qos: int = 0, retain: bool = False
    ) -> None:
        async with asyncio.timeout(5.0):
            await client.publish(
                topic, json.dumps(payload, allow_nan=False), qos=qos, retain=retain
            )
        self.published += 1

    def state(self) -> dict:
        svc = self.svc
        sc = svc.scenario
        tau = svc.mission_time()
        alive = svc.alive_mask()
        return {
            "status": "online",
            "mission": sc.name,
            "phase": "flying" if svc.t0 is not None else "connecting",
            "phase_index": sc.phases.index(sc.phase_at(tau)) if tau is not None else None,
            "topology": svc.ctl.topology_at(tau)
            if svc.ctl is not None and tau is not None
            else None,
            "vehicles": list(sc.vehicle_ids),
            "vehicles_online": [v for v, a in zip(sc.vehicle_ids, alive, strict=True) if a],
            "mission_time_s": tau,
        }

    def telemetry(self) -> list[tuple[int, dict]]:
        svc = self.svc
        now = svc.clock.now()
        times = svc.tracks.latest_time
        states = svc.tracks.latest_state()
        out = []
        for i, vid in enumerate(svc.scenario.vehicle_ids):
            if not math.isfinite(times[i]):
                continue
            x = states[i]
            out.append(
                (
                    vid,
                    {
                        "t_s": float(times[i]),
                        "sysid": vid,
                        "position_m": [round(float(v), 3) for v in x[:3]],
                        "velocity_mps": [round(float(v), 3) for v in x[3:]],
                        "heading_deg": round(math.degrees(math.atan2(x[4], x[3])), 2),
                        "speed_mps": round(math.hypot(x[3], x[4]), 3),
                        "link_age_s": round(float(now - times[i]), 4),
                    },
                )
            )
        return out

    def metrics(self) -> dict | None:
        svc = self.svc
        if not svc._t:
            return None
        tau = svc.mission_time()
        links = [
            {
                "sysid": lk.expected_sysid,
                "age_s": round(float(a), 4),
                "loss_fraction": round(lk.lost / max(1, lk.unique_frames + lk.lost), 4),
                "rejected": sum(lk.rejected.values()),
                "reboots": len(lk.reboot_times),
            }
            for lk, a in zip(svc.links, svc.clock.now() - svc.tracks.latest_time, strict=True)
            if math.isfinite(a)
        ]
        edges = []
        if svc.ctl is not None and tau is not None:
            e = svc.ctl.edges
            ages = svc.ctl.row_ages(tau)
            ids = svc.scenario.vehicle_ids
            link_age = {lk["sysid"]: lk["age_s"] for lk in links}
            w = svc.ctl.links(tau).weights[:, 0]
            for r in np.nonzero((w > 0) & ~e.is_self)[0]:
                src, dst = int(e.src[r]), int(e.dst[r])
                # what the receiver's law sees: the emulated τ_ij, or older telemetry
                edges.append(
                    {
                        "from": ids[src],
                        "to": ids[dst],
                        "delay_s": round(max(float(ages[r]), link_age.get(ids[src], 0)), 4),
                    }
                )
        return {
            "t_s": svc._t[-1],
            "formation_error_m": svc._ef[-1],
            "velocity_error_mps": svc._ev[-1],
            "altitude_error_m": svc._ez[-1],
            "topology": svc.ctl.topology_at(tau) if svc.ctl is not None else None,
            "links": links,
            "edges": edges,
            "telemetry_rejected": svc.rejected_totals(),
            "setpoints_guarded": svc.guard.total(),
        }

    # -- incoming --------------------------------------------------------------------
    async def _receive_loop(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            payload = message.payload
            data = payload if isinstance(payload, bytes | bytearray) else str(payload).encode()
            ack = self.handle_upload(bytes(data), str(message.topic))
            self.acks.append(ack)
            await self._pub(client, f"{self.s.prefix}/mission/ack", ack, qos=1)

    def handle_upload(self, data: bytes, topic: str) -> dict:
        """Validate an uploaded mission and hand it to the service; the ack to publish."""
        digest = hashlib.sha256(data).hexdigest()
        base = {"sha256": digest, "accepted": False, "mission": None, "errors": []}
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            return base | {"errors": [f"{topic}:0: (file): the upload is not UTF-8 text"]}
        try:
            sc = load_mission_text(text, source=topic)
        except MissionError as err:
            log.warning("rejected mission upload: %d problem(s)", len(err.issues))
            return base | {"errors": list(err.issues)}
        try:
            at = self.svc.switch_mission(sc, text)
        except ConfigError as err:
            return base | {"mission": sc.name, "errors": [f"{topic}:0: fleet: {err}"]}
        log.info("accepted mission %s from MQTT", sc.name)
        return base | {"accepted": True, "mission": sc.name, "effective_at_s": at}
