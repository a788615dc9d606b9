"""The MQTT control plane against the real Mosquitto broker on 127.0.0.1:1883 (a private
broker for the restart test), with the SITL fleet, link emulator and service in flight."""

import asyncio
import contextlib
import json
import shutil
import socket
import subprocess
import time
import uuid

import aiomqtt
import ports
import pytest
from network_helpers import MISSIONS, near_formation, run, section4

from gcs.core.scenario import with_overrides
from gcs.service.mqtt import MqttSettings
from gcs.service.upload import upload

# wall-clock flights against a real broker: under busy 2 with two pytest workers one took
# longer than the 120 s default (the thread timeout then ends the whole worker)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(360)]
SPEED = 3.0
TELEMETRY_KEYS = {
    "t_s",
    "sysid",
    "position_m",
    "velocity_mps",
    "heading_deg",
    "speed_mps",
    "link_age_s",
}
METRICS_KEYS = {
    "t_s",
    "formation_error_m",
    "velocity_error_mps",
    "altitude_error_m",
    "topology",
    "links",
    "edges",
    "telemetry_rejected",
    "setpoints_guarded",
}


def broker_up(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
        return True
    return False


def new_mission_text(duration: float) -> str:
    """The reconfiguration mission's second formation as a mission of its own."""
    text = (MISSIONS / "paper-reconfigure.yaml").read_text()
    head, _, tail = text.partition("events:")
    tail = tail[tail.index("simulation:") :]
    text = head + tail
    text = text.replace("name: paper-reconfigure", "name: uploaded-line-abreast")
    text = text.replace("duration: 200", f"duration: {duration:g}")
    import re

    return re.sub(r"(?m)^initial_formation: \S+", "initial_formation: line-abreast", text)


@pytest.fixture(scope="module")
def broker():
    if not broker_up(1883):
        pytest.fail("the Mosquitto broker on 127.0.0.1:1883 is not running (.ci/run starts it)")
    return "127.0.0.1"


def test_uploads_acks_telemetry_and_metrics_in_flight(broker):
    fleet = f"test-{uuid.uuid4().hex[:8]}"
    settings = MqttSettings(broker, 1883, fleet)
    sc = with_overrides(near_formation(section4()), duration=200.0)
    url = f"mqtt://{broker}:1883"
    got: dict = {"telemetry": {}, "metrics": [], "state": []}

    async def probe(engine, svc, clock):
        async with aiomqtt.Client(broker, 1883) as c:
            await c.subscribe(f"formation/{fleet}/#", qos=1)

            async def listen():
                async for m in c.messages:
                    topic = str(m.topic)
                    if topic.endswith("/mission/upload"):
                        continue  # YAML, not JSON
                    body = json.loads(bytes(m.payload))
                    if "/telemetry/" in topic:
                        got["telemetry"].setdefault(body["sysid"], []).append((clock.now(), body))
                    elif topic.endswith("/metrics"):
                        got["metrics"].append((clock.now(), body))
                    elif topic.endswith("/state"):
                        got["state"].append(body)

            task = asyncio.create_task(listen())
            try:
                while svc.t0 is None:
                    await clock.sleep(0.2)
                await clock.sleep(3.0)
                bad = (
                    (MISSIONS / "paper-section4.yaml")
                    .read_text()
                    .replace("gains: {k1: 0.6", "gains: {k7: 1, k1: 0.6")
                )
                got["bad_ack"] = await upload(bad.encode(), url, fleet)
                got["mission_after_bad"] = svc.scenario.name
                await clock.sleep(3.0)
                got["good_ack"] = await upload(new_mission_text(40.0).encode(), url, fleet)
                await clock.sleep(5.0)
            finally:
                task.cancel()

    res, _ = run(sc, probe=probe, speed=SPEED, mqtt=settings)

    bad = got["bad_ack"]
    assert bad is not None and bad["accepted"] is False
    line = next(
        i
        for i, t in enumerate((MISSIONS / "paper-section4.yaml").read_text().splitlines(), 1)
        if "gains:" in t
    )
    assert any(f":{line}: gains.k7: unknown key" in e for e in bad["errors"]), bad["errors"]
    assert got["mission_after_bad"] == sc.name  # the flight went on unchanged
    good = got["good_ack"]
    assert good is not None and good["accepted"] and good["mission"] == "uploaded-line-abreast"
    # the fleet flew the new formation: the run ended with the uploaded mission
    assert [s["mission"] for s in res.extra["mission_switches"]] == ["uploaded-line-abreast"]
    assert res.scenario.name == "uploaded-line-abreast"
    switch_t = res.extra["mission_switches"][0]["t"]
    err_after = res.formation_error[res.times > switch_t]
    assert err_after.max() > 10  # the new offsets were far from the old formation
    assert err_after[-1] < 0.05 * err_after.max()
    # telemetry ~5 Hz per vehicle, metrics ~2 Hz, per second of the service's (sim) clock,
    # which paces the publish loop (at 3x: 15 Hz and 6 Hz of wall time)
    assert set(got["telemetry"]) == set(sc.vehicle_ids)
    for vid, rows in got["telemetry"].items():
        assert set(rows[-1][1]) == TELEMETRY_KEYS
        span = rows[-1][0] - rows[0][0]
        assert 3.5 < len(rows) / span < 6.5 or span < 1, (vid, len(rows), span)
        assert len(rows[-1][1]["position_m"]) == 3
    mt = got["metrics"]
    assert set(mt[-1][1]) == METRICS_KEYS
    assert 1.5 < len(mt) / (mt[-1][0] - mt[0][0]) < 2.6
    assert {e["from"] for e in mt[-1][1]["edges"]} <= set(sc.vehicle_ids)
    assert got["state"][-1]["status"] == "online"
    assert set(got["state"][-1]["vehicles_online"]) == set(sc.vehicle_ids)


def free_port() -> int:
    return ports.free_port_block(1, tcp=True)  # (tests/ports.py: no race with port 0)


CONVERGED_BY = 50.0
"""Mission time (s) the broker-restart flight flies at least: long enough to converge."""


def test_broker_restart_mid_flight_reconnects_and_telemetry_resumes():
    exe = shutil.which("mosquitto")
    if exe is None:
        pytest.fail("mosquitto is not installed (.ci/run installs it)")
    port = free_port()

    def start():
        return subprocess.Popen(
            [exe, "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

    broker = start()
    for _ in range(50):
        if broker_up(port):
            break
        time.sleep(0.1)
    fleet = f"restart-{uuid.uuid4().hex[:8]}"
    seen = {"before": 0, "after": 0}
    # a ceiling: the probe ends the flight once it has seen the reconnect (about 20
    # mission s after takeover on a quiet machine) and the mission has flown CONVERGED_BY,
    # 50 s instead of the 75 s the flight always lasted. On a loaded machine the bridge's
    # jittered backoff (0.5 s doubling) may reach the restarted broker several wall
    # seconds late: the flight then goes on, up to this duration, until it has.
    sc = with_overrides(near_formation(section4()), duration=90.0)

    async def probe(engine, svc, clock):
        nonlocal broker

        async def count(key, seconds):
            """Telemetry messages until 11 have come or ``seconds`` of wall time: a fixed
            1 s window saw 6 at load 12, where the flight ran at a fraction of its 3x."""
            async with aiomqtt.Client("127.0.0.1", port) as c:
                await c.subscribe(f"formation/{fleet}/telemetry/#")
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(seconds):
                        async for _ in c.messages:
                            seen[key] += 1
                            if seen[key] > 10:
                                break

        async def wait_up():
            for _ in range(100):
                if await asyncio.to_thread(broker_up, port):
                    return
                await asyncio.sleep(0.1)

        while svc.t0 is None:
            await clock.sleep(0.2)
        await count("before", 20.0)
        broker.terminate()
        await asyncio.to_thread(broker.wait, 5)  # not on the loop: the flight goes on
        seen["down_at"] = svc.mission_time()
        await clock.sleep(6.0)  # the flight goes on without a broker
        assert not svc.mqtt.connected  # the bridge noticed the lost broker
        broker = start()
        await wait_up()
        # the bridge reconnects on its own (bounded: the flight is 25 wall s long)
        async with asyncio.timeout(12.0):
            while svc.mqtt.connects < 2 or not svc.mqtt.connected:  # noqa: ASYNC110
                await asyncio.sleep(0.1)
        seen["reconnected_at"] = svc.mission_time()
        await count("after", 20.0)
        seen["connects"] = svc.mqtt.connects
        # the undisturbed flight's formation: the offline simulator's error from this start
        # is 0.077 m at 50 s, below the 0.5 m asserted (0.66 m at 30 s, 13 m at 5 s)
        while svc.mission_time() < CONVERGED_BY:
            await clock.sleep(0.5)
        seen["stopped_at"] = svc.mission_time()
        svc.request_stop("the test has seen the reconnect")

    try:
        res, _ = run(sc, probe=probe, speed=SPEED, mqtt=MqttSettings("127.0.0.1", port, fleet))
    finally:
        broker.terminate()
        broker.wait(timeout=5)
    assert seen["before"] > 10 and seen["after"] > 10, seen
    assert seen["connects"] >= 2
    assert seen["stopped_at"] >= CONVERGED_BY and res.times[-1] > CONVERGED_BY - 5.0
    assert res.summary()["formation_error_m"] < 0.5  # the flight was not disturbed
    assert res.extra["skipped_ticks"] < 20


def test_a_restarted_daemon_resumes_the_persisted_mission(tmp_path):
    from network_helpers import free_port_block

    from gcs.mission import load_mission, load_mission_text
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock
    from vehicle_sim.engine import FleetConfig, SitlEngine
    from vehicle_sim.server import SitlServer

    sc = with_overrides(near_formation(section4()), duration=60.0)
    base = free_port_block(sc.n)
    text = new_mission_text(60.0)
    out = {}

    async def main():
        clock = SimClock(sc.dt, speed=SPEED)
        engine = SitlEngine(FleetConfig.from_scenario(sc), clock)
        server = SitlServer(engine, target=("127.0.0.1", base))
        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run(), name="sitl")
            first = FormationService(
                sc, ServiceOptions(base_port=base, hold_on_exit=False, run_dir=tmp_path), clock
            )
            task = tg.create_task(first.run(), name="service-1")
            while first.t0 is None:
                await clock.sleep(0.2)
            await clock.sleep(2.0)
            first.switch_mission(load_mission_text(text, "mqtt"), text)  # as an upload does
            await clock.sleep(10.0)
            task.cancel()  # crash
            with contextlib.suppress(asyncio.CancelledError):
                await task
            progress = json.loads((tmp_path / "progress.json").read_text())
            out["progress"] = progress
            persisted = load_mission(tmp_path / "mission.yaml")
            second = FormationService(
                persisted,
                ServiceOptions(
                    base_port=base, run_dir=tmp_path, start_mission_time=progress["mission_time_s"]
                ),
                clock,
            )
            out["second"] = second
            out["result"] = await second.run()
            server.stop()

    asyncio.run(main())
    progress = out["progress"]
    assert progress["mission"] == "uploaded-line-abreast"
    assert 8.0 < progress["mission_time_s"] < 11.0
    res = out["result"]
    assert res.scenario.name == "uploaded-line-abreast"
    assert out["second"].tau0 == pytest.approx(progress["mission_time_s"])
    # it flew the rest of the persisted mission (60 s in all), not a fresh one
    flown = res.times[-1]
    assert flown == pytest.approx(60.0 - progress["mission_time_s"], abs=1.0)
    assert res.formation_error[-1] < 0.1 * res.formation_error.max()
