"""The batched receive path's byte loops compiled with numba (optional).

:class:`gcs.service.rxbatch.BatchReceiver` takes these instead of the numpy passes when
the service's kernels are numba (:mod:`gcs.core.kernels`; the service picks numba from
:data:`gcs.core.kernels.SERVICE_MIN_VEHICLES` vehicles). Each gives what its numpy twin
gives, exactly (tests/test_rxjit.py compares them on random hostile batches):

* :func:`walk` is :func:`protocol.framebatch.walk` (one loop over each datagram's
  headers instead of pointer doubling: a batch's numpy passes cost ~20 µs each
  whatever the batch holds, and the service takes several small batches a step);
* :func:`crc_ok` is :func:`protocol.framebatch.crc_ok` (a byte loop through the table of
  :func:`protocol.crc.mcrf4xx`);
* :func:`demux` is :func:`protocol.framebatch.demux` where every system's frames in a
  packed datagram are one run (what ``vehicle_sim --pack`` sends; else it is that
  function);
* :func:`seq_count` is :meth:`gcs.service.seqloss.SeqLoss.count` (its frame-by-frame
  rule, :meth:`~gcs.service.seqloss.SeqLoss.count_one`, in a loop over the frames).

Importing this module imports numba (:func:`gcs.service.rxbatch.compiled_kernels` loads it
where numba is there, and :func:`warm` compiles or loads the kernels before traffic).
``cache=True`` keeps the compiled code next to this file, as :mod:`gcs.core.kernels.jit`.
"""

from __future__ import annotations

import numba
import numpy as np

from gcs.service.seqloss import RING, TOO_LATE, SeqLoss
from protocol import framebatch as fb
from protocol.crc import mcrf4xx

_JIT = {"cache": True, "nogil": True}
_STX_V2 = 0xFD
_HDR = 10
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.int64)
"""One byte through the CRC register from seed 0 (``crc' = crc >> 8 ^ T[(crc ^ b) & 0xFF]``)."""
_EMPTY = np.iinfo(np.int64).min


@numba.njit(**_JIT)
def _walk(buf, starts, ends, max_frames):  # pragma: no cover - compiled
    d = starts.shape[0]
    ok = np.zeros(d, dtype=np.bool_)
    count = np.zeros(d, dtype=np.int64)
    total = 0
    for i in range(d):
        p, e = starts[i], ends[i]
        if p >= e:
            continue
        k = 0
        good = True
        while p < e:
            if buf[p] != _STX_V2 or buf[p + 2] != 0:
                good = False
                break
            nxt = p + _HDR + 2 + np.int64(buf[p + 1])
            k += 1
            if nxt > e or k > max_frames:
                good = False
                break
            p = nxt
        if good:
            ok[i] = True
            count[i] = k
            total += k
    start = np.empty(total, dtype=np.int64)
    dg = np.empty(total, dtype=np.int64)
    j = 0
    for i in range(d):
        p = starts[i]
        for _ in range(count[i]):
            start[j] = p
            dg[j] = i
            j += 1
            p += _HDR + 2 + np.int64(buf[p + 1])
    return ok, start, dg


def walk(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, max_frames: int = 64):
    """:func:`protocol.framebatch.walk`, compiled (datagrams out of buffer order go to it)."""
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    if starts.size > 1 and bool((starts[1:] < ends[:-1]).any()):
        return fb.walk(buf, starts, ends, max_frames)
    ok, start, dg = _walk(buf, starts, ends, max_frames)
    return fb.frame_walk(buf, ok, start, dg)


@numba.njit(**_JIT)
def _runs(starts, ends, ok, packed, fdg, fsys):  # pragma: no cover - compiled
    d, f = starts.shape[0], fdg.shape[0]
    e_parent = np.empty(d + f, dtype=np.int64)
    e_first = np.empty(d + f, dtype=np.int64)  # a part's first frame (-1: taken whole)
    e_frames = np.zeros(d + f, dtype=np.int64)
    f_e = np.empty(f, dtype=np.int64)
    seen = np.full(256, -1, dtype=np.int64)  # the datagram a system's last run was in
    e, j = 0, 0
    for i in range(d):
        if not packed[i]:
            e_parent[e] = i
            e_first[e] = -1
            while j < f and fdg[j] == i:
                f_e[j] = e
                j += 1
            e += 1
            continue
        prev = -1
        while j < f and fdg[j] == i:
            s = fsys[j]
            if s != prev:
                if seen[s] == i:
                    return False, e_parent[:0], e_first[:0], e_frames[:0], f_e
                seen[s] = i
                prev = s
                e_parent[e] = i
                e_first[e] = j
                e += 1
            e_frames[e - 1] += 1
            f_e[j] = e - 1
            j += 1
    return True, e_parent[:e], e_first[:e], e_frames[:e], f_e


def demux(buf, starts, ends, w, packed):
    """:func:`protocol.framebatch.demux`, its usual case (each system's frames a run of
    its datagram: no bytes moved) compiled."""
    good, parent, first, frames, f_e = _runs(
        np.asarray(starts, dtype=np.int64),
        np.asarray(ends, dtype=np.int64),
        w.ok,
        packed,
        w.dg,
        w.sysid,
    )
    if not good:
        return fb.demux(buf, starts, ends, w, packed)
    part = first >= 0
    at = np.maximum(first, 0)
    last = at + frames - 1
    e_start = np.where(part, w.start[at] if w.start.size else 0, starts[parent])
    e_end = np.where(
        part, (w.start[last] + (_HDR + 2) + w.plen[last]) if w.start.size else 0, ends[parent]
    )
    sysid = np.where(part, w.sysid[at] if w.start.size else 0, -1)
    e_ok = part | w.ok[parent]
    ew = fb.FrameWalk(e_ok, w.start, f_e, w.plen, w.seq, w.sysid, w.compid, w.msgid)
    return fb.Demux(buf, e_start, e_end, parent, part, sysid, frames, ew)


@numba.njit(**_JIT)
def _crc_ok(buf, start, plen, extra, table):  # pragma: no cover - compiled
    f = start.shape[0]
    out = np.empty(f, dtype=np.bool_)
    for k in range(f):
        s = start[k]
        end = s + _HDR + plen[k]
        crc = 0xFFFF
        for i in range(s + 1, end):
            crc = (crc >> 8) ^ table[(crc ^ np.int64(buf[i])) & 0xFF]
        crc = (crc >> 8) ^ table[(crc ^ extra[k]) & 0xFF]
        wire = np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)
        out[k] = crc == wire
    return out


def crc_ok(buf: np.ndarray, start: np.ndarray, plen: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """:func:`protocol.framebatch.crc_ok`, compiled."""
    return _crc_ok(
        buf,
        np.asarray(start, dtype=np.int64),
        np.asarray(plen, dtype=np.int64),
        np.asarray(extra, dtype=np.int64),
        _TABLE,
    )


@numba.njit(**_JIT)
def _seq_count(rows, seq, has, newest, first, unique, ring, empty):  # pragma: no cover
    for k in range(rows.shape[0]):
        r, s = rows[k], seq[k]
        if not has[r]:
            has[r] = True
            newest[r] = s
            first[r] = s
            unique[r] = 1
            ring[r, :] = empty
            ring[r, s % RING] = s
            continue
        top = newest[r]
        ext = top + ((s - top + 128) & 0xFF) - 128
        slot = ext % RING
        if ext < top - TOO_LATE or ring[r, slot] == ext:
            continue
        unique[r] += 1
        newest[r] = max(top, ext)
        ring[r, slot] = ext


def seq_count(sq: SeqLoss, rows: np.ndarray, seq: np.ndarray) -> None:
    """:meth:`gcs.service.seqloss.SeqLoss.count` on ``sq``, compiled."""
    _seq_count(
        np.asarray(rows, dtype=np.int64),
        np.asarray(seq, dtype=np.int64),
        sq.has,
        sq.newest,
        sq.first,
        sq.unique,
        sq.ring,
        _EMPTY,
    )


def warm() -> None:
    """Compile (or load from the cache) every kernel now, on a frame of each kind."""
    f = np.frombuffer(bytes([0xFD, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0]) + bytes(300), np.uint8)
    w = walk(f, np.array([0]), np.array([12]))
    demux(f, np.array([0]), np.array([12]), w, np.array([True]))
    crc_ok(f, w.start, w.plen, np.zeros(w.start.size, dtype=np.int64))
    seq_count(SeqLoss(1), np.array([0, 0]), np.array([1, 2]))
