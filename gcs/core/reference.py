"""The virtual leader ξ_0(t) and the moving frame (docs/paper.md S3b, S4).

ξ_0(t) = c0 + P0(t) with P0(t) = ∫_0^t ζ*(s) ds. ζ* and z* are piecewise constant
(they change at mission events). Horizontally c0 = mean_i(ξ_i(0) − r_i); vertically the
leader flies at z*(t). P0 itself is the moving frame: agents exchange ξ − P0(s),
which removes the delay bias of the printed protocol.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class ReferenceTrajectory:
    """Piecewise-constant ζ* (m/s) and z* (m) with their integral P0 (m).

    Args:
        starts: (K,) segment start times (s), starts[0] = 0, increasing.
        velocities: (K, 3) ζ* per segment.
        altitudes: (K,) z* per segment.
        c0_xy: (2,) horizontal offset of the leader at t = 0.
    """

    def __init__(
        self,
        starts: Sequence[float],
        velocities: np.ndarray,
        altitudes: Sequence[float],
        c0_xy: np.ndarray,
    ) -> None:
        self.starts = np.asarray(starts, dtype=float)
        self.velocities = np.asarray(velocities, dtype=float).reshape(-1, 3)
        self.altitudes = np.asarray(altitudes, dtype=float)
        self.c0_xy = np.asarray(c0_xy, dtype=float)
        seg = np.diff(self.starts)[:, None] * self.velocities[:-1]
        self._p_start = np.vstack([np.zeros((1, 3)), np.cumsum(seg, axis=0)])
        self._single = len(self.starts) == 1

    @property
    def single_segment(self) -> bool:
        """One segment: ζ* constant, :meth:`frame_t` is ζ*·s."""
        return self._single

    def segment(self, t: float) -> int:
        return int(np.searchsorted(self.starts, t, side="right") - 1) if not self._single else 0

    def velocity(self, t: float) -> np.ndarray:
        """ζ*(t), (3,)."""
        return self.velocities[max(self.segment(t), 0)]

    def altitude(self, t: float) -> float:
        return float(self.altitudes[max(self.segment(t), 0)])

    def frame(self, s: np.ndarray) -> np.ndarray:
        """P0(s) = ∫_0^s ζ* for sample times s (E,), shape (E, 3). Before 0: ζ*(0)·s."""
        if self._single:
            return s[:, None] * self.velocities[0]
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, None)
        return self._p_start[k] + (s - self.starts[k])[:, None] * self.velocities[k]

    def frame_t(self, s: np.ndarray) -> np.ndarray:
        """:meth:`frame` component-major, shape (3, E) (the same values)."""
        if self._single:
            return self.velocities[0][:, None] * s
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, None)
        return self._p_start.T[:, k] + self.velocities.T[:, k] * (s - self.starts[k])

    def leader(self, s: np.ndarray) -> np.ndarray:
        """ξ_0(s) for sample times s (E,), shape (E, 3)."""
        out = self.frame(s)
        out[:, :2] += self.c0_xy
        if self._single:
            out[:, 2] += self.altitudes[0]
        else:
            k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, None)
            out[:, 2] += self.altitudes[k]
        return out

    def leader_in_frame(self, s: np.ndarray) -> np.ndarray:
        """ξ_0(s) − P0(s), the leader in the moving frame, shape (E, 3): (c0_xy, z*(s))."""
        out = np.empty((s.shape[0], 3))
        out[:, :2] = self.c0_xy
        if self._single:
            out[:, 2] = self.altitudes[0]
        else:
            k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, None)
            out[:, 2] = self.altitudes[k]
        return out
