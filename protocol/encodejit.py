"""The batch encoder's byte work compiled with numba (optional): frames of several message
types for many senders, joined into one datagram per sender, in one loop.

:func:`frames_by_sender` gives exactly what :meth:`protocol.codec.BatchEncoder.encode`
(unsigned) of each batch followed by :func:`protocol.codec.concat_rows` of them gives,
with each sender's sequence numbers advanced as encoding the batches one after the other
does (``tests/test_sitl_step_bytes.py`` pins the bytes with both; tests/test_encodejit.py
compares them on random batches). The payloads themselves (field values cast into the
wire layout) are still laid out by numpy (:meth:`BatchEncoder.payloads`), so no float is
computed here: only bytes are moved and checksummed.

Why: a SITL fleet step encodes a few streams for every vehicle, and the numpy passes
(truncation, header, CRC by gathers, the join by masks) cost ~20 numpy calls a stream
and most of a 1000-vehicle step (docs/benchmarks.md, session 14).

Importing this module imports numba; ``cache=True`` keeps the compiled code next to this
file, as :mod:`gcs.service.rxjit`.
"""

from __future__ import annotations

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files
from protocol.crc import mcrf4xx

__all__ = ["crc_ok", "frames_by_sender", "warm"]

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.int64)
"""One byte through the CRC register from seed 0 (``crc' = crc >> 8 ^ T[(crc ^ b) & 0xFF]``)."""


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
            crc = 0xFFFF
            for i in range(1, 10 + m):
                crc = (crc >> 8) ^ table[(crc ^ out[q + i]) & 0xFF]
            crc = (crc >> 8) ^ table[(crc ^ extra[s]) & 0xFF]
            out[q + 10 + m] = crc & 0xFF
            out[q + 11 + m] = crc >> 8
            at[k] = q + 12 + m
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


def warm() -> None:
    """Compile (or load from numba's cache) the kernel for the arguments the fleet passes."""
    seq = np.zeros(2, dtype=np.uint8)
    frames_by_sender(
        2, [(np.array([1]), np.ones((1, 3), dtype=np.uint8), 0, 50)], seq, np.ones(2, np.int64), 1
    )
    crc_ok(np.zeros(16, dtype=np.uint8), np.zeros(1, np.int64), np.ones(1, np.int64), 0)
