"""The paper's decoupled autopilot model, Eq. 5 with its typos fixed (docs/paper.md S1, S6).

Pure numpy, no I/O. State of a fleet: an (n, 6) array ``x, y, z, v_x, v_y, v_z`` in the
scenario frame (ENU, m and m/s). References: an (n, 3) array ``v_xc, v_yc, z_c``
(m/s, m/s, m), held constant over a step (zero-order hold).

Continuous model::

    ẋ = v_x,  ẏ = v_y,  ż = v_z
    v̇_x = (v_xc − v_x)/τ_v,   v̇_y = (v_yc − v_y)/τ_v
    z̈ = −ż/τ_ż + (z_c − z)/τ_z

A step integrates this exactly: the horizontal channel in closed form, the vertical
channel with a precomputed 2×2 matrix exponential. Time constants may differ per
vehicle (arrays of shape (n,)) or be scalars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def expm_2x2(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a stack of 2×2 matrices, shape (..., 2, 2).

    Scaling and squaring with a 20-term Taylor series: for the small, well-conditioned
    matrices of this model (‖M‖ ≲ 1 after scaling) it is accurate to machine precision.
    """
    M = np.asarray(M, dtype=float)
    norm = np.max(np.abs(M).sum(axis=-1))
    s = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0 else 0
    A = M / (2.0**s)
    eye = np.broadcast_to(np.eye(2), A.shape)
    term = eye.copy()
    out = eye.copy()
    for k in range(1, 21):
        term = term @ A / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


@dataclass(frozen=True)
class Discretisation:
    """Exact one-step transition of Eq. 5 over ``dt`` with references held.

    The step is linear: ``state⁺ = state·Φᵀ + refs·Γᵀ`` per vehicle. ``e = exp(−dt/τ_v)``
    and ``g = τ_v(1 − e)`` (n,): ``v⁺ = v_c + (v − v_c)e`` and
    ``x⁺ = x + v_c·dt + (v − v_c)·g``; ``phi`` (n, 2, 2) propagates (z − z_c, ż).
    ``phi_t`` (n, 6, 6) and ``gam_t`` (n, 3, 6) are the transposed maps; when every
    vehicle has the same constants, ``shared`` holds the (6, 6) and (3, 6) ones.
    """

    dt: float
    tau_v: np.ndarray
    e: np.ndarray
    g: np.ndarray
    phi: np.ndarray
    phi_t: np.ndarray
    gam_t: np.ndarray
    shared: tuple[np.ndarray, np.ndarray] | None


def discretise(tau_v, tau_z, tau_zdot, dt: float, n: int) -> Discretisation:
    """Precompute the exact step for n vehicles (time constants scalar or (n,), s)."""
    tau_v = np.broadcast_to(np.asarray(tau_v, dtype=float), (n,)).copy()
    tau_z = np.broadcast_to(np.asarray(tau_z, dtype=float), (n,))
    tau_zdot = np.broadcast_to(np.asarray(tau_zdot, dtype=float), (n,))
    e = np.exp(-dt / tau_v)
    g = tau_v * (1.0 - e)
    # d/dt [z − z_c, ż] = [[0, 1], [−1/τ_z, −1/τ_ż]] [z − z_c, ż]  (z_c held)
    A = np.zeros((n, 2, 2))
    A[:, 0, 1] = 1.0
    A[:, 1, 0] = -1.0 / tau_z
    A[:, 1, 1] = -1.0 / tau_zdot
    phi = expm_2x2(A * dt)
    Phi = np.zeros((n, 6, 6))
    Gam = np.zeros((n, 6, 3))
    for axis in (0, 1):  # x, y and their velocities
        Phi[:, axis, axis] = 1.0
        Phi[:, axis, 3 + axis] = g
        Gam[:, axis, axis] = dt - g
        Phi[:, 3 + axis, 3 + axis] = e
        Gam[:, 3 + axis, axis] = 1.0 - e
    Phi[:, 2, 2] = phi[:, 0, 0]
    Phi[:, 2, 5] = phi[:, 0, 1]
    Gam[:, 2, 2] = 1.0 - phi[:, 0, 0]
    Phi[:, 5, 2] = phi[:, 1, 0]
    Phi[:, 5, 5] = phi[:, 1, 1]
    Gam[:, 5, 2] = -phi[:, 1, 0]
    phi_t = np.ascontiguousarray(Phi.transpose(0, 2, 1))
    gam_t = np.ascontiguousarray(Gam.transpose(0, 2, 1))
    shared = None
    if n and np.all(phi_t == phi_t[0]) and np.all(gam_t == gam_t[0]):
        shared = (phi_t[0].copy(), gam_t[0].copy())
    return Discretisation(dt, tau_v, e, g, phi, phi_t, gam_t, shared)


def step(state: np.ndarray, refs: np.ndarray, d: Discretisation) -> np.ndarray:
    """Advance the fleet by one step of ``d.dt`` s (Eq. 5, exact under zero-order hold).

    Args:
        state: (n, 6) x, y, z, v_x, v_y, v_z (m, m/s).
        refs: (n, 3) autopilot references v_xc, v_yc (m/s) and z_c (m).
        d: the discretisation from :func:`discretise`.

    Returns:
        The (n, 6) state at t + dt.
    """
    if d.shared is not None:
        phi_t, gam_t = d.shared
        return state @ phi_t + refs @ gam_t
    return np.einsum("ni,nij->nj", state, d.phi_t) + np.einsum("ni,nij->nj", refs, d.gam_t)


def derivatives(state: np.ndarray, refs: np.ndarray, tau_v, tau_z, tau_zdot) -> np.ndarray:
    """Right-hand side of Eq. 5 as a first-order system: d/dt of the (n, 6) state.

    Used by oracle tests (against a fine Runge–Kutta integration) and by clients that
    need the instantaneous acceleration (telemetry). Shapes as in :func:`step`.
    """
    out = np.empty_like(state)
    out[:, 0:3] = state[:, 3:6]
    out[:, 3:5] = (refs[:, :2] - state[:, 3:5]) / np.asarray(tau_v, dtype=float).reshape(-1, 1)
    out[:, 5] = -state[:, 5] / np.asarray(tau_zdot, dtype=float) + (
        refs[:, 2] - state[:, 2]
    ) / np.asarray(tau_z, dtype=float)
    return out
