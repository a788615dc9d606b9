"""A captured signed retained mission (or start) message of an earlier flight, retained
again by someone with write access to the broker, does not give a new agent its mission
time: an agent with ``--supervisor-keys`` takes a retained mission time 0 only while the
supervisor's signed, fresh attestation names it in force (``gcs.agent.in_force``); with the
supervisor down it waits and says why. The supervisor attests, refreshes, and publishes its
retained message again when another one is heard on its topic."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace

import pytest
from network_helpers import MISSIONS

from gcs.agent.agent import AgentOptions, FormationAgent
from gcs.agent.in_force import (
    IN_FORCE_EVERY,
    IN_FORCE_MAX_AGE,
    InForce,
    InForceGate,
    decode_in_force,
    in_force_topic,
)
from gcs.agent.mission_msg import (
    MissionMessage,
    MissionRefusedError,
    body_sha256,
    body_tag,
    encode_start,
)
from gcs.agent.supervisor import AgentSupervisor, SupervisorOptions
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
WIRE = 1.7e9
SHA, TAG = body_sha256(TEXT), body_tag(TEXT)
NOW = WIRE + 500.0
"""The agents' clock on the time base: an earlier flight had mission time 0 at WIRE + 40,
this one at WIRE + 480."""


class Manual:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def _keypair():
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return key, raw


def _new_agent(raw: bytes, **kw):
    """An agent with the supervisor's key, new to the flight (no mission time yet)."""
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(500.0)
    opt = AgentOptions(
        vehicle=4,
        mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"),
        supervisor_keys=(raw,),
        **kw,
    )
    agent = FormationAgent(sc, opt, clock, lambda: clock.now() + WIRE, tag=TAG, text=TEXT)
    return sc, clock, agent


def _attest(key, t0: float, sent: float = NOW - 1.0, sha: str = SHA) -> bytes:
    return InForce(sha, int(sha[:8], 16), t0, sent).encode(key)


def test_a_captured_retained_mission_of_an_earlier_flight_is_not_taken_by_a_new_agent():
    key, raw = _keypair()
    sc, _, agent = _new_agent(raw)
    try:
        old = MissionMessage(sc.name, TEXT, WIRE + 40.0, WIRE + 37.0).encode(key)  # captured
        current = MissionMessage(sc.name, TEXT, WIRE + 480.0, WIRE + 477.0).encode(key)
        agent._in_force_message(_attest(key, WIRE + 480.0))
        agent._mission_message(old)  # the forger's: signed, the same mission, another flight
        assert agent.start_local is None
        assert "is not the one the supervisor attests in force" in agent.start_waiting
        assert agent.status()["start_waiting"] == agent.start_waiting
        agent._mission_message(current)  # the supervisor publishes its own again
        assert agent.start_local == pytest.approx(480.0)
        assert agent.start_waiting is None
        # mission time taken: neither an old message nor an older attestation changes it
        # (a newer one naming another: test_a_mission_superseded_...)
        agent._mission_message(old)
        agent._in_force_message(_attest(key, WIRE + 40.0, NOW - 2.0))
        assert agent.start_local == pytest.approx(480.0)
        assert agent.in_force.refused["replay"] == 1 and agent.superseded is None
    finally:
        agent.links.close()


def test_with_the_supervisor_down_a_new_agent_waits_and_says_why():
    key, raw = _keypair()
    sc, clock, agent = _new_agent(raw)
    try:
        current = MissionMessage(sc.name, TEXT, WIRE + 480.0, WIRE + 477.0).encode(key)
        agent._mission_message(current)  # retained, but nobody attests it
        assert agent.start_local is None and agent.mission_gate.last_error is None
        assert agent.status()["start_waiting"].startswith("no attestation from the supervisor")
        # the supervisor's last attestation before it went down: too old by now
        agent._in_force_message(_attest(key, WIRE + 480.0, NOW - IN_FORCE_MAX_AGE - 0.1))
        assert agent.start_local is None
        assert "is the supervisor running?" in agent.start_waiting
        # ... and one dated ahead of the agent's clock is no better
        _, _, ahead = _new_agent(raw)
        try:
            ahead._in_force_message(_attest(key, WIRE + 480.0, NOW + 2.5))
            ahead._mission_message(current)
            assert ahead.start_local is None and "from now" in ahead.start_waiting
        finally:
            ahead.links.close()
        # the supervisor back: its next refresh lets the waiting message be taken
        clock.t += 1.0
        agent._in_force_message(_attest(key, WIRE + 480.0, NOW + 0.5))
        assert agent.start_local == pytest.approx(480.0) and agent.start_waiting is None
    finally:
        agent.links.close()


def test_forged_altered_and_replayed_attestations_are_refused_and_counted():
    key, raw = _keypair()
    forger, _ = _keypair()
    sc, _, agent = _new_agent(raw)
    try:
        old = MissionMessage(sc.name, TEXT, WIRE + 40.0, WIRE + 37.0).encode(key)
        agent._mission_message(old)
        agent._in_force_message(_attest(None, WIRE + 40.0))  # unsigned
        agent._in_force_message(_attest(forger, WIRE + 40.0))  # another key
        good = _attest(key, WIRE + 480.0)
        altered = good.replace(b'"t0_unix": 1700000480.0', b'"t0_unix": 1700000040.0')
        assert altered != good
        agent._in_force_message(altered)  # the supervisor's, its mission time changed
        assert agent.start_local is None
        agent._in_force_message(good)
        agent._in_force_message(_attest(key, WIRE + 40.0, NOW - 2.0))  # older: a replay
        assert agent.in_force.newest.t0_unix == WIRE + 480.0
        assert agent.status()["in_force_refused"] == {
            "unsigned": 1,
            "bad_signature": 2,
            "replay": 1,
        }
        assert agent.start_local is None  # the held message is the old flight's
        assert "not the one the supervisor attests" in agent.start_waiting
    finally:
        agent.links.close()


def test_a_start_message_needs_the_attestation_too_in_either_order():
    from gcs.agent.start import start_payload

    key, raw = _keypair()
    _, _, agent = _new_agent(raw)
    try:
        agent._start_message(encode_start(WIRE + 40.0, TAG, key, WIRE + 38.0))  # captured
        assert agent.start_local is None and agent.start_waiting.startswith("no attestation")
        agent._in_force_message(_attest(key, WIRE + 480.0))
        assert agent.start_local is None and "not the one" in agent.start_waiting
        agent._start_message(start_payload(TEXT, WIRE + 480.0, key, WIRE + 470.0))
        assert agent.start_local == pytest.approx(480.0)
    finally:
        agent.links.close()
    _, _, other = _new_agent(raw)
    try:  # the attestation first, then the retained message
        other._in_force_message(_attest(key, WIRE + 480.0))
        other._start_message(start_payload(TEXT, WIRE + 480.0, key, WIRE + 470.0))
        assert other.start_local == pytest.approx(480.0)
    finally:
        other.links.close()


def test_without_supervisor_keys_nothing_is_asked():
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(500.0)
    opt = AgentOptions(vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"))
    agent = FormationAgent(sc, opt, clock, lambda: clock.now() + WIRE, tag=TAG, text=TEXT)
    try:
        agent._mission_message(MissionMessage(sc.name, TEXT, WIRE + 480.0, WIRE + 477.0).encode())
        assert agent.start_local == pytest.approx(480.0)
        assert not agent.in_force.required
    finally:
        agent.links.close()


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d | {"t0_unix": float("nan")},
        lambda d: d | {"sent_unix": "soon"},
        lambda d: d | {"mission_tag": "00000000"},
        lambda d: d | {"sha256": "zz" * 32},
        lambda d: d | {"version": 2},
        lambda d: d | {"extra": 1},
        lambda d: {k: v for k, v in d.items() if k != "t0_unix"},
    ],
)
def test_a_malformed_attestation_is_refused(edit):
    d = json.loads(InForce(SHA, TAG, WIRE, WIRE).encode(None))
    with pytest.raises(MissionRefusedError) as err:
        decode_in_force(json.dumps(edit(d)).encode())
    assert err.value.kind == "malformed"
    with pytest.raises(MissionRefusedError, match="bytes, at most"):
        decode_in_force(b" " * 5000)
    with pytest.raises(ValueError):
        InForceGate(1, (), max_age=float("inf"))


class Virtual:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:
        while self.t < t:  # noqa: ASYNC110 (the test moves it: polled)
            await asyncio.sleep(0.001)

    async def sleep(self, d: float) -> None:
        await self.sleep_until(self.t + d)


class Client:
    """What the supervisor publishes, by topic, in order."""

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes, bool]] = []

    async def publish(self, topic, data, qos=0, retain=False) -> None:
        self.published.append((topic, bytes(data), retain))


def test_the_supervisor_attests_the_mission_in_force_refreshes_it_and_heals_the_retained():
    key, raw = _keypair()
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Virtual(480.0)
    opt = SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f1"), supervisor_key=key)
    sup = AgentSupervisor(sc, opt, clock, lambda: clock.now() + WIRE, text=TEXT)
    sup.flown = MissionMessage(sc.name, TEXT, WIRE + 480.0, WIRE + 477.0)
    client = Client()
    topic = in_force_topic("f1")

    def attestations():
        return [decode_in_force(d) for t, d, r in client.published if t == topic and r]

    def missions():
        return [d for t, d, r in client.published if t == "formation/f1/agents/mission" and r]

    async def main():
        task = asyncio.create_task(sup._announce(client))
        try:
            for _ in range(200):
                await asyncio.sleep(0.002)
                if attestations():
                    break
            assert len(missions()) == 1 and len(attestations()) == 1
            clock.t += IN_FORCE_EVERY - 0.01
            await asyncio.sleep(0.05)
            assert len(attestations()) == 1  # not yet
            clock.t += 0.02
            for _ in range(200):
                await asyncio.sleep(0.002)
                if len(attestations()) == 2:
                    break
            assert len(attestations()) == 2 and len(missions()) == 1  # a refresh only
            # a captured old message retained again: the supervisor publishes its own again
            old = MissionMessage(sc.name, TEXT, WIRE + 40.0, WIRE + 37.0).encode(key)
            sup.receive("formation/f1/agents/mission", old, clock.now())
            sup.receive("formation/f1/agents/mission", missions()[0], clock.now())  # own
            for _ in range(200):
                await asyncio.sleep(0.002)
                if len(missions()) == 2:
                    break
            assert missions() == [missions()[0]] * 2
            await asyncio.sleep(0.05)
            assert len(missions()) == 2  # its own echo changes nothing
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(main())
    atts = attestations()
    assert all(a.sha256 == SHA and a.t0_unix == WIRE + 480.0 for a in atts)
    assert [a.sent_unix for a in atts] == sorted({a.sent_unix for a in atts})
    # what it attests, an agent new to the flight takes
    gate = InForceGate(4, (raw,))
    gate.check(_last(client))
    assert gate.why_not(atts[-1].sent_unix + 1.0, WIRE + 480.0, sha256=SHA) is None
    assert gate.why_not(atts[-1].sent_unix + 1.0, WIRE + 40.0, sha256=SHA) is not None
    # without a key nothing is attested (agents without keys ask for nothing)
    plain = AgentSupervisor(
        sc, replace(opt, supervisor_key=None), clock, lambda: clock.now() + WIRE, text=TEXT
    )
    plain.flown = sup.flown
    bare = Client()

    async def unsigned():
        task = asyncio.create_task(plain._announce(bare))
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(unsigned())
    assert [t for t, _, _ in bare.published] == ["formation/f1/agents/mission"]


def _last(client: Client) -> bytes:
    return [d for t, d, _ in client.published if t.endswith("/in_force")][-1]


def test_the_start_tool_attests_until_the_mission_is_flown_then_clears_it():
    from gcs.agent.in_force import attest

    key, raw = _keypair()
    clock = Virtual(0.0)
    client = Client()
    what = (SHA, TAG, WIRE + 10.0)

    async def main():
        task = asyncio.create_task(
            attest(client, "f1", key, what, clock, lambda: WIRE + clock.now(), WIRE + 15.0)
        )
        while not task.done():
            await asyncio.sleep(0.002)
            clock.t += 0.25
        await task

    asyncio.run(main())
    topics = {t for t, _, _ in client.published}
    assert topics == {in_force_topic("f1")}
    *atts, cleared = [d for _, d, _ in client.published]
    assert cleared == b""  # retained no longer once the mission is flown
    sent = [decode_in_force(d).sent_unix - WIRE for d in atts]
    assert sent[0] == 0.0 and sent[-1] <= 15.0 and len(atts) == 8  # every 2 s, 0 .. 14 s
    gate = InForceGate(4, (raw,))
    gate.check(atts[-1])
    assert gate.why_not(WIRE + 15.0, WIRE + 10.0, tag=TAG) is None


def test_gcs_agent_measures_its_start_validation_and_checks_the_max_age(tmp_path, monkeypatch):
    from gcs.agent import agent as agent_module
    from gcs.cli import main

    mission = tmp_path / "m.yaml"
    mission.write_text(TEXT)
    seen = []

    async def run(self):
        seen.append(self)
        self.links.close()

    monkeypatch.setattr(agent_module.FormationAgent, "run", run)
    argv = ["agent", "--mission", str(mission), "--vehicle", "2", "--mqtt", "mqtt://127.0.0.1"]
    assert main([*argv, "--in-force-max-age", "9"]) == 0
    (agent,) = seen
    assert agent.validation_s > 0 and agent.status()["validation_s"] == agent.validation_s
    assert agent.in_force.max_age == 9.0
    assert main(argv) == 0 and seen[1].in_force.max_age == IN_FORCE_MAX_AGE
    for bad in ("nan", "0", "-1", "inf"):
        with pytest.raises(SystemExit, match="--in-force-max-age"):
            main([*argv, "--in-force-max-age", bad])
