"""Guidance laws: from a goal to the autopilot references (v_xc, v_yc, z_c) of Eq. 5.

Pure numpy, vectorised over the vehicles passed in (shapes (m, 2) horizontal ENU m or
m/s, (m,) scalars). Two families:

* multicopter laws command velocity directly (a saturated proportional position loop,
  gain ``1/(4 τ_v)`` by default: with the first-order velocity response of Eq. 5 the
  closed loop ``τ_v s² + s + K`` is then critically damped);
* fixed-wing laws (loiter, go-to) compute a desired acceleration and invert the
  velocity loop exactly as the consensus controller does (docs/paper.md S2):
  ``v_c = v + τ_v·u``, with ``u`` limited in its tangential and normal parts by the
  acceleration and heading-rate limits (Eq. 6).

Vertical: ``z_c`` is either an altitude target or, for a climb-rate command ``ż``,
``z_c = z + (τ_z/τ_ż)·ż`` (the steady climb rate of Eq. 5 is ``(τ_ż/τ_z)(z_c − z)``).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "clamp_climb",
    "clamp_speed",
    "climb_ref",
    "goto_accel",
    "invert_velocity_loop",
    "loiter_accel",
    "loiter_radius",
    "position_loop",
    "unit_or",
]


def unit_or(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Row-wise unit vectors of (m, 2) ``v``; rows shorter than 1e-6 take ``fallback``'s."""
    n = np.hypot(v[:, 0], v[:, 1])
    ok = n > 1e-6
    out = np.empty_like(v)
    out[ok] = v[ok] / n[ok, None]
    if not ok.all():
        f = np.broadcast_to(fallback, v.shape)[~ok]
        fn = np.hypot(f[:, 0], f[:, 1])
        fn = np.where(fn > 1e-9, fn, 1.0)
        out[~ok] = f / fn[:, None]
        bad = np.hypot(out[:, 0], out[:, 1]) < 0.5
        out[bad] = (1.0, 0.0)
    return out


def position_loop(
    pos: np.ndarray, target: np.ndarray, gain: np.ndarray | float, vmax: np.ndarray | float
) -> np.ndarray:
    """Saturated P loop: ``v_c = sat(K (target − pos), vmax)``; (m, 2) m/s."""
    v = (target - pos) * np.reshape(gain, (-1, 1))
    sp = np.hypot(v[:, 0], v[:, 1])
    vmax = np.broadcast_to(vmax, sp.shape)
    scale = np.where(sp > vmax, vmax / np.maximum(sp, 1e-12), 1.0)
    return v * scale[:, None]


def _limit_accel(
    u: np.ndarray,
    v: np.ndarray,
    a_min: np.ndarray | float,
    a_max: np.ndarray | float,
    omega_max: np.ndarray | float,
) -> np.ndarray:
    """Clip u's tangential part to [a_min, a_max] and normal part to |v|·ω_max."""
    sp = np.hypot(v[:, 0], v[:, 1])
    t = unit_or(v, u)
    nrm = np.stack([-t[:, 1], t[:, 0]], axis=1)
    at = np.clip(np.einsum("ij,ij->i", u, t), a_min, a_max)
    an_lim = np.minimum(np.abs(np.broadcast_to(a_max, sp.shape)), sp * np.abs(omega_max))
    an = np.clip(np.einsum("ij,ij->i", u, nrm), -an_lim, an_lim)
    return at[:, None] * t + an[:, None] * nrm


def invert_velocity_loop(v: np.ndarray, u: np.ndarray, tau_v: np.ndarray | float) -> np.ndarray:
    """The velocity reference that makes Eq. 5 accelerate at ``u``: ``v_c = v + τ_v u``.

    This is the autopilot inversion of docs/paper.md S2.
    """
    return v + u * np.reshape(tau_v, (-1, 1))


def loiter_radius(
    radius: np.ndarray | float,
    speed: np.ndarray,
    a_max: np.ndarray | float,
    omega_max: np.ndarray | float,
) -> np.ndarray:
    """A loiter radius the limits can fly: at least ``v²/(0.8 a_max)`` and ``v/(0.8 ω_max)``."""
    r = np.maximum(radius, speed**2 / (0.8 * np.abs(a_max)))
    with np.errstate(divide="ignore"):
        r = np.maximum(r, speed / (0.8 * np.abs(omega_max)))
    return np.maximum(r, 1.0)


def loiter_accel(
    pos: np.ndarray,
    vel: np.ndarray,
    centre: np.ndarray,
    radius: np.ndarray,
    speed: np.ndarray,
    *,
    k_v: float = 0.5,
    k_r: float = 2.0,
    a_min: np.ndarray | float = -np.inf,
    a_max: np.ndarray | float = np.inf,
    omega_max: np.ndarray | float = np.inf,
) -> np.ndarray:
    """Acceleration (m, 2) that flies a clockwise circle (seen from above) at ``speed``.

    A vector field: the desired course is the circle's tangent turned towards the circle
    by ``atan(k_r (r − R)/R)``, tracked with gain ``k_v`` plus the centripetal term.
    """
    rel = pos - centre
    r = np.hypot(rel[:, 0], rel[:, 1])
    er = unit_or(rel, -vel)
    et = np.stack([er[:, 1], -er[:, 0]], axis=1)
    ang = np.arctan(k_r * (r - radius) / radius)
    d = np.cos(ang)[:, None] * et - np.sin(ang)[:, None] * er
    vd = speed[:, None] * d
    ff = -(speed**2 / np.maximum(r, 0.5 * radius))[:, None] * er * np.cos(ang)[:, None]
    u = k_v * (vd - vel) + ff
    return _limit_accel(u, vel, a_min, a_max, omega_max)


def goto_accel(
    pos: np.ndarray,
    vel: np.ndarray,
    target: np.ndarray,
    speed: np.ndarray,
    *,
    k_v: float = 0.5,
    a_min: np.ndarray | float = -np.inf,
    a_max: np.ndarray | float = np.inf,
    omega_max: np.ndarray | float = np.inf,
) -> np.ndarray:
    """Acceleration (m, 2) that flies towards ``target`` at ``speed`` (fixed-wing go-to)."""
    d = unit_or(target - pos, vel)
    u = k_v * (speed[:, None] * d - vel)
    return _limit_accel(u, vel, a_min, a_max, omega_max)


def climb_ref(
    z: np.ndarray,
    zdot: np.ndarray | float,
    tau_z: np.ndarray,
    tau_zdot: np.ndarray,
    dt: float = 0.0,
) -> np.ndarray:
    """``z_c`` for a steady climb rate ``zdot`` (m/s, up): ``z + (τ_z/τ_ż)·zdot + zdot·dt/2``.

    The half-step lead compensates the zero-order hold of ``z_c`` over a step of ``dt``
    (z rises while z_c is held): with it the sampled climb rate settles within ~1e-4 of
    ``zdot`` at 4 m/s and dt = 0.01 s, instead of 2e-2 without.
    """
    return z + ((tau_z / tau_zdot) + 0.5 * dt) * zdot


def clamp_climb(
    z_c: np.ndarray,
    z: np.ndarray,
    zdot_min: np.ndarray | float,
    zdot_max: np.ndarray | float,
    tau_z: np.ndarray,
    tau_zdot: np.ndarray,
) -> np.ndarray:
    """Limit ``z_c − z`` so the steady climb rate stays within [zdot_min, zdot_max]."""
    k = tau_z / tau_zdot
    return z + np.clip(z_c - z, zdot_min * k, zdot_max * k)


def clamp_speed(
    v_c: np.ndarray,
    v_min: np.ndarray | float,
    v_max: np.ndarray | float,
    fallback_dir: np.ndarray,
) -> np.ndarray:
    """Scale each row of ``v_c`` (m, 2) so that ``v_min ≤ |v_c| ≤ v_max``.

    A row shorter than v_min keeps its direction (or ``fallback_dir`` if it has none):
    a fixed-wing is never commanded below its minimum speed.
    """
    sp = np.hypot(v_c[:, 0], v_c[:, 1])
    lo = np.broadcast_to(v_min, sp.shape)
    hi = np.broadcast_to(v_max, sp.shape)
    target = np.clip(sp, lo, hi)
    change = target != sp
    if not change.any():
        return v_c
    out = v_c.copy()
    d = unit_or(v_c[change], fallback_dir[change] if np.ndim(fallback_dir) > 1 else fallback_dir)
    out[change] = d * target[change, None]
    return out
