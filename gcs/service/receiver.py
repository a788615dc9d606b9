"""The child process that receives mission uploads for the daemon (light imports only).

It holds its own MQTT session subscribed to ``P/mission/upload`` and sends each upload to
the daemon over a pipe as an :class:`Upload`: hash, size, and the bytes only when they are
within the size cap. paho copies a message with the GIL held while it reads it (127-162 ms
of a blocked loop for 10 MB, measured in the daemon's process), so that work stays here,
at a lower CPU priority than the daemon. This module imports neither numpy nor the
mission stack, so the child starts in a fraction of a second and never competes with the
control loop for long.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import os
import random
import ssl
from dataclasses import dataclass, field
from multiprocessing.connection import Connection

import aiomqtt

from fcbase.errors import ConfigError

log = logging.getLogger("gcs.mqtt")

NICE = 5
"""CPU niceness of the child processes: their work never outweighs the control loop. Not
more: on a machine whose cores are busy with other work at niceness 0, a child at 10 gets
about a tenth of a core, and validating the paper's mission (0.35-0.5 s of CPU: the
switching-stability check) then outlasts the upload's 10 s ack timeout; at 5 it gets
about a quarter (the daemon still outweighs it threefold)."""


@dataclass(frozen=True)
class Upload:
    """One upload as it reaches the daemon's loop: its hash and size, and its bytes when
    they are within the size cap (``None`` otherwise: a 10 MB upload is not kept)."""

    digest: str
    size: int
    data: bytes | None


@dataclass(frozen=True)
class Connect:
    """How to reach the broker, as :class:`gcs.service.mqtt.MqttSettings` says."""

    host: str
    port: int
    username: str | None
    password: str | None = field(repr=False)
    tls: bool
    ca_file: str | None
    cert_file: str | None
    key_file: str | None
    prefix: str
    max_upload_bytes: int

    def tls_context(self) -> ssl.SSLContext | None:
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(cafile=self.ca_file)
            if self.cert_file is not None:
                ctx.load_cert_chain(self.cert_file, self.key_file)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"MQTT TLS setup failed: {exc}") from None
        return ctx

    def client(self, identifier: str, **kw) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self.password,
            tls_context=self.tls_context(),
            identifier=identifier,
            **kw,
        )


def lower_priority() -> None:
    """Be nicer than the daemon (best effort)."""
    with contextlib.suppress(OSError, AttributeError):
        os.nice(NICE)


def receiver_main(connect: Connect, conn: Connection) -> None:
    """The receiving child: one MQTT session on the upload topic until the daemon goes."""
    lower_priority()
    # the daemon gone (or stopping us) leaves nothing to deliver to
    with contextlib.suppress(BrokenPipeError, EOFError, KeyboardInterrupt):
        asyncio.run(_UploadSession(connect, conn).run())


class _UploadSession:
    """Subscribe, reconnect with jittered backoff, send each :class:`Upload` to the daemon."""

    def __init__(self, connect: Connect, conn: Connection) -> None:
        self.c = connect
        self.conn = conn
        self.rng = random.Random()

    async def run(self) -> None:
        backoff = 0.5
        while True:
            try:
                await self._session()
                backoff = 0.5
            except (aiomqtt.MqttError, TimeoutError, OSError) as err:
                if isinstance(err, BrokenPipeError):
                    raise  # the pipe to the daemon, not the broker
                self.conn.send(("subscribed", False))
                delay = backoff * (0.5 + self.rng.random())
                log.warning("MQTT upload session down (%s); retrying in %.1f s", err, delay)
                await asyncio.sleep(delay)
                backoff = min(30.0, backoff * 2)

    async def _session(self) -> None:
        c = self.c
        async with c.client(
            f"formation-uploads-{c.prefix.rpartition('/')[2]}-{self.rng.randrange(1 << 30)}",
            timeout=5.0,
            keepalive=10,
            max_queued_incoming_messages=16,
        ) as client:
            await client.subscribe(f"{c.prefix}/mission/upload", qos=1)
            self.conn.send(("subscribed", True))
            async for message in client.messages:
                payload = message.payload
                data = (
                    bytes(payload)
                    if isinstance(payload, bytes | bytearray)
                    else str(payload).encode()
                )
                del payload, message
                size = len(data)
                up = Upload(
                    hashlib.sha256(data).hexdigest(),
                    size,
                    data if size <= c.max_upload_bytes else None,
                )
                del data
                self.conn.send(("upload", up))
