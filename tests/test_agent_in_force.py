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

import numpy as np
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


async def _until_published(client, topic: str, n: int) -> None:
    """Until ``client`` published ``n`` messages on ``topic`` (at most about a second)."""
    for _ in range(500):
        if sum(t == topic for t, _, _ in client.published) >= n:
            return
        await asyncio.sleep(0.002)


def _flown_supervisor(key):
    """The paper mission, a virtual clock at 480 s and a supervisor (fleet f1, signing with
    ``key``) that flies it, its mission message sent at 477 s for 480 s (wire time)."""
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Virtual(480.0)
    opt = SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f1"), supervisor_key=key)
    sup = AgentSupervisor(sc, opt, clock, lambda: clock.now() + WIRE, text=TEXT)
    sup.flown = MissionMessage(sc.name, TEXT, WIRE + 480.0, WIRE + 477.0)
    return sc, clock, sup


def test_the_supervisor_attests_the_mission_in_force_refreshes_it_and_heals_the_retained():
    key, raw = _keypair()
    sc, clock, sup = _flown_supervisor(key)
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
        sc, replace(sup.opt, supervisor_key=None), clock, lambda: clock.now() + WIRE, text=TEXT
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


# -- a mission flown, superseded: a newer attestation names another ---------------------

OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()


def _fly(agent, t: float) -> None:
    """Samples of the agent's own vehicle and its in-neighbours up to clock ``t``, then the
    takeover there (what the control loop does once the vehicle is in OFFBOARD)."""
    sc = agent.local.scenario
    x = sc.initial_state
    for k in range(5):
        for i in range(agent.m):
            s = x[i].copy()
            s[:3] += s[3:] * (k - 4) * sc.dt
            agent.tracks.add(i, t + (k - 4) * sc.dt, s)
    agent.tick.engaged[0] = True
    agent.tick.take_over(t, t - agent.start_local)


class Group:
    """The agent's task group, as far as a message handler uses it: the tasks' names."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def create_task(self, coro, name=None):
        coro.close()
        self.names.append(name)


def _mission(t0: float, sent: float, key, text: str = TEXT) -> bytes:
    return MissionMessage("m", text, WIRE + t0, WIRE + sent).encode(key)


def test_a_mission_superseded_by_a_newer_attestation_is_dropped_and_the_one_in_force_taken():
    """The gap a captured attestation leaves: an agent new to the flight, in the few
    seconds an old attestation is fresh, takes the old flight's mission time (here of the
    same mission). The supervisor's next attestation, newer, names the flight in force: the
    agent drops the old one and takes that one, from its retained message, as soon as both
    are there; replays of the old ones change nothing after."""
    key, raw = _keypair()
    _, clock, agent = _new_agent(raw)
    try:
        agent._tg = Group()
        agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 3.0))  # captured
        agent._mission_message(_mission(470.0, 467.0, key))  # captured, retained again
        assert agent.start_local == pytest.approx(470.0)
        _fly(agent, 500.0)
        assert np.isfinite(agent.tick.step(500.01, np.ones(agent.m, dtype=bool))).all()
        # the supervisor retains its own message again: alone it proves nothing
        agent._mission_message(_mission(480.0, 477.0, key))
        assert agent.start_local == pytest.approx(470.0) and agent.superseded is None
        # its refresh, newer than the captured attestation, names the flight in force
        clock.t += 0.5
        agent._in_force_message(_attest(key, WIRE + 480.0, NOW - 0.5))
        assert agent.start_local == pytest.approx(480.0)  # taken at once: both are there
        assert agent.tick.t0 is None  # the control loop takes over anew (OFFBOARD, settle)
        st = agent.status()
        assert st["supersessions"] == 1 and st["superseded"] is None
        assert st["mission_time_s"] is None and st["mode"] != "holding"
        assert [e["event"] for e in agent.events if e["event"] == "superseded"] == ["superseded"]
        assert agent._tg.names == []  # no HOLD: the mission time in force is taken already
        assert [f.t0_unix for f in agent.flown] == [WIRE + 480.0]
        # the forger again: the captured attestation and message are older than those taken
        agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 3.0))
        agent._mission_message(_mission(470.0, 467.0, key))
        assert agent.in_force.refused["replay"] == 1
        assert agent.mission_gate.refused["replay"] == 1
        assert agent.start_local == pytest.approx(480.0) and agent.supersessions == 1
    finally:
        agent.links.close()


def test_a_superseded_mission_the_agent_cannot_replace_is_held_and_says_why():
    """The attack of the brief after a switch: the agent (started with the old file) took
    the old mission from a captured message and attestation; the supervisor's attestation
    of the switch's mission comes: the agent must not fly the old one alone. It commands
    HOLD, sends no setpoint, says why in its status and log, and stays so: the switch's
    mission is not its file's (``other_mission``), the old one is not in force."""
    key, raw = _keypair()
    _, clock, agent = _new_agent(raw)
    try:
        agent._tg = Group()
        agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 3.0))
        agent._mission_message(_mission(470.0, 467.0, key))
        _fly(agent, 500.0)

        def sent(*a, **k):
            raise AssertionError("a setpoint was sent while superseded")

        agent.links.send_setpoints = sent
        sha_b = body_sha256(OTHER)
        agent._mission_message(_mission(495.0, 495.0, key, OTHER))  # the switch's mission
        assert agent.mission_gate.refused["other_mission"] == 1
        agent._in_force_message(_attest(key, WIRE + 495.0, NOW - 0.2, sha=sha_b))
        assert agent.start_local is None and agent.tick.t0 is None
        assert agent._tg.names == ["hold"] and not agent.tick.engaged[0]
        st = agent.status()
        assert st["mode"] == "holding" and st["hold_reason"] == "superseded"
        assert st["superseded"]["in_force"] == {
            "sha256": sha_b,
            "t0_unix": WIRE + 495.0,
            "sent_unix": NOW - 0.2,
        }
        assert "not the mission" in st["superseded"]["why"]
        assert st["superseded"]["mission_time_s"] == pytest.approx(30.0)
        assert "not the one the supervisor attests" in st["start_waiting"]
        agent._send(500.02, np.zeros((agent.m, 3)))  # the control loop's: nothing goes out
        # the captured ones again, or the old flight's message: nothing moves it back
        agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 3.0))
        agent._mission_message(_mission(470.0, 467.0, key))
        clock.t += 2.0
        agent._in_force_message(_attest(key, WIRE + 495.0, NOW + 1.8, sha=sha_b))  # refresh
        assert agent.start_local is None and agent.supersessions == 1
        assert agent._tg.names == ["hold"]
    finally:
        agent.links.close()


def _switch(key, text: str, at: float, sent: float):
    from gcs.agent.mission_msg import SwitchMessage

    return SwitchMessage("s1", "new", text, SHA, at, at - 2.0, WIRE + sent).encode(key)


def _switched_agent(key, raw):
    """An agent flying the paper mission from WIRE + 470 that acknowledged a switch to
    OTHER at its mission time 40 s (time base WIRE + 510)."""
    _, clock, agent = _new_agent(raw)
    agent._tg = Group()
    agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 1.0))
    agent._mission_message(_mission(470.0, 467.0, key))
    _fly(agent, 500.0)
    ack = asyncio.run(agent.switch_message(_switch(key, OTHER, 40.0, 500.5)))
    assert json.loads(ack)["ok"] and agent.pending is not None
    return clock, agent


@pytest.mark.parametrize("order", ["in_force_first", "switch_first"])
def test_a_legitimate_switchs_attestations_in_either_order_hold_no_agent(order):
    """At the switch the supervisor attests the new mission (t0 at the switch time) at
    once; an agent's first tick past it may come a little before or after, and its last
    attestation of the old mission may still be on its way: no order holds the agent."""
    key, raw = _keypair()
    clock, agent = _switched_agent(key, raw)
    sha_b = body_sha256(OTHER)
    try:
        clock.t = 510.0
        late_old = _attest(key, WIRE + 470.0, WIRE + 509.9995)  # sent before the switch time
        new = _attest(key, WIRE + 510.0, WIRE + 510.0005, sha=sha_b)
        if order == "in_force_first":
            agent._in_force_message(late_old)
            agent._in_force_message(new)  # the supervisor switched a tick before this agent
            assert agent.pending is not None
            assert agent.switch_due(510.004)
        else:
            assert agent.switch_due(510.004)
            agent._in_force_message(late_old)  # the old mission's last, heard after
            agent._in_force_message(new)
        assert agent.superseded is None and agent.supersessions == 0
        assert agent.start_local == pytest.approx(510.0) and agent.tick.t0 is not None
        assert [f.sha256 for f in agent.flown] == [SHA, sha_b]
        # the retained message of the new mission and its refreshes: all its own
        agent._mission_message(_mission(510.0, 510.0, key, OTHER))
        clock.t = 512.0
        agent._in_force_message(_attest(key, WIRE + 510.0, WIRE + 512.0, sha=sha_b))
        assert agent.supersessions == 0 and agent._tg.names == []
        # a replay of the old mission's last attestation, by now or later: nothing
        agent._in_force_message(late_old)
        assert agent.supersessions == 0 and agent.in_force.refused["replay"] == 1
    finally:
        agent.links.close()


def test_an_agent_that_switched_alone_holds_when_the_old_mission_is_attested_after_it():
    """A switch acknowledged, then cancelled, the cancel lost (the broker away for the
    cancel window): the agent applies it alone. The supervisor goes on attesting the old
    mission, now dated after the switch time: the agent holds instead of flying the new
    mission alone, and does not go back to the old one (its file is the new one now)."""
    key, raw = _keypair()
    clock, agent = _switched_agent(key, raw)
    try:
        assert agent.switch_due(510.004)
        clock.t = 511.0
        agent._in_force_message(_attest(key, WIRE + 470.0, WIRE + 510.5))
        assert agent.start_local is None and agent.superseded is not None
        assert agent._tg.names == ["hold"] and agent.status()["hold_reason"] == "superseded"
        agent._mission_message(_mission(470.0, 467.0, key))  # the old mission's, retained
        assert agent.start_local is None
        assert agent.mission_gate.last_error.startswith("other_mission")
    finally:
        agent.links.close()


def test_what_does_not_supersede_a_mission_flown():
    """A newer attestation that is stale, or dated too far ahead, decides nothing; one
    that names the mission flown, or the pending switch's, is consistent; without
    supervisor keys nothing is checked; a switch pending is dropped with the mission."""
    key, raw = _keypair()
    sha_b = body_sha256(OTHER)
    clock, agent = _switched_agent(key, raw)
    try:
        clock.t = 508.0
        agent._in_force_message(_attest(key, WIRE + 499.0, WIRE + 501.5))  # 6.5 s old
        assert agent.supersessions == 0 and agent.in_force.newest.sent_unix == WIRE + 501.5
        gate, cur, now = agent.in_force, agent.flown[-1], WIRE + 508.0
        other = InForce(sha_b, TAG, WIRE + 499.0, now + 2.5)
        assert gate.supersedes(other, None, now, [cur]) is None  # too far ahead
        other = InForce(sha_b, TAG, WIRE + 499.0, now - 0.5)
        assert gate.supersedes(other, None, now, [cur]) is not None
        assert gate.supersedes(other, other, now, [cur]) is None  # not newer
        assert gate.supersedes(other, None, now, []) is None  # nothing flown
        own = InForce(SHA, TAG, WIRE + 470.0, now - 0.5)
        assert gate.supersedes(own, None, now, [cur]) is None
        # the switch pending is dropped with the mission superseded
        agent._in_force_message(_attest(key, WIRE + 499.0, now - 0.5))
        assert agent.supersessions == 1 and agent.pending is None
        assert agent.status()["switch_pending"] is None
        assert not agent.switch_due(510.004)
    finally:
        agent.links.close()
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(500.0)
    opt = AgentOptions(vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"))
    plain = FormationAgent(sc, opt, clock, lambda: clock.now() + WIRE, tag=TAG, text=TEXT)
    try:
        plain._mission_message(MissionMessage(sc.name, TEXT, WIRE + 470.0, WIRE + 467.0).encode())
        plain._in_force_message(_attest(key, WIRE + 480.0, NOW - 0.5))
        assert plain.start_local == pytest.approx(470.0) and plain.supersessions == 0
    finally:
        plain.links.close()


def test_the_supervisor_attests_no_mission_between_a_switchs_time_and_its_application():
    """The agents take an attestation of the mission flown before a switch, dated after
    the switch time, for a switch cancelled: the supervisor therefore attests the old
    mission only before the switch time, even when its refresh falls between that time
    and the switcher's application, and the new one at once after."""
    from gcs.agent.mission_msg import SwitchMessage
    from gcs.agent.supervisor import _Switch

    key, _ = _keypair()
    _, clock, sup = _flown_supervisor(key)
    other = load_mission_text(OTHER, "other.yaml")
    sup.t0 = sup.t_first = 480.0
    client = Client()

    def attestations():
        return [decode_in_force(d) for t, d, r in client.published if t == in_force_topic("f1")]

    async def main():
        task = asyncio.create_task(sup._announce(client))
        try:
            await _until_published(client, in_force_topic("f1"), 1)
            msg = SwitchMessage("s1", other.name, OTHER, SHA, 5.0, 3.0, WIRE + 481.0)
            sw = _Switch(msg, other, OTHER, 483.0, 485.0, 2.0)
            sw.outcome = asyncio.get_running_loop().create_future()
            sw.outcome.set_result(sw.at)  # every agent acknowledged: it stands
            sup.switching = sw
            clock.t = 482.5  # a refresh before the switch time: the old mission
            await _until_published(client, in_force_topic("f1"), 2)
            clock.t = 485.25  # the next refresh, past the switch time, not yet applied
            await asyncio.sleep(0.1)
            assert len(attestations()) == 2
            sup._apply_switch(sw)  # the switcher, late
            await _until_published(client, in_force_topic("f1"), 3)
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(main())
    atts = attestations()
    assert [(a.sha256, a.t0_unix) for a in atts] == [(SHA, WIRE + 480.0)] * 2 + [
        (body_sha256(OTHER), WIRE + 485.0)
    ]
    assert all(a.sent_unix < WIRE + 485.0 for a in atts[:2]) and atts[2].sent_unix >= WIRE + 485.0


def test_the_supervisor_attests_anew_when_it_hears_another_attestation_not_its_echo():
    """A captured attestation retained again is replaced at once (an agent it gave the
    old mission time holds within a round trip, not a refresh); the supervisor's own
    attestations coming back from the broker change nothing."""
    key, _ = _keypair()
    _, clock, sup = _flown_supervisor(key)
    client = Client()
    topic = in_force_topic("f1")

    def published():
        return [d for t, d, _ in client.published if t == topic]

    async def main():
        task = asyncio.create_task(sup._announce(client))
        try:
            await _until_published(client, topic, 1)
            for own in published():  # the echo
                assert sup.receive(topic, own, clock.now()) is None
            await asyncio.sleep(0.05)
            assert len(published()) == 1
            captured = _attest(key, WIRE + 40.0, WIRE + 30.0)
            assert sup.receive(topic, captured, clock.now()) is None
            await _until_published(client, topic, 2)
            assert len(published()) == 2
            sup.receive(topic, b"", clock.now())  # cleared: attested again too
            await _until_published(client, topic, 3)
            assert len(published()) == 3
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(main())
    assert {decode_in_force(d).t0_unix for d in published()} == {WIRE + 480.0}


class Links:
    """The own vehicle's link as the control loop uses it: ready, a home, its mode, what
    was sent and asked for (the agent's ``links`` otherwise untouched)."""

    def __init__(self, real) -> None:
        self.real = real
        self.offboard_now = True
        self.sent: list[float] = []
        self.asked: list[str] = []

    def ready(self, fresh):
        return np.array([True])

    def home_up(self):
        return np.array([0.0])

    def offboard(self, i: int) -> bool:
        return self.offboard_now

    def send_setpoints(self, t, refs, idx, home, vertical, climb_rate) -> None:
        self.sent.append(t)

    async def engage(self, i: int) -> bool:
        self.asked.append("engage")
        return True

    async def hold_all(self, timeout: float = 1.5) -> None:
        self.asked.append("hold")

    def close(self) -> None:
        self.real.close()

    def __getattr__(self, name):  # the rest (counters, TIMESYNC) as the real link's
        return getattr(self.real, name)


class Tasks:
    """The agent's task group: runs what it is given to its first await (a fake link's
    coroutines do not wait)."""

    def create_task(self, coro, name=None):
        with pytest.raises(StopIteration):
            coro.send(None)


def test_the_control_loop_of_a_superseded_agent_sends_nothing_then_flies_the_one_in_force():
    """Through the control tick itself: flying a flight given by a forger, the agent is
    superseded; with the mission in force not there yet it asks for HOLD and sends no
    setpoint however many ticks pass; when the supervisor's message comes it engages
    OFFBOARD again, waits ``settle_time`` and takes over at the mission time in force."""
    key, raw = _keypair()
    _, clock, agent = _new_agent(raw)
    links = agent.links = Links(agent.links)
    try:
        agent._tg = Tasks()
        agent._in_force_message(_attest(key, WIRE + 470.0, NOW - 3.0))
        agent._mission_message(_mission(470.0, 467.0, key))
        _fly(agent, 500.0)
        dt = agent.local.scenario.dt
        for i in range(agent.m):
            agent.health.arrived(i, 500.0)
        agent.broker_up = True
        agent._tick(500.0 + dt)
        assert agent.mode == "flying" and len(links.sent) == 1
        clock.t = 500.1
        agent._in_force_message(_attest(key, WIRE + 480.0, NOW))  # the flight in force
        assert links.asked == ["hold"] and agent.superseded is not None
        for k in range(2, 40):
            clock.t = 500.0 + k * dt
            agent._tick(clock.t)
        assert len(links.sent) == 1 and agent.tick.t0 is None
        assert agent.status()["mode"] == "holding"
        # the supervisor's retained message: taken; OFFBOARD asked for again (the vehicle
        # is in HOLD), the takeover settle_time after it is engaged
        links.offboard_now = False
        agent._mission_message(_mission(480.0, 477.0, key))
        assert agent.start_local == pytest.approx(480.0) and agent.superseded is None
        t = 500.0 + 40 * dt
        agent._tick(t)
        assert links.asked == ["hold", "engage"] and agent.tick.t0 is None
        links.offboard_now = True
        while agent.tick.t0 is None and t < 505.0:
            t += dt
            agent._tick(t)
        assert t - (500.0 + 41 * dt) == pytest.approx(agent.opt.settle_time, abs=1.5 * dt)
        assert agent.tick.mission_time(t) == pytest.approx(t - 480.0)
        assert len(links.sent) > 1 and agent.status()["mode"] == "engaging"
    finally:
        links.close()
