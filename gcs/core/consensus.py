"""The consensus formation laws: Eq. 11–14 (improved protocol) and Eq. 8 (basic).

Per receiver i, with delayed reads of itself (τ_ii) and of its neighbours (τ_ij)::

    u_i = Σ_j a_ij { k1 [ξ_j(t−τ_ij) − ξ_i(t−τ_ii) − r_ji] + c [ζ_j(t−τ_ij) − ζ_i(t−τ_ii)] }
          − b_i m ⊙ { k1 [ξ_i(t−τ_ii) − r_i − ξ_0(t−τ_ii)] + c [ζ_i(t−τ_ii) − ζ*] }
          + ζ̇* − k3 (ζ_i(t) − ζ*)

with c = 2/k2 (NOTES S3) or k2 (Eq. 11 as printed) and r_ji = r_j − r_i. The pinning
line is NOTES S4 (mask m, b_i = 1). Eq. 8 is the special case k1 = 1, c = α, k3 = 0,
no pinning. The reads' positions may be expressed in a moving frame (ξ − P0(s)); the
law is the same, only the caller's frame differs (NOTES S3b).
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


def consensus_command(
    edges: EdgeSet,
    reads: np.ndarray,
    row_offsets: np.ndarray,
    weights: np.ndarray,
    degree: np.ndarray,
    velocity_now: np.ndarray,
    zeta_ref: np.ndarray,
    k1: float,
    c: float,
    k3: float,
    pin_mask: np.ndarray | None = None,
    pin_leader: np.ndarray | None = None,
    zeta_ref_dot: np.ndarray | None = None,
) -> np.ndarray:
    """Commanded acceleration u (n, 3), m/s², of the whole fleet (Eq. 11 with pinning).

    Args:
        edges: the read rows (self read first in each receiver's segment).
        reads: (E, 6) delayed states ξ, ζ per row.
        row_offsets: (E, 3) what to subtract from each row's position: the formation
            offset of the row's *sender*, r_src, plus P0(s) when the exchange is in the
            moving frame (NOTES S3b).
        weights: (E, 1) a_ij(t) per row (0 on self rows and on inactive links).
        degree: (n, 1) Σ_j a_ij(t).
        velocity_now: (n, 3) ζ_i(t), undelayed (the k3 term).
        zeta_ref: (3,) ζ*.
        k1, c, k3: gains (c is the relative-velocity weight).
        pin_mask: (3,) m; None for no pinning.
        pin_leader: (n, 3) ξ_0(t − τ_ii) in the same frame as the reads (with pin_mask).
        zeta_ref_dot: (3,) ζ̇*, zero when omitted.
    """
    # y = k1 (ξ − r_src) + c ζ per row; the law is Σ_j a_ij (y_j − y_i)
    y = reads @ _gain_matrix(k1, c) - k1 * row_offsets
    total = np.add.reduceat(weights * y, edges.starts, axis=0)
    y_self = y[edges.starts]
    u = total - degree * y_self
    if k3:
        u -= k3 * (velocity_now - zeta_ref)
    if pin_mask is not None and pin_leader is not None:
        # k1(ξ_i − r_i − ξ_0) + c(ζ_i − ζ*) = y_self − k1·ξ_0 − c·ζ*
        u -= pin_mask * (y_self - k1 * pin_leader - c * zeta_ref)
    if zeta_ref_dot is not None:
        u += zeta_ref_dot
    return u
