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
