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
