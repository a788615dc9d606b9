"""The sample store as it was before its window slid (issue 12): every fleet step moved
every vehicle's samples one slot left. Kept verbatim (renamed :class:`OldTrackStore`) as
the oracle of tests/test_tracks_window.py: the sliding window must give every reader the
same arrays and reads, to the bit."""

from __future__ import annotations

import numpy as np

from gcs.core.tracks import is_every_row

_MAX_BLOCKS = 32


class OldTrackStore:
    """Per-vehicle sorted sample buffers, newest at the right.

    Arrays: ``times`` (n, depth) with −inf where no sample was stored yet, ``states``
    (n, depth, 6) ξ, ζ in the common frame (m, m/s).
    """

    def __init__(self, n: int, depth: int = 64) -> None:
        self.n = n
        self.depth = depth
        self.times = np.full((n, depth), -np.inf)
        self.states = np.zeros((n, depth, 6))
        self.count = np.zeros(n, dtype=np.intp)
        self.late = 0  # samples that arrived after a newer one (inserted in order)
        self.unordered = False
        """Whether a NaN time was ever stored (the rows are then not known to be sorted:
        :meth:`read` counts every column)."""
        self.duplicates = 0  # samples with a time already stored (dropped)

    @property
    def latest_time(self) -> np.ndarray:
        """Time of every vehicle's newest sample (n,); −inf if none."""
        return self.times[:, -1]

    def latest_state(self) -> np.ndarray:
        return self.states[:, -1]

    def add(self, i: int, t: float, state: np.ndarray) -> bool:
        """Store vehicle i's (6,) state at time t. Returns False for a duplicate time."""
        times = self.times[i]
        if np.isnan(t):
            self.unordered = True
        if t > times[-1]:
            times[:-1] = times[1:]
            self.states[i, :-1] = self.states[i, 1:]
            times[-1] = t
            self.states[i, -1] = state
        else:
            pos = int(np.searchsorted(times, t))
            if pos < self.depth and times[pos] == t:
                self.duplicates += 1
                return False
            if pos == 0:  # older than everything kept: no room for it
                self.late += 1
                return True
            self.late += 1
            # shift the older part left by one and insert at pos − 1
            times[: pos - 1] = times[1:pos]
            self.states[i, : pos - 1] = self.states[i, 1:pos]
            times[pos - 1] = t
            self.states[i, pos - 1] = state
        self.count[i] = min(self.count[i] + 1, self.depth)
        return True

    def add_many(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray) -> None:
        """Store samples of the distinct vehicles ``rows`` (k,) at times ``t`` (k,),
        states (k, 6): as :meth:`add` one by one, with the usual case (each newer than
        the vehicle's newest) in one vectorised shift."""
        rows = np.asarray(rows, dtype=np.intp)
        if is_every_row(rows, self.n):  # every vehicle, in order (a fleet's step): whole columns
            newer = t > self.times[:, -1]
            if newer.all():
                self._shift_all()
                self.times[:, -1] = t
                self.states[:, -1] = states
                np.minimum(self.count + 1, self.depth, out=self.count)
                return
        else:
            newer = t > self.times[rows, -1]
        r = rows[newer]
        if r.size:
            self._shift(r)
            self.times[r, -1] = t[newer]
            self.states[r, -1] = states[newer]
            self.count[r] = np.minimum(self.count[r] + 1, self.depth)
        for k in np.flatnonzero(~newer).tolist():  # late or duplicate: rare
            self.add(int(rows[k]), float(t[k]), states[k])

    def _shift_all(self) -> None:
        """:meth:`_shift` of every vehicle: the buffers as one flat move each."""
        times, states = self.times, self.states
        if not (times.flags.c_contiguous and states.flags.c_contiguous):
            self._shift(np.arange(self.n))
            return
        ft, fs = times.reshape(-1), states.reshape(-1)
        k = states.shape[2]
        ft[:-1] = ft[1:]
        fs[:-k] = fs[k:]

    def _shift(self, r: np.ndarray) -> None:
        """Move the samples of the distinct vehicles ``r`` one slot left (the oldest
        goes; the newest slot is then written). Vehicles with consecutive indices are
        one block of memory: a block's samples shift as one flat move, which also moves
        each vehicle's oldest into the previous one's newest slot, about to be
        overwritten (a few blocks: the usual batch of a fleet's datagrams). Many blocks
        take the gather and scatter of every vehicle's buffer instead."""
        times, states = self.times, self.states
        rs = np.sort(r)
        cut = np.flatnonzero(np.diff(rs) != 1)
        if cut.size >= _MAX_BLOCKS or not (times.flags.c_contiguous and states.flags.c_contiguous):
            times[r, :-1] = times[r, 1:]
            states[r, :-1] = states[r, 1:]
            return
        ft, fs = times.reshape(-1), states.reshape(-1)  # views
        d, k = self.depth, states.shape[2]
        w = d * k
        a = np.r_[rs[0], rs[cut + 1]].tolist()
        b = (np.r_[rs[cut], rs[-1]] + 1).tolist()
        for lo, hi in zip(a, b, strict=True):
            ft[lo * d : hi * d - 1] = ft[lo * d + 1 : hi * d]
            fs[lo * w : hi * w - k] = fs[lo * w + k : hi * w]

    def reset(self, i: int) -> None:
        """Forget vehicle i's samples (e.g. after its clock restarted)."""
        self.times[i] = -np.inf
        self.count[i] = 0

    def drop_after(self, i: int, t: float) -> int:
        """Forget vehicle i's samples stamped later than t (s); returns how many.

        After a vehicle's clock restarted, samples taken before it keep their (then
        valid) times and the history the delayed reads need; any stamped through the
        stale offset since are dropped."""
        times = self.times[i]
        keep = times <= t
        dropped = int((~keep & np.isfinite(times)).sum())
        if dropped == 0:
            return 0
        k = int(keep.sum())
        self.times[i, self.depth - k :] = times[keep]
        self.states[i, self.depth - k :] = self.states[i][keep]
        self.times[i, : self.depth - k] = -np.inf
        self.count[i] = int(np.isfinite(self.times[i]).sum())
        return dropped

    TAIL = 8
    """Newest columns :meth:`_count` compares first."""

    def _count(self, who: np.ndarray, at: np.ndarray) -> np.ndarray:
        """(E,) how many of vehicle ``who``'s stored times are ≤ ``at``. The rows are
        sorted (−inf first), so where ``at`` is at or past the first of the newest
        :data:`TAIL` the older ones all count: only rows reading further back compare
        every column (all rows, if a NaN time was ever stored)."""
        d = self.depth
        if self.unordered or d <= self.TAIL:
            return (at[:, None] >= self.times[who]).sum(axis=1)
        tail = self.times[who, d - self.TAIL :]
        k = (at[:, None] >= tail).sum(axis=1) + (d - self.TAIL)
        back = ~(at >= tail[:, 0])
        if back.any():
            k[back] = (at[back, None] >= self.times[who[back]]).sum(axis=1)
        return k

    def _read_past_newest(
        self, who: np.ndarray, at: np.ndarray, t1: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read` where every ``at`` is at or past the vehicle's newest sample time
        ``t1`` (the usual read at the present): constant-velocity extrapolation from the
        newest sample, with the same operations (and so bits) as the general case."""
        out = self.states[who, -1]  # a copy (fancy indexing)
        none = self.count[who] == 0
        if none.any():  # never-heard vehicles read NaN at any time, ±inf included, quietly
            at = np.where(none, 0.0, at)
        out[:, :3] += (at - np.where(none, at, t1))[:, None] * out[:, 3:]
        if none.any():
            out[none] = np.nan
        return out, t1

    def read(self, who: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (E, 6) of vehicles ``who`` (E,) at times ``at`` (E,) and, per row, the
        time (E,) of the newest sample the read used (≤ at unless it extrapolated back).

        Vehicles without any sample give NaN states.
        """
        newest_t = self.times[who, -1]
        if not self.unordered and (at >= newest_t).all():
            return self._read_past_newest(who, at, newest_t)
        return self._read_any(who, at)

    def _read_any(self, who: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read` at any times (the general case)."""
        k = self._count(who, at)  # samples at or before `at` (−inf counts)
        newest = k == self.depth
        i1 = np.minimum(k, self.depth - 1)
        i0 = np.maximum(i1 - 1, 0)
        t0 = self.times[who, i0]
        t1 = self.times[who, i1]
        s0 = self.states[who, i0]
        s1 = self.states[who, i1]
        before = (k == 0) | ~np.isfinite(t0)  # `at` precedes the oldest sample
        # extrapolation anchor: newest sample when past it, oldest when before it
        none = self.count[who] == 0
        if none.any():  # never-heard vehicles read NaN at any time, ±inf included, quietly
            at = np.where(none, 0.0, at)
        anchor_t = np.where(none, at, np.where(newest | before, t1, t0))
        anchor_s = np.where((newest | before)[:, None], s1, s0)
        out = anchor_s.copy()
        out[:, :3] += (at - anchor_t)[:, None] * anchor_s[:, 3:]
        inner = ~(newest | before)
        if inner.any():
            h = t1[inner] - t0[inner]
            th = (at[inner] - t0[inner]) / h
            th2 = th * th
            h01 = th2 * (3.0 - 2.0 * th)
            h11 = (th2 * (th - 1.0) * h)[:, None]
            h10 = h11 + ((th - th2) * h)[:, None]
            a, b = s0[inner], s1[inner]
            pos = a[:, :3] + h01[:, None] * (b[:, :3] - a[:, :3]) + h10 * a[:, 3:] + h11 * b[:, 3:]
            vel = a[:, 3:] + th[:, None] * (b[:, 3:] - a[:, 3:])
            out[inner] = np.concatenate([pos, vel], axis=1)
        used = np.where(newest | before, t1, t0)
        if none.any():
            out[none] = np.nan
        return out, used
