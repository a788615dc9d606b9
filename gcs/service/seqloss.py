"""Frames lost on each vehicle's link, from its 8-bit MAVLink sequence numbers (pure).

One :class:`SeqLoss` holds the estimate for every link of a fleet as arrays, so that a
drained batch of frames is counted in a few numpy passes (:meth:`SeqLoss.count`) and a
single frame (:meth:`SeqLoss.count_one`, the per-frame path) updates the same state.

The rule is the one the links always used: a sequence number is unwrapped against the
link's newest one (``delta`` in [-128, 127]); one seen before, or more than 200 behind
the newest, is not counted (a duplicate, or too late to tell), so a late frame fills its
gap instead of opening one, and ``lost = newest − first + 1 − unique``. The set of seen
numbers is kept as a 512-slot ring per link holding the unwrapped number that last took
each slot: only numbers in [newest − 200, newest] are ever looked up, and a number is
seen iff its slot holds it (a slot's older occupant differs from it by 512 or more).
"""

from __future__ import annotations

import numpy as np

RING = 512
TOO_LATE = 200
_EMPTY = np.iinfo(np.int64).min


class SeqLoss:
    """Sequence-number loss estimate of ``n`` links (rows)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.has = np.zeros(n, dtype=bool)
        self.newest = np.zeros(n, dtype=np.int64)
        self.first = np.zeros(n, dtype=np.int64)
        self.unique = np.zeros(n, dtype=np.int64)
        self.ring = np.full((n, RING), _EMPTY, dtype=np.int64)

    def lost(self) -> np.ndarray:
        """(n,) frames sent but never received (estimate; 0 before the first frame)."""
        return np.where(self.has, np.maximum(0, self.newest - self.first + 1 - self.unique), 0)

    def count_one(self, row: int, seq: int) -> None:
        """One frame with sequence number ``seq`` on link ``row``."""
        if not self.has[row]:
            self._start(np.array([row]), np.array([seq]))
            return
        top = int(self.newest[row])
        ext = top + ((seq - top + 128) & 0xFF) - 128
        if ext < top - TOO_LATE or self.ring[row, ext % RING] == ext:
            return
        self.unique[row] += 1
        self.newest[row] = max(top, ext)
        self.ring[row, ext % RING] = ext

    def _start(self, rows: np.ndarray, seq: np.ndarray) -> None:
        self.has[rows] = True
        self.newest[rows] = seq
        self.first[rows] = seq
        self.unique[rows] = 1
        self.ring[rows] = _EMPTY
        self.ring[rows, seq % RING] = seq

    def count(self, rows: np.ndarray, seq: np.ndarray) -> None:
        """Frames in arrival order: frame k on link ``rows[k]`` with number ``seq[k]``.

        Vectorised over links; a link with several frames in the batch is advanced one
        frame per pass (frame j of every link in pass j), so each link sees its frames
        in order, exactly as :meth:`count_one` frame by frame."""
        rows = np.asarray(rows, dtype=np.int64)
        seq = np.asarray(seq, dtype=np.int64)
        if not rows.size:
            return
        order = np.argsort(rows, kind="stable")
        r_sorted = rows[order]
        firsts = np.flatnonzero(np.r_[True, r_sorted[1:] != r_sorted[:-1]])
        rank = np.empty(rows.size, dtype=np.int64)
        rank[order] = np.arange(rows.size) - np.repeat(firsts, np.diff(np.r_[firsts, rows.size]))
        for j in range(int(rank.max()) + 1):
            sel = rank == j
            self._pass(rows[sel], seq[sel])

    def _pass(self, rows: np.ndarray, seq: np.ndarray) -> None:
        """One frame on each of the distinct links ``rows``."""
        new = ~self.has[rows]
        if new.any():
            self._start(rows[new], seq[new])
            rows, seq = rows[~new], seq[~new]
        top = self.newest[rows]
        ext = top + ((seq - top + 128) & 0xFF) - 128
        slot = ext % RING
        fresh = (ext >= top - TOO_LATE) & (self.ring[rows, slot] != ext)
        rows, ext, top, slot = rows[fresh], ext[fresh], top[fresh], slot[fresh]
        self.unique[rows] += 1
        self.newest[rows] = np.maximum(top, ext)
        self.ring[rows, slot] = ext
