"""Processes for the agent tests: a simulated fleet, one `gcs agent` per vehicle, and an
MQTT observer of their states and statuses (the real broker on 127.0.0.1:1883 unless a
test starts its own)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import aiomqtt
import numpy as np

from gcs.agent.payload import PayloadError, decode
from gcs.core.metrics import formation_error
from gcs.core.scenario import Scenario
from gcs.core.tracks import TrackStore

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


def env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}


class Processes:
    """Children started by a test, all ended (TERM, then KILL) on exit."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        out = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen(cmd, env=env(), stdout=out, stderr=subprocess.STDOUT)
        out.close()
        self.procs[name] = p
        return p

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def tails(self, lines: int = 4) -> str:
        """The last ``lines`` lines of every child's log, and whether it still runs: what a
        failed wait shows besides the statuses."""
        out = []
        for name, p in self.procs.items():
            state = "running" if p.poll() is None else f"exited {p.returncode}"
            tail = self.log(name).splitlines()[-lines:]
            out.append(f"--- {name} ({state})\n" + "\n".join(tail))
        return "\n".join(out)

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc) -> None:
        # every child told at once, then waited for: agents command HOLD on SIGTERM (a
        # second or two each), which one after another cost a test ten seconds
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name in list(self.procs):
            self.stop(name, timeout=5.0)


def agent_cmd(mission: Path, vehicle: int, port: int, fleet: str, *extra):
    return [
        sys.executable,
        "-m",
        "gcs",
        "agent",
        "--mission",
        str(mission),
        "--vehicle",
        str(vehicle),
        "--mavlink",
        f"udpin://127.0.0.1:{port}",
        "--mqtt",
        os.environ.get("FORMATION_TEST_MQTT", "mqtt://127.0.0.1:1883"),
        "--fleet",
        fleet,
        *extra,
    ]


def fleet_cmd(mission: Path, base: int, *extra) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vehicle_sim",
        "--mission",
        str(mission),
        "--target",
        f"127.0.0.1:{base}",
        "--log-level",
        "WARNING",
        *extra,
    ]


def fleet_name() -> str:
    return "agents-" + uuid.uuid4().hex[:10]


class Observer:
    """Subscribes to every agent's state and status of ``fleet`` (a thread with its own
    event loop) and keeps the states in a track store by fleet index, times UNIX s."""

    def __init__(self, sc: Scenario, fleet: str, host: str = "127.0.0.1", port: int = 1883):
        self.sc = sc
        self.fleet = fleet
        self.host, self.port = host, port
        self.tracks = TrackStore(sc.n, depth=256)
        self.status: dict[int, dict] = {}
        self.flags: dict[int, tuple[bool, bool]] = {}
        self.bad = 0
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.connected = threading.Event()

    async def _run(self) -> None:
        index = {v: k for k, v in enumerate(self.sc.vehicle_ids)}
        while not self._stop.is_set():
            try:
                async with aiomqtt.Client(self.host, self.port, keepalive=5) as c:
                    await c.subscribe(f"formation/{self.fleet}/agents/+/state")
                    await c.subscribe(f"formation/{self.fleet}/agents/+/status")
                    self.connected.set()
                    async for m in c.messages:
                        if self._stop.is_set():
                            return
                        parts = str(m.topic).split("/")
                        vid = int(parts[3])
                        payload = bytes(m.payload)
                        with self.lock:
                            if parts[4] == "status":
                                if payload:
                                    self.status[vid] = json.loads(payload)
                                continue
                            try:
                                s = decode(payload)
                            except PayloadError:
                                self.bad += 1
                                continue
                            self.tracks.add(index[vid], s.stamp, s.state)
                            self.flags[vid] = (s.flying, s.holding)
            except aiomqtt.MqttError:
                await asyncio.sleep(0.5)

    def start(self) -> Observer:
        self._thread.start()
        assert self.connected.wait(20), "the observer could not reach the broker"
        return self

    def close(self) -> None:
        self._stop.set()

    def modes(self) -> dict[int, tuple]:
        """Per vehicle id, what its last status said of where it is: (mode, why a start is
        not taken yet, mission time); the vehicles not heard from are absent. A failed wait
        says this instead of the whole status dicts, which pytest's repr cuts short."""
        with self.lock:
            return {
                vid: (s.get("mode"), s.get("start_waiting"), s.get("mission_time_s"))
                for vid, s in sorted(self.status.items())
            }

    def formation_error(self, back: float = 0.3) -> float:
        """The formation error (m) of the newest common instant (``back`` s before the
        stalest vehicle's newest state), from the published states."""
        with self.lock:
            t = float(self.tracks.latest_time.min()) - back
            who = np.arange(self.sc.n)
            states, _ = self.tracks.read(who, np.full(self.sc.n, t))
        offsets = self.sc.formations[self.sc.phase_at(0.0).formation]
        return float(formation_error(states[None, :, :3], offsets)[0])

    def newest_age(self) -> np.ndarray:
        with self.lock:
            return time.time() - self.tracks.latest_time


def start_broker(port: int, logs: Path, procs: Processes) -> subprocess.Popen:
    """A private Mosquitto on ``port`` (a test that stops its broker must not stop the
    shared one)."""
    conf = logs / f"mosquitto-{port}.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    p = procs.start(f"mosquitto-{port}", [MOSQUITTO, "-c", str(conf)])
    deadline = time.monotonic() + 10
    import socket

    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return p
        time.sleep(0.1)
    raise RuntimeError("mosquitto did not start")


def publish_start(fleet: str, t0_unix: float, tag: int, host="127.0.0.1", port=1883) -> None:
    """The retained start message (what `gcs serve --agents` sends): mission time 0 at
    ``t0_unix``."""

    async def go() -> None:
        async with aiomqtt.Client(host, port) as c:
            body = json.dumps({"t0_unix": t0_unix, "mission_tag": f"{tag:08x}"})
            await c.publish(f"formation/{fleet}/agents/start", body, qos=1, retain=True)

    asyncio.run(go())


def clear_retained(fleet: str, ids, host="127.0.0.1", port=1883) -> None:
    """Remove the fleet's retained messages from the broker (start and statuses)."""

    async def go() -> None:
        async with aiomqtt.Client(host, port) as c:
            await c.publish(f"formation/{fleet}/agents/start", b"", qos=1, retain=True)
            for v in ids:
                await c.publish(f"formation/{fleet}/agents/{v}/status", b"", qos=1, retain=True)

    asyncio.run(go())


def wait_for(pred, timeout: float, every: float = 0.5) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(every)
    return False


def near_formation_text(text: str, spread: float = 5.0, seed: int = 1, **sim) -> str:
    """The paper's mission text started near its arrowhead: positions ± ``spread`` m
    around the offsets at z* = 300 m, every vehicle at ζ* (50 m/s along +x, level).

    Why exact velocities: the agents keep their vehicles' course until the start message
    (seconds of process start-up under load); with one common velocity the fleet keeps its
    shape meanwhile, so the error at takeover is the spread, whatever the start-up took.
    ``sim`` replaces keys of ``simulation`` (``dt``, ``duration``)."""
    import re

    rng = np.random.default_rng(seed)
    offsets = {1: (0, 0), 2: (-40, 40), 3: (-80, 80), 4: (-80, 0), 5: (-80, -80), 6: (-40, -40)}
    rows = []
    for k, (x, y) in offsets.items():
        dx, dy, dz = rng.uniform(-spread, spread, 3)
        rows.append(
            f"    - {{id: {k}, position: [{x + dx:.2f}, {y + dy:.2f}, {300 + dz:.2f}], "
            "speed: 50, heading_deg: 0, climb_rate: 0}"
        )
    block = "  vehicles:\n" + "\n".join(rows) + "\n\n"
    text, n = re.subn(r"  vehicles:.*?\n\n", block, text, count=1, flags=re.S)
    assert n == 1
    for key, value in sim.items():
        text, n = re.subn(rf"(\n  {key}: )\S+", rf"\g<1>{value}", text, count=1)
        assert n == 1, key
    return text


def netem_cmd(mission: Path, fleet: str, broker_port: int, listen_port: int, *extra) -> list[str]:
    """The agents' per-edge delays between them and the broker (gcs.agent.netem)."""
    return [
        sys.executable,
        "-m",
        "gcs.agent.netem",
        "--mission",
        str(mission),
        "--fleet",
        fleet,
        "--broker",
        f"127.0.0.1:{broker_port}",
        "--listen-port",
        str(listen_port),
        *extra,
    ]


def wait_port(port: int, timeout: float = 20.0) -> bool:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


async def fly_and_upload(sc, text: str, opt, new_text: str, at_s: float, held: list, acks: list):
    """Fly ``sc`` with its agents (:func:`gcs.agent.demo.fly_agents`) while an operator
    uploads ``new_text`` (``gcs upload``'s client) once the supervisor's mission time
    passes ``at_s``: the flight's result; the supervisor is appended to ``held`` and the
    upload's ack to ``acks``."""
    from gcs.agent.demo import fly_agents
    from gcs.service.upload import upload

    async def operator():
        # polled: the supervisor has no event for "mission time at_s passed"
        while not held or (held[0].mission_time() or 0.0) < at_s:  # noqa: ASYNC110
            await asyncio.sleep(0.1)
        acks.append(await upload(new_text.encode(), settings=opt.mqtt, timeout=60.0))

    task = asyncio.create_task(operator())
    try:
        return await fly_agents(sc, text, opt, held.append)
    finally:
        task.cancel()
