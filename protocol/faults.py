"""Link faults as pure models: delay, jitter, loss, duplication, reordering, outages.

No I/O, no asyncio, no clock. A :class:`FaultModel` is told that a packet arrived at
time ``t`` (seconds on the emulator's sim-time clock) and answers with what the packet
turns into: a list of ``(deliver_time, payload)``, empty when it is dropped, two entries
when it is duplicated. A :class:`Channel` adds the in-flight queue (a heap ordered by
delivery time) and the reordering count, so one direction of a link can be simulated
packet by packet without a socket; :mod:`protocol.linkemu` only moves the bytes.

The pieces of one direction, in the order a packet meets them:

1. outage windows ``[start, end)``: every packet arriving inside one is dropped;
2. loss: Bernoulli with probability ``loss``, or a Gilbert–Elliott chain (``burst``)
   that switches between a good state (loss ``loss``) and a bad one (loss ``loss_bad``);
3. duplication with probability ``duplicate``; the copy gets its own delay draw;
4. delay = ``scale`` × (delay model at t + jitter + ``reorder_extra`` with probability
   ``reorder``); with ``fifo`` no packet is delivered before one that arrived earlier.

Randomness: every feature draws from its own numpy Generator seeded from
``(seed, link, direction, feature)``, so a run is reproducible, and switching one feature
on does not change what another one does (the same packets are lost with or without
duplication).
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from fcbase.delays import RandomKnots, knots_key
from fcbase.errors import ConfigError

__all__ = [
    "DOWNLINK",
    "UPLINK",
    "Channel",
    "ConstantDelay",
    "DelayModel",
    "DelayStats",
    "DelaySummary",
    "DirectionFaults",
    "FaultModel",
    "FaultStats",
    "GilbertElliott",
    "Jitter",
    "RandomDelay",
    "SinusoidDelay",
    "TraceDelay",
    "UniformDelay",
    "constant",
    "random",
    "sinusoid",
    "trace",
    "uniform",
]

DOWNLINK = 0
"""Direction index of vehicle → ground station traffic (part of the seed)."""
UPLINK = 1
"""Direction index of ground station → vehicle traffic."""

# Feature numbers in the seed: one Generator per feature, see the module docstring.
_LOSS, _BURST, _DUPLICATE, _JITTER, _REORDER, _DELAY = range(1, 7)  # 7: fcbase.delays.KNOTS
_DRAW_BLOCK = 1024


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _finite_nonneg(value: float, name: str) -> None:
    _check(
        math.isfinite(value) and value >= 0, f"{name} must be a finite number >= 0, got {value!r}"
    )


def _probability(value: float, name: str) -> None:
    _check(0.0 <= value <= 1.0, f"{name} must be a probability in [0, 1], got {value!r}")


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.4g} ms"


# -- delay models ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ConstantDelay:
    """τ(t) = value, seconds."""

    value: float

    def __post_init__(self) -> None:
        _finite_nonneg(self.value, "constant delay")

    def describe(self) -> str:
        return f"constant {_ms(self.value)}"


@dataclass(frozen=True, slots=True)
class SinusoidDelay:
    """τ(t) = bound/2 · (1 + sin(2π·frequency·t + phase)), in [0, bound] s (docs/paper.md S7)."""

    bound: float
    frequency: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        _finite_nonneg(self.bound, "sinusoid bound")
        _finite_nonneg(self.frequency, "sinusoid frequency")
        _check(math.isfinite(self.phase), f"sinusoid phase must be finite, got {self.phase!r}")

    def describe(self) -> str:
        return f"sinusoid bound {_ms(self.bound)}, {self.frequency:g} Hz, phase {self.phase:g} rad"


@dataclass(frozen=True, slots=True)
class RandomDelay:
    """Bounded random delay: piecewise-linear between knots drawn i.i.d. from U[0, bound].

    Knots are ``knot_spacing`` seconds apart, so τ is continuous with |dτ/dt| ≤
    bound/knot_spacing. With ``seed`` given the process depends on that seed only (the
    same delay wherever it is used, a mission's delay model included: both draw with
    :class:`fcbase.delays.RandomKnots`); without, on the emulator's (seed, link, direction).
    """

    bound: float
    knot_spacing: float = 0.1
    seed: int | None = None

    def __post_init__(self) -> None:
        _finite_nonneg(self.bound, "random bound")
        _check(
            math.isfinite(self.knot_spacing) and self.knot_spacing > 0,
            f"random knot_spacing must be a finite number > 0, got {self.knot_spacing!r}",
        )
        _check(self.seed is None or self.seed >= 0, f"random seed must be >= 0, got {self.seed!r}")

    def describe(self) -> str:
        seed = "" if self.seed is None else f", seed {self.seed}"
        return f"random bound {_ms(self.bound)}, knots every {self.knot_spacing:g} s{seed}"


@dataclass(frozen=True, slots=True)
class UniformDelay:
    """Independent per packet: τ ~ U[lo, hi] s (delays that differ reorder packets)."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        _finite_nonneg(self.lo, "uniform lo")
        _finite_nonneg(self.hi, "uniform hi")
        _check(self.lo <= self.hi, f"uniform needs lo <= hi, got [{self.lo}, {self.hi}]")

    def describe(self) -> str:
        return f"uniform [{_ms(self.lo)}, {_ms(self.hi)}]"


@dataclass(frozen=True, slots=True)
class TraceDelay:
    """A recorded delay trace, linearly interpolated.

    ``times`` strictly increasing (s), ``delays`` (s, >= 0) of the same length. Before the
    first point the first delay holds; after the last one the last delay holds, or with
    ``loop`` the trace repeats with period ``times[-1] - times[0]``.
    """

    times: tuple[float, ...]
    delays: tuple[float, ...]
    loop: bool = False

    def __post_init__(self) -> None:
        _check(len(self.times) >= 1, "a delay trace needs at least one point")
        _check(
            len(self.times) == len(self.delays),
            f"a delay trace needs as many delays as times ({len(self.delays)} != "
            f"{len(self.times)})",
        )
        for i, (t, d) in enumerate(zip(self.times, self.delays, strict=True)):
            _check(math.isfinite(t), f"trace point {i}: time must be finite, got {t!r}")
            _finite_nonneg(d, f"trace point {i}: delay")
            if i:
                _check(
                    t > self.times[i - 1],
                    f"trace point {i}: times must increase ({t!r} after {self.times[i - 1]!r})",
                )

    def describe(self) -> str:
        span = self.times[-1] - self.times[0]
        end = ", looped" if self.loop else ""
        return (
            f"trace of {len(self.times)} points over {span:g} s, "
            f"{_ms(min(self.delays))}..{_ms(max(self.delays))}{end}"
        )


DelayModel = ConstantDelay | SinusoidDelay | RandomDelay | UniformDelay | TraceDelay


def constant(value: float) -> ConstantDelay:
    """A constant delay of ``value`` seconds."""
    return ConstantDelay(float(value))


def sinusoid(bound: float, frequency: float, phase: float = 0.0) -> SinusoidDelay:
    """bound/2 · (1 + sin(2π·frequency·t + phase)) seconds."""
    return SinusoidDelay(float(bound), float(frequency), float(phase))


def random(bound: float, knot_spacing: float = 0.1, seed: int | None = None) -> RandomDelay:
    """Bounded, smooth random delay in [0, bound] s (see :class:`RandomDelay`)."""
    return RandomDelay(float(bound), float(knot_spacing), seed)


def uniform(lo: float, hi: float) -> UniformDelay:
    """A delay drawn independently per packet from U[lo, hi] seconds."""
    return UniformDelay(float(lo), float(hi))


def trace(times: object, delays: object, loop: bool = False) -> TraceDelay:
    """A recorded trace: delay ``delays[i]`` (s) at time ``times[i]`` (s), interpolated."""
    ts = tuple(float(t) for t in times)  # type: ignore[attr-defined]
    ds = tuple(float(d) for d in delays)  # type: ignore[attr-defined]
    return TraceDelay(ts, ds, bool(loop))


# -- the other faults --------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Jitter:
    """Extra i.i.d. delay per packet, seconds, never negative.

    ``uniform``: U[0, bound]. ``normal``: N(mean, std²) truncated at 0 (redrawn while
    negative), so ``mean`` must be >= 0.
    """

    kind: Literal["uniform", "normal"] = "uniform"
    bound: float = 0.0
    std: float = 0.0
    mean: float = 0.0

    def __post_init__(self) -> None:
        _check(self.kind in ("uniform", "normal"), f"unknown jitter kind {self.kind!r}")
        _finite_nonneg(self.bound, "jitter bound")
        _finite_nonneg(self.std, "jitter std")
        _finite_nonneg(self.mean, "jitter mean")

    @property
    def active(self) -> bool:
        return (self.bound if self.kind == "uniform" else self.std + self.mean) > 0

    def describe(self) -> str:
        if self.kind == "uniform":
            return f"jitter U[0, {_ms(self.bound)}]"
        return f"jitter N({_ms(self.mean)}, {_ms(self.std)}) truncated at 0"


@dataclass(frozen=True, slots=True)
class GilbertElliott:
    """Two-state burst loss, one transition per packet.

    Before each packet the chain moves good → bad with ``p_good_to_bad`` or bad → good with
    ``p_bad_to_good``; the packet is then lost with the good state's probability (the
    direction's ``loss``) or with ``loss_bad``. Mean stay in the bad state 1/p_bad_to_good
    packets; fraction of packets in the bad state p_gb / (p_gb + p_bg).
    """

    p_good_to_bad: float
    p_bad_to_good: float
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        _probability(self.p_good_to_bad, "burst p_good_to_bad")
        _probability(self.p_bad_to_good, "burst p_bad_to_good")
        _probability(self.loss_bad, "burst loss_bad")
        _check(self.p_bad_to_good > 0, "burst p_bad_to_good must be > 0 (else bad is forever)")

    def describe(self) -> str:
        return (
            f"burst loss (Gilbert–Elliott: good→bad {self.p_good_to_bad:g}, "
            f"bad→good {self.p_bad_to_good:g}, loss in bad {self.loss_bad:g}; "
            f"mean bad run {1 / self.p_bad_to_good:.3g} packets)"
        )


@dataclass(frozen=True, slots=True)
class DirectionFaults:
    """Every fault of one direction of one link; the default is a transparent link.

    Times are seconds on the emulator's sim-time clock; ``outages`` are ``[start, end)``
    windows (they are sorted and merged here).
    """

    delay: DelayModel = ConstantDelay(0.0)
    jitter: Jitter | None = None
    loss: float = 0.0
    burst: GilbertElliott | None = None
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_extra: float = 0.0
    fifo: bool = False
    outages: tuple[tuple[float, float], ...] = ()
    scale: float = 1.0

    def __post_init__(self) -> None:
        _probability(self.loss, "loss")
        _probability(self.duplicate, "duplicate")
        _probability(self.reorder, "reorder")
        _finite_nonneg(self.reorder_extra, "reorder_extra")
        _finite_nonneg(self.scale, "scale")
        _check(
            self.reorder == 0 or self.reorder_extra > 0,
            "reorder > 0 needs reorder_extra > 0 (the delay added to a reordered packet)",
        )
        merged: list[tuple[float, float]] = []
        for i, window in enumerate(sorted((float(a), float(b)) for a, b in self.outages)):
            start, end = window
            _check(
                math.isfinite(start) and start >= 0 and end > start,
                f"outage {i}: expected [start, end) with 0 <= start < end, got {list(window)}",
            )
            if merged and start <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(end, merged[-1][1]))
            else:
                merged.append(window)
        object.__setattr__(self, "outages", tuple(merged))

    @property
    def transparent(self) -> bool:
        """True when this direction changes nothing (no delay, loss, outage...)."""
        return self.describe() == ""

    def describe(self) -> str:
        """One line for the start-up log; empty for a transparent direction."""
        parts: list[str] = []
        d = self.delay
        if not (isinstance(d, ConstantDelay) and d.value == 0):
            parts.append("delay " + d.describe())
        if self.jitter is not None and self.jitter.active:
            parts.append(self.jitter.describe())
        if self.scale != 1 and parts:
            parts.append(f"delays ×{self.scale:g}")
        if self.burst is not None:
            parts.append(self.burst.describe())
        if self.loss:
            parts.append(f"loss {self.loss:.4g}" + (" in good state" if self.burst else ""))
        if self.duplicate:
            parts.append(f"duplicate {self.duplicate:.4g}")
        if self.reorder:
            parts.append(f"reorder {self.reorder:.4g} (+{_ms(self.reorder_extra)})")
        if self.fifo and parts:
            parts.append("fifo")
        if self.outages:
            windows = ", ".join(f"[{a:g}, {b:g})" for a, b in self.outages)
            parts.append(f"outages {windows} s")
        return ", ".join(parts)


# -- statistics --------------------------------------------------------------------------
_HIST_LO = -6  # log10 of the smallest resolved delay (1 µs); smaller ones go in bin 0
_HIST_PER_DECADE = 100
_HIST_BINS = 9 * _HIST_PER_DECADE + 2  # 1 µs .. 1000 s, plus under- and overflow


@dataclass(frozen=True, slots=True)
class DelaySummary:
    """Delays of forwarded packets, seconds (NaN when there were none)."""

    count: int
    mean: float
    min: float
    max: float
    p50: float
    p99: float


class DelayStats:
    """Bounded-memory delay statistics: count, sum, min, max and a log histogram.

    The histogram has 100 bins per decade from 1 µs to 1000 s, so quantiles are good to
    about 2.3 % (and exact when every sample falls in one bin, thanks to min/max clamping).
    """

    __slots__ = ("count", "hist", "max", "min", "total")

    def __init__(self) -> None:
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf
        self.hist = [0] * _HIST_BINS

    def add(self, delay: float) -> None:
        self.count += 1
        self.total += delay
        self.min = min(self.min, delay)
        self.max = max(self.max, delay)
        if delay <= 1e-6:
            i = 0
        else:
            i = min(_HIST_BINS - 1, 1 + int((math.log10(delay) - _HIST_LO) * _HIST_PER_DECADE))
        self.hist[i] += 1

    def quantile(self, q: float) -> float:
        """The q-quantile (0 <= q <= 1), seconds; NaN without samples."""
        if not self.count:
            return math.nan
        rank = q * self.count
        seen, i = 0, 0
        for i, n in enumerate(self.hist):  # noqa: B007 (i is the answer)
            seen += n
            if n and seen >= rank:
                break
        value = 0.0 if i == 0 else 10.0 ** (_HIST_LO + (i - 0.5) / _HIST_PER_DECADE)
        return min(max(value, self.min), self.max)

    def summary(self) -> DelaySummary:
        if not self.count:
            nan = math.nan
            return DelaySummary(0, nan, nan, nan, nan, nan)
        return DelaySummary(
            self.count,
            self.total / self.count,
            self.min,
            self.max,
            self.quantile(0.5),
            self.quantile(0.99),
        )


@dataclass(slots=True)
class FaultStats:
    """Counters of one direction (mutable; read them, do not write them).

    Every received packet is either dropped (loss, outage, queue) or forwarded, and a
    duplicated packet is forwarded twice, so
    ``received == forwarded - duplicated + dropped_loss + dropped_outage + dropped_queue``.
    """

    received: int = 0
    forwarded: int = 0
    """Copies scheduled for delivery (duplicates included)."""
    dropped_loss: int = 0
    dropped_outage: int = 0
    dropped_queue: int = 0
    """Dropped because the in-flight queue was full (counted by :class:`Channel`)."""
    duplicated: int = 0
    reordered: int = 0
    """Packets delivered after a later-sent one (RFC 4737; counted by :class:`Channel`)."""
    delay: DelayStats = field(default_factory=DelayStats)

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_outage + self.dropped_queue

    def balanced(self) -> bool:
        """The accounting identity in the class docstring."""
        return self.received == self.forwarded - self.duplicated + self.dropped


# -- the model ---------------------------------------------------------------------------
class _Draws:
    """Uniform [0, 1) or standard normal draws from one Generator, pre-drawn in blocks."""

    __slots__ = ("_buf", "_i", "_make")

    def __init__(self, rng: np.random.Generator, *, normal: bool = False) -> None:
        self._make: Callable[[int], np.ndarray] = rng.standard_normal if normal else rng.random
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._make(_DRAW_BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(list(key))


def _delay_function(spec: DelayModel, key: tuple[int, ...]) -> Callable[[float], float]:
    """τ(t) for ``spec``; random per-packet models draw from their own stream."""
    if isinstance(spec, ConstantDelay):
        value = spec.value
        return lambda t: value
    if isinstance(spec, SinusoidDelay):
        half, omega, phase = spec.bound / 2.0, 2.0 * math.pi * spec.frequency, spec.phase
        return lambda t: half * (1.0 + math.sin(omega * t + phase))
    if isinstance(spec, RandomDelay):
        return RandomKnots(spec.bound, spec.knot_spacing, knots_key(spec.seed, key)).at
    if isinstance(spec, UniformDelay):
        lo, width, draws = spec.lo, spec.hi - spec.lo, _Draws(_rng(*key, _DELAY))
        return lambda t: lo + width * draws.next()
    if isinstance(spec, TraceDelay):
        return _trace_function(spec)
    raise ConfigError(f"unknown delay model {spec!r}")  # pragma: no cover


def _trace_function(spec: TraceDelay) -> Callable[[float], float]:
    times, delays = spec.times, spec.delays
    t0, t1 = times[0], times[-1]
    period = t1 - t0

    def at(t: float) -> float:
        if t <= t0:
            return delays[0]
        if t >= t1:
            if not (spec.loop and period > 0):
                return delays[-1]
            t = t0 + math.fmod(t - t0, period)
        i = bisect.bisect_right(times, t)
        ta, tb = times[i - 1], times[i]
        return delays[i - 1] + (delays[i] - delays[i - 1]) * (t - ta) / (tb - ta)

    return at


class FaultModel:
    """What one direction of a link does to each packet (pure: no I/O, no clock).

    Args:
        faults: the direction's configuration.
        seed: the emulator's seed (>= 0).
        link: link number (vehicle k = 1..N), part of the seed.
        direction: :data:`DOWNLINK` or :data:`UPLINK`, part of the seed.
    """

    def __init__(
        self, faults: DirectionFaults, *, seed: int = 0, link: int = 0, direction: int = DOWNLINK
    ) -> None:
        _check(seed >= 0 and link >= 0 and direction >= 0, "seed, link and direction are >= 0")
        self.faults = faults
        self.stats = FaultStats()
        key = (int(seed), int(link), int(direction))
        f = faults
        self._delay = _delay_function(f.delay, key)
        self._loss = _Draws(_rng(*key, _LOSS)) if f.loss or f.burst else None
        self._burst = _Draws(_rng(*key, _BURST)) if f.burst else None
        self._bad = False
        self._dup = _Draws(_rng(*key, _DUPLICATE)) if f.duplicate else None
        self._reorder = _Draws(_rng(*key, _REORDER)) if f.reorder else None
        j = f.jitter
        self._jitter: _Draws | None = None
        if j is not None and j.active:
            self._jitter = _Draws(_rng(*key, _JITTER), normal=j.kind == "normal")
        self._outage_starts = [a for a, _ in f.outages]
        self._last_delivery = -math.inf

    def in_outage(self, t: float) -> bool:
        """True when ``t`` (s) falls inside an outage window."""
        i = bisect.bisect_right(self._outage_starts, t) - 1
        return i >= 0 and t < self.faults.outages[i][1]

    def _lost(self) -> bool:
        f = self.faults
        p = f.loss
        if self._burst is not None:
            ge = f.burst
            assert ge is not None
            u = self._burst.next()
            if self._bad:
                self._bad = u >= ge.p_bad_to_good
            else:
                self._bad = u < ge.p_good_to_bad
            if self._bad:
                p = ge.loss_bad
        return self._loss is not None and p > 0 and self._loss.next() < p

    def _extra_delay(self) -> float:
        f = self.faults
        extra = 0.0
        jit = self._jitter
        if jit is not None:
            j = f.jitter
            assert j is not None
            if j.kind == "uniform":
                extra = j.bound * jit.next()
            else:
                extra = -1.0
                while extra < 0:
                    extra = j.mean + j.std * jit.next()
        if self._reorder is not None and self._reorder.next() < f.reorder:
            extra += f.reorder_extra
        return extra

    def process(self, t: float, payload: bytes) -> list[tuple[float, bytes]]:
        """The deliveries a packet arriving at ``t`` (s) turns into: ``[(deliver_time, payload)]``.

        Empty when dropped; two entries (original first) when duplicated. Delivery times
        are >= ``t`` and, with ``fifo``, never before an earlier packet's.
        """
        st = self.stats
        st.received += 1
        if self._outage_starts and self.in_outage(t):
            st.dropped_outage += 1
            return []
        if self._loss is not None and self._lost():
            st.dropped_loss += 1
            return []
        copies = 2 if self._dup is not None and self._dup.next() < self.faults.duplicate else 1
        f = self.faults
        out: list[tuple[float, bytes]] = []
        for _ in range(copies):
            delay = self._delay(t)
            if self._jitter is not None or self._reorder is not None:
                delay += self._extra_delay()
            deliver = t + f.scale * delay
            if deliver < self._last_delivery:
                if f.fifo:
                    deliver = self._last_delivery
            else:
                self._last_delivery = deliver
            st.delay.add(deliver - t)
            out.append((deliver, payload))
        st.forwarded += copies
        st.duplicated += copies - 1
        return out


class Channel:
    """One direction of a link, simulated: a :class:`FaultModel` and its in-flight queue.

    ``send(t, payload)`` when a packet arrives; ``pop_due(t)`` returns, in delivery order,
    the payloads whose delivery time is ``<= t``; ``next_due()`` says when to ask again.
    At most ``queue_limit`` packets are in flight; more are dropped (``dropped_queue``).
    """

    def __init__(
        self,
        faults: DirectionFaults,
        *,
        seed: int = 0,
        link: int = 0,
        direction: int = DOWNLINK,
        queue_limit: int = 4096,
    ) -> None:
        _check(queue_limit >= 1, f"queue_limit must be >= 1, got {queue_limit!r}")
        self.model = FaultModel(faults, seed=seed, link=link, direction=direction)
        self.stats = self.model.stats
        self.queue_limit = queue_limit
        # (deliver_time, arrival number, copy number, payload): the first three are unique,
        # so payloads are never compared.
        self._heap: list[tuple[float, int, int, bytes]] = []
        self._arrivals = 0
        self._max_delivered = -1

    def __len__(self) -> int:
        """Copies in flight."""
        return len(self._heap)

    def send(self, t: float, payload: bytes) -> int:
        """A packet arrives at ``t`` (s); returns how many copies were scheduled (0, 1, 2)."""
        if len(self._heap) >= self.queue_limit:
            self.stats.received += 1
            self.stats.dropped_queue += 1
            return 0
        seq = self._arrivals
        self._arrivals += 1
        out = self.model.process(t, payload)
        for copy, (deliver, data) in enumerate(out):
            heapq.heappush(self._heap, (deliver, seq, copy, data))
        return len(out)

    def next_due(self) -> float | None:
        """Delivery time of the next copy in flight (s), or None."""
        return self._heap[0][0] if self._heap else None

    def pop_due(self, t: float) -> list[bytes]:
        """Payloads due by ``t`` (s), in delivery order (ties: arrival order)."""
        heap = self._heap
        out: list[bytes] = []
        while heap and heap[0][0] <= t:
            _, seq, copy, data = heapq.heappop(heap)
            if seq < self._max_delivered and copy == 0:
                self.stats.reordered += 1
            elif seq > self._max_delivered:
                self._max_delivered = seq
            out.append(data)
        return out
