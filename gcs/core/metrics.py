"""Formation metrics and realised-limit violations (docs/paper.md S11), vectorised over steps.

Inputs are blocks of T consecutive fleet states, shape (T, n, 6), so the simulator
computes metrics once per block instead of once per step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.core.projection import wrap

LIMIT_NAMES = ("speed", "accel", "heading_rate", "climb_rate", "climb_accel")
PAIRWISE_MAX_N = 400


def formation_error(pos: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """e_f (T,) = max over pairs i<j of |(ξ_j − ξ_i) − r_ji|, m.

    ``pos`` (T, n, 3); ``offsets`` (T, n, 3) or (n, 3). For n > 400 the upper bound
    2·max_i |d_i − mean(d)| with d = ξ − r is used (scaling runs only, docs/paper.md S11).
    """
    d = pos - offsets
    n = d.shape[1]
    if n > PAIRWISE_MAX_N:
        mean = d.mean(axis=1)  # (T, 3)
        sq = None
        for k in range(3):  # per axis, the squares in the order of a sum over axis 2
            c = d[:, :, k] - mean[:, k, None]
            c *= c
            sq = c if sq is None else np.add(sq, c, out=sq)
        return 2.0 * np.sqrt(sq.max(axis=1))
    # per axis on (T, n, n) arrays (an (T, n, n, 3) one makes numpy run n² inner loops
    # of length 3); the squares add in the order a sum over the last axis would, and
    # sqrt is monotone, so this is the max of the pairwise distances to the last bit
    comp = np.moveaxis(d, 2, 0).copy()  # (3, T, n)
    sq = np.subtract(comp[0][:, :, None], comp[0][:, None, :])
    sq *= sq
    tmp = np.empty_like(sq)
    for k in (1, 2):
        np.subtract(comp[k][:, :, None], comp[k][:, None, :], out=tmp)
        tmp *= tmp
        sq += tmp
    return np.sqrt(sq.max(axis=(1, 2)))


def velocity_error(vel: np.ndarray, zeta_ref: np.ndarray | None) -> np.ndarray:
    """e_v (T,) = max_i |ζ_i − ζ*| (m/s); with ``zeta_ref`` None the consensus spread
    max_i |ζ_i − mean ζ| (Eq. 8 has no reference velocity). ``zeta_ref`` (T, 3) or (3,)."""
    if zeta_ref is None:
        dv = vel - vel.mean(axis=1, keepdims=True)
    else:
        dv = vel - np.asarray(zeta_ref).reshape(-1, 1, 3)
    return np.sqrt((dv * dv).sum(axis=2)).max(axis=1)


def altitude_error(z: np.ndarray, altitude: np.ndarray, offsets_z: np.ndarray) -> np.ndarray:
    """e_z (T,) = max_i |z_i − (z* + r_zi)|, m. ``z`` (T, n), ``altitude`` (T,) or scalar."""
    target = np.asarray(altitude).reshape(-1, 1) + offsets_z
    return np.abs(z - target).max(axis=1)


@dataclass
class ViolationCounter:
    """Counts (vehicle, step) pairs whose realised state exceeds a limit by > tol·|limit|.

    Realised quantities between consecutive samples k → k+1 (docs/paper.md S11): speed and ż
    at k+1; a_t = (|v_{k+1}| − |v_k|)/Δt; ω = wrap(θ_{k+1} − θ_k)/Δt; z̈ = Δż/Δt.
    Also tracks |a| = |Δv|/Δt against max(|a_min|, |a_max|) and the worst relative
    exceedance per limit.
    """

    limits: object
    dt: float
    tol: float = 0.01
    min_speed_for_heading: float = 0.1
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LIMIT_NAMES, 0))
    worst: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LIMIT_NAMES, 0.0))
    total_accel_over: int = 0

    def _check(self, name: str, x: np.ndarray, lo: float, hi: float) -> None:
        tol_hi = self.tol * abs(hi) if np.isfinite(hi) else 0.0
        tol_lo = self.tol * abs(lo) if np.isfinite(lo) else 0.0
        over = x - hi
        under = lo - x
        bad = (over > tol_hi) | (under > tol_lo)
        self.counts[name] += int(np.count_nonzero(bad))
        rel = 0.0
        if np.isfinite(hi) and hi != 0:
            rel = max(rel, float(np.max(over, initial=-np.inf)) / abs(hi))
        if np.isfinite(lo) and lo != 0:
            rel = max(rel, float(np.max(under, initial=-np.inf)) / abs(lo))
        self.worst[name] = max(self.worst[name], rel)

    def update_pairs(self, prev: np.ndarray, nxt: np.ndarray, dt: np.ndarray) -> None:
        """Add transitions between pairs of states (m, 6) that are ``dt`` (m,) apart.

        For irregular telemetry; a pair's rates are averages over its own interval.
        """
        lim = self.limits
        v0, v1 = prev[:, 3:5], nxt[:, 3:5]
        s0 = np.hypot(v0[:, 0], v0[:, 1])
        s1 = np.hypot(v1[:, 0], v1[:, 1])
        self._check("speed", s1, lim.v_min, lim.v_max)
        self._check("climb_rate", nxt[:, 5], lim.zdot_min, lim.zdot_max)
        self._check("accel", (s1 - s0) / dt, lim.a_min, lim.a_max)
        omega = wrap(np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0])) / dt
        moving = (s0 > self.min_speed_for_heading) & (s1 > self.min_speed_for_heading)
        self._check("heading_rate", np.where(moving, omega, 0.0), lim.omega_min, lim.omega_max)
        self._check("climb_accel", (nxt[:, 5] - prev[:, 5]) / dt, lim.zddot_min, lim.zddot_max)
        a_abs = np.hypot(*(v1 - v0).T) / dt
        a_lim = max(abs(lim.a_min), abs(lim.a_max))
        self.total_accel_over += int(np.count_nonzero(a_abs > a_lim * (1 + self.tol)))

    def update(self, states: np.ndarray) -> None:
        """Add the transitions of a block of consecutive states (T, n, 6), T ≥ 2."""
        lim = self.limits
        dt = self.dt
        v = states[:, :, 3:5]
        speed = np.hypot(v[..., 0], v[..., 1])
        self._check("speed", speed[1:], lim.v_min, lim.v_max)
        self._check("climb_rate", states[1:, :, 5], lim.zdot_min, lim.zdot_max)
        self._check("accel", np.diff(speed, axis=0) / dt, lim.a_min, lim.a_max)
        course = np.arctan2(v[..., 1], v[..., 0])
        omega = wrap(np.diff(course, axis=0)) / dt
        moving = (speed[1:] > self.min_speed_for_heading) & (
            speed[:-1] > self.min_speed_for_heading
        )
        self._check("heading_rate", np.where(moving, omega, 0.0), lim.omega_min, lim.omega_max)
        self._check(
            "climb_accel", np.diff(states[:, :, 5], axis=0) / dt, lim.zddot_min, lim.zddot_max
        )
        a_abs = np.sqrt((np.diff(v, axis=0) ** 2).sum(axis=2)) / dt
        a_lim = max(abs(lim.a_min), abs(lim.a_max))
        self.total_accel_over += int(np.count_nonzero(a_abs > a_lim * (1 + self.tol)))


def convergence_time(times: np.ndarray, error: np.ndarray, threshold: float) -> float | None:
    """First time after which ``error`` stays below ``threshold``; None if it never does."""
    above = np.nonzero(error >= threshold)[0]
    if above.size == 0:
        return float(times[0])
    last = above[-1]
    if last + 1 >= len(times):
        return None
    return float(times[last + 1])
