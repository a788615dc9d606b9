"""Time-varying delay processes τ_m(t) (Assumption 1, docs/paper.md S7).

A :class:`DelayBank` evaluates every delay class at once: ``bank.at(t)`` returns
an (M,) array of delays in seconds. Random classes are seeded and reproducible;
their knots are generated in blocks on demand, so a bank serves an unbounded run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from gcs.core.scenario import DelayClass

_BLOCK = 1024


class DelayBank:
    """All delay classes of a scenario, evaluated together.

    Each class is written as ``τ = base + amp·(1 + sin(2πft + φ)) + random(t)``:
    constant → base = bound; sinusoid → amp = bound/2; random → a piecewise-linear
    interpolation of U[0, bound] knots spaced ``knot_spacing`` apart.
    """

    def __init__(self, classes: Sequence[DelayClass]) -> None:
        self.classes = tuple(classes)
        m = len(self.classes)
        self.base = np.zeros(m)
        self.amp = np.zeros(m)
        self.omega = np.zeros(m)
        self.phase = np.zeros(m)
        self._random: list[int] = []
        for k, c in enumerate(self.classes):
            if c.model == "constant":
                self.base[k] = c.bound
            elif c.model == "sinusoid":
                self.amp[k] = c.bound / 2.0
                self.omega[k] = 2.0 * math.pi * c.frequency
                self.phase[k] = c.phase
            elif c.model == "random":
                self._random.append(k)
            else:  # pragma: no cover - the loader rejects other models
                raise ValueError(f"unknown delay model {c.model!r}")
        self._has_sin = bool(np.any(self.amp))
        self._blocks: dict[tuple[int, int], np.ndarray] = {}

    @property
    def bounds(self) -> np.ndarray:
        """h_m for every class (M,), seconds."""
        return np.array([c.bound for c in self.classes])

    @property
    def max_delay(self) -> float:
        return float(max((c.bound for c in self.classes), default=0.0))

    def _knots(self, k: int, block: int) -> np.ndarray:
        key = (k, block)
        arr = self._blocks.get(key)
        if arr is None:
            c = self.classes[k]
            rng = np.random.default_rng([c.seed, k, block])
            arr = rng.uniform(0.0, c.bound, _BLOCK + 1)
            if block > 0:  # continuity across blocks: first knot = previous block's last
                arr[0] = self._knots(k, block - 1)[-1]
            self._blocks[key] = arr
            if len(self._blocks) > 64 * max(1, len(self._random)):
                # keep memory bounded on unbounded runs: drop the oldest blocks
                for old in sorted(self._blocks)[: len(self._blocks) // 2]:
                    if old[1] < block - 1:
                        del self._blocks[old]
        return arr

    def at(self, t: float) -> np.ndarray:
        """Delays of every class at time t (s), shape (M,), each in [0, h_m]."""
        tau = self.base.copy()
        if self._has_sin:
            tau += self.amp * (1.0 + np.sin(self.omega * t + self.phase))
        for k in self._random:
            c = self.classes[k]
            pos = max(t, 0.0) / c.knot_spacing
            idx = int(pos)
            frac = pos - idx
            block, off = divmod(idx, _BLOCK)
            kn = self._knots(k, block)
            tau[k] = kn[off] * (1.0 - frac) + kn[off + 1] * frac
        return tau
