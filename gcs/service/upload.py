"""Client side of a mission upload: publish, then wait for the daemon's ack (aiomqtt)."""

from __future__ import annotations

import asyncio
import hashlib
import json

import aiomqtt

from gcs.service.mqtt import MqttSettings


async def upload(data: bytes, url: str, fleet: str, *, timeout: float = 10.0) -> dict | None:
    """Publish ``data`` to ``formation/<fleet>/mission/upload``; the matching ack or None.

    The ack is matched by the SHA-256 of the upload, so concurrent uploads do not mix.
    """
    s = MqttSettings.from_url(url, fleet)
    digest = hashlib.sha256(data).hexdigest()
    try:
        async with asyncio.timeout(timeout):
            async with aiomqtt.Client(
                s.host, s.port, username=s.username, password=s.password, timeout=timeout
            ) as client:
                await client.subscribe(f"{s.prefix}/mission/ack", qos=1)
                await client.publish(f"{s.prefix}/mission/upload", data, qos=1)
                async for msg in client.messages:
                    try:
                        ack = json.loads(bytes(msg.payload))
                    except (TypeError, ValueError):
                        continue
                    if isinstance(ack, dict) and ack.get("sha256") == digest:
                        return ack
    except (TimeoutError, aiomqtt.MqttError):
        return None
    return None
