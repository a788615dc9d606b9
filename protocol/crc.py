"""MAVLink's checksum, CRC-16/MCRF4XX (X.25): one scalar function and its batched form.

* :func:`mcrf4xx` is pymavlink's: ``fastcrc`` (a pymavlink dependency, in C) when it is
  installed, else pymavlink's own pure-Python ``x25crc_slow``. The codec, the signer
  and the message generator all use it; nothing else in the project computes the CRC.
* :func:`mcrf4xx_rows` checksums many frames held as the rows of a uint8 matrix at once,
  which is what :class:`protocol.codec.BatchEncoder` needs: a few rows go through
  :func:`mcrf4xx` one by one, more through a numpy column loop whose byte table is
  derived from :func:`mcrf4xx` (a test checks the two agree on random rows).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pymavlink.generator import mavcrc

__all__ = ["mcrf4xx", "mcrf4xx_rows"]


def _x25crc_slow(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    c = mavcrc.x25crc_slow()
    c.crc = crc
    c.accumulate(bytes(data))
    return int(c.crc)


mcrf4xx: Callable[..., int] = mavcrc.mcrf4xx or _x25crc_slow
"""``mcrf4xx(data, crc=0xFFFF) -> int``: the CRC of ``data``, continuing from ``crc``."""

_SMALL_ROWS = 24  # up to this many rows, one C call per row beats the numpy column loop

# crc' = (crc >> 8) ^ _TABLE[(crc ^ byte) & 0xFF]: one byte through the CRC from seed 0.
_TABLE = np.array([mcrf4xx(bytes((b,)), 0) for b in range(256)], dtype=np.uint32)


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
