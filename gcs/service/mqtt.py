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
* ``P/telemetry`` (out, QoS 0, 5 Hz): the same for every vehicle in one message, as
  columns: ``{"t_s": [...], "sysid": [...], "position_m": [[x, y, z], ...], ...}``, row
  ``i`` of each the ``i``-th vehicle's value, built in numpy
  (:mod:`gcs.service.telemetry_json`): the layout of fleets above
  :data:`FLEET_TELEMETRY_ABOVE` vehicles (``MqttSettings.telemetry``).
* ``P/metrics`` (out, QoS 0, 2 Hz): ``t_s``, ``formation_error_m``,
  ``velocity_error_mps``, ``altitude_error_m``, ``topology``, ``links`` (per vehicle
  ``sysid``, ``age_s``, ``loss_fraction``, ``rejected``, ``reboots``), ``edges``
  (``from``, ``to``, ``delay_s``), ``telemetry_rejected`` (per kind), ``setpoints_guarded``.

MQTT is optional and never on the flight's critical path: the bridge runs beside the
control loop, every broker wait is bounded, and a lost broker is reconnected with
jittered exponential backoff (0.5 s doubling to 30 s). Policy while the broker is away:
telemetry and metrics are *dropped*, not queued; the retained
state is re-published on every reconnect, so a dashboard sees the present, not a backlog.

An upload is acknowledged only once validated; an invalid one changes nothing. It is
received on a second MQTT session in a child process (:class:`UploadReceiver`), checked
for size (``max_upload_bytes``) and UTF-8, then parsed, checked and compiled in a worker
process (:mod:`gcs.service.validator`) with a time bound, so the control tick never waits
for it; the ack names the reason of a refusal. Credentials come from a file or
the environment (:func:`resolve_password`), never from the log; TLS may carry a client
certificate (docs/mqtt.md).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import multiprocessing
import os
import random
import re
import ssl
import stat
import threading
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from urllib.parse import unquote, urlparse

import aiomqtt

from fcbase.errors import ConfigError
from gcs.service.metrics_json import MetricsMessage, metrics_message
from gcs.service.receiver import Connect, Upload, receiver_main
from gcs.service.taskgroup import EndingTaskGroup
from gcs.service.telemetry_json import TelemetryColumns, telemetry_columns

log = logging.getLogger("gcs.mqtt")

DEFAULT_MAX_UPLOAD_BYTES = 256 * 1024
"""Largest mission upload accepted (bytes); the shipped missions are about 3 KB."""
DEFAULT_UPLOAD_TIMEOUT = 10.0
"""Seconds a validation may take before its worker is killed and the upload refused."""
UPLOAD_QUEUE = 8
"""Uploads that may wait for validation; more are dropped and counted (``busy``)."""
PASSWORD_ENV = "FORMATION_MQTT_PASSWORD"
USERNAME_ENV = "FORMATION_MQTT_USERNAME"
FLEET_NAME_MAX = 64
_FLEET_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def validate_fleet(name: str) -> str:
    """A fleet name fit for one MQTT topic level: 1..64 of ``A-Z a-z 0-9 _ . -``.

    ``+``, ``#`` and ``/`` would turn ``formation/<fleet>/...`` into a wildcard or another
    topic; an empty name into ``formation//...``.
    """
    if not isinstance(name, str) or not name:
        raise ConfigError("fleet name must not be empty")
    if len(name) > FLEET_NAME_MAX:
        raise ConfigError(f"fleet name is {len(name)} characters long; at most {FLEET_NAME_MAX}")
    if not _FLEET_NAME.fullmatch(name):
        bad = sorted({c for c in name if not _FLEET_NAME.fullmatch(c)})
        raise ConfigError(
            f"fleet name {name!r} has {' '.join(map(repr, bad))}: use letters, digits, "
            "'_', '.' and '-' only (no MQTT wildcards '+' '#' or level separator '/')"
        )
    return name


def resolve_password(
    password_file: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> str | None:
    """The MQTT password from ``password_file`` (its first line), else ``$FORMATION_MQTT_PASSWORD``.

    A file others may read is used with a warning (``chmod 600`` it); the password itself
    is never logged.
    """
    env = os.environ if env is None else env
    if password_file is not None:
        path = Path(password_file)
        try:
            mode = path.stat().st_mode
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read the MQTT password file {path}: {exc}") from None
        if mode & (stat.S_IRGRP | stat.S_IROTH):
            log.warning("MQTT password file %s is readable by others: chmod 600 it", path)
        password = text.splitlines()[0] if text.strip() else ""
        if not password:
            raise ConfigError(f"the MQTT password file {path} is empty")
        return password
    return env.get(PASSWORD_ENV) or None


TELEMETRY_LAYOUTS = ("auto", "vehicle", "fleet", "both")
"""How telemetry goes out: a message per vehicle on ``P/telemetry/<sysid>``, one message
for the whole fleet on ``P/telemetry``, both, or ``auto``: per vehicle up to
:data:`FLEET_TELEMETRY_ABOVE` vehicles, for the fleet above."""

FLEET_TELEMETRY_ABOVE = 100
"""Vehicles above which ``auto`` telemetry is one fleet message. A publish costs the
daemon ~90 µs of CPU in aiomqtt and paho (``benchmarks/bench_mqtt_telemetry.py``): 1000
vehicles at 5 Hz a message each take almost half a core from the control loop, the fleet
message (columns built in numpy, session 16) under 2 % on a shared core."""

TELEMETRY_IN_FLIGHT = 64
"""Per-vehicle telemetry publishes in flight at once. All at once cost 1.4x the CPU at 1000:
aiomqtt looks a new publish's id up in, and counts, every pending call (a scan of them
all each), which is quadratic in the publishes in flight."""


@dataclass(frozen=True)
class MqttSettings:
    host: str
    port: int = 1883
    fleet: str = "default"
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    """Client certificate (PEM) for TLS client authentication; with ``key_file``."""
    key_file: str | None = None
    telemetry_hz: float = 5.0
    metrics_hz: float = 2.0
    telemetry: str = "auto"
    """:data:`TELEMETRY_LAYOUTS`: per vehicle, one fleet message, both, or by fleet size."""
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES
    upload_timeout: float = DEFAULT_UPLOAD_TIMEOUT
    allow_disconnected: bool = False
    """Accept uploads whose switching cycle has no directed spanning tree (experiments)."""
    upload_keys: tuple[bytes, ...] = field(default=(), repr=False)
    """Raw Ed25519 public keys of the operators; non-empty: every upload must be signed."""

    def __post_init__(self) -> None:
        validate_fleet(self.fleet)
        if not 0 < self.port < 65536:
            raise ConfigError(f"MQTT port {self.port} is not in 1..65535")
        if self.max_upload_bytes <= 0 or not self.upload_timeout > 0:
            raise ConfigError("max_upload_bytes and upload_timeout must be positive")
        if (self.cert_file is None) != (self.key_file is None):
            raise ConfigError("a TLS client certificate needs both --mqtt-cert and --mqtt-key")
        if self.cert_file is not None and not self.tls:
            raise ConfigError("a TLS client certificate needs TLS: use an mqtts:// URL")
        if self.telemetry not in TELEMETRY_LAYOUTS:
            raise ConfigError(
                f"MQTT telemetry layout {self.telemetry!r} is not one of "
                + ", ".join(TELEMETRY_LAYOUTS)
            )
        if not (math.isfinite(self.telemetry_hz) and self.telemetry_hz > 0):
            raise ConfigError(f"MQTT telemetry rate {self.telemetry_hz} Hz is not positive")

    def telemetry_topics(self, n: int) -> tuple[bool, bool]:
        """(per vehicle, fleet message) for a fleet of ``n`` vehicles."""
        layout = self.telemetry
        if layout == "auto":
            layout = "vehicle" if n <= FLEET_TELEMETRY_ABOVE else "fleet"
        return layout in ("vehicle", "both"), layout in ("fleet", "both")

    @property
    def prefix(self) -> str:
        return f"formation/{self.fleet}"

    @staticmethod
    def from_url(url: str, fleet: str = "default", **kw) -> MqttSettings:
        """``mqtt://[user@]host[:port]`` or ``mqtts://...`` (TLS, default port 8883).

        ``username``/``password`` keywords win over the URL's (which shows in ``ps``);
        ``password_file`` and the environment (:func:`resolve_password`,
        ``$FORMATION_MQTT_USERNAME``) fill in what neither gives. Keywords that are
        ``None`` are ignored, so a CLI can pass its options through.
        """
        u = urlparse(url)
        if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
            raise ConfigError(f"bad MQTT URL {url!r}: expected mqtt://HOST[:PORT]")
        try:
            port = u.port
        except ValueError:
            raise ConfigError(f"bad MQTT URL {url!r}: the port is not a number") from None
        tls = u.scheme == "mqtts"
        kw = {k: v for k, v in kw.items() if v is not None}
        env = kw.pop("env", os.environ)
        password_file = kw.pop("password_file", None)
        username = kw.pop("username", None) or (unquote(u.username) if u.username else None)
        password = kw.pop("password", None) or (unquote(u.password) if u.password else None)
        if password is None:
            password = resolve_password(password_file, env)
        elif password_file is not None:
            raise ConfigError("give the MQTT password once: in a file or in the URL, not both")
        return MqttSettings(
            host=u.hostname,
            port=port or (8883 if tls else 1883),
            fleet=fleet,
            username=username or env.get(USERNAME_ENV) or None,
            password=password,
            tls=tls,
            **kw,
        )

    def connection(self) -> Connect:
        """What a client needs to connect (picklable, for the receiving child process)."""
        return Connect(
            self.host,
            self.port,
            self.username,
            self.password,
            self.tls,
            self.ca_file,
            self.cert_file,
            self.key_file,
            self.prefix,
            self.max_upload_bytes,
        )

    def tls_context(self) -> ssl.SSLContext | None:
        """The client's TLS context (server verified against ``ca_file`` or the system
        store; the client certificate if given), or None without TLS."""
        return self.connection().tls_context()

    def client(self, identifier: str, **kw) -> aiomqtt.Client:
        """An aiomqtt client with these credentials and TLS settings."""
        return self.connection().client(identifier, **kw)


def compiled_text_writer():
    """:func:`gcs.service.textjit.fixed_text`, compiled or loaded from numba's cache now;
    None where numba does not import."""
    try:
        from gcs.service import textjit
    except ImportError:  # numba not installed, or its llvmlite broken
        return None
    textjit.warm()
    return textjit.fixed_text


def compiled_objects_writer():
    """:func:`gcs.service.textjit.objects_text` (the metrics message's lists of objects),
    compiled or loaded now; None where numba does not import."""
    try:
        from gcs.service import textjit
    except ImportError:  # numba not installed, or its llvmlite broken
        return None
    textjit.warm()
    return textjit.objects_text


class UploadReceiver:
    """The daemon's subscription to ``P/mission/upload``: its own MQTT session, in a child
    process (``spawn``), with a thread of the daemon reading what the child sends.

    paho reads a message in the process that receives it, appending it chunk by chunk with
    the GIL held: on the daemon's loop that blocked it 127-162 ms for a 10 MB message, and
    in a thread of the daemon it still opened a 266 ms setpoint gap under load (measured).
    The child takes that work; only an :class:`Upload` (hash, size, and the bytes if within
    the cap) crosses to the daemon, through ``deliver`` on the daemon's loop.
    """

    def __init__(self, settings: MqttSettings, deliver, loop: asyncio.AbstractEventLoop) -> None:
        self.s = settings
        self._deliver = deliver
        self._main_loop = loop
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._thread: threading.Thread | None = None
        self.subscribed = False
        self.connects = 0

    def start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=receiver_main,
            args=(self.s.connection(), writer),
            name="mqtt-uploads",
            daemon=True,
        )
        proc.start()
        writer.close()
        self._proc, self._conn = proc, reader
        self._thread = threading.Thread(
            target=self._read, args=(reader,), name="mqtt-uploads-reader", daemon=True
        )
        self._thread.start()

    def _read(self, conn: Connection) -> None:
        while True:
            try:
                kind, value = conn.recv()
            except (EOFError, OSError):
                self.subscribed = False
                return
            if kind == "upload":
                try:
                    self._main_loop.call_soon_threadsafe(self._deliver, value)
                except RuntimeError:  # the daemon's loop is closed
                    return
            elif kind == "subscribed":
                self.subscribed = bool(value)
                self.connects += bool(value)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the child and the reader (blocking: call from a worker thread)."""
        proc, conn = self._proc, self._conn
        if proc is not None:
            proc.kill()
            proc.join(timeout)
        if self._thread is not None:
            self._thread.join(timeout)
        if conn is not None:
            conn.close()
        self.subscribed = False


def _raise_if_cancelled() -> None:
    """Re-raise a cancellation that an inner ``asyncio.wait_for`` swallowed.

    On Python 3.11, ``asyncio.wait_for`` returns the result instead of raising
    CancelledError when its future completes in the same loop iteration as the
    cancellation (CPython gh-86296); aiomqtt waits for every publish that way. The
    cancellation request is still counted on the task, so it is honoured here.
    """
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


class MqttBridge:
    """Publishes the service's state and takes mission uploads. ``run()`` never returns on
    its own; cancel it. ``service`` is a :class:`gcs.service.service.FormationService`."""

    def __init__(self, settings: MqttSettings, service, *, seed: int = 0) -> None:
        from gcs.service.intake import MissionIntake

        self.s = settings
        self.svc = service
        self.rng = random.Random(seed)
        self._connected = False
        self.connects = 0
        self.unencodable = 0
        self._unencodable_seen: set[str] = set()
        self.published = 0
        self.acks: list[dict] = []
        self.intake = MissionIntake.from_settings(service, settings, via="MQTT")
        self.uploads: Counter[str] = self.intake.uploads
        """Uploads by outcome: ``accepted`` or the kind of refusal (``too_large``,
        ``not_utf8``, ``unsigned``, ``bad_signature``, ``invalid``, ``fleet``)."""
        self.validator = self.intake.validator
        self.receiver: UploadReceiver | None = None
        self.text_writer = None
        """:func:`gcs.service.textjit.fixed_text` once :meth:`run` has loaded it (numba),
        else None: the fleet message's numbers written by numpy (the same text)."""
        self.objects_writer = None
        """:func:`gcs.service.textjit.objects_text` likewise, for the metrics message."""
        self._queue: asyncio.Queue[Upload] = asyncio.Queue(maxsize=UPLOAD_QUEUE)

    @property
    def connected(self) -> bool:
        """Publishing and subscribed to uploads."""
        return self._connected and self.receiver is not None and self.receiver.subscribed

    def _offer(self, up: Upload) -> None:
        """On the daemon's loop: queue an upload for validation (dropped, counted, if full)."""
        try:
            self._queue.put_nowait(up)
        except asyncio.QueueFull:
            self.uploads["busy"] += 1
            log.warning("mission upload dropped: %d uploads already wait", UPLOAD_QUEUE)

    def _fleet_size(self) -> int:
        """The mission's vehicles; 0 before there is a mission (a supervisor waiting for
        its first upload)."""
        sc = getattr(self.svc, "scenario", None)
        return 0 if sc is None else len(sc.vehicle_ids)

    def _client(self) -> aiomqtt.Client:
        s = self.s
        will = aiomqtt.Will(
            f"{s.prefix}/state", json.dumps({"status": "offline"}), qos=1, retain=True
        )
        client = s.client(
            f"formation-service-{s.fleet}-{self.rng.randrange(1 << 30)}",
            will=will,
            timeout=5.0,
            keepalive=10,
            max_queued_incoming_messages=64,
        )
        # per-vehicle telemetry goes out TELEMETRY_IN_FLIGHT at a time: past its threshold
        # (10) aiomqtt logs a "pending publish calls" warning per publish, a line per
        # vehicle every telemetry period (issue 12)
        n = self._fleet_size()
        client.pending_calls_threshold = max(
            client.pending_calls_threshold, min(n, TELEMETRY_IN_FLIGHT) + 16
        )
        return client

    async def run(self) -> None:
        receiver = self.receiver = UploadReceiver(self.s, self._offer, asyncio.get_running_loop())
        receiver.start()
        try:
            await asyncio.to_thread(self.validator.start)
            self.text_writer = await asyncio.to_thread(compiled_text_writer)
            self.objects_writer = await asyncio.to_thread(compiled_objects_writer)
            await self._run()
        finally:
            self.validator.close()
            await asyncio.shield(asyncio.to_thread(receiver.stop))

    async def _run(self) -> None:
        backoff = 0.5
        while True:
            try:
                async with self._client() as client:
                    self._connected = True
                    self.connects += 1
                    backoff = 0.5
                    per_vehicle, fleet = self.s.telemetry_topics(n := self._fleet_size())
                    log.info(
                        "MQTT connected to %s:%d (fleet %s; telemetry of %d vehicles %s)",
                        self.s.host,
                        self.s.port,
                        self.s.fleet,
                        n,
                        " and ".join(
                            w
                            for w, on in (("per vehicle", per_vehicle), ("in one message", fleet))
                            if on
                        ),
                    )
                    # (ends for sure: a publish can swallow the group's one cancellation)
                    async with EndingTaskGroup() as tg:
                        tg.create_task(self._publish_loop(client), name="mqtt-publish")
                        tg.create_task(self._receive_loop(client), name="mqtt-receive")
            except* (aiomqtt.MqttError, OSError, TimeoutError) as eg:
                self._connected = False
                delay = backoff * (0.5 + self.rng.random())
                log.warning("MQTT link down (%s); retrying in %.1f s", eg.exceptions[0], delay)
                await asyncio.sleep(delay)
                backoff = min(30.0, backoff * 2)

    # -- outgoing --------------------------------------------------------------------
    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        """Publish state (1 Hz), telemetry and metrics, paced on the service's clock.

        The rates are per second of the service clock (sim seconds under a scaled or
        stepped clock); broker waits are bounded in wall seconds (see :meth:`_pub`).
        """
        tele_dt = 1.0 / self.s.telemetry_hz
        metr_dt = 1.0 / self.s.metrics_hz
        clock = self.svc.clock
        next_t = next_m = next_s = clock.now()
        while True:
            # a stepped clock wakes at the step whose time is nearest the target, which
            # may be a rounding error short of it: compare with a tolerance, or the loop
            # would spin without ever waiting
            now = clock.now() + 1e-6
            if now >= next_s:
                await self._pub(client, f"{self.s.prefix}/state", self.state(), qos=1, retain=True)
                next_s = now + 1.0
            if now >= next_t:
                await self.publish_telemetry(client)
                # keep the average rate through a slow publish; over 1 s behind (a
                # stalled broker), continue from now instead of publishing a backlog
                next_t = next_t + tele_dt if next_t + tele_dt > now - 1.0 else now
            if now >= next_m:
                m = self.metrics_message()
                if m is not None:
                    await self._pub(client, f"{self.s.prefix}/metrics", m)
                next_m = next_m + metr_dt if next_m + metr_dt > now - 1.0 else now
            await clock.sleep_until(min(next_t, next_m, next_s))
            await asyncio.sleep(0)  # always yield, whatever the clock's sleep did

    async def publish_telemetry(self, client) -> None:
        """One telemetry round in the layout of :meth:`MqttSettings.telemetry_topics`.

        Per vehicle, :data:`TELEMETRY_IN_FLIGHT` messages in flight together: sequential
        waits for the broker's confirmations cost a loop turn each, which under a sped-up
        clock on a busy loop is more than the telemetry period, and all at once cost
        aiomqtt a scan of every pending call per publish."""
        cols = self.telemetry_columns()
        per_vehicle, fleet = self.s.telemetry_topics(self._fleet_size() or len(cols))
        if fleet:
            await self._pub(client, f"{self.s.prefix}/telemetry", cols)
        if not per_vehicle:
            return
        rows = cols.rows()
        for i in range(0, len(rows), TELEMETRY_IN_FLIGHT):
            async with asyncio.TaskGroup() as tg:
                for sysid, msg in rows[i : i + TELEMETRY_IN_FLIGHT]:
                    topic = f"{self.s.prefix}/telemetry/{sysid}"
                    tg.create_task(self._pub(client, topic, msg), name=f"mqtt-tele-{sysid}")

    async def _pub(
        self,
        client,
        topic: str,
        payload: dict | TelemetryColumns | MetricsMessage,
        qos: int = 0,
        retain: bool = False,
    ) -> None:
        """Publish one message, bounded by 5 wall seconds (a broker is not simulated). A
        payload with a value JSON cannot hold (NaN, infinity) is not published: counted in
        ``unencodable`` and logged once per topic kind, so that one odd value never ends
        the bridge's session (the readers leave out vehicles whose numbers are not
        finite; this is the last line). Columns are written as the fleet message
        (:meth:`TelemetryColumns.fleet_json`), metrics by :meth:`MetricsMessage.json`
        (the text ``json.dumps`` would write of their object)."""
        try:
            if isinstance(payload, TelemetryColumns):
                text = payload.fleet_json(self.text_writer)
            elif isinstance(payload, MetricsMessage):
                text = payload.json(self.text_writer, self.objects_writer)
            else:
                text = json.dumps(payload, allow_nan=False)
        except ValueError:
            self.unencodable += 1
            kind = "telemetry" if "/telemetry" in topic else topic.rsplit("/", 1)[-1]
            if kind not in self._unencodable_seen:
                self._unencodable_seen.add(kind)
                log.warning("MQTT %s not published: a value is not finite (%s)", kind, topic)
            return
        async with asyncio.timeout(5.0):
            await client.publish(topic, text, qos=qos, retain=retain)
        _raise_if_cancelled()
        self.published += 1

    def state(self) -> dict:
        """The retained ``P/state`` object, from the service's :meth:`flight_state` (not
        all of its ``status()``: issue 12)."""
        st = self.svc.flight_state()
        return {
            "status": "online",
            "mission": st.mission,
            "phase": "flying" if st.flying else "connecting",
            "phase_index": st.phase_index,
            "topology": st.topology,
            "vehicles": st.sysid.tolist(),
            "vehicles_online": st.vehicles_online,
            "mission_time_s": st.mission_time_s,
        }

    def telemetry_columns(self) -> TelemetryColumns:
        """The round's telemetry as columns (issue 12: no object per vehicle for the
        fleet message), rounded as the messages carry it."""
        vs = self.svc.kinematics()
        return telemetry_columns(
            vs.sysid, vs.sample_time_s, vs.position_m, vs.velocity_mps, vs.link_age_s
        )

    def telemetry(self) -> list[tuple[int, dict]]:
        """``(sysid, P/telemetry/<sysid> object)`` of every vehicle in the round."""
        return self.telemetry_columns().rows()

    def metrics_message(self) -> MetricsMessage | None:
        """``P/metrics`` as columns (issue 12: no object per link or edge), from the
        service's ``link_report()`` (not all of its ``status()``), None before the first
        metric sample; its text is :meth:`MetricsMessage.json`."""
        st = self.svc.link_report()
        m = st.metrics
        if m is None:
            return None
        es = st.edges
        return metrics_message(
            {
                "t_s": m.t_s,
                "formation_error_m": m.formation_error_m,
                "velocity_error_mps": m.velocity_error_mps,
                "altitude_error_m": m.altitude_error_m,
                "topology": st.topology,
            },
            st.sysid,
            st.link_age_s,
            st.loss_fraction,
            st.rejected,
            st.reboots,
            es.src,
            es.dst,
            es.delay_s,
            {
                "telemetry_rejected": dict(st.telemetry_rejected),
                "setpoints_guarded": st.setpoints_guarded,
            },
        )

    def metrics(self) -> dict | None:
        """The ``P/metrics`` object (what ``json.loads`` of the published text gives)."""
        msg = self.metrics_message()
        return None if msg is None else msg.as_dict()

    # -- incoming --------------------------------------------------------------------
    async def _receive_loop(self, client: aiomqtt.Client) -> None:
        """Validate the uploads :class:`UploadReceiver` hands over, one at a time; ack each."""
        while True:
            up = await self._queue.get()
            _raise_if_cancelled()
            ack = await self.handle_upload(
                up.data, f"{self.s.prefix}/mission/upload", digest=up.digest, size=up.size
            )
            del up
            self.acks.append(ack)
            del self.acks[:-100]
            await self._pub(client, f"{self.s.prefix}/mission/ack", ack, qos=1)

    async def handle_upload(
        self, data: bytes | None, topic: str, *, digest: str | None = None, size: int | None = None
    ) -> dict:
        """Check an uploaded mission and hand it to the service
        (:meth:`gcs.service.intake.MissionIntake.handle`); the ack to publish."""
        return await self.intake.handle(data, topic, digest=digest, size=size)
