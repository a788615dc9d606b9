"""``gcs demo --agents``: the paper's distributed protocol end to end on one machine.

A simulated fleet (``python -m vehicle_sim``, vehicle k sending to ``vehicle_port + k − 1``),
one ``python -m gcs agent`` process per vehicle, and in this process the supervisor
(:class:`gcs.agent.supervisor.AgentSupervisor`, what ``gcs serve --agents`` runs), all
talking through a real MQTT broker: the agents hear each other only through it; the
supervisor gives them the mission and writes the record from their published states. It
commands no vehicle. Every process runs on the scaled time base at ``speed``
(:func:`gcs.agent.agent.agent_clock`).

Why processes and not one event loop: aiomqtt hands paho one socket read per wake-up of
the loop, and paho reads one QoS 0 packet per read (paho-mqtt 2.1 ``loop_read``). With six
agents ticking in one loop a wake-up took tens of ms, so the supervisor could read only a
few dozen of the 120 states per second it is sent, and the agents fell seconds behind
their neighbours (measured: states reached the supervisor 10 s late, and vehicles went
into their offboard-loss failsafe). One loop per agent, as on real companion computers,
does not have that problem.

The demo flies the authenticated configuration unless told not to (``signed``): it makes an
Ed25519 key for the supervisor and one per agent in ``run_dir/keys`` (private keys 0600),
signs every supervisor message (switches, cancels, the retained mission message and its
in-force attestation) and every agent's ack, and gives each agent a replay state file
there (:func:`demo_keys`): the command lines in the log show how to run it that way.

The paper's mission is flown at Δt = 0.05 s by default (:func:`with_dt`): six agents at
its 100 Hz need ~5 ms a tick each, 3 cores (docs/agents.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import re
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from fcbase.errors import ConfigError
from gcs.agent.agent import agent_clock
from gcs.agent.auth import load_agent_keys
from gcs.agent.supervisor import AgentSupervisor, SupervisorOptions
from gcs.core.result import RunResult
from gcs.core.scenario import Mode, Scenario
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.signed import load_private_key

log = logging.getLogger("gcs.demo")

AGENTS_DT = 0.05
"""The demo's default control period with agents (s); the paper's is 0.01."""

_DT_LINE = re.compile(r"^(\s+dt:\s*)([0-9.eE+-]+)(.*)$", re.MULTILINE)


def with_dt(text: str, dt: float, source: str = "<mission>") -> tuple[str, Scenario]:
    """The mission ``text`` with its ``simulation.dt`` set to ``dt`` s, and compiled: the
    text itself is changed (one ``dt:`` line), so what the supervisor publishes is what
    every agent flies."""
    lines = _DT_LINE.findall(text)
    if len(lines) != 1:
        raise ConfigError(f"{source}: expected one 'dt:' line to set, found {len(lines)}")
    new = _DT_LINE.sub(lambda m: f"{m.group(1)}{dt:g}{m.group(3)}", text)
    sc = load_mission_text(new, source)
    if not math.isclose(sc.dt, dt):
        raise ConfigError(f"{source}: dt {dt:g} did not take (the mission has dt {sc.dt:g})")
    return new, sc


@dataclass(frozen=True)
class AgentsDemoOptions:
    mqtt: MqttSettings
    speed: float = 1.0
    """Sim seconds per wall second (at most: a loaded machine runs slower)."""
    vehicle_port: int = 14540
    mode: Mode | None = None
    duration: float | None = None
    run_dir: Path | None = None
    inject_delays: bool = True
    """Agents read neighbours at least the mission's τ_ij old (the paper's delays on a
    fast loopback broker)."""
    start_lead: float = 2.0
    connect_timeout: float = 60.0
    companions: tuple = ()
    python: str = sys.executable
    progress: bool = True
    """A line a second on stderr: mission time, formation error, agents flying."""
    supervisor_key: Path | None = None
    """The supervisor signs its switches and cancels with this Ed25519 private key (PEM),"""
    supervisor_keys: Path | None = None
    """... and the agents take only those signed by a public key in this directory."""
    signed: bool = True
    """Make the supervisor's and every agent's Ed25519 keys in ``run_dir/keys`` and fly
    the authenticated path (:func:`demo_keys`), unless ``supervisor_key`` is given (then
    only that, as given). Off: unsigned, the broker's ACL alone (docs/security.md)."""
    switch_min_window: float = 1.0
    """Mission seconds the agents are given at least to acknowledge a switch
    (:attr:`gcs.agent.supervisor.SupervisorOptions.switch_min_window`)."""


@dataclass(frozen=True)
class DemoKeys:
    """Where :func:`demo_keys` put the demo's keys and the agents' replay state."""

    supervisor_key: Path
    supervisor_keys: Path
    agent_keys: Path
    agent_key: dict[int, Path]
    replay_state: dict[int, Path]


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # an older file of another mode: only its owner reads it now


def demo_keys(directory: Path, vehicle_ids) -> DemoKeys:
    """New Ed25519 keys in ``directory``: ``supervisor.key`` (0600) with its public key in
    ``supervisor-keys/supervisor.pub`` (the agents' ``--supervisor-keys``), and per agent
    ``agent<ID>.key`` (0600) with ``agent-keys/<ID>.pub`` (the supervisor's
    ``--agent-keys``); ``agent<ID>.replay.json`` is each agent's ``--replay-state``, removed
    here: the demo's agents are new, and marks of an earlier run (perhaps on another
    ``--speed`` time base) are not theirs."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    def pair(private: Path, public: Path) -> None:
        key = Ed25519PrivateKey.generate()
        pem = serialization.PrivateFormat.PKCS8
        _write_private(
            private,
            key.private_bytes(serialization.Encoding.PEM, pem, serialization.NoEncryption()),
        )
        public.write_bytes(
            key.public_key().public_bytes(
                serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
            )
        )

    d = Path(directory)
    sup_keys, agent_keys = d / "supervisor-keys", d / "agent-keys"
    for sub in (d, sup_keys, agent_keys):
        sub.mkdir(parents=True, exist_ok=True)
        os.chmod(sub, 0o700)
    for stale in agent_keys.glob("*.pub"):
        stale.unlink()  # a vehicle of an earlier run's mission is not one of this fleet
    pair(d / "supervisor.key", sup_keys / "supervisor.pub")
    keys = DemoKeys(d / "supervisor.key", sup_keys, agent_keys, {}, {})
    for vid in vehicle_ids:
        keys.agent_key[vid] = d / f"agent{vid}.key"
        pair(keys.agent_key[vid], agent_keys / f"{vid}.pub")
        keys.replay_state[vid] = d / f"agent{vid}.replay.json"
        keys.replay_state[vid].unlink(missing_ok=True)
    return keys


def commands(
    mission: Path, sc: Scenario, opt: AgentsDemoOptions, keys: DemoKeys | None = None
) -> dict[str, list[str]]:
    """The fleet's and every agent's command line, by name (``keys``: the demo's own,
    :func:`demo_keys`)."""
    speed = ["--speed", repr(opt.speed)]
    s = opt.mqtt
    url = f"{'mqtts' if s.tls else 'mqtt'}://{s.host}:{s.port}"
    out = {
        "fleet": [
            opt.python, "-m", "vehicle_sim", "--mission", str(mission),
            "--target", f"127.0.0.1:{opt.vehicle_port}", "--log-level", "WARNING", *speed,
        ]
    }  # fmt: skip
    for k, vid in enumerate(sc.vehicle_ids):
        cmd = [
            opt.python, "-m", "gcs", "agent", "--mission", str(mission), "--vehicle", str(vid),
            "--mavlink", f"udpin://127.0.0.1:{opt.vehicle_port + k}", "--mqtt", url,
            "--fleet", s.fleet, "--connect-timeout", repr(opt.connect_timeout), *speed,
        ]  # fmt: skip
        if opt.mode:
            cmd += ["--mode", opt.mode]
        if opt.inject_delays:
            cmd.append("--inject-delays")
        if opt.duration is not None:
            cmd += ["--duration", repr(opt.duration)]
        if keys is not None:
            cmd += ["--supervisor-keys", str(keys.supervisor_keys)]
            cmd += ["--agent-key", str(keys.agent_key[vid])]
            cmd += ["--replay-state", str(keys.replay_state[vid])]
        elif opt.supervisor_keys is not None:
            cmd += ["--supervisor-keys", str(opt.supervisor_keys)]
        out[f"agent{vid}"] = cmd
    return out


async def _watch(name: str, proc, sup: AgentSupervisor) -> None:
    """A child that ends before the flight does stops it (its log says why)."""
    code = await proc.wait()
    if sup.stopped_by is None and sup.mission_time() is None:
        sup.request_stop(f"{name} exited with code {code} before the mission started")


async def _progress(sup: AgentSupervisor) -> None:
    tty = sys.stderr.isatty()
    while True:
        await asyncio.sleep(1.0)  # wall seconds: a line a second whatever the speed
        st = sup.status()
        modes = [a.get("mode") for a in sup.agent_status.values() if isinstance(a, dict)]
        m = st.metrics
        line = (
            f"t={m.t_s:6.1f} s  formation {m.formation_error_m:9.3f} m  "
            if m is not None
            else f"waiting for the agents ({len(modes)} reported)  "
        ) + f"agents flying {modes.count('flying')}/{len(st.vehicles)}"
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)


async def _end_all(procs, grace: float = 3.0) -> None:
    """SIGTERM every child (an agent commands HOLD and exits), SIGKILL whoever is left
    after ``grace`` s, or at once if this is cancelled: no child outlives the demo."""
    alive = [p for p in procs if p.returncode is None]
    for p in alive:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGTERM)
    try:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.gather(*(p.wait() for p in alive)), grace)
    finally:
        for p in alive:
            if p.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()


async def fly_agents(
    sc: Scenario, text: str, opt: AgentsDemoOptions, on_supervisor=None
) -> RunResult:
    """Fly ``sc`` (compiled from ``text``) with one agent process per simulated vehicle
    and the supervisor here; the supervisor's record (``extra["agents"]``: every agent's
    last status). Children's logs go to ``run_dir/logs``."""
    if opt.run_dir is None:
        raise ConfigError("the agents demo needs a run directory")
    run = Path(opt.run_dir)
    logs = run / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    mission = run / "agents-mission.yaml"
    mission.write_text(text)
    clock, unix = agent_clock(opt.speed)
    keys = None
    if opt.supervisor_key is not None:
        key, agent_keys = load_private_key(opt.supervisor_key), {}
    elif opt.signed:
        keys = demo_keys(run / "keys", sc.vehicle_ids)
        key, agent_keys = load_private_key(keys.supervisor_key), load_agent_keys(keys.agent_keys)
        log.info("signed: the demo's keys and the agents' replay state in %s", run / "keys")
    else:
        key, agent_keys = None, {}
    sup = AgentSupervisor(
        sc,
        SupervisorOptions(
            mqtt=opt.mqtt,
            run_dir=run,
            duration=opt.duration,
            start_lead=opt.start_lead * opt.speed,
            agents_timeout=opt.connect_timeout * opt.speed,
            companions=opt.companions,
            requested_speed=opt.speed,
            resume=False,  # its agents are new: a message left by an earlier run is not theirs
            supervisor_key=key,
            agent_keys=agent_keys,
            switch_min_window=opt.switch_min_window,
        ),
        clock,
        unix,
        text=text,
    )
    if on_supervisor is not None:
        on_supervisor(sup)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    procs = {}
    try:
        for name, cmd in commands(mission, sc, opt, keys).items():
            fd = os.open(logs / f"{name}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                procs[name] = await asyncio.create_subprocess_exec(
                    *cmd, stdout=fd, stderr=asyncio.subprocess.STDOUT, env=env
                )
            finally:
                os.close(fd)
        watchers = [asyncio.create_task(_watch(n, p, sup)) for n, p in procs.items()]
        if opt.progress:
            watchers.append(asyncio.create_task(_progress(sup)))
        try:
            result = await sup.run()
        finally:
            for w in watchers:
                w.cancel()
    finally:
        # the agents first, so their HOLD reaches vehicles that still run; then the fleet
        await _end_all([p for n, p in procs.items() if n != "fleet"], 2.5)
        await _end_all([p for n, p in procs.items() if n == "fleet"], 1.0)
    assert result is not None
    return result
