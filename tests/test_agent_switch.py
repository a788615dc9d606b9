"""An agent's side of the in-flight mission switch, without sockets: what it acknowledges
and what it refuses (forged, altered, unsigned, from another mission, not compiling, not
fitting the flight), a cancel, and the switch itself at the mission time every agent
shares, on the service's retarget (mission time, leader and law continuous)."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from network_helpers import MISSIONS

from gcs.agent.agent import AgentOptions, FormationAgent
from gcs.agent.mission_msg import (
    CancelMessage,
    MissionMessage,
    SwitchMessage,
    body_sha256,
    body_tag,
)
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.signed import sign_upload

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()
WIRE = 1.7e9


class Manual:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def _agent(keys=()):
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(
        vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"), mission_keys=keys
    )
    agent = FormationAgent(
        sc, opt, clock, lambda: clock.now() + WIRE, tag=body_tag(TEXT), text=TEXT
    )  # as gcs agent makes it
    agent.start_local = 40.0  # mission time 0 at clock 40 s
    return sc, clock, agent


def _answer(agent, data: bytes):
    ack = asyncio.run(agent.switch_message(data))
    return None if ack is None else json.loads(ack)


_SENT = [WIRE + 49.0]


def _sent() -> float:
    """A ``sent_unix`` just before the agents' clock (50 s + WIRE), newer each call."""
    _SENT[0] += 1e-3
    return _SENT[0]


def _switch(text=OTHER, at=20.0, sid="s1", frm=None, ack_by=None):
    frm = body_sha256(TEXT) if frm is None else frm
    ack_by = at - 2.0 if ack_by is None else ack_by
    return SwitchMessage(sid, "new", text, frm, at, ack_by, _sent())


def _cancel(sid: str) -> CancelMessage:
    return CancelMessage(sid, _sent())


def test_an_agent_acknowledges_a_good_switch_and_a_cancel_withdraws_it():
    _, _, agent = _agent()
    try:
        ack = _answer(agent, _switch().encode())
        assert ack == {"switch_id": "s1", "vehicle": 4, "ok": True, "error": None}
        assert agent.pending is not None and agent.status()["switch_pending"] == "s1"
        assert _answer(agent, _cancel("other").encode()) is None
        assert agent.pending is not None  # not its switch
        assert _answer(agent, _cancel("s1").encode()) is None
        assert agent.pending is None and agent.switches_cancelled == 1
        assert not agent.switch_due(1e6)  # nothing left to apply
    finally:
        agent.links.close()


def test_an_agent_reports_how_long_it_took_to_validate_the_last_mission():
    """The supervisor sizes its ack window from this (``validation_s``): measured on the
    agent's clock around the compile, here a fake 0.7 s delay on an injected clock."""
    _, clock, agent = _agent()
    try:
        assert agent.status()["validation_s"] is None  # the CLI sets the start's
        prepare = agent._prepare

        def slow(msg):
            clock.t += 0.7
            return prepare(msg)

        agent._prepare = slow
        assert _answer(agent, _switch(sid="s1").encode())["ok"] is True
        assert agent.status()["validation_s"] == pytest.approx(0.7)
        clock.t += 0.3
        assert _answer(agent, _cancel("s1").encode()) is None
        agent._prepare = prepare
        assert _answer(agent, _switch(text=TEXT + "\nbroken: [", sid="s2").encode())["ok"] is False
        assert agent.status()["validation_s"] == 0.0  # a refused one counts too
    finally:
        agent.links.close()


@pytest.mark.parametrize(
    ("message", "kind"),
    [
        (_switch(frm="0" * 64), "other_mission"),
        (_switch(text=OTHER.replace("duration: 200", "duration: -5")), "invalid"),
        (_switch(text=OTHER.replace("dt: 0.01", "dt: 0.02", 1)), "fleet"),
    ],
)
def test_an_agent_refuses_a_switch_it_cannot_fly_and_says_why(message, kind):
    _, _, agent = _agent()
    try:
        assert message.text != TEXT
        ack = _answer(agent, message.encode())
        assert ack["ok"] is False and ack["error"].startswith(kind), ack
        assert agent.pending is None
    finally:
        agent.links.close()


def test_a_forged_or_altered_switch_on_the_broker_is_refused():
    _, _, agent = _agent()
    try:
        d = json.loads(_switch().encode())
        forged = json.dumps({**d, "text": d["text"] + "# one more line\n"}).encode()
        assert _answer(agent, forged) is None  # not answerable: its hashes are not of it
        assert agent.status()["mission_refused"] == {"hash": 1}
        assert _answer(agent, b"\xff\xfe") is None
        assert agent.pending is None
    finally:
        agent.links.close()


def test_an_agent_with_operator_keys_takes_only_signed_switches():
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    _, _, agent = _agent((raw,))
    try:
        ack = _answer(agent, _switch().encode())
        assert ack["ok"] is False and ack["error"].startswith("unsigned")
        signed = sign_upload(OTHER.encode(), key).decode()
        tampered = signed.replace("duration: 200", "duration: 199")
        ack = _answer(agent, _switch(text=tampered, sid="s2").encode())
        assert ack["ok"] is False and ack["error"].startswith("bad_signature")
        ack = _answer(agent, _switch(text=signed, sid="s3").encode())
        assert ack["ok"] is True and agent.pending.msg.switch_id == "s3"
    finally:
        agent.links.close()


@pytest.mark.parametrize(("at", "ack_by"), [(9.0, 8.0), (20.0, 9.9)])
def test_an_agent_ready_after_the_ack_deadline_refuses_the_switch(at, ack_by):
    _, _clock, agent = _agent()  # mission time 10 s
    try:
        ack = _answer(agent, _switch(at=at, ack_by=ack_by).encode())
        assert ack["ok"] is False and ack["error"].startswith("late"), ack
        assert agent.pending is None  # the supervisor cancels it: not taken
        assert _answer(agent, _switch(at=20.0, ack_by=10.1, sid="s2").encode())["ok"]
    finally:
        agent.links.close()


def _fly(agent, sc, t):
    """Samples of the agent's own vehicle and its in-neighbours up to step time ``t``, then
    the takeover there (what the control loop does once the vehicle is in OFFBOARD)."""
    x = agent.local.scenario.initial_state
    for k in range(5):
        for i in range(agent.m):
            s = x[i].copy()
            s[:3] += s[3:] * (k - 4) * sc.dt
            agent.tracks.add(i, t + (k - 4) * sc.dt, s)
    agent.tick.take_over(t, t - agent.start_local)


def test_the_switch_is_applied_at_its_mission_time_on_the_services_retarget():
    sc, _, agent = _agent()
    try:
        old_ref = agent.tick.reference
        _fly(agent, sc, 45.0)
        alive = np.ones(agent.m, dtype=bool)
        assert np.isfinite(agent.tick.step(45.01, alive)).all()
        assert _answer(agent, _switch(at=20.0).encode())["ok"]
        # the supervisor's retained message of the new mission, heard a tick early
        agent._mission_message(MissionMessage("new", OTHER, WIRE + 60.0).encode())
        assert agent.status()["mission_error"] is None
        assert agent.start_local == 40.0  # the mission time in force is kept
        assert not agent.switch_due(59.995)  # mission time 19.995: not yet
        assert agent.tick.scenario.name == sc.name
        t = 60.004  # this agent's first tick at or after mission time 20 (its own grid)
        assert agent.switch_due(t)
        # the new mission's time is 0 at the switch time every agent shares
        assert agent.tick.mission_time(t) == pytest.approx(0.004)
        assert agent.start_local == pytest.approx(60.0)
        assert agent.tick.scenario.duration == 200.0 and agent.fleet_scenario.name != sc.name
        # the leader does not jump: the new one starts where the old one is then
        new0 = agent.tick.reference.leader(np.array([0.0]))[0, :2]
        np.testing.assert_allclose(new0, old_ref.leader(np.array([20.0]))[0, :2], atol=1e-9)
        # the payloads carry the new tag, neighbours still on the old one are heard
        assert agent.tag == body_tag(OTHER)
        assert set(agent.table.tags) == {body_tag(TEXT), body_tag(OTHER)}
        assert agent.status()["switches"] == [
            {"t": pytest.approx(20.004), "mission": agent.fleet_scenario.name, "switch_id": "s1"}
        ]
        # the law flies on from there
        assert np.isfinite(agent.tick.step(t + sc.dt, alive)).all()
        # the retained mission message of the new mission (the supervisor's, after the
        # switch) is the agent's own now
        agent._mission_message(MissionMessage("new", OTHER, WIRE + 60.0).encode())
        assert agent.status()["mission_error"] is None
    finally:
        agent.links.close()


def test_a_switch_cancelled_while_it_is_checked_is_not_applied():
    _, _, agent = _agent()

    async def main():
        checking = asyncio.create_task(agent.switch_message(_switch(sid="s9").encode()))
        await asyncio.sleep(0)  # the check has started (its parse runs in a thread)
        assert await agent.switch_message(_cancel("s9").encode()) is None
        return await checking

    try:
        assert asyncio.run(main()) is None  # no ack: the supervisor decided already
        assert agent.pending is None
    finally:
        agent.links.close()


def _keypair():
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return key, raw


def _supervised_agent(raw: bytes):
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(
        vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"), supervisor_keys=(raw,)
    )
    agent = FormationAgent(
        sc, opt, clock, lambda: clock.now() + WIRE, tag=body_tag(TEXT), text=TEXT
    )
    agent.start_local = 40.0
    return agent


def test_with_supervisor_keys_forged_replayed_and_stale_switch_messages_are_refused():
    key, raw = _keypair()
    forger, _ = _keypair()
    agent = _supervised_agent(raw)
    try:
        refused = agent.mission_gate.refused
        # forged: unsigned, signed by another key, or altered after signing
        assert _answer(agent, _switch(sid="f1").encode()) is None
        assert _answer(agent, _switch(sid="f2").encode(forger)) is None
        signed = _switch(sid="f3").encode(key)
        assert b'"apply_at_s": 20.0' in signed
        assert _answer(agent, signed.replace(b'"apply_at_s": 20.0', b'"apply_at_s": 21.0')) is None
        assert dict(refused) == {"unsigned": 1, "bad_signature": 2}
        assert agent.pending is None  # none answered, none taken
        # stale: issued more than 10 s ago, or dated ahead of the agent's clock
        old = SwitchMessage("o1", "new", OTHER, body_sha256(TEXT), 20.0, 18.0, WIRE + 39.0)
        ahead = SwitchMessage("o2", "new", OTHER, body_sha256(TEXT), 20.0, 18.0, WIRE + 53.0)
        assert _answer(agent, old.encode(key)) is None
        assert _answer(agent, ahead.encode(key)) is None
        assert refused["stale"] == 2 and agent.pending is None
        # the supervisor's own: taken
        earlier_cancel = _cancel("s1").encode(key)  # captured before the switch was sent
        good = _switch(sid="s1").encode(key)
        assert _answer(agent, good)["ok"] is True and agent.pending.msg.switch_id == "s1"
        # replayed: the same switch again, or an older signed cancel of it
        assert _answer(agent, good) is None
        assert _answer(agent, earlier_cancel) is None
        assert refused["replay"] == 2
        assert agent.pending is not None  # still pending: neither changed anything
        # a forged cancel does not withdraw it either; the supervisor's does
        assert _answer(agent, _cancel("s1").encode()) is None
        assert _answer(agent, _cancel("s1").encode(forger)) is None
        assert agent.pending is not None and agent.switches_cancelled == 0
        assert _answer(agent, _cancel("s1").encode(key)) is None
        assert agent.pending is None and agent.switches_cancelled == 1
        st = agent.status()
        assert st["mission_refused"] == {
            "unsigned": 2,
            "bad_signature": 3,
            "stale": 2,
            "replay": 2,
        }
        assert agent.switch_gate.accepted == 2
    finally:
        agent.links.close()


def test_without_supervisor_keys_replayed_and_stale_messages_are_still_refused():
    _, _, agent = _agent()
    try:
        good = _switch(sid="s1").encode()
        assert _answer(agent, good)["ok"] is True
        assert _answer(agent, good) is None  # a duplicate or a replay changes nothing
        stale = CancelMessage("s1", WIRE + 30.0).encode()
        assert _answer(agent, stale) is None
        assert agent.pending is not None
        assert dict(agent.mission_gate.refused) == {"replay": 1, "stale": 1}
        assert agent.status()["mission_error"].startswith("stale: ")
    finally:
        agent.links.close()


def _attest(key, text: str, t0_unix: float, sent: float = WIRE + 49.5) -> bytes:
    """The supervisor's attestation that ``text`` with mission time 0 at ``t0_unix`` is
    in force as of ``sent`` (the agents' clock reads WIRE + 50 s)."""
    from gcs.agent.in_force import InForce

    return InForce(body_sha256(text), body_tag(text), t0_unix, sent).encode(key)


def _supervised(raw: bytes, **kw):
    """An agent with the supervisor's key that has not heard mission time 0 yet."""
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(
        vehicle=4,
        mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"),
        supervisor_keys=(raw,),
        **kw,
    )
    agent = FormationAgent(
        sc, opt, clock, lambda: clock.now() + WIRE, tag=body_tag(TEXT), text=TEXT
    )
    return sc, agent


def test_with_supervisor_keys_the_mission_time_comes_only_from_a_signed_message():
    """t0_unix sets every agent's mission clock: a retained mission or start message
    unsigned, forged, altered or older than one taken is refused, counted and logged,
    and the flight in progress goes on as it was."""
    from gcs.agent.mission_msg import encode_start

    key, raw = _keypair()
    forger, _ = _keypair()
    sc, agent = _supervised(raw)
    try:
        refused = agent.mission_gate.refused
        msg = MissionMessage(sc.name, TEXT, WIRE + 40.0, WIRE + 37.0)
        split = MissionMessage(sc.name, TEXT, WIRE + 45.0, WIRE + 38.0)  # another clock
        agent._mission_message(split.encode())  # unsigned
        agent._mission_message(split.encode(forger))  # another key
        good = msg.encode(key)
        assert b'"t0_unix": 1700000040.0' in good
        altered = good.replace(b'"t0_unix": 1700000040.0', b'"t0_unix": 1700000045.0')
        agent._mission_message(altered)  # the time changed after signing
        tag = body_tag(TEXT)
        agent._start_message(encode_start(WIRE + 45.0, tag))  # unsigned start message
        agent._start_message(encode_start(WIRE + 45.0, tag, forger, WIRE + 38.0))
        assert agent.start_local is None  # none of them set the mission clock
        assert dict(refused) == {"unsigned": 1, "bad_signature": 2}
        assert agent.status()["start_refused"] == 2
        assert agent.status()["start_error"].startswith("bad_signature: not signed by the")
        signed_start = encode_start(WIRE + 40.0, tag, key, WIRE + 38.5)
        assert b'"t0_unix": 1700000040.0' in signed_start
        agent._start_message(signed_start.replace(b"1700000040.0", b"1700000045.0"))  # altered
        assert agent.start_refused == 3 and agent.start_local is None
        attested = _attest(key, TEXT, WIRE + 40.0)
        agent._in_force_message(attested)  # the supervisor says it is in force now
        agent._mission_message(good)
        assert agent.start_local == pytest.approx(40.0)
        assert agent.status()["mission_error"] is None
        # flying: what comes later changes nothing, whatever it says
        _fly(agent, sc, 45.0)
        alive = np.ones(agent.m, dtype=bool)
        before = agent.tick.step(45.01, alive).copy()
        agent._mission_message(good)  # the same retained message again: taken, no change
        agent._mission_message(split.encode(forger))
        older = MissionMessage(sc.name, TEXT, WIRE + 45.0, WIRE + 36.0).encode(key)
        agent._mission_message(older)  # the supervisor's, but older than the one taken
        agent._start_message(encode_start(WIRE + 45.0, tag))
        assert refused["replay"] == 1 and refused["bad_signature"] == 3
        assert agent.mission_gate.accepted == 2
        assert agent.start_local == pytest.approx(40.0)
        assert agent.tick.mission_time(45.02) == pytest.approx(5.02)
        twin = _supervised(raw)[1]
        try:
            twin._in_force_message(attested)
            twin._mission_message(good)
            _fly(twin, sc, 45.0)
            np.testing.assert_array_equal(twin.tick.step(45.01, alive), before)
            np.testing.assert_array_equal(
                agent.tick.step(45.02, alive), twin.tick.step(45.02, alive)
            )
        finally:
            twin.links.close()
    finally:
        agent.links.close()


def test_with_supervisor_keys_a_signed_start_message_sets_the_mission_time():
    from gcs.agent.mission_msg import encode_start
    from gcs.agent.start import start_payload

    key, raw = _keypair()
    _, agent = _supervised(raw)
    try:
        tag = body_tag(TEXT)
        agent._in_force_message(_attest(key, TEXT, WIRE + 42.0))
        # python -m gcs.agent.start --supervisor-key FILE
        agent._start_message(start_payload(TEXT, WIRE + 42.0, key, WIRE + 39.0))
        assert agent.start_local == pytest.approx(42.0) and agent.start_refused == 0
        agent._start_message(encode_start(WIRE + 44.0, tag, key, WIRE + 38.0))  # older
        agent._start_message(encode_start(WIRE + 44.0, body_tag(OTHER), key, WIRE + 40.0))
        assert agent.start_local == pytest.approx(42.0) and agent.start_refused == 2
        assert agent.start_error.startswith("other_mission")
    finally:
        agent.links.close()


def test_with_an_agent_key_every_ack_is_signed_and_newer_than_the_last():
    from gcs.agent.mission_msg import decode_ack
    from gcs.service.signed import verify_upload

    key, raw = _keypair()
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(
        vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"), agent_key=key
    )
    agent = FormationAgent(
        sc, opt, clock, lambda: clock.now() + WIRE, tag=body_tag(TEXT), text=TEXT
    )
    agent.start_local = 40.0
    try:
        acks = [
            asyncio.run(agent.switch_message(_switch(sid="s1").encode())),
            asyncio.run(agent.switch_message(_switch(sid="s2", frm="0" * 64).encode())),
        ]
        for data in acks:
            verify_upload(data, (raw,))
        got = [decode_ack(data) for data in acks]
        assert got[0]["ok"] is True and got[1]["error"].startswith("other_mission")
        assert got[0]["sent_unix"] == pytest.approx(WIRE + 50.0)
        assert got[1]["sent_unix"] > got[0]["sent_unix"]  # the clock did not move: still newer
    finally:
        agent.links.close()


def test_a_restarted_agent_with_a_replay_state_refuses_what_it_took_before(tmp_path):
    """Without the state file a restarted agent would take a captured message of the
    last 10 s again; with it, the marks survive the restart."""
    key, raw = _keypair()
    state = tmp_path / "agent4.replay.json"
    sc, first = _supervised(raw, replay_state=str(state))
    first.start_local = 40.0
    try:
        switch = _switch(sid="s1").encode(key)
        mission = MissionMessage(sc.name, TEXT, WIRE + 40.0, WIRE + 45.0).encode(key)
        first._mission_message(mission)
        assert _answer(first, switch)["ok"] is True
        cancel = _cancel("s1").encode(key)
        assert _answer(first, cancel) is None and first.switches_cancelled == 1
    finally:
        first.links.close()
    saved = json.loads(state.read_text())
    assert set(saved["fleets"]["f1"]) == {"switch", "mission"}
    assert [p.name for p in tmp_path.iterdir()] == [state.name]  # no temporary file left
    _, again = _supervised(raw, replay_state=str(state))  # restarted
    again.start_local = 40.0
    try:
        assert _answer(again, switch) is None  # the switch it took, replayed: refused
        assert _answer(again, cancel) is None
        older = MissionMessage(sc.name, TEXT, WIRE + 30.0, WIRE + 44.0).encode(key)
        again._mission_message(older)
        assert dict(again.mission_gate.refused) == {"replay": 3} and again.pending is None
        again._mission_message(mission)  # the retained message in force: still taken
        assert again.status()["mission_error"] is None
        assert _answer(again, _switch(sid="s2").encode(key))["ok"] is True  # a new one is
    finally:
        again.links.close()
    # without the file, the same restart takes the replayed switch
    _, forgetful = _supervised(raw)
    forgetful.start_local = 40.0
    try:
        assert _answer(forgetful, switch)["ok"] is True
    finally:
        forgetful.links.close()


def test_the_replay_state_keeps_other_fleets_and_a_damaged_one_stops_the_agent(tmp_path):
    from fcbase.errors import ConfigError
    from gcs.agent.auth import ReplayMarks

    state = tmp_path / "marks.json"
    a = ReplayMarks("a", state)
    a.advance("switch", 10.0)
    a.advance("switch", 5.0)  # never back
    b = ReplayMarks("b", state)
    b.advance("start", 7.0)
    assert ReplayMarks("a", state).get("switch") == 10.0
    assert ReplayMarks("b", state).get("start") == 7.0
    assert ReplayMarks("c", state).get("switch") == float("-inf")
    assert state.stat().st_mode & 0o077 == 0  # only its owner reads it
    state.write_text('{"version": 1, "fleets": {"a": {"switch": "soon"}}}')
    with pytest.raises(ConfigError, match="remove it"):
        ReplayMarks("a", state)
    state.write_text("{trunc")
    with pytest.raises(ConfigError, match="is not one"):
        ReplayMarks("a", state)


def test_a_replay_state_that_cannot_be_written_keeps_the_marks_in_memory(tmp_path):
    from gcs.agent.auth import ReplayMarks

    where = tmp_path / "gone"
    where.mkdir()
    marks = ReplayMarks("f1", where / "marks.json")
    where.rmdir()  # its directory removed under the running agent
    marks.advance("switch", 10.0)
    assert marks.get("switch") == 10.0 and marks.save_errors == 1
