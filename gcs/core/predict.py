"""Predicting a vehicle's state forward with its own autopilot model (NOTES S2, S6).

The service computes a command for the time it will take effect, from telemetry that is
a step or two old. Extrapolating at constant velocity is not good enough for the
altitude channel (z̈ changes by metres per second squared within a step, and the
projection bounds z̈ over one step), so the newest sample is propagated with the exact
Eq. 5 step under the references the vehicle is flying: ``x(t_s + mΔt) = Φ_m x + Γ_m r``.
Pure numpy.
"""

from __future__ import annotations

import numpy as np

from vehicle_sim.model import discretise


class Predictor:
    """Exact m-step propagation (m = 0..max_steps) for n vehicles with the given constants."""

    def __init__(self, tau_v, tau_z, tau_zdot, dt: float, n: int, max_steps: int = 25) -> None:
        self.dt = dt
        self.n = n
        self.max_steps = max_steps
        phi = np.empty((max_steps + 1, n, 6, 6))
        gam = np.empty((max_steps + 1, n, 3, 6))
        phi[0] = np.eye(6)
        gam[0] = 0.0
        for m in range(1, max_steps + 1):
            d = discretise(tau_v, tau_z, tau_zdot, m * dt, n)
            phi[m] = d.phi_t
            gam[m] = d.gam_t
        self.phi_t, self.gam_t = phi, gam

    def propagate(
        self, state: np.ndarray, refs: np.ndarray, horizon: np.ndarray
    ) -> np.ndarray:
        """States (n, 6) ``horizon`` (n,) seconds after ``state`` (n, 6) under ``refs`` (n, 3).

        Horizons are rounded to whole steps; beyond ``max_steps`` (or negative) the state
        is extrapolated at constant velocity instead.
        """
        m = np.rint(horizon / self.dt).astype(np.intp)
        ok = (m >= 0) & (m <= self.max_steps)
        mm = np.where(ok, m, 0)
        idx = np.arange(self.n)
        out = np.einsum("ni,nij->nj", state, self.phi_t[mm, idx]) + np.einsum(
            "ni,nij->nj", refs, self.gam_t[mm, idx]
        )
        if not ok.all():
            bad = ~ok
            out[bad] = state[bad]
            out[bad, :3] += horizon[bad, None] * state[bad, 3:]
        return out


def steady_refs(state: np.ndarray, tau_z, tau_zdot) -> np.ndarray:
    """References under which the model keeps flying at its current velocity (n, 3):
    v_c = v and z_c = z + (τ_z/τ_ż) ż (the climb rate stays constant)."""
    refs = np.empty((state.shape[0], 3))
    refs[:, :2] = state[:, 3:5]
    refs[:, 2] = state[:, 2] + (np.asarray(tau_z) / np.asarray(tau_zdot)) * state[:, 5]
    return refs
