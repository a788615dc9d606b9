"""Signing hardening (issue 8 item 6, issue 16 item 4): the forward limit on signed
timestamps, timestamps persisted across restarts, and signing mismatches named.

The forward-limit tests replay the issue's attack: one validly signed frame dated a day
ahead moved a vehicle's signing clock by 86,398 s and locked the ground station out.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import stat

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as pm

from fcbase.errors import ConfigError
from protocol.codec import Decoder, Encoder, encode
from protocol.enums import MavCmd, MavResult
from protocol.messages import CommandAck, CommandLong, Heartbeat
from protocol.signing import (
    DEFAULT_MAX_AHEAD_S,
    MAVLINK_EPOCH_UNIX,
    TICKS_PER_SECOND,
    SignatureResult,
    Signer,
    SigningKey,
    SigningState,
    Verifier,
    default_state_path,
    timestamp_at,
)
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.params import wire_to_value
from vehicle_sim.profiles import MULTICOPTER
from vehicle_sim.telemetry import DEFAULT_RATES_HZ

KEY = SigningKey.from_passphrase("hardening test signing key")
OTHER = SigningKey.from_passphrase("a different signing key")
T0 = 1_750_000_000.0
DAY = 86_400.0
QUIET = dict.fromkeys(DEFAULT_RATES_HZ, 0.0)
NAN = math.nan


class FakeUnix:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class FakeMonotonic(FakeUnix):
    def __init__(self) -> None:
        super().__init__(100.0)


def signer_at(ts: int, key: SigningKey = KEY, link_id: int = 0) -> Signer:
    """A signer whose next timestamp is exactly ``ts``."""
    s = Signer(key, link_id, clock_unix=lambda: float(MAVLINK_EPOCH_UNIX))
    s.observe(ts - 1)
    return s


def arm(target: int = 1, p1: float = 1.0) -> CommandLong:
    return CommandLong(target, 1, MavCmd.COMPONENT_ARM_DISARM, 0, p1, *[NAN] * 6)


def frame_at(ts: int, sysid: int = 245, msg=None, key: SigningKey = KEY) -> bytes:
    return Encoder(sysid, 190, signer=signer_at(ts, key)).encode(msg or arm())


def stamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


# ----------------------------------------------------------------------------- forward limit


def test_a_frame_dated_a_day_ahead_is_refused_counted_and_moves_no_clock():
    unix = FakeUnix()
    local = Signer(KEY, 0, unix)
    v = Verifier(KEY, signer=local)
    dec = Decoder(signing=v)
    now = timestamp_at(T0)
    ahead = frame_at(now + int(DAY * TICKS_PER_SECOND))
    assert dec.decode(ahead) == []
    assert dec.counters.future == 1 and dec.counters.errors == 1
    assert v.counters.future == 1 and v.counters.accepted == 0
    assert local.local_timestamp() == now  # not moved at all
    assert v.streams == {}  # no stream was opened by it
    # The honest peer, whose clock is right, is not locked out.
    honest = frame_at(now + 10)
    assert len(dec.decode(honest)) == 1
    assert local.timestamp == now + 10
    assert "dated more than 60 s ahead" in v.explain(245)
    # What happened before the limit: the same frame is accepted and drags the clock.
    unlimited = Signer(KEY, 0, unix)
    old = Verifier(KEY, signer=unlimited, max_ahead=None)
    assert old.check(ahead, 245, 190) is SignatureResult.ACCEPTED
    assert unlimited.local_timestamp() - now == int(DAY * TICKS_PER_SECOND)


def test_frames_cannot_ratchet_the_clock_past_the_limit():
    """Each frame within the limit of the followed time, but not of the clock: the signing
    time never gets more than max_ahead past the local clock."""
    unix = FakeUnix()
    local = Signer(KEY, 0, unix)
    v = Verifier(KEY, signer=local, max_ahead=10.0)
    limit = 10 * TICKS_PER_SECOND
    ts = timestamp_at(T0)
    verdicts = []
    for _ in range(20):
        ts += 9 * TICKS_PER_SECOND
        verdicts.append(v.check(frame_at(ts), 245, 190))
        assert local.local_timestamp() <= local.now() + limit
        unix.t += 0.5  # the clock advances slower than the frames' dates
    assert verdicts[0] is SignatureResult.ACCEPTED
    assert SignatureResult.FUTURE in verdicts
    assert v.counters.future == verdicts.count(SignatureResult.FUTURE) > 10
    # Exactly at the limit is accepted, one tick beyond is not.
    w = Verifier(KEY, clock_unix=FakeUnix(), max_ahead=10.0)
    edge = timestamp_at(T0) + limit
    assert w.check(frame_at(edge, sysid=3), 3, 190) is SignatureResult.ACCEPTED
    assert w.check(frame_at(edge + 1, sysid=4), 4, 190) is SignatureResult.FUTURE
    with pytest.raises(ConfigError):
        Verifier(KEY, max_ahead=math.inf)
    with pytest.raises(ConfigError):
        Verifier(KEY, max_ahead=-1.0)
    assert DEFAULT_MAX_AHEAD_S == 60.0


def _engine(count=1, **kw):
    unix = FakeUnix()
    cfg = FleetConfig(count=count, profile=MULTICOPTER, signing_key=KEY, rates_hz=QUIET, **kw)
    return SitlEngine(cfg, unix_time=unix), unix


def _param(eng, gcs_signer, name):
    enc = Encoder(245, 190, signer=gcs_signer)
    from protocol.messages import ParamRequestRead

    dec = Decoder(signing=Verifier(KEY, clock_unix=gcs_signer.clock_unix, max_ahead=None))
    (pv,) = [m for d in eng.receive(0, enc.encode(ParamRequestRead(1, 1, name, -1)))
             for m in dec.decode(d)]  # fmt: skip
    return wire_to_value(pv.param_type, pv.param_value)


def test_the_issue_attack_on_a_vehicle_is_refused_and_the_gcs_keeps_control():
    eng, unix = _engine()
    now = timestamp_at(T0)
    # A key holder's ARM dated a day ahead: not obeyed, no answer, counted.
    assert eng.receive(0, frame_at(now + int(DAY * TICKS_PER_SECOND), sysid=200)) == []
    assert not eng.fleet.armed[0]
    assert eng.signer.local_timestamp() - now < 1 * TICKS_PER_SECOND  # clock not dragged
    # The honest GCS (its clock right) still commands the vehicle.
    gcs = Signer(KEY, 1, unix)
    acks = [m for d in eng.receive(0, Encoder(245, 190, signer=gcs).encode(arm()))
            for m in Decoder(signing=Verifier(KEY, clock_unix=unix)).decode(d)]  # fmt: skip
    assert [a.result for a in acks if isinstance(a, CommandAck)] == [MavResult.ACCEPTED]
    assert eng.fleet.armed[0]
    # What the vehicle signs next is dated now, not tomorrow.
    hb = eng.send_now(0, Heartbeat(2, 12, 0, 0, 0, 3))
    assert all(stamp(f) - now < 60 * TICKS_PER_SECOND for f in hb)
    assert _param(eng, gcs, "SIM_RX_REPLAY") == 1  # SIM_RX_REPLAY: not fresh (incl. future)


# ----------------------------------------------------------------------------- persistence


def test_state_round_trip_is_atomic_private_and_rate_limited(tmp_path):
    path = tmp_path / "k.key.gcs-state.json"
    mono = FakeMonotonic()
    st = SigningState(path, KEY, save_every=1.0, clock=mono)
    assert st.signer_timestamp == 0 and st.streams == {}
    for i in range(500):  # a burst: one write, not 500
        st.note_stream((1, 1, 0), 1000 + i)
        st.note_signer(5000 + i)
    assert st.saves == 1
    mono.t += 1.0
    st.note_stream((2, 1, 0), 7)
    assert st.saves == 2
    st.note_stream((2, 1, 0), 8)
    assert st.saves == 2  # within save_every: kept in memory ...
    st.close()
    assert st.saves == 3  # ... and written at close
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert sorted(os.listdir(tmp_path)) == [path.name]  # no temporary file left behind
    doc = json.loads(path.read_text())
    assert doc["key"] == KEY.fingerprint and KEY.secret.hex() not in path.read_text()
    again = SigningState(path, KEY)
    assert again.signer_timestamp == 5499
    assert again.streams == {(1, 1, 0): 1499, (2, 1, 0): 8}


def test_bad_state_files_are_refused_and_another_keys_state_ignored(tmp_path, caplog):
    path = tmp_path / "state.json"
    head = '{"version": 1, "key": "' + KEY.fingerprint + '", '
    bad_files = [
        "{",
        "[]",
        head + '"timestamp": -1, "clock": 0, "streams": {}}',
        head + '"timestamp": 1, "streams": {}}',
        head + '"timestamp": 1, "clock": 0, "streams": {"1,2": 3}}',
        head + '"timestamp": 1, "clock": 0, "streams": {"1,2,999": 3}}',
        head + '"timestamp": 1, "clock": 0, "streams": {"1,2,3": 1.5}}',
    ]
    for bad in bad_files:
        path.write_text(bad)
        with pytest.raises(ConfigError, match="delete") as e:
            SigningState(path, KEY)
        assert str(path) in str(e.value)
    st = SigningState(path.with_name("other.json"), OTHER)
    st.note_signer(123)
    st.close()
    with caplog.at_level(logging.WARNING, "protocol.signing"):
        mine = SigningState(path.with_name("other.json"), KEY)
    assert mine.signer_timestamp == 0 and "another key" in caplog.text
    with pytest.raises(ConfigError, match="different key"):
        Signer(KEY, state=st)
    with pytest.raises(ConfigError, match="different key"):
        Verifier(KEY, state=st)
    expect = tmp_path / "fleet.key.gcs-state.json"
    assert default_state_path(tmp_path / "fleet.key", "gcs") == expect
    with pytest.raises(ConfigError):
        default_state_path(tmp_path / "fleet.key", "../x")


def test_an_unwritable_state_is_reported_once_and_never_raises(tmp_path, caplog):
    missing_dir = tmp_path / "no" / "such" / "dir" / "state.json"
    st = SigningState(missing_dir, KEY, save_every=0.0)
    with caplog.at_level(logging.WARNING, "protocol.signing"):
        s = Signer(KEY, 0, FakeUnix(), state=st)
        for _ in range(5):
            s.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    assert st.save_errors == 5 and st.saves == 0
    assert caplog.text.count("cannot save the signing state") == 1


def test_a_restart_does_not_reopen_the_replay_window(tmp_path):
    """Frames accepted before a restart are replays after it; the signer's frames after a
    restart are newer than before it even when the clock went back an hour."""
    path = tmp_path / "fleet.key.sitl-state.json"
    unix = FakeUnix()
    now = timestamp_at(T0)
    captured = [frame_at(now + i * 1000) for i in range(3)]

    st = SigningState(path, KEY)
    signer = Signer(KEY, 0, unix, state=st)
    v = Verifier(KEY, signer=signer, state=st)
    assert all(v.check(f, 245, 190) is SignatureResult.ACCEPTED for f in captured)
    sent = signer.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    st.close()  # the process stops

    # Restart without the state: the last captured frame passes again (the window).
    fresh = Verifier(KEY, signer=Signer(KEY, 0, unix))
    assert fresh.check(captured[-1], 245, 190) is SignatureResult.ACCEPTED

    # Restart with it: every captured frame is a replay; a new one passes.
    unix.t -= 3600.0  # and the wall clock went back an hour
    st2 = SigningState(path, KEY)
    signer2 = Signer(KEY, 0, unix, state=st2)
    v2 = Verifier(KEY, signer=signer2, state=st2)
    assert [v2.check(f, 245, 190) for f in captured] == [SignatureResult.REPLAYED] * 3
    assert v2.check(frame_at(now + 5000), 245, 190) is SignatureResult.ACCEPTED
    after = signer2.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    assert stamp(after) > stamp(sent)


def test_an_engine_restart_with_its_state_ignores_a_replayed_command(tmp_path):
    state = tmp_path / "fleet.key.sitl-state.json"
    gcs = Signer(KEY, 1, FakeUnix())
    captured = Encoder(245, 190, signer=gcs).encode(arm())
    eng, _ = _engine(signing_state=state)
    eng.receive(0, captured)
    assert eng.fleet.armed[0]
    eng.signing_state.close()
    eng2, _ = _engine(signing_state=state)  # a restart: the captured ARM replayed
    assert eng2.receive(0, captured) == [] and not eng2.fleet.armed[0]
    assert eng2.decoders[0].counters.replayed == 1
    eng3, _ = _engine()  # without persisted state the same replay is obeyed
    eng3.receive(0, captured)
    assert eng3.fleet.armed[0]


# ----------------------------------------------------------------------------- explanations


def test_explanations_name_the_sender_and_the_likely_cause():
    v = Verifier(KEY, clock_unix=FakeUnix())
    now = timestamp_at(T0)
    assert v.explain(3) is None
    v.check(frame_at(now, sysid=3, key=OTHER), 3, 190)
    assert v.explain(3, "vehicle 3") == "frames from vehicle 3 fail the signature check: wrong key?"
    v.accept_unsigned(0, 4, 1)
    assert "frames from system 4 are unsigned" in v.explain(4)
    good = frame_at(now, sysid=5)
    v.check(good, 5, 190)
    assert v.explain(5) is None  # accepted only
    v.check(good, 5, 190)
    assert "not newer" in v.explain(5)
    v.check(frame_at(now + int(DAY * TICKS_PER_SECOND), sysid=6), 6, 190)
    assert "ahead of this clock" in v.explain(6)
    assert len(v.explanations()) == 4
    # Mostly accepted (a link that reorders a little): signing is not the problem.
    w = Verifier(KEY, clock_unix=FakeUnix())
    s = signer_at(now)
    frames = [Encoder(7, 1, signer=s).encode(arm()) for _ in range(10)]
    for f in frames:
        w.check(f, 7, 1)
    w.check(frames[3], 7, 1)
    assert w.counters.replayed == 1 and w.explain(7) is None


def test_the_vehicle_explains_a_wrong_gcs_key_once(caplog):
    eng, unix = _engine()
    wrong = Encoder(255, 190, signer=Signer(OTHER, 0, unix))
    with caplog.at_level(logging.WARNING, "vehicle_sim"):
        for _ in range(5):
            for _ in range(100):
                eng.receive(0, wrong.encode(Heartbeat(6, 8, 0, 0, 0, 4)))
                eng.step()
                unix.t += 0.01
    text = "vehicle 1: frames from system 255 fail the signature check: wrong key?"
    assert caplog.text.count(text) == 1
    assert "RX signing: bad" in caplog.text


# ----------------------------------------------------------------------------- the service


def _service_error(tmp_path, fleet_key: SigningKey | None, service_key: bytes) -> str:
    from network_helpers import free_port_block, section4

    from fcbase.errors import LinkTimeoutError
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock
    from vehicle_sim.server import SitlServer

    sc = section4()
    key_file = tmp_path / "service.key"
    key_file.write_bytes(service_key)
    key_file.chmod(0o600)
    base = free_port_block(sc.n)

    async def go() -> None:
        clock = SimClock(sc.dt, speed=3.0)
        cfg = FleetConfig.from_scenario(sc, signing_key=fleet_key)
        server = SitlServer(SitlEngine(cfg, clock), target=("127.0.0.1", base))
        opts = ServiceOptions(base_port=base, signing_key=key_file, connect_timeout=2.0)
        svc = FormationService(sc, opts, clock)
        async with asyncio.timeout(60), asyncio.TaskGroup() as tg:
            tg.create_task(server.run(), name="sitl")
            try:
                await svc.run()
            finally:
                server.stop()

    with pytest.raises(ExceptionGroup) as info:
        asyncio.run(go())
    (err,) = info.value.subgroup(LinkTimeoutError).exceptions
    return str(err)


@pytest.mark.parametrize(
    "fleet_key, expect",
    [
        (OTHER, "frames from vehicle {i} fail the signature check: wrong key?"),
        (None, "frames from vehicle {i} are unsigned but signing is required here"),
    ],
)
def test_the_service_names_a_signing_mismatch(tmp_path, fleet_key, expect):
    msg = _service_error(tmp_path, fleet_key, KEY.secret)
    assert "not ready after 2.0 s" in msg
    for i in range(1, 7):
        assert expect.format(i=i) in msg, msg
    # the service's own state file was written beside its key, private
    st = tmp_path / "service.key.gcs-state.json"
    assert st.exists() and stat.S_IMODE(st.stat().st_mode) == 0o600
    assert json.loads(st.read_text())["timestamp"] > 0


def test_pymavlink_still_accepts_what_a_restored_signer_signs(tmp_path):
    path = tmp_path / "s.json"
    st = SigningState(path, KEY)
    st.note_signer(timestamp_at(T0) + 10**6)
    st.close()
    s = Signer(KEY, 2, FakeUnix(), state=SigningState(path, KEY))
    frame = Encoder(1, 1, signer=s).encode(Heartbeat(2, 12, 0, 0, 0, 3))
    assert stamp(frame) == timestamp_at(T0) + 10**6 + 1
    rx = pm.MAVLink(None, 255, 190)
    rx.signing.secret_key = KEY.secret
    rx.signing.sign_outgoing = False
    rx.signing.timestamp = 0
    msgs = rx.parse_buffer(frame)
    assert msgs and msgs[0].get_signed() and rx.signing.goodsig_count == 1
    assert np.isfinite(stamp(frame))


def test_restarts_cannot_ratchet_the_forward_limit(tmp_path):
    """The restored floor is this side's own clock reading, not a followed peer's date."""
    path = tmp_path / "s.json"
    unix = FakeUnix()
    now = timestamp_at(T0)
    step = 59 * TICKS_PER_SECOND
    for restart in range(3):
        st = SigningState(path, KEY)
        signer = Signer(KEY, 0, unix, state=st)
        v = Verifier(KEY, signer=signer, state=st)
        got = v.check(frame_at(now + (restart + 1) * step, sysid=9), 9, 190)
        assert got is (SignatureResult.ACCEPTED if restart == 0 else SignatureResult.FUTURE)
        signer.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
        st.close()
        assert signer.local_timestamp() <= now + step + 10  # one step, not one per restart


def test_a_peer_on_the_right_clock_is_never_stale_after_the_time_was_followed_ahead():
    unix = FakeUnix()
    local = Signer(KEY, 0, unix)
    v = Verifier(KEY, signer=local)  # max_ahead == max_age == 60 s
    now = timestamp_at(T0)
    assert v.check(frame_at(now + 59 * TICKS_PER_SECOND, sysid=9), 9, 190) is (
        SignatureResult.ACCEPTED
    )
    assert local.local_timestamp() == now + 59 * TICKS_PER_SECOND  # followed ahead
    # A new stream from a peer whose clock is right: within max_age of the followed time.
    assert v.check(frame_at(now, sysid=10), 10, 190) is SignatureResult.ACCEPTED
