"""The supervisor of agents (`gcs serve --agents`) without vehicles: the mission message and
the agents' check of it, what the supervisor takes from the agents' topics, its record and
its .tlog (read back by pymavlink's mavlogdump), and uploads through the service's intake."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from network_helpers import MISSIONS

from gcs.agent.mission_msg import (
    MissionGate,
    MissionMessage,
    MissionRefusedError,
    body_sha256,
    body_tag,
    decode_mission,
)
from gcs.agent.payload import AgentState, encode
from gcs.agent.supervisor import AgentSupervisor, SupervisorOptions
from gcs.core.metrics import formation_error
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.signed import sign_upload, unsigned_body

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
OTHER = (MISSIONS / "paper-reconfigure.yaml").read_text()


class Manual:
    """A clock the test sets (s)."""

    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def set(self, t: float) -> None:
        self.t = t


def _key(tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return key, raw


def test_a_mission_message_round_trips_and_is_of_the_unsigned_body(tmp_path):
    key, _ = _key(tmp_path)
    signed = sign_upload(TEXT.encode(), key).decode()
    msg = MissionMessage("paper-section4", signed, 1.8e9 + 0.5)
    got = decode_mission(msg.encode())
    assert got == msg
    # the signed upload and the unsigned file fly one tag: agents given either agree
    assert got.sha256 == body_sha256(TEXT) and got.tag == body_tag(TEXT)
    assert unsigned_body(signed.encode()) == TEXT.encode()


@pytest.mark.parametrize(
    ("edit", "kind"),
    [
        (lambda d: b"{not json", "malformed"),
        (lambda d: json.dumps({**d, "extra": 1}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "t0_unix": "soon"}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "t0_unix": True}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "version": 1}).encode(), "malformed"),
        (lambda d: json.dumps({**d, "text": d["text"] + "# x\n"}).encode(), "hash"),
        (lambda d: json.dumps({**d, "mission_tag": "00000000"}).encode(), "hash"),
        (lambda d: b"x" * (2 << 20), "malformed"),
    ],
)
def test_a_bad_mission_message_is_refused_with_its_kind(edit, kind):
    d = json.loads(MissionMessage("m", TEXT, 1.8e9).encode())
    with pytest.raises(MissionRefusedError) as err:
        decode_mission(edit(d))
    assert err.value.kind == kind


def test_an_agent_takes_only_the_mission_it_flies_signed_when_it_has_keys(tmp_path):
    key, raw = _key(tmp_path)
    gate = MissionGate(3, TEXT)
    assert gate.check(MissionMessage("a", TEXT, 5.0).encode()).t0_unix == 5.0
    with pytest.raises(MissionRefusedError) as err:
        gate.check(MissionMessage("b", OTHER, 5.0).encode())
    assert err.value.kind == "other_mission"
    assert "same mission file as the supervisor" in gate.last_error
    assert gate.refused == {"other_mission": 1} and gate.accepted == 1

    signed = MissionGate(3, TEXT, (raw,))
    with pytest.raises(MissionRefusedError) as err:
        signed.check(MissionMessage("a", TEXT, 5.0).encode())
    assert err.value.kind == "unsigned"
    good = sign_upload(TEXT.encode(), key).decode()
    assert signed.check(MissionMessage("a", good, 5.0).encode()).sha256 == body_sha256(TEXT)
    forged = good.replace("duration: 150", "duration: 151")
    with pytest.raises(MissionRefusedError) as err:
        signed.check(MissionMessage("a", forged, 5.0).encode())
    assert err.value.kind in ("bad_signature", "other_mission")


def _supervisor(tmp_path, text=TEXT):
    sc = load_mission_text(text, "paper.yaml")
    clock = Manual(100.0)
    opt = SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f1"), run_dir=tmp_path)
    sup = AgentSupervisor(sc, opt, clock, lambda: clock.now() + 1.7e9, text=text)
    return sc, clock, sup


def _start(sup, clock, sc):
    """What _start does once the agents report, without a broker."""
    sup.flown = MissionMessage(sc.name, TEXT, sup.timebase.to_wire(clock.now()))
    sup.t0 = clock.now()


def test_the_supervisor_records_the_agents_states_and_refuses_what_is_not_one(tmp_path):
    from protocol.tlog import TlogWriter

    sc, clock, sup = _supervisor(tmp_path)
    sup._tlog = TlogWriter(tmp_path / "flight.tlog")
    topic = "formation/f1/agents/{}/state".format
    x0 = np.array(sc.initial_state)  # (n, 6) ENU
    # before the mission is published: heard, not recorded, not a refusal
    assert sup.receive(topic(1), encode(AgentState(1, 0, 0, 1.7e9 + 100, x0[0])), 100.0) == "early"
    _start(sup, clock, sc)
    tag = sup.flown.tag
    for k in range(3):
        t = 100.0 + k * sc.dt
        clock.set(t + 0.01)
        for i, vid in enumerate(sc.vehicle_ids):
            x = x0[i].copy()
            x[:3] += x[3:] * k * sc.dt
            assert (
                sup.receive(topic(vid), encode(AgentState(vid, tag, k, 1.7e9 + t, x)), t + 0.01)
                is None
            )
        sup.rec.metrics(sup.tracks, sc, sup._ref, sup.t0, 0.0, sup.t0)
    # refusals, by kind
    ok = AgentState(2, tag, 9, 1.7e9 + 100.03, x0[1])
    assert sup.receive("formation/other/agents/2/state", encode(ok), 100.04) == "topic"
    assert (
        sup.receive(topic(9), encode(AgentState(9, tag, 0, 1.7e9 + 100.03, x0[1])), 100.04)
        == "topic"
    )
    assert sup.receive(topic(2), encode(ok)[:-1], 100.04) == "size"
    assert sup.receive(topic(3), encode(ok), 100.04) == "vehicle"
    assert (
        sup.receive(topic(2), encode(AgentState(2, tag ^ 1, 9, 1.7e9 + 100.03, x0[1])), 100.04)
        == "mission"
    )
    assert (
        sup.receive(topic(2), encode(AgentState(2, tag, 9, 1.7e9 + 200, x0[1])), 100.04) == "future"
    )
    far = x0[1].copy()
    far[0] += 5e3
    assert (
        sup.receive(topic(2), encode(AgentState(2, tag, 9, 1.7e9 + 100.06, far)), 100.07)
        is not None
    )
    assert sup.receive("formation/f1/agents/2/status", b"[1]", 100.0) == "status"
    assert sup.receive("formation/f1/agents/2/status", b'{"mode": "flying"}', 100.0) is None
    assert sup.status().vehicles[1].mode == "flying"
    # the record: the formation error of the states it heard
    res = sup.result()
    offsets = sc.formations[sc.phase_at(0.0).formation]
    want = float(formation_error(x0[None, :, :3] + 2 * sc.dt * x0[None, :, 3:], offsets)[0])
    assert res.formation_error[-1] == pytest.approx(want, rel=1e-9)
    assert res.extra["states_accepted"] == 18 and res.extra["states_before_start"] == 1
    assert set(res.extra["states_rejected"]) >= {"topic", "size", "vehicle", "mission", "future"}
    # and the .tlog of LOCAL_POSITION_NED, read by the stock tool
    sup._tlog.close()
    dump = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "LOCAL_POSITION_NED",
         "--format", "json", str(tmp_path / "flight.tlog")],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    rows = [json.loads(line) for line in dump.stdout.splitlines() if line.startswith("{")]
    assert len(rows) == 18, dump.stderr
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    got = {}
    while (msg := m.recv_match(type="LOCAL_POSITION_NED")) is not None:
        got[msg.get_srcSystem()] = (msg.x, msg.y, msg.z)
    assert sorted(got) == list(sc.vehicle_ids)
    enu = x0[3, :3] + x0[3, 3:] * 2 * sc.dt
    assert got[4] == pytest.approx((enu[1], enu[0], -enu[2]), abs=1e-3)  # NED


def test_an_upload_before_the_start_replaces_the_mission_and_in_flight_must_fit_the_fleet(
    tmp_path,
):
    from fcbase.errors import ConfigError
    from gcs.agent.demo import with_dt

    sc, clock, sup = _supervisor(tmp_path)
    other = load_mission_text(OTHER, "other.yaml")
    assert sup.switch_mission(other, OTHER) is None
    assert sup.scenario is other
    sup.switch_mission(sc, TEXT)
    _start(sup, clock, sc)
    sup.t_first = sup.t0
    clock.set(clock.now() + 2.0)
    assert sup.switch_mission(sc, TEXT) == pytest.approx(2.0)  # the same: nothing changes
    coarse_text, coarse = with_dt(OTHER, 0.05)
    with pytest.raises(ConfigError, match=r"simulation\.dt"):  # the switch: test_supervisor_switch
        sup.switch_mission(coarse, coarse_text)
    assert sup.scenario is sc and sup.switching is None


def test_an_agent_applies_the_supervisors_mission_time_and_reports_a_refusal():
    from gcs.agent.agent import AgentOptions, FormationAgent

    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(vehicle=4, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"))
    agent = FormationAgent(sc, opt, clock, lambda: clock.now() + 1.7e9, text=TEXT)
    agent._mission_message(MissionMessage("other", OTHER, 1.7e9 + 60).encode())
    assert agent.start_local is None
    st = agent.status()
    assert st["mission_refused"] == {"other_mission": 1}
    assert "same mission file as the supervisor" in st["mission_error"]
    agent._mission_message(MissionMessage(sc.name, TEXT, 1.7e9 + 60).encode())
    assert agent.start_local == pytest.approx(60.0)  # mission time 0 on its own clock
    assert agent.status()["mission_error"] is None
    agent.links.close()


def test_a_restarted_supervisor_keeps_the_mission_time_in_force_but_not_a_flown_one(tmp_path):
    sc, clock, sup = _supervisor(tmp_path)  # clock 100 s, wire = clock + 1.7e9
    assert sup.start_message(sc).t0_unix == pytest.approx(1.7e9 + 100 + 3.0)  # start lead
    sup.retained = MissionMessage(sc.name, TEXT, 1.7e9 + 40.0)  # 60 s into its 150 s
    assert sup.start_message(sc).t0_unix == 1.7e9 + 40.0
    sup.retained = MissionMessage(sc.name, TEXT, 1.7e9 - 60.0)  # flown to its end
    assert sup.start_message(sc).t0_unix == pytest.approx(1.7e9 + 103.0)
    sup.retained = MissionMessage("other", OTHER, 1.7e9 + 40.0)  # another mission
    assert sup.start_message(sc).t0_unix == pytest.approx(1.7e9 + 103.0)
    fresh = AgentSupervisor(
        sc,
        SupervisorOptions(sup.opt.mqtt, resume=False),
        clock,
        lambda: clock.now() + 1.7e9,
        text=TEXT,
    )
    fresh.retained = MissionMessage(sc.name, TEXT, 1.7e9 + 40.0)
    assert fresh.start_message(sc).t0_unix == pytest.approx(1.7e9 + 103.0)
