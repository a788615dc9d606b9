"""Received state samples per vehicle, at irregular times, read at arbitrary times.

The formation service gets each vehicle's state as timestamped telemetry: irregular,
possibly lost, late or reordered. :class:`TrackStore` keeps the newest ``depth`` samples of
every vehicle sorted by time, and :meth:`TrackStore.read` returns, for many (vehicle, time)
rows at once, the state at that time: cubic Hermite between the bracketing samples (using
their velocities), constant-velocity extrapolation past the newest sample, straight-line
flight before the oldest. Pure numpy; times are seconds on the service clock.
"""

from __future__ import annotations

import numpy as np

_MAX_BLOCKS = 32
"""Most runs of consecutive vehicles :meth:`TrackStore.add_many` shifts as flat blocks."""

_SLACK = 4096
"""Fleet steps a :class:`TrackStore`'s window slides along its buffers between two
compactions (each a move of every sample, what every fleet step once was): 4096 × 7
doubles (229 kB) past the buffers, a compaction every 41 s at 100 Hz."""

_K = 6
"""Components of a stored state (ξ, ζ)."""


def is_every_row(rows: np.ndarray, n: int) -> bool:
    """Whether distinct vehicle indices ``rows`` are 0, 1, …, n − 1 in order."""
    return (
        rows.ndim == 1
        and rows.shape[0] == n
        and bool(n)
        and rows[0] == 0
        and rows[-1] == n - 1
        and bool((rows[1:] > rows[:-1]).all())
    )


class TrackStore:
    """Per-vehicle sorted sample buffers, newest at the right.

    Arrays: ``times`` (n, depth) with −inf where no sample was stored yet, ``states``
    (n, depth, 6) ξ, ζ in the common frame (m, m/s); both C-contiguous.

    They are windows onto two flat buffers ``slack`` cells (of a time, of a state) longer
    than they are. A step of the whole fleet (:meth:`add_many` of every vehicle, each
    newer than its newest) moves every vehicle's samples one slot left, which in the
    flat layout is the move of the whole window by one cell: the window slides instead
    of its contents moving, and only every ``slack`` fleet steps are the buffers moved
    back to their start (a compaction). Read the arrays through ``times`` / ``states``
    each time: an array taken before a fleet step no longer shows the store (its memory
    is the next window's, shifted by a cell). ``times`` and ``states`` as they were are
    made read-only then, so a write through a kept one raises instead of landing in the
    wrong slots (a view cut from one earlier, such as :attr:`latest_time`, keeps its
    flags: take those per use too).

    A fleet's step often comes in several :meth:`add_many` calls (a service drains its
    sockets as datagrams come, a few batches a step), each a part of the fleet: each
    would move its vehicles' samples (the whole store, 3.6 MB at 1000 vehicles, a step).
    With ``defer`` (the default) a sample newer than its vehicle's newest waits in a
    column of its own until every vehicle has one (then the window slides, as for a
    whole step at once) or anything reads or writes the store otherwise (then the
    waiting ones are shifted in, as :meth:`add_many` would have done at once): the
    store reads the same, bit for bit (tests/test_tracks_window.py).
    """

    def __init__(self, n: int, depth: int = 64, slack: int = _SLACK, defer: bool = True) -> None:
        self.n = n
        self.depth = depth
        self._span = n * depth
        self._slack = max(int(slack), 1)
        self._tbuf = np.full(self._span + self._slack, -np.inf)
        self._sbuf = np.zeros((self._span + self._slack) * _K)
        self._at = 0  # the window's first cell in the flat buffers
        self._window()
        self.compactions = 0
        self.count = np.zeros(n, dtype=np.intp)
        self.late = 0  # samples that arrived after a newer one (inserted in order)
        self.unordered = False
        """Whether a NaN time was ever stored (the rows are then not known to be sorted:
        :meth:`read` counts every column)."""
        self.duplicates = 0  # samples with a time already stored (dropped)
        self.defer = defer
        self._pend = np.zeros(n, dtype=bool)
        """Vehicles whose newest sample waits in ``_pend_t`` / ``_pend_s``."""
        self._pend_t = np.full(n, -np.inf)
        self._pend_s = np.zeros((n, _K))
        self._npend = 0

    def _window(self) -> None:
        """``times`` and ``states``: the views of the buffers from cell ``_at`` on."""
        at, span = self._at, self._span
        self._wt = self._tbuf[at : at + span].reshape(self.n, self.depth)
        self._ws = self._sbuf[at * _K : (at + span) * _K].reshape(self.n, self.depth, _K)

    @property
    def _times(self) -> np.ndarray:
        """The window's times with the waiting samples in (every use but add_many's)."""
        if self._npend:
            self._settle()
        return self._wt

    @property
    def _states(self) -> np.ndarray:
        if self._npend:
            self._settle()
        return self._ws

    def _settle(self) -> None:
        """The waiting samples into the window: the slide of a whole fleet step, or the
        shift of the waiting vehicles (what :meth:`add_many` did at once before)."""
        if self._npend == self.n:
            self._shift_all()
            self._wt[:, -1] = self._pend_t
            self._ws[:, -1] = self._pend_s
        else:
            r = np.flatnonzero(self._pend)
            self._shift(r)
            self._wt[r, -1] = self._pend_t[r]
            self._ws[r, -1] = self._pend_s[r]
        self._pend[:] = False
        self._npend = 0

    def __getstate__(self) -> dict:
        # the views are rebuilt on the copied buffers (a deep copy or a pickle of a view
        # is an array of its own, which the next slide would not see)
        if self._npend:
            self._settle()
        return {k: v for k, v in self.__dict__.items() if k not in ("_wt", "_ws")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._window()

    @property
    def times(self) -> np.ndarray:
        """Every vehicle's sample times (n, depth), sorted, oldest first; −inf: none."""
        return self._times

    @property
    def states(self) -> np.ndarray:
        """Every vehicle's samples (n, depth, 6) in the order of :attr:`times`."""
        return self._states

    @property
    def latest_time(self) -> np.ndarray:
        """Time of every vehicle's newest sample (n,); −inf if none."""
        return self._times[:, -1]

    def latest_state(self) -> np.ndarray:
        return self._states[:, -1]

    def add(self, i: int, t: float, state: np.ndarray) -> bool:
        """Store vehicle i's (6,) state at time t. Returns False for a duplicate time."""
        times = self._times[i]
        if np.isnan(t):
            self.unordered = True
        if t > times[-1]:
            times[:-1] = times[1:]
            self._states[i, :-1] = self._states[i, 1:]
            times[-1] = t
            self._states[i, -1] = state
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
            self._states[i, : pos - 1] = self._states[i, 1:pos]
            times[pos - 1] = t
            self._states[i, pos - 1] = state
        self.count[i] = min(self.count[i] + 1, self.depth)
        return True

    def add_many(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray) -> None:
        """Store samples of the distinct vehicles ``rows`` (k,) at times ``t`` (k,),
        states (k, 6): as :meth:`add` one by one, with the usual case (each newer than
        the vehicle's newest) in one vectorised shift."""
        rows = np.asarray(rows, dtype=np.intp)
        if self.defer and self._wait(rows, t, states):
            return
        if is_every_row(rows, self.n):  # every vehicle, in order (a fleet's step): whole columns
            newer = t > self._wt[:, -1]
            if newer.all():
                self._shift_all()
                self._wt[:, -1] = t
                self._ws[:, -1] = states
                np.minimum(self.count + 1, self.depth, out=self.count)
                return
        else:
            newer = t > self._wt[rows, -1]
        r = rows[newer]
        if r.size:
            self._shift(r)
            self._wt[r, -1] = t[newer]
            self._ws[r, -1] = states[newer]
            self.count[r] = np.minimum(self.count[r] + 1, self.depth)
        for k in np.flatnonzero(~newer).tolist():  # late or duplicate: rare
            self.add(int(rows[k]), float(t[k]), states[k])

    def _wait(self, rows: np.ndarray, t: np.ndarray, states: np.ndarray) -> bool:
        """:meth:`add_many`'s usual case deferred: every sample newer than its vehicle's
        newest, none of a vehicle already waiting; False (nothing done) otherwise."""
        if not rows.size:
            return True
        pend = self._pend
        if self._npend and pend[rows].any():  # a second sample of a vehicle
            self._settle()
        if not (t > self._wt[rows, -1]).all():  # late, duplicate or NaN: as before
            return False
        pend[rows] = True
        self._pend_t[rows] = t
        self._pend_s[rows] = states
        self.count[rows] = np.minimum(self.count[rows] + 1, self.depth)
        self._npend += rows.size
        if self._npend == self.n:  # the fleet's step is complete: the window slides
            self._settle()
        return True

    def _shift_all(self) -> None:
        """:meth:`_shift` of every vehicle: the window one cell on along the flat buffers
        (each vehicle's oldest slot becomes the previous one's newest, about to be
        overwritten; the last one's newest is the cell past the old window), or, at the
        buffers' end, the window's contents moved to their start one cell on."""
        span, at = self._span, self._at + 1
        old_t, old_s = self._wt, self._ws
        if at + span > self._tbuf.shape[0]:  # the slack is used up: compact
            self._tbuf[: span - 1] = self._tbuf[at : at + span - 1]
            self._sbuf[: (span - 1) * _K] = self._sbuf[at * _K : (at + span - 1) * _K]
            at = 0
            self.compactions += 1
        self._at = at
        self._window()
        old_t.flags.writeable = False
        old_s.flags.writeable = False

    def _shift(self, r: np.ndarray) -> None:
        """Move the samples of the distinct vehicles ``r`` one slot left (the oldest
        goes; the newest slot is then written). Vehicles with consecutive indices are
        one block of memory: a block's samples shift as one flat move, which also moves
        each vehicle's oldest into the previous one's newest slot, about to be
        overwritten (a few blocks: the usual batch of a fleet's datagrams). Many blocks
        take the gather and scatter of every vehicle's buffer instead."""
        times, states = self._wt, self._ws
        rs = np.sort(r)
        cut = np.flatnonzero(np.diff(rs) != 1)
        if cut.size >= _MAX_BLOCKS:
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
        self._times[i] = -np.inf
        self.count[i] = 0

    def drop_after(self, i: int, t: float) -> int:
        """Forget vehicle i's samples stamped later than t (s); returns how many.

        After a vehicle's clock restarted, samples taken before it keep their (then
        valid) times and the history the delayed reads need; any stamped through the
        stale offset since are dropped."""
        times = self._times[i]
        keep = times <= t
        dropped = int((~keep & np.isfinite(times)).sum())
        if dropped == 0:
            return 0
        k = int(keep.sum())
        self._times[i, self.depth - k :] = times[keep]
        self._states[i, self.depth - k :] = self._states[i][keep]
        self._times[i, : self.depth - k] = -np.inf
        self.count[i] = int(np.isfinite(self._times[i]).sum())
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
            return (at[:, None] >= self._times[who]).sum(axis=1)
        tail = self._times[who, d - self.TAIL :]
        k = (at[:, None] >= tail).sum(axis=1) + (d - self.TAIL)
        back = ~(at >= tail[:, 0])
        if back.any():
            k[back] = (at[back, None] >= self._times[who[back]]).sum(axis=1)
        return k

    def _read_past_newest(
        self, who: np.ndarray, at: np.ndarray, t1: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read` where every ``at`` is at or past the vehicle's newest sample time
        ``t1`` (the usual read at the present): constant-velocity extrapolation from the
        newest sample, with the same operations (and so bits) as the general case."""
        out = self._states[who, -1]  # a copy (fancy indexing)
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
        newest_t = self._times[who, -1]
        if not self.unordered and (at >= newest_t).all():
            return self._read_past_newest(who, at, newest_t)
        return self._read_any(who, at)

    def _read_any(self, who: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read` at any times (the general case)."""
        k = self._count(who, at)  # samples at or before `at` (−inf counts)
        newest = k == self.depth
        i1 = np.minimum(k, self.depth - 1)
        i0 = np.maximum(i1 - 1, 0)
        t0 = self._times[who, i0]
        t1 = self._times[who, i1]
        s0 = self._states[who, i0]
        s1 = self._states[who, i1]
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
