"""Timing-robust feasibility: setpoints that keep every limit when they take effect a
step early or late, or are held for two steps (issue 9.2; the formation service's option).

Over a network the reference r_k computed for control step k (from the predicted state
x_k) may reach the autopilot a step before or after t_k, and may stay in force for a
second step when r_{k+1} is late. The start states from which r_k can be applied are

* x_k, on time;
* x_{k−1} = Φ⁻¹(x_k − Γ r_{k−1}), one step early (the state the previous reference
  r_{k−1} started from, recovered by stepping the model back);
* Φ x_k + Γ r_{k−1}, one step late (the vehicle held r_{k−1} over step k);

and from each, r_k may be held a second step. The timing-robust admissible set is the
intersection over these six transitions of the five limits (speed, tangential
acceleration, heading rate, climb rate, climb acceleration) on the realised state of
the Eq. 5 model (``vehicle_sim.model``).

* **Vertical** (z_c): every transition's ż and z̈ are affine in z_c, so the set is an
  interval, computed exactly; the command is the nearest point of it.
* **Horizontal** (v_c): the set is the on-time polar rectangle (speeds × headings of the
  predicted next velocity, :func:`gcs.core.projection.project_polar`) shrunk until every
  transition is inside its limits: each round measures the worst excess of every bound
  over the six transitions and moves that bound to the current point minus the excess
  (the transitions move with the on-time point at a rate ≥ 1, so this converges in a few
  rounds, from outside to inside).
  The result is inside the on-time rectangle, so it is never worse on time.

When the intersection is empty (a state outside its band returning at the largest rate,
or limits too tight for a step of timing slip, e.g. a climb acceleration band narrower
than what one step of climb moves the Eq. 5 altitude loop) the on-time constraint is
kept exactly and the others are met as well as a compromise allows (the midpoint of the
crossed bounds); those vehicle-steps are counted as ``fallbacks``.
"""

from __future__ import annotations

import numpy as np

from gcs.core.projection import project_polar, rate_band

MIN_SPEED_FOR_HEADING = 0.1
"""m/s: below this, heading (and heading rate) is undefined, as in the metrics."""

ROUNDS = 8


def timing_starts(state: np.ndarray, prev_refs: np.ndarray, disc) -> np.ndarray:
    """(3, n, 6): x_k, x_{k−1} = Φ⁻¹(x_k − Γ r_{k−1}) and Φ x_k + Γ r_{k−1}.

    ``disc`` is a ``vehicle_sim.model.Discretisation``; ``prev_refs`` (n, 3) the reference
    in force during step k−1.
    """
    phi_t, gam_t, inv_t = _maps(disc)
    if disc.shared is not None:
        forced = prev_refs @ gam_t
        late = state @ phi_t + forced
        early = (state - forced) @ inv_t
    else:
        forced = np.einsum("ni,nij->nj", prev_refs, gam_t)
        late = np.einsum("ni,nij->nj", state, phi_t) + forced
        early = np.einsum("ni,nij->nj", state - forced, inv_t)
    return np.stack([state, early, late])


_INVERSES: dict[int, tuple[object, np.ndarray]] = {}


def _maps(disc):
    """(Φᵀ, Γᵀ, Φ⁻ᵀ) of a discretisation, shared (6, 6) or per vehicle (n, 6, 6)."""
    phi_t, gam_t = disc.shared if disc.shared is not None else (disc.phi_t, disc.gam_t)
    got = _INVERSES.get(id(disc))
    if got is None or got[0] is not disc:
        if len(_INVERSES) > 64:
            _INVERSES.clear()
        got = _INVERSES[id(disc)] = (disc, np.linalg.inv(phi_t))
    return phi_t, gam_t, got[1]


def robust_vertical(
    starts: np.ndarray, zc: np.ndarray, lim, disc, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest z_c (n,) to ``zc`` that keeps ż and z̈ of all six transitions in bounds.

    ``starts`` from :func:`timing_starts`. Returns (z_c', changed, fallback) masks (n,).
    The first step from each start uses :func:`rate_band` (a climb rate outside its band
    returns at the largest rate); a second held step keeps its rate limits and the band
    widened to include the on-time start value (it cannot do better than the first step).
    """
    phi = disc.phi  # (n, 2, 2) propagates (z − z_c, ż)
    phi2 = phi @ phi
    z, zd = starts[..., 2], starts[..., 5]  # (3, n)
    # ż after one and two held steps: α + β z_c, with β > 0 (the altitude loop's gain)
    a1 = phi[:, 1, 0] * z + phi[:, 1, 1] * zd
    b1 = -phi[:, 1, 0]
    a2 = phi2[:, 1, 0] * z + phi2[:, 1, 1] * zd
    b2 = -phi2[:, 1, 0]
    lo1, hi1 = rate_band(zd, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, dt)
    band_lo = np.minimum(lim.zdot_min, zd[0])
    band_hi = np.maximum(lim.zdot_max, zd[0])
    da, db = a2 - a1, b2 - b1
    lows = np.concatenate([(lo1 - a1) / b1, (lim.zddot_min * dt - da) / db, (band_lo - a2) / b2])
    highs = np.concatenate([(hi1 - a1) / b1, (lim.zddot_max * dt - da) / db, (band_hi - a2) / b2])
    on_lo, on_hi = lows[0], highs[0]
    lo_all, hi_all = lows.max(axis=0), highs.min(axis=0)
    empty = lo_all > hi_all
    if empty.any():
        mid = np.clip(0.5 * (lo_all + hi_all), on_lo, on_hi)
        lo_all = np.where(empty, mid, lo_all)
        hi_all = np.where(empty, mid, hi_all)
    out = np.minimum(np.maximum(zc, lo_all), hi_all)
    return out, out != zc, empty


def _transitions(starts_v: np.ndarray, vc: np.ndarray, e: np.ndarray):
    """(start, end) complex velocities (6, n) of the six transitions under v_c (n,)."""
    end1 = e * starts_v + (1.0 - e) * vc
    end2 = e * end1 + (1.0 - e) * vc
    return np.concatenate([starts_v, end1]), np.concatenate([end1, end2])


def _excess(start, end, lim, dt: float):
    """Worst excess per bound over the transitions (6, n) -> four (n,) arrays ≥ −inf:
    speed/acceleration above (m/s), below (m/s), heading above, below (rad)."""
    s0 = np.abs(start)
    s1 = np.abs(end)
    lo, hi = rate_band(s0, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    over = (s1 - hi).max(axis=0)
    under = (lo - s1).max(axis=0)
    moving = (s0 > MIN_SPEED_FOR_HEADING) & (s1 > MIN_SPEED_FOR_HEADING)
    d = np.angle(end * start.conj())
    h_over = np.where(moving, d - lim.omega_max * dt, -np.inf).max(axis=0)
    h_under = np.where(moving, lim.omega_min * dt - d, -np.inf).max(axis=0)
    return over, under, h_over, h_under


def robust_horizontal(
    starts: np.ndarray, w_des: np.ndarray, lim, disc, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The predicted on-time next velocity w (complex (n,)) nearest ``w_des`` for which the
    reference keeps all six transitions inside the speed, acceleration and heading-rate
    limits. Returns (w', unchanged (n,): w' is w_des, fallback (n,))."""
    to_c = np.array([1.0, 1.0j])
    sv = starts[..., 3:5] @ to_c  # (3, n)
    vk = sv[0]
    e = disc.e
    speed = np.abs(vk)
    lo, hi = rate_band(speed, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    on_lo, on_hi = lo.copy(), hi.copy()
    a_lo = np.full(speed.shape, lim.omega_min * dt)
    a_hi = np.full(speed.shape, lim.omega_max * dt)
    on_alo, on_ahi = a_lo.copy(), a_hi.copy()
    fallback = np.zeros(speed.shape, dtype=bool)
    scale = np.maximum(np.maximum(speed, np.abs(w_des)), 1.0)
    for _ in range(ROUNDS):
        w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        bad = (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
        if not bad.any():
            return w, w == w_des, fallback
        # tighten each violated bound to where the on-time point is now, minus the excess
        tiny = 1e-12 * scale
        rho = np.abs(w)
        ang = np.angle(w * vk.conj())
        hi = np.where(over > 0, np.minimum(hi, rho - over - tiny), hi)
        lo = np.where(under > 0, np.maximum(lo, rho + under + tiny), lo)
        a_hi = np.where(h_over > 0, np.minimum(a_hi, ang - h_over - 1e-13), a_hi)
        a_lo = np.where(h_under > 0, np.maximum(a_lo, ang + h_under + 1e-13), a_lo)
        crossed = lo > hi
        if crossed.any():
            m = np.clip(0.5 * (lo + hi), on_lo, on_hi)
            lo = np.where(crossed, m, lo)
            hi = np.where(crossed, m, hi)
            fallback |= crossed
        crossed = a_lo > a_hi
        if crossed.any():
            m = np.clip(0.5 * (a_lo + a_hi), on_alo, on_ahi)
            a_lo = np.where(crossed, m, a_lo)
            a_hi = np.where(crossed, m, a_hi)
            fallback |= crossed
    w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
    vc = (w - e * vk) / (1.0 - e)
    start, end = _transitions(sv, vc, e)
    over, under, h_over, h_under = _excess(start, end, lim, dt)
    fallback |= (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
    return w, w == w_des, fallback


def project_robust(
    state: np.ndarray,
    u: np.ndarray,
    prev_refs: np.ndarray | None,
    lim,
    disc,
    tau_z: float,
    tau_zdot: float,
    dt: float,
):
    """Timing-robust minimum adjustment of commands u (n, 3) at states (n, 6).

    ``prev_refs`` (n, 3) is the reference in force during the previous step (None: the
    vehicle was holding, v_c = v and z_c = z + (τ_z/τ_ż) ż). ``disc`` is the model the
    references are computed for (its ``g = τ_v(1 − e)`` is the velocity prediction
    gain). Returns (u', changed_xy, changed_z, fallback) with (n,) masks.
    """
    r = tau_z / tau_zdot
    if prev_refs is None or np.shape(prev_refs) != (state.shape[0], 3):
        prev_refs = np.column_stack([state[:, 3], state[:, 4], state[:, 2] + r * state[:, 5]])
    starts = timing_starts(state, prev_refs, disc)
    g = disc.g
    v = state[:, 3] + 1j * state[:, 4]
    w_des = v + g * (u[:, 0] + 1j * u[:, 1])
    w, ok, fb_xy = robust_horizontal(starts, w_des, lim, disc, dt)
    out = np.array(u, dtype=float)
    uc = (w - v) / g
    out[:, 0] = np.where(ok, u[:, 0], uc.real)
    out[:, 1] = np.where(ok, u[:, 1], uc.imag)
    base = state[:, 2] + r * state[:, 5]
    zc, pz, fb_z = robust_vertical(starts, base + tau_z * u[:, 2], lim, disc, dt)
    out[:, 2] = np.where(pz, (zc - base) / tau_z, u[:, 2])
    return out, ~ok, pz, fb_xy | fb_z


__all__ = ["project_robust", "robust_horizontal", "robust_vertical", "timing_starts"]
