"""Time-varying delay processes τ_m(t) (Assumption 1, docs/paper.md S7).

A :class:`DelayBank` evaluates every delay class at once: ``bank.at(t)`` returns
an (M,) array of delays in seconds. Random classes are seeded and reproducible:
they are drawn by :class:`fcbase.delays.RandomKnots`, the generator of the link emulator,
so a class with seed s gives the same τ(t) here and on an emulated link. Knots are
generated in blocks on demand, so a bank serves an unbounded run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fcbase.delays import RandomKnots, knots_key
from gcs.core.scenario import DelayClass


class DelayBank:
    """All delay classes of a scenario, evaluated together.

    Each class is written as ``τ = base + amp·(1 + sin(2πft + φ)) + random(t)``:
    constant → base = bound; sinusoid → amp = bound/2; random → a piecewise-linear
    interpolation of U[0, bound] knots spaced ``knot_spacing`` apart, keyed by the class's
    seed only (:func:`fcbase.delays.knots_key`).
    """

    def __init__(self, classes: Sequence[DelayClass]) -> None:
        self.classes = tuple(classes)
        m = len(self.classes)
        self.base = np.zeros(m)
        self.amp = np.zeros(m)
        self.omega = np.zeros(m)
        self.phase = np.zeros(m)
        self._random: list[tuple[int, RandomKnots]] = []
        for k, c in enumerate(self.classes):
            if c.model == "constant":
                self.base[k] = c.bound
            elif c.model == "sinusoid":
                self.amp[k] = c.bound / 2.0
                self.omega[k] = 2.0 * math.pi * c.frequency
                self.phase[k] = c.phase
            elif c.model == "random":
                knots = RandomKnots(c.bound, c.knot_spacing, knots_key(c.seed))
                self._random.append((k, knots))
            else:  # pragma: no cover - the loader rejects other models
                raise ValueError(f"unknown delay model {c.model!r}")
        self._has_sin = bool(np.any(self.amp))

    @property
    def bounds(self) -> np.ndarray:
        """h_m for every class (M,), seconds."""
        return np.array([c.bound for c in self.classes])

    @property
    def max_delay(self) -> float:
        return float(max((c.bound for c in self.classes), default=0.0))

    def at(self, t: float) -> np.ndarray:
        """Delays of every class at time t (s), shape (M,), each in [0, h_m]."""
        tau = self.base.copy()
        if self._has_sin:
            tau += self.amp * (1.0 + np.sin(self.omega * t + self.phase))
        for k, knots in self._random:
            tau[k] = knots.at(t)
        return tau
