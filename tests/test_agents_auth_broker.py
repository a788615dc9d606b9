"""The signed exchange between the supervisor and six agents over a real (private)
Mosquitto, without vehicles: the agents' and the supervisor's broker sessions only. A
forger who may publish on every topic retains an unsigned start message and mission
message before the agents connect, then one signed with another key: no agent takes its
mission time; every agent takes the supervisor's signed one, the same. In flight the
forger answers the supervisor's switch with refusals in agent 3's name (unsigned, and
signed with its own key) and replays the switch: ignored and counted; the agents' signed
acks carry the switch, and its new mission's attestation, heard before the agents apply
it, holds none of them."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import aiomqtt
import pytest
from agent_helpers import Processes, fleet_name, start_broker
from network_helpers import MISSIONS, free_port_block

from gcs.agent.agent import AgentOptions, FormationAgent
from gcs.agent.mission_msg import (
    MissionMessage,
    body_sha256,
    body_tag,
    decode_switch,
    encode_ack,
    encode_start,
    switch_ack_topic,
    switch_topic,
)
from gcs.agent.supervisor import AgentSupervisor, SupervisorOptions
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.taskgroup import end_tasks
from protocol.clock import WallClock

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()


def _keypair():
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return key, raw


async def _until(cond, what: str, limit: float) -> None:
    deadline = time.monotonic() + limit
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {limit} s: {what}")
        await asyncio.sleep(0.02)


async def _stop(tasks) -> None:
    """Cancel ``tasks`` until each has ended (a broker session's subscribe can swallow
    one cancellation, as the daemons' shutdown knows: gcs.service.taskgroup.end_tasks)."""
    await end_tasks(tasks)
    for t in tasks:
        with contextlib.suppress(asyncio.CancelledError, Exception):
            t.result()


@pytest.mark.timeout(90)
def test_only_the_supervisors_signed_messages_and_the_agents_signed_acks_count(tmp_path):
    port = free_port_block(1)
    fleet = fleet_name()
    settings = MqttSettings.from_url(f"mqtt://127.0.0.1:{port}", fleet)
    sc = load_mission_text(TEXT, "paper.yaml")
    other = load_mission_text(OTHER, "other.yaml")
    sup_key, sup_raw = _keypair()
    forger, _ = _keypair()
    agent_pairs = {v: _keypair() for v in sc.vehicle_ids}
    clock = WallClock()

    agents = {
        v: FormationAgent(
            sc,
            AgentOptions(
                vehicle=v,
                mqtt=settings,
                supervisor_keys=(sup_raw,),
                agent_key=agent_pairs[v][0],
                replay_state=str(tmp_path / f"agent{v}.replay.json"),
            ),
            clock,
            clock.unix,
            tag=body_tag(TEXT),
            text=TEXT,
        )
        for v in sc.vehicle_ids
    }
    newcomer = FormationAgent(
        sc,
        AgentOptions(vehicle=1, mqtt=settings, supervisor_keys=(sup_raw,)),
        clock,
        clock.unix,
        tag=body_tag(TEXT),
        text=TEXT,
    )
    sup = AgentSupervisor(
        sc,
        SupervisorOptions(
            settings,
            run_dir=tmp_path / "run",
            supervisor_key=sup_key,
            agent_keys={v: (raw,) for v, (_, raw) in agent_pairs.items()},
            switch_min_window=4.0,  # six compiles on a loaded 2-core machine
        ),
        clock,
        clock.unix,
        text=TEXT,
    )
    captured: list[bytes] = []

    async def forger_session(c: aiomqtt.Client) -> None:
        """Answer every switch with refusals in agent 3's name; keep what it heard."""
        async for m in c.messages:
            captured.append(bytes(m.payload))
            if len(captured) > 1:
                continue
            sid = decode_switch(captured[0]).switch_id
            now = clock.unix()
            for data in (
                encode_ack(sid, 3, "bad_signature: forged"),
                encode_ack(sid, 3, "bad_signature: forged", forger, now),
            ):
                await c.publish(switch_ack_topic(fleet, 3), data, qos=1)

    async def main() -> None:
        async with aiomqtt.Client("127.0.0.1", port) as c:
            # before any agent connects: the forger's retained start and mission messages
            split = clock.unix() + 30.0
            start_topic = f"formation/{fleet}/agents/start"
            mission_topic = f"formation/{fleet}/agents/mission"
            await c.publish(start_topic, encode_start(split, body_tag(TEXT)), qos=1, retain=True)
            forged = MissionMessage(sc.name, TEXT, split, clock.unix())
            await c.publish(mission_topic, forged.encode(), qos=1, retain=True)
            tasks = [asyncio.create_task(a._broker()) for a in agents.values()]
            try:
                await _until(
                    lambda: all(
                        a.start_refused == 1 and a.mission_gate.refused["unsigned"] == 1
                        for a in agents.values()
                    ),
                    "every agent refused the unsigned start and mission messages",
                    30.0,
                )
                assert all(a.start_local is None for a in agents.values())
                # the supervisor's, signed: mission time 5 s now
                t0 = clock.unix() - 5.0
                sup.flown = MissionMessage(sc.name, TEXT, t0, sup._issue())
                sup.t0 = sup.t_first = sup.timebase.to_local(t0)
                supervising = asyncio.create_task(sup._broker())
                tasks += [supervising, asyncio.create_task(sup._switcher())]
                await _until(
                    lambda: all(a.start_local is not None for a in agents.values()),
                    "every agent took the supervisor's mission time",
                    30.0,
                )
                for a in agents.values():
                    assert math.isclose(a.timebase.to_wire(a.start_local), t0, abs_tol=1e-3)
                # a forged one signed with another key, retained: refused, nothing changes
                kept = {v: a.start_local for v, a in agents.items()}
                forged = MissionMessage(sc.name, TEXT, split, clock.unix() + 1.0)
                await c.publish(mission_topic, forged.encode(forger), qos=1, retain=True)
                await _until(
                    lambda: all(
                        a.mission_gate.refused["bad_signature"] == 1 for a in agents.values()
                    ),
                    "every agent refused the forged mission message",
                    20.0,
                )
                assert {v: a.start_local for v, a in agents.items()} == kept
                # the supervisor down, a signed mission message of an earlier flight retained
                # again: an agent new to the flight does not take it, and says why
                supervising.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await supervising
                earlier = MissionMessage(sc.name, TEXT, t0 - 600.0, t0 - 603.0).encode(sup_key)
                await c.publish(mission_topic, earlier, qos=1, retain=True)
                # (vehicle 1 again, as if restarted on another computer without its state)
                joining = asyncio.create_task(newcomer._broker())
                tasks.append(joining)
                await _until(
                    lambda: newcomer.start_waiting is not None, "the new agent held it", 20.0
                )
                assert newcomer.start_local is None
                assert "not the one the supervisor attests in force" in newcomer.start_waiting
                # the supervisor back: it retains its own again, and the new agent takes it
                tasks.append(asyncio.create_task(sup._broker()))
                await _until(
                    lambda: newcomer.start_local is not None, "the new agent took it", 20.0
                )
                assert math.isclose(
                    newcomer.timebase.to_wire(newcomer.start_local), t0, abs_tol=1e-3
                )
                assert {v: a.start_local for v, a in agents.items()} == kept
                joining.cancel()  # its session took over agent 1's (one client id): end it
                with contextlib.suppress(asyncio.CancelledError):
                    await joining
                await _until(lambda: agents[1].broker_up, "agent 1 reconnected", 20.0)
                # in flight: a switch, the forger's refusals in agent 3's name, a replay
                await c.subscribe(switch_topic(fleet), qos=1)
                listening = asyncio.create_task(forger_session(c))
                tasks.append(listening)
                sw = sup.request_switch(other, OTHER)
                at = await asyncio.wait_for(asyncio.shield(sw.outcome), 30.0)
                assert at == pytest.approx(sup.t0 + sw.msg.apply_at_s)  # not cancelled
                await _until(
                    lambda: sup.refused["ack_unsigned"] == sup.refused["ack_bad_signature"] == 1,
                    "the forger's acks refused",
                    20.0,
                )
                assert all(a.pending is not None for a in agents.values())
                assert {v: ack["ok"] for v, ack in sw.acks.items()} == dict.fromkeys(
                    sc.vehicle_ids, True
                )
                replays = {v: a.mission_gate.refused["replay"] for v, a in agents.items()}
                await c.publish(switch_topic(fleet), captured[0], qos=1)  # replayed
                await _until(
                    lambda: all(
                        a.mission_gate.refused["replay"] == replays[v] + 1
                        for v, a in agents.items()
                    ),
                    "every agent refused the replayed switch",
                    20.0,
                )
                assert all(a.pending.msg.switch_id == sw.msg.switch_id for a in agents.values())
                # the switch time: the supervisor attests the new mission at once, before
                # the agents apply it (they have no control loop here): no agent holds
                new_sha = body_sha256(OTHER)
                await _until(
                    lambda: all(
                        a.in_force.newest is not None and a.in_force.newest.sha256 == new_sha
                        for a in agents.values()
                    ),
                    "every agent verified the attestation of the switch's mission",
                    30.0,
                )
                assert all(
                    a.supersessions == 0 and a.start_local is not None and a.pending is not None
                    for a in agents.values()
                )
            finally:
                await _stop(tasks)

    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        try:
            asyncio.run(asyncio.wait_for(main(), 80.0))
        finally:
            for a in (*agents.values(), newcomer):
                a.links.close()
    # the marks the agents took are on disk for their restart
    for v in sc.vehicle_ids:
        assert '"switch"' in (tmp_path / f"agent{v}.replay.json").read_text()


@pytest.mark.timeout(60)
def test_an_agent_given_a_superseded_mission_holds_once_the_supervisor_attests_its_own(tmp_path):
    """The few seconds after a switch over a real Mosquitto: a forger retains the old
    mission's signed message and its last attestation (still fresh) before the
    supervisor's next ones reach two agents new to the flight (deterministically: before
    the supervisor's session is up). Agent 2, started with the old file, takes the old
    mission; agent 3, with the switch's file, refuses it. Once the supervisor attests the
    switch's mission, agent 2 holds (it cannot fly that one: its file is the old one) and
    says why; agent 3 flies the mission in force. The forger's replays after that change
    nothing."""
    from gcs.agent.in_force import InForce, in_force_topic

    port = free_port_block(1)
    fleet = fleet_name()
    settings = MqttSettings.from_url(f"mqtt://127.0.0.1:{port}", fleet)
    sc = load_mission_text(TEXT, "paper.yaml")
    other = load_mission_text(OTHER, "other.yaml")
    sup_key, sup_raw = _keypair()
    clock = WallClock()

    def agent(vid: int, s, text: str) -> FormationAgent:
        opt = AgentOptions(vehicle=vid, mqtt=settings, supervisor_keys=(sup_raw,))
        return FormationAgent(s, opt, clock, clock.unix, tag=body_tag(text), text=text)

    old_file, new_file = agent(2, sc, TEXT), agent(3, other, OTHER)
    sup = AgentSupervisor(
        other,
        SupervisorOptions(settings, run_dir=tmp_path / "run", supervisor_key=sup_key),
        clock,
        clock.unix,
        text=OTHER,
    )

    async def main() -> None:
        now = clock.unix()
        t0_old, t0_new = now - 40.0, now - 2.0  # the switch 2 s ago, at mission time 38 s
        captured_msg = MissionMessage(sc.name, TEXT, t0_old, t0_old - 3.0).encode(sup_key)
        captured_att = InForce(body_sha256(TEXT), body_tag(TEXT), t0_old, now - 2.5).encode(sup_key)
        mission_topic = f"formation/{fleet}/agents/mission"
        tasks = []
        async with aiomqtt.Client("127.0.0.1", port) as c:

            async def replay() -> None:
                await c.publish(mission_topic, captured_msg, qos=1, retain=True)
                await c.publish(in_force_topic(fleet), captured_att, qos=1, retain=True)

            try:
                await replay()
                tasks += [asyncio.create_task(a._broker()) for a in (old_file, new_file)]
                await _until(
                    lambda: (
                        old_file.start_local is not None
                        and new_file.mission_gate.refused["other_mission"] >= 1
                    ),
                    "agent 2 took the old mission, agent 3 refused it",
                    20.0,
                )
                assert new_file.start_local is None
                # the supervisor's session: its retained mission and attestation at once
                sup.flown = MissionMessage(other.name, OTHER, t0_new, sup._issue())
                sup.t0 = sup.t_first = sup.timebase.to_local(t0_new)
                tasks.append(asyncio.create_task(sup._broker()))
                await _until(
                    lambda: old_file.superseded is not None and new_file.start_local is not None,
                    "agent 2 held the old mission, agent 3 took the one in force",
                    20.0,
                )
                assert old_file.start_local is None and old_file.supersessions == 1
                st = old_file.status()
                assert st["mode"] == "holding" and st["hold_reason"] == "superseded"
                assert st["superseded"]["in_force"]["sha256"] == body_sha256(OTHER)
                assert "not the one the supervisor attests" in st["start_waiting"]
                assert math.isclose(
                    new_file.timebase.to_wire(new_file.start_local), t0_new, abs_tol=1e-3
                )
                # the forger again: the captured attestation is older than the one held
                refused = old_file.in_force.refused["replay"]
                await replay()
                await _until(
                    lambda: (
                        old_file.in_force.refused["replay"] > refused
                        and new_file.in_force.refused["replay"] >= 1
                    ),
                    "both refused the replayed attestation",
                    20.0,
                )
                assert old_file.start_local is None and old_file.supersessions == 1
                assert math.isclose(
                    new_file.timebase.to_wire(new_file.start_local), t0_new, abs_tol=1e-3
                )
                assert new_file.supersessions == 0
            finally:
                await _stop(tasks)

    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        try:
            asyncio.run(asyncio.wait_for(main(), 50.0))
        finally:
            old_file.links.close()
            new_file.links.close()
