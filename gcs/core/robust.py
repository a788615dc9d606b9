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
the Eq. 5 model (``gcs.core.model``).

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
than what one step of climb moves the Eq. 5 altitude loop: at ż = 30 m/s and τ_z = 0.3 s
one step of slip moves z̈ by about ż·Δt/τ_z = 1 m/s²) that vehicle's channel falls back
to the plain on-time projection (the law then flies exactly as without the option);
those vehicle-steps are counted as ``fallbacks``.
"""

from __future__ import annotations

import numpy as np

from gcs.core.climbrate import robust_climb
from gcs.core.holdsafe import held_excess
from gcs.core.projection import project_polar, rate_band

MIN_SPEED_FOR_HEADING = 0.1
"""m/s: below this, heading (and heading rate) is undefined, as in the metrics."""

ROUNDS = 8


def _apply(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    return x @ M if M.ndim == 2 else np.einsum("ni,nij->nj", x, M)


def timing_starts(state: np.ndarray, prev_refs: np.ndarray, disc, slack: int = 1) -> np.ndarray:
    """(1 + 2·slack, n, 6) start states: x_k; x_{k−1}, …, x_{k−slack} (each recovered by
    stepping the model back under the reference then in force); and x_k held under
    r_{k−1} for 1 … slack steps (the reference arriving late).

    ``disc`` is a ``gcs.core.model.Discretisation``; ``prev_refs`` the references in
    force during the previous steps, (n, 3) for r_{k−1} or (m, n, 3) newest first (the
    oldest one repeats when m < slack).
    """
    phi_t, gam_t, inv_t = _maps(disc)
    prev = np.asarray(prev_refs, dtype=float)
    if prev.ndim == 2:
        prev = prev[None]
    out = [state]
    x = state
    for j in range(slack):
        x = _apply(x - _apply(prev[min(j, len(prev) - 1)], gam_t), inv_t)
        out.append(x)
    x = state
    forced = _apply(prev[0], gam_t)
    for _ in range(slack):
        x = _apply(x, phi_t) + forced
        out.append(x)
    return np.stack(out)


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
    starts: np.ndarray, zc: np.ndarray, lim, disc, dt: float, hold: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest z_c (n,) to ``zc`` that keeps ż and z̈ of every transition in bounds:
    from each start (:func:`timing_starts`), r_k held for 1 … ``hold`` steps.

    Returns (z_c', changed, fallback) masks (n,). The first step from each start uses
    :func:`rate_band` (a climb rate outside its band returns at the largest rate); later
    held steps keep their rate limits and the band widened to include the on-time start
    value (they cannot do better than the first step).
    """
    phi = disc.phi  # (n, 2, 2) propagates (z − z_c, ż)
    z, zd = starts[..., 2], starts[..., 5]  # (S, n)
    band_lo = np.minimum(lim.zdot_min, zd[0])
    band_hi = np.maximum(lim.zdot_max, zd[0])
    lows, highs = [], []
    P = np.broadcast_to(np.eye(2), phi.shape)
    a_prev = zd
    b_prev = np.zeros_like(zd)
    for m in range(1, hold + 1):
        P = phi @ P
        # ż after m held steps: α + β z_c, with β > 0 (the altitude loop's gain)
        a_m = P[:, 1, 0] * z + P[:, 1, 1] * zd
        b_m = np.broadcast_to(-P[:, 1, 0], a_m.shape)
        if m == 1:
            lo1, hi1 = rate_band(zd, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, dt)
            lows.append((lo1 - a_m) / b_m)
            highs.append((hi1 - a_m) / b_m)
        else:
            da, db = a_m - a_prev, b_m - b_prev
            lows += [(lim.zddot_min * dt - da) / db, (band_lo - a_m) / b_m]
            highs += [(lim.zddot_max * dt - da) / db, (band_hi - a_m) / b_m]
        a_prev, b_prev = a_m, b_m
    lows = np.concatenate(lows)
    highs = np.concatenate(highs)
    on_lo, on_hi = lows[0], highs[0]
    lo_all, hi_all = lows.max(axis=0), highs.min(axis=0)
    empty = lo_all > hi_all
    if empty.any():  # an empty robust set: the on-time interval
        lo_all = np.where(empty, on_lo, lo_all)
        hi_all = np.where(empty, on_hi, hi_all)
    out = np.minimum(np.maximum(zc, lo_all), hi_all)
    return out, out != zc, empty


def _transitions(starts_v: np.ndarray, vc: np.ndarray, e: np.ndarray, hold: int = 2):
    """(start, end) complex velocities (S·hold, n) of every transition under v_c (n,)."""
    seq = [starts_v]
    for _ in range(hold):
        seq.append(e * seq[-1] + (1.0 - e) * vc)
    return np.concatenate(seq[:-1]), np.concatenate(seq[1:])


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
    starts: np.ndarray, w_des: np.ndarray, lim, disc, dt: float, hold: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The predicted on-time next velocity w (complex (n,)) nearest ``w_des`` for which the
    reference keeps every transition (each start held 1 … ``hold`` steps) inside the
    speed, acceleration and heading-rate limits; where that set is empty, the plain
    on-time projection. Returns (w', unchanged (n,): w' is w_des, fallback (n,))."""
    to_c = np.array([1.0, 1.0j])
    sv = starts[..., 3:5] @ to_c  # (S, n)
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
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        bad = ((over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)) & ~fallback
        if not bad.any():
            break
        # tighten each violated bound to where the on-time point is now, minus the excess
        tiny = 1e-12 * scale
        rho = np.abs(w)
        ang = np.angle(w * vk.conj())
        act = ~fallback
        hi = np.where(act & (over > 0), np.minimum(hi, rho - over - tiny), hi)
        lo = np.where(act & (under > 0), np.maximum(lo, rho + under + tiny), lo)
        a_hi = np.where(act & (h_over > 0), np.minimum(a_hi, ang - h_over - 1e-13), a_hi)
        a_lo = np.where(act & (h_under > 0), np.maximum(a_lo, ang + h_under + 1e-13), a_lo)
        # an empty robust set: that vehicle falls back to the on-time rectangle
        crossed = (lo > hi) | (a_lo > a_hi)
        if crossed.any():
            fallback |= crossed
            lo = np.where(fallback, on_lo, lo)
            hi = np.where(fallback, on_hi, hi)
            a_lo = np.where(fallback, on_alo, a_lo)
            a_hi = np.where(fallback, on_ahi, a_hi)
    else:  # not converged in ROUNDS: those vehicles fall back too
        w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        fallback |= (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
    if fallback.any():
        w_on, _ = project_polar(vk, w_des, on_lo, on_hi, on_alo, on_ahi)
        w = np.where(fallback, w_on, w)
        idx = np.flatnonzero(fallback)
        w_bo, ok = _back_off(sv[:, idx], vk[idx], w_on[idx], e[idx], lim, dt, hold)
        w[idx] = w_bo
        fallback[idx] = ~ok
    return w, w == w_des, fallback


BACKOFF_ITERATIONS = 30


def _back_off(sv, vk, w_on, e, lim, dt: float, hold: int):
    """Where the shrinking rounds failed: the point of the segment from the keep-course
    point w = v_k (v_c = v_k, feasible from every start whose velocity is near v_k) to the
    on-time projection ``w_on`` that is furthest along it and keeps every transition inside
    the limits (bisection). The shrinking moves one bound at a time and can cross two
    bounds (a heading bound from slow late starts, the other from their held steps) where
    a smaller deceleration would satisfy both; the segment finds such a point. Returns
    (w, ok): ok False where even v_c = v_k breaks a limit (w is then ``w_on``)."""

    def feasible(w):
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        return (over <= 0) & (under <= 0) & (h_over <= 0) & (h_under <= 0)

    ok = feasible(vk)
    lo = np.zeros(vk.shape)
    hi = np.ones(vk.shape)
    for _ in range(BACKOFF_ITERATIONS):
        mid = 0.5 * (lo + hi)
        good = feasible(vk + mid * (w_on - vk))
        lo = np.where(good, mid, lo)
        hi = np.where(good, hi, mid)
    return np.where(ok, vk + lo * (w_on - vk), w_on), ok


HELD_ROUNDS = 4
HELD_POINTS = 7
""":func:`robust_horizontal_held` searches the segment in HELD_ROUNDS rounds of HELD_POINTS
points each, evaluated in one vectorised call: the segment to 8⁻⁴ = 2.4e-4 of its length
(at most ~1 m/s of Δv a step, so at most ~0.03 m/s² of the command given away) for 4
calls where a bisection needs 12."""


def robust_horizontal_held(
    starts: np.ndarray, w_des: np.ndarray, lim, disc, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`robust_horizontal` for references that may be held for any time: the
    first step from every start step by step (``hold`` 1), then, where the reference
    held forever from some start breaks a limit or |v_c| leaves [v_min, v_max]
    (:func:`gcs.core.holdsafe.held_excess`), the point furthest along the segment from
    the keep-course point w = v_k (v_c = v_k) to that w up to which every searched point
    keeps both. Returns (w', unchanged (n,), fallback (n,)): fallback where even keeping
    course breaks a limit (w' is then the step-by-step result)."""
    w, _, fallback = robust_horizontal(starts, w_des, lim, disc, dt, 1)
    w = w.copy()  # it may be w_des itself
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    e, tau_v = disc.e, disc.tau_v

    def feasible(w, idx):
        """(…, m) candidate points w for the vehicles idx (m,): feasible masks."""
        shape = w.shape
        k = int(np.prod(shape[:-1], dtype=int))
        ii = np.tile(idx, k)
        wf = w.reshape(-1)
        vc = (wf - e[ii] * vk[ii]) / (1.0 - e[ii])
        s = sv[:, ii]
        bad = np.zeros(len(ii), dtype=bool)
        step = _excess(*_transitions(s, vc, e[ii], 1), lim, dt)
        for x in (*step, *held_excess(s, vc, tau_v[ii], e[ii], lim, dt)):
            bad |= x > 0
        return ~bad.reshape(shape)

    every = np.arange(len(vk))
    both = feasible(np.stack([w, vk]), every)
    good, keep = both[0], both[1]
    idx = np.flatnonzero(~good)
    if len(idx):
        ok = keep[idx]
        seg = w[idx] - vk[idx]
        lo = np.zeros(len(idx))
        width = np.ones(len(idx))
        frac = np.arange(1, HELD_POINTS + 1)[:, None] / (HELD_POINTS + 1.0)
        for _ in range(HELD_ROUNDS):
            pts = lo + frac * width  # (K, m)
            g = feasible(vk[idx] + pts * seg, idx)
            # the longest run of feasible points from lo: lo stays feasible
            run = np.cumprod(g, axis=0).sum(axis=0)
            lo = lo + run * width / (HELD_POINTS + 1.0)
            width = width / (HELD_POINTS + 1.0)
        w[idx] = np.where(ok, vk[idx] + lo * seg, w[idx])
        fallback[idx] = ~ok
    fallback[good] = False  # the step-by-step fallback point is then robust after all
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
    slack: int = 1,
    climb_rate: bool = False,
    extra_starts: np.ndarray | None = None,
    hold_safe: bool = False,
):
    """Timing-robust minimum adjustment of commands u (n, 3) at states (n, 6).

    ``prev_refs`` are the references in force during the previous steps, (n, 3) or
    (m, n, 3) newest first (None: the vehicle was holding, v_c = v and
    z_c = z + (τ_z/τ_ż) ż). ``disc`` is the model the references are computed for (its
    ``g = τ_v(1 − e)`` is the velocity prediction gain). ``slack``: the setpoint may take
    effect up to that many steps early or late and is then held up to slack + 1 steps
    (1: the cases of the module doc). ``climb_rate``: the vertical reference goes out as a
    climb-rate setpoint, hold-safe for any number of steps; its start may slip by
    ``slack`` steps (:func:`gcs.core.climbrate.robust_climb`). ``extra_starts`` (m, n, 6):
    further states the reference may start from (each then held as the others), e.g.
    where the vehicle is when its uplink lag is not the one the state was predicted with:
    a slip of the setpoint is then also a slip of every setpoint before it, and the
    vehicle is off the predicted path, not on it earlier or later. ``hold_safe``: the
    horizontal reference also keeps every limit from every start however long it is
    held, and |v_c| stays inside [v_min, v_max] (:func:`robust_horizontal_held`).
    Returns (u', changed_xy, changed_z, fallback), (n,) masks.
    """
    r = tau_z / tau_zdot
    n = state.shape[0]
    if prev_refs is None or np.shape(prev_refs)[-2:] != (n, 3):
        prev_refs = np.column_stack([state[:, 3], state[:, 4], state[:, 2] + r * state[:, 5]])
    starts = timing_starts(state, prev_refs, disc, slack)
    if extra_starts is not None and len(extra_starts):
        starts = np.concatenate([starts, np.asarray(extra_starts, dtype=float)])
    hold = slack + 1
    g = disc.g
    v = state[:, 3] + 1j * state[:, 4]
    w_des = v + g * (u[:, 0] + 1j * u[:, 1])
    if hold_safe:
        w, ok, fb_xy = robust_horizontal_held(starts, w_des, lim, disc, dt)
    else:
        w, ok, fb_xy = robust_horizontal(starts, w_des, lim, disc, dt, hold)
    out = np.array(u, dtype=float)
    uc = (w - v) / g
    out[:, 0] = np.where(ok, u[:, 0], uc.real)
    out[:, 1] = np.where(ok, u[:, 1], uc.imag)
    base = state[:, 2] + r * state[:, 5]
    if climb_rate:
        d_des = r * state[:, 5] + tau_z * u[:, 2]
        d, pz, fb_z = robust_climb(state[:, 5], d_des, lim, disc, dt, slack, r)
        out[:, 2] = np.where(pz, (d - r * state[:, 5]) / tau_z, u[:, 2])
        return out, ~ok, pz, fb_xy | fb_z
    zc, pz, fb_z = robust_vertical(starts, base + tau_z * u[:, 2], lim, disc, dt, hold)
    out[:, 2] = np.where(pz, (zc - base) / tau_z, u[:, 2])
    return out, ~ok, pz, fb_xy | fb_z


__all__ = [
    "project_robust",
    "robust_horizontal",
    "robust_horizontal_held",
    "robust_vertical",
    "timing_starts",
]
