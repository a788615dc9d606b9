"""The "minimum adjustment" constraint projection, Eq. 15–25 (docs/paper.md S5, S6).

Every function works on the whole fleet at once and returns the adjusted command
plus a boolean mask of the vehicles it changed. The velocity one step ahead is
predicted as ``v⁺ = v + g·u``: ``g = Δt`` is the paper's Euler prediction, and
``g = τ_v(1 − e^{−Δt/τ_v})`` is the exact prediction of the discretised autopilot
(gcs.core.model). Realised rates are measured over Δt: a_t = (|v⁺| − |v|)/Δt,
ω = wrap(θ⁺ − θ)/Δt.

Horizontal variants:

* :func:`project_tangential` (default of the corrected mode): the exact Euclidean
  projection of the predicted velocity onto the *polar rectangle* of admissible
  velocities — speeds in [V_lo, V_hi] with V_lo = max(v_min, v + a_min Δt),
  V_hi = min(v_max, v + a_max Δt), and headings within θ + [ω_min Δt, ω_max Δt].
  Clipping the tangential and normal components one after the other (docs/paper.md S5)
  is the plain repair; to first order in Δt that is the same point, but the normal component also
  adds (g a_n)²/2v of speed, which exceeds the 5 g limit by ~1 % at 50 m/s. Projecting
  onto the exact set is both minimal and exact, so that is what we do.
* :func:`project_paper`: Eq. 15–22 as printed, repaired (radial scaling of |u|, then
  the heading correction that keeps |u| and turns it the least).

Vertical: :func:`project_vertical`, Eq. 23–25 with an affine climb-rate prediction
``ż⁺ = A ż + B u_z``: A = 1, B = Δt as printed, or the exact discretised altitude
autopilot (the corrected mode; the printed one-step prediction lets the realised
climb acceleration overshoot by up to 8 %).
"""

from __future__ import annotations

import cmath
import math
from functools import lru_cache

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) to (−π, π]."""
    return np.pi - np.mod(np.pi - a, TWO_PI)


def rate_band(x: np.ndarray, x_min, x_max, r_min, r_max, dt: float):
    """Admissible next value [lo, hi] of a state x whose rate is limited, Eq. 16–17 / 23–24.

    The band [x_min, x_max] intersected with what the rate limits reach in one step,
    [x + r_min·Δt, x + r_max·Δt]. When the two do not meet (x starts outside its band
    and cannot return within one step) the rate limits win: the band is the end of the
    reachable interval nearest [x_min, x_max], so x returns at the largest admissible
    rate, and once inside it never leaves (r_min ≤ 0 ≤ r_max).
    """
    reach_lo = x + r_min * dt
    reach_hi = x + r_max * dt
    lo = np.minimum(np.maximum(x_min, reach_lo), reach_hi)
    hi = np.maximum(np.minimum(x_max, reach_hi), reach_lo)
    return lo, hi


def speed_band(speed: np.ndarray, v_min, v_max, a_min, a_max, dt: float):
    """Admissible next-step speed [V_lo, V_hi] (m/s): :func:`rate_band` of the speed."""
    return rate_band(speed, v_min, v_max, a_min, a_max, dt)


CANNOT_ENFORCE = {
    "tangential": (),
    "paper": (
        "speed below v_min (Eq. 15 predicts v + |u|Δt, which never decreases)",
        "speed above v_max when it starts above (the band gives |u| = 0, which holds it)",
        "accel below a_min (only |u| ≤ a_max bounds a deceleration)",
        "climb_accel (the one-step Euler prediction overshoots, docs/paper.md S6)",
    ),
    "off": ("speed", "accel", "heading_rate", "climb_rate", "climb_accel"),
}
"""What each projection cannot guarantee on the realised next state (details.json)."""


def as_complex(xy: np.ndarray) -> np.ndarray:
    """x + iy (n,) of an (n, 2) array (built in place: a complex matmul would reach
    for a threaded BLAS, whose spinning workers slow every later call on a loaded host)."""
    out = np.empty(xy.shape[0], dtype=complex)
    out.real = xy[:, 0]
    out.imag = xy[:, 1]
    return out


def project_tangential(
    v: np.ndarray, u: np.ndarray, lim, g, dt: float, eps: float = 1e-9
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-norm adjustment of horizontal commands u (n, 2) m/s² at velocities v (n, 2).

    ``lim`` has v_min, v_max, a_min, a_max, omega_min, omega_max (SI); ``g`` is the
    prediction gain (scalar or (n,)). Returns (u', changed (n,)).

    Works in complex form, ``v = v_x + i v_y``: the predicted velocity is w = v + g·u,
    its heading relative to v is δ = arg(w·v̄) ∈ (−π, π]. Inside the sector the nearest
    admissible point is the radial clip of |w|; outside it, the nearest point of the
    nearer boundary ray, at radius |w|·cos(δ − β) clipped to the speed band.
    Below ``eps`` m/s the heading is undefined and only the speed band applies.
    """
    g = np.asarray(g, dtype=float) if np.ndim(g) else float(g)
    ang_lo, ang_hi = lim.omega_min * dt, lim.omega_max * dt
    if wedge_applies(ang_lo, ang_hi):
        return _tangential_wedge(v, u, lim, g, dt, float(ang_lo), float(ang_hi), eps)
    vz = as_complex(v)
    wz = as_complex(u)
    wz *= g
    wz += vz
    lo, hi = speed_band(np.abs(vz), lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    w_new, ok = project_polar(vz, wz, lo, hi, lim.omega_min * dt, lim.omega_max * dt, eps)
    if ok.all():
        return u, ~ok
    u_c = w_new - vz
    u_c /= g
    u_new = u_c.view(np.float64).reshape(-1, 2)  # (re, im) pairs, no copy
    np.copyto(u_new, u, where=ok[:, None])
    ne = u_new != u
    changed = ne[:, 0] | ne[:, 1]
    changed &= ~ok
    return u_new, changed


def project_polar(vz, wz, lo, hi, ang_lo, ang_hi, eps: float = 1e-9):
    """Nearest point to ``wz`` of the polar rectangle {ρ e^{iφ} v̂ : ρ ∈ [lo, hi],
    φ ∈ [ang_lo, ang_hi]} around each velocity ``vz`` (complex (n,); bounds scalars or
    (n,), ``lo ≤ hi``). Returns (w' complex (n,), ok (n,): w was inside, w' = w).

    Inside the sector the nearest point is the radial clip of |w|; outside it, the
    nearest point of the nearer boundary ray, at radius |w|·cos(δ − β) clipped to the
    band. Below ``eps`` m/s the heading is undefined and only the speed band applies.

    With scalar angle bounds around 0 spanning less than π (every mission: ±ω Δt) the
    nearest point is found without mod, cos or exp (:func:`_project_wedge`; the same
    point up to rounding); otherwise by angles (:func:`_project_angles`).
    """
    scalar = _scalar(ang_lo) and _scalar(ang_hi)
    if scalar and ang_lo <= 0.0 <= ang_hi and ang_hi - ang_lo < math.pi:
        return _project_wedge(vz, wz, lo, hi, float(ang_lo), float(ang_hi), eps)
    return _project_angles(vz, wz, lo, hi, ang_lo, ang_hi, eps)


def _scalar(x) -> bool:
    return isinstance(x, float | int) or np.ndim(x) == 0


@lru_cache(maxsize=64)
def wedge_rays(ang_lo: float, ang_hi: float) -> tuple[complex, complex, complex]:
    """e^{iβ} of the two boundary rays and e^{−iμ} of the sector's mid-line μ."""
    mid = 0.5 * (ang_lo + ang_hi)
    return cmath.exp(1j * ang_lo), cmath.exp(1j * ang_hi), cmath.exp(-1j * mid)


def _project_wedge(vz, wz, lo, hi, ang_lo: float, ang_hi: float, eps: float):
    """:func:`project_polar` for scalar bounds ang_lo ≤ 0 ≤ ang_hi, ang_hi − ang_lo < π.

    With q = w·v̄ (w relative to v's heading, δ = arg q), the sector test is the one of
    :func:`_project_angles` (so both classify every w alike). Outside, the nearer ray is
    the one on q's side of the mid-line, and the radius along the ray direction d is
    Re(w d̄) = |w| cos(δ − β): no mod, cos or exp.
    """
    e_lo, e_hi, e_mid = wedge_rays(ang_lo, ang_hi)
    speed = np.abs(vz)
    rho = np.abs(wz)
    q = wz * vz.conj()
    delta = np.arctan2(q.imag, q.real)  # = np.angle(q); the sector test of _project_angles
    in_sector = (delta <= ang_hi) & (delta >= ang_lo)
    ok = (rho <= hi) & (rho >= lo) & in_sector
    if ok.all():
        return wz, ok
    undefined = speed < eps  # no heading: keep w's own direction (or +x at rest)
    ray = np.where((q * e_mid).imag >= 0.0, e_hi, e_lo)
    vhat = vz / np.where(undefined, 1.0, speed)
    # inside the sector (or with no heading) the direction is w's own
    keep_dir = in_sector | undefined
    w_dir = np.where(rho > 0, wz / np.where(rho > 0, rho, 1.0), np.where(undefined, 1.0, vhat))
    direction = np.where(keep_dir, w_dir, vhat * ray)
    radial = np.where(keep_dir, rho, (wz * direction.conj()).real)
    r_new = np.minimum(np.maximum(radial, lo), hi)
    w_new = np.where(ok, wz, r_new * direction)
    return w_new, ok


def wedge_applies(ang_lo, ang_hi) -> bool:
    """Whether a sector [ang_lo, ang_hi] (rad) is a scalar band around 0 spanning less
    than π (every mission: ±ω Δt), the case of :func:`_project_wedge`."""
    return (
        _scalar(ang_lo)
        and _scalar(ang_hi)
        and ang_lo <= 0.0 <= ang_hi
        and (ang_hi - ang_lo < math.pi)
    )


def _tangential_wedge(v, u, lim, g, dt: float, ang_lo: float, ang_hi: float, eps: float):
    """:func:`project_tangential` for a wedge sector, in real arithmetic.

    The same nearest point as :func:`_project_wedge`, computed with only +, −, ×, ÷ and
    ``hypot`` (no complex abs, complex division or arctan2, whose numpy versions are SIMD
    code that libm does not reproduce), so that the compiled kernel
    :func:`gcs.core.kernels.jit.tangential_step`, which performs these operations in this
    order, gives the same bits. The sector test is the convex-cone test on q = w·v̄:
    cross(e_lo, q) ≥ 0, cross(q, e_hi) ≥ 0 and Re(q e^{−iμ}) ≥ 0 (equal to ang_lo ≤ arg q ≤
    ang_hi up to rounding at the boundary rays).
    """
    e_lo, e_hi, e_mid = wedge_rays(ang_lo, ang_hi)
    vx, vy = v[:, 0], v[:, 1]
    wx = u[:, 0] * g + vx
    wy = u[:, 1] * g + vy
    speed = np.hypot(vx, vy)
    rho = np.hypot(wx, wy)
    lo, hi = speed_band(speed, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    qx = wx * vx + wy * vy
    qy = wy * vx - wx * vy
    in_sector = (e_lo.real * qy - e_lo.imag * qx >= 0.0) & (qx * e_hi.imag - qy * e_hi.real >= 0.0)
    in_sector &= qx * e_mid.real - qy * e_mid.imag >= 0.0
    ok = (rho <= hi) & (rho >= lo) & in_sector
    if ok.all():
        return u, ~ok
    undefined = speed < eps  # no heading: keep w's own direction (or +x at rest)
    sp = np.where(undefined, 1.0, speed)
    hx = vx / sp
    hy = vy / sp
    upper = qx * e_mid.imag + qy * e_mid.real >= 0.0  # q on the upper ray's side of μ
    rx = np.where(upper, e_hi.real, e_lo.real)
    ry = np.where(upper, e_hi.imag, e_lo.imag)
    keep_dir = in_sector | undefined
    pos = rho > 0
    rho_safe = np.where(pos, rho, 1.0)
    dx = np.where(
        keep_dir, np.where(pos, wx / rho_safe, np.where(undefined, 1.0, hx)), hx * rx - hy * ry
    )
    dy = np.where(
        keep_dir, np.where(pos, wy / rho_safe, np.where(undefined, 0.0, hy)), hx * ry + hy * rx
    )
    radial = np.where(keep_dir, rho, wx * dx + wy * dy)
    r_new = np.minimum(np.maximum(radial, lo), hi)
    u_new = np.empty_like(u)
    u_new[:, 0] = (r_new * dx - vx) / g
    u_new[:, 1] = (r_new * dy - vy) / g
    np.copyto(u_new, u, where=ok[:, None])
    ne = u_new != u
    changed = ne[:, 0] | ne[:, 1]
    changed &= ~ok
    return u_new, changed


SUBSET_BYTES = 256 * 1024
"""Below this many bytes of ``wz`` :func:`_project_angles` moves only the points outside
the rectangle, computing them alone; from it on, numpy's temporary elision (see
``gcs.core.robust.ELIDE_BYTES``) makes the whole-array products depend on the array's
size, so every point is computed as before."""


def _project_angles(vz, wz, lo, hi, ang_lo, ang_hi, eps: float = 1e-9):
    """The general :func:`project_polar`, by angles (any bounds). The points outside are
    computed element by element by the same operations whether or not the points inside
    are computed with them (the same bits, on contiguous arrays below
    :data:`SUBSET_BYTES`), so only they are, where the arrays allow it."""
    rho = np.abs(wz)
    free_heading = np.asarray(ang_hi - ang_lo) >= TWO_PI
    delta = np.angle(wz * vz.conj())
    ok = (rho <= hi) & (rho >= lo)
    inside = free_heading | ((delta <= ang_hi) & (delta >= ang_lo))
    ok &= inside
    if ok.all():
        return wz, ok
    parts = (vz, lo, hi, ang_lo, ang_hi, inside)
    if (
        wz.ndim == 1
        and wz.dtype == np.complex128
        and wz.nbytes < SUBSET_BYTES
        and all(np.ndim(x) == 0 or np.shape(x) == wz.shape for x in parts)
    ):
        bad = np.flatnonzero(~ok)
        if bad.size == wz.size:  # every point outside (a shrinking round's usual case)
            return _outside(vz, wz, rho, delta, lo, hi, ang_lo, ang_hi, inside, eps), ok
        vz, lo, hi, ang_lo, ang_hi, inside = (x if np.ndim(x) == 0 else x[bad] for x in parts)
        w_new = wz.copy()
        w_new[bad] = _outside(
            vz, wz[bad], rho[bad], delta[bad], lo, hi, ang_lo, ang_hi, inside, eps
        )
        return w_new, ok
    return np.where(ok, wz, _outside(vz, wz, rho, delta, lo, hi, ang_lo, ang_hi, inside, eps)), ok


def _outside(vz, wz, rho, delta, lo, hi, ang_lo, ang_hi, inside, eps: float):
    """:func:`_project_angles`'s nearest point of the rectangle to each w (``rho`` =
    |w|, ``delta`` = arg(w·v̄), ``inside``: δ inside the sector, given), element by
    element. Where no velocity is below ``eps`` (the usual case) the branches for an
    undefined heading are left out: ``np.where`` of an all-false mask is its other
    operand, bit for bit."""
    d_hi = np.mod(delta - ang_hi, TWO_PI)  # angular distance to each boundary ray
    d_lo = np.mod(ang_lo - delta, TWO_PI)
    beta = np.where(inside, delta, np.where(d_hi <= d_lo, ang_hi, ang_lo))
    undefined = np.abs(vz) < eps  # no heading: keep w's own direction (or +x at rest)
    if undefined.any():
        beta = np.where(undefined, 0.0, beta)
        base = np.where(undefined, np.where(rho > 0, wz, 1.0), vz)
        base = base / np.abs(base)
        radial = rho * np.cos(delta - beta)
        radial = np.where(undefined, rho, radial)
    else:
        base = vz / np.abs(vz)
        radial = rho * np.cos(delta - beta)
    r_new = np.minimum(np.maximum(radial, lo), hi)
    return r_new * base * np.exp(1j * beta)


def project_paper(
    v: np.ndarray, u: np.ndarray, lim, dt: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Eq. 15–22 as printed, repaired (docs/paper.md S5 ``paper`` mode).

    Returns (u' (n, 2), changed (n,), fallbacks): ``fallbacks`` counts vehicles where
    the heading equation had no real root and the tangent point was used.
    """
    alpha = np.hypot(u[:, 0], u[:, 1])
    speed = np.hypot(v[:, 0], v[:, 1])
    safe_speed = np.where(speed > 0, speed, 1.0)
    lo = np.maximum(lim.a_min, (lim.v_min - speed) / dt)
    hi = np.minimum(lim.a_max, (lim.v_max - speed) / dt)
    a_new = np.minimum(np.maximum(alpha, np.maximum(lo, 0.0)), np.maximum(hi, 0.0))
    vhat = np.where((speed > 0)[:, None], v / safe_speed[:, None], np.array([1.0, 0.0]))
    resize = a_new != alpha
    # a vanishing |u| has no usable direction to scale along: push along v̂ instead
    along_v = resize & (alpha < 1e-12)
    scale = np.divide(a_new, alpha, out=np.ones_like(alpha), where=resize & ~along_v)
    scaled = np.where(along_v[:, None], vhat * a_new[:, None], u * scale[:, None])
    changed = a_new != alpha
    # Eq. 19–22: heading
    theta = np.arctan2(v[:, 1], v[:, 0])
    w = v + scaled * dt
    delta = wrap(np.arctan2(w[:, 1], w[:, 0]) - theta)
    over = delta > lim.omega_max * dt
    under = delta < lim.omega_min * dt
    turn = (over | under) & (speed > 0)
    fallbacks = 0
    out = scaled
    if turn.any():
        tb = theta + np.where(over, lim.omega_max * dt, lim.omega_min * dt)
        eb = np.stack([np.cos(tb), np.sin(tb)], axis=1)
        along = np.einsum("ij,ij->i", eb, v)
        cross = eb[:, 0] * v[:, 1] - eb[:, 1] * v[:, 0]
        disc = (a_new * dt) ** 2 - cross**2
        fallbacks = int(np.count_nonzero(turn & (disc < 0)))
        root = np.sqrt(np.maximum(disc, 0.0))
        sig = np.stack([along + root, along - root], axis=1)  # (n, 2)
        cand = (sig[:, :, None] * eb[:, None, :] - v[:, None, :]) / dt  # (n, 2, 2)
        ref_dir = np.arctan2(scaled[:, 1], scaled[:, 0])
        gap = np.abs(wrap(np.arctan2(cand[:, :, 1], cand[:, :, 0]) - ref_dir[:, None]))
        gap = np.where(sig > 0, gap, np.inf)
        pick = np.argmin(gap, axis=1)
        chosen = cand[np.arange(len(pick)), pick]
        ok = turn & np.isfinite(gap.min(axis=1))
        out = np.where(ok[:, None], chosen, scaled)
        changed = changed | ok
    return out, changed, fallbacks


def project_vertical(
    zdot: np.ndarray, uz: np.ndarray, lim, A, B, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 23–25: clip u_z (n,) so the predicted ż⁺ = A ż + B u_z keeps ż and z̈ in bounds.

    ``lim`` has zdot_min/max (m/s) and zddot_min/max (m/s²); realised z̈ = (ż⁺ − ż)/Δt.
    A climb rate outside its band returns at the largest admissible z̈ (:func:`rate_band`).
    Returns (u_z', changed).
    """
    lo, hi = rate_band(zdot, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, dt)
    base = A * zdot
    u_hi = (hi - base) / B
    u_lo = (lo - base) / B
    out = np.minimum(np.maximum(uz, u_lo), u_hi)
    return out, out != uz
