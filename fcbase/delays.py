"""The one seeded generator of random delays, shared by the control core and the emulator.

A random delay process (``model: random`` in a mission or an emulator configuration,
docs/paper.md S7) is piecewise linear between knots ``knot_spacing`` seconds apart, each
knot drawn i.i.d. from U[0, bound]. :class:`RandomKnots` draws those knots; the mission's
delay model (:class:`gcs.core.delays.DelayBank`) and the link emulator
(:class:`protocol.faults.FaultModel`) both evaluate random delays with it, so one delay
spec with one seed gives the same τ(t) in the offline simulator, in the service's injected
delays and on an emulated link.

The stream: knot ``b·BLOCK + i`` is item ``i`` of
``numpy.random.default_rng([*key, b]).uniform(0, bound, BLOCK + 1)``, except that the first
knot of block ``b > 0`` is the last item of block ``b − 1`` (continuity). A process with
its own ``seed`` has ``key = (seed, KNOTS)`` (:func:`knots_key`), wherever it is used.

Pure: numpy and the standard library, no I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["KNOTS", "KNOT_BLOCK", "RandomKnots", "derive_seed", "knots_key"]

KNOT_BLOCK = 1024
"""Knots drawn per block (102.4 s at the default 0.1 s spacing)."""
KNOTS = 7
"""The stream number of knots in a key (the emulator numbers its random features 1..7)."""
_CACHE = 4
"""Blocks kept per process: time moves forward, so memory stays bounded on unbounded runs."""


def knots_key(seed: int | None, fallback: tuple[int, ...] = ()) -> tuple[int, ...]:
    """The key of a random process: ``(seed, KNOTS)``, or ``(*fallback, KNOTS)`` unseeded.

    The emulator's fallback is ``(emulator seed, link, direction)``.
    """
    return (int(seed), KNOTS) if seed is not None else (*fallback, KNOTS)


def derive_seed(seed: int, *stream: int) -> int:
    """A seed (0 <= s < 2⁶³) derived from ``seed`` and ``stream``, e.g. a mission's seed and
    a delay class's index: random classes without their own seed stay independent."""
    state = np.random.SeedSequence([int(seed), *(int(s) for s in stream)])
    return int(state.generate_state(1, np.uint64)[0] >> np.uint64(1))


class RandomKnots:
    """τ(t) of a bounded random delay, seconds: in [0, bound], |dτ/dt| <= bound/knot_spacing.

    Args:
        bound: h, the largest delay (s, >= 0).
        knot_spacing: seconds between knots (> 0).
        key: the stream's seed key, see :func:`knots_key` (non-negative integers).

    Reads at any time are exact and reproducible; reading far back in time regenerates the
    block it needs (two short draws), it does not replay the stream.
    """

    __slots__ = ("_blocks", "bound", "key", "spacing")

    def __init__(self, bound: float, knot_spacing: float, key: tuple[int, ...]) -> None:
        if not (math.isfinite(bound) and bound >= 0):
            raise ValueError(f"random bound must be a finite number >= 0, got {bound!r}")
        if not (math.isfinite(knot_spacing) and knot_spacing > 0):
            raise ValueError(f"random knot_spacing must be > 0, got {knot_spacing!r}")
        self.bound = float(bound)
        self.spacing = float(knot_spacing)
        self.key = tuple(int(k) for k in key)
        self._blocks: dict[int, list[float]] = {}

    def _draw(self, b: int) -> list[float]:
        rng = np.random.default_rng([*self.key, b])
        return rng.uniform(0.0, self.bound, KNOT_BLOCK + 1).tolist()

    def _block(self, b: int) -> list[float]:
        arr = self._blocks.get(b)
        if arr is None:
            # Each block draws BLOCK + 1 knots so it interpolates up to its end on its own;
            # its first knot is its predecessor's last draw (never overwritten itself).
            arr = self._draw(b)
            if b > 0:
                prev = self._blocks.get(b - 1)
                arr[0] = prev[-1] if prev is not None else self._draw(b - 1)[-1]
            if len(self._blocks) >= _CACHE:
                del self._blocks[max(self._blocks, key=lambda k: abs(k - b))]
            self._blocks[b] = arr
        return arr

    def at(self, t: float) -> float:
        """τ(t), seconds; times before 0 read τ(0)."""
        pos = max(t, 0.0) / self.spacing
        idx = int(pos)
        frac = pos - idx
        block, off = divmod(idx, KNOT_BLOCK)
        kn = self._block(block)
        return kn[off] * (1.0 - frac) + kn[off + 1] * frac
