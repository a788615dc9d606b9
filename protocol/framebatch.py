"""MAVLink 2 frames of many datagrams at once, with numpy (no I/O, no per-frame Python).

The receive fast path of the formation service (:mod:`gcs.service.rxbatch`) hands a
drained batch of datagrams here as one byte string and gets back arrays:

* :func:`walk` follows every datagram's chain of MAVLink 2 headers by pointer doubling
  over the offsets that could start a frame (about log2 of the longest chain numpy
  steps for the whole batch, however many frames a packed datagram holds;
  :func:`walk_lockstep`, one step per frame *position*, is its reference and its way
  for datagrams out of buffer order). A datagram qualifies only if it is made of
  whole unsigned MAVLink 2 frames end to end; anything else (garbage, a cut frame,
  MAVLink 1, a signature or unknown incompatibility flags) is reported not ``ok``, for
  the caller's per-frame :class:`protocol.codec.Decoder`, which counts its faults by
  kind.
* :func:`crc_ok` checks the CRC of all frames in one pass (see :func:`crc_rows`).
* :func:`payload_rows` cuts the payloads of one message type into a structured array,
  zero-extending MAVLink 2's truncated payloads (trailing zero bytes are not sent) and
  dropping extension bytes this dialect does not know, as :class:`protocol.codec.Decoder`
  does frame by frame.

The CRC (:func:`crc_rows`, from :mod:`protocol.crc`) is CRC-16/MCRF4XX fed two bytes per
numpy step through a 65,536-entry table derived from :data:`protocol.crc.mcrf4xx` (a test
checks it against pymavlink's on random frames), rows of different lengths right-aligned
in one pass.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as _dialect

from protocol.crc import crc_rows

__all__ = [
    "EXTRA_HIGH",
    "EXTRA_HIGH_IDS",
    "EXTRA_LOW",
    "Demux",
    "FrameWalk",
    "crc_extras",
    "crc_ok",
    "crc_rows",
    "demux",
    "frame_walk",
    "pack",
    "payload_rows",
    "walk",
    "walk_lockstep",
]

_STX_V2 = 0xFD
_HDR = 10
_PAD = _HDR + 255 + 2 + 16
"""Zero bytes appended to a batch so that any header or payload read stays in bounds."""


@dataclass(frozen=True, slots=True)
class FrameWalk:
    """The frames of the ``ok`` datagrams of a batch, in batch order.

    Offsets index the batch buffer (:func:`walk`'s ``buf``). ``msgid`` etc. come from the
    headers only: nothing is verified but the framing.
    """

    ok: np.ndarray
    """(D,) bool: the datagram is whole unsigned MAVLink 2 frames end to end."""
    start: np.ndarray
    """(F,) offset of each frame of an ``ok`` datagram (ordered by offset)."""
    dg: np.ndarray
    """(F,) index of the frame's datagram."""
    plen: np.ndarray
    seq: np.ndarray
    sysid: np.ndarray
    compid: np.ndarray
    msgid: np.ndarray


def walk(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, max_frames: int = 64) -> FrameWalk:
    """Follow the MAVLink 2 headers of datagrams ``buf[starts[d]:ends[d]]``.

    ``buf`` must carry at least :data:`_PAD` zero bytes after the last datagram
    (:func:`pack`). A datagram of more than ``max_frames`` frames is reported not ``ok``.

    Datagrams in buffer order that do not overlap (what :func:`pack` and :func:`demux`
    make) are walked by pointer doubling, in about log2(``max_frames``) numpy steps
    whatever their frame counts: every offset that could start a frame (0xFD, no
    incompatibility flag) links to the offset its header says the next frame starts at,
    the datagram's end or a dead end; squaring the links ``r`` times follows ``2**r``
    frames, and marks the chains from the datagrams' starts. Others go to
    :func:`walk_lockstep`, which gives the same result (a test compares the two and a
    per-frame walk in Python on random hostile batches).
    """
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    d = starts.shape[0]
    if d == 0:
        return frame_walk(buf, np.zeros(0, dtype=bool), _EMPTY, _EMPTY)
    if d > 1 and bool((starts[1:] < ends[:-1]).any()):
        return walk_lockstep(buf, starts, ends, max_frames)
    lens = ends - starts
    lo, hi = int(starts[0]), int(ends[-1])
    tot = int(lens.sum())
    if 2 * tot < hi - lo:  # a few datagrams spread over a large buffer: only their bytes
        at = np.repeat(starts - (np.cumsum(lens) - lens), lens) + np.arange(tot)
        cand = at[(buf[at] == _STX_V2) & (buf[at + 2] == 0)]
    else:
        seg = buf[lo:hi] == _STX_V2
        seg &= buf[lo + 2 : hi + 2] == 0
        cand = np.flatnonzero(seg) + lo
    cdg = np.searchsorted(starts, cand, side="right") - 1
    inside = cand < ends[cdg]  # not in a gap between the datagrams
    if not inside.all():
        cand, cdg = cand[inside], cdg[inside]
    c = cand.size
    done, dead = c, c + 1
    nxt = cand + (_HDR + 2) + buf[cand + 1]
    end = ends[cdg]
    # the next frame's offset is mostly the next candidate's (one 0xFD in ~256 payload
    # bytes is a candidate that starts no frame): only the others are searched
    j = np.arange(1, c + 1)
    if c:
        miss = np.flatnonzero(cand[np.minimum(j, c - 1)] != nxt)
        j[miss] = np.minimum(np.searchsorted(cand, nxt[miss]), c - 1)
    linked = (nxt < end) & (cand[np.minimum(j, max(c - 1, 0))] == nxt)
    succ = np.empty(c + 2, dtype=np.int64)
    succ[:c] = np.where(nxt == end, done, np.where(linked, j, dead))
    succ[c:] = (done, dead)
    levels = [succ]  # levels[r][x]: the node 2**r frames after x
    jump = succ
    while (1 << (len(levels) - 1)) <= max_frames and bool((jump[:c] < c).any()):
        jump = jump[jump]
        levels.append(jump)
    # jump: 2**R frames on, where every chain has ended or 2**R > max_frames
    s_at = np.minimum(np.searchsorted(cand, starts), max(c - 1, 0))
    ok = (lens > 0) & (cand[s_at] == starts) if c else np.zeros(d, dtype=bool)
    s_at = np.where(ok, s_at, dead)
    ok &= jump[s_at] == done
    on = np.zeros(c + 2, dtype=bool)
    on[s_at[ok]] = True
    for lv in levels[:-1]:  # after level r: every node 0 .. 2**(r+1) - 1 frames on
        on[lv[on]] = True
    frames = np.flatnonzero(on[:c])
    fdg = cdg[frames]
    many = np.bincount(fdg, minlength=d) > max_frames
    if many.any():
        ok &= ~many
        frames, fdg = frames[ok[fdg]], fdg[ok[fdg]]
    return frame_walk(buf, ok, cand[frames], fdg)


_EMPTY = np.zeros(0, dtype=np.int64)


def walk_lockstep(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, max_frames: int = 64
) -> FrameWalk:
    """:func:`walk` one frame position per numpy step, vectorised over the datagrams (a
    datagram of k frames costs k steps): the reference :func:`walk` is tested against,
    and its way for datagrams that are not in buffer order or overlap."""
    d = starts.shape[0]
    pos = starts.astype(np.int64)
    ends = ends.astype(np.int64)
    ok = np.ones(d, dtype=bool)
    active = pos < ends
    ok &= active  # an empty datagram is none of ours
    got_pos: list[np.ndarray] = []
    got_dg: list[np.ndarray] = []
    idx = np.arange(d)
    for _ in range(max_frames):
        a = idx[active]
        if not a.size:
            break
        p = pos[a]
        good = (buf[p] == _STX_V2) & (buf[p + 2] == 0) & (p + _HDR + 2 <= ends[a])
        nxt = p + _HDR + 2 + buf[p + 1]
        good &= nxt <= ends[a]
        ok[a[~good]] = False
        got_pos.append(p[good])
        got_dg.append(a[good])
        pos[a] = nxt
        active[a] = good & (nxt < ends[a])
    ok &= ~active  # more frames than max_frames
    start = np.concatenate(got_pos) if got_pos else np.zeros(0, dtype=np.int64)
    dgs = np.concatenate(got_dg) if got_dg else np.zeros(0, dtype=np.int64)
    keep = ok[dgs]
    start, dgs = start[keep], dgs[keep]
    order = np.argsort(start, kind="stable")
    return frame_walk(buf, ok, start[order], dgs[order])


def frame_walk(buf: np.ndarray, ok: np.ndarray, start: np.ndarray, dgs: np.ndarray) -> FrameWalk:
    """The :class:`FrameWalk` of frames ``start`` (datagrams ``dgs``; ``ok`` per datagram):
    their header fields read from ``buf``."""
    msgid = (
        buf[start + 7].astype(np.int64)
        | (buf[start + 8].astype(np.int64) << 8)
        | (buf[start + 9].astype(np.int64) << 16)
    )
    return FrameWalk(
        ok,
        start,
        dgs,
        buf[start + 1].astype(np.int64),
        buf[start + 4].astype(np.int64),
        buf[start + 5].astype(np.int64),
        buf[start + 6].astype(np.int64),
        msgid,
    )


def pack(datagrams: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One padded uint8 buffer of ``datagrams`` and each one's (start, end) offsets."""
    lens = np.fromiter(map(len, datagrams), dtype=np.int64, count=len(datagrams))
    ends = np.cumsum(lens)
    starts = ends - lens
    buf = np.frombuffer(b"".join(datagrams) + bytes(_PAD), dtype=np.uint8)
    return buf, starts, ends


def _extra_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids = sorted(_dialect.mavlink_map)
    low = [m for m in ids if 0 <= m < 1 << 16]
    high = [m for m in ids if m >= 1 << 16]
    tab = np.full(1 << 16, -1, dtype=np.int64)
    tab[low] = [int(_dialect.mavlink_map[m].crc_extra) for m in low]
    extra = [int(_dialect.mavlink_map[m].crc_extra) for m in high]
    return tab, np.array(high, dtype=np.int64), np.array(extra, dtype=np.int64)


EXTRA_LOW, EXTRA_HIGH_IDS, EXTRA_HIGH = _extra_tables()
"""CRC_EXTRA by message id below 65,536 (-1: not in the dialect), and the dialect's ids
from 65,536 on (sorted) with theirs: :func:`crc_extras` in one gather a batch."""


def crc_extras(msgid: np.ndarray) -> np.ndarray:
    """(F,) CRC_EXTRA of each message id, -1 where this dialect does not know the id."""
    msgid = np.asarray(msgid, dtype=np.int64)
    high = msgid >= EXTRA_LOW.size
    out = EXTRA_LOW[np.where(high, 0, msgid)]
    if high.any():  # a 24-bit id
        h = msgid[high]
        at = np.minimum(np.searchsorted(EXTRA_HIGH_IDS, h), max(EXTRA_HIGH_IDS.size - 1, 0))
        hit = EXTRA_HIGH_IDS[at] == h if EXTRA_HIGH_IDS.size else np.zeros(h.size, dtype=bool)
        out[high] = np.where(hit, EXTRA_HIGH[at] if EXTRA_HIGH.size else -1, -1)
    return out


def crc_ok(buf: np.ndarray, start: np.ndarray, plen: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """(F,) True where the frame at ``start`` (payload ``plen`` bytes, CRC_EXTRA
    ``extra`` >= 0) carries the right checksum."""
    f = start.shape[0]
    if not f:
        return np.zeros(0, dtype=bool)
    length = _HDR - 1 + plen + 1  # bytes 1 .. header + payload, then CRC_EXTRA
    w = int(length.max())
    w += w & 1
    last = start + _HDR + plen - 1  # the last payload (or header) byte
    col = np.arange(w - 1)
    src = last[:, None] - (w - 2) + col[None, :]
    keep = col[None, :] >= (w - 1 - (length - 1))[:, None]
    rows = np.zeros((f, w), dtype=np.uint8)
    rows[:, : w - 1] = np.where(keep, buf[np.maximum(src, 0)], 0)
    rows[:, w - 1] = extra
    crc = crc_rows(rows, length)
    end = start + _HDR + plen
    wire = buf[end].astype(np.uint16) | (buf[end + 1].astype(np.uint16) << 8)
    return crc == wire


def payload_rows(
    buf: np.ndarray, start: np.ndarray, plen: np.ndarray, dtype: np.dtype
) -> np.ndarray:
    """The payloads of frames ``start`` as a structured array of ``dtype`` (the wire
    layout, :meth:`protocol.codec.BatchEncoder` ``.dtype``): short payloads zero-extended,
    extension bytes beyond ``dtype`` dropped."""
    size = dtype.itemsize
    col = np.arange(size)
    raw = buf[(start + _HDR)[:, None] + col[None, :]]
    raw[col[None, :] >= plen[:, None]] = 0
    return np.ascontiguousarray(raw).view(dtype).reshape(-1)


@dataclass(frozen=True, slots=True)
class Demux:
    """A batch with its packed datagrams cut into one part per system (:func:`demux`).

    Entries are in batch order; a packed datagram's parts follow each other in the order
    of their system's first frame in it, each part its system's frames in their order.
    """

    buf: np.ndarray
    """The entries' bytes, padded as :func:`pack` pads."""
    starts: np.ndarray
    ends: np.ndarray
    parent: np.ndarray
    """(E,) index of the entry's datagram in the batch."""
    part: np.ndarray
    """(E,) bool: the entry is one system's frames of a packed datagram."""
    sysid: np.ndarray
    """(E,) a part's system id (-1 for a datagram taken whole)."""
    frames: np.ndarray
    """(E,) frames in a part (0 for a datagram taken whole)."""
    walk: FrameWalk | None = None
    """The entries' :class:`FrameWalk` (what :func:`walk` of ``starts``, ``ends`` gives),
    when :func:`demux` had it for free (every part one run of frames: no bytes moved)."""

    def keep(self, sel: np.ndarray) -> Demux:
        """The entries ``sel`` (a mask), in their order."""
        w = self.walk
        if w is not None:
            fk = sel[w.dg]
            new = np.cumsum(sel) - 1
            w = FrameWalk(
                w.ok[sel],
                w.start[fk],
                new[w.dg[fk]],
                w.plen[fk],
                w.seq[fk],
                w.sysid[fk],
                w.compid[fk],
                w.msgid[fk],
            )
        return Demux(
            self.buf,
            self.starts[sel],
            self.ends[sel],
            self.parent[sel],
            self.part[sel],
            self.sysid[sel],
            self.frames[sel],
            w,
        )


def _runs(
    starts: np.ndarray,
    ends: np.ndarray,
    w: FrameWalk,
    packed: np.ndarray,
    buf: np.ndarray,
) -> Demux | None:
    """:func:`demux` where each system's frames in a packed datagram follow each other
    (what ``vehicle_sim --pack`` sends: each vehicle's datagram whole): every part is a
    run of the batch buffer, nothing is copied and the walk carries over. None where a
    system's frames are split by another's."""
    fm = packed[w.dg]
    fi = np.flatnonzero(fm)
    key = w.dg[fi] * 256 + w.sysid[fi]
    brk = np.ones(fi.size, dtype=bool)
    brk[1:] = key[1:] != key[:-1]
    first = np.flatnonzero(brk)  # runs of one (datagram, system): frames fi[first[r]:]
    rkey = np.sort(key[first])
    if rkey.size > 1 and bool((rkey[1:] == rkey[:-1]).any()):
        return None  # a system's frames in two runs: its part must be gathered
    last = np.empty_like(first)
    last[:-1] = first[1:] - 1
    if last.size:
        last[-1] = fi.size - 1
    fl, ll = fi[first], fi[last]
    whole = np.flatnonzero(~packed)
    r = first.size
    e_parent = np.concatenate([whole, w.dg[fl]])
    e_start = np.concatenate([starts[whole], w.start[fl]])
    e_end = np.concatenate([ends[whole], w.start[ll] + (_HDR + 2) + w.plen[ll]])
    e_sys = np.concatenate([np.full(whole.size, -1, dtype=np.int64), w.sysid[fl]])
    e_frames = np.concatenate([np.zeros(whole.size, dtype=np.int64), last - first + 1])
    order = np.lexsort((e_start, e_parent))
    e_parent, e_start, e_end = e_parent[order], e_start[order], e_end[order]
    e_sys, e_frames = e_sys[order], e_frames[order]
    part = np.zeros(whole.size + r, dtype=bool)
    part[whole.size :] = True
    part = part[order]
    # each frame's entry: the last one starting at or before it (entries are disjoint
    # and in buffer order; an empty datagram holds no frame)
    f_e = np.searchsorted(e_start, w.start, side="right") - 1
    e_ok = np.where(part, True, w.ok[e_parent])
    ew = FrameWalk(e_ok, w.start, f_e, w.plen, w.seq, w.sysid, w.compid, w.msgid)
    return Demux(buf, e_start, e_end, e_parent, part, e_sys, e_frames, ew)


def demux(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, w: FrameWalk, packed: np.ndarray
) -> Demux:
    """Cut each datagram ``packed[d]`` (an ``ok`` one of :func:`walk` ``w``) into one part
    per system id among its frames, in numpy; the other datagrams stay whole. The result's
    buffer holds every entry in batch order (a vehicle's frames keep their order): the
    batch's own buffer where every part is a run of its datagram's frames (:func:`_runs`),
    else a new one."""
    runs = _runs(starts, ends, w, packed, buf)
    return runs if runs is not None else _demux_gather(buf, starts, ends, w, packed)


def _demux_gather(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, w: FrameWalk, packed: np.ndarray
) -> Demux:
    """:func:`demux` into a new buffer: each part's frames gathered."""
    whole = np.flatnonzero(~packed)
    fm = packed[w.dg]
    fdg, fsys, fst = w.dg[fm], w.sysid[fm], w.start[fm]
    flen = _HDR + 2 + w.plen[fm]
    key = fdg * 256 + fsys
    uniq, first, inv = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # parts by their first frame: batch order
    rank = np.empty(order.size, dtype=np.int64)
    rank[order] = np.arange(order.size)
    fpart = rank[inv.reshape(-1)]
    p_key = uniq[order]
    # segments: a whole datagram, or a frame of a part; sorted by entry, then offset
    e_parent = np.concatenate([whole, p_key // 256])
    e_sub = np.concatenate([np.full(whole.size, -1, dtype=np.int64), np.arange(order.size)])
    s_entry_parent = np.concatenate([whole, fdg])
    s_entry_sub = np.concatenate([np.full(whole.size, -1, dtype=np.int64), fpart])
    s_start = np.concatenate([starts[whole], fst])
    s_len = np.concatenate([(ends - starts)[whole], flen])
    s_order = np.lexsort((s_start, s_entry_sub, s_entry_parent))
    s_start, s_len = s_start[s_order], s_len[s_order]
    s_key = s_entry_parent[s_order] * (order.size + 1) + s_entry_sub[s_order] + 1
    e_order = np.lexsort((e_sub, e_parent))
    e_parent, e_sub = e_parent[e_order], e_sub[e_order]
    e_key = e_parent * (order.size + 1) + e_sub + 1
    # each segment's entry (segments of an entry are contiguous, entries in e_key order)
    s_ent = np.searchsorted(e_key, s_key)
    new_end = np.cumsum(s_len)
    new_start = new_end - s_len
    total = int(new_end[-1]) if new_end.size else 0
    gather = np.repeat(s_start - new_start, s_len) + np.arange(total)
    out = np.concatenate([buf[gather], np.zeros(_PAD, dtype=np.uint8)])
    n_e = e_key.size
    e_len = np.bincount(s_ent, weights=s_len, minlength=n_e).astype(np.int64)
    e_end = np.cumsum(e_len)
    part = e_sub >= 0
    at = np.maximum(e_sub, 0)  # a whole datagram's entry reads a dummy, then -1 / 0
    sysid = np.where(part, np.r_[p_key % 256, -1][at], -1)
    frames = np.where(part, np.r_[np.bincount(fpart, minlength=order.size), 0][at], 0)
    return Demux(out, e_end - e_len, e_end, e_parent, part, sysid, frames)
