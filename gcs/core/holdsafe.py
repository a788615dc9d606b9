"""Hold-safe horizontal setpoints: the extremes of speed, tangential acceleration and
heading rate along a velocity reference held for any time (issue 9.2).

Under Eq. 5 the horizontal velocity follows the first-order lag v̇ = (v_c − v)/τ_v, so a
velocity reference v_c held from the state q moves the velocity along the straight
segment p(s) = q + s·d, d = v_c − q, with s = 1 − exp(−t/τ_v) ∈ [0, 1) (the exact
discretisation's samples, v_{j+1} = e·v_j + (1 − e)·v_c, lie on it). Along it, with
complex velocities (x east + i·y north) and cross(a, b) = Im(conj(a)·b):

* speed |p(s)|: convex in s, its maximum at an end, max(|q|, |v_c|); its minimum the
  distance from 0 to the segment, at s_m = clip(−Re(conj(q)·d)/|d|², 0, 1);
* heading rate ω(s) = cross(p, ṗ)/|p|² = cross(q, v_c)·(1 − s)/(τ_v·|p(s)|²) (cross(p, v_c)
  = cross(q, v_c)·(1 − s)): one sign along the segment, its largest magnitude at
  s* = clip(1 − |v_c|/|d|, 0, 1) (the only stationary point of (1 − s)/|p(s)|²), 0 at s → 1;
* tangential acceleration a(s) = d|p|/dt = (1 − s)·Re(conj(p)·d)/(τ_v·|p|): with
  x = Re(conj(u)·p) ∈ [c, c + |d|] along u = d/|d| and h = Im(conj(u)·q), τ_v·a is
  (c + |d| − x)·x/√(x² + h²), whose only stationary point, a maximum, is the real root of
  x³ + 2h²x − (c + |d|)h² = 0 (monotone in x); its minimum is at an end, a(0) or 0.

Every rate a sampled flight measures (a step's Δ|v|/Δt or wrapped Δheading/Δt over any
interval) is an average of these continuous rates, so a reference whose extremes over
every start keep the limits keeps them for every sample, however long it is held: the
horizontal counterpart of the climb-rate setpoints (:mod:`gcs.core.climbrate`). Pure
numpy, no I/O.
"""

from __future__ import annotations

import numpy as np

__all__ = ["held_breaks", "held_excess", "held_extremes"]


def _cubic_root(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The real root of x³ + p·x + q = 0 for p ≥ 0 (one real root), by Cardano in the
    cancellation-free form, then one Newton step."""
    half = -0.5 * q
    disc = np.sqrt(half * half + (p / 3.0) ** 3)
    a = np.cbrt(half + np.where(half >= 0, disc, -disc))
    safe = np.abs(a) > 0
    x = np.where(safe, a - p / (3.0 * np.where(safe, a, 1.0)), 0.0)
    f = x**3 + p * x + q
    fp = 3.0 * x * x + p
    ok = fp > 0
    return np.where(ok, x - f / np.where(ok, fp, 1.0), x)


def held_extremes(q: np.ndarray, vc: np.ndarray, tau_v) -> dict[str, np.ndarray]:
    """Extremes along the path from complex velocities ``q`` (…) under the reference
    ``vc`` (broadcast with ``q``) held forever, lag ``tau_v`` (s, broadcast).

    Returns arrays of the broadcast shape: ``speed_max``, ``speed_min`` (m/s),
    ``acc_max``, ``acc_min`` (m/s², tangential), ``omega_max``, ``omega_min`` (rad/s,
    heading rate, counter-clockwise positive; each includes 0, the rate at s → 1).
    """
    q, vc = np.broadcast_arrays(np.asarray(q, dtype=complex), np.asarray(vc, dtype=complex))
    tau = np.asarray(tau_v, dtype=float)
    d = vc - q
    D = np.abs(d)
    moving = D > 0
    Ds = np.where(moving, D, 1.0)
    u = np.where(moving, d / Ds, 1.0)
    aq = np.abs(q)
    avc = np.abs(vc)
    # speed
    sm = np.clip(-(q.conjugate() * d).real / (Ds * Ds), 0.0, 1.0)
    speed_min = np.where(moving, np.abs(q + sm * d), aq)
    speed_max = np.maximum(aq, avc)
    # heading rate
    cross = (q.conjugate() * vc).imag
    s_star = np.where(moving, np.clip(1.0 - avc / Ds, 0.0, 1.0), 0.0)
    r2 = np.abs(q + s_star * d) ** 2
    w_star = np.where(r2 > 0, cross * (1.0 - s_star) / (tau * np.where(r2 > 0, r2, 1.0)), 0.0)
    w_star = np.where(moving, w_star, 0.0)
    # an exactly radial segment through 0 (cross 0, speed 0 on it) has no heading there:
    # counted as no rate, the speed band says the rest
    omega_max = np.maximum(w_star, 0.0)
    omega_min = np.minimum(w_star, 0.0)
    # tangential acceleration, in the frame of u: x along, h across
    c = (u.conjugate() * q).real
    h = (u.conjugate() * q).imag
    K = c + D

    def tau_a(x):
        r = np.sqrt(x * x + h * h)
        return np.where(r > 0, (K - x) * x / np.where(r > 0, r, 1.0), 0.0)

    x_star = np.clip(_cubic_root(2.0 * h * h, -K * h * h), c, K)
    a0 = tau_a(c)
    acc_max = np.where(moving, np.maximum(np.maximum(a0, tau_a(x_star)), 0.0), 0.0) / tau
    acc_min = np.where(moving, np.minimum(a0, 0.0), 0.0) / tau
    return {
        "speed_max": speed_max,
        "speed_min": speed_min,
        "acc_max": acc_max,
        "acc_min": acc_min,
        "omega_max": omega_max,
        "omega_min": omega_min,
    }


def held_excess(starts_v: np.ndarray, vc: np.ndarray, tau_v, e, lim, dt: float):
    """Worst excess over the starts ``starts_v`` (S, n) complex of the reference ``vc``
    (n,) held forever, in the units of :func:`gcs.core.robust._excess` (one step of
    ``dt``): (over, under, h_over, h_under) (n,) arrays, > 0 where a limit breaks.

    over/under (m/s): the speed above max(v_max, |q|) or below min(v_min, |q|) anywhere
    on the path (a start outside its band may return, not leave further), the
    acceleration beyond its limits times dt, and |v_c| outside [v_min, v_max] times
    (1 − e) (the autopilot clamps such a reference to the band, which moves it out of
    every bound checked here; ``e`` = exp(−dt/τ_v), (n,)); h_over/h_under (rad): the
    heading rate beyond its limits times dt.
    """
    x = held_extremes(starts_v, vc, tau_v)
    aq = np.abs(starts_v)
    over = np.maximum(
        x["speed_max"] - np.maximum(lim.v_max, aq), (x["acc_max"] - lim.a_max) * dt
    ).max(axis=0)
    under = np.maximum(
        np.minimum(lim.v_min, aq) - x["speed_min"], (lim.a_min - x["acc_min"]) * dt
    ).max(axis=0)
    avc = np.abs(vc)
    g = 1.0 - np.asarray(e, dtype=float)
    over = np.maximum(over, g * (avc - lim.v_max))
    under = np.maximum(under, g * (lim.v_min - avc))
    # the extremes are finite (0 where undefined), so an infinite limit gives −inf, no NaN
    h_over = ((x["omega_max"] - lim.omega_max) * dt).max(axis=0)
    h_under = ((lim.omega_min - x["omega_min"]) * dt).max(axis=0)
    return over, under, h_over, h_under


HELD_TOL = 1e-9
"""Relative margin of :func:`held_breaks`'s bounds on the acceleration and heading rate:
a bound rules a start out only when it keeps the limit by more than this (and by this
times the speeds involved, absolutely), far above the few ulps by which the computed
extremes can exceed the exact ones they bound."""


def held_breaks(
    starts_v: np.ndarray, vc: np.ndarray, tau_v, e, lim, dt: float, jit=None
) -> np.ndarray:
    """Whether any of :func:`held_excess`'s four excesses is positive, (n,) bool: the same
    answer (for finite inputs), evaluating the costly extremes only where they can break a
    limit.

    The speed extremes and the |v_c| test are computed exactly as :func:`held_extremes`
    does (the same operations, so the same bits). The acceleration and heading rate are
    bounded first: along the path |v̇| = |v_c − p(s)|/τ_v ≤ |d|/τ_v, so τ_v·|a| ≤ |d|, and
    τ_v·|ω| = |cross(q, v_c)|·(1 − s)/|p|² ≤ |cross(q, v_c)|/speed_min². A start whose
    bounds keep a limit by more than :data:`HELD_TOL` (relative, and absolutely in units
    of the speeds: the computed values are within a few ulps of those, and speed_min
    within a few ulps of |q| + |d|) cannot break it; :func:`held_extremes` runs on the
    other (start, vehicle) pairs of the vehicles not already known to break a limit, the
    same operations on the same numbers as the plain evaluation.

    ``jit``: the compiled kernels module (:mod:`gcs.core.kernels.jit`) or None; with it a
    compiled scan (``held_scan``, margins :data:`HELD_TOL`) decides first every
    candidate it can decide for sure, and numpy evaluates the others as above."""
    starts_v = np.asarray(starts_v, dtype=complex)
    vc = np.asarray(vc, dtype=complex)
    tau = np.broadcast_to(np.asarray(tau_v, dtype=float), vc.shape)
    avc1 = np.abs(vc)
    g = 1.0 - np.asarray(e, dtype=float)
    bad = (g * (avc1 - lim.v_max) > 0) | (g * (lim.v_min - avc1) > 0)
    cols = np.flatnonzero(~bad)
    if jit is not None and cols.size:
        flags = np.empty(cols.size, dtype=np.uint8)
        v = vc[cols]
        t_c = np.ascontiguousarray(tau[cols])
        jit.held_scan(
            np.ascontiguousarray(starts_v.real), np.ascontiguousarray(starts_v.imag),
            np.abs(starts_v), cols,
            np.ascontiguousarray(v.real), np.ascontiguousarray(v.imag),
            t_c, float(lim.v_min), float(lim.v_max), float(lim.a_min), float(lim.a_max),
            float(lim.omega_min), float(lim.omega_max), HELD_TOL, flags, False, t_c, 0.0, 0.0,
        )  # fmt: skip
        bad[cols[flags == 1]] = True
        cols = cols[flags == 2]
    if not cols.size:
        return bad
    qs = starts_v[:, cols]
    q, v = np.broadcast_arrays(qs, vc[cols])
    d = v - q
    D = np.abs(d)
    moving = D > 0
    Ds = np.where(moving, D, 1.0)
    aq = np.abs(q)
    avc = np.abs(v)
    sm = np.clip(-(q.conjugate() * d).real / (Ds * Ds), 0.0, 1.0)
    speed_min = np.where(moving, np.abs(q + sm * d), aq)
    speed = (np.minimum(lim.v_min, aq) - speed_min > 0) | (
        np.maximum(aq, avc) - np.maximum(lim.v_max, aq) > 0
    )
    # bounds on τ·a and τ·ω, with margins (see the doc)
    tc = tau[cols]
    big = D * (1.0 + HELD_TOL) + HELD_TOL * aq
    low = 1.0 - HELD_TOL
    acc = (big >= lim.a_max * tc * low) | (big >= -lim.a_min * tc * low)
    cross = np.abs((q.conjugate() * v).imag)
    floor = speed_min - HELD_TOL * (aq + D + 1.0)
    w_lim = np.minimum(lim.omega_max, -lim.omega_min)
    turn = (floor <= 0) | (
        cross * (1.0 + HELD_TOL) + HELD_TOL * aq * avc
        >= w_lim * tc * low * np.where(floor > 0, floor, 0.0) ** 2
    )
    risky = acc | turn
    j, k = np.nonzero(risky & ~speed.any(axis=0))
    hit = speed.any(axis=0)
    if k.size:
        x = held_extremes(q[j, k], v[j, k], tc[k])
        breaks = (
            ((x["acc_max"] - lim.a_max) * dt > 0)
            | ((lim.a_min - x["acc_min"]) * dt > 0)
            | ((x["omega_max"] - lim.omega_max) * dt > 0)
            | ((lim.omega_min - x["omega_min"]) * dt > 0)
        )
        np.logical_or.at(hit, k[breaks], True)
    bad[cols] = hit
    return bad
