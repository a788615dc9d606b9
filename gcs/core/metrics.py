"""Formation metrics and realised-limit violations (docs/paper.md S11), vectorised over steps.

Inputs are blocks of T consecutive fleet states, shape (T, n, 6), so the simulator
computes metrics once per block instead of once per step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.core.projection import TWO_PI

LIMIT_NAMES = ("speed", "accel", "heading_rate", "climb_rate", "climb_accel")
PAIRWISE_MAX_N = 400


def formation_error(pos: np.ndarray, offsets: np.ndarray, jit=None) -> np.ndarray:
    """e_f (T,) = max over pairs i<j of |(ξ_j − ξ_i) − r_ji|, m.

    ``pos`` (T, n, 3); ``offsets`` (T, n, 3) or (n, 3). For n > 400 the upper bound
    2·max_i |d_i − mean(d)| with d = ξ − r is used (scaling runs only, docs/paper.md S11);
    ``jit`` (the ``jit`` of a :class:`gcs.core.kernels.Kernels`) computes it in one
    compiled pass, with the same bits.
    """
    n = pos.shape[1]
    if n > PAIRWISE_MAX_N and jit is not None:
        offsets = np.asarray(offsets, dtype=float)
        off = offsets if offsets.ndim == 3 else offsets[None]
        out = np.empty(pos.shape[0])
        jit.formation_bound(np.asarray(pos, dtype=float), off, out)
        return out
    d = pos - offsets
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


def max_hypot(x: np.ndarray, y: np.ndarray) -> float:
    """``float(np.hypot(x, y).max())`` for arrays of one shape (at least one element),
    with hypot (a libm call per element) only where it can be the maximum.

    x² + y² is within a few ulp of |(x, y)|² and hypot within 1 ulp of |(x, y)|, so an
    element whose x² + y² is more than 1e-12 (relative) below the largest one has a
    smaller hypot than that element: the maximum is among the others. NaN, ±inf, an
    overflowing square and tiny values (below 1e-280, where squares lose precision) take
    the whole-array form."""
    with np.errstate(over="ignore", invalid="ignore"):  # such values take hypot below
        sq = np.multiply(x, x)
        sq += y * y
    top = float(sq.max())
    if not (1e-280 < top < np.inf):
        return float(np.hypot(x, y).max())
    near = sq >= top * (1.0 - 1e-12)
    return float(np.hypot(x[near], y[near]).max())


def velocity_error(vel: np.ndarray, zeta_ref: np.ndarray | None) -> np.ndarray:
    """e_v (T,) = max_i |ζ_i − ζ*| (m/s); with ``zeta_ref`` None the consensus spread
    max_i |ζ_i − mean ζ| (Eq. 8 has no reference velocity). ``zeta_ref`` (T, 3) or (3,)."""
    # per component on (T, n) arrays (the squares add in the order of a sum over the last
    # axis; the max before the monotone sqrt): the same bits as the whole-array form
    # ``sqrt(((vel - ref) ** 2).sum(axis=2)).max(axis=1)``, in fewer passes; with no
    # reference the fleet mean (T, 3), reduced exactly as the whole-array form reduced it
    ref = vel.mean(axis=1) if zeta_ref is None else np.asarray(zeta_ref).reshape(-1, 3)
    sq = None
    c = np.empty(vel.shape[:2])
    for k in range(3):
        v = vel[:, :, k]
        r = ref[:, k]
        np.subtract(v, r[:, None], out=c)
        c *= c
        if sq is None:
            sq, c = c, np.empty_like(c)
        else:
            sq += c
    return np.sqrt(sq.max(axis=1))


def altitude_error(z: np.ndarray, altitude: np.ndarray, offsets_z: np.ndarray) -> np.ndarray:
    """e_z (T,) = max_i |z_i − (z* + r_zi)|, m. ``z`` (T, n), ``altitude`` (T,) or scalar."""
    target = np.asarray(altitude, dtype=float).reshape(-1, 1) + offsets_z
    if target.shape == np.shape(z):  # reuse it (a broadcast target is smaller than z)
        return np.abs(np.subtract(z, target, out=target), out=target).max(axis=1)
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
        # x − hi and lo − x are monotone in x (rounding is), so their maxima are those
        # of max(x) and min(x): two reductions decide, with the same bits, what the
        # element-wise arrays would, and the arrays are formed only when some element
        # may be out of band (or NaN is about)
        if x.size:
            over_max = float(np.max(x)) - hi
            under_max = lo - float(np.min(x))
            if not (over_max <= tol_hi and under_max <= tol_lo):
                over = x - hi
                under = lo - x
                bad = (over > tol_hi) | (under > tol_lo)
                self.counts[name] += int(np.count_nonzero(bad))
                over_max = float(np.max(over))
                under_max = float(np.max(under))
        else:
            over_max = under_max = -np.inf
        rel = 0.0
        if np.isfinite(hi) and hi != 0:
            rel = max(rel, over_max / abs(hi))
        if np.isfinite(lo) and lo != 0:
            rel = max(rel, under_max / abs(lo))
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
        # wrap(...) in place with the same bits (_wrap_course_diff), without np.mod
        omega = _wrap_course_diff(np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0]))
        omega /= dt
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
        vx, vy = states[:, :, 3], states[:, :, 4]
        speed = np.hypot(vx, vy)
        self._check("speed", speed[1:], lim.v_min, lim.v_max)
        self._check("climb_rate", states[1:, :, 5], lim.zdot_min, lim.zdot_max)
        # the rates in one reused (T − 1, n) buffer, with the operations (and so the bits)
        # of np.diff(...) / dt, wrap(...) and np.where(...)
        buf = np.subtract(speed[1:], speed[:-1])
        buf /= dt
        self._check("accel", buf, lim.a_min, lim.a_max)
        course = np.arctan2(vy, vx)
        np.subtract(course[1:], course[:-1], out=buf)
        _wrap_course_diff(buf)
        buf /= dt
        moving = speed[1:] > self.min_speed_for_heading
        moving &= speed[:-1] > self.min_speed_for_heading
        np.copyto(buf, 0.0, where=~moving)
        self._check("heading_rate", buf, lim.omega_min, lim.omega_max)
        vz = states[:, :, 5]
        np.subtract(vz[1:], vz[:-1], out=buf)
        buf /= dt
        self._check("climb_accel", buf, lim.zddot_min, lim.zddot_max)
        # |Δv|/Δt: the squares added as a sum over the last axis does; sqrt and /Δt are
        # monotone, so the count needs the array only when its maximum exceeds the bound
        np.subtract(vx[1:], vx[:-1], out=buf)
        buf *= buf
        dvy = np.subtract(vy[1:], vy[:-1])
        dvy *= dvy
        buf += dvy
        a_lim = max(abs(lim.a_min), abs(lim.a_max)) * (1 + self.tol)
        if buf.size and not np.sqrt(np.max(buf)) / dt <= a_lim:
            np.sqrt(buf, out=buf)
            buf /= dt
            self.total_accel_over += int(np.count_nonzero(buf > a_lim))


def _wrap_course_diff(a: np.ndarray) -> np.ndarray:
    """``wrap(a)`` in place for differences of two arctan2 values (a ∈ [−2π, 2π] or NaN).

    wrap is π − mod(π − a, 2π), and x = π − a lies in [−π, 3π]: there numpy's float mod
    (fmod, then the divisor's sign) is x + 2π for x < 0, x − 2π for x ≥ 2π (exact, by
    Sterbenz's lemma, as fmod is) and x otherwise (−0.0 becomes +0.0 there, which π − x
    does not see). So the same bits, without np.mod's slow per-element divmod.
    """
    np.subtract(np.pi, a, out=a)
    np.subtract(a, TWO_PI, out=a, where=a >= TWO_PI)
    np.add(a, TWO_PI, out=a, where=a < 0.0)
    np.subtract(np.pi, a, out=a)
    return a


def convergence_time(times: np.ndarray, error: np.ndarray, threshold: float) -> float | None:
    """First time after which ``error`` stays below ``threshold``; None if it never does."""
    above = np.nonzero(error >= threshold)[0]
    if above.size == 0:
        return float(times[0])
    last = above[-1]
    if last + 1 >= len(times):
        return None
    return float(times[last + 1])
