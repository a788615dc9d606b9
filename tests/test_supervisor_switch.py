"""The in-flight mission switch of the supervisor of agents, without a broker: the switch
and cancel messages, the ack window from measured delays, every agent acknowledging (the
switch applied at its mission time), one silent or refusing agent (cancelled for all, the
uploader told why), and uploads through the service's intake (a bad one refused with its
file, line and key path, the flight not disturbed)."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from network_helpers import MISSIONS

from fcbase.errors import ConfigError
from gcs.agent.mission_msg import (
    CancelMessage,
    MissionMessage,
    MissionRefusedError,
    SwitchMessage,
    body_sha256,
    decode_switch,
    encode_ack,
)
from gcs.agent.payload import AgentState, encode
from gcs.agent.supervisor import AgentsIntake, AgentSupervisor, SupervisorOptions
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()
WIRE = 1.7e9


class Virtual:
    """A clock the test moves; its sleeps end once it reads their time."""

    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def set(self, t: float) -> None:
        self.t = t

    async def sleep_until(self, t: float) -> None:
        while self.t < t:  # noqa: ASYNC110 (the test moves it: polled)
            await asyncio.sleep(0.001)

    async def sleep(self, d: float) -> None:
        await self.sleep_until(self.t + d)


def _flying(tmp_path=None):
    """A supervisor whose agents fly paper-section4 since mission time 0 at clock 100 s,
    now at mission time 10 s; what it would publish is kept in ``sent``."""
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Virtual(100.0)
    opt = SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f1"), run_dir=tmp_path)
    sup = AgentSupervisor(sc, opt, clock, lambda: clock.now() + WIRE, text=TEXT)
    sup.flown = MissionMessage(sc.name, TEXT, sup.timebase.to_wire(100.0))
    sup.t0 = sup.t_first = 100.0
    clock.set(110.0)
    sent: list[bytes] = []

    async def send(data: bytes) -> bool:
        sent.append(data)
        return True

    sup._send = send
    return sc, clock, sup, sent


def _ack(sup, vid, switch_id, error=None):
    topic = f"formation/f1/agents/{vid}/switch_ack"
    return sup.receive(topic, encode_ack(switch_id, vid, error), sup.clock.now())


async def _until(cond, what: str, limit: float = 10.0) -> None:
    async with asyncio.timeout(limit):
        while not cond():  # noqa: ASYNC110 (a condition of the code under test: polled)
            await asyncio.sleep(0.002)


def test_switch_and_cancel_messages_round_trip():
    msg = SwitchMessage("abc", "paper-reconfigure", OTHER, body_sha256(TEXT), 12.5, 11.0)
    assert decode_switch(msg.encode()) == msg
    assert decode_switch(CancelMessage("abc").encode()) == CancelMessage("abc")


@pytest.mark.parametrize(
    ("edit", "kind"),
    [
        (lambda d: b"[1, 2]", "malformed"),
        (lambda d: json.dumps({**d, "kind": "apply"}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "extra": 1}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "apply_at_s": "soon"}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "apply_at_s": -1.0}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "ack_by_s": 13.0}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "version": 1}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "sent_unix": None}).encode(), "malformed"),
        (
            lambda d: json.dumps({"version": 2, "kind": "cancel", "switch_id": "a"}).encode(),
            "malformed",
        ),
        # a message altered on the way, or forged without recomputing the hashes
        (lambda d: json.dumps({**d, "text": d["text"] + "# x\n"}).encode(), "hash"),
        (lambda d: json.dumps({**d, "mission_tag": "00000000"}).encode(), "hash"),
    ],
)
def test_a_bad_switch_message_is_refused_with_its_kind(edit, kind):
    d = json.loads(SwitchMessage("abc", "m", OTHER, body_sha256(TEXT), 12.5, 11.0).encode())
    with pytest.raises(MissionRefusedError) as err:
        decode_switch(edit(d))
    assert err.value.kind == kind


def test_the_windows_follow_the_delays_measured_from_the_agents_states():
    sc, _clock, sup, _ = _flying()
    window, lead = sup.switch_windows()
    assert window == sup.opt.switch_min_window  # nothing measured: the floor
    assert lead == pytest.approx(2 * window + 2 * sc.dt)
    for d in (0.1, 0.3):  # mean 0.2 s one way
        sup.by_id[3].delay.add(d)
    sup.by_id[5].delay.add(0.05)
    window, lead = sup.switch_windows()
    assert window == pytest.approx(sup.opt.switch_delay_factor * 0.2)
    assert lead == pytest.approx(2 * window + 2 * sc.dt)
    # and the agents' compile of the text: as long as the upload's validation took here
    window, _ = sup.switch_windows(0.1)
    assert window == pytest.approx(
        sup.opt.switch_delay_factor * 0.2 + 0.1 * sup.opt.switch_check_factor
    )


def test_the_window_holds_the_validation_time_the_agents_report():
    """Six agents on two busy cores compile slower than the supervisor's worker: the
    window holds a high quantile of what they report (``validation_s``), with margin;
    what is not a time (a forged status) is ignored, and no report widens it past a cap."""
    from gcs.agent.supervisor import MAX_AGENT_VALIDATION

    sc, _clock, sup, _ = _flying()
    sup.by_id[3].delay.add(0.05)
    base = sup.opt.switch_delay_factor * 0.05
    assert sup.switch_windows(0.2)[0] == pytest.approx(max(1.0, base + 0.2))
    for vid, v in zip(sc.vehicle_ids, (0.3, 0.4, 0.5, 0.6, 0.7, 1.4), strict=True):
        sup.agent_status[vid] = {"status": "online", "validation_s": v}
    assert sup.agents_validation() == 1.4  # the 0.9 quantile of six: the slowest
    window, lead = sup.switch_windows(0.2)
    assert window == pytest.approx(base + sup.opt.switch_agent_check_factor * 1.4)
    assert lead == pytest.approx(2 * window + 2 * sc.dt)
    # the supervisor's own validation counts when it is the longer
    assert sup.switch_windows(4.0)[0] == pytest.approx(base + 4.0)
    # hostile or missing values: ignored; a huge one capped
    for vid, v in zip(sc.vehicle_ids, (float("nan"), -5.0, "9", True, None, 0.5), strict=True):
        sup.agent_status[vid] = {"status": "online", "validation_s": v}
    assert sup.agents_validation() == 0.5
    sup.agent_status[2] = {"validation_s": 1e9}
    assert sup.agents_validation() == MAX_AGENT_VALIDATION
    sup.agent_status[2] = {"validation_s": float("inf")}
    assert sup.agents_validation() == MAX_AGENT_VALIDATION
    sup.agent_status.clear()
    assert sup.agents_validation() == 0.0


def test_every_agent_acknowledges_and_the_record_switches_at_the_mission_time():
    async def main():
        sc, clock, sup, sent = _flying()
        other = load_mission_text(OTHER, "other.yaml")
        task = asyncio.create_task(sup._switcher())
        try:
            at_flight = sup.switch_mission(other, OTHER)
            sw = sup.switching
            window, lead = sup.switch_windows()
            # on the old mission's step grid, at least the lead ahead
            assert sw.msg.apply_at_s >= 10.0 + lead - 1e-9
            assert sw.msg.apply_at_s / sc.dt == pytest.approx(round(sw.msg.apply_at_s / sc.dt))
            assert at_flight == pytest.approx(sw.msg.apply_at_s)
            with pytest.raises(ConfigError, match="in progress"):
                sup.switch_mission(other, OTHER)  # one switch at a time
            await _until(lambda: sent, "the switch published")
            got = decode_switch(sent[0])
            assert got == sw.msg and got.from_sha256 == body_sha256(TEXT)
            assert got.ack_by_s == pytest.approx(10.0 + window)  # the agents are told
            assert sw.ack_by == pytest.approx(100.0 + got.ack_by_s)
            for vid in sc.vehicle_ids:
                assert _ack(sup, vid, got.switch_id) is None
            assert await sw.outcome == pytest.approx(100.0 + got.apply_at_s)
            assert sup.scenario is sc  # not before its time
            clock.set(100.0 + got.apply_at_s)
            await _until(lambda: sup.scenario is other, "the switch applied")
            assert sup.mission_time() == pytest.approx(0.0)
            assert sup.flight_time() == pytest.approx(got.apply_at_s)
            assert sup.flown.t0_unix == pytest.approx(WIRE + 100.0 + got.apply_at_s)
            assert sup.flown.sha256 == body_sha256(OTHER)
            assert sup.rec.switches == [{"t": pytest.approx(got.apply_at_s), "mission": other.name}]
            assert sup.switch_log[-1]["outcome"] == "applied"
            assert len(sent) == 1  # no cancel
            # states of both missions' tags are taken around the switch
            x = np.array(other.initial_state[0])
            for k, tag in enumerate((body_tag_of(TEXT), body_tag_of(OTHER))):
                t = clock.now() + 0.01 * (k + 1)
                state = encode(AgentState(1, tag, k, WIRE + t - 0.005, x))
                assert sup.receive("formation/f1/agents/1/state", state, t) is None
        finally:
            task.cancel()

    asyncio.run(main())


def body_tag_of(text: str) -> int:
    return MissionMessage("x", text, 0.0).tag


@pytest.mark.parametrize("refuse", [False, True])
def test_one_agent_silent_or_refusing_cancels_the_switch_for_all(refuse):
    async def main():
        sc, clock, sup, sent = _flying()
        other = load_mission_text(OTHER, "other.yaml")
        task = asyncio.create_task(sup._switcher())
        try:
            sup.switch_mission(other, OTHER)
            sw = sup.switching
            await _until(lambda: sent, "the switch published")
            for vid in sc.vehicle_ids[:-1]:
                _ack(sup, vid, sw.msg.switch_id)
            assert _ack(sup, 2, "not-this-one") == "stale"
            if refuse:
                _ack(sup, 6, sw.msg.switch_id, "bad_signature: not signed by an operator key")
            else:
                await asyncio.sleep(0.05)
                assert not sw.outcome.done()  # waits the window out
                clock.set(sw.ack_by + 1e-6)
            with pytest.raises(ConfigError) as err:
                await sw.outcome
            if refuse:
                assert "agent 6 refused it: bad_signature" in str(err.value)
            else:
                assert "agents [6] did not acknowledge" in str(err.value)
                assert "cancelled for every agent" in str(err.value)
            await _until(lambda: len(sent) == 2, "the cancel published")
            cancel = decode_switch(sent[1])
            assert isinstance(cancel, CancelMessage) and cancel.switch_id == sw.msg.switch_id
            assert cancel.sent_unix > sw.msg.sent_unix  # newer than the switch it cancels
            assert sup.switching is None and sup.switch_log[-1]["outcome"] == "cancelled"
            clock.set(100.0 + sw.msg.apply_at_s + 1.0)
            await asyncio.sleep(0.05)
            assert sup.scenario is sc and sup.flown.sha256 == body_sha256(TEXT)
            assert sup.mission_time() == pytest.approx(sw.msg.apply_at_s + 1.0)
            sup.switch_mission(other, OTHER)  # and the next upload may try again
            assert sup.switching is not None
        finally:
            task.cancel()

    asyncio.run(main())


def test_with_a_supervisor_key_every_switch_and_cancel_is_signed_and_newer_than_the_last():
    from dataclasses import replace

    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from gcs.agent.mission_msg import MissionGate, SwitchGate
    from gcs.service.signed import verify_upload

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)

    async def main():
        sc, clock, sup, sent = _flying()
        sup.opt = replace(sup.opt, supervisor_key=key)
        other = load_mission_text(OTHER, "other.yaml")
        task = asyncio.create_task(sup._switcher())
        try:
            sup.switch_mission(other, OTHER)
            sw = sup.switching
            await _until(lambda: sent, "the switch published")
            clock.set(sw.ack_by + 1e-6)  # nobody acknowledges: cancelled
            await _until(lambda: len(sent) == 2, "the cancel published")
        finally:
            task.cancel()
        # an agent with the supervisor's public key takes both, in order
        gate = SwitchGate(MissionGate(1, TEXT), (raw,))
        now = sup.timebase.to_wire(clock.now())
        for data in sent:
            verify_upload(data, (raw,))
        got = [gate.check(data, now) for data in sent]
        assert isinstance(got[0], SwitchMessage) and got[0].switch_id == sw.msg.switch_id
        assert isinstance(got[1], CancelMessage) and got[1].switch_id == sw.msg.switch_id
        assert sc.name == sup.scenario.name and not gate.gate.refused

    asyncio.run(main())


def test_a_switch_that_does_not_fit_the_agents_is_refused_before_anything_is_published():
    _sc, _clock, sup, sent = _flying()
    other_dt = TEXT.replace("dt: 0.01", "dt: 0.02")
    assert other_dt != TEXT
    with pytest.raises(ConfigError, match="dt"):
        sup.switch_mission(load_mission_text(other_dt, "dt.yaml"), other_dt)
    assert sup.switching is None and not sent


def test_a_switch_that_changes_in_neighbours_waits_longer_for_the_acks():
    from gcs.agent.supervisor import neighbour_changes

    sc, _clock, sup, _sent = _flying()
    # vehicle 1 hears 3 instead of 2 (G1's edge 2 -> 1 becomes 3 -> 1)
    moved = TEXT.replace("edges: [[2, 1, tau2]", "edges: [[3, 1, tau2]")
    assert moved != TEXT
    new = load_mission_text(moved, "moved.yaml")
    assert neighbour_changes(sc, new) == {1: (3, 6)}
    assert neighbour_changes(sc, sc) == {}
    window, _ = sup.switch_windows()

    async def main():
        sup.switch_mission(new, moved)
        return sup.switching

    sw = asyncio.run(main())
    # the window holds an agent's wait for a new in-neighbour's first state
    assert sw.window == pytest.approx(window + sup.opt.lost_after)
    assert sup.switch_log[-1]["in_neighbours"] == {"1": [3, 6]}


def test_uploads_through_the_intake_wait_for_the_agents_and_bad_ones_change_nothing():
    async def main():
        sc, clock, sup, sent = _flying()
        intake = AgentsIntake(sup, max_upload_bytes=1 << 18, upload_timeout=20.0)
        await asyncio.to_thread(intake.start)
        task = asyncio.create_task(sup._switcher())
        try:
            # a bad upload: refused with its file, line and key path; nothing published
            bad = OTHER.replace("duration: 200", "duration: -5")
            assert bad != OTHER
            ack = await intake.handle(bad.encode(), "formation/f1/mission/upload")
            assert not ack["accepted"] and ack["reason"] == "invalid"
            assert any(
                e.startswith("formation/f1/mission/upload:") and "duration" in e
                for e in ack["errors"]
            ), ack["errors"]
            assert not sent and sup.switching is None and sup.scenario is sc

            # a good one: the ack waits for the agents; one silent agent refuses it
            pending = asyncio.create_task(intake.handle(OTHER.encode(), "upload.yaml"))
            await _until(lambda: sent, "the switch published", 30.0)
            sw = sup.switching
            for vid in sc.vehicle_ids[1:]:
                _ack(sup, vid, sw.msg.switch_id)
            clock.set(sw.ack_by + 1e-6)
            ack = await pending
            assert not ack["accepted"] and ack["reason"] == "agents"
            assert "agents [1] did not acknowledge" in ack["errors"][0]
            assert ack["errors"][0].startswith("upload.yaml:0: agents:")
            assert intake.uploads["agents"] == 1 and intake.uploads["accepted"] == 0

            # again, every agent acknowledges: accepted, effective at the switch time
            pending = asyncio.create_task(intake.handle(OTHER.encode(), "upload.yaml"))
            await _until(lambda: len(sent) == 3, "the second switch published", 30.0)
            sw = sup.switching
            for vid in sc.vehicle_ids:
                _ack(sup, vid, sw.msg.switch_id)
            ack = await pending
            assert ack["accepted"] and ack["switch_id"] == sw.msg.switch_id
            assert ack["effective_at_s"] == pytest.approx(sw.msg.apply_at_s)
            assert intake.uploads["accepted"] == 1
        finally:
            task.cancel()
            intake.close()

    asyncio.run(main())


def test_the_live_view_uploads_through_the_agents_intake():
    """An upload over HTTP (the live view beside `serve --agents`) is acked as an MQTT one
    is: accepted only once every agent acknowledged the switch."""
    from gcs.agent.supervisor import AgentsIntake
    from gcs.web.server import WebSettings, WebView

    _, _, sup, _ = _flying()
    view = WebView(WebSettings("127.0.0.1", 0, "t" * 32), sup)
    assert type(view.intake) is AgentsIntake
    view.intake.close()


def test_the_supervisor_key_is_an_agents_option_and_must_be_private(tmp_path, capsys):
    from gcs.cli import main

    mission = str(MISSIONS / "paper-section4.yaml")
    assert main(["serve", "--mission", mission, "--supervisor-key", "k.pem"]) == 2
    assert "--supervisor-key applies only to --agents" in capsys.readouterr().err
    assert main(["serve", "--mission", mission, "--agent-keys", str(tmp_path)]) == 2
    assert "--agent-keys applies only to --agents" in capsys.readouterr().err
    key = tmp_path / "supervisor.key"
    key.write_text("not a key")
    key.chmod(0o644)
    argv = ["serve", "--agents", "--mqtt", "mqtt://127.0.0.1:1", "--fleet", "f1"]
    argv += ["--run-dir", str(tmp_path / "run"), "--supervisor-key", str(key)]
    assert main(argv) == 2
    assert "readable by others: chmod 600" in capsys.readouterr().err


def _keys(n: int):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    out = []
    for _ in range(n):
        key = Ed25519PrivateKey.generate()
        raw = key.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw
        )
        out.append((key, raw))
    return out


def test_with_agent_keys_unsigned_forged_altered_stale_and_replayed_acks_are_ignored():
    """A forged refusal would cancel the switch for all: with --agent-keys only an ack
    signed by its own agent's key, fresh and newer than that agent's last, counts."""
    from dataclasses import replace

    pairs = _keys(7)
    agent_keys = {vid: (pairs[vid - 1][1],) for vid in range(1, 7)}
    forger = pairs[6][0]

    async def main():
        sc, clock, sup, sent = _flying()
        sup.opt = replace(sup.opt, agent_keys=agent_keys)
        other = load_mission_text(OTHER, "other.yaml")
        task = asyncio.create_task(sup._switcher())
        topic = "formation/f1/agents/{}/switch_ack".format
        now_wire = WIRE + clock.now()

        def signed(vid, error=None, sent=None, key=None):
            key = pairs[vid - 1][0] if key is None else key
            s = now_wire - 0.01 if sent is None else sent
            return encode_ack(sw.msg.switch_id, vid, error, key, s)

        try:
            sup.switch_mission(other, OTHER)
            sw = sup.switching
            await _until(lambda: sent, "the switch published")
            refusal = "bad_signature: forged"
            # unsigned; signed by another key (another agent's, or nobody's); altered
            assert _ack(sup, 3, sw.msg.switch_id, refusal) == "ack_unsigned"
            assert sup.receive(topic(3), signed(3, refusal, key=pairs[1][0]), clock.now()) == (
                "ack_bad_signature"
            )
            assert sup.receive(topic(3), signed(3, refusal, key=forger), clock.now()) == (
                "ack_bad_signature"
            )
            good = signed(3, sent=now_wire - 0.02)
            altered = good.replace(b'"ok": true, "error": null', b'"ok": false, "error": "x"')
            assert altered != good
            assert sup.receive(topic(3), altered, clock.now()) == "ack_bad_signature"
            # stale: signed 20 s ago, or 5 s ahead of the supervisor's clock
            old = signed(3, refusal, sent=now_wire - 20.0)
            assert sup.receive(topic(3), old, clock.now()) == "ack_stale"
            ahead = signed(3, refusal, sent=now_wire + 5.0)
            assert sup.receive(topic(3), ahead, clock.now()) == "ack_stale"
            assert sw.acks == {} and not sw.outcome.done()  # none of them counted
            # agent 3's own: taken; sent again (a replay, or a QoS 1 duplicate): ignored
            assert sup.receive(topic(3), good, clock.now()) is None
            older = signed(3, refusal, sent=now_wire - 0.03)  # captured before, replayed
            assert sup.receive(topic(3), good, clock.now()) == "ack_replay"
            assert sup.receive(topic(3), older, clock.now()) == "ack_replay"
            assert sw.acks[3]["ok"] is True
            for vid in sc.vehicle_ids:
                if vid != 3:
                    assert sup.receive(topic(vid), signed(vid), clock.now()) is None
            # the switch stands: the forged refusals cancelled nothing
            assert await sw.outcome == pytest.approx(100.0 + sw.msg.apply_at_s)
            assert len(sent) == 1
            assert sup.rejected_totals() == {
                "ack_unsigned": 1,
                "ack_bad_signature": 3,
                "ack_stale": 2,
                "ack_replay": 2,
            }
        finally:
            task.cancel()

    asyncio.run(main())


def test_with_agent_keys_an_agents_signed_refusal_still_cancels_the_switch():
    from dataclasses import replace

    pairs = _keys(6)

    async def main():
        _sc, clock, sup, sent = _flying()
        sup.opt = replace(sup.opt, agent_keys={v: (pairs[v - 1][1],) for v in range(1, 7)})
        task = asyncio.create_task(sup._switcher())
        try:
            sup.switch_mission(load_mission_text(OTHER, "other.yaml"), OTHER)
            sw = sup.switching
            await _until(lambda: sent, "the switch published")
            ack = encode_ack(sw.msg.switch_id, 5, "late: x", pairs[4][0], WIRE + clock.now())
            assert sup.receive("formation/f1/agents/5/switch_ack", ack, clock.now()) is None
            with pytest.raises(ConfigError, match="agent 5 refused it: late"):
                await sw.outcome
            await _until(lambda: len(sent) == 2, "the cancel published")
        finally:
            task.cancel()

    asyncio.run(main())


def test_agent_keys_are_named_by_vehicle_id(tmp_path):
    from cryptography.hazmat.primitives import serialization

    from gcs.agent.auth import load_agent_keys

    ((key, raw),) = _keys(1)
    pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    (tmp_path / "3.pub").write_bytes(pem)
    assert load_agent_keys(tmp_path) == {3: (raw,)}
    (tmp_path / "agent.pub").write_bytes(pem)
    with pytest.raises(ConfigError, match="not named by a vehicle id"):
        load_agent_keys(tmp_path)
    (tmp_path / "agent.pub").unlink()
    (tmp_path / "4.pem").write_text("not a key")
    with pytest.raises(ConfigError, match="cannot load"):
        load_agent_keys(tmp_path)
    with pytest.raises(ConfigError, match=r"no <vehicle id>\.pub"):
        load_agent_keys(_empty(tmp_path))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_with_a_supervisor_key_the_retained_mission_message_is_signed_and_resumed_only_if_own():
    from dataclasses import replace

    from gcs.agent.mission_msg import MissionGate, decode_mission

    (key, raw), (forger, _) = _keys(2)
    sc, clock, sup, _ = _flying()
    sup.opt = replace(sup.opt, supervisor_key=key)
    sup._own_keys = (raw,)
    msg = sup.start_message(sc)
    data = msg.encode(key)
    gate = MissionGate(1, TEXT, supervisor_keys=(raw,))
    assert gate.check(data).t0_unix == msg.t0_unix and msg.sent_unix > 0
    topic = "formation/f1/agents/mission"
    # a restarted supervisor resumes only its own message, not a forged mission time
    forged = MissionMessage(sc.name, TEXT, WIRE + 60.0, WIRE + 109.0)
    assert sup.receive(topic, forged.encode(), clock.now()) == "unsigned"
    assert sup.receive(topic, forged.encode(forger), clock.now()) == "bad_signature"
    assert sup.retained is None
    own = MissionMessage(sc.name, TEXT, WIRE + 60.0, WIRE + 109.0)
    assert sup.receive(topic, own.encode(key), clock.now()) is None
    assert sup.retained == decode_mission(own.encode(key))
    resumed = sup.start_message(sc)
    assert resumed.t0_unix == WIRE + 60.0 and resumed.sent_unix > own.sent_unix


def test_agent_keys_misnamed_stop_the_supervisor_before_it_connects(tmp_path, capsys):
    from gcs.cli import main

    keys = tmp_path / "agent-keys"
    keys.mkdir()
    (keys / "agent3.pub").write_text("named by nothing")
    argv = ["serve", "--agents", "--mqtt", "mqtt://127.0.0.1:1", "--fleet", "f1"]
    argv += ["--run-dir", str(tmp_path / "run"), "--agent-keys", str(keys)]
    assert main(argv) == 2
    assert "not named by a vehicle id" in capsys.readouterr().err


def test_agents_without_a_key_are_named_when_the_mission_is_set(caplog):
    ((_, raw),) = _keys(1)
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Virtual(100.0)
    opt = SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f1"), agent_keys={1: (raw,)})
    with caplog.at_level("WARNING", logger="gcs.supervisor"):
        AgentSupervisor(sc, opt, clock, lambda: clock.now() + WIRE, text=TEXT)
    assert "no key for agents [2, 3, 4, 5, 6]" in caplog.text
