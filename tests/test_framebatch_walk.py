"""protocol.framebatch.walk (pointer doubling) against a per-frame walk in Python and the
lockstep walk, on random packed streams with hostile frames; demux's carried-over walk
against a fresh walk of its entries."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import framebatch as fb
from protocol.codec import Encoder
from protocol.messages import Attitude, Heartbeat, LocalPositionNed, SysStatus


def _reference(data: bytes, max_frames: int) -> list[int] | None:
    """The frame offsets of ``data`` if it is whole unsigned MAVLink 2 frames end to end
    (at most ``max_frames``), else None: one header at a time, as the walk's contract
    says."""
    at, out = 0, []
    while at < len(data):
        if data[at] != 0xFD or at + 2 >= len(data) or data[at + 2] != 0:
            return None
        nxt = at + 12 + data[at + 1]
        if nxt > len(data):
            return None
        out.append(at)
        at = nxt
    return out if out and len(out) <= max_frames else None


def _frame(rng: np.random.Generator, sysid: int) -> bytes:
    """One frame of ``sysid``, honest or hostile."""
    enc = Encoder(sysid, int(rng.choice([1, 1, 1, 42])))
    t = int(rng.integers(0, 2**31))
    m = [
        LocalPositionNed(t, *(float(v) for v in rng.normal(0, 100, 6))),
        LocalPositionNed(time_boot_ms=0),  # one payload byte (truncated zeros)
        Attitude(time_boot_ms=t, roll=float(rng.normal())),
        Heartbeat(type=2, autopilot=12, base_mode=129, custom_mode=6 << 16),
        SysStatus(),
    ][int(rng.integers(5))]
    f = enc.encode(m)
    kind = int(rng.integers(14))
    if kind == 0:  # signed (incompatibility flag and a 13-byte signature)
        f = f[:2] + b"\x01" + f[3:] + bytes(rng.integers(0, 256, 13, dtype=np.uint8))
    elif kind == 1:  # MAVLink 1 start byte
        f = b"\xfe" + f[1:]
    elif kind == 2:  # truncated
        f = f[: int(rng.integers(1, len(f)))]
    elif kind == 3:  # bad CRC (framing intact)
        f = f[:-1] + bytes([f[-1] ^ 0x55])
    elif kind == 4:  # garbage, maybe with start bytes and zero flags in it
        g = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8)
        g[rng.random(g.size) < 0.2] = 0xFD
        g[rng.random(g.size) < 0.2] = 0
        f = bytes(g)
    elif kind == 5:  # a header whose length runs past the frame
        f = f[:1] + bytes([min(255, f[1] + int(rng.integers(1, 40)))]) + f[2:]
    elif kind == 6 and len(f) > 16:  # a start byte and a zero flag inside the payload
        f = f[:12] + b"\xfd" + bytes([int(rng.integers(256))]) + b"\x00" + f[15:]
    return f


def _stream(rng: np.random.Generator) -> list[bytes]:
    """A batch of datagrams: packed fleets (several systems' frames, some of a system
    not in any fleet), single frames, empties."""
    out = []
    for _ in range(int(rng.integers(1, 30))):
        shape = int(rng.integers(5))
        if shape == 0:
            out.append(b"")
        elif shape == 1:
            out.append(_frame(rng, int(rng.integers(1, 255))))
        else:
            systems = rng.integers(1, 255, int(rng.integers(1, 8)))
            parts = []
            for s in systems:  # each system's frames together, as vehicle_sim packs
                parts += [_frame(rng, int(s)) for _ in range(int(rng.integers(1, 6)))]
            if rng.integers(4) == 0:  # interleaved
                rng.shuffle(parts)
            if rng.integers(3) == 0:  # honest frames only
                parts = [Encoder(int(s), 1).encode(Attitude(time_boot_ms=1)) for s in systems]
            out.append(b"".join(parts))
    return out


def _same(a: fb.FrameWalk, b: fb.FrameWalk) -> None:
    for name in fb.FrameWalk.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tolist() == y.tolist(), name


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 3, 8, 64, 128]))
def test_walk_is_the_per_frame_walk(seed, max_frames):
    rng = np.random.default_rng(seed)
    dgs = _stream(rng)
    buf, starts, ends = fb.pack(dgs)
    # every datagram, and a subset (the batched path walks a flush's entries)
    sel = np.flatnonzero(rng.random(len(dgs)) < rng.uniform(0.1, 1.0))
    for s, e in ((starts, ends), (starts[sel], ends[sel])):
        w = fb.walk(buf, s, e, max_frames)
        _same(w, fb.walk_lockstep(buf, s, e, max_frames))
        want_frames = []
        for d, (a, b) in enumerate(zip(s.tolist(), e.tolist(), strict=True)):
            ref = _reference(bytes(buf[a:b]), max_frames)
            assert bool(w.ok[d]) == (ref is not None)
            want_frames += [(a + x, d) for x in ref or []]
        assert list(zip(w.start.tolist(), w.dg.tolist(), strict=True)) == want_frames
        assert w.sysid.tolist() == [int(buf[x + 5]) for x in w.start.tolist()]
        assert w.plen.tolist() == [int(buf[x + 1]) for x in w.start.tolist()]


def test_walk_takes_datagrams_out_of_buffer_order_the_lockstep_way():
    f = Encoder(3, 1).encode(Attitude(time_boot_ms=1))
    buf, starts, ends = fb.pack([f, f + f, b"\x00" + f])
    rev, rev_e = starts[::-1].copy(), ends[::-1].copy()
    w = fb.walk(buf, rev, rev_e)
    _same(w, fb.walk_lockstep(buf, rev, rev_e))
    assert w.ok.tolist() == [False, True, True]


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_demux_carries_the_walk_of_its_entries(seed):
    """Where demux moves no bytes (each system's frames a run), its walk is what walking
    its entries gives; it gives the same parts as the gathering cut."""
    rng = np.random.default_rng(seed)
    dgs = _stream(rng)
    buf, starts, ends = fb.pack(dgs)
    w = fb.walk(buf, starts, ends, 128)
    first = buf[starts + 5].astype(np.int64)
    packed = np.zeros(len(dgs), dtype=bool)
    packed[w.dg[w.sysid != first[w.dg]]] = True
    packed &= w.ok
    m = fb.demux(buf, starts, ends, w, packed)
    if m.walk is not None:
        _same(m.walk, fb.walk(m.buf, m.starts, m.ends, 128))
    fresh = fb.walk(m.buf, m.starts, m.ends, 128)
    assert fresh.ok[m.part].all()
    parts = [bytes(m.buf[a:b]) for a, b in zip(m.starts, m.ends, strict=True)]
    # the same entries as cutting by gathering the bytes (the general way)
    buf2 = np.concatenate([buf, np.zeros(1, dtype=np.uint8)])  # not the same array
    g = fb._demux_gather(buf2, starts, ends, w, packed)
    assert parts == [bytes(g.buf[a:b]) for a, b in zip(g.starts, g.ends, strict=True)]
    for name in ("parent", "part", "sysid", "frames"):
        assert getattr(m, name).tolist() == getattr(g, name).tolist(), name
    keep = rng.random(m.starts.size) < 0.7
    k = m.keep(keep)
    if k.walk is not None:
        _same(k.walk, fb.walk(k.buf, k.starts, k.ends, 128))


def test_crc_extras_are_the_dialects():
    """Every id of the dialect, ids it does not know, 24-bit ids."""
    from pymavlink.dialects.v20 import common

    rng = np.random.default_rng(5)
    ids = np.r_[list(common.mavlink_map), rng.integers(0, 1 << 24, 500), 0xFFFF, 0x10000]
    want = [-1 if (c := common.mavlink_map.get(m)) is None else c.crc_extra for m in ids.tolist()]
    assert fb.crc_extras(ids).tolist() == want
