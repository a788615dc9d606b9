"""Telemetry rounds over the real broker in each layout (gcs.service.mqtt): a message per
vehicle, one for the fleet (columns), both, and ``auto`` by fleet size; what a subscriber
gets is what :meth:`MqttBridge.telemetry` says and what the service's state holds, the
fleet message's columns the per-vehicle messages' values, and a large per-vehicle round
logs no warning."""

from __future__ import annotations

import asyncio
import json
import logging
import uuid

import aiomqtt
import numpy as np
import pytest

from gcs.mission.synthetic import synthetic
from gcs.service.mqtt import (
    FLEET_TELEMETRY_ABOVE,
    MqttBridge,
    MqttSettings,
    compiled_text_writer,
)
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


async def _round(
    settings: MqttSettings, svc, *, compiled: bool = False
) -> tuple[dict, list[tuple[str, dict]]]:
    """One telemetry round published by a bridge (its fleet message's numbers written by
    numpy, or ``compiled`` by :mod:`gcs.service.textjit` as ``run()`` loads it where
    numba imports); every message a subscriber got."""
    bridge = MqttBridge(settings, svc)
    if compiled:
        bridge.text_writer = compiled_text_writer()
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


KEYS = ("t_s", "sysid", "position_m", "velocity_mps", "heading_deg", "speed_mps", "link_age_s")


def _columns(rows: list[dict]) -> dict:
    """The fleet message of these per-vehicle messages: a column per key."""
    return {k: [m[k] for m in rows] for k in KEYS}


def _check_against_state(doc: dict, svc) -> None:
    """A fleet message read as arrays holds the service's state of the heard vehicles
    with finite states, rounded as documented (docs/mqtt.md)."""
    vs = svc.status().vehicles
    ok = np.isfinite(vs.sample_time_s) & np.isfinite(vs.position_m).all(axis=1)
    ok &= np.isfinite(vs.velocity_mps).all(axis=1)
    assert list(doc) == list(KEYS)
    np.testing.assert_array_equal(np.asarray(doc["sysid"]), vs.sysid[ok])
    pos = np.asarray(doc["position_m"])
    vel = np.asarray(doc["velocity_mps"])
    assert pos.shape == vel.shape == (ok.sum(), 3)
    np.testing.assert_allclose(pos, vs.position_m[ok], rtol=0, atol=5e-4 + 1e-9)
    np.testing.assert_allclose(vel, vs.velocity_mps[ok], rtol=0, atol=5e-4 + 1e-9)
    np.testing.assert_allclose(np.asarray(doc["t_s"]), vs.sample_time_s[ok], rtol=0, atol=5e-7)
    v = vs.velocity_mps[ok]
    heading = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    np.testing.assert_allclose(np.asarray(doc["heading_deg"]), heading, rtol=0, atol=5e-3 + 1e-9)
    speed = np.hypot(v[:, 0], v[:, 1])
    np.testing.assert_allclose(np.asarray(doc["speed_mps"]), speed, rtol=0, atol=5e-4 + 1e-9)
    age = np.asarray(doc["link_age_s"])
    assert (age >= 0).all()
    np.testing.assert_allclose(age, np.maximum(vs.link_age_s[ok], 0), rtol=0, atol=5e-5 + 1e-9)


def _settings(layout: str) -> MqttSettings:
    return MqttSettings("127.0.0.1", 1883, "tele" + uuid.uuid4().hex[:8], telemetry=layout)


@pytest.mark.parametrize(("layout", "n"), [("vehicle", 7), ("fleet", 7), ("both", 7)])
def test_each_layout_publishes_what_the_bridge_says(layout, n):
    s = _settings(layout)
    svc = _service(n)
    want, got = asyncio.run(_round(s, svc))
    assert len(want) == n
    per = {t: m for t, m in got if t != f"{s.prefix}/telemetry"}
    fleet = [m for t, m in got if t == f"{s.prefix}/telemetry"]
    if layout in ("vehicle", "both"):
        assert per == {f"{s.prefix}/telemetry/{k}": m for k, m in want.items()}
    else:
        assert per == {}
    if layout in ("fleet", "both"):
        assert len(fleet) == 1
        assert fleet[0] == _columns(want.values())
        _check_against_state(fleet[0], svc)
    else:
        assert fleet == []


def test_auto_is_per_vehicle_for_small_fleets_and_one_message_above(caplog):
    assert _settings("auto").telemetry_topics(FLEET_TELEMETRY_ABOVE) == (True, False)
    assert _settings("auto").telemetry_topics(FLEET_TELEMETRY_ABOVE + 1) == (False, True)
    n = FLEET_TELEMETRY_ABOVE + 20
    s = _settings("auto")
    svc = _service(n)
    want, got = asyncio.run(_round(s, svc))
    assert [t for t, _ in got] == [f"{s.prefix}/telemetry"]
    assert got[0][1] == _columns(want.values()) and len(want) == n
    _check_against_state(got[0][1], svc)


def _halfway_service(n: int, seed: int) -> FormationService:
    """``n`` vehicles (250 a link, as tests/test_service_loops.py's fleets) whose states
    have numbers on rounding halves, where numpy's own rounding differs from Python's."""
    from test_service_loops import _scenario
    from test_telemetry_json import _halfway

    rng = np.random.default_rng(seed)
    svc = FormationService(_scenario(n, seed), ServiceOptions(), SimClock(0.02))
    state = np.column_stack(
        [
            _halfway(rng, 3 * n, 3, 500).reshape(n, 3),
            _halfway(rng, 3 * n, 3, 8).reshape(n, 3),
        ]
    )
    svc.tracks.add_many(np.arange(n), _halfway(rng, n, 6, 100) + 100, state)
    return svc


@pytest.mark.parametrize("compiled", [False, True])
def test_the_fleet_message_is_the_vehicles_messages_value_for_value(compiled):
    """Both layouts through the broker: the fleet message's rows are the per-vehicle
    messages, in the same JSON text, and hold the service's state; numbers written by
    numpy or by the compiled writer."""
    n = 250  # (one link: a sysid per vehicle, so a topic per vehicle)
    svc = _halfway_service(n, 3)
    s = _settings("both")
    want, got = asyncio.run(_round(s, svc, compiled=compiled))
    per = {int(t.rsplit("/", 1)[-1]): m for t, m in got if t != f"{s.prefix}/telemetry"}
    (fleet,) = [m for t, m in got if t == f"{s.prefix}/telemetry"]
    assert len(per) == n and per == want
    rows = [per[k] for k in fleet["sysid"]]
    for k in KEYS:
        assert json.dumps(fleet[k]) == json.dumps([m[k] for m in rows]), k
    _check_against_state(fleet, svc)


def test_a_thousand_vehicles_arrive_in_one_message_that_numpy_reads():
    n = 1000
    svc = _halfway_service(n, 4)
    s = _settings("auto")
    _, got = asyncio.run(_round(s, svc, compiled=True))
    assert [t for t, _ in got] == [f"{s.prefix}/telemetry"]
    doc = got[0][1]
    assert np.asarray(doc["position_m"]).shape == (n, 3)
    # (the per-vehicle objects in fleet order: sysids repeat across links)
    assert doc == _columns([m for _, m in MqttBridge(s, svc).telemetry()])
    _check_against_state(doc, svc)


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
    assert fleet == [_columns(want.values())]
    _check_against_state(fleet[0], svc)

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


def test_the_telemetrys_read_is_the_status_vehicles_columns(tmp_path):
    """The bridge reads ``kinematics()`` (not the whole ``status()``): the same five
    columns as the status's vehicles, for the service (links in a hostile state) and for
    the agents' supervisor, whose status is built another way."""
    from test_service_loops import _linked_service
    from test_supervisor_parts import _supervisor

    svc = _linked_service(120, 0)
    sc, clock, sup = _supervisor(tmp_path)
    x0 = np.array(sc.initial_state)
    sup.tracks.add(0, 99.5, x0[0])
    sup.tracks.add(2, 99.75, x0[2] + 0.1)
    clock.set(101.0)
    for owner in (svc, sup):
        k, vs = owner.kinematics(), owner.status().vehicles
        for col in ("sysid", "sample_time_s", "position_m", "velocity_mps", "link_age_s"):
            np.testing.assert_array_equal(getattr(k, col), getattr(vs, col), err_msg=col)
    heard = np.isfinite(sup.kinematics().position_m).all(axis=1).tolist()
    assert heard == [i in (0, 2) for i in range(sc.n)]
    np.testing.assert_allclose(sup.kinematics().link_age_s[[0, 2]], [1.5, 1.25])
