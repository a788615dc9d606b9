"""MAVLink 2 signing without sockets: keys, the signer, the verifier, the codec, the engine.

pymavlink's own signing (``MAVLink.signing``, ``sign_packet``, ``check_signature``) is the
independent implementation everything is checked against.
"""

from __future__ import annotations

import hashlib
import logging
import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as pm

from fcbase.errors import ConfigError, ProtocolError
from protocol import codec
from protocol import signing as signing_mod
from protocol.codec import BatchEncoder, Decoder, Encoder, encode
from protocol.enums import MavCmd, MavFrame, MavResult
from protocol.messages import (
    CommandAck,
    CommandLong,
    GlobalPositionInt,
    Heartbeat,
    ParamRequestRead,
    SetPositionTargetLocalNed,
    Statustext,
)
from protocol.signing import (
    MAVLINK_EPOCH_UNIX,
    RADIO_STATUS_ID,
    TICKS_PER_SECOND,
    SignatureResult,
    Signer,
    SigningKey,
    Verifier,
    load_key,
    timestamp_at,
)
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.params import wire_to_value
from vehicle_sim.profiles import MULTICOPTER
from vehicle_sim.telemetry import DEFAULT_RATES_HZ

NAN = math.nan
KEY = SigningKey.from_passphrase("formation test key")
OTHER = SigningKey.from_passphrase("not the formation key")
T0 = 1_750_000_000.0  # a UNIX time in 2025
QUIET = dict.fromkeys(DEFAULT_RATES_HZ, 0.0)


class FakeUnix:
    """An injected UNIX clock, s: advanced by hand."""

    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def pm_signing(mav, key: SigningKey, *, link_id: int, timestamp: int, sign: bool = True):
    """Set up signing on a bare pymavlink ``MAVLink``, as mavutil's ``setup_signing`` does."""
    mav.signing.secret_key = key.secret
    mav.signing.sign_outgoing = sign
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    return mav


def pm_accepts(frame: bytes, key: SigningKey) -> bool:
    """Whether pymavlink, holding ``key``, parses ``frame`` as one good signed message."""
    rx = pm_signing(pm.MAVLink(None, 1, 1), key, link_id=0, timestamp=0, sign=False)
    rx.robust_parsing = True
    msgs = rx.parse_buffer(frame) or []
    ok = [m for m in msgs if m.get_type() != "BAD_DATA"]
    return len(ok) == 1 and ok[0].get_signed() and rx.signing.goodsig_count == 1


def signer_at(ts: int, link_id: int = 0) -> Signer:
    """A signer whose next timestamp is exactly ``ts`` (its clock stands at the epoch)."""
    s = Signer(KEY, link_id, clock_unix=lambda: float(MAVLINK_EPOCH_UNIX))
    s.observe(ts - 1)
    return s


def cmd_long(target: int = 1, command: int = MavCmd.COMPONENT_ARM_DISARM, p1: float = 1.0):
    return CommandLong(target, 1, command, 0, p1, *[NAN] * 6)


# ----------------------------------------------------------------------------- keys


def private_file(path, content: bytes | str):
    """Write a key file readable by its owner only (load_key refuses anything else)."""
    data = content.encode() if isinstance(content, str) else content
    path.write_bytes(data)
    path.chmod(0o600)
    return path


def test_key_files_raw_hex_and_passphrase(tmp_path):
    raw = bytes(range(1, 33))
    private_file(tmp_path / "raw", raw)
    private_file(tmp_path / "hex", raw.hex().upper() + "\n")
    private_file(tmp_path / "pass", "correct horse battery staple\n")
    private_file(tmp_path / "pass32", "p" * 32 + "\n")  # 33 bytes: a passphrase, not raw
    assert load_key(tmp_path / "raw").secret == raw
    assert load_key(tmp_path / "hex").secret == raw
    # MAVProxy's "signing setup <passphrase>": the key is SHA-256 of the passphrase.
    expect = hashlib.sha256(b"correct horse battery staple").digest()
    assert load_key(tmp_path / "pass").secret == expect
    assert load_key(str(tmp_path / "pass32")).secret == hashlib.sha256(b"p" * 32).digest()


@pytest.mark.parametrize(
    "content, why",
    [
        (b"", "empty"),
        (b"\n", "empty"),
        (b"line one\nline two\n", "one line"),
        (b"\xff\xfe" * 20, "none of these"),
        (bytes(32), "all-zero"),
        (b"short pass\n", "too short: 10 characters, at least 16"),
    ],
)
def test_bad_key_files_name_the_file_and_never_show_the_key(tmp_path, content, why):
    p = private_file(tmp_path / "signing.key", content)
    with pytest.raises(ConfigError, match=why) as e:
        load_key(p)
    assert str(p) in str(e.value)
    assert "line two" not in str(e.value)
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(tmp_path / "missing.key")


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620, 0o660, 0o666, 0o601])
def test_key_files_that_others_can_access_are_refused_with_the_fix(tmp_path, mode):
    p = private_file(tmp_path / "k", "a long enough passphrase\n")
    p.chmod(mode)
    with pytest.raises(ConfigError) as e:
        load_key(p)
    msg = str(e.value)
    assert str(p) in msg and f"chmod 600 {p}" in msg and f"{mode:04o}" in msg
    assert "passphrase" not in msg  # never the content
    p.chmod(0o600)
    assert load_key(p) == SigningKey.from_passphrase("a long enough passphrase")
    p.chmod(0o400)  # read-only for the owner is fine too
    assert load_key(p) == SigningKey.from_passphrase("a long enough passphrase")


def test_short_passphrases_are_refused():
    for short in ["x", "p" * (signing_mod.MIN_PASSPHRASE_LEN - 1)]:
        with pytest.raises(ConfigError, match=f"at least {signing_mod.MIN_PASSPHRASE_LEN}"):
            SigningKey.from_passphrase(short)
    ok = "p" * signing_mod.MIN_PASSPHRASE_LEN
    assert SigningKey.from_passphrase(ok).secret == hashlib.sha256(ok.encode()).digest()


def test_key_repr_hides_the_secret():
    assert KEY.secret.hex() not in repr(KEY) and "fingerprint" in repr(KEY)
    with pytest.raises(ConfigError):
        SigningKey(b"short")


def test_timestamps_count_10us_ticks_since_2015():
    assert timestamp_at(MAVLINK_EPOCH_UNIX) == 0
    assert timestamp_at(MAVLINK_EPOCH_UNIX + 2.5) == 2.5 * TICKS_PER_SECOND
    assert timestamp_at(0.0) == 0  # before 2015: clamped, never negative
    unix = FakeUnix()
    s = Signer(KEY, 0, unix)
    a = s.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    b = s.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    ta, tb = (int.from_bytes(f[-12:-6], "little") for f in (a, b))
    assert ta == timestamp_at(T0) and tb == ta + 1  # the clock stood still: last + 1
    unix.t -= 3600.0  # the clock stepped back an hour: still monotonic
    c = s.sign(encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1))
    assert int.from_bytes(c[-12:-6], "little") == tb + 1


# ----------------------------------------------------------------------------- signing


def test_crc_correction_for_the_signed_flag_at_every_payload_length():
    rng = random.Random(5)
    for plen in range(256):
        body = bytearray([0xFD, plen, 0] + [rng.randrange(256) for _ in range(7 + plen)])
        extra = bytes([rng.randrange(256)])
        crc0 = codec._mcrf4xx(extra, codec._mcrf4xx(bytes(body[1:])))
        body[2] = 0x01
        crc1 = codec._mcrf4xx(extra, codec._mcrf4xx(bytes(body[1:])))
        assert crc0 ^ crc1 == int(signing_mod._CRC_FIX[plen])


def test_encoder_frames_are_byte_for_byte_pymavlinks_signed_frames():
    ts = 123_456_789_012
    ours = Encoder(245, 190, seq=7, signer=signer_at(ts, link_id=3))
    ref = pm_signing(pm.MAVLink(None, 245, 190), KEY, link_id=3, timestamp=ts)
    ref.seq = 7
    msgs = [
        (cmd_long(1), pm.MAVLink_command_long_message(1, 1, 400, 0, 1, *[NAN] * 6)),
        (Heartbeat(6, 8, 0, 0, 0, 3), pm.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)),
        (Statustext(6, "hello"), pm.MAVLink_statustext_message(6, b"hello", 0, 0)),
    ]
    for mine, theirs in msgs:
        frame = ours.encode(mine)
        assert frame == bytes(theirs.pack(ref))
        ref.seq += 1
        assert pm_accepts(frame, KEY) and not pm_accepts(frame, OTHER)


@pytest.mark.parametrize("n", [5, 60])  # the per-row CRC path and the vectorised one
def test_batch_encoder_frames_are_byte_for_byte_pymavlinks_signed_frames(n):
    rng = np.random.default_rng(n)
    ts = 987_654_321
    be = BatchEncoder(GlobalPositionInt, signer=signer_at(ts, link_id=9))
    vals = {
        "time_boot_ms": rng.integers(0, 2**32, n),
        "lat": rng.integers(-(2**31), 2**31, n),
        "lon": np.where(rng.random(n) < 0.3, 0, rng.integers(-(2**31), 2**31, n)),
        "alt": rng.integers(-1000, 10**6, n),
        "relative_alt": 0,
        "vx": rng.integers(-3000, 3000, n),
        "vy": 0,
        "vz": np.where(rng.random(n) < 0.5, 0, 5),
        "hdg": np.where(rng.random(n) < 0.5, 0, rng.integers(0, 36000, n)),
    }
    vals["time_boot_ms"][:3] = 0
    vals["hdg"][:3] = 0
    vals["vz"][:3] = 0  # short payloads: several truncated lengths
    seq = rng.integers(0, 256, n)
    batch = be.encode(vals, system=200, component=1, seq=seq)  # one sender: ts, ts+1, ...
    for i in range(n):
        ref = pm_signing(pm.MAVLink(None, 200, 1), KEY, link_id=9, timestamp=ts + i)
        ref.seq = int(seq[i])
        args = [int(np.broadcast_to(vals[f], (n,))[i]) for f in be.field_names]
        assert batch.frame(i) == bytes(pm.MAVLink_global_position_int_message(*args).pack(ref))


def test_batch_timestamps_follow_the_streams():
    s = signer_at(1000)
    be = BatchEncoder(Heartbeat, signer=s)

    def stamps(batch):
        return [int.from_bytes(batch.frame(i)[-12:-6], "little") for i in range(len(batch))]

    # Default: the sender (system, component) is the stream.
    b = be.encode({"type": 2}, system=[1, 2, 1, 3, 1], component=1, seq=0)
    assert stamps(b) == [1000, 1000, 1001, 1000, 1002]
    # Rows declared to go to different receivers share one tick.
    b = be.encode({"type": 2}, system=255, component=190, seq=0, n=4, channels=np.arange(4))
    assert stamps(b) == [1003] * 4
    b = be.encode({"type": 2}, system=255, component=190, seq=0, n=3)
    assert stamps(b) == [1004, 1005, 1006]
    assert all(pm_accepts(b.frame(i), KEY) for i in range(3))
    empty = be.encode({"type": 2}, system=np.zeros(0, dtype=int), component=1, seq=0)
    assert len(empty) == 0
    # The vectorised path (more rows) numbers streams the same way.
    b = be.encode({"type": 2}, system=np.arange(30) % 3 + 1, component=1, seq=0)
    assert stamps(b) == [1007 + i // 3 for i in range(30)]
    b = be.encode({"type": 2}, system=1, component=1, seq=0, n=30, channels=np.arange(30))
    assert stamps(b) == [1017] * 30
    assert all(pm_accepts(b.frame(i), KEY) for i in (0, 29))


@pytest.mark.parametrize("n", [2, 30])
def test_sign_rows_refuses_rows_that_are_not_unsigned_frames(n):
    s = signer_at(1000)
    batch = BatchEncoder(Heartbeat).encode({"type": 2}, system=1, component=1, seq=0, n=n)
    data, length = s.sign_rows(batch.data, batch.length)
    with pytest.raises(ProtocolError):
        s.sign_rows(data, length)  # already signed
    with pytest.raises(ProtocolError):
        s.sign_rows(batch.data, batch.length - 1)


def test_signer_refuses_what_it_cannot_sign():
    s = Signer(KEY, 0, FakeUnix())
    v1 = bytes(pm.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(
        pm.MAVLink(None, 1, 1), force_mavlink1=True))  # fmt: skip
    frame = encode(Heartbeat(2, 12, 0, 0, 0, 3), system=1, component=1)
    with pytest.raises(ProtocolError, match="MAVLink 2"):
        s.sign(v1)
    with pytest.raises(ProtocolError, match="already signed"):
        s.sign(s.sign(frame))
    with pytest.raises(ProtocolError, match="not one frame"):
        s.sign(frame + frame)
    with pytest.raises(ConfigError):
        Signer(KEY, 256)


# ----------------------------------------------------------------------------- verifying


def _signed(signer: Signer, sysid: int = 245, compid: int = 190, seq: int = 0) -> bytes:
    return Encoder(sysid, compid, seq=seq, signer=signer).encode(cmd_long())


def test_verifier_accepts_pymavlink_signed_frames_and_rejects_replays():
    unix = FakeUnix()
    v = Verifier(KEY, clock_unix=unix)
    tx = pm_signing(pm.MAVLink(None, 245, 190), KEY, link_id=2, timestamp=timestamp_at(T0))
    a = bytes(pm.MAVLink_command_long_message(1, 1, 400, 0, 1, *[NAN] * 6).pack(tx))
    b = bytes(pm.MAVLink_command_long_message(1, 1, 400, 0, 0, *[NAN] * 6).pack(tx))
    assert v.check(a, 245, 190) is SignatureResult.ACCEPTED
    assert v.check(b, 245, 190) is SignatureResult.ACCEPTED
    assert v.check(a, 245, 190) is SignatureResult.REPLAYED  # older than the stream's last
    assert v.check(b, 245, 190) is SignatureResult.REPLAYED  # equal to it
    assert v.counters.as_dict() == {
        "accepted": 2,
        "bad_signature": 0,
        "replayed": 2,
        "stale": 0,
        "future": 0,
        "unsigned_accepted": 0,
        "unsigned_rejected": 0,
    }
    assert v.streams == {(245, 190, 2): timestamp_at(T0) + 1}


def test_wrong_key_and_tampering_are_bad_signatures():
    s = signer_at(timestamp_at(T0))
    frame = _signed(s)
    assert Verifier(OTHER).check(frame, 245, 190) is SignatureResult.BAD_SIGNATURE
    v = Verifier(KEY, clock_unix=FakeUnix())
    bad = bytearray(frame)
    bad[12] ^= 0x40  # a payload byte (the CRC is not fixed: the signature still catches it)
    assert v.check(bytes(bad), 245, 190) is SignatureResult.BAD_SIGNATURE
    assert v.check(frame[:-13], 245, 190) is SignatureResult.BAD_SIGNATURE  # not signed
    assert v.check(frame, 245, 190) is SignatureResult.ACCEPTED  # forgeries did not lock it
    assert v.counters.bad_signature == 2 and v.counters.accepted == 1


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_any_changed_byte_is_rejected(data):
    frame = _signed(signer_at(timestamp_at(T0)), seq=3)
    pos = data.draw(st.integers(0, len(frame) - 1))
    flip = data.draw(st.integers(1, 255))
    assert Verifier(KEY, clock_unix=FakeUnix()).check(frame, 245, 190) is SignatureResult.ACCEPTED
    bad = bytearray(frame)
    bad[pos] ^= flip
    v = Verifier(KEY, clock_unix=FakeUnix())
    assert v.check(bytes(bad), 245, 190) is not SignatureResult.ACCEPTED
    dec = Decoder(signing=Verifier(KEY, clock_unix=FakeUnix()))
    assert dec.decode(bytes(bad)) == []  # dropped as bad CRC, malformed or bad signature
    assert dec.counters.errors >= 1 and dec.counters.messages == 0


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(1, 3), st.integers(0, 2), st.integers(0, 40)),
        min_size=1,
        max_size=40,
    )
)
def test_replay_protection_is_per_stream(events):
    """Model: a frame passes iff its timestamp beats the last accepted one of its stream
    (system, component, link id); streams never affect each other."""
    base = timestamp_at(T0)
    v = Verifier(KEY, clock_unix=FakeUnix())
    last: dict[tuple[int, int], int] = {}
    accepted = 0
    for sysid, link, dt in events:
        ts = base + dt
        frame = _signed(signer_at(ts, link_id=link), sysid=sysid)
        got = v.check(frame, sysid, 190)
        key = (sysid, link)
        expect = key not in last or ts > last[key]
        assert (got is SignatureResult.ACCEPTED) == expect
        if expect:
            last[key] = ts
            accepted += 1
        else:
            assert got is SignatureResult.REPLAYED
    assert v.counters.accepted == accepted
    assert v.counters.replayed == len(events) - accepted


def test_new_streams_far_in_the_past_are_stale_and_timestamps_are_followed():
    unix = FakeUnix()
    local = Signer(KEY, 0, unix)
    v = Verifier(KEY, signer=local, max_ahead=600.0)  # a peer 500 s ahead is allowed here
    now = timestamp_at(T0)
    old = _signed(signer_at(now - 61 * TICKS_PER_SECOND), sysid=7)
    ok = _signed(signer_at(now - 59 * TICKS_PER_SECOND), sysid=8)
    ahead = _signed(signer_at(now + 500 * TICKS_PER_SECOND), sysid=9)
    assert v.check(old, 7, 190) is SignatureResult.STALE
    assert v.check(ok, 8, 190) is SignatureResult.ACCEPTED
    assert v.check(ahead, 9, 190) is SignatureResult.ACCEPTED
    # The local signing time follows the accepted timestamp (a peer whose clock is ahead).
    assert local.timestamp == now + 500 * TICKS_PER_SECOND
    assert v.check(ok, 8, 190) is SignatureResult.REPLAYED
    late = _signed(signer_at(now), sysid=10)  # now > 60 s behind the followed time
    assert v.check(late, 10, 190) is SignatureResult.STALE
    assert v.counters.stale == 2
    with pytest.raises(ConfigError):
        Verifier(OTHER, signer=local)


def test_decoder_with_signing_rejects_and_counts_unsigned_frames():
    s = signer_at(timestamp_at(T0))
    signed = _signed(s)
    unsigned = encode(cmd_long(), system=245, component=190)
    v1 = bytes(pm.MAVLink_command_long_message(1, 1, 400, 0, 1, *[NAN] * 6).pack(
        pm.MAVLink(None, 245, 190), force_mavlink1=True))  # fmt: skip
    radio = bytes(pm.MAVLink_radio_status_message(200, 190, 100, 0, 0, 0, 0).pack(
        pm.MAVLink(None, 51, 68)))  # fmt: skip
    v = Verifier(KEY, clock_unix=FakeUnix(), allow_unsigned_ids={RADIO_STATUS_ID})
    dec = Decoder(signing=v)
    out = dec.decode(unsigned + v1 + signed + radio + signed)
    assert [type(m).__name__ for m in out] == ["CommandLong", "GenericMessage"]
    assert out[0].signed and out[1].msg_name == "RADIO_STATUS" and not out[1].signed
    c = dec.counters
    assert (c.unsigned_rejected, c.replayed, c.bad_signature, c.signed) == (2, 1, 0, 2)
    assert c.errors == 3 and c.messages == 2
    assert v.counters.unsigned_accepted == 1 and v.counters.unsigned_rejected == 2
    # Without a policy nothing changes: unsigned frames pass, signed ones are parsed.
    plain = Decoder()
    assert len(plain.decode(unsigned + v1 + signed + signed)) == 4
    assert plain.counters.errors == 0
    # A migration aid: accept unsigned too (still counted).
    lax = Decoder(signing=Verifier(KEY, allow_unsigned=True))
    assert len(lax.decode(unsigned)) == 1
    with pytest.raises(ValueError):
        Decoder(signing=v, verify_signature=v)
    # The verifier is also a plain hook (signed frames only).
    hook = Decoder(verify_signature=Verifier(KEY, clock_unix=FakeUnix()))
    assert len(hook.decode(signed + signed + unsigned)) == 2 and hook.counters.bad_signature == 1


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_a_signing_decoder_never_raises_on_garbage(data):
    dec = Decoder(signing=Verifier(KEY, clock_unix=FakeUnix()))
    signed = _signed(signer_at(timestamp_at(T0)))
    out = dec.decode(data + signed)
    assert isinstance(out, list) and dec.counters.datagrams == 1


# ----------------------------------------------------------------------------- the engine


class SignedGcs:
    """A GCS signing with ``key`` (link 1), verifying what the engine answers."""

    def __init__(self, eng: SitlEngine, unix: FakeUnix, key: SigningKey = KEY) -> None:
        self.eng = eng
        self.signer = Signer(key, 1, unix)
        self.enc = Encoder(245, 190, signer=self.signer)
        self.verifier = Verifier(KEY, clock_unix=unix)
        self.dec = Decoder(signing=self.verifier)
        self.sent: list[bytes] = []

    def send_frame(self, k: int, frame: bytes) -> list:
        out = []
        for d in self.eng.receive(k, frame):
            assert pm_accepts_all(d, KEY)
            out += self.dec.decode(d)
        return out

    def send(self, k: int, msg) -> list:
        frame = self.enc.encode(msg)
        self.sent.append(frame)
        return self.send_frame(k, frame)

    def param(self, k: int, name: str) -> float:
        (pv,) = self.send(k, ParamRequestRead(int(self.eng.sysids[k]), 1, name, -1))
        return wire_to_value(pv.param_type, pv.param_value)


def pm_accepts_all(datagram: bytes, key: SigningKey) -> bool:
    rx = pm_signing(pm.MAVLink(None, 1, 1), key, link_id=0, timestamp=0, sign=False)
    rx.robust_parsing = True
    msgs = rx.parse_buffer(bytes(datagram)) or []
    return bool(msgs) and all(m.get_type() != "BAD_DATA" and m.get_signed() for m in msgs)


def signed_engine(count: int = 2, **kw) -> tuple[SitlEngine, FakeUnix]:
    unix = FakeUnix()
    kw.setdefault("rates_hz", QUIET)
    cfg = FleetConfig(count=count, profile=MULTICOPTER, signing_key=KEY, **kw)
    return SitlEngine(cfg, unix_time=unix), unix


def test_engine_obeys_signed_commands_and_counts_the_rest(caplog):
    eng, unix = signed_engine()
    g = SignedGcs(eng, unix)
    out = g.send(0, cmd_long(1))
    assert [m.result for m in out if isinstance(m, CommandAck)] == [MavResult.ACCEPTED]
    assert eng.fleet.armed[0]
    arm = g.sent[-1]
    # Unsigned: no answer, not obeyed, counted.
    assert eng.receive(1, encode(cmd_long(2), system=245, component=190)) == []
    assert not eng.fleet.armed[1]
    # Signed with another key: the same.
    bad = SignedGcs(eng, unix, key=OTHER)
    assert eng.receive(1, bad.enc.encode(cmd_long(2))) == []
    assert not eng.fleet.armed[1]
    # Disarm, then replay the captured ARM byte for byte: ignored.
    g.send(0, cmd_long(1, p1=0.0))
    assert not eng.fleet.armed[0]
    assert eng.receive(0, arm) == []
    assert not eng.fleet.armed[0]
    assert g.param(0, "SIM_RX_REPLAY") == 1 and g.param(0, "SIM_RX_UNSIGNED") == 0
    assert g.param(1, "SIM_RX_UNSIGNED") == 1 and g.param(1, "SIM_RX_BAD_SIG") == 1
    assert g.param(1, "SIM_RX_BAD_CRC") == 0
    # A log line and a STATUSTEXT (signed) say what was rejected.
    texts: list[str] = []
    with caplog.at_level(logging.WARNING, "vehicle_sim"):
        for _ in range(150):
            for _k, d in eng.step().events:
                assert pm_accepts_all(d, KEY)
                texts += [m.text for m in g.dec.decode(d) if isinstance(m, Statustext)]
    assert "RX signing: bad 1 unsigned 1 replay 0" in texts
    assert "RX signing: bad 0 unsigned 0 replay 1" in texts
    assert "rejected, not acted on" in caplog.text
    assert g.verifier.counters.rejected == 0


def test_engine_accepts_signed_setpoint_batches_for_the_whole_fleet():
    eng, unix = signed_engine(count=3)
    g = SignedGcs(eng, unix)
    be = BatchEncoder(SetPositionTargetLocalNed, signer=g.signer)
    for rnd in range(3):
        batch = be.encode(
            {
                "target_system": eng.sysids,
                "target_component": 1,
                "coordinate_frame": MavFrame.LOCAL_NED,
                "type_mask": 0xDE3,
                "vx": [1.0 + rnd, 2.0, 3.0],
                "z": -5.0,
            },
            system=245,
            component=190,
            seq=np.arange(3),
            channels=np.arange(3),  # one row per vehicle: one timestamp for the batch
        )
        for k in range(3):
            assert eng.receive(k, batch.frame(k)) == []
            unix.t += 0.001
    assert np.allclose(eng.fleet.sp_vel[:, 1], [3.0, 2.0, 3.0])  # NED vx = ENU north
    assert sum(v.counters.accepted for v in eng.verifiers) == 9
    assert not eng.counts[:, 6:].any()


def test_engine_telemetry_is_signed_and_verifies_with_pymavlink():
    eng, unix = signed_engine(count=3, rates_hz={})
    per_vehicle = [Verifier(KEY, clock_unix=unix) for _ in range(3)]
    seen = 0
    for _ in range(120):
        out = eng.step()
        unix.t += 0.01
        for k, d in out.datagrams():
            assert pm_accepts_all(bytes(d), KEY)
            msgs = Decoder(signing=per_vehicle[k]).decode(bytes(d))
            assert msgs and all(m.signed and m.src_system == eng.sysids[k] for m in msgs)
            seen += len(msgs)
    assert seen > 100
    assert all(v.counters.rejected == 0 for v in per_vehicle)


def test_engine_without_a_key_is_unchanged():
    eng = SitlEngine(FleetConfig(count=1, profile=MULTICOPTER, rates_hz=QUIET))
    assert eng.signer is None and eng.verifiers == []
    out = [m for d in eng.receive(0, encode(cmd_long(1), system=245, component=190))
           for m in Decoder().decode(d)]  # fmt: skip
    assert out and isinstance(out[0], CommandAck) and not out[0].signed
    with pytest.raises(ConfigError):
        FleetConfig(count=1, profile=MULTICOPTER, signing_key=b"x" * 32)  # type: ignore[arg-type]
