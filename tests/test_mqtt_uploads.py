"""Hostile mission uploads to a flying service never stall the control loop.

The SITL fleet, link emulator and service fly in this process with the MQTT control plane
on the Mosquitto broker at 127.0.0.1:1883. During each hostile upload (alias bomb, deep
nesting, 1000 vehicles, a 300 KB list, a 10 MB comment, non-UTF-8, python tags) the
largest gap between two setpoints arriving at any vehicle stays below 2 control periods,
the ack names the reason, and the daemon's memory does not balloon.

Why measured this way: the gaps are taken on the vehicle side (when the simulated vehicle
receives a SET_POSITION_TARGET_LOCAL_NED) in *wall* time. Sim time would hide a stall of
the whole process (the in-process fleet's clock pauses with it and re-anchors), and the
service's own send times would not show a setpoint held up behind a blocked loop. The
mission flies at dt = 200 ms at real-time speed, so 2 control periods are 400 ms of wall
time: above the scheduling noise of a loaded 2-core machine (the baseline gap with six
other test runs beside it is 210-250 ms; at dt = 100 ms the 10 MB upload, which loads both
cores through the broker, came within 20 ms of the bound), and an order below the
1.8-21 s stalls the same uploads caused when validated on the loop. The attacker is a
separate process (``mosquitto_pub``), as it would be, so its own publishing of 10 MB does
not load the daemon's process.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import itertools
import re
import shutil
import socket
import time
import uuid
from dataclasses import replace

import pytest
from network_helpers import MISSIONS, near_formation, run, section4

from gcs.core.scenario import with_overrides
from gcs.service.mqtt import DEFAULT_MAX_UPLOAD_BYTES, MqttSettings
from gcs.service.upload import upload

# long wall-clock flights: bounded above the 120 s default for a loaded machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
DT = 0.2
SPEED = 1.0
SETPOINT_MSGID = 84  # SET_POSITION_TARGET_LOCAL_NED


def broker_up(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
        return True
    return False


def mission_text(**changes: str) -> str:
    text = (MISSIONS / "paper-section4.yaml").read_text()
    text = text.replace("  dt: 0.01 ", f"  dt: {DT:g} ")
    for old, new in changes.items():
        text = text.replace(old, new)
    return text


def alias_bomb() -> bytes:
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for k, prev in zip("bcdefghi", "abcdefgh", strict=True):
        lines.append(f"{k}: &{k} [" + ",".join([f"*{prev}"] * 9) + "]")
    return ("\n".join(lines) + "\n").encode()


def thousand_vehicles() -> bytes:
    text = mission_text()
    rows = "".join(
        f"    - {{id: {i}, position: [{i}, 0, 300], speed: 50, heading_deg: 0}}\n"
        for i in range(1, 1001)
    )
    offsets = "".join(f"    {i}: [{-i}, 0, 0]\n" for i in range(1, 1001))
    text = re.sub(r"(?ms)^  vehicles:.*?\n\n", "  vehicles:\n" + rows + "\n", text)
    text = re.sub(r"(?ms)^  arrowhead:\n.*?\n\n", "  arrowhead:\n" + offsets + "\n", text)
    return text.encode()


HOSTILE = [
    ("alias bomb", alias_bomb(), "invalid", "aliases expanded"),
    ("deep nesting", b"x: " + b"[" * 50_000 + b"]" * 50_000, "invalid", "nesting"),
    ("1000 vehicles", thousand_vehicles(), "invalid", "fleet.vehicles"),
    ("300 KB list", b"x: [" + b"1," * 150_000 + b"1]\n", "too_large", "bytes; at most"),
    ("10 MB comment", b"# " + b"x" * 10_000_000 + b"\n", "too_large", "bytes; at most"),
    (
        "not UTF-8",
        mission_text().encode().replace(b"arrowhead", b"arr\xffhead", 1),
        "not_utf8",
        "0xff",
    ),
    (
        "python tags",
        b"name: !!python/object/apply:os.system ['touch /tmp/pwned']\n",
        "invalid",
        "unsupported YAML tag",
    ),
]


def rss_mb() -> float:
    for line in open("/proc/self/status").read().splitlines():  # noqa: SIM115
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.fixture(scope="module")
def broker():
    if shutil.which("mosquitto_pub") is None:
        pytest.fail("mosquitto_pub is not installed (.ci/run installs the mosquitto clients)")
    if not broker_up(1883):
        pytest.fail("the Mosquitto broker on 127.0.0.1:1883 is not running (.ci/run starts it)")
    return "127.0.0.1"


async def attack(bridge, data: bytes, fleet: str, tmp_path) -> dict | None:
    """Publish ``data`` from another process; the daemon's ack for it (None after 30 s)."""
    path = tmp_path / "payload"
    path.write_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    proc = await asyncio.create_subprocess_exec(
        "mosquitto_pub", "-h", "127.0.0.1", "-p", "1883", "-q", "1",
        "-t", f"formation/{fleet}/mission/upload", "-f", str(path),
    )  # fmt: skip
    try:
        async with asyncio.timeout(30):
            await proc.wait()
            while not any(a["sha256"] == digest for a in bridge.acks):  # noqa: ASYNC110
                await asyncio.sleep(0.05)
    except TimeoutError:
        return None
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    return next(a for a in bridge.acks if a["sha256"] == digest)


def test_hostile_uploads_do_not_stall_setpoints_and_are_refused_with_a_reason(broker, tmp_path):
    assert len(HOSTILE[0][1]) < 500
    assert len(HOSTILE[1][1]) > 100_000 and len(HOSTILE[3][1]) > 300_000
    assert len(HOSTILE[2][1]) < DEFAULT_MAX_UPLOAD_BYTES  # the 1000 vehicles reach the worker
    fleet = f"hostile-{uuid.uuid4().hex[:8]}"
    settings = MqttSettings(broker, 1883, fleet)
    base = replace(near_formation(section4()), dt=DT)
    sc = with_overrides(base, duration=120.0)
    url = f"mqtt://{broker}:1883"
    arrivals: list[tuple[float, int]] = []
    windows: dict[str, tuple[float, float]] = {}
    acks: dict[str, dict | None] = {}
    out: dict = {}

    def setpoint_in(data: bytes) -> bool:
        i = 0
        while i + 10 <= len(data) and data[i] == 0xFD:
            if data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16 == SETPOINT_MSGID:
                return True
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        return False

    async def probe(engine, svc, clock):
        receive = engine.receive_from  # the UDP server's entry point

        def spy(k: int, datagram: bytes, peer=None):
            if setpoint_in(bytes(datagram)):
                arrivals.append((time.monotonic(), k))
            return receive(k, datagram, peer)

        engine.receive_from = spy
        while svc.t0 is None:
            await clock.sleep(0.2)
        await clock.sleep(3.0)
        t0 = time.monotonic()
        await clock.sleep(4.0)
        windows["baseline"] = (t0, time.monotonic())
        out["rss_before"] = rss_mb()
        for name, data, _, _ in HOSTILE:
            t0 = time.monotonic()
            acks[name] = await attack(svc.mqtt, data, fleet, tmp_path)
            windows[name] = (t0, time.monotonic() + 0.2)
            await asyncio.sleep(0.3)
        out["rss_after"] = rss_mb()
        good = mission_text(
            **{"name: paper-section4": "name: after-the-attack", "duration: 150": "duration: 4"}
        )
        acks["good"] = await upload(good.encode(), url, fleet, timeout=30.0)
        out["connects"] = svc.mqtt.connects
        out["upload_connects"] = svc.mqtt.receiver.connects
        out["uploads"] = dict(svc.mqtt.uploads)
        await clock.sleep(1.0)  # the switch takes effect at a control tick
        out["mission_after"] = svc.scenario.name
        await clock.sleep(1.0)

    res, _ = run(sc, probe=probe, speed=SPEED, mqtt=settings)

    period = DT / SPEED
    gaps = {}
    for name, (a, b) in windows.items():
        worst = 0.0
        for k in range(sc.n):
            ts = [t for t, j in arrivals if j == k]
            before = [t for t in ts if t < a]
            inside = [t for t in ts if a <= t <= b]
            seq = before[-1:] + inside
            assert inside, (name, k)
            worst = max(worst, *(y - x for x, y in itertools.pairwise(seq)), b - seq[-1])
        gaps[name] = worst
    print("largest setpoint gap per window (ms):", {k: round(1e3 * v) for k, v in gaps.items()})
    print("daemon RSS (MB):", out["rss_before"], "->", out["rss_after"])
    for name, _, reason, needle in HOSTILE:
        ack = acks[name]
        assert ack is not None, f"{name}: no ack"
        assert ack["accepted"] is False and ack["reason"] == reason, (name, ack)
        assert any(needle in e for e in ack["errors"]), (name, ack["errors"][:3])
        assert gaps[name] < 2 * period, (name, gaps)
    assert acks["good"] is not None and acks["good"]["accepted"], acks["good"]
    assert out["mission_after"] == "after-the-attack"
    assert out["connects"] == 1  # the broker never dropped the daemon's sessions
    assert out["upload_connects"] == 1
    assert out["uploads"]["accepted"] == 1
    assert out["uploads"]["invalid"] == 4 and out["uploads"]["too_large"] == 2
    assert out["rss_after"] - out["rss_before"] < 64, out
    assert res.extra["mission_switches"][0]["mission"] == "after-the-attack"
