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
    """

    def __init__(self, initial: np.ndarray, dt: float, horizon: float) -> None:
        initial = np.asarray(initial, dtype=float)
        self.dt = float(dt)
        self.size = int(np.ceil(horizon / dt)) + 3
        self.n = initial.shape[0]
        self.buf = np.empty((self.size, self.n, 6))
        self.k = 0
        self.max_age = (self.size - 3) * self.dt
        # initial function for t < 0: straight-line flight (rows k = -size+1 .. 0)
        for back in range(self.size):
            row = (-back) % self.size
            self.buf[row, :, :3] = initial[:, :3] - back * dt * initial[:, 3:]
            self.buf[row, :, 3:] = initial[:, 3:]

    @property
    def now(self) -> float:
        return self.k * self.dt

    def push(self, state: np.ndarray) -> None:
        """Append the (n, 6) state at step k + 1."""
        self.k += 1
        self.buf[self.k % self.size] = state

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
        k0 = self.k - back.astype(np.intp)
        flat = self.buf.reshape(-1, 6)
        i0 = (k0 % self.size) * self.n + who
        i1 = ((k0 + 1) % self.size) * self.n + who
        return hermite(flat.take(i0, axis=0), flat.take(i1, axis=0), theta, self.dt)


def hermite(s0: np.ndarray, s1: np.ndarray, theta: np.ndarray, dt: float) -> np.ndarray:
    """Interpolate (E, 6) states between two samples dt apart at fraction θ ∈ [0, 1] (E,).

    Positions: cubic Hermite with the sampled velocities as tangents. Velocities: linear.
    """
    th = theta[:, None]
    th2 = th * th
    w = np.empty_like(s0)
    w[:, :3] = th2 * (3.0 - 2.0 * th)  # h01 for positions (h00 = 1 − h01)
    w[:, 3:] = th  # linear weight for velocities
    out = s0 + w * (s1 - s0)
    h11 = (th2 * dt) * (th - 1.0)
    h10 = h11 + (th - th2) * dt
    out[:, :3] += h10 * s0[:, 3:] + h11 * s1[:, 3:]
    return out
