"""Telemetry rounds over the real broker in each layout (gcs.service.mqtt): a message per
vehicle, one for the fleet, both, and ``auto`` by fleet size; what a subscriber gets is
what :meth:`MqttBridge.telemetry` says, and a large per-vehicle round logs no warning."""

from __future__ import annotations

import asyncio
import json
import logging
import uuid

import aiomqtt
import numpy as np
import pytest

from gcs.mission.synthetic import synthetic
from gcs.service.mqtt import FLEET_TELEMETRY_ABOVE, MqttBridge, MqttSettings
from gcs.service.service import FormationService, ServiceOptions
from protocol.clock import SimClock

pytestmark = pytest.mark.timeout(60)


def _service(n: int) -> FormationService:
    svc = FormationService(synthetic(n, seed=1), ServiceOptions(), SimClock(0.02))
    # every vehicle heard once (the telemetry is of the heard ones)
    state = np.zeros((n, 6))
    state[:, 0] = np.arange(n)
    state[:, 3] = 1.0
    svc.tracks.add_many(np.arange(n), np.full(n, 1.0), state)
    return svc


async def _round(settings: MqttSettings, svc) -> tuple[dict, list[tuple[str, dict]]]:
    """One telemetry round published by a bridge; every message a subscriber got."""
    bridge = MqttBridge(settings, svc)
    got: list[tuple[str, dict]] = []
    prefix = settings.prefix
    async with aiomqtt.Client("127.0.0.1", 1883) as sub:
        await sub.subscribe(f"{prefix}/telemetry/#")
        await sub.subscribe(f"{prefix}/telemetry")
        async with bridge._client() as client:
            await bridge.publish_telemetry(client)
            await client.publish(f"{prefix}/telemetry/end", b"{}")  # after the round
        async with asyncio.timeout(20):
            async for m in sub.messages:
                topic = str(m.topic)
                if topic.endswith("/end"):
                    break
                got.append((topic, json.loads(bytes(m.payload))))
    return dict(bridge.telemetry()), got


def _settings(layout: str) -> MqttSettings:
    return MqttSettings("127.0.0.1", 1883, "tele" + uuid.uuid4().hex[:8], telemetry=layout)


@pytest.mark.parametrize(("layout", "n"), [("vehicle", 7), ("fleet", 7), ("both", 7)])
def test_each_layout_publishes_what_the_bridge_says(layout, n):
    s = _settings(layout)
    want, got = asyncio.run(_round(s, _service(n)))
    assert len(want) == n
    per = {t: m for t, m in got if t != f"{s.prefix}/telemetry"}
    fleet = [m for t, m in got if t == f"{s.prefix}/telemetry"]
    if layout in ("vehicle", "both"):
        assert per == {f"{s.prefix}/telemetry/{k}": m for k, m in want.items()}
    else:
        assert per == {}
    if layout in ("fleet", "both"):
        assert len(fleet) == 1
        assert fleet[0] == {"vehicles": list(want.values())}
    else:
        assert fleet == []


def test_auto_is_per_vehicle_for_small_fleets_and_one_message_above(caplog):
    assert _settings("auto").telemetry_topics(FLEET_TELEMETRY_ABOVE) == (True, False)
    assert _settings("auto").telemetry_topics(FLEET_TELEMETRY_ABOVE + 1) == (False, True)
    n = FLEET_TELEMETRY_ABOVE + 20
    s = _settings("auto")
    want, got = asyncio.run(_round(s, _service(n)))
    assert [t for t, _ in got] == [f"{s.prefix}/telemetry"]
    assert got[0][1]["vehicles"] == list(want.values()) and len(want) == n


def test_a_large_per_vehicle_round_arrives_whole_without_a_warning(caplog):
    n = 200  # several batches of publishes in flight (one link: at most 255)
    s = _settings("vehicle")
    with caplog.at_level(logging.WARNING):
        want, got = asyncio.run(_round(s, _service(n)))
    assert sorted(t for t, _ in got) == sorted(f"{s.prefix}/telemetry/{k}" for k in want)
    assert not [r for r in caplog.records if "pending publish" in r.getMessage()]


def test_a_layout_that_is_not_one_is_refused():
    from fcbase.errors import ConfigError

    with pytest.raises(ConfigError, match="telemetry layout 'fleets'"):
        MqttSettings("127.0.0.1", telemetry="fleets")
    with pytest.raises(ConfigError, match="rate"):
        MqttSettings("127.0.0.1", telemetry_hz=float("nan"))


def test_a_state_that_is_not_finite_leaves_its_vehicle_out_and_ends_nothing(caplog):
    """Vehicles whose tracked state is NaN (a hostile-state service: never-heard vehicles,
    NaN states, losses) are left out of the round, the others published; a payload with a
    NaN that still reached the publish is counted, logged once and not sent. Before, its
    ValueError ended the bridge's session every telemetry period."""
    from test_service_loops import _linked_service  # (tests/ is on pytest's path)

    n = 120
    svc = _linked_service(n, 0)
    vs = svc.status().vehicles
    nan_heard = np.isfinite(vs.sample_time_s) & ~np.isfinite(vs.position_m).all(axis=1)
    assert nan_heard.any()  # the case is there
    s = _settings("both")
    with caplog.at_level(logging.WARNING):
        want, got = asyncio.run(_round(s, svc))
    sent = {int(t.rsplit("/", 1)[-1]) for t, _ in got if t != f"{s.prefix}/telemetry"}
    assert sent == set(want) and not sent & set(np.asarray(vs.sysid)[nan_heard].tolist())
    fleet = [m for t, m in got if t == f"{s.prefix}/telemetry"]
    assert fleet == [{"vehicles": list(want.values())}]

    bridge = MqttBridge(s, svc)

    async def odd() -> None:
        async with bridge._client() as client:
            for _ in range(3):
                await bridge._pub(client, f"{s.prefix}/telemetry/7", {"t_s": float("nan")})
            await bridge._pub(client, f"{s.prefix}/metrics", {"x": float("inf")})

    with caplog.at_level(logging.WARNING):
        asyncio.run(odd())
    assert bridge.unencodable == 4 and bridge.published == 0
    said = [r.getMessage() for r in caplog.records if "not finite" in r.getMessage()]
    assert len(said) == 2  # once per kind: telemetry, metrics
