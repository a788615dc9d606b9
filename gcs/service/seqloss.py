"""Frames lost on each vehicle's link, from its 8-bit MAVLink sequence numbers (pure).

One :class:`SeqLoss` holds the estimate for every link of a fleet as arrays, so that a
drained batch of frames is counted in a few numpy passes (:meth:`SeqLoss.count`) and a
single frame (:meth:`SeqLoss.count_one`, the per-frame path) updates the same state.

The rule is the one the links always used: a sequence number is unwrapped against the
link's newest one (``delta`` in [-128, 127]); one seen before, or more than 200 behind
the newest, is not counted (a duplicate, or too late to tell), so a late frame fills its
gap instead of opening one, and ``lost = newest − first + 1 − unique``. The set of seen
numbers is kept as a 512-slot ring per link: only numbers in [newest − 200, newest] are
ever looked up, and advancing the newest clears the slots it moves over.
"""

from __future__ import annotations

import numpy as np

RING = 512
TOO_LATE = 200


class SeqLoss:
    """Sequence-number loss estimate of ``n`` links (rows)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.has = np.zeros(n, dtype=bool)
        self.newest = np.zeros(n, dtype=np.int64)
        self.first = np.zeros(n, dtype=np.int64)
        self.unique = np.zeros(n, dtype=np.int64)
        self.seen = np.zeros((n, RING), dtype=bool)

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
        if ext < top - TOO_LATE or (ext <= top and self.seen[row, ext % RING]):
            return
        self.unique[row] += 1
        if ext > top:
            for e in range(top + 1, ext + 1):
                self.seen[row, e % RING] = False
            self.newest[row] = ext
        self.seen[row, ext % RING] = True

    def _start(self, rows: np.ndarray, seq: np.ndarray) -> None:
        self.has[rows] = True
        self.newest[rows] = seq
        self.first[rows] = seq
        self.unique[rows] = 1
        self.seen[rows] = False
        self.seen[rows, seq % RING] = True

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
        delta = ((seq - top + 128) & 0xFF) - 128
        ext = top + delta
        slot = ext % RING
        fresh = (ext >= top - TOO_LATE) & ((ext > top) | ~self.seen[rows, slot])
        rows, ext, top, slot, delta = rows[fresh], ext[fresh], top[fresh], slot[fresh], delta[fresh]
        self.unique[rows] += 1
        ahead = delta > 0
        if ahead.any():
            ra, ta, da = rows[ahead], top[ahead], delta[ahead]
            step = np.arange(1, 128)
            clear = step[None, :] <= da[:, None]
            r2 = np.broadcast_to(ra[:, None], clear.shape)[clear]
            s2 = ((ta[:, None] + step[None, :]) % RING)[clear]
            self.seen[r2, s2] = False
            self.newest[ra] = ext[ahead]
        self.seen[rows, slot] = True
