"""The compose profile ``agents`` (issue 14): six `gcs agent` containers beside one SITL
fleet, split across two Mosquitto brokers bridged together — checked without a docker
engine (there is none on the machine this was written on).

* The profile's services: every agent command parses with the real `gcs` parser, flies the
  mounted mission (valid) as one vehicle, each vehicle exactly once, on the port the fleet
  sends it to (shared network namespace: 127.0.0.1:14540+k-1), and the agents are split
  across the two brokers; the start service's command parses with its own parser and
  names the agents' fleet.
* The bridge: broker-a.conf and broker-b.conf run in two real ``mosquitto`` processes on
  loopback (only the listener ports and the bridge's address localized): a state
  published on either broker reaches a subscriber on the other exactly once (no loop),
  the retained start and statuses reach a late subscriber across the bridge, and topics
  outside the fleet's agent tree stay on their broker.
"""

from __future__ import annotations

import asyncio
import re
import shutil
import subprocess
import time

import aiomqtt
import pytest
from network_helpers import free_port_block
from test_docker_compose import DOCKER, ROOT, load_compose, map_paths, mount_paths, option

from gcs.agent import start as agent_start
from gcs.cli import build_parser
from gcs.mission import load_mission

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


@pytest.fixture(scope="module")
def profile() -> dict:
    everything = load_compose(("agents",))["services"]
    return {k: v for k, v in everything.items() if "agents" in v.get("profiles", ())}


def _agents(profile: dict) -> dict[str, dict]:
    return {k: v for k, v in profile.items() if re.fullmatch(r"agent-\d+", k)}


def test_the_default_stack_is_unchanged_by_the_profile():
    default = load_compose()["services"]
    assert set(default) == {"mosquitto", "service", "linkemu", "fleet"}


def test_the_agents_fly_each_vehicle_once_split_across_two_brokers(profile):
    agents = _agents(profile)
    fleet_cmd = profile["agents-fleet"]["command"]
    assert fleet_cmd[0] == "vehicle_sim"
    target_host, target_port = option(fleet_cmd, "--target").split(":")
    mission = map_paths([option(fleet_cmd, "--mission")], mount_paths(profile["agents-fleet"]))[0]
    sc = load_mission(mission)
    seen, brokers, fleets = set(), {}, set()
    for name, svc in agents.items():
        assert svc["network_mode"] == "service:agents-fleet", name  # beside its autopilot
        assert "networks" not in svc, name  # compose refuses both
        argv = map_paths(svc["command"], mount_paths(svc))
        args = build_parser().parse_args(argv[1:])  # SystemExit(2) on a wrong flag
        assert args.command == "agent" and args.forever
        assert option(svc["command"], "--mission") == option(fleet_cmd, "--mission")
        k = args.vehicle
        assert k in sc.vehicle_ids and k not in seen, name
        seen.add(k)
        host, port = args.mavlink.removeprefix("udpin://").split(":")
        assert host == target_host == "127.0.0.1"
        assert int(port) == int(target_port) + sc.vehicle_ids.index(k)
        broker = re.fullmatch(r"mqtt://([\w-]+):1883", args.mqtt).group(1)
        assert broker in profile and profile[broker]["image"].startswith("eclipse-mosquitto")
        brokers.setdefault(broker, []).append(k)
        fleets.add(args.fleet)
        assert option(svc["command"], "--speed") == option(fleet_cmd, "--speed")
        deps = svc["depends_on"]
        assert "agents-fleet" in deps and broker in deps
    assert seen == set(sc.vehicle_ids)
    assert set(brokers) == {"broker-a", "broker-b"} and all(len(v) == 3 for v in brokers.values())
    # edges cross the split (1 hears 6, 4 hears 3): the bridge is needed, not decoration
    where = {k: b for b, ks in brokers.items() for k in ks}
    ids = sc.vehicle_ids
    assert any(where[ids[s]] != where[ids[d]] for s, d in sc.links)
    (fleet,) = fleets
    start = profile["agents-start"]["command"]
    assert start[0] == "gcs.agent.start"
    sargs = agent_start.build_parser().parse_args(
        map_paths(start[1:], mount_paths(profile["agents-start"]))
    )
    assert sargs.fleet == fleet and sargs.speed == float(option(fleet_cmd, "--speed"))
    load_mission(sargs.mission)
    # broker B bridges exactly this fleet's agent tree to broker A
    conf = (DOCKER / "agents" / "broker-b.conf").read_text()
    assert re.search(r"^address broker-a:1883$", conf, re.M)
    assert re.search(rf"^topic formation/{fleet}/agents/# both 0$", conf, re.M)
    for b in ("broker-a", "broker-b"):
        (src,) = [v["source"] for v in profile[b]["volumes"]]
        assert (DOCKER / src).resolve().is_file()


# -- the bridge, with the real mosquitto ---------------------------------------------------
def _conf(name: str, port: int, a_port: int, tmp) -> str:
    text = (DOCKER / "agents" / f"{name}.conf").read_text()
    text = re.sub(r"^listener 1883$", f"listener {port} 127.0.0.1", text, flags=re.M)
    text = re.sub(r"^address broker-a:1883$", f"address 127.0.0.1:{a_port}", text, flags=re.M)
    assert f"listener {port} " in text
    path = tmp / f"{name}.conf"
    path.write_text(text)
    return str(path)


def _up(port: int, proc, timeout: float = 10.0) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "mosquitto exited"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError("mosquitto did not listen")


async def _collect(port: int, topics, n: int, wait: float, out: list, ready: asyncio.Event):
    async with aiomqtt.Client("127.0.0.1", port) as c:
        for t in topics:
            await c.subscribe(t)
        ready.set()
        try:
            async with asyncio.timeout(wait):
                async for m in c.messages:
                    out.append((str(m.topic), bytes(m.payload), m.retain))
                    if len(out) >= n:
                        return
        except TimeoutError:
            return


async def _bridge_checks(a: int, b: int) -> None:
    # the bridge is up once a message crosses it: probe with statuses until one does
    fleet = "agents"
    tree = f"formation/{fleet}/agents"
    deadline = time.monotonic() + 15
    while True:
        got: list = []
        ready = asyncio.Event()
        sub = asyncio.create_task(_collect(a, [f"{tree}/+/probe"], 1, 0.5, got, ready))
        await ready.wait()
        async with aiomqtt.Client("127.0.0.1", b) as pub:
            await pub.publish(f"{tree}/9/probe", b"x")
        await sub
        if got:
            break
        assert time.monotonic() < deadline, "the bridge never carried a message"
    for src, dst in ((b, a), (a, b)):
        got, ready = [], asyncio.Event()
        sub = asyncio.create_task(
            _collect(dst, [f"{tree}/+/state", f"formation/{fleet}/state"], 10, 1.5, got, ready)
        )
        await ready.wait()
        async with aiomqtt.Client("127.0.0.1", src) as pub:
            for k in range(3):
                await pub.publish(f"{tree}/4/state", bytes([k]) * 68)
            await pub.publish(f"formation/{fleet}/state", b"central")  # not the agents' tree
        await sub
        assert [p for _, p, _ in got] == [bytes([k]) * 68 for k in range(3)], (src, dst, got)
    # once each on the broker it was published to (a loop would echo it back)
    got, ready = [], asyncio.Event()
    sub = asyncio.create_task(_collect(a, [f"{tree}/+/state"], 10, 1.5, got, ready))
    await ready.wait()
    async with aiomqtt.Client("127.0.0.1", a) as pub:
        await pub.publish(f"{tree}/1/state", b"once")
    await sub
    assert [p for _, p, _ in got] == [b"once"]
    # retained start on A, a status on B: a late subscriber on the other broker gets them
    async with aiomqtt.Client("127.0.0.1", a) as pub:
        await pub.publish(f"{tree}/start", b'{"t0_unix": 1}', qos=1, retain=True)
    async with aiomqtt.Client("127.0.0.1", b) as pub:
        await pub.publish(f"{tree}/5/status", b'{"mode": "flying"}', qos=1, retain=True)
    await asyncio.sleep(0.5)
    for port, topic, body in ((b, "start", b'{"t0_unix": 1}'), (a, "5/status", b'{"mode"')):
        got, ready = [], asyncio.Event()
        await _collect(port, [f"{tree}/{topic}"], 1, 3.0, got, ready)
        assert got and got[0][1].startswith(body) and got[0][2], (port, topic, got)


@pytest.mark.timeout(60)
def test_the_two_brokers_bridge_the_fleet_both_ways(tmp_path):
    base = free_port_block(2)
    a, b = base, base + 1
    procs = []
    try:
        for name, port in (("broker-a", a), ("broker-b", b)):
            log = (tmp_path / f"{name}.log").open("w")
            procs.append(
                subprocess.Popen(
                    [MOSQUITTO, "-c", _conf(name, port, a, tmp_path)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    cwd=ROOT,
                )
            )
            _up(port, procs[-1])
        asyncio.run(_bridge_checks(a, b))
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
