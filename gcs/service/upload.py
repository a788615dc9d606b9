"""Client side of a mission upload: publish, then wait for the daemon's ack (aiomqtt)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import uuid

import aiomqtt

from fcbase.errors import FormationError
from gcs.service.mqtt import MqttSettings


class UploadError(FormationError, ConnectionError):
    """The broker refused the connection (credentials, TLS) or could not be reached."""


async def upload(
    data: bytes,
    url: str | None = None,
    fleet: str = "default",
    *,
    timeout: float = 10.0,
    settings: MqttSettings | None = None,
) -> dict | None:
    """Publish ``data`` to ``formation/<fleet>/mission/upload``; the matching ack, or None
    when none came within ``timeout`` of connecting (connecting has a bound of its own).

    ``settings`` (credentials, TLS) wins over ``url`` and ``fleet``. The ack is matched by
    the SHA-256 of the upload, so concurrent uploads do not mix. A broker that refuses the
    connection raises :class:`UploadError`; one that accepts the connection but drops the
    publish (an ACL without the operator role) gives no ack, so None.
    """
    s = settings if settings is not None else MqttSettings.from_url(url, fleet)
    digest = hashlib.sha256(data).hexdigest()
    try:
        # connecting is bounded by the client (a refused login or TLS handshake is an
        # error); waiting for the ack by ``timeout`` (no ack is None)
        async with s.client(f"formation-upload-{uuid.uuid4().hex[:12]}", timeout=timeout) as c:
            try:
                async with asyncio.timeout(timeout):
                    await c.subscribe(f"{s.prefix}/mission/ack", qos=1)
                    await c.publish(f"{s.prefix}/mission/upload", data, qos=1)
                    async for msg in c.messages:
                        try:
                            ack = json.loads(bytes(msg.payload))
                        except (TypeError, ValueError):
                            continue
                        if isinstance(ack, dict) and ack.get("sha256") == digest:
                            return ack
            except TimeoutError:
                return None
    except aiomqtt.MqttCodeError as err:
        raise UploadError(f"the MQTT broker {s.host}:{s.port} refused the upload: {err}") from None
    except (aiomqtt.MqttError, OSError) as err:
        raise UploadError(f"MQTT broker {s.host}:{s.port}: {err}") from None
    return None
