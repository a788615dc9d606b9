"""Clock offset from MAVLink TIMESYNC exchanges (pure; times in seconds).

We send TIMESYNC(tc1 = 0, ts1 = our time). The vehicle answers tc1 = its time, ts1 echoed.
On the answer at our time t_r: round trip rtt = t_r − ts1 and, assuming a symmetric path,
offset = tc1 − (ts1 + t_r)/2 (vehicle time minus ours). Exchanges with the smallest round
trips are the least disturbed by queueing, so the estimate is the offset of the
minimum-RTT exchange among the last ``window`` ones, with hysteresis: each exchange bounds
the offset to offset ± rtt/2, and once the best exchange leaves the window the estimate
stays where it is as long as every exchange in the window still admits it (it moves to
the nearest admitted value otherwise). Without it, under load (round trips of 50–100 ms)
the estimate jumped by tens of ms whenever its exchange expired: a vehicle at 50 m/s
then appeared 1.5 m off its track and the law steered it there (measured: the wall-clock
demo's formation error went from 4e-4 m to 1.5 m at 130 s, 0.155 m at the end), and
consecutive samples mapped through two offsets gave rates over near-zero intervals.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np


class OffsetEstimator:
    """Offset (vehicle clock − local clock, s) and round trip of one vehicle link."""

    def __init__(self, window: int = 16, jump_margin: float = 0.05) -> None:
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (rtt, offset)
        # each sample's bounds on the offset, offset ∓ rtt/2, in the samples' order: the
        # window's bounds are then one max and one min in C (a TIMESYNC round answers
        # from every vehicle at once: 1000 estimators in one receive at 1000 vehicles)
        self._lo: deque[float] = deque(maxlen=window)
        self._hi: deque[float] = deque(maxlen=window)
        self._best: tuple[float, float] | None = None
        """min(_samples) while every sample is finite (None: compute it)."""
        self._odd = False
        """A non-finite sample is in the window: min() is then order-dependent, taken
        over the window each time as before."""
        self.jump_margin = jump_margin
        self.jumps = 0
        """Exchanges that showed the vehicle's clock had jumped (the window restarted)."""
        self._est: float | None = None

    def _min(self) -> tuple[float, float]:
        """min(self._samples) (not empty)."""
        if self._best is None:
            best = min(self._samples)
            if self._odd:
                return best
            self._best = best
        return self._best

    def _clear(self) -> None:
        self._samples.clear()
        self._lo.clear()
        self._hi.clear()
        self._best = None
        self._odd = False

    def add(self, sent: float, remote: float, received: float) -> None:
        """One exchange: our send time, the vehicle's time, our receive time (s).

        Each exchange bounds the true offset to ``offset ± rtt/2``. When the new bound
        and the current estimate's cannot both hold (they are further apart than the two
        half round trips plus ``jump_margin``, which covers a remote clock that ticks in
        steps), the vehicle's clock has jumped (a simulator that lost time under load, a
        reboot): the older exchanges describe a clock that no longer exists and are
        dropped, instead of holding a wrong offset for up to ``window`` exchanges.
        """
        rtt = received - sent
        if rtt < 0:
            return
        offset = remote - 0.5 * (sent + received)
        samples = self._samples
        if samples:
            best_rtt, best = self._min()
            if abs(offset - best) > 0.5 * (rtt + best_rtt) + self.jump_margin:
                self._clear()
                self.jumps += 1
        better = not samples or rtt < self._min()[0]
        new = (rtt, offset)
        full = len(samples) == samples.maxlen
        if full and self._best is not None and samples[0] == self._best:
            self._best = None  # the least queued one leaves the window: found again
        samples.append(new)
        self._lo.append(offset - 0.5 * rtt)
        self._hi.append(offset + 0.5 * rtt)
        if not (math.isfinite(rtt) and math.isfinite(offset)):
            self._odd = True
            self._best = None
        elif self._best is not None and new < self._best:
            self._best = new
        if better or self._est is None:
            self._est = offset
            return
        lo = max(self._lo)
        hi = min(self._hi)
        if lo <= hi:  # keep the estimate while every exchange admits it
            self._est = min(max(self._est, lo), hi)
        else:  # the bounds disagree (a drifting clock): the least queued exchange
            self._est = self._min()[1]

    @property
    def ready(self) -> bool:
        return bool(self._samples)

    @property
    def offset(self) -> float:
        if not self._samples or self._est is None:
            raise LookupError("no TIMESYNC exchange yet")
        return self._est

    @property
    def rtt(self) -> float:
        if not self._samples:
            raise LookupError("no TIMESYNC exchange yet")
        return self._min()[0]

    def to_local(self, remote_time: float) -> float:
        """A vehicle time stamp expressed on the local clock."""
        return remote_time - self.offset

    def reset(self) -> None:
        self._clear()
        self._est = None


class OffsetBank:
    """The :class:`OffsetEstimator` state of ``n`` links as arrays (row k: link k's), so
    that a TIMESYNC round's answers (every vehicle's in one receive) are taken in one
    numpy pass (:meth:`add_many`); :meth:`row` is one row as an estimator object, for the
    rare answers taken one by one. Both give what :class:`OffsetEstimator` gives, to the
    bit: each row's window is a ring of ``window`` (rtt, offset) samples, oldest at
    ``head``, ``count`` of them valid.
    """

    def __init__(self, n: int, window: int = 16, jump_margin: float = 0.05) -> None:
        self.n = n
        self.window = window
        self.rtt = np.zeros((n, window))
        """(n, window) the samples' round trips (s), ring order."""
        self.off = np.zeros((n, window))
        """(n, window) the samples' offsets (vehicle − local clock, s), ring order."""
        self.head = np.zeros(n, dtype=np.int64)
        self.count = np.zeros(n, dtype=np.int64)
        self.est = np.full(n, np.nan)
        """(n,) the estimate (s); meaningful where ``count`` > 0."""
        self.odd = np.zeros(n, dtype=bool)
        """(n,) a non-finite sample is in the window (min() is then order-dependent:
        such a row is taken one by one, as the estimator object would)."""
        self.jumps = np.zeros(n, dtype=np.int64)
        self.jump_margin = np.full(n, float(jump_margin))

    def row(self, k: int) -> BankRow:
        return BankRow(self, k)

    def _window(self, k: int) -> list[tuple[float, float]]:
        """Row ``k``'s samples, oldest first, as (rtt, offset) tuples."""
        h, c, w = int(self.head[k]), int(self.count[k]), self.window
        idx = [(h + i) % w for i in range(c)]
        return list(zip(self.rtt[k, idx].tolist(), self.off[k, idx].tolist(), strict=True))

    def add_many(
        self,
        rows: np.ndarray,
        sent: np.ndarray,
        remote: np.ndarray,
        received: np.ndarray,
        kernel: Callable[..., None] | None = None,
    ) -> None:
        """:meth:`OffsetEstimator.add` of one exchange for each of ``rows`` (distinct),
        times as there (s; (k,) each). Rows with a non-finite sample (in the window or
        this one) or a negative round trip go one by one. ``kernel``: a compiled twin of
        :meth:`_add_finite` (same arguments after ``self``: the arrays, then ``rows``,
        ``rtt``, ``offset``), e.g. :func:`gcs.service.rxjit.offsets_add`."""
        rows = np.asarray(rows, dtype=np.int64)
        rtt = received - sent
        offset = remote - 0.5 * (sent + received)
        vec = ~self.odd[rows] & np.isfinite(rtt) & np.isfinite(offset) & (rtt >= 0)
        for i in np.flatnonzero(~vec).tolist():
            self.row(int(rows[i])).add(float(sent[i]), float(remote[i]), float(received[i]))
        if not vec.all():
            rows, rtt, offset = rows[vec], rtt[vec], offset[vec]
        if not rows.size:
            return
        if kernel is not None:
            kernel(*self.arrays(), rows, rtt, offset)
        else:
            self._add_finite(rows, rtt, offset)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The state a compiled :meth:`_add_finite` updates in place: rtt, off, head,
        count, est, jumps, jump_margin."""
        return self.rtt, self.off, self.head, self.count, self.est, self.jumps, self.jump_margin

    def _add_finite(self, rows: np.ndarray, rtt: np.ndarray, offset: np.ndarray) -> None:
        """:meth:`add_many`'s numpy pass: finite exchanges (round trip ``rtt`` ≥ 0 and
        ``offset``, s) of distinct rows whose windows hold only finite samples."""
        w = self.window
        head, cnt = self.head[rows], self.count[rows]
        slot = np.arange(w)
        valid = (slot[None, :] - head[:, None]) % w < cnt[:, None]
        r_rtt, r_off = self.rtt[rows], self.off[rows]
        b_rtt, b_off = _lexmin(r_rtt, r_off, valid)
        some = cnt > 0
        jump = some & (np.abs(offset - b_off) > 0.5 * (rtt + b_rtt) + self.jump_margin[rows])
        if jump.any():
            cnt = np.where(jump, 0, cnt)
            head = np.where(jump, 0, head)
            valid[jump] = False
            self.jumps[rows[jump]] += 1
        better = (cnt == 0) | (rtt < b_rtt)
        full = cnt == w
        at = np.where(full, head, (head + cnt) % w)
        k = np.arange(rows.size)
        r_rtt[k, at] = rtt
        r_off[k, at] = offset
        valid[k, at] = True
        self.rtt[rows, at] = rtt
        self.off[rows, at] = offset
        self.head[rows] = np.where(full, (head + 1) % w, head)
        self.count[rows] = np.where(full, cnt, cnt + 1)
        est = np.where(better, offset, self.est[rows])
        keep = ~better
        if keep.any():
            kv = valid[keep]
            ko, kr = r_off[keep], r_rtt[keep]
            lo = np.where(kv, ko - 0.5 * kr, -np.inf).max(axis=1)
            hi = np.where(kv, ko + 0.5 * kr, np.inf).min(axis=1)
            agree = lo <= hi
            e = est[keep]
            # min(max(est, lo), hi) as Python takes it: the second only where it wins
            e = np.where(lo > e, lo, e)
            e = np.where(hi < e, hi, e)
            e = np.where(agree, e, _lexmin(kr, ko, kv)[1])
            est[keep] = e
        self.est[rows] = est


def _lexmin(rtt: np.ndarray, off: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, min() of the valid (rtt, offset) pairs as tuples: the least round trip,
    the least offset among those (inf, inf where none is valid)."""
    m = np.where(valid, rtt, np.inf).min(axis=1)
    at = valid & (rtt == m[:, None])
    return m, np.where(at, off, np.inf).min(axis=1)


class BankRow:
    """One row of an :class:`OffsetBank` with :class:`OffsetEstimator`'s interface: each
    exchange taken by the estimator's own code (on the row's window loaded into one), so
    that the one-by-one path is the estimator's."""

    def __init__(self, bank: OffsetBank, k: int) -> None:
        self.bank = bank
        self.k = k

    @property
    def jump_margin(self) -> float:
        return float(self.bank.jump_margin[self.k])

    @jump_margin.setter
    def jump_margin(self, value: float) -> None:
        self.bank.jump_margin[self.k] = value

    @property
    def jumps(self) -> int:
        return int(self.bank.jumps[self.k])

    @property
    def _samples(self) -> deque[tuple[float, float]]:
        return deque(self.bank._window(self.k), maxlen=self.bank.window)

    def add(self, sent: float, remote: float, received: float) -> None:
        b, k = self.bank, self.k
        e = OffsetEstimator(b.window, float(b.jump_margin[k]))
        for s in b._window(k):
            e._samples.append(s)
            e._lo.append(s[1] - 0.5 * s[0])
            e._hi.append(s[1] + 0.5 * s[0])
        e._odd = bool(b.odd[k])
        e.jumps = int(b.jumps[k])
        e._est = float(b.est[k]) if b.count[k] else None
        e.add(sent, remote, received)
        c = len(e._samples)
        b.head[k] = 0
        b.count[k] = c
        b.rtt[k, :c] = [s[0] for s in e._samples]
        b.off[k, :c] = [s[1] for s in e._samples]
        b.odd[k] = e._odd
        b.jumps[k] = e.jumps
        b.est[k] = math.nan if e._est is None else e._est

    @property
    def ready(self) -> bool:
        return bool(self.bank.count[self.k])

    @property
    def offset(self) -> float:
        if not self.bank.count[self.k]:
            raise LookupError("no TIMESYNC exchange yet")
        return float(self.bank.est[self.k])

    @property
    def rtt(self) -> float:
        if not self.bank.count[self.k]:
            raise LookupError("no TIMESYNC exchange yet")
        return min(self.bank._window(self.k))[0]

    def to_local(self, remote_time: float) -> float:
        """A vehicle time stamp expressed on the local clock."""
        return remote_time - self.offset

    def reset(self) -> None:
        b, k = self.bank, self.k
        b.count[k] = b.head[k] = 0
        b.odd[k] = False
        b.est[k] = math.nan
