"""Uniform-delay stability margin of the linearised formation loop (docs/paper.md S3, S12).

With every delay equal to T (self delays included) and no saturation, each
eigenvalue μ of the coupling matrix (L for the floating channels, L + B for the
pinned ones) gives a characteristic equation

    s² + k3·s + μ (k1 + c·s) e^{−sT} = 0.

At T = 0 every root with μ ≠ 0 is stable for positive gains. Roots cross the
imaginary axis at s = jω where |jω(jω + k3)| = |μ|·|k1 + jcω|, i.e. the positive root of

    ω⁴ + (k3² − |μ|²c²) ω² − |μ|² k1² = 0,

and the smallest T > 0 with e^{−jωT} = −jω(jω + k3) / (μ (k1 + jcω)) is the margin
of that eigenvalue. The loop's margin is the minimum over eigenvalues.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def eigen_margin(mu: complex, k1: float, c: float, k3: float) -> tuple[float, float]:
    """(T, ω): smallest uniform delay T (s) at which eigenvalue μ's loop loses stability,
    and the crossing frequency ω (rad/s). μ = 0 (the floating mode) gives (inf, 0)."""
    m2 = abs(mu) ** 2
    if m2 < 1e-18:
        return math.inf, 0.0
    b = k3 * k3 - m2 * c * c
    w2 = (-b + math.sqrt(b * b + 4.0 * m2 * k1 * k1)) / 2.0
    w = math.sqrt(w2)
    s = 1j * w
    rhs = -s * (s + k3) / (mu * (k1 + c * s))
    # e^{−jωT} = rhs  ⇒  ωT = −arg(rhs) (mod 2π), smallest positive
    phase = (-np.angle(rhs)) % (2.0 * math.pi)
    return float(phase / w), float(w)


def uniform_delay_margin(
    eigenvalues: Iterable[complex], k1: float, c: float, k3: float
) -> tuple[float, complex]:
    """(T_margin, critical μ) over a set of eigenvalues; μ = 0 entries are ignored."""
    best = (math.inf, 0j)
    for mu in eigenvalues:
        t, _ = eigen_margin(complex(mu), k1, c, k3)
        if t < best[0]:
            best = (t, complex(mu))
    return best


# --- periodic switching: the sampled-data loop over one cycle (Floquet) ---------------


def _channel_plant(channel: str, dt: float, tau_v: float, tau_z: float, tau_zdot: float):
    """(A (2, 2), b (2,)) of one axis in deviation coordinates (position, velocity),
    s⁺ = A s + b u, for the inverted Eq. 5 autopilot held over a step (docs/paper.md S2, S6)."""
    if channel == "xy":
        e = math.exp(-dt / tau_v)
        g = tau_v * (1.0 - e)
        return np.array([[1.0, dt], [0.0, 1.0]]), np.array([tau_v * (dt - g), g])
    # z: z_c = z + r ż + τ_z u; (z − z_c, ż) is propagated by Φ = exp(A dt)
    from gcs.core.model import expm_2x2

    Ac = np.array([[0.0, 1.0], [-1.0 / tau_z, -1.0 / tau_zdot]])
    phi = expm_2x2(Ac * dt)
    r = tau_z / tau_zdot
    # d = z − z_c = −r ż − τ_z u
    A = np.array(
        [
            [1.0, r - phi[0, 0] * r + phi[0, 1]],
            [0.0, -phi[1, 0] * r + phi[1, 1]],
        ]
    )
    b = np.array([tau_z - phi[0, 0] * tau_z, -phi[1, 0] * tau_z])
    return A, b


def _read_weights(age: float, dt: float) -> list[tuple[int, np.ndarray]]:
    """How a read ``age`` s old combines history slots: [(slot, W (2, 2))], (p, v) of the
    read = Σ W @ (p, v) of the slot (cubic Hermite positions, linear velocities, as
    :func:`gcs.core.history.hermite`)."""
    steps = age / dt
    back = math.ceil(steps - 1e-12)
    if back <= 0:
        return [(0, np.eye(2))]
    th = back - steps
    th2 = th * th
    h01 = th2 * (3.0 - 2.0 * th)
    h11 = th2 * dt * (th - 1.0)
    h10 = h11 + (th - th2) * dt
    w0 = np.array([[1.0 - h01, h10], [0.0, 1.0 - th]])
    w1 = np.array([[h01, h11], [0.0, th]])
    return [(back, w0), (back - 1, w1)]


def feedback_row(
    n: int,
    edges: list[tuple[int, int, float]],
    self_age: float,
    gains: tuple[float, float, float],
    pinned: bool,
    dt: float,
    slots: int,
) -> np.ndarray:
    """K (n, D): u = K X for the history state X_k = [x_k, x_{k−1}, …] (``slots``
    samples of n agents' (p, v) on one axis, D = 2·n·slots), one topology with constant
    delays. ``edges`` are (src, dst, age_s): dst reads src ``age_s`` old; ``self_age`` is
    τ_ii. The law is Eq. 11 in deviation coordinates (the moving frame of docs/paper.md S3b):
    u_i = Σ_j a_ij [k1 Δp + c Δv] − pin (k1 p_i + c v_i)(t − τ_ii) − k3 v_i(t).
    """
    k1, c, k3 = gains
    D = 2 * n * slots
    K = np.zeros((n, D))
    kv = np.array([k1, c])

    def add(i: int, j: int, age: float, sign: float) -> None:
        for slot, W in _read_weights(age, dt):
            base = (slot * n + j) * 2
            K[i, base : base + 2] += sign * (kv @ W)

    for src, dst, age in edges:
        add(dst, src, age, 1.0)
        add(dst, dst, self_age, -1.0)
    if pinned:
        for i in range(n):
            add(i, i, self_age, -1.0)
    for i in range(n):
        K[i, 2 * i + 1] -= k3
    return K


def cycle_radius(
    n: int,
    cycle: list[tuple[list[tuple[int, int, float]], int]],
    self_age: float,
    gains: tuple[float, float, float],
    pinned: bool,
    plant: tuple[np.ndarray, np.ndarray],
    dt: float,
) -> float:
    """Spectral radius of the monodromy of one switching cycle, [(edges, steps), …],
    excluding the floating common position of an unpinned axis (an exact eigenvalue 1).
    < 1: the disagreement decays over every cycle (stable); ≥ 1: it does not.

    The map is applied step by step to the identity (a shift register plus one new
    sample), 2n·D² per step instead of D³ per matrix product.
    """
    ages = [self_age] + [a for edges, _ in cycle for *_, a in edges]
    slots = max(2, math.ceil(max(ages) / dt - 1e-12) + 1)
    D = 2 * n * slots
    A, b = plant
    X = np.eye(D)
    m = 2 * n
    for edges, steps in cycle:
        K = feedback_row(n, edges, self_age, gains, pinned, dt, slots)
        for _ in range(steps):
            u = K @ X  # (n, D)
            new = np.empty((m, D))
            cur = X[:m].reshape(n, 2, D)
            new3 = new.reshape(n, 2, D)
            new3[:, 0] = A[0, 0] * cur[:, 0] + A[0, 1] * cur[:, 1] + b[0] * u
            new3[:, 1] = A[1, 0] * cur[:, 0] + A[1, 1] * cur[:, 1] + b[1] * u
            X[m:] = X[:-m].copy()
            X[:m] = new
        norm = np.abs(X).max()
        if not np.isfinite(norm):
            return math.inf
        if norm > 1e100:  # growing without bound: certainly unstable
            return math.inf
    if not pinned:
        common = np.zeros(D)
        common[0::2] = 1.0  # every position in every slot equal, velocities zero
        q, _ = np.linalg.qr(np.column_stack([common, np.eye(D)[:, 1:]]))
        Q = q[:, 1:]
        X = Q.T @ X @ Q
    return float(np.max(np.abs(np.linalg.eigvals(X))))
