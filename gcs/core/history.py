"""State history on a uniform time grid, read at arbitrary past times (NOTES S7).

A ring buffer of exact plant samples (positions and velocities). Positions are
read by cubic Hermite interpolation using the stored velocities, velocities
linearly. Before the first sample the initial function of NOTES S7 applies:
straight-line flight, ξ(s) = ξ(0) + s·ζ(0), ζ(s) = ζ(0).

Time is kept as an integer step count k (t = k·dt), so grid lookups never suffer
from floating-point drift.
"""

from __future__ import annotations

import numpy as np


class History:
    """Ring buffer of the fleet's (n, 6) states x, y, z, v_x, v_y, v_z on the grid k·dt.

    Args:
        initial: (n, 6) state at step 0.
        dt: grid spacing (s).
        horizon: the oldest age (s) that will be read; the buffer keeps enough rows.

    Layout: ``size`` ring rows plus one extra row that mirrors row 0, so the sample
    after any ring row r is always at flat row r + 1 (no second modulo on reads).
    """

    def __init__(self, initial: np.ndarray, dt: float, horizon: float) -> None:
        initial = np.asarray(initial, dtype=float)
        self.dt = float(dt)
        self.size = int(np.ceil(horizon / dt)) + 3
        self.n = initial.shape[0]
        self.buf = np.empty((self.size + 1, self.n, 6))
        self._flat = self.buf.reshape(-1, 6)
        self._pair_offsets = np.array([0.0, self.n])
        self._poly = hermite_poly(self.dt)
        self.k = 0
        self.max_age = (self.size - 3) * self.dt
        # initial function for t < 0: straight-line flight (rows k = -size+1 .. 0)
        for back in range(self.size):
            row = (-back) % self.size
            self.buf[row, :, :3] = initial[:, :3] - back * dt * initial[:, 3:]
            self.buf[row, :, 3:] = initial[:, 3:]
        self.buf[self.size] = self.buf[0]

    @property
    def now(self) -> float:
        return self.k * self.dt

    def push(self, state: np.ndarray) -> None:
        """Append the (n, 6) state at step k + 1."""
        self.k += 1
        row = self.k % self.size
        self.buf[row] = state
        if row == 0:
            self.buf[self.size] = state

    def read(self, ages: np.ndarray, who: np.ndarray) -> np.ndarray:
        """States of vehicles ``who`` (E,) as of ``ages`` (E,) seconds before now.

        Returns (E, 6). Ages must be ≥ 0; ages beyond the horizon are clipped to it.
        """
        steps = np.minimum(ages, self.max_age) / self.dt
        back = np.ceil(steps)
        # the sample time (k − steps)·dt lies between grid rows k0 = k − back and k0 + 1;
        # θ is the fraction past k0. At age 0, θ = 0 and row k0 + 1 (not yet written)
        # gets weight 0; every row holds finite values, so it contributes nothing.
        theta = back - steps
        i0 = ((self.k - back) % self.size) * self.n + who
        idx = (i0[:, None] + self._pair_offsets).astype(np.intp)  # rows k0 and k0 + 1
        pair = self._flat.take(idx, axis=0)  # (E, 2, 6)
        return hermite_pairs(pair, theta, self._poly)


_POWERS = np.arange(4.0)


def hermite_poly(dt: float) -> np.ndarray:
    """(4, 8) map of [1, θ, θ², θ³] to the weights of [p0, v0, p1, v1] for the position
    (cubic Hermite, tangents v·dt) and for the velocity (linear)."""
    return np.array(
        [
            # position: h00, h10·dt, h01, h11·dt   | velocity: 0, 1 − θ, 0, θ
            [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [0.0, dt, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0],
            [-3.0, -2.0 * dt, 3.0, -dt, 0.0, 0.0, 0.0, 0.0],
            [2.0, dt, -2.0, dt, 0.0, 0.0, 0.0, 0.0],
        ]
    )


def hermite_pairs(pair: np.ndarray, theta: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Interpolate between sample pairs (E, 2, 6) at fractions θ (E,); returns (E, 6).

    ``poly`` is :func:`hermite_poly` of the pair spacing. Written as one batched product
    W(θ) @ [p0, v0, p1, v1], so the cost does not grow with the number of terms.
    """
    e = theta.shape[0]
    w = ((theta[:, None] ** _POWERS) @ poly).reshape(e, 2, 4)
    return np.matmul(w, pair.reshape(e, 4, 3)).reshape(e, 6)
