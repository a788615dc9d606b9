"""Predicting a vehicle's state forward with its own autopilot model (docs/paper.md S2, S6).

The service computes a command for the time it will take effect, from telemetry that is
a step or two old. Extrapolating at constant velocity is not good enough for the
altitude channel (z̈ changes by metres per second squared within a step, and the
projection bounds z̈ over one step), so the newest sample is propagated with the exact
Eq. 5 step under the references the vehicle is flying: ``x(t_s + mΔt) = Φ_m x + Γ_m r``.
Pure numpy.
"""

from __future__ import annotations

import numpy as np

from gcs.core.climbrate import climb_step_matrices
from gcs.core.model import discretise


class Predictor:
    """Exact m-step propagation (m = 0..max_steps) for n vehicles with the given constants.

    ``climb_rate``: the references' third component is the offset d = z_c − z that the
    autopilot re-applies from its own altitude every step (a climb-rate setpoint,
    :mod:`gcs.core.climbrate`) instead of a held z_c.
    """

    def __init__(
        self,
        tau_v,
        tau_z,
        tau_zdot,
        dt: float,
        n: int,
        max_steps: int = 25,
        climb_rate: bool = False,
    ) -> None:
        self.dt = dt
        self.n = n
        self.max_steps = max_steps
        self.climb_rate = climb_rate
        phi = np.empty((max_steps + 1, n, 6, 6))
        gam = np.empty((max_steps + 1, n, 3, 6))
        phi[0] = np.eye(6)
        gam[0] = 0.0
        if climb_rate:  # z_c moves with z: powers of the one-step map
            d = discretise(tau_v, tau_z, tau_zdot, dt, n)
            phi1, gam1 = climb_step_matrices(d.phi_t, d.gam_t)
            for m in range(1, max_steps + 1):
                phi[m] = phi[m - 1] @ phi1
                gam[m] = gam[m - 1] @ phi1 + gam1
        else:
            for m in range(1, max_steps + 1):
                d = discretise(tau_v, tau_z, tau_zdot, m * dt, n)
                phi[m] = d.phi_t
                gam[m] = d.gam_t
        self.phi_t, self.gam_t = phi, gam
        # (Φ^j Γ)ᵀ in row-vector form: r @ pg_t[j] is what references held for one step,
        # j steps ago, contribute to the state now
        pg = np.empty((max_steps + 1, n, 3, 6))
        pg[0] = gam[1]
        for j in range(1, max_steps + 1):
            pg[j] = pg[j - 1] @ phi[1]
        self.pg_t = pg
        # the one-step map (Φ₁ (6, 6), Γ₁ (3, 6)) shared by the fleet when every vehicle
        # has the same constants, else per vehicle ((n, 6, 6), (n, 3, 6))
        one = bool((phi[1] == phi[1][:1]).all() and (gam[1] == gam[1][:1]).all())
        self.step = (phi[1][0], gam[1][0]) if one and n else (phi[1], gam[1])


def steady_refs(state: np.ndarray, tau_z, tau_zdot) -> np.ndarray:
    """References under which the model keeps flying at its current velocity (n, 3):
    v_c = v and z_c = z + (τ_z/τ_ż) ż (the climb rate stays constant)."""
    refs = np.empty((state.shape[0], 3))
    refs[:, :2] = state[:, 3:5]
    refs[:, 2] = state[:, 2] + (np.asarray(tau_z) / np.asarray(tau_zdot)) * state[:, 5]
    return refs


class RefsHistory:
    """The references sent at each control tick, to replay what a vehicle flew.

    A tick at grid time σ sends references that the vehicle applies over its step
    σ → σ + Δt (the simulated vehicles do exactly that; an uplink delay shifts it).
    Holds the last ``depth`` ticks: ``times`` (depth,), ``refs`` (depth, n, 3).
    """

    def __init__(self, n: int, depth: int = 128) -> None:
        self.times = np.full(depth, -np.inf)
        self.refs = np.zeros((depth, n, 3))
        self.n = n

    def push(self, t: float, refs: np.ndarray) -> None:
        self.times[:-1] = self.times[1:]
        self.refs[:-1] = self.refs[1:]
        self.times[-1] = t
        self.refs[-1] = refs

    def at(self, t: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """References in force for steps starting at t (n, ...) — one time per vehicle
        along axis 0, any trailing shape — : the last tick at or before each time;
        ``fallback`` (n, 3) where no tick is that old. Returns t.shape + (3,)."""
        k = np.searchsorted(self.times, t + 1e-9, side="right") - 1
        kk = np.maximum(k, 0)
        known = (k >= 0) & np.isfinite(self.times[kk])
        veh = np.arange(self.n).reshape((-1,) + (1,) * (t.ndim - 1))
        got = self.refs[kk, veh]
        fb = fallback.reshape((self.n,) + (1,) * (t.ndim - 1) + (3,))
        return np.where(known[..., None], got, fb)


class FollowLog:
    """When each vehicle flew the references it was sent (docs/service.md, failsafe and
    re-engagement), on its own step grid: the last switch into following (``on``, s) and
    out of it (``off``, s) per vehicle. A vehicle that left OFFBOARD (an offboard-loss
    failsafe, a mode switch) flies its own guidance (hold, loiter), not the references
    sent meanwhile; once re-engaged it follows them again. Before the first switch in a
    vehicle follows nothing (``on`` = +inf).
    """

    def __init__(self, n: int) -> None:
        self.on = np.full(n, np.inf)
        self.off = np.full(n, -np.inf)

    @property
    def now(self) -> np.ndarray:
        """(n,) vehicles following the references now (their last switch was in)."""
        return (self.on > self.off) & (self.on < np.inf)

    def engage(self, who: np.ndarray, t: float | np.ndarray) -> None:
        """Vehicles ``who`` (n,) follow the references from step time ``t`` on."""
        who = who & ~self.now
        self.on = np.where(who, t, self.on)

    def disengage(self, who: np.ndarray, t: float | np.ndarray) -> None:
        """Vehicles ``who`` (n,) fly their own guidance from step time ``t`` on."""
        who = who & self.now
        self.off = np.where(who, np.maximum(t, self.on), self.off)

    def at(self, t: np.ndarray) -> np.ndarray:
        """Whether each vehicle followed the references in its step starting at ``t``
        (n, ...): one time per vehicle along axis 0. Returns t.shape, bool."""
        shape = (self.on.shape[0],) + (1,) * (np.ndim(t) - 1)
        on, off = self.on.reshape(shape), self.off.reshape(shape)
        eps = 1e-9
        in_now = t + eps >= on
        before_off = t + eps < off
        return np.where((on > off) & (on < np.inf), in_now | before_off, in_now & before_off)


def _held(own: np.ndarray, hold: np.ndarray | None) -> np.ndarray | None:
    """(n, Q) steps flown in HOLD at a known altitude, or None if there are none."""
    if hold is None:
        return None
    held = ~own & np.isfinite(hold[:, 0])[:, None]
    return held if held.any() else None


def _hold_step(predictor, nxt, x, held, hold, ref) -> None:
    """Correct one step x → nxt (n, 6), in place, where the vehicle ``held`` (n,): it
    flew its own HOLD instead of the references ``ref`` (n, 3) (vertical: an offset from
    its altitude with climb-rate references, else z_c). ``hold`` (n, 2): the altitude
    it holds (z_c) and its turn rate (rad/s, a loiter: its velocity turns at that rate,
    its speed kept)."""
    if not held.any():
        return
    hold_z, omega = hold[:, 0], np.nan_to_num(hold[:, 1])
    gam1 = predictor.step[1]
    g = gam1 if gam1.ndim == 3 else gam1[None]  # (n or 1, 3, 6)
    want_z = hold_z - x[:, 2] if predictor.climb_rate else hold_z
    dz = np.where(held, np.nan_to_num(want_z - ref[:, 2]), 0.0)
    # v_c that turns v by ω·Δt in one step: v + (R v − v)/gain
    gain = g[:, 0, 3]
    c, s_ = np.cos(omega * predictor.dt), np.sin(omega * predictor.dt)
    vx, vy = x[:, 3], x[:, 4]
    vcx = vx + (c * vx - s_ * vy - vx) / gain
    vcy = vy + (s_ * vx + c * vy - vy) / gain
    dx = np.where(held, vcx - ref[:, 0], 0.0)
    dy = np.where(held, vcy - ref[:, 1], 0.0)
    nxt += dx[:, None] * g[:, 0] + dy[:, None] * g[:, 1] + dz[:, None] * g[:, 2]


def replay(
    predictor: Predictor,
    state: np.ndarray,
    t_state: np.ndarray,
    t_target: float,
    history: RefsHistory,
    fallback: np.ndarray,
    follows: np.ndarray | FollowLog,
    lag: np.ndarray | None = None,
    hold: np.ndarray | None = None,
) -> np.ndarray:
    """States (n, 6) at ``t_target``: each vehicle's ``state`` at ``t_state`` (n,) stepped
    forward under the references it was sent at each step (``history``), or under
    ``fallback`` (n, 3) for vehicles that do not follow setpoints (``follows`` False) and
    for steps older than the history. Horizons are whole steps (samples lie on the grid).
    ``lag`` (n,) steps: a vehicle applies at step σ the references of tick σ − lag·Δt.
    ``follows`` a :class:`FollowLog` instead: step by step, each vehicle flies the
    references where it followed them and ``fallback`` where it did not (holding after
    a failsafe, before re-engaging); ``hold`` (n, 2): what each vehicle flies there,
    its HOLD's altitude z_c (m) and turn rate (rad/s) (NaN altitude or None: it keeps
    its velocity and climb rate).

    x_m = x_0 Φ^m + Σ_q r_q Γ Φ^{m−1−q}, evaluated as m one-step updates
    x ← x Φ₁ + r Γ₁ for all vehicles at once (each vehicle stops at its own m): the
    same sum, without gathering an (n, m, 3, 6) block of matrices per call (4.7 against
    2.6 ms at n = 1000, m = 22; one shared Φ₁ for a fleet of one airframe).
    """
    dt = predictor.dt
    log = follows if isinstance(follows, FollowLog) else None
    if log is not None:
        follows = np.ones(state.shape[0], dtype=bool)
    m = np.rint((t_target - t_state) / dt)
    m = np.where(np.isfinite(m), m, 0).astype(np.intp)
    ok = (m >= 0) & (m <= predictor.max_steps)
    m_ok = np.where(ok, m, 0)
    out = np.array(state, dtype=float)
    steps = int(m_ok.max(initial=0))
    if steps:
        q = np.arange(steps)
        t_q = np.where(np.isfinite(t_state), t_state, 0.0)[:, None] + q * dt  # (n, Q)
        if lag is not None:
            t_q = t_q - (lag * dt)[:, None]
        refs = history.at(t_q, fallback)  # (n, Q, 3)
        refs = np.where(follows[:, None, None], refs, fallback[:, None, :])
        held = None
        if log is not None:  # the vehicles' own steps, not lag-shifted
            t_own = np.where(np.isfinite(t_state), t_state, 0.0)[:, None] + q * dt
            own = log.at(t_own)
            refs = np.where(own[..., None], refs, fallback[:, None, :])
            held = _held(own, hold)
        phi1, gam1 = predictor.step
        drive = np.matmul(refs, gam1)  # (n, Q, 6): what each step's references add
        for k in range(steps):
            nxt = out @ phi1 if phi1.ndim == 2 else np.matmul(out[:, None, :], phi1)[:, 0]
            nxt += drive[:, k]
            if held is not None:
                _hold_step(predictor, nxt, out, held[:, k], hold, refs[:, k])
            live = k < m_ok
            out = nxt if live.all() else np.where(live[:, None], nxt, out)
    # a vehicle that ignores our setpoints keeps its velocity; so does one whose horizon
    # is out of range
    bad = ~ok | ~follows
    if bad.any():
        out[bad] = state[bad]
        out[bad, :3] += (
            np.where(np.isfinite(t_state[bad]), t_target - t_state[bad], 0.0)[:, None]
            * state[bad, 3:]
        )
    return out


class LagEstimator:
    """How many steps late each vehicle applies the references it is sent (docs/paper.md S6).

    On a network, a setpoint sent at tick σ may take effect only from step σ + LΔt. For
    every new sample that directly follows a stored one, the step between them is
    replayed under the references of each candidate lag L = 0..max_lag; the lag whose
    prediction matches the sample best (an exponentially weighted error) wins. Only the
    velocity components are compared: they respond to the references within one step.
    """

    def __init__(self, n: int, max_lag: int = 5, memory: float = 0.8) -> None:
        self.max_lag = max_lag
        self.memory = memory
        self.score = np.zeros((n, max_lag + 1))
        self.seen = np.zeros(n, dtype=np.intp)

    @property
    def lag(self) -> np.ndarray:
        """Estimated lag (n,) in steps; 0 until a vehicle has been observed."""
        return np.where(self.seen > 0, np.argmin(self.score, axis=1), 0)

    def update(
        self,
        predictor: Predictor,
        prev: np.ndarray,
        t_prev: np.ndarray,
        new: np.ndarray,
        history: RefsHistory,
        fallback: np.ndarray,
        mask: np.ndarray,
    ) -> None:
        """Score the step prev (n, 6) at t_prev (n,) → new (n, 6) for vehicles in ``mask``."""
        if not mask.any():
            return
        dt = predictor.dt
        lags = np.arange(self.max_lag + 1)
        t_ref = t_prev[:, None] - lags[None, :] * dt  # (n, L)
        refs = history.at(np.where(np.isfinite(t_ref), t_ref, 0.0), fallback)  # (n, L, 3)
        phi1, gam1 = predictor.step  # shared (6, 6), (3, 6) or per vehicle
        free = prev @ phi1 if phi1.ndim == 2 else np.matmul(prev[:, None, :], phi1)[:, 0]
        pred = free[:, None, :] + np.matmul(refs, gam1)  # (n, L, 6)
        err = np.abs(pred[:, :, 3:] - new[:, None, 3:]).sum(axis=2)  # (n, L)
        m = self.memory
        upd = m * self.score + (1 - m) * err
        self.score = np.where(mask[:, None], upd, self.score)
        self.seen += mask


def predict_path(
    predictor: Predictor,
    state: np.ndarray,
    t_state: np.ndarray,
    steps: int,
    history: RefsHistory,
    fallback: np.ndarray,
    follows: np.ndarray | FollowLog,
    lag: np.ndarray | None = None,
    hold: np.ndarray | None = None,
) -> np.ndarray:
    """Every vehicle's predicted states on its own step grid (n, steps + 1, 6): row q is
    the state at ``t_state + q·Δt``, stepped one Eq. 5 step at a time under the
    references it was sent (as :func:`replay`; ``fallback`` where it does not follow them
    or the history is too short, ``lag`` steps of uplink lag). Vehicles without a sample
    (``t_state`` not finite) give NaN. ``follows``: an (n,) mask or a :class:`FollowLog`
    and ``hold`` as :func:`replay`)."""
    dt = predictor.dt
    n = state.shape[0]
    known = np.isfinite(t_state)
    t0 = np.where(known, t_state, 0.0)
    q = np.arange(steps) * dt
    own = np.ones((n, steps), dtype=bool)
    held = None
    if isinstance(follows, FollowLog):
        own = follows.at(t0[:, None] + q)
        follows = np.ones(n, dtype=bool)
        held = _held(own, hold)
    if lag is not None:
        t0 = t0 - lag * dt
    # every step's references at once (n, steps, 3), then their input to the state
    refs = history.at(t0[:, None] + q, fallback)
    refs = np.where((follows[:, None] & own)[..., None], refs, fallback[:, None, :])
    phi1, gam1 = predictor.step  # shared (6, 6) or per vehicle (n, 6, 6)
    drive = np.matmul(refs, gam1)  # (n, steps, 6)
    path = np.empty((n, steps + 1, 6))
    x = np.where(known[:, None], state, np.nan)  # (n, 6)
    path[:, 0] = x
    for q in range(steps):
        nxt = x @ phi1 if phi1.ndim == 2 else np.matmul(x[:, None, :], phi1)[:, 0]
        nxt += drive[:, q]
        if held is not None:
            _hold_step(predictor, nxt, x, held[:, q], hold, refs[:, q])
        x = nxt
        path[:, q + 1] = x
    return path


def read_ahead(tracks, path: np.ndarray, dt: float, who: np.ndarray, at: np.ndarray) -> np.ndarray:
    """States (E, 6) of vehicles ``who`` at times ``at``: the received samples where
    ``at`` lies within them (:meth:`gcs.core.tracks.TrackStore.read`), the predicted
    ``path`` (:func:`predict_path` from each vehicle's newest sample) past the newest
    one, instead of extrapolating at constant velocity.

    Why: the formation service reads neighbour j at t − τ_ij(t), later than j's newest
    sample whenever the downlink delay exceeds τ_ij (10× the paper's delays put 0.7 s
    on the downlink, τ_ij stays the mission's). A constant-velocity extrapolation over
    0.7 s misses metres in a turn; the service knows every reference j was sent, so j's
    own model predicts it as exactly as the service predicts each vehicle's own state.
    Between two path points the read is cubic Hermite, as between samples.
    """
    out, _ = tracks.read(who, at)
    t_n = tracks.latest_time[who]
    past = np.isfinite(t_n) & (at > t_n)
    if not past.any():
        return out
    w = who[past]
    rel = (at[past] - t_n[past]) / dt
    steps = path.shape[1] - 1
    q0 = np.clip(np.floor(rel).astype(np.intp), 0, max(steps - 1, 0))
    a = path[w, q0]
    if steps == 0:
        b = a.copy()
        b[:, :3] += dt * a[:, 3:]
    else:
        b = path[w, q0 + 1]
    th = (rel - q0)[:, None]
    beyond = th > 1.0  # past the path's end: constant velocity from its last point
    th_c = np.minimum(th, 1.0)
    th2 = th_c * th_c
    h01 = th2 * (3.0 - 2.0 * th_c)
    h11 = th2 * (th_c - 1.0) * dt
    h10 = h11 + (th_c - th2) * dt
    pos = a[:, :3] + h01 * (b[:, :3] - a[:, :3]) + h10 * a[:, 3:] + h11 * b[:, 3:]
    vel = a[:, 3:] + th_c * (b[:, 3:] - a[:, 3:])
    pos = np.where(beyond, pos + (th - 1.0) * dt * vel, pos)
    out[past] = np.concatenate([pos, vel], axis=1)
    return out
