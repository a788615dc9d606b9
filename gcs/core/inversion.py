"""Autopilot inversion, the first lines of Eq. 12–14 (docs/paper.md S2).

Turns a commanded acceleration into the references of the Eq. 5 autopilot::

    v_xc = v_x + τ_v u_x,   v_yc = v_y + τ_v u_y,   z_c = z + (τ_z/τ_ż) ż + τ_z u_z

(Eq. 14 prints τ_z/τ_z; only τ_z/τ_ż gives z̈ = u_z.) :class:`Inversion` precomputes
the per-vehicle constants and computes each reference element-wise, in this order:
v_x + τ_v u_x, and (z + (τ_z/τ_ż) ż) + τ_z u_z. Not as a matrix product: BLAS may fuse a
multiply and an add (FMA) and round once where the compiled kernel
(:func:`gcs.core.kernels.jit.invert`) rounds twice, so the two would differ in the last bit.
"""

from __future__ import annotations

import numpy as np


class Inversion:
    """The inversion for n vehicles with time constants (s), scalars or (n,) arrays."""

    def __init__(self, tau_v, tau_z, tau_zdot, n: int) -> None:
        tv = np.broadcast_to(np.asarray(tau_v, dtype=float), (n,))
        tz = np.broadcast_to(np.asarray(tau_z, dtype=float), (n,))
        tzd = np.broadcast_to(np.asarray(tau_zdot, dtype=float), (n,))
        S = np.zeros((n, 6, 3))  # refs = state·S + u·U (the map, for analysis)
        U = np.zeros((n, 3, 3))
        S[:, 3, 0] = S[:, 4, 1] = 1.0
        S[:, 2, 2] = 1.0
        S[:, 5, 2] = tz / tzd
        U[:, 0, 0] = U[:, 1, 1] = tv
        U[:, 2, 2] = tz
        self.S, self.U = S, U
        self.shared = (S[0], U[0]) if n and np.all(S[0] == S) and np.all(U[0] == U) else None
        """(S, U) of every vehicle when all have the same constants, else None."""
        self.tau_v = np.ascontiguousarray(tv)
        self.ratio = np.ascontiguousarray(tz / tzd)
        self.tau_z = np.ascontiguousarray(tz)

    def __call__(self, u: np.ndarray, state: np.ndarray) -> np.ndarray:
        """References (n, 3) ``v_xc, v_yc, z_c`` from u (n, 3) m/s² and state (n, 6)."""
        refs = np.empty((state.shape[0], 3))
        np.multiply(self.tau_v, u[:, 0], out=refs[:, 0])
        refs[:, 0] += state[:, 3]
        np.multiply(self.tau_v, u[:, 1], out=refs[:, 1])
        refs[:, 1] += state[:, 4]
        z = self.ratio * state[:, 5]
        z += state[:, 2]
        z += self.tau_z * u[:, 2]
        refs[:, 2] = z
        return refs


def invert(u: np.ndarray, state: np.ndarray, tau_v, tau_z, tau_zdot) -> np.ndarray:
    """One-off form of :class:`Inversion`: references (n, 3) from u (n, 3) and state (n, 6)."""
    return Inversion(tau_v, tau_z, tau_zdot, state.shape[0])(u, state)
