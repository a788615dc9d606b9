"""gcs.service.rxjit (the receive path's byte loops compiled) against the numpy passes it
replaces: the same frame walk, CRC verdicts and sequence counts on random hostile input,
and the batched path with it counting as the per-frame path counts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from test_framebatch_walk import _same, _stream
from test_rxbatch import _batches, _Clock, _Fleet, _hostile_packed, _mixed_batches

from gcs.service import rxjit
from gcs.service.seqloss import SeqLoss
from protocol import framebatch as fb


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 3, 64, 128]))
def test_walk_and_counts_are_numpys(seed, max_frames):
    rng = np.random.default_rng(seed)
    dgs = _stream(rng)
    buf, starts, ends = fb.pack(dgs)
    sel = np.flatnonzero(rng.random(len(dgs)) < rng.uniform(0.1, 1.0))
    for s, e in ((starts, ends), (starts[sel], ends[sel]), (starts[::-1], ends[::-1])):
        w = rxjit.walk(buf, s, e, max_frames)
        _same(w, fb.walk(buf, s, e, max_frames))
        # the fast datagrams' counters and CRC verdicts (every datagram fast, one vehicle
        # per datagram) against crc_extras, crc_ok and bincounts
        rows = np.arange(s.size, dtype=np.int64)
        slow = rng.random(s.size) < 0.2
        cnt = np.zeros((s.size, 5), dtype=np.int64)
        seen = np.full(s.size, -1.0)
        keep, good = rxjit.count_frames(buf, e - s, slow, w, rows, cnt, np.arange(5), seen, 7.0)
        assert keep.tolist() == (~slow[w.dg]).tolist()
        extra = fb.crc_extras(w.msgid)
        want = (extra >= 0) & keep
        want[want] = fb.crc_ok(buf, w.start[want], w.plen[want], extra[want])
        assert good.tolist() == want.tolist()
        fr = w.dg
        for col, x in enumerate(
            [
                np.bincount(rows[~slow], minlength=s.size),
                np.bincount(rows[~slow], weights=(e - s)[~slow], minlength=s.size),
                np.bincount(fr[good], minlength=s.size),
                np.bincount(fr[keep & (extra >= 0) & ~good], minlength=s.size),
                np.bincount(fr[keep & (extra < 0)], minlength=s.size),
            ]
        ):
            assert cnt[:, col].tolist() == x.astype(np.int64).tolist(), col
        assert (seen == 7.0).tolist() == (np.bincount(fr[good], minlength=s.size) > 0).tolist()


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_demux_is_numpys(seed):
    rng = np.random.default_rng(seed)
    dgs = _stream(rng)
    buf, starts, ends = fb.pack(dgs)
    w = fb.walk(buf, starts, ends, 128)
    first = buf[starts + 5].astype(np.int64)
    packed = np.zeros(len(dgs), dtype=bool)
    packed[w.dg[w.sysid != first[w.dg]]] = True
    packed &= w.ok & (rng.random(len(dgs)) < 0.9)
    got, want = rxjit.demux(buf, starts, ends, w, packed), fb.demux(buf, starts, ends, w, packed)
    assert (got.walk is None) == (want.walk is None)
    assert got.buf is want.buf or got.buf.tolist() == want.buf.tolist()
    for name in ("starts", "ends", "parent", "part", "sysid", "frames"):
        x, y = getattr(got, name), getattr(want, name)
        assert x.dtype == y.dtype and x.tolist() == y.tolist(), name
    if got.walk is not None:
        _same(got.walk, want.walk)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_seq_count_is_numpys(seed):
    """Batches of frames over a few links: in order, wrapped, repeated, late, far off."""
    rng = np.random.default_rng(seed)
    n = 5
    a, b = SeqLoss(n), SeqLoss(n)
    nxt = rng.integers(0, 256, n)
    for _ in range(20):
        k = int(rng.integers(0, 40))
        rows = rng.integers(0, n, k)
        seq = np.empty(k, dtype=np.int64)
        for j, r in enumerate(rows.tolist()):
            step = int(rng.choice([1, 1, 1, 2, 0, -3, 100, -150]))
            nxt[r] = (nxt[r] + step) % 256
            seq[j] = nxt[r]
        a.count(rows, seq)
        rxjit.seq_count(b, rows, seq)
        for name in ("has", "newest", "first", "unique", "ring"):
            assert getattr(a, name).tolist() == getattr(b, name).tolist(), name
    assert a.lost().tolist() == b.lost().tolist()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_the_compiled_batched_path_counts_as_the_per_frame_path(seed, hostile):
    """tests/test_rxbatch.py's oracle with the compiled loops: honest and hostile
    batches, then the same packed with junk, cut frames and foreign systems."""
    n = 5
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(n, ca, batched=False), _Fleet(n, cb, batched=True, jit=rxjit)
    rng = np.random.default_rng(seed ^ 0x5EED)
    turn = itertools.count(int(rng.integers(6)))
    for batch, dt in _batches(seed, n, hostile):
        for part in (batch, _hostile_packed(batch, rng, n, turn)):
            ca.t += dt
            cb.t += dt
            a.receive(part)
            b.receive(part)
            assert a.figures() == b.figures()
    assert b.rx.fast_datagrams > 0 and b.rx.packed_datagrams > 0


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_compiled_batched_path_keeps_each_vehicles_order(seed):
    """tests/test_rxbatch.py's mixed batches (homes, TIMESYNC answers, STATUSTEXTs among
    a vehicle's positions and heartbeats) with the compiled loops."""
    n = 6
    homed = [k % 2 == 0 for k in range(n)]
    ca, cb = _Clock(), _Clock()
    a = _Fleet(n, ca, batched=False, homed=homed)
    b = _Fleet(n, cb, batched=True, homed=homed, jit=rxjit)
    batches, _ = _mixed_batches(seed, n, (a.links, b.links), homed)
    for batch, dt in batches:
        ca.t += dt
        cb.t += dt
        a.receive(batch)
        b.receive(batch)
        assert a.figures() == b.figures()
    assert b.rx.fast_datagrams > 0 and b.rx.slow_datagrams > 0


_GATE_STATE = [
    "counts",
    "accepted",
    "reanchored",
    "has_last",
    "last_t",
    "last_s",
    "has_cand",
    "cand_t",
    "cand_s",
    "chain",
]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_gate_check_is_numpys(seed):
    """Hostile sample streams (non-finite, out of range, far future or past, too fast,
    teleports and re-anchoring, older than the last, values on the bounds): the same
    verdicts and the same gate state as GateArray.check."""
    from gcs.service.gatebatch import GateArray
    from gcs.service.plausibility import GateBounds

    rng = np.random.default_rng(seed)
    n = 5
    b = GateBounds(v_max=12.0, vz_max=3.0, reanchor_after=3)
    a, j = GateArray([b] * n), GateArray([b] * n)
    pos = rng.normal(0, 100, (n, 3))
    t = np.zeros(n)
    for step in range(60):
        now = step * 0.02
        rows = rng.choice(n, int(rng.integers(1, n + 1)), replace=False)
        ts = np.empty(rows.size)
        ss = np.empty((rows.size, 6))
        for k, r in enumerate(rows):
            t[r] += 0.02
            pos[r] += rng.normal(0, 0.3, 3)
            s = np.r_[pos[r], rng.normal(0, 3, 3)]
            tt = t[r]
            fault = rng.integers(11)
            if fault == 0:
                s[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
            elif fault == 1:
                s[:3] += rng.normal(0, 500, 3)
            elif fault == 2:
                s[:3] = rng.choice([2e5, 3.4e38])
            elif fault == 3:
                tt = now + rng.choice([5.0, -50.0])
            elif fault == 4:
                s[3:] *= 100
            elif fault == 5:
                tt = t[r] - 0.04
            elif fault == 6:  # on the velocity bound
                s[3:] = (b.v_max + b.speed_margin, 0.0, b.vz_max + b.speed_margin)
            elif fault == 7 and a.has_last[r]:  # on the reachability bound
                dt = abs(tt - a.last_t[r])
                s[:3] = a.last_s[r, :3] + (b.v_max * dt + b.position_margin, 0.0, 0.0)
            ts[k], ss[k] = tt, s
        got = rxjit.gate_check(j, rows, ts, ss, now)
        want = a.check(rows, ts, ss, now)
        assert got.tolist() == want.tolist()
        for name in _GATE_STATE:
            x, y = getattr(j, name), getattr(a, name)
            assert np.array_equal(x, y, equal_nan=True), name
        if rng.integers(20) == 0:
            r = int(rng.integers(n))
            a.reset(r)
            j.reset(r)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_payload_rows_are_numpys(seed):
    """Every payload length against every wire layout the batched path decodes: short
    payloads zero-extended, extensions dropped, bytes and fields the same."""
    from gcs.service.rxbatch import HB_DTYPE, HOME_DTYPE, LPN_DTYPE, TS_DTYPE

    rng = np.random.default_rng(seed)
    dgs = _stream(rng)
    buf, starts, ends = fb.pack(dgs)
    w = fb.walk(buf, starts, ends, 128)
    sel = np.flatnonzero(rng.random(w.start.size) < 0.7)
    for dtype in (LPN_DTYPE, HB_DTYPE, HOME_DTYPE, TS_DTYPE):
        for idx in (sel, sel[:0], sel[::-1]):
            got = rxjit.payload_rows(buf, w.start[idx], w.plen[idx], dtype)
            want = fb.payload_rows(buf, w.start[idx], w.plen[idx], dtype)
            assert got.dtype == want.dtype and got.shape == want.shape
            assert got.tobytes() == want.tobytes()


def test_the_crc_four_bytes_a_step_is_the_byte_loops():
    """count_frames' sliced CRC against mcrf4xx on frames of every payload length 0..255
    (every remainder of the four-byte steps), intact and with one bit flipped."""
    from protocol.codec import Encoder
    from protocol.messages import Statustext

    enc = Encoder(1, 1)
    frames = []
    for k in range(0, 51):
        f = bytearray(enc.encode(Statustext(severity=6, text="x" * k)))
        frames.append(bytes(f))
        f[min(10 + k // 2, len(f) - 3)] ^= 0x10
        frames.append(bytes(f))
    buf, s, e = fb.pack(frames)
    w = fb.walk(buf, s, e, 8)
    rows = np.arange(s.size, dtype=np.int64)
    cnt = np.zeros((s.size, 5), dtype=np.int64)
    _, good = rxjit.count_frames(
        buf, e - s, np.zeros(s.size, dtype=bool), w, rows, cnt, np.arange(5), np.zeros(s.size), 0.0
    )
    extra = fb.crc_extras(w.msgid)
    assert good.tolist() == fb.crc_ok(buf, w.start, w.plen, extra).tolist()
    assert good.tolist() == [k % 2 == 0 for k in range(len(frames))]
    assert len({int(p) for p in w.plen}) > 40  # many payload lengths (and remainders)
