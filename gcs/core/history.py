"""State history on a uniform time grid, read at arbitrary past times (docs/paper.md S7).

A ring buffer of exact plant samples (positions and velocities). Positions are
read by cubic Hermite interpolation using the stored velocities, velocities
linearly. Before the first sample the initial function of docs/paper.md S7 applies:
straight-line flight, ξ(s) = ξ(0) + s·ζ(0), ζ(s) = ζ(0), unless the states of the steps
before it are given (``past``: a flight taken over in the air has a real past).

Time is kept as an integer step count k (t = k·dt), so grid lookups never suffer
from floating-point drift.
"""

from __future__ import annotations

import math

import numpy as np


class History:
    """Ring buffer of the fleet's (n, 6) states x, y, z, v_x, v_y, v_z on the grid k·dt.

    Args:
        initial: (n, 6) state at step 0.
        dt: grid spacing (s).
        horizon: the oldest age (s) that will be read; the buffer keeps enough rows.

    Layout: component-major, (6, size + 1, n), so a read gathers (6, E) arrays whose
    long axis is the row axis; per-row interpolation weights then broadcast along the
    fast axis (about 3× faster than (E, 6) for thousands of rows). Row ``size``
    mirrors row 0, so the sample after any ring row r is at r + 1 with no second modulo.
    The compiled control step (:mod:`gcs.core.kernels.fused`) reads ``buf`` directly, with
    :meth:`class_grid`: per delay class, contiguous (n,) samples of the whole fleet.
    """

    def __init__(
        self,
        initial: np.ndarray,
        dt: float,
        horizon: float,
        past: np.ndarray | None = None,
    ) -> None:
        initial = np.asarray(initial, dtype=float)
        self.dt = float(dt)
        self.size = int(np.ceil(horizon / dt)) + 3
        self.n = initial.shape[0]
        self.buf = np.empty((6, self.size + 1, self.n))
        self._flat = self.buf.reshape(6, -1)
        self.k = 0
        self.max_age = (self.size - 3) * self.dt
        # initial function for t < 0: straight-line flight (rows k = -size+1 .. 0)
        # or, with ``past`` (m, n, 6) the states at steps −m … −1 (oldest first), those,
        # and straight-line flight back from the oldest of them
        m = 0 if past is None else int(np.shape(past)[0])
        if m:
            past = np.asarray(past, dtype=float)
            if past.shape[1:] != initial.shape or not np.isfinite(past).all():
                raise ValueError(f"past must be finite (m, {self.n}, 6), got {past.shape}")
        for back in range(self.size):
            row = (-back) % self.size
            if back == 0:
                s = initial
            elif back <= m:
                s = past[m - back]
            else:
                s = past[0] if m else initial
                s = np.concatenate([s[:, :3] - (back - m) * dt * s[:, 3:], s[:, 3:]], axis=1)
            self.buf[:, row] = s.T
        self.buf[:, self.size] = self.buf[:, 0]

    @property
    def now(self) -> float:
        return self.k * self.dt

    def push(self, state: np.ndarray) -> None:
        """Append the (n, 6) state at step k + 1."""
        self.k += 1
        row = self.k % self.size
        self.buf[:, row] = state.T
        if row == 0:
            self.buf[:, self.size] = state.T

    def read(self, ages: np.ndarray, who: np.ndarray) -> np.ndarray:
        """States of vehicles ``who`` (E,) as of ``ages`` (E,) seconds before now.

        Returns (E, 6) (a transposed view of a (6, E) array). Ages must be ≥ 0; ages
        beyond the horizon are clipped to it.
        """
        theta, base = self._grid(ages)
        i0 = base + who
        return self._gather(i0, theta, *hermite_weights(theta, self.dt)).T

    def read_classes(self, ages: np.ndarray, row_class: np.ndarray, who: np.ndarray) -> np.ndarray:
        """:meth:`read` with ages given per delay class: row r is vehicle ``who[r]`` as of
        ``ages[row_class[r]]`` s before now (ages (M,), row_class and who (E,)).

        The same values as ``read(ages[row_class], who)``; the grid position and the
        interpolation weights are computed once per class instead of once per row.
        """
        ring, wcls = self.class_grid(ages)
        w = wcls.take(row_class, axis=1)  # (4, E): θ, h01, h10, h11
        i0 = ring.take(row_class)
        i0 *= self.n
        i0 += who
        return self._gather(i0, w[0], w[1], w[2], w[3]).T

    def class_grid(self, ages: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per delay class of ``ages`` (M,) s: the ring row k0 (M,) whose sample and the
        next one (row k0 + 1 of :attr:`buf`) bracket the sample time, and the weights
        (4, M) θ, h01, h10, h11 of :func:`hermite_weights` (the interpolation of
        :meth:`read`: the same values)."""
        # a handful of classes: scalar arithmetic (the same IEEE operations as _grid and
        # hermite_weights, so the same values) beats a dozen numpy calls on tiny arrays
        dt, max_age, k, size = self.dt, self.max_age, self.k, self.size
        weights = []
        rows = []
        for age in np.asarray(ages, dtype=float).tolist():
            steps = min(age, max_age) / dt
            back = math.ceil(steps)
            theta = back - steps
            th2 = theta * theta
            h11 = (th2 * dt) * (theta - 1.0)
            weights.append((theta, th2 * (3.0 - 2.0 * theta), h11 + (theta - th2) * dt, h11))
            rows.append((k - back) % size)
        return np.array(rows, dtype=np.intp), np.array(weights).reshape(-1, 4).T.copy()

    def _grid(self, ages: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """θ and the flat index of vehicle 0 at grid row k0 for each age (docs in read)."""
        steps = np.minimum(ages, self.max_age) / self.dt
        back = np.ceil(steps)
        # the sample time (k − steps)·dt lies between grid rows k0 = k − back and k0 + 1;
        # θ is the fraction past k0. At age 0, θ = 0 and row k0 + 1 (not yet written)
        # gets weight 0; every row holds finite values, so it contributes nothing.
        theta = back - steps
        base = (((self.k - back) % self.size) * self.n).astype(np.intp)
        return theta, base

    def _gather(self, i0, theta, h01, h10, h11) -> np.ndarray:
        s0 = self._flat.take(i0, axis=1)
        s1 = self._flat.take(i0 + self.n, axis=1)
        return _hermite_apply(s0, s1, theta, h01, h10, h11)


def hermite_weights(theta: np.ndarray, dt: float):
    """(h01, h10, h11) of :func:`hermite` at fractions θ (h00 = 1 − h01)."""
    th2 = theta * theta
    h01 = th2 * (3.0 - 2.0 * theta)
    h11 = (th2 * dt) * (theta - 1.0)
    h10 = h11 + (theta - th2) * dt
    return h01, h10, h11


def hermite(s0: np.ndarray, s1: np.ndarray, theta: np.ndarray, dt: float) -> np.ndarray:
    """Interpolate component-major samples (6, E) dt apart at fractions θ ∈ [0, 1] (E,).

    Positions (rows 0–2): cubic Hermite with the sampled velocities as tangents;
    velocities (rows 3–5): linear. Returns (6, E).
    """
    return _hermite_apply(s0, s1, theta, *hermite_weights(theta, dt))


def _hermite_apply(s0, s1, theta, h01, h10, h11) -> np.ndarray:
    out = s1 - s0
    out[:3] *= h01
    out[3:] *= theta
    out += s0
    tan = np.multiply(h10, s0[3:])
    tan += h11 * s1[3:]
    out[:3] += tan
    return out
