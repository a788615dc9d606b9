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

* up at once to one more than ``deadband`` (5 ms) above it (the mapping was provably
  wrong by that much); a nearer one is left alone: a stamp a few ms after its arrival
  harms nothing, a mapping that moves does (a sample read more promptly than any before
  it slewed agent 6's mapping up by 1.5 ms at 1 ms/s, and the formation error went
  0.012 → 0.05 m);
* down, slewed at ``slew`` (200 ppm, over the drift of an autopilot's crystal), only
  to one more than ``deadband`` below it (clock drift);
* down at once when the largest bound of the last ``step_window`` (5 s) is more than
  ``step`` (0.25 s) below it: the vehicle's clock changed (``vehicle_sim`` re-anchors
  its pacing when it falls 0.5 s behind).

Why so slow: on a loaded machine the agent reads its own samples late by milliseconds
for seconds at a time; a mapping that followed that (a 5 s window, a 2 ms deadband,
1000 ppm, raised at once) slewed down and was raised again by the next prompt sample,
±4 ms over a minute at load 20, and the formation error went 0.07 → 0.4 m with it.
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
    ``window`` of the bounds the offset follows (jumping up to one more than
    ``deadband`` above it, slewing down at ``slew`` s/s to one more than ``deadband``
    below it), ``step_window`` of those it steps down to (by ``step`` or more)."""

    def __init__(
        self,
        window: float = 30.0,
        deadband: float = 0.005,
        slew: float = 2e-4,
        step: float = 0.25,
        step_window: float = 5.0,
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
        self.raised = 0
        """Times the offset jumped up (a bound more than ``deadband`` above it)."""
        self.raised_s = 0.0
        """Total of those raises (s)."""
        self.lowered_s = 0.0
        """Total the offset came down (s), slewed or stepped."""
        self.steps = 0
        """Times the offset followed a changed vehicle clock at once."""

    def reset(self) -> None:
        """Forget the mapping (the vehicle rebooted, or its link re-synchronised)."""
        self.offset = None
        self._slow.clear()
        self._fast.clear()
        self._last = -math.inf

    def map(self, remote: float, timesync: float, arrival: float) -> float:
        """The agent-clock time of the sample taken at vehicle time ``remote`` (s) that
        arrived at agent time ``arrival``, the link's TIMESYNC offset being
        ``timesync`` (vehicle − agent, s)."""
        bound = max(remote - arrival, timesync)
        slow = self._slow.add(arrival, bound)
        fast = self._fast.add(arrival, bound)
        off = self.offset
        gap = max(0.0, arrival - self._last) if math.isfinite(self._last) else 0.0
        if off is None:
            off = bound
        elif slow - off > self.deadband:  # provably wrong by more than the deadband
            self.raised += 1
            self.raised_s += slow - off
            off = slow
        elif off - fast > self.step:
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
