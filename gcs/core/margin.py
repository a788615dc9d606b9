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


def _gathered(K: np.ndarray, n: int):
    """K's nonzeros as padded gather arrays (w, slot, rest), each (n, t) for the largest
    row count t: u[i] = Σ_r w[i, r] × the state row of sample ``slot[i, r]`` (0 newest),
    agent·2 + component ``rest[i, r]`` (padding: weight 0 on sample 0, row 0)."""
    rows, cols = np.nonzero(K)
    m = 2 * n
    counts = np.bincount(rows, minlength=n)
    rank = np.arange(len(rows)) - np.repeat(np.cumsum(counts) - counts, counts)
    t = int(counts.max())
    w = np.zeros((n, t))
    slot = np.zeros((n, t), dtype=np.intp)
    rest = np.zeros((n, t), dtype=np.intp)
    w[rows, rank] = K[rows, cols]
    slot[rows, rank] = cols // m
    rest[rows, rank] = cols % m
    return w, slot, rest


def cycle_monodromy(
    n: int,
    cycle: list[tuple[list[tuple[int, int, float]], int]],
    self_age: float,
    gains: tuple[float, float, float],
    pinned: bool,
    plant: tuple[np.ndarray, np.ndarray],
    dt: float,
) -> np.ndarray | None:
    """The map (D, D) of one switching cycle on the history state X = [x_k, x_{k−1}, …]
    (docs/paper.md S12), or None when it grows without bound (certainly unstable).

    The identity is propagated step by step. K's rows have only the few (slot, neighbour)
    terms of :func:`feedback_row`, so u = K X is a gather of those rows times their
    weights, summed per agent (rows padded to the longest), and the shift register is a
    ring of ``slots`` sample blocks whose head moves back one block a step instead of
    copying the whole state: n·t·D per step for t terms per row (about 10) instead of
    2n·D² + D²."""
    ages = [self_age] + [a for edges, _ in cycle for *_, a in edges]
    slots = max(2, math.ceil(max(ages) / dt - 1e-12) + 1)
    with np.errstate(over="ignore", invalid="ignore"):  # growth is caught per topology
        return _propagate(n, cycle, self_age, gains, pinned, plant, dt, slots)


def _propagate(n, cycle, self_age, gains, pinned, plant, dt, slots) -> np.ndarray | None:
    m = 2 * n
    D = m * slots
    A, b = plant
    ring = np.eye(D).reshape(slots, m, D)  # ring[(head + s) % slots] = sample s (0 newest)
    head = 0
    for edges, steps in cycle:
        K = feedback_row(n, edges, self_age, gains, pinned, dt, slots)
        w, slot, rest = _gathered(K, n)
        # the state row of each term for every head position of the ring: (slots, n, t)
        where = ((np.arange(slots)[:, None, None] + slot) % slots) * m + rest
        w3 = w.T[:, :, None].copy()  # (t, n, 1)
        where = where.transpose(0, 2, 1).copy()  # (slots, t, n)
        flat = ring.reshape(slots * m, D)
        term = np.empty((n, D))
        u = np.empty((n, D))
        for _ in range(steps):
            # term by term (t gathers of n rows each, cache-sized) rather than one (n, t, D)
            rows = where[head]
            np.take(flat, rows[0], axis=0, out=u)
            u *= w3[0]
            for r in range(1, len(w3)):
                np.take(flat, rows[r], axis=0, out=term)
                term *= w3[r]
                u += term
            cur = ring[head].reshape(n, 2, D)
            p, v = cur[:, 0], cur[:, 1]
            head = (head - 1) % slots  # the oldest sample's block takes the new one
            new = ring[head].reshape(n, 2, D)
            new[:, 0] = A[0, 0] * p + A[0, 1] * v + b[0] * u
            new[:, 1] = A[1, 0] * p + A[1, 1] * v + b[1] * u
        norm = np.abs(ring).max()
        if not np.isfinite(norm) or norm > 1e100:
            return None
    return ring[(head + np.arange(slots)) % slots].reshape(D, D)


def _without_common(X: np.ndarray) -> np.ndarray:
    """X (D, D) restricted to the orthogonal complement of the floating common position
    (every position equal, velocities zero: an exact eigenvector of eigenvalue 1 of an
    unpinned axis). A Householder reflector H maps e_0 to that direction, so (H X H)[1:, 1:]
    is Qᵀ X Q for an orthonormal basis Q of the complement, in O(D²)."""
    D = X.shape[0]
    c = np.zeros(D)
    c[0::2] = 1.0 / math.sqrt(D / 2)
    v = c.copy()
    v[0] += 1.0  # c[0] > 0: H = I − 2vvᵀ/vᵀv maps e_0 to −c
    v /= np.linalg.norm(v)
    # H X H = X − 2v(vᵀX) − 2(Xv)vᵀ + 4(vᵀXv) vvᵀ
    vX = v @ X
    Xv = X @ v
    HXH = X - 2.0 * np.outer(v, vX) - 2.0 * np.outer(Xv, v) + 4.0 * (vX @ v) * np.outer(v, v)
    return HXH[1:, 1:]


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
    < 1: the disagreement decays over every cycle (stable); ≥ 1: it does not."""
    X = cycle_monodromy(n, cycle, self_age, gains, pinned, plant, dt)
    if X is None:
        return math.inf
    if not pinned:
        X = _without_common(X)
    return float(np.max(np.abs(np.linalg.eigvals(X))))
