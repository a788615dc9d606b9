"""Codec fuzz (issue 8 item 7, the codec part): more than 10^5 hostile datagrams per run.

A seeded generator builds each datagram from one of the kinds below and knows what the
decoder must make of it; hypothesis adds unstructured and mutated inputs on top. For
every datagram: ``decode`` returns (never raises), every message it returns is counted,
nothing non-empty vanishes without a counter moving, and for the structured kinds the
exact counter that classifies the drop moves (bad CRC, malformed, unknown id, bad
signature, replay, future, unsigned). The encoders raise ``ProtocolError`` and nothing
else on any field values. Decoded NaN, inf and out-of-range values come through as sent:
the codec does not validate semantics, its callers do.
"""

from __future__ import annotations

import math
import random
import struct
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as pm

from fcbase.errors import ProtocolError
from protocol import codec
from protocol.codec import BatchEncoder, Decoder, Encoder
from protocol.messages import MESSAGE_TYPES, GenericMessage, LocalPositionNed, Message
from protocol.signing import Signer, SigningKey, Verifier, timestamp_at

KEY = SigningKey.from_passphrase("codec fuzz signing key")
T0 = 1_750_000_000.0
SEED = 20_260_516
N_SEEDED = 100_000
TYPED = sorted(MESSAGE_TYPES)
KNOWN = set(pm.mavlink_map)
UNKNOWN_IDS = [*[i for i in range(1, 1 << 16) if i not in KNOWN][:500], 0xFFFFFF, 0x123456]


def crc(msgid: int, body: bytes) -> bytes:
    """The checksum of ``body`` (the frame from after the STX to the end of the payload)."""
    c = codec._mcrf4xx(bytes((codec.crc_extra(msgid),)), codec._mcrf4xx(body))
    return struct.pack("<H", c)


def v2_frame(msgid: int, payload: bytes, sysid: int, compid: int, seq: int) -> bytes:
    hdr = bytes([len(payload), 0, 0, seq, sysid, compid]) + msgid.to_bytes(3, "little")
    return b"\xfd" + hdr + payload + crc(msgid, hdr + payload)


def v1_frame(msgid: int, payload: bytes, sysid: int, compid: int, seq: int) -> bytes:
    hdr = bytes([len(payload), seq, sysid, compid, msgid])
    return b"\xfe" + hdr + payload + crc(msgid, hdr + payload)


def size(msgid: int) -> int:
    return int(pm.mavlink_map[msgid].unpacker.size)


class Fixed:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before[k] for k in after if after[k] != before[k]}


ERRORS = ("bad_crc", "malformed", "unknown_msgid", "bad_signature", "replayed",
          "unsigned_rejected", "future")  # fmt: skip


def check_invariants(dec: Decoder, data: bytes) -> tuple[list[Message], dict[str, int]]:
    """Decode ``data``; assert what holds for any input; return messages and counter deltas."""
    before = dec.counters.as_dict()
    out = dec.decode(data)  # must not raise
    d = delta(before, dec.counters.as_dict())
    assert isinstance(out, list) and all(isinstance(m, Message) for m in out)
    assert d.get("datagrams") == 1 and d.get("bytes", 0) == len(data)
    assert d.get("messages", 0) == len(out)
    errors = sum(d.get(k, 0) for k in ERRORS)
    if data:
        assert len(out) + errors >= 1, (data.hex(), d)  # nothing vanishes uncounted
    return out, d


class Gen:
    """The seeded generator of the structured kinds."""

    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)
        self.seq = 0

    def payload(self, msgid: int) -> bytes:
        r = self.r
        n = size(msgid)
        plen = r.choice([n, n, r.randint(1, n), r.randint(n, min(255, n + 20))])
        return r.randbytes(plen)

    def valid(self, msgid: int | None = None, sysid: int | None = None) -> tuple[int, bytes]:
        r = self.r
        mid = msgid if msgid is not None else r.choice(TYPED)
        self.seq = (self.seq + 1) & 0xFF
        sid = sysid if sysid is not None else r.randint(1, 255)
        return mid, v2_frame(mid, self.payload(mid), sid, r.randint(0, 255), self.seq)


def run_seeded(n: int, seed: int = SEED) -> tuple[Counter[str], int]:
    """Decode ``n`` generated datagrams (a few kinds decode twice); the kinds and the
    number of datagrams decoded."""
    g = Gen(seed)
    r = g.r
    plain = Decoder()
    strict_v2 = Decoder(accept_mavlink1=False)
    unix = Fixed(T0)
    verifier = Verifier(KEY, clock_unix=unix)
    signing = Decoder(signing=verifier)
    tx = Signer(KEY, 3, clock_unix=unix)
    kinds: Counter[str] = Counter()
    types_seen: set[int] = set()
    kinds_list = ["random", "valid", "bad_crc", "truncated", "extended", "bad_length",
                  "unknown_id", "bad_flags", "several", "mavlink1", "v1_refused",
                  "random_signature", "signed", "replayed", "future", "unsigned",
                  "nonfinite"]  # fmt: skip
    for i in range(n):
        kind = kinds_list[i % len(kinds_list)] if i < len(kinds_list) * 50 else r.choice(kinds_list)
        kinds[kind] += 1
        if kind == "random":
            data = r.randbytes(r.choice([0, 1, 5, 12, r.randint(0, 300)]))
            if r.random() < 0.3 and data:  # start bytes in the right place
                data = bytes([r.choice([0xFD, 0xFE])]) + data
            check_invariants(plain, data)
        elif kind == "valid":
            mid, f = g.valid()
            out, d = check_invariants(plain, f)
            assert len(out) == 1 and set(d) == {"datagrams", "bytes", "messages"}, d
            m = out[0]
            assert type(m) is MESSAGE_TYPES[mid] and m.src_system == f[5] and not m.signed
            types_seen.add(mid)
        elif kind == "bad_crc":
            _, f = g.valid()
            b = bytearray(f)
            b[-1 - r.randint(0, 1)] ^= r.randint(1, 255)
            out, d = check_invariants(plain, bytes(b))
            assert out == [] and d.get("bad_crc") == 1 and sum(d.get(k, 0) for k in ERRORS) == 1
        elif kind == "truncated":
            _, f = g.valid()
            cut = f[: r.randint(1, len(f) - 1)]
            out, d = check_invariants(plain, cut)
            assert out == [] and d.get("malformed", 0) >= 1, d
        elif kind == "extended":
            _, f = g.valid()
            tail = bytes(b for b in r.randbytes(r.randint(1, 40)) if b not in (0xFD, 0xFE)) or b"\0"
            out, d = check_invariants(plain, f + tail)
            assert len(out) == 1 and d.get("malformed") == 1, d
        elif kind == "bad_length":
            _, f = g.valid()
            b = bytearray(f)
            b[1] = (b[1] + r.randint(1, 255)) & 0xFF
            out, d = check_invariants(plain, bytes(b))
            assert out == [] and sum(d.get(k, 0) for k in ERRORS) >= 1, d
        elif kind == "unknown_id":
            mid = r.choice(UNKNOWN_IDS)
            hdr = bytes([8, 0, 0, 0, 1, 1]) + mid.to_bytes(3, "little")
            f = b"\xfd" + hdr + r.randbytes(8) + r.randbytes(2)
            out, d = check_invariants(plain, f)
            assert out == [] and d.get("unknown_msgid") == 1, d
        elif kind == "bad_flags":
            _, f = g.valid()
            b = bytearray(f)
            b[2] = r.randint(2, 255)
            out, d = check_invariants(plain, bytes(b))
            assert out == [] and d.get("malformed", 0) >= 1, d
        elif kind == "several":
            frames = [g.valid()[1] for _ in range(r.randint(2, 6))]
            out, d = check_invariants(plain, b"".join(frames))
            assert len(out) == len(frames) and sum(d.get(k, 0) for k in ERRORS) == 0
        elif kind in ("mavlink1", "v1_refused"):
            mid = r.choice([m for m in TYPED if m < 256])
            f = v1_frame(mid, r.randbytes(size(mid)), r.randint(1, 255), 1, 0)
            if kind == "mavlink1":
                out, d = check_invariants(plain, f)
                assert len(out) == 1 and d.get("mavlink1") == 1, d
            else:
                out, d = check_invariants(strict_v2, f)
                assert out == [] and d.get("malformed", 0) >= 1, d
        elif kind == "random_signature":
            _, f = g.valid()
            b = bytearray(f)
            b[2] |= 0x01  # signed: fix the CRC for the flag, append a random signature
            fixed = crc(int.from_bytes(b[7:10], "little"), bytes(b[1:-2]))
            b[-2:] = fixed
            b += bytes([r.randint(0, 255)]) + r.randbytes(12)
            out, d = check_invariants(signing, bytes(b))
            assert out == [] and d.get("bad_signature") == 1 and d.get("signed") == 1, d
            out, d = check_invariants(plain, bytes(b))  # no policy: parsed, not verified
            assert len(out) == 1 and out[0].signed
        elif kind in ("signed", "replayed"):
            _, f = g.valid(sysid=r.randint(1, 20))
            sf = tx.sign(f)
            out, d = check_invariants(signing, sf)
            assert len(out) == 1 and out[0].signed and d.get("signed") == 1, d
            if kind == "replayed":
                out, d = check_invariants(signing, sf)
                assert out == [] and d.get("replayed") == 1, d
            unix.t += 1e-4
        elif kind == "future":
            _, f = g.valid(sysid=r.randint(21, 40))
            far = Signer(KEY, 4, clock_unix=Fixed(unix.t + r.uniform(61.0, 1e7)))
            out, d = check_invariants(signing, far.sign(f))
            assert out == [] and d.get("future") == 1, d
        elif kind == "unsigned":
            _, f = g.valid()
            out, d = check_invariants(signing, f)
            assert out == [] and d.get("unsigned_rejected") == 1, d
        elif kind == "nonfinite":
            vals = [
                r.choice([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0]) for _ in range(6)
            ]
            tb = r.choice([0, 0xFFFFFF00, 0xFFFFFFFF])
            f = v2_frame(32, struct.pack("<I6f", tb, *vals), 1, 1, 0)
            out, d = check_invariants(plain, f)
            (m,) = out  # surfaced as it is: the codec does not validate semantics
            assert m.time_boot_ms == tb
            got = [m.x, m.y, m.z, m.vx, m.vy, m.vz]
            for a, b in zip(got, vals, strict=True):
                assert (math.isnan(a) and math.isnan(b)) or a == np.float32(b)
    assert types_seen == set(TYPED), set(TYPED) - types_seen
    c = plain.counters
    assert c.datagrams == kinds["random"] + sum(kinds[k] for k in kinds if k not in (
        "random", "v1_refused", "signed", "replayed", "future", "unsigned"))  # fmt: skip
    total = sum(d.counters.datagrams for d in (plain, strict_v2, signing))
    return kinds, total


def test_one_hundred_thousand_seeded_hostile_datagrams():
    kinds, total = run_seeded(N_SEEDED)
    assert total >= 100_000
    assert min(kinds.values()) > 1000, kinds  # every kind well represented


# ----------------------------------------------------------------------------- hypothesis


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_any_bytes_decode_without_raising_and_are_counted(data):
    for dec in (Decoder(), Decoder(signing=Verifier(KEY, clock_unix=Fixed(T0)))):
        check_invariants(dec, data)


@st.composite
def mutated(draw):
    mid = draw(st.sampled_from(TYPED))
    payload = draw(st.binary(min_size=1, max_size=size(mid)))
    f = bytearray(v2_frame(mid, payload, draw(st.integers(1, 255)), 1, 0))
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "dup"]))
        if op == "flip" and f:
            f[draw(st.integers(0, len(f) - 1))] ^= draw(st.integers(1, 255))
        elif op == "cut" and f:
            f = f[: draw(st.integers(0, len(f) - 1))]
        elif op == "insert":
            f[draw(st.integers(0, len(f))) : 0] = draw(st.binary(min_size=1, max_size=20))
        elif op == "dup":
            f = f + f
    return bytes(f)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_mutated_frames_decode_without_raising_and_are_counted(data):
    for dec in (Decoder(), Decoder(signing=Verifier(KEY, clock_unix=Fixed(T0)))):
        check_invariants(dec, data)


# ----------------------------------------------------------------------------- encoders

HOSTILE = [math.nan, math.inf, -math.inf, 1e39, -1e39, 3.4e38, -1, 256, 2**31, 2**64,
           2**70, -(2**63) - 1, 0.5, "x", "é" * 60, b"\xff" * 60, None, [1, 2, 3], ()]  # fmt: skip


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_encoders_raise_only_protocol_errors_on_any_field_values():
    r = random.Random(SEED)
    enc = Encoder(1, 1)
    outcomes: Counter[str] = Counter()
    for i in range(20 * len(TYPED)):
        cls = MESSAGE_TYPES[TYPED[i % len(TYPED)]]
        names = pm.mavlink_map[cls.msg_id].fieldnames
        values = [r.choice(HOSTILE) if r.random() < 0.3 else 0 for _ in names]
        msg = cls(*values)
        try:
            frame = enc.encode(msg)
        except ProtocolError:
            outcomes["refused"] += 1
        else:
            outcomes["encoded"] += 1
            assert len(Decoder().decode(frame)) == 1
        be = BatchEncoder(cls)
        try:
            be.encode(dict(zip(names, values, strict=True)), system=1, component=1, seq=0)
        except ProtocolError:
            outcomes["batch_refused"] += 1
        else:
            outcomes["batch_encoded"] += 1
    assert min(outcomes.values()) > 10, outcomes  # both outcomes, on both encoders


def test_float_beyond_float32_is_a_protocol_error_not_an_overflow():
    with pytest.raises(ProtocolError, match="LOCAL_POSITION_NED"):
        Encoder(1, 1).encode(LocalPositionNed(0, 1e39, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ProtocolError, match=r"HEARTBEAT\.type"):
        BatchEncoder("HEARTBEAT").encode({"type": 300}, system=1, component=1, seq=0)
    # NaN and inf are valid float32 on the wire: encoded and decoded as they are.
    f = Encoder(1, 1).encode(LocalPositionNed(7, math.nan, math.inf, -math.inf, 0.0, 0.0, 0.0))
    (m,) = Decoder().decode(f)
    assert math.isnan(m.x) and m.y == math.inf and m.z == -math.inf


def test_generic_messages_and_a_wrong_key_stream_stay_classified():
    """A frame of a known but untyped message is a GenericMessage; a whole stream with the
    wrong key is all bad_signature, and the verifier says so."""
    mid = next(i for i in sorted(KNOWN) if i not in MESSAGE_TYPES and size(i) > 4)
    (m,) = Decoder().decode(v2_frame(mid, bytes(size(mid)), 9, 1, 0))
    assert isinstance(m, GenericMessage) and m.msg_id == mid
    other = Signer(SigningKey.from_passphrase("some other fuzz key!"), 0, Fixed(T0))
    v = Verifier(KEY, clock_unix=Fixed(T0))
    dec = Decoder(signing=v)
    for k in range(200):
        dec.decode(other.sign(v2_frame(0, bytes(9), 3, 1, k & 0xFF)))
    assert dec.counters.bad_signature == 200 and dec.counters.messages == 0
    assert v.explain(3, "vehicle 3") == "frames from vehicle 3 fail the signature check: wrong key?"
    assert timestamp_at(T0) > 0
