"""The batched receive path's byte loops compiled with numba (optional).

:class:`gcs.service.rxbatch.BatchReceiver` takes these instead of the numpy passes when
the service's kernels are numba (:mod:`gcs.core.kernels`; the service picks numba from
:data:`gcs.core.kernels.SERVICE_MIN_VEHICLES` vehicles). Each gives what its numpy twin
gives, exactly (tests/test_rxjit.py compares them on random hostile batches):

* :func:`walk` is :func:`protocol.framebatch.walk` (one loop over each datagram's
  headers instead of pointer doubling: a batch's numpy passes cost ~20 µs each
  whatever the batch holds, and the service takes several small batches a step);
* :func:`demux` is :func:`protocol.framebatch.demux` where every system's frames in a
  packed datagram are one run (what ``vehicle_sim --pack`` sends; else it is that
  function);
* :func:`sort_frames` and :func:`count_frames` are the per-flush numpy passes of
  :meth:`gcs.service.rxbatch.BatchReceiver._flush` that sort datagrams into fast and
  per-frame, then count the fast ones' datagrams, bytes, messages, bad CRCs and unknown
  ids (the CRC of :func:`protocol.framebatch.crc_ok` as a loop through the tables of
  :func:`protocol.crc.mcrf4xx`, four bytes a step);
* :func:`gate_check` is :meth:`gcs.service.gatebatch.GateArray.check` (the plausibility
  gate's rules per sample in one loop);
* :func:`seq_count` is :meth:`gcs.service.seqloss.SeqLoss.count` (its frame-by-frame
  rule, :meth:`~gcs.service.seqloss.SeqLoss.count_one`, in a loop over the frames);
* :func:`payload_rows` is :func:`protocol.framebatch.payload_rows` (a copy loop instead
  of a gather of every payload byte and a mask);
* :func:`positions` is :meth:`gcs.service.rxbatch.BatchReceiver._positions`'s numpy
  lines (the samples placed, mapped into the common frame, gated and counted into the
  link table in one loop, not some 25 numpy calls a pass; tests/test_rxpositions.py);
* :func:`offsets_add` is :meth:`gcs.core.timesync.OffsetBank._add_finite` (a TIMESYNC
  round's in-line answers into the link table's estimators, a loop over each window
  instead of a dozen (k, window) passes).

Importing this module imports numba (:func:`gcs.service.rxbatch.compiled_kernels` loads it
where numba is there, and :func:`warm` compiles or loads the kernels before traffic).
``cache=True`` keeps the compiled code next to this file, as :mod:`gcs.core.kernels.jit`.
"""

from __future__ import annotations

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files
from gcs.core.timesync import OffsetBank
from gcs.service.gatebatch import KIND_INDEX, GateArray
from gcs.service.plausibility import GateBounds
from gcs.service.rxtable import LinkTable
from gcs.service.seqloss import RING, TOO_LATE, SeqLoss
from protocol import framebatch as fb
from protocol.codec import BatchEncoder
from protocol.crc import mcrf4xx
from protocol.messages import LocalPositionNed

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_STX_V2 = 0xFD
_HDR = 10
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.int64)
"""One byte through the CRC register from seed 0 (``crc' = crc >> 8 ^ T[(crc ^ b) & 0xFF]``)."""
_EMPTY = np.iinfo(np.int64).min
_LPN_DTYPE = BatchEncoder(LocalPositionNed).dtype


def _slice_tables(t0: np.ndarray) -> np.ndarray:
    """(4, 256) the CRC tables for four bytes a step (slicing by 4): row k is one byte
    followed by k zero bytes through the register from 0, so that four bytes b0..b3
    move it as ``x = crc ^ (b0 | b1 << 8)``, ``crc' = T3[x & 0xFF] ^ T2[x >> 8] ^
    T1[b2] ^ T0[b3]`` (the register is 16 bits: it touches the first two bytes only)."""
    out = np.empty((4, 256), dtype=np.int64)
    out[0] = t0
    for k in range(1, 4):
        out[k] = (out[k - 1] >> 8) ^ t0[out[k - 1] & 0xFF]
    return out


_SLICES = _slice_tables(_TABLE)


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
    head = np.empty((5, total), dtype=np.int64)  # plen, seq, sysid, compid, msgid
    j = 0
    for i in range(d):
        p = starts[i]
        for _ in range(count[i]):
            start[j] = p
            dg[j] = i
            for c in range(4):
                head[c, j] = buf[p + 1 + c + (c > 0) * 2]
            head[4, j] = buf[p + 7] | (np.int64(buf[p + 8]) << 8) | (np.int64(buf[p + 9]) << 16)
            j += 1
            p += _HDR + 2 + np.int64(buf[p + 1])
    return ok, start, dg, head


def walk(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, max_frames: int = 64):
    """:func:`protocol.framebatch.walk`, compiled (datagrams out of buffer order go to it)."""
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    if starts.size > 1 and bool((starts[1:] < ends[:-1]).any()):
        return fb.walk(buf, starts, ends, max_frames)
    ok, start, dg, h = _walk(buf, starts, ends, max_frames)
    return fb.FrameWalk(ok, start, dg, h[0], h[1], h[2], h[3], h[4])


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
def _sort_frames(ok, dg, sysid, msgid, compid, rows, sysids, slow_ids, lpn_id, autopilot):
    """(slow, other) per datagram: it goes per frame; a frame of another system is in it."""
    slow = ~ok
    other = np.zeros(ok.shape[0], dtype=np.bool_)
    for k in range(dg.shape[0]):  # pragma: no cover - compiled
        i = dg[k]
        if sysid[k] != sysids[rows[i]]:
            other[i] = True
            slow[i] = True
            continue
        m = msgid[k]
        for s in slow_ids:
            if m == s:
                slow[i] = True
        if m == lpn_id and compid[k] != autopilot:
            slow[i] = True
    return slow, other


def sort_frames(w, rows, sysids, slow_ids, lpn_id, autopilot):
    """What :meth:`gcs.service.rxbatch.BatchReceiver._flush` finds per datagram of walk
    ``w`` (vehicles ``rows``) in numpy: (slow, other) -- it goes per frame (not whole
    frames, a frame of another system, a message acted on one by one, a position from
    another component); it holds a frame of another system."""
    return _sort_frames(
        w.ok, w.dg, w.sysid, w.msgid, w.compid, rows, sysids, slow_ids, lpn_id, autopilot
    )


@numba.njit(**_JIT)
def _count_frames(
    buf,
    lens,
    slow,
    dg,
    start,
    plen,
    msgid,
    rows,
    low,
    high_ids,
    high,
    table,
    counters,
    cols,
    peer_seen,
    now,
):  # pragma: no cover - compiled
    c_dg, c_bytes, c_msg, c_bad, c_unk = cols[0], cols[1], cols[2], cols[3], cols[4]
    for i in range(slow.shape[0]):
        if not slow[i]:
            counters[rows[i], c_dg] += 1
            counters[rows[i], c_bytes] += lens[i]
    f = dg.shape[0]
    keep = np.zeros(f, dtype=np.bool_)
    good = np.zeros(f, dtype=np.bool_)
    for k in range(f):
        i = dg[k]
        if slow[i]:
            continue
        keep[k] = True
        r = rows[i]
        m = msgid[k]
        e = -1
        if m < low.shape[0]:
            e = low[m]
        elif high_ids.shape[0]:
            at = min(np.searchsorted(high_ids, m), high_ids.shape[0] - 1)
            if high_ids[at] == m:
                e = high[at]
        if e < 0:
            counters[r, c_unk] += 1
            continue
        s = start[k]
        end = s + _HDR + plen[k]
        crc = 0xFFFF
        j = s + 1
        while j + 4 <= end:  # four bytes a step (slicing by 4, _slice_tables)
            x = crc ^ (np.int64(buf[j]) | (np.int64(buf[j + 1]) << 8))
            crc = (
                table[3, x & 0xFF]
                ^ table[2, x >> 8]
                ^ table[1, np.int64(buf[j + 2])]
                ^ table[0, np.int64(buf[j + 3])]
            )
            j += 4
        while j < end:
            crc = (crc >> 8) ^ table[0, (crc ^ np.int64(buf[j])) & 0xFF]
            j += 1
        crc = (crc >> 8) ^ table[0, (crc ^ e) & 0xFF]
        if crc == (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
            good[k] = True
            counters[r, c_msg] += 1
            peer_seen[r] = now
        else:
            counters[r, c_bad] += 1
    return keep, good


def count_frames(buf, lens, slow, w, rows, counters, cols, peer_seen, now):
    """The fast datagrams' (not ``slow``) part of ``_flush`` in numpy: their datagrams,
    bytes, messages, bad CRCs and unknown ids counted into ``counters`` (columns
    ``cols`` in that order), ``peer_seen`` of a vehicle with a good frame set to ``now``.
    Returns per frame of ``w`` (keep: of a fast datagram; good: known id, right CRC)."""
    return _count_frames(
        buf,
        lens,
        slow,
        w.dg,
        w.start,
        w.plen,
        w.msgid,
        rows,
        fb.EXTRA_LOW,
        fb.EXTRA_HIGH_IDS,
        fb.EXTRA_HIGH,
        _SLICES,
        counters,
        cols,
        peer_seen,
        now,
    )


@numba.njit(**_JIT)
def _payload_bytes(buf, start, plen, size):  # pragma: no cover - compiled
    f = start.shape[0]
    out = np.zeros((f, size), dtype=np.uint8)
    for i in range(f):
        s = start[i] + _HDR
        for j in range(min(plen[i], size)):
            out[i, j] = buf[s + j]
    return out


def payload_rows(buf, start, plen, dtype: np.dtype) -> np.ndarray:
    """:func:`protocol.framebatch.payload_rows`, compiled: the payloads of frames
    ``start`` as a structured array of ``dtype``, short payloads zero-extended, extension
    bytes beyond ``dtype`` dropped."""
    raw = _payload_bytes(
        buf, np.asarray(start, dtype=np.int64), np.asarray(plen, dtype=np.int64), dtype.itemsize
    )
    return raw.view(dtype).reshape(-1)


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


@numba.njit(**_JIT)
def _reach(v_max, vz_max, pm, t0, s0, t, s):  # pragma: no cover - compiled
    dt = np.abs(t - t0)
    return (np.hypot(s[0] - s0[0], s[1] - s0[1]) <= v_max * dt + pm) and (
        np.abs(s[2] - s0[2]) <= vz_max * dt + pm
    )


@numba.njit(**_JIT)
def _gate(
    rows,
    t,
    s,
    now,
    v_max,
    vz_max,
    speed_margin,
    position_margin,
    future_s,
    past_s,
    max_range,
    reanchor_after,
    counts,
    accepted,
    reanchored,
    has_last,
    last_t,
    last_s,
    has_cand,
    cand_t,
    cand_s,
    chain,
    codes,
):  # pragma: no cover - compiled
    non_finite, rng, future, past, velocity, teleport = codes
    k = rows.shape[0]
    code = np.zeros(k, dtype=np.int64)
    for i in range(k):
        r = rows[i]
        ti = t[i]
        x, y, z, vx, vy, vz = s[i, 0], s[i, 1], s[i, 2], s[i, 3], s[i, 4], s[i, 5]
        finite = np.isfinite(ti)
        for j in range(6):
            finite = finite and np.isfinite(s[i, j])
        age = now - ti
        m = speed_margin[r]
        c = 0
        if not finite:
            c = non_finite
        elif np.sqrt(x * x + y * y + z * z) > max_range[r]:
            c = rng
        elif age < -future_s[r]:
            c = future
        elif age > past_s[r]:
            c = past
        elif np.hypot(vx, vy) > v_max[r] + m or np.abs(vz) > vz_max[r] + m:
            c = velocity
        pm = position_margin[r]
        if (
            c == 0
            and has_last[r]
            and not _reach(v_max[r], vz_max[r], pm, last_t[r], last_s[r], ti, s[i])
        ):
            near = has_cand[r] and _reach(v_max[r], vz_max[r], pm, cand_t[r], cand_s[r], ti, s[i])
            chain[r] = chain[r] + 1 if near else 1
            has_cand[r] = True
            cand_t[r] = ti
            cand_s[r, :] = s[i]
            if chain[r] < reanchor_after[r]:
                c = teleport
            else:
                reanchored[r] += 1
        if c == 0:
            chain[r] = 0
            has_cand[r] = False
            if not has_last[r] or ti > last_t[r]:
                has_last[r] = True
                last_t[r] = ti
                last_s[r, :] = s[i]
            accepted[r] += 1
        else:
            counts[r, c] += 1
        code[i] = c
    return code


_GATE_CODES = np.array(
    [KIND_INDEX[k] for k in ("non_finite", "range", "future", "past", "velocity", "teleport")]
)


def gate_check(g: GateArray, rows: np.ndarray, t: np.ndarray, s: np.ndarray, now: float):
    """:meth:`gcs.service.gatebatch.GateArray.check` on ``g``, compiled: one loop over the
    samples (of distinct rows) with the same rules in the same order and the same
    arithmetic (``hypot`` is the C library's in both)."""
    return _gate(
        np.asarray(rows, dtype=np.int64),
        np.asarray(t, dtype=np.float64),
        np.ascontiguousarray(s, dtype=np.float64),
        float(now),
        g.v_max,
        g.vz_max,
        g.speed_margin,
        g.position_margin,
        g.future_s,
        g.past_s,
        g.max_range,
        g.reanchor_after,
        g.counts,
        g.accepted,
        g.reanchored,
        g.has_last,
        g.last_t,
        g.last_s,
        g.has_cand,
        g.cand_t,
        g.cand_s,
        g.chain,
        _GATE_CODES,
    )


@numba.njit(**_JIT)
def offsets_add(
    rtt_a, off_a, head_a, count_a, est_a, jumps_a, margin_a, rows, rtt, offset
) -> None:  # pragma: no cover - compiled
    """:meth:`gcs.core.timesync.OffsetBank._add_finite` (``OffsetBank.arrays()`` then
    its arguments): per row, the window's least (rtt, offset) pair, the clock-jump
    restart, the ring append and the estimate's hysteresis, in one loop."""
    w = rtt_a.shape[1]
    for i in range(rows.size):
        r = rows[i]
        h = head_a[r]
        c = count_a[r]
        br = np.inf
        bo = np.inf
        for k in range(c):
            j = (h + k) % w
            a = rtt_a[r, j]
            o = off_a[r, j]
            if a < br or (a == br and o < bo):
                br = a
                bo = o
        x = rtt[i]
        y = offset[i]
        if c > 0 and abs(y - bo) > 0.5 * (x + br) + margin_a[r]:
            c = 0
            h = 0
            jumps_a[r] += 1
        better = c == 0 or x < br
        if c == w:
            j = h
            h = (h + 1) % w
        else:
            j = (h + c) % w
            c += 1
        rtt_a[r, j] = x
        off_a[r, j] = y
        head_a[r] = h
        count_a[r] = c
        if better:
            est_a[r] = y
            continue
        lo = -np.inf
        hi = np.inf
        br = np.inf
        bo = np.inf
        for k in range(c):
            j = (h + k) % w
            a = rtt_a[r, j]
            o = off_a[r, j]
            lo = max(lo, o - 0.5 * a)
            hi = min(hi, o + 0.5 * a)
            if a < br or (a == br and o < bo):
                br = a
                bo = o
        if lo <= hi:
            e = est_a[r]
            e = max(e, lo)
            e = min(e, hi)
            est_a[r] = e
        else:
            est_a[r] = bo


@numba.njit(**_JIT)
def _positions(
    rows,
    boot_ms,
    px,
    py,
    pz,
    pvx,
    pvy,
    pvz,
    now,
    home_enu,
    offset,
    resync_wanted,
    clock_run,
    clock_last_boot,
    clock_last_at,
    last_position_rx,
    last_good_t,
    samples,
    v_max,
    vz_max,
    speed_margin,
    position_margin,
    future_s,
    past_s,
    max_range,
    reanchor_after,
    counts,
    accepted,
    reanchored,
    has_last,
    last_t,
    last_s,
    has_cand,
    cand_t,
    cand_s,
    chain,
    codes,
    past,
    future,
):  # pragma: no cover - compiled
    k = rows.shape[0]
    pr = np.empty(k, dtype=np.int64)  # the placeable samples, in order
    pt = np.empty(k)
    ps = np.empty((k, 6))
    pb = np.empty(k, dtype=np.int64)
    m = 0
    for i in range(k):
        r = rows[i]
        off = offset[r]
        if not (np.isfinite(home_enu[r, 0]) and np.isfinite(off)):
            continue
        pr[m] = r
        pb[m] = boot_ms[i]
        pt[m] = np.float64(boot_ms[i]) * 1e-3 - off
        # NED (north, east, down) about the home -> ENU (east, north, up), the float32
        # fields widened exactly before each operation (as rxbatch's numpy lines)
        ps[m, 0] = home_enu[r, 0] + np.float64(py[i])
        ps[m, 1] = home_enu[r, 1] + np.float64(px[i])
        ps[m, 2] = home_enu[r, 2] - np.float64(pz[i])
        ps[m, 3] = np.float64(pvy[i])
        ps[m, 4] = np.float64(pvx[i])
        ps[m, 5] = -np.float64(pvz[i])
        m += 1
    pr, pt, ps, pb = pr[:m], pt[:m], ps[:m], pb[:m]
    code = _gate(
        pr,
        pt,
        ps,
        now,
        v_max,
        vz_max,
        speed_margin,
        position_margin,
        future_s,
        past_s,
        max_range,
        reanchor_after,
        counts,
        accepted,
        reanchored,
        has_last,
        last_t,
        last_s,
        has_cand,
        cand_t,
        cand_s,
        chain,
        codes,
    )
    n_ok = 0
    for i in range(m):
        if code[i] == 0:
            n_ok += 1
    ok_i = np.empty(n_ok, dtype=np.int64)
    bad_i = np.empty(m - n_ok, dtype=np.int64)
    a, b = 0, 0
    for i in range(m):
        r = pr[i]
        c = code[i]
        if c == 0:
            ok_i[a] = i
            a += 1
            resync_wanted[r] = False
            clock_run[r] = 0
            clock_last_boot[r] = np.nan
            clock_last_at[r] = np.nan
            last_position_rx[r] = now
            g = last_good_t[r]
            last_good_t[r] = g if (g >= pt[i] or np.isnan(g)) else pt[i]  # np.maximum
            samples[r] += 1
            continue
        bad_i[b] = i
        b += 1
        if c in (past, future):  # a clock that disagrees: check it at once
            resync_wanted[r] = True
            clock_run[r] += 1
            clock_last_boot[r] = np.float64(pb[i]) * 1e-3
            clock_last_at[r] = now
    return pr[ok_i], pt[ok_i], ps[ok_i], pr[bad_i], code[bad_i], pb[bad_i], pt[bad_i]


def positions(tab, rows: np.ndarray, rec: np.ndarray, now: float, past: int, future: int):
    """:meth:`gcs.service.rxbatch.BatchReceiver._positions` up to its warnings and its
    ``on_samples`` call, in one loop: LOCAL_POSITION_NED payloads ``rec`` of the distinct
    vehicles ``rows`` not yet placeable dropped, the rest mapped into the common frame,
    judged by the gate (:func:`gate_check`'s loop) and counted into the link table
    ``tab`` (:class:`gcs.service.rxtable.LinkTable`). Returns (rows, t, states) of the
    accepted samples and (rows, codes, time_boot_ms, t) of the refused ones, each in the
    order of ``rows``."""
    g = tab.gate
    return _positions(
        np.asarray(rows, dtype=np.int64),
        rec["time_boot_ms"],
        rec["x"],
        rec["y"],
        rec["z"],
        rec["vx"],
        rec["vy"],
        rec["vz"],
        float(now),
        tab.home_enu,
        tab.offset,
        tab.resync_wanted,
        tab.clock_run,
        tab.clock_last_boot,
        tab.clock_last_at,
        tab.last_position_rx,
        tab.last_good_t,
        tab.samples,
        g.v_max,
        g.vz_max,
        g.speed_margin,
        g.position_margin,
        g.future_s,
        g.past_s,
        g.max_range,
        g.reanchor_after,
        g.counts,
        g.accepted,
        g.reanchored,
        g.has_last,
        g.last_t,
        g.last_s,
        g.has_cand,
        g.cand_t,
        g.cand_s,
        g.chain,
        _GATE_CODES,
        past,
        future,
    )


def warm() -> None:
    """Compile (or load from the cache) every kernel now, on a frame of each kind, in
    every signature a flight calls: the buffer of a batch read-only (the received bytes)
    or writable (a packed datagram's parts moved, :func:`protocol.framebatch.demux`), a
    batch's positions one (contiguous fields) or several (strided ones)
    (tests/test_warm_before_open.py)."""
    raw = bytes([0xFD, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0]) + bytes(300)
    for f in (np.frombuffer(raw, np.uint8), np.frombuffer(bytearray(raw), np.uint8)):
        _warm(f)


def _warm(f: np.ndarray) -> None:
    w = walk(f, np.array([0]), np.array([12]))
    demux(f, np.array([0]), np.array([12]), w, np.array([True]))
    seq_count(SeqLoss(1), np.array([0, 0]), np.array([1, 2]))
    payload_rows(f, w.start, w.plen, np.dtype([("a", "<u4"), ("b", "u1")]))
    rows = np.zeros(1, dtype=np.int64)
    bank = OffsetBank(1)
    offsets_add(*bank.arrays(), rows, np.zeros(1), np.zeros(1))
    gate_check(GateArray([GateBounds(10.0, 3.0)]), rows, np.zeros(1), np.zeros((1, 6)), 0.0)
    slow, _ = sort_frames(w, rows, np.ones(1, dtype=np.int64), np.array([1]), 32, 1)
    count_frames(
        f,
        np.array([12]),
        slow,
        w,
        rows,
        np.zeros((1, 5), dtype=np.int64),
        np.arange(5),
        np.zeros(1),
        0.0,
    )
    for k in (1, 2):
        tab = LinkTable([GateBounds(10.0, 3.0)] * k)
        tab.home_enu[:] = 0.0
        tab.offset[:] = 0.0
        lpn = payload_rows(f, np.repeat(w.start, k), np.repeat(w.plen, k), _LPN_DTYPE)
        positions(tab, np.arange(k), lpn, 0.0, 1, 2)
