"""`gcs serve --agents` as a process, without vehicles: it takes an upload through the
service's intake (a bad one refused with its errors), waits for the mission's agents,
publishes the retained mission message with one mission time 0 (which an agent of that
mission takes and an agent of another refuses), holds no UDP socket (no MAVLink: it
commands no vehicle), and on SIGTERM exits within 3 s with its summary written."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import aiomqtt
import pytest
from agent_helpers import Processes, fleet_name, start_broker, wait_for
from network_helpers import MISSIONS, free_port_block

from gcs.agent.mission_msg import MissionGate, MissionRefusedError, decode_mission
from gcs.service.upload import upload

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()


def udp_sockets(pid: int) -> list[str]:
    """The UDP sockets (IPv4 and IPv6) process ``pid`` holds open, as /proc lines."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    found = []
    for table in ("udp", "udp6", "raw", "raw6"):
        with open(f"/proc/{pid}/net/{table}") as f:
            for line in f.readlines()[1:]:
                if line.split()[9] in inodes:
                    found.append(f"{table}: {line.strip()}")
    return found


async def _retained(port: int, topic: str, timeout: float = 20.0) -> bytes:
    async with aiomqtt.Client("127.0.0.1", port) as c:
        await c.subscribe(topic, qos=1)
        async with asyncio.timeout(timeout):
            async for m in c.messages:
                if m.payload:
                    return bytes(m.payload)
    raise AssertionError("unreachable")


async def _agents_online(port: int, fleet: str, ids) -> None:
    """Retained statuses as the agents publish them (what the supervisor waits for)."""
    async with aiomqtt.Client("127.0.0.1", port) as c:
        for v in ids:
            body = json.dumps({"status": "online", "vehicle": v, "mode": "engaging"})
            await c.publish(f"formation/{fleet}/agents/{v}/status", body, qos=1, retain=True)


@pytest.mark.timeout(90)
def test_serve_agents_takes_an_upload_gives_it_to_the_agents_and_commands_nothing(tmp_path):
    port = free_port_block(1)
    fleet = fleet_name()
    run = tmp_path / "run"
    url = f"mqtt://127.0.0.1:{port}"
    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        sup = procs.start(
            "serve",
            [sys.executable, "-m", "gcs", "serve", "--agents", "--mqtt", url, "--fleet", fleet,
             "--run-dir", str(run)],
        )  # fmt: skip
        ready = lambda: "taking mission uploads" in procs.log("serve")  # noqa: E731
        assert wait_for(ready, 60), procs.log("serve")

        bad = TEXT.replace("gains: {", "gainz: {")
        ack = asyncio.run(upload(bad.encode(), url, fleet, timeout=30))
        assert ack is not None and not ack["accepted"], ack
        assert any("gainz" in e for e in ack["errors"]), ack
        ack = asyncio.run(upload(TEXT.encode(), url, fleet, timeout=30))
        assert ack is not None and ack["accepted"] and ack["mission"] == "paper-section4", ack

        asyncio.run(_agents_online(port, fleet, range(1, 7)))
        t_ask = time.time()
        raw = asyncio.run(_retained(port, f"formation/{fleet}/agents/mission"))
        msg = decode_mission(raw)
        # mission time 0 a start lead (3 s) after it was published, on UNIX time (speed 1)
        assert t_ask - 5 < msg.t0_unix < time.time() + 3.5
        assert MissionGate(1, TEXT).check(raw).t0_unix == msg.t0_unix
        with pytest.raises(MissionRefusedError, match="not the one this agent flies"):
            MissionGate(1, OTHER).check(raw)
        # another mission is refused: before mission time 0 as not fitting the fleet in
        # flight; after it as a switch these stand-in agents (no law, no acks) never
        # acknowledge, cancelled for every agent (which one depends on the load)
        ack = asyncio.run(upload(OTHER.encode(), url, fleet, timeout=30))
        assert ack is not None and not ack["accepted"], ack
        assert ack["reason"] in ("fleet", "agents"), ack

        assert udp_sockets(sup.pid) == [], "the supervisor holds a UDP (MAVLink) socket"
        t = time.monotonic()
        sup.send_signal(signal.SIGTERM)
        code = sup.wait(10)
        took = time.monotonic() - t
        out = procs.log("serve")
        procs.procs.pop("serve")
    assert code == 128 + signal.SIGTERM, out
    assert took < 3.0, (took, out)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["vehicles"] == 6
    assert "stopped by SIGTERM" in out and "the agents fly on" in out
    assert (run / "flight.tlog").exists()


def test_serve_agents_needs_a_broker():
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "serve", "--agents", "--mission",
         str(MISSIONS / "paper-section4.yaml")],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert r.returncode == 2 and "--agents needs --mqtt URL" in r.stderr
