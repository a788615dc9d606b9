"""Climb-rate setpoints: vertical references that stay feasible however long they are held
(issue 9.2, wall-clock flight).

An altitude setpoint z_c is feasible for one step only when the vehicle climbs fast. Under
Eq. 5 (z̈ = −ż/τ_ż + (z_c − z)/τ_z) a held z_c changes z̈ by about −ż·Δt/τ_z every step:
at ż = 30 m/s, τ_z = 0.3 s and Δt = 0.01 s that is −1 m/s² a step, so no z_c at all keeps
the climb acceleration inside ±5 m/s² for more than ~5 steps of a climb at the climb-rate
limit (ż cannot grow, so z̈ ≤ 0 at the start, and it falls 1 m/s² a step). On the wall
clock a setpoint is routinely held that long: a tick late by a few steps, a vehicle
process that integrates a burst of steps after being starved, a burst of setpoints of
which the vehicle applies only the newest. Measured in the wall-clock demo at load 4–5:
setpoints in force 5–14 steps after the step they were computed for, and 74–600
climb-acceleration exceedances a flight, all of them in the climbs of the first 10 s.

A climb-rate setpoint v_z does not have that problem. The autopilot (PX4's velocity
mode; ``vehicle_sim.guidance.climb_ref``) re-derives its altitude reference from its own
altitude every step, z_c = z + c·v_z with c = τ_z/τ_ż + Δt/2 (the half step compensates
the zero-order hold). With the offset d = z_c − z = c·v_z constant, Eq. 5's vertical step
is ż⁺ = −P₁₀·d + P₁₁·ż (P = the (z − z_c, ż) transition over Δt), a contraction:
ż moves monotonically towards ż∞ = −P₁₀·d/(1 − P₁₁) and each step's change is P₁₁ times the
previous one. So if the first step keeps the limits and ż∞ is inside the climb band,
every later held step does too, for any number of steps.

What remains is the start: a setpoint computed for step k from the predicted state x_k
may first act at x_{k±j}. Its first step's z̈ depends on the start only through ż (not
z), and ż moves at most |z̈|_max·Δt a step while the limits hold, so for a slip of up to
``slip`` steps ż_start ∈ [ż_k − slip·|z̈_min|·Δt, ż_k + slip·z̈_max·Δt]. The first step's
bounds are affine in d with slope −P₁₀ > 0 and piecewise affine in ż_start (max of affine
below, min of affine above), so the intersection over that interval is the intersection
at its two ends and at ż_k: an interval in d, computed exactly
(:func:`robust_climb`). A d on the wire is v_z = d/c, and |d| is kept within the
autopilot's own setpoint clamp (SIM_CLAMP_SP: |z_c − z| ≤ (τ_z/τ_ż)·|ż|_max), so the
vehicle flies exactly the d it was sent.

On time the vehicle then flies exactly the z_c = z_k + d the law computed: in lockstep or
offline nothing changes. Pure numpy (one compiled pass of the same operations where the
caller passes the numba kernels).
"""

from __future__ import annotations

import numpy as np

from gcs.core.model import discretise
from gcs.core.projection import rate_band

WALL_CLOCK_SLIP_S = 0.2
"""Seconds of timing slip the service's wall-clock setpoints are made feasible for.
Measured on 2 cores at load 5–9 (docs/benchmarks.md, issue 9), at the paper's Δt 0.01: in
the wall-clock demo setpoints in force up to 14 steps after their step; across processes,
with the vehicle process integrating 63 % of its steps in catch-up bursts, from 16 steps
early (the service's lag estimate too high) to 16 late. Offline it costs nothing
measurable (the paper mission converges at 59.2 s instead of 58.1 s). A hold of any
length is covered by the climb-rate form itself.

A slip is a matter of time (a late tick, a vehicle catching up), not of steps: the number
of steps is :func:`wall_clock_slip` of the mission's Δt. (Until 2026-12-16 it was 20 steps
whatever the Δt: 0.4 s at 50 Hz, more than the climb-rate form can cover there, 15.2
steps, so nearly every vehicle-step's vertical channel fell back to the on-time
projection, and twice the horizontal starts of 100 Hz.)"""


def wall_clock_slip(dt: float, top: int | None = None) -> int:
    """Steps of :data:`WALL_CLOCK_SLIP_S` at step ``dt`` (rounded, at least 1; at most
    ``top``, the controller's largest slack, where given)."""
    steps = max(1, round(WALL_CLOCK_SLIP_S / float(dt)))
    return steps if top is None else min(steps, int(top))


WALL_CLOCK_SLIP = wall_clock_slip(0.01)
"""Steps of :data:`WALL_CLOCK_SLIP_S` at the paper's Δt 0.01: 20."""


SLIP_TOL = 0.01
"""Relative tolerance on the climb-acceleration limits when bounding how far ż can have
moved during a slip (the exceedance count's own tolerance: a realised z̈ within 1 % of a
limit counts as kept)."""


def climb_gain(tau_z, tau_zdot, dt: float):
    """c (s) with z_c = z + c·v_z: the autopilot's altitude reference for a climb-rate
    setpoint v_z (``vehicle_sim.guidance.climb_ref``: τ_z/τ_ż plus half a step)."""
    return np.asarray(tau_z, dtype=float) / np.asarray(tau_zdot, dtype=float) + 0.5 * dt


def vertical_maps(disc) -> tuple[np.ndarray, np.ndarray]:
    """(−P₁₀, P₁₁) (n,) of a ``gcs.core.model.Discretisation``: with the offset d held,
    one step maps ż to (−P₁₀)·d + P₁₁·ż."""
    return -disc.phi[:, 1, 0], disc.phi[:, 1, 1]


def steady_offsets(zdot: np.ndarray, disc) -> np.ndarray:
    """Offsets d (n,) under which ż stays what it is (ż∞ = ż)."""
    b, p = vertical_maps(disc)
    return zdot * (1.0 - p) / b


def climb_step_matrices(phi_t: np.ndarray, gam_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Eq. 5 step (row-vector maps, (n, 6, 6) and (n, 3, 6)) for references whose third
    component is the offset d = z_c − z instead of z_c: z_c = z + d adds z's row of the
    state to d's row of Γ, so Φ̃ = Φ + e_z Γ_z and Γ̃ = Γ."""
    phi = phi_t.copy()
    phi[:, 2, :] += gam_t[:, 2, :]
    return phi, gam_t.copy()


def robust_climb(
    zdot: np.ndarray,
    d_des: np.ndarray,
    lim,
    disc,
    dt: float,
    slip: int,
    clamp_gain=None,
    jit=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The offset d (n,) nearest ``d_des`` that keeps ż and z̈ within the limits from every
    start ż ± ``slip`` steps of climb acceleration, on its first step and every held one.

    Args:
        zdot: (n,) ż at the predicted on-time start, m/s.
        d_des: (n,) the offset z_c − z the law asks for, m.
        lim: the mission's limits (zdot_min/max m/s, zddot_min/max m/s²).
        disc: ``gcs.core.model.Discretisation`` of the fleet.
        slip: steps the setpoint may act early or late.
        clamp_gain: τ_z/τ_ż (n,) of the autopilot's setpoint clamp |d| ≤ gain·|ż|_max;
            None: no clamp constraint.

        jit: the compiled kernels (``gcs.core.kernels``, None: numpy): one pass
            (``jit.robust_climb``), the same operations element by element, the same
            bits (``tests/test_rounds_jit.py``).

    Returns:
        (d, changed, fallback) (n,): ``fallback`` where the robust set is empty (the
        on-time interval is used: the law flies as without the option there).
    """
    if jit is not None and _climb_jit_applies(zdot, d_des, lim, disc, clamp_gain):
        return _robust_climb_jit(jit, zdot, d_des, lim, disc, dt, slip, clamp_gain)
    b, p = vertical_maps(disc)
    lo_all = np.full(zdot.shape, -np.inf)
    hi_all = np.full(zdot.shape, np.inf)
    on = None
    reach_up = slip * abs(lim.zddot_max) * (1 + SLIP_TOL) * dt
    reach_dn = slip * abs(lim.zddot_min) * (1 + SLIP_TOL) * dt
    # a slipped start is where ż can have been while the limits held (within 1 %)
    s_lo = np.minimum(np.maximum(zdot - reach_dn, lim.zdot_min * (1 + SLIP_TOL)), zdot)
    s_hi = np.maximum(np.minimum(zdot + reach_up, lim.zdot_max * (1 + SLIP_TOL)), zdot)
    for s in (zdot, s_lo, s_hi):
        lo1, hi1 = rate_band(s, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, dt)
        lo, hi = (lo1 - p * s) / b, (hi1 - p * s) / b
        if on is None:
            on = (lo, hi)
        lo_all = np.maximum(lo_all, lo)
        hi_all = np.minimum(hi_all, hi)
    # held forever: ż∞ inside the climb band (ż moves monotonically from the start to it)
    lo_all = np.maximum(lo_all, lim.zdot_min * (1.0 - p) / b)
    hi_all = np.minimum(hi_all, lim.zdot_max * (1.0 - p) / b)
    if clamp_gain is not None:
        lo_all = np.maximum(lo_all, clamp_gain * lim.zdot_min)
        hi_all = np.minimum(hi_all, clamp_gain * lim.zdot_max)
    empty = lo_all > hi_all
    if empty.any():
        lo_all = np.where(empty, on[0], lo_all)
        hi_all = np.where(empty, on[1], hi_all)
    out = np.minimum(np.maximum(d_des, lo_all), hi_all)
    return out, out != d_des, empty


_CLIMB_LIMITS = ("zdot_min", "zdot_max", "zddot_min", "zddot_max")


def _climb_jit_applies(zdot, d_des, lim, disc, clamp_gain) -> bool:
    """Whether ``jit.robust_climb`` computes what numpy does with these arguments: float64
    arrays (n,), limits that are Python numbers (numpy would compute a float32 limit's
    products in float32), the vertical maps (n, 2, 2) and a clamp gain that is a number
    or a float64 array () or (n,)."""
    n = np.shape(zdot)[0] if np.ndim(zdot) == 1 else -1
    phi = disc.phi
    return (
        isinstance(zdot, np.ndarray)
        and isinstance(d_des, np.ndarray)
        and zdot.dtype == np.float64
        and d_des.dtype == np.float64
        and d_des.shape == (n,)
        and isinstance(phi, np.ndarray)
        and phi.dtype == np.float64
        and phi.shape == (n, 2, 2)
        and all(isinstance(getattr(lim, k), int | float) for k in _CLIMB_LIMITS)
        and (
            clamp_gain is None
            or isinstance(clamp_gain, int | float)
            or (
                isinstance(clamp_gain, np.ndarray)
                and clamp_gain.dtype == np.float64
                and clamp_gain.shape in ((), (n,))
            )
        )
    )


def _robust_climb_jit(jit, zdot, d_des, lim, disc, dt: float, slip: int, clamp_gain):
    """:func:`robust_climb` in one compiled pass; its scalars computed as numpy's code
    computes them (Python floats, the same products in the same order)."""
    n = zdot.shape[0]
    reach_up = slip * abs(lim.zddot_max) * (1 + SLIP_TOL) * dt
    reach_dn = slip * abs(lim.zddot_min) * (1 + SLIP_TOL) * dt
    if clamp_gain is None:
        clamp = np.empty(0)
    else:
        clamp = np.ascontiguousarray(np.reshape(np.asarray(clamp_gain, dtype=float), -1))
    out = np.empty(n)
    changed = np.empty(n, dtype=bool)
    empty = np.empty(n, dtype=bool)
    jit.robust_climb(
        zdot, d_des, disc.phi, clamp, float(lim.zdot_min), float(lim.zdot_max),
        float(lim.zddot_min * dt), float(lim.zddot_max * dt), float(reach_dn),
        float(reach_up), float(lim.zdot_min * (1 + SLIP_TOL)),
        float(lim.zdot_max * (1 + SLIP_TOL)), out, changed, empty,
    )  # fmt: skip
    return out, changed, empty


class SetpointForm:
    """How the service's references (v_xc, v_yc, z_c), computed from the predicted state
    they take effect at, go on the wire and are replayed.

    ``climb_rate`` False: VELOCITY_ALTITUDE setpoints, z_c held by the autopilot (Eq. 5 as
    printed; lockstep, where a setpoint acts exactly at its step). True: VELOCITY
    setpoints with v_z = (z_c − z)/c (:func:`climb_gain`), hold-safe (module doc); the
    replay history then holds the offsets d = z_c − z (:class:`gcs.core.predict.Predictor`
    with ``climb_rate``).
    """

    def __init__(self, climb_rate: bool, tau_z, tau_zdot, dt: float, n: int) -> None:
        self.climb_rate = bool(climb_rate)
        self.tau_z, self.tau_zdot = tau_z, tau_zdot
        self.c = climb_gain(tau_z, tau_zdot, dt)
        self._disc = discretise(1.0, tau_z, tau_zdot, dt, n)

    def history(self, refs: np.ndarray, state: np.ndarray) -> np.ndarray:
        """What to remember of references (n, 3) computed at ``state`` (n, 6), for replay."""
        if not self.climb_rate:
            return refs
        out = np.array(refs, dtype=float)
        out[:, 2] = refs[:, 2] - state[:, 2]
        return out

    def steady(self, state: np.ndarray) -> np.ndarray:
        """Replay references (n, 3) under which each vehicle keeps its velocity."""
        refs = np.empty((state.shape[0], 3))
        refs[:, :2] = state[:, 3:5]
        if self.climb_rate:
            refs[:, 2] = steady_offsets(state[:, 5], self._disc)
        else:
            refs[:, 2] = (
                state[:, 2] + (np.asarray(self.tau_z) / np.asarray(self.tau_zdot)) * state[:, 5]
            )
        return refs

    def climb_rates(self, refs: np.ndarray, state: np.ndarray) -> np.ndarray:
        """v_z (m/s, up) (n,) of references (n, 3) computed at ``state`` (n, 6)."""
        return (refs[:, 2] - state[:, 2]) / self.c

    def wire(self, refs: np.ndarray, state: np.ndarray, home_up: np.ndarray) -> dict:
        """The vertical field of SET_POSITION_TARGET_LOCAL_NED for references (m, 3)
        computed at ``state`` (m, 6), homes ``home_up`` (m,) m in the common frame: ``vz``
        (m/s, NED down; a VELOCITY setpoint) or ``z`` (altitude, NED down from home; a
        VELOCITY_ALTITUDE one)."""
        if self.climb_rate:
            return {"vz": -self.climb_rates(refs, state)}
        return {"z": home_up - refs[:, 2]}


__all__ = [
    "WALL_CLOCK_SLIP",
    "WALL_CLOCK_SLIP_S",
    "SetpointForm",
    "climb_gain",
    "climb_step_matrices",
    "robust_climb",
    "steady_offsets",
    "vertical_maps",
    "wall_clock_slip",
]
