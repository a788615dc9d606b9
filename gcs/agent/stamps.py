"""The agent's stamps of its own vehicle's samples: one steady mapping of the vehicle's
clock onto the agent's, bounded by causality.

Why not the link's TIMESYNC offset alone: the stamps an agent publishes are what every
neighbour's law and the moving frame P0(s) are evaluated at, and at the paper's 50 m/s a
stamp that moves by 1 ms moves the vehicle 5 cm along its track. A constant error in an
agent's mapping is harmless (its own row, its neighbours' rows and the record all see
the one shifted time line); a mapping that *moves* is a jump of the vehicle's position
that the law then steers out over the speed loop's τ_v = 10 s. TIMESYNC against a
vehicle whose clock ticks in steps (``vehicle_sim`` answers with its sim time, a
multiple of the mission's Δt) gives an offset up to Δt below the true one, and a
different one whenever the estimate's exchange changes: measured at Δt = 0.1 s, the
estimates wandered over 78 ms in 20 s, every sample was mapped 8–97 ms *after* it
arrived, and the agents' measured delays came out below the delays the path held
(docs/agents.md).

:class:`OwnStamps` keeps the offset (vehicle clock − agent clock, s) at the largest of
two lower bounds, held steady:

* causality: a sample arrived after it was taken, so offset ≥ its vehicle time − its
  arrival time, for every sample;
* the TIMESYNC estimate (a lower bound against a stepped clock; the estimate itself
  against a continuous one, where it is the better of the two: a one-way latency of
  tens of ms is not in it).

The offset follows the largest bound of the last ``window`` (30 s):

* up: at once before the mission flies (:meth:`OwnStamps.hold_steady`), and in flight
  only past ``step`` (0.25 s); past ``deadband`` (20 ms) it is slewed at ``slew``
  (100 ppm, 5 mm/s at 50 m/s); nearer, left alone: a stamp some ms after its arrival
  harms nothing, a mapping that moves does;
* down: slewed at ``slew`` past the deadband (an autopilot's crystal drifts well under
  100 ppm); at once when every sample of the last ``step_window`` (20 s) of arrivals
  was more than ``step`` late: the vehicle's clock changed (``vehicle_sim`` re-anchors
  its pacing when it falls 0.5 s behind; every agent of its fleet sees that at once).
  Not when the agent itself fell behind for seconds: its reads are then late, not the
  vehicle's clock (measured with a 5 s window: an agent that skipped 50 ticks at load 14
  stepped its mapping 0.63 s down, and the fleet's error went from 0.05 m to 4.2 m).

Why so slow: on a loaded machine the agent reads its own samples late by milliseconds
for seconds at a time; a mapping that followed that (a 5 s window, a 2 ms deadband,
1000 ppm, raised at once) slewed down and was raised again by the next prompt sample,
±4 ms over a minute at load 20, and the formation error went 0.07 → 0.4 m with it; one
slewed up at 1 ms/s to every better bound moved agent 6's by 1.5 ms in 10 s, and the
error went 0.012 → 0.05 m; with a 5 ms deadband and 200 ppm the error of one run stayed
at 0.05 m for the last 20 s (1 cm/s of apparent speed while a mapping slewed).
"""

from __future__ import annotations

import math
from collections import deque


class _SlidingMax:
    """The largest value of the last ``window`` s (monotone deque: O(1) amortised)."""

    def __init__(self, window: float) -> None:
        self.window = float(window)
        self._q: deque[tuple[float, float]] = deque()

    def add(self, t: float, value: float) -> float:
        q = self._q
        while q and q[-1][1] <= value:
            q.pop()
        q.append((t, value))
        while q[0][0] < t - self.window:
            q.popleft()
        return q[0][1]

    def clear(self) -> None:
        self._q.clear()

    def restart_from(self, other: _SlidingMax) -> None:
        """Keep only what ``other`` (a shorter window) holds: the older values describe
        a clock that is gone."""
        self._q = deque(other._q)


class OwnStamps:
    """Maps the own vehicle's clock readings onto the agent's clock (s). Times in s:
    ``window`` of the bounds the offset follows (slewing at ``slew`` s/s to within
    ``deadband`` of their largest, jumping to it before :meth:`hold_steady` and when it
    is ``step`` above), ``step_window`` of those it steps down to (by ``step`` or
    more)."""

    def __init__(
        self,
        window: float = 30.0,
        deadband: float = 0.02,
        slew: float = 1e-4,
        step: float = 0.25,
        step_window: float = 20.0,
    ) -> None:
        if not (window > 0 and step_window > 0 and deadband >= 0 and slew >= 0 and step > deadband):
            raise ValueError(
                "OwnStamps needs window, step_window > 0, deadband >= 0, slew >= 0, step > deadband"
            )
        self.deadband = float(deadband)
        self.slew = float(slew)
        self.step = float(step)
        self._slow = _SlidingMax(window)
        self._fast = _SlidingMax(step_window)
        self.offset: float | None = None
        """Vehicle clock − agent clock (s) in force; None before the first sample."""
        self._last = -math.inf
        self._late_since: float | None = None
        self.steady = False
        """Set once the mapping must not jump (:meth:`hold_steady`: the mission flies)."""
        self.raised = 0
        """Times the offset jumped up."""
        self.raised_s = 0.0
        """Total the offset went up (s), jumped or slewed."""
        self.lowered_s = 0.0
        """Total the offset came down (s), slewed or stepped."""
        self.steps = 0
        """Times the offset followed a changed vehicle clock at once."""

    def hold_steady(self) -> None:
        """From now on raise the offset slewed (unless by more than ``step``): before
        the mission flies a jump costs nothing and finds the best bound at once, in
        flight it is a jump of the vehicle along its track."""
        self.steady = True

    def reset(self) -> None:
        """Forget the mapping (the vehicle rebooted, or its link re-synchronised)."""
        self.offset = None
        self._slow.clear()
        self._fast.clear()
        self._last = -math.inf
        self._late_since = None

    def map(self, remote: float, timesync: float, arrival: float) -> float:
        """The agent-clock time of the sample taken at vehicle time ``remote`` (s) that
        arrived at agent time ``arrival``, the link's TIMESYNC offset being
        ``timesync`` (vehicle − agent, s)."""
        bound = max(remote - arrival, timesync)
        slow = self._slow.add(arrival, bound)
        fast = self._fast.add(arrival, bound)
        off = self.offset
        if off is not None and bound < off - self.step:
            # a run of late samples: the clock changed only if it lasts (a process that
            # stalled reads its backlog late in one burst, then prompt samples again)
            if self._late_since is None:
                self._late_since = arrival
        else:
            self._late_since = None
        gap = max(0.0, arrival - self._last) if math.isfinite(self._last) else 0.0
        if off is None:
            off = bound
        elif slow - off > (self.step if self.steady else 0.0):  # provably wrong: at once
            self.raised += 1
            self.raised_s += slow - off
            off = slow
        elif slow - off > self.deadband:  # in flight: slewed, so the track does not jump
            up = min(slow - off - self.deadband, self.slew * gap)
            self.raised_s += up
            off += up
        elif (
            self._late_since is not None
            and arrival - self._late_since >= self._fast.window
            and off - fast > self.step
        ):
            self._late_since = None
            self.steps += 1
            self.lowered_s += off - fast
            off = fast
            self._slow.restart_from(self._fast)
        elif off - slow > self.deadband:
            down = min(off - slow - self.deadband, self.slew * gap)
            self.lowered_s += down
            off -= down
        self.offset = off
        self._last = arrival
        return remote - off

    def as_dict(self) -> dict:
        """The status figures (``own_clock`` of the agent's status)."""
        return {
            "offset_s": self.offset,
            "raised": self.raised,
            "raised_s": self.raised_s,
            "lowered_s": self.lowered_s,
            "steps": self.steps,
        }
