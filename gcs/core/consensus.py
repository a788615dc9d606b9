"""The consensus formation laws: Eq. 11–14 (improved protocol) and Eq. 8 (basic).

Per receiver i, with delayed reads of itself (τ_ii) and of its neighbours (τ_ij)::

    u_i = Σ_j a_ij { k1 [ξ_j(t−τ_ij) − ξ_i(t−τ_ii) − r_ji] + c [ζ_j(t−τ_ij) − ζ_i(t−τ_ii)] }
          − b_i m ⊙ { k1 [ξ_i(t−τ_ii) − r_i − ξ_0(t−τ_ii)] + c [ζ_i(t−τ_ii) − ζ*] }
          + ζ̇* − k3 (ζ_i(t) − ζ*)

with c = 2/k2 (docs/paper.md S3) or k2 (Eq. 11 as printed) and r_ji = r_j − r_i. The pinning
line is docs/paper.md S4 (mask m, b_i = 1). Eq. 8 is the special case k1 = 1, c = α, k3 = 0,
no pinning.

Computation. With the per-row value y = k1 (ξ − r_src − F(s)) + c ζ, where F(s) is the
exchange frame (0 as printed, P0(s) in the moving frame of docs/paper.md S3b), the law is the
linear form

    u_i = Σ_j a_ij y_j − D_i ⊙ y_i − k3 ζ_i(t) + β_i,
    D_i = (Σ_j a_ij) 1 + b_i m,     β_i = k3 ζ* + b_i m ⊙ (k1 ξ_0(s_i) + c ζ*) + ζ̇*

(ξ_0 in the same frame as the reads). :func:`row_values` builds y, :func:`coupling` D,
:func:`reference_bias` β, and :func:`consensus_command` the sum, so the controller can
cache D per topology and β per reference segment.

:func:`row_values_t` and :func:`consensus_command_t` are the same law on component-major
rows (3, E), the layout the controller uses: numpy then loops along the row axis, several
times faster for thousands of rows than over E inner loops of length 3.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from gcs.core.graph import EdgeSet


@lru_cache(maxsize=64)
def _gain_matrix(k1: float, c: float) -> np.ndarray:
    """(6, 3) map of a read (ξ, ζ) to k1·ξ + c·ζ."""
    K = np.zeros((6, 3))
    K[:3] = np.eye(3) * k1
    K[3:] = np.eye(3) * c
    K.setflags(write=False)
    return K


def row_values(reads: np.ndarray, offsets: np.ndarray, k1: float, c: float) -> np.ndarray:
    """y (E, 3) = k1 (ξ − offsets) + c ζ for reads (E, 6) and offsets (E, 3) in metres.

    ``offsets`` is the sender's formation offset r_src, plus the frame F(s) if any.
    """
    return reads @ _gain_matrix(k1, c) - k1 * offsets


def coupling(degree: np.ndarray, pin_b: np.ndarray | None, pin_mask: np.ndarray | None):
    """D (n, 3) = in-degree (n,) on every axis plus b_i·m on the pinned axes."""
    d = np.repeat(np.asarray(degree, dtype=float).reshape(-1, 1), 3, axis=1)
    if pin_mask is not None and pin_b is not None:
        d += np.asarray(pin_b, dtype=float).reshape(-1, 1) * pin_mask
    return d


def reference_bias(
    zeta_ref: np.ndarray,
    k1: float,
    c: float,
    k3: float,
    pin_b: np.ndarray | None = None,
    pin_mask: np.ndarray | None = None,
    leader: np.ndarray | None = None,
    zeta_ref_dot: np.ndarray | None = None,
) -> np.ndarray:
    """β (n, 3) or (3,) = k3 ζ* + b m ⊙ (k1 ξ_0 + c ζ*) + ζ̇*; ``leader`` (n, 3) is ξ_0(s_i)."""
    beta = k3 * np.asarray(zeta_ref, dtype=float)
    if pin_mask is not None and leader is not None:
        b = 1.0 if pin_b is None else np.asarray(pin_b, dtype=float).reshape(-1, 1)
        beta = beta + b * pin_mask * (k1 * leader + c * zeta_ref)
    if zeta_ref_dot is not None:
        beta = beta + zeta_ref_dot
    return beta


def consensus_command(
    edges: EdgeSet,
    y: np.ndarray,
    weights: np.ndarray,
    coupling_d: np.ndarray,
    velocity_now: np.ndarray,
    k3: float,
    bias: np.ndarray,
) -> np.ndarray:
    """Commanded acceleration u (n, 3), m/s², of the whole fleet (Eq. 11 with pinning).

    Args:
        edges: the read rows (each receiver's segment starts with its self read).
        y: (E, 3) :func:`row_values` of the reads.
        weights: (E, 1) a_ij(t) per row (0 on self rows and on inactive links).
        coupling_d: (n, 3) :func:`coupling` of the in-degrees and the pinning.
        velocity_now: (n, 3) ζ_i(t), undelayed (the k3 term).
        k3: velocity-tracking gain.
        bias: (n, 3) or (3,) :func:`reference_bias`.
    """
    total = np.add.reduceat(weights * y, edges.starts, axis=0)
    u = total - coupling_d * y[edges.starts]
    u -= k3 * velocity_now
    u += bias
    return u


def row_values_t(reads_t: np.ndarray, offsets_t: np.ndarray, k1: float, c: float) -> np.ndarray:
    """:func:`row_values` component-major: y (3, E) from reads (6, E) and offsets (3, E).

    The same per-row value (k1 ξ + c ζ) − k1·offsets, with every operation running along
    the row axis: an (E, 3) array makes numpy loop over E inner loops of length 3,
    several times slower for thousands of rows. ``offsets_t`` is overwritten.
    """
    y = k1 * reads_t[:3]
    y += c * reads_t[3:]
    offsets_t *= k1
    y -= offsets_t
    return y


def consensus_command_t(
    edges: EdgeSet,
    y_t: np.ndarray,
    weights: np.ndarray,
    coupling_d: np.ndarray,
    velocity_now: np.ndarray,
    k3: float,
    bias: np.ndarray,
) -> np.ndarray:
    """:func:`consensus_command` for component-major row values y (3, E): u (n, 3).

    The per-receiver sums Σ_j a_ij y_j are sparse products done as one ``bincount`` per
    axis over the rows (sorted by receiver: each sum adds its rows in row order, from
    0.0). Other arguments as in :func:`consensus_command`.
    """
    n = edges.n
    w = np.asarray(weights, dtype=float).reshape(-1)
    wy = y_t * w
    u = np.empty((n, 3))
    u_t = u.T
    # bincount adds the rows in order from 0.0, as gcs.core.kernels.jit.consensus does
    # (reduceat would be faster below ~2000 rows, but it sums segments of 9 or more rows
    # pairwise, in another order: not the kernel's bits)
    for j in range(3):
        u_t[j] = np.bincount(edges.dst, weights=wy[j], minlength=n)
    own = y_t.take(edges.starts, axis=1)
    own *= coupling_d.T
    u_t -= own
    u_t -= k3 * velocity_now.T
    bias = np.asarray(bias, dtype=float)
    u_t += bias.T if bias.ndim == 2 else bias[:, None]
    return u
