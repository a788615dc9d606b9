"""A SITL fleet's byte work compiled with numba (optional), each function exactly its
numpy twin (``tests/test_encodejit.py`` compares them on random batches, spoilt ones
included; ``tests/test_sitl_step_bytes.py`` pins a fleet's bytes with both):

* :func:`frames_by_sender`: frames of several message types for many senders, joined into
  one datagram per sender, in one loop: what :meth:`protocol.codec.BatchEncoder.encode`
  (unsigned) of each batch followed by :func:`protocol.codec.concat_rows` of them gives,
  each sender's sequence numbers advanced as encoding the batches one after the other
  does. The payloads themselves (field values cast into the wire layout) are still laid
  out by numpy (:meth:`BatchEncoder.payloads`), so no float is computed here: only bytes
  are moved and checksummed;
* :func:`frame_rows`: :meth:`protocol.codec.BatchEncoder.encode`'s frames (the formation
  service's setpoints: a ``BatchEncoder`` whose ``jit`` is this module), the same
  (n, W) buffer and lengths in one loop instead of ~15 numpy calls;
* :func:`pack_spans`: :func:`vehicle_sim.server.pack_spans` (a link's datagrams packed);
* :func:`pack_groups`: :func:`gcs.service.fleet_links.pack_plan` (the service's
  setpoints packed per address group: the frames copied once, no gathers or masks);
* on the batched receive path, :func:`uniform_walk` (the server's walk of packed
  setpoints), :func:`crc_ok` (:func:`protocol.framebatch.crc_ok` for frames of one
  message) and :func:`payload_rows` (:func:`protocol.framebatch.payload_rows`).

Why: a SITL fleet step encodes a few streams for every vehicle, and the numpy passes
(truncation, header, CRC by gathers, the join by masks) cost ~20 numpy calls a stream
and most of a 1000-vehicle step; the receive path's passes are a fixed cost per batch
(docs/benchmarks.md, "Fleet step at 1000 vehicles (session 14)").

Importing this module imports numba; ``cache=True`` keeps the compiled code next to this
file, as :mod:`gcs.service.rxjit`.
"""

from __future__ import annotations

import itertools

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files
from protocol import framebatch as fb
from protocol.crc import mcrf4xx

__all__ = [
    "crc_ok",
    "frame_rows",
    "frames_by_sender",
    "pack_groups",
    "pack_spans",
    "payload_rows",
    "uniform_walk",
    "warm",
]

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.int64)
"""One byte through the CRC register from seed 0 (``crc' = crc >> 8 ^ T[(crc ^ b) & 0xFF]``)."""


@numba.njit(**_JIT)
def _checksums(out, at, plen, extra, table):  # pragma: no cover - compiled
    """Each frame's CRC (bytes 1 .. header + payload, then its CRC_EXTRA) written after it:
    four frames at a time through their common length (four independent registers keep
    the CPU busy where one waits on each table lookup), then each one's rest."""
    nf = at.shape[0]
    f = 0
    while f + 4 <= nf:
        q0, q1, q2, q3 = at[f], at[f + 1], at[f + 2], at[f + 3]
        n0, n1, n2, n3 = 10 + plen[f], 10 + plen[f + 1], 10 + plen[f + 2], 10 + plen[f + 3]
        common = min(n0, n1, n2, n3)
        c0 = c1 = c2 = c3 = 0xFFFF
        for i in range(1, common):
            c0 = (c0 >> 8) ^ table[(c0 ^ out[q0 + i]) & 0xFF]
            c1 = (c1 >> 8) ^ table[(c1 ^ out[q1 + i]) & 0xFF]
            c2 = (c2 >> 8) ^ table[(c2 ^ out[q2 + i]) & 0xFF]
            c3 = (c3 >> 8) ^ table[(c3 ^ out[q3 + i]) & 0xFF]
        for j, c_common in enumerate((c0, c1, c2, c3)):
            c = c_common
            q, e = at[f + j], 10 + plen[f + j]
            for i in range(common, e):
                c = (c >> 8) ^ table[(c ^ out[q + i]) & 0xFF]
            c = (c >> 8) ^ table[(c ^ extra[f + j]) & 0xFF]
            out[q + e] = c & 0xFF
            out[q + e + 1] = c >> 8
        f += 4
    for g in range(f, nf):
        q, e = at[g], 10 + plen[g]
        c = 0xFFFF
        for i in range(1, e):
            c = (c >> 8) ^ table[(c ^ out[q + i]) & 0xFF]
        c = (c >> 8) ^ table[(c ^ extra[g]) & 0xFF]
        out[q + e] = c & 0xFF
        out[q + e + 1] = c >> 8


@numba.njit(**_JIT)
def _join(  # pragma: no cover - compiled
    n, vehicle, first, pay, pay_first, size, msgid, extra, seq, sysid, compid, table
):
    nf = vehicle.shape[0]
    plen = np.empty(nf, dtype=np.int64)
    nbytes = np.zeros(n, dtype=np.int64)
    for s in range(first.shape[0] - 1):
        w = size[s]
        for f in range(first[s], first[s + 1]):
            p0 = pay_first[s] + (f - first[s]) * w
            m = w
            while m > 1 and pay[p0 + m - 1] == 0:  # MAVLink 2 truncation, one byte kept
                m -= 1
            plen[f] = m
            nbytes[vehicle[f]] += 12 + m
    senders = np.flatnonzero(nbytes)
    offsets = np.zeros(senders.shape[0] + 1, dtype=np.int64)
    at = np.empty(n, dtype=np.int64)
    for j in range(senders.shape[0]):
        at[senders[j]] = offsets[j]
        offsets[j + 1] = offsets[j] + nbytes[senders[j]]
    out = np.empty(offsets[-1], dtype=np.uint8)
    at_frame = np.empty(nf, dtype=np.int64)
    ex = np.empty(nf, dtype=np.int64)
    for s in range(first.shape[0] - 1):
        w = size[s]
        mid = msgid[s]
        for f in range(first[s], first[s + 1]):
            k = vehicle[f]
            q = at[k]
            m = plen[f]
            out[q] = 0xFD
            out[q + 1] = m
            out[q + 2] = 0
            out[q + 3] = 0
            out[q + 4] = seq[k]
            seq[k] = (seq[k] + 1) & 0xFF
            out[q + 5] = sysid[k] & 0xFF
            out[q + 6] = compid
            out[q + 7] = mid & 0xFF
            out[q + 8] = (mid >> 8) & 0xFF
            out[q + 9] = (mid >> 16) & 0xFF
            p0 = pay_first[s] + (f - first[s]) * w
            for i in range(m):
                out[q + 10 + i] = pay[p0 + i]
            at_frame[f] = q
            ex[f] = extra[s]
            at[k] = q + 12 + m
    _checksums(out, at_frame, plen, ex, table)
    return senders, out, offsets


def frames_by_sender(
    n: int,
    batches: list[tuple[np.ndarray, np.ndarray, int, int]],
    seq: np.ndarray,
    sysid: np.ndarray,
    component: int,
) -> tuple[np.ndarray, bytes, np.ndarray]:
    """Unsigned MAVLink 2 frames of several batches joined per sender.

    Args:
        n: number of senders.
        batches: ``(rows, payload, msgid, crc_extra)`` per message type, in order:
            ``payload`` (m, size) uint8 wire-order payloads of senders ``rows`` (m,)
            (distinct within a batch), as :meth:`protocol.codec.BatchEncoder.payloads`.
        seq: (n,) uint8 each sender's next sequence number; advanced per frame.
        sysid: (n,) integer system ids; ``component`` the component id of every frame.

    Returns:
        ``(senders, data, offsets)`` as :func:`protocol.codec.concat_rows`: the senders
        that have a frame, in increasing order, and sender ``senders[j]``'s frames (in the
        order of ``batches``) at ``data[offsets[j]:offsets[j + 1]]``.
    """
    if not batches:
        return np.zeros(0, dtype=np.int64), b"", np.zeros(1, dtype=np.int64)
    counts = [len(r) for r, _, _, _ in batches]
    first = np.zeros(len(batches) + 1, dtype=np.int64)
    first[1:] = np.cumsum(counts)
    size = np.array([p.shape[1] for _, p, _, _ in batches], dtype=np.int64)
    pay_first = np.zeros(len(batches), dtype=np.int64)
    pay_first[1:] = np.cumsum(size * counts)[:-1]
    vehicle = np.concatenate([np.asarray(r, dtype=np.int64) for r, _, _, _ in batches])
    pay = np.concatenate([p.reshape(-1) for _, p, _, _ in batches])
    msgid = np.array([m for _, _, m, _ in batches], dtype=np.int64)
    extra = np.array([e for _, _, _, e in batches], dtype=np.int64)
    senders, out, offsets = _join(
        n, vehicle, first, pay, pay_first, size, msgid, extra, seq, sysid, component, _TABLE
    )
    return senders, out.tobytes(), offsets


@numba.njit(**_JIT)
def _frame_rows(payload, hdr, msgid, extra, table, buf, length):  # pragma: no cover - compiled
    n, size = payload.shape
    for f in range(n):
        m = size
        while m > 1 and payload[f, m - 1] == 0:  # MAVLink 2 truncation, one byte kept
            m -= 1
        buf[f, 0] = 0xFD
        buf[f, 1] = m
        buf[f, 4] = hdr[f, 0]
        buf[f, 5] = hdr[f, 1]
        buf[f, 6] = hdr[f, 2]
        buf[f, 7] = msgid & 0xFF
        buf[f, 8] = (msgid >> 8) & 0xFF
        buf[f, 9] = (msgid >> 16) & 0xFF
        for i in range(size):
            buf[f, 10 + i] = payload[f, i]
    # the checksums four frames at a time (four independent registers: see _checksums)
    f = 0
    while f + 4 <= n:
        e0, e1, e2, e3 = 10 + buf[f, 1], 10 + buf[f + 1, 1], 10 + buf[f + 2, 1], 10 + buf[f + 3, 1]
        common = min(e0, e1, e2, e3)
        c0 = c1 = c2 = c3 = 0xFFFF
        for i in range(1, common):
            c0 = (c0 >> 8) ^ table[(c0 ^ buf[f, i]) & 0xFF]
            c1 = (c1 >> 8) ^ table[(c1 ^ buf[f + 1, i]) & 0xFF]
            c2 = (c2 >> 8) ^ table[(c2 ^ buf[f + 2, i]) & 0xFF]
            c3 = (c3 >> 8) ^ table[(c3 ^ buf[f + 3, i]) & 0xFF]
        for j, c_common in enumerate((c0, c1, c2, c3)):
            _crc_tail(buf, f + j, common, c_common, extra, table, length)
        f += 4
    for g in range(f, n):
        _crc_tail(buf, g, 1, 0xFFFF, extra, table, length)


@numba.njit(**_JIT)
def _crc_tail(buf, f, i0, c, extra, table, length):  # pragma: no cover - compiled
    """Frame f's checksum from byte i0 on (register ``c`` so far), then CRC_EXTRA, written
    after the payload; its length."""
    e = 10 + buf[f, 1]
    for i in range(i0, e):
        c = (c >> 8) ^ table[(c ^ buf[f, i]) & 0xFF]
    c = (c >> 8) ^ table[(c ^ extra) & 0xFF]
    buf[f, e] = c & 0xFF
    buf[f, e + 1] = c >> 8
    length[f] = e + 2


def frame_rows(payload: np.ndarray, hdr: np.ndarray, msgid: int, extra: int, width: int):
    """The unsigned MAVLink 2 frames of :meth:`protocol.codec.BatchEncoder.encode`, in one
    loop: ``payload`` (n, size) uint8 (:meth:`~protocol.codec.BatchEncoder.payloads`),
    ``hdr`` (n, 3) uint8 sequence number, system and component id per frame, ``width``
    the encoder's row width. Returns ``(buf, length)``: (n, width) uint8 frames, zero
    past each frame's end, and (n,) int64 frame lengths, the encoder's numpy bytes."""
    n = payload.shape[0]
    buf = np.zeros((n, width), dtype=np.uint8)
    length = np.empty(n, dtype=np.int64)
    _frame_rows(
        np.ascontiguousarray(payload), np.ascontiguousarray(hdr), msgid, extra, _TABLE, buf, length
    )
    return buf, length


@numba.njit(**_JIT)
def _crc_ok(buf, start, plen, extra, table):  # pragma: no cover - compiled
    m = start.shape[0]
    ok = np.empty(m, dtype=np.bool_)
    for j in range(m):
        p = start[j]
        end = p + 10 + plen[j]
        crc = 0xFFFF
        for i in range(p + 1, end):
            crc = (crc >> 8) ^ table[(crc ^ buf[i]) & 0xFF]
        crc = (crc >> 8) ^ table[(crc ^ extra) & 0xFF]
        ok[j] = crc == (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8))
    return ok


def crc_ok(buf: np.ndarray, start: np.ndarray, plen: np.ndarray, extra: int) -> np.ndarray:
    """(m,) the MAVLink 2 frames at ``buf[start[i]:]`` (payload length ``plen[i]``, all
    of one message, whose CRC_EXTRA is ``extra``) carry the right checksum: what
    :func:`protocol.framebatch.crc_ok` says of them, in one loop."""
    return _crc_ok(
        buf, np.asarray(start, dtype=np.int64), np.asarray(plen, dtype=np.int64), extra, _TABLE
    )


@numba.njit(**_JIT)
def _payload_rows(buf, start, plen, size):  # pragma: no cover - compiled
    m = start.shape[0]
    out = np.zeros((m, size), dtype=np.uint8)
    for j in range(m):
        p = start[j] + 10
        for i in range(min(plen[j], size)):
            out[j, i] = buf[p + i]
    return out


def payload_rows(
    buf: np.ndarray, start: np.ndarray, plen: np.ndarray, dtype: np.dtype
) -> np.ndarray:
    """:func:`protocol.framebatch.payload_rows` in one loop: the payloads of the MAVLink 2
    frames at ``buf[start[i]:]`` as a structured array of ``dtype``, short payloads
    zero-extended, bytes beyond ``dtype`` dropped."""
    raw = _payload_rows(
        buf, np.asarray(start, dtype=np.int64), np.asarray(plen, dtype=np.int64), dtype.itemsize
    )
    return raw.view(dtype).reshape(-1)


@numba.njit(**_JIT)
def _pack_cuts(off, limit):  # pragma: no cover - compiled
    last = off.shape[0] - 1
    cuts = np.empty(last + 1, dtype=np.int64)
    cuts[0] = 0
    c = 0
    i = 0
    while i < last:
        j = i + 1  # one datagram alone when it is longer than the limit
        while j < last and off[j + 1] <= off[i] + limit:
            j += 1
        c += 1
        cuts[c] = j
        i = j
    return cuts[: c + 1]


def pack_spans(offsets: np.ndarray, limit: int) -> list[tuple[int, int]]:
    """:func:`vehicle_sim.server.pack_spans` (greedy: each packed datagram as many whole
    datagrams as fit ``limit`` bytes) in one loop: (start, end) byte ranges."""
    off = np.asarray(offsets, dtype=np.int64)
    if off.shape[0] < 2:
        return []
    ends = off[_pack_cuts(off, limit)].tolist()
    return list(itertools.pairwise(ends))


@numba.njit(**_JIT)
def _pack_groups(data, length, key, limit):  # pragma: no cover - compiled
    m = key.shape[0]
    g_n = 0
    for j in range(m):
        g_n = max(g_n, key[j] + 1)
    size = np.zeros(g_n, dtype=np.int64)
    cuts = np.zeros(g_n, dtype=np.int64)
    block = np.full(g_n, -1, dtype=np.int64)
    for j in range(m):  # each group's bytes and datagrams, its frames in frame order
        g = key[j]
        if g < 0:
            continue
        b = size[g] // limit
        if b != block[g]:
            block[g] = b
            cuts[g] += 1
        size[g] += length[j]
    base = np.zeros(g_n + 1, dtype=np.int64)
    first = np.zeros(g_n + 1, dtype=np.int64)
    for g in range(g_n):
        base[g + 1] = base[g] + size[g]
        first[g + 1] = first[g] + cuts[g]
    total, d = base[g_n], first[g_n]
    buf = np.empty(total, dtype=np.uint8)
    starts = np.empty(d, dtype=np.int64)
    group = np.empty(d, dtype=np.int64)
    fill = base[:g_n].copy()
    slot = first[:g_n].copy()
    block[:] = -1
    for j in range(m):
        g = key[j]
        if g < 0:
            continue
        at = fill[g]
        b = (at - base[g]) // limit
        if b != block[g]:
            block[g] = b
            starts[slot[g]] = at
            group[slot[g]] = g
            slot[g] += 1
        n = length[j]
        buf[at : at + n] = data[j, :n]
        fill[g] = at + n
    ends = np.empty(d, dtype=np.int64)
    for k in range(d - 1):
        ends[k] = starts[k + 1]
    if d:
        ends[d - 1] = total
    return buf, starts, ends, group


def pack_groups(data: np.ndarray, length: np.ndarray, key: np.ndarray, limit: int) -> tuple:
    """:func:`gcs.service.fleet_links.pack_plan` in one loop: the frames of ``data``
    (m, W) uint8 (lengths ``length`` (m,)) with a group ``key`` (m,) (-1: none) back to
    back, the groups in ascending key order, each group's frames in frame order; a
    datagram starts at each frame that begins past a multiple of ``limit`` bytes counted
    from its group's first byte. Returns (bytes, datagram starts, ends, groups) as lists."""
    buf, starts, ends, group = _pack_groups(
        np.ascontiguousarray(data),
        np.asarray(length, dtype=np.int64),
        np.asarray(key, dtype=np.int64),
        int(limit),
    )
    return buf.tobytes(), starts.tolist(), ends.tolist(), group.tolist()


@numba.njit(**_JIT)
def _uniform_walk(buf, starts, ends):  # pragma: no cover - compiled
    d = starts.shape[0]
    size = 12 + np.int64(buf[starts[0] + 1])
    total = 0
    for i in range(d):
        n = ends[i] - starts[i]
        if n <= 0 or n % size:
            return np.zeros((6, 0), dtype=np.int64), False
        total += n // size
    out = np.empty((6, total), dtype=np.int64)  # start, dg, seq, sysid, compid, msgid
    f = 0
    for i in range(d):
        for p in range(starts[i], ends[i], size):
            if buf[p] != 0xFD or buf[p + 1] != size - 12 or buf[p + 2] != 0:
                return out[:, :0], False
            out[0, f] = p
            out[1, f] = i
            out[2, f] = buf[p + 4]
            out[3, f] = buf[p + 5]
            out[4, f] = buf[p + 6]
            out[5, f] = (
                np.int64(buf[p + 7]) | (np.int64(buf[p + 8]) << 8) | (np.int64(buf[p + 9]) << 16)
            )
            f += 1
    return out, True


def uniform_walk(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> fb.FrameWalk | None:
    """:func:`vehicle_sim.server._uniform_walk` in one loop: the walk of a batch whose
    datagrams are all whole unsigned MAVLink 2 frames of the first frame's length (a
    service's packed setpoints), else None."""
    out, ok = _uniform_walk(buf, starts, ends)
    if not ok:
        return None
    size = 12 + int(buf[int(starts[0]) + 1])
    return fb.FrameWalk(
        np.ones(starts.shape[0], dtype=bool),
        out[0],
        out[1],
        np.full(out.shape[1], size - 12, dtype=np.int64),
        out[2],
        out[3],
        out[4],
        out[5],
    )


def warm() -> None:
    """Compile (or load from numba's cache) the kernels for the arguments the fleet passes."""
    seq = np.zeros(2, dtype=np.uint8)
    frame_rows(np.ones((5, 3), dtype=np.uint8), np.ones((5, 3), dtype=np.uint8), 84, 143, 15)
    frames_by_sender(
        2, [(np.array([1]), np.ones((1, 3), dtype=np.uint8), 0, 50)], seq, np.ones(2, np.int64), 1
    )
    # the receive path's buffer is read-only (protocol.framebatch.pack: np.frombuffer),
    # which numba compiles for apart
    buf, one = np.frombuffer(bytes(16), dtype=np.uint8), np.ones(1, np.int64)
    crc_ok(buf, np.zeros(1, np.int64), one, 0)
    payload_rows(buf, np.zeros(1, np.int64), one, np.dtype([("a", "<u2")]))
    pack_spans(np.arange(3, dtype=np.int64), 2)
    pack_groups(np.ones((2, 3), dtype=np.uint8), np.ones(2, np.int64), np.zeros(2, np.int64), 2)
    uniform_walk(buf, np.zeros(1, np.int64), np.ones(1, np.int64))
