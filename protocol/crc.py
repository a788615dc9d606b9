"""MAVLink's checksum, CRC-16/MCRF4XX (X.25): one scalar function and its batched form.

* :func:`mcrf4xx` is pymavlink's: ``fastcrc`` (a pymavlink dependency, in C) when it is
  installed, else pymavlink's own pure-Python ``x25crc_slow``. The codec, the signer
  and the message generator all use it; nothing else in the project computes the CRC.
* :func:`mcrf4xx_rows` checksums many frames held as the rows of a uint8 matrix at once,
  which is what :class:`protocol.codec.BatchEncoder` needs: a few rows go through
  :func:`mcrf4xx` one by one, more through :func:`crc_rows` (a test checks the two agree
  on random rows).
* :func:`crc_rows` feeds the register two bytes per numpy step through a 65,536-entry
  table derived from :func:`mcrf4xx`, every row at once (the batched receive path,
  :mod:`protocol.framebatch`, and the encoder): rows of different lengths run in one
  pass because the CRC is linear: each row is right-aligned behind zero bytes (which
  leave a zero register unchanged), checksummed from register 0, and the effect of the
  0xFFFF seed over the row's own length added back from a table.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pymavlink.generator import mavcrc

__all__ = ["MAX_CRC_LEN", "crc_rows", "mcrf4xx", "mcrf4xx_rows"]


def _x25crc_slow(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    c = mavcrc.x25crc_slow()
    c.crc = crc
    c.accumulate(bytes(data))
    return int(c.crc)


mcrf4xx: Callable[..., int] = mavcrc.mcrf4xx or _x25crc_slow
"""``mcrf4xx(data, crc=0xFFFF) -> int``: the CRC of ``data``, continuing from ``crc``."""

_SMALL_ROWS = 24  # up to this many rows, one C call per row beats the numpy passes
_FEW_LENGTHS = 4  # up to this many distinct row lengths, one slice copy each

# crc' = (crc >> 8) ^ _TABLE[(crc ^ byte) & 0xFF]: one byte through the CRC from seed 0.
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.uint32)


def _table16() -> np.ndarray:
    # two zero bytes through register x: feeding bytes (b0, b1) into register r is
    # feeding zeros into r ^ (b0 | b1 << 8) (the CRC is linear and 16 bits wide)
    x = np.arange(65536, dtype=np.uint32)
    r = (x >> 8) ^ _TABLE[x & 0xFF]
    r = (r >> 8) ^ _TABLE[r & 0xFF]
    return r.astype(np.uint16)


_T16 = _table16()
MAX_CRC_LEN = 1 + 9 + 255 + 1
"""Longest byte run :func:`crc_rows` takes: a MAVLink 2 frame's checksummed bytes (header
after the marker, the largest payload, CRC_EXTRA)."""
# the register that 0xFFFF becomes after k zero bytes (the seed's share of a k-byte CRC)
_SEED = np.zeros(MAX_CRC_LEN + 1, dtype=np.uint16)
_r = 0xFFFF
for _k in range(MAX_CRC_LEN + 1):
    _SEED[_k] = _r
    _r = (_r >> 8) ^ int(_TABLE[_r & 0xFF])
del _r, _k


def _zero_runs() -> np.ndarray:
    # _ZERO[j, b]: register 0 fed byte b, then j zero bytes (the CRC from seed 0 is linear
    # in the bytes, so a row's is the XOR of each byte's share at its distance from the end)
    out = np.zeros((MAX_CRC_LEN + 1, 256), dtype=np.uint16)
    r = _TABLE.copy()
    for j in range(MAX_CRC_LEN + 1):
        out[j] = r
        r = (r >> 8) ^ _TABLE[r & 0xFF]
    return out


_ZERO = _zero_runs()
_ZERO_BACK = np.ascontiguousarray(_ZERO[::-1]).reshape(-1)  # row W-1-i at offset i * 256
_ZERO_ROWS = 1 << 16
"""Batches of up to this many bytes take the one-gather form of :func:`crc_rows`."""


def crc_rows(rows: np.ndarray, length: np.ndarray) -> np.ndarray:
    """CRC-16/MCRF4XX (seed 0xFFFF) of each row's last ``length[i]`` bytes.

    Args:
        rows: (n, W) uint8, W even; row i holds its ``length[i]`` bytes right-aligned,
            every byte before them zero.
        length: (n,) bytes per row (<= W and <= :data:`MAX_CRC_LEN`).

    Returns:
        (n,) uint16 checksums, as :data:`mcrf4xx` computes them.

    Up to :data:`_ZERO_ROWS` bytes in all (a step's frames of one stream), each byte's
    share of the register is looked up in one gather (:data:`_ZERO`) and the shares
    XORed along the row; larger batches feed two bytes per numpy step.
    """
    n, w = rows.shape
    if rows.size <= _ZERO_ROWS and w <= _ZERO.shape[0]:
        base = (_ZERO.shape[0] - w) * 256
        at = np.arange(base, base + w * 256, 256, dtype=np.intp)[None, :] + rows
        return np.bitwise_xor.reduce(_ZERO_BACK[at], axis=1) ^ _SEED[length]
    words = np.ascontiguousarray(rows).view("<u2")
    r = np.zeros(n, dtype=np.uint16)
    t = _T16
    for j in range(w // 2):
        r = t[r ^ words[:, j]]
    return r ^ _SEED[length]


def mcrf4xx_rows(data: np.ndarray, stop: np.ndarray, extra: int, start: int = 1) -> np.ndarray:
    """The CRC of each row's ``data[i, start:stop[i]]`` followed by the byte ``extra``.

    Args:
        data: (n, W) uint8.
        stop: (n,) integer end of each row's checksummed bytes (``start <= stop[i] <= W``).
        extra: one more byte fed to every row's CRC last (MAVLink's CRC_EXTRA).
        start: first checksummed column (1: a MAVLink frame's CRC skips its marker).

    Returns:
        (n,) uint32 CRCs, as :func:`mcrf4xx` computes them.
    """
    n, w = data.shape
    if n <= _SMALL_ROWS:
        flat = data.tobytes()
        tail = bytes((extra,))
        return np.array(
            [
                mcrf4xx(tail, mcrf4xx(flat[i * w + start : i * w + e]))
                for i, e in enumerate(np.asarray(stop).tolist())
            ],
            dtype=np.uint32,
        )
    stops = np.asarray(stop, dtype=np.int64)
    length = stops - start + 1  # the row's bytes, then CRC_EXTRA
    if int(length.max()) > MAX_CRC_LEN:
        return _column_loop(data, stops, extra, start)
    # right-align each row's bytes behind zeros in an even width (crc_rows)
    width = int(length.max())
    width += width & 1
    rows = np.zeros((n, width), dtype=np.uint8)
    ends = np.unique(stops)
    if ends.size <= _FEW_LENGTHS:  # the usual batch: frames of one or a few lengths
        for e in ends.tolist():
            at = slice(None) if ends.size == 1 else stops == e
            rows[at, width - 1 - (e - start) : width - 1] = data[at, start:e]
    else:
        col = np.arange(width - 1)
        src = stops[:, None] - (width - 1) + col[None, :]
        got = np.ascontiguousarray(data).reshape(-1)[
            np.maximum(src, 0) + (np.arange(n) * w)[:, None]
        ]
        got[src < start] = 0
        rows[:, : width - 1] = got
    rows[:, width - 1] = extra
    return crc_rows(rows, length).astype(np.uint32)


def _column_loop(data: np.ndarray, stops: np.ndarray, extra: int, start: int) -> np.ndarray:
    """:func:`mcrf4xx_rows` one column at a time (rows longer than :data:`MAX_CRC_LEN`)."""
    n = data.shape[0]
    crc = np.full(n, 0xFFFF, dtype=np.uint32)
    t = _TABLE
    always = int(stops.min())
    cols = data[:, start : int(stops.max())].astype(np.uint32)
    for j in range(start, always):
        crc = (crc >> 8) ^ t[(crc ^ cols[:, j - start]) & 0xFF]
    for j in range(always, int(stops.max())):
        nxt = (crc >> 8) ^ t[(crc ^ cols[:, j - start]) & 0xFF]
        crc = np.where(j < stops, nxt, crc)
    return (crc >> 8) ^ t[(crc ^ extra) & 0xFF]
