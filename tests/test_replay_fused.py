"""The fused replays (gcs.core.predict.replay_many and the lookups it shares with
predict_path and LagEstimator.update; issue 12) compute what the per-call code did: the
reference below is the implementation they replaced, kept verbatim (one full replay of
the fleet per lag, every history lookup per vehicle, x @ Φ₁ and r @ Γ₁ through BLAS), and
the service tick's old sequence (predict, then one replay per lag in lag_starts), on
hostile inputs: vehicles without samples or with NaN tracks, off-grid and stale sample
times, gaps and NaNs in the history of references sent, vehicles held or failed safe
(FollowLog), a different lag per vehicle, mixed airframes, fleets of one.

Two comparisons:

* the numpy backend and the numba kernels (gcs.core.kernels.replay) of the new code: equal
  to the bit (the same IEEE operations in the same order; sign of zero and NaN included);
* the new code against the old: within :data:`TOL` (relative, at least 1 m or m/s of
  scale). The new code steps the model element-wise by the nonzeros of Φ₁ and Γ₁
  (gcs.core.predict.StepMap) where the old went through BLAS gemm, whose fused
  multiply-adds round differently: measured at most 1.1·10⁻¹⁴ over these cases' up to
  40 steps, ~50 ulp of 1. NaN exactly where the old code had NaN (gemm spread a NaN
  through zero coefficients into every component of a step: StepMap.spread_nan).
"""

import numpy as np
import pytest

from gcs.core import kernels as kern
from gcs.core import predict as fused
from gcs.core.predict import FollowLog, LagEstimator, Predictor, RefsHistory, read_ahead
from gcs.core.tracks import TrackStore
from gcs.mission.synthetic import synthetic
from gcs.service.tick import OTHER_LAGS, ControlTick

DT = 0.02


# --- the previous implementation, verbatim (gcs.core.predict before the fusion) ----------
def ref_at(self, t: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """RefsHistory.at."""
    k = np.searchsorted(self.times, t + 1e-9, side="right") - 1
    kk = np.maximum(k, 0)
    known = (k >= 0) & np.isfinite(self.times[kk])
    veh = np.arange(self.n).reshape((-1,) + (1,) * (t.ndim - 1))
    got = self.refs[kk, veh]
    fb = fallback.reshape((self.n,) + (1,) * (t.ndim - 1) + (3,))
    return np.where(known[..., None], got, fb)


def ref_follow_at(self, t: np.ndarray) -> np.ndarray:
    """FollowLog.at."""
    shape = (self.on.shape[0],) + (1,) * (np.ndim(t) - 1)
    on, off = self.on.reshape(shape), self.off.reshape(shape)
    eps = 1e-9
    in_now = t + eps >= on
    before_off = t + eps < off
    return np.where((on > off) & (on < np.inf), in_now | before_off, in_now & before_off)


def ref_held(own: np.ndarray, hold: np.ndarray | None) -> np.ndarray | None:
    """(n, Q) steps flown in HOLD at a known altitude, or None if there are none."""
    if hold is None:
        return None
    held = ~own & np.isfinite(hold[:, 0])[:, None]
    return held if held.any() else None


def ref_hold_step(predictor, nxt, x, held, hold, ref) -> None:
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


def ref_replay(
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
        refs = ref_at(history, t_q, fallback)  # (n, Q, 3)
        refs = np.where(follows[:, None, None], refs, fallback[:, None, :])
        held = None
        if log is not None:  # the vehicles' own steps, not lag-shifted
            t_own = np.where(np.isfinite(t_state), t_state, 0.0)[:, None] + q * dt
            own = ref_follow_at(log, t_own)
            refs = np.where(own[..., None], refs, fallback[:, None, :])
            held = ref_held(own, hold)
        phi1, gam1 = predictor.step
        drive = np.matmul(refs, gam1)  # (n, Q, 6): what each step's references add
        for k in range(steps):
            nxt = out @ phi1 if phi1.ndim == 2 else np.matmul(out[:, None, :], phi1)[:, 0]
            nxt += drive[:, k]
            if held is not None:
                ref_hold_step(predictor, nxt, out, held[:, k], hold, refs[:, k])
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


def ref_predict_path(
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
        own = ref_follow_at(follows, t0[:, None] + q)
        follows = np.ones(n, dtype=bool)
        held = ref_held(own, hold)
    if lag is not None:
        t0 = t0 - lag * dt
    # every step's references at once (n, steps, 3), then their input to the state
    refs = ref_at(history, t0[:, None] + q, fallback)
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
            ref_hold_step(predictor, nxt, x, held[:, q], hold, refs[:, q])
        x = nxt
        path[:, q + 1] = x
    return path


class RefHistory(RefsHistory):
    """RefsHistory with its previous push (every row shifted)."""

    def push(self, t: float, refs: np.ndarray) -> None:
        self.times[:-1] = self.times[1:]
        self.refs[:-1] = self.refs[1:]
        self.times[-1] = t
        self.refs[-1] = refs


def ref_read(self, who: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States (E, 6) of vehicles ``who`` (E,) at times ``at`` (E,) and, per row, the
    time (E,) of the newest sample the read used (≤ at unless it extrapolated back).

    Vehicles without any sample give NaN states.
    """
    T = self.times[who]  # (E, depth)
    k = (at[:, None] >= T).sum(axis=1)  # samples at or before `at` (−inf counts)
    e = np.arange(who.shape[0])
    newest = k == self.depth
    i1 = np.minimum(k, self.depth - 1)
    i0 = np.maximum(i1 - 1, 0)
    t0 = T[e, i0]
    t1 = T[e, i1]
    s0 = self.states[who, i0]
    s1 = self.states[who, i1]
    before = (k == 0) | ~np.isfinite(t0)  # `at` precedes the oldest sample
    # extrapolation anchor: newest sample when past it, oldest when before it
    none = self.count[who] == 0
    anchor_t = np.where(none, at, np.where(newest | before, t1, t0))
    anchor_s = np.where((newest | before)[:, None], s1, s0)
    out = anchor_s.copy()
    out[:, :3] += (at - anchor_t)[:, None] * anchor_s[:, 3:]
    inner = ~(newest | before)
    if inner.any():
        h = t1[inner] - t0[inner]
        th = (at[inner] - t0[inner]) / h
        th2 = th * th
        h01 = th2 * (3.0 - 2.0 * th)
        h11 = (th2 * (th - 1.0) * h)[:, None]
        h10 = h11 + ((th - th2) * h)[:, None]
        a, b = s0[inner], s1[inner]
        pos = a[:, :3] + h01[:, None] * (b[:, :3] - a[:, :3]) + h10 * a[:, 3:] + h11 * b[:, 3:]
        vel = a[:, 3:] + th[:, None] * (b[:, 3:] - a[:, 3:])
        out[inner] = np.concatenate([pos, vel], axis=1)
    used = np.where(newest | before, t1, t0)
    if none.any():
        out[none] = np.nan
    return out, used


class RefTracks(TrackStore):
    """TrackStore with its previous read."""

    read = ref_read


class RefLagEstimator(LagEstimator):
    """LagEstimator with its previous update."""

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
        refs = ref_at(history, np.where(np.isfinite(t_ref), t_ref, 0.0), fallback)  # (n, L, 3)
        phi1, gam1 = predictor.step  # shared (6, 6), (3, 6) or per vehicle
        free = prev @ phi1 if phi1.ndim == 2 else np.matmul(prev[:, None, :], phi1)[:, 0]
        pred = free[:, None, :] + np.matmul(refs, gam1)  # (n, L, 6)
        err = np.abs(pred[:, :, 3:] - new[:, None, 3:]).sum(axis=2)  # (n, L)
        m = self.memory
        upd = m * self.score + (1 - m) * err
        self.score = np.where(mask[:, None], upd, self.score)
        self.seen += mask


class RefTick(ControlTick):
    """ControlTick with its previous prediction, lag starts and neighbour reads (one full
    replay per lag, the per-vehicle lookups) and the previous lag estimator."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        if isinstance(self.lag, LagEstimator):
            self.lag = RefLagEstimator(self.n, self.lag.max_lag)
        self.sent = RefHistory(self.n, self.sent.depth)

    def predict_with_starts(self, t_cmd, t):
        state = self.predict(t_cmd)
        return state, (self.lag_starts(t) if t is not None else None)

    def predict(self, t_cmd: float) -> np.ndarray:
        """Every vehicle's state (n, 6) at step time t_cmd: its newest sample stepped
        forward with the Eq. 5 model under the references it was sent for each step
        since, shifted by its measured uplink lag; over the steps a vehicle was not in
        OFFBOARD (:attr:`follow`: after a failsafe, before re-engaging) it ignored them
        and kept its velocity (its HOLD), and a re-engaged one starts from there."""
        newest = self.tracks.latest_state()
        t_s = self.tracks.latest_time
        steady = self.form.steady(newest)
        log = self._sync_follow(t_cmd)
        return ref_replay(
            self.predictor, newest, t_s, t_cmd, self.sent, steady, log, self.lag.lag, self.holding()
        )

    def lag_starts(self, t: float) -> np.ndarray | None:
        """(m, n, 6) where each vehicle is when the setpoint of the tick at ``t`` takes
        effect, if its uplink lag is L for every setpoint (L in :attr:`other_lags`, the
        estimated one aside): its newest sample replayed to t + L·Δt under the
        references sent, each applied L steps late. None in lockstep (the lag is known)."""
        if self.lockstep:
            return None
        newest = self.tracks.latest_state()
        t_s = self.tracks.latest_time
        steady = self.form.steady(newest)
        dt = self.scenario.dt
        est = self.lag.lag
        hold = self.holding()
        out = []
        for L in self.other_lags:
            if np.all(est == L):
                continue
            lag = np.full(self.n, L, dtype=np.intp)
            out.append(
                ref_replay(
                    self.predictor,
                    newest,
                    t_s,
                    t + L * dt,
                    self.sent,
                    steady,
                    self.follow,
                    lag,
                    hold,
                )
            )
        return np.stack(out) if out else None

    def read_tracks(self, who: np.ndarray, at: np.ndarray, t_cmd: float) -> np.ndarray:
        """States (E, 6) of vehicles ``who`` at times ``at``: the samples, and past each
        vehicle's newest one its model prediction under the references it was sent
        (:func:`gcs.core.predict.read_ahead`), not a constant-velocity extrapolation."""
        t_n = self.tracks.latest_time
        fin = np.isfinite(t_n)
        if not fin.any():
            return self.tracks.read(who, at)[0]
        dt = self.scenario.dt
        reach = int(np.ceil((t_cmd - float(t_n[fin].min())) / dt - 1e-9)) + 1
        steps = min(max(reach, 1), self.predictor.max_steps)
        newest = self.tracks.latest_state()
        steady = self.form.steady(newest)
        path = ref_predict_path(
            self.predictor,
            newest,
            t_n,
            steps,
            self.sent,
            steady,
            self.follow,
            self.lag.lag,
            self.holding(),
        )
        return read_ahead(self.tracks, path, dt, who, at)


# --- hostile inputs -----------------------------------------------------------------------
TOL = 1e-13
"""Relative difference allowed between the new code and the old (see the module doc)."""


def close(new, old) -> bool:
    """``new`` within :data:`TOL` of ``old`` (relative, scale at least 1), NaN exactly
    where ``old`` is; other dtypes equal."""
    a, b = np.asarray(new), np.asarray(old)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype != np.float64:
        return bool(np.array_equal(a, b))
    na = np.isnan(a)
    if not np.array_equal(na, np.isnan(b)):
        return False
    a, b = a[~na], b[~na]
    if (np.isinf(a) | np.isinf(b)).any():
        return bool(np.array_equal(a, b))
    return bool((np.abs(a - b) <= TOL * np.maximum(np.abs(b), 1.0)).all())


def same(a, b) -> bool:
    """Equal to the bit (NaN payloads and signed zeros included)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype == np.float64:
        return bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))
    return bool(np.array_equal(a, b))


def predictor(rng, n, climb_rate, mixed):
    """(numpy, numba) predictors of one fleet."""
    if mixed:  # every vehicle its own airframe
        tv, tz, tzd = rng.uniform(0.5, 3, n), rng.uniform(0.3, 2, n), rng.uniform(0.2, 1, n)
    else:
        tv, tz, tzd = 1.2, 0.8, 0.5
    return tuple(Predictor(tv, tz, tzd, DT, n, 40, climb_rate, kernels=k) for k in KERNELS)


def history(rng, n, t_now, depth=64, gaps=True, nans=True, offgrid=False):
    """A history whose newest tick is at t_now: ticks missed, a few NaN references, ticks
    off the grid, fewer ticks than the depth."""
    h = RefsHistory(n, depth)
    ticks = int(rng.integers(0, depth + 10))
    t = t_now - ticks * DT
    for _ in range(ticks + 1):
        t += DT
        if gaps and rng.random() < 0.15:
            continue
        tt = t + (rng.normal(0, 3e-3) if offgrid and rng.random() < 0.2 else 0.0)
        refs = rng.normal(0, 5, (n, 3))
        if nans and rng.random() < 0.05:
            refs[rng.integers(n)] = np.nan
        if rng.random() < 0.05:
            refs[rng.integers(n)] = -0.0
        h.push(tt, refs)
    return h


def samples(rng, n, t_now):
    """States and sample times: on the grid at various ages, off it, none (−inf), NaN,
    from the future, older than the horizon; NaN states."""
    ages = rng.integers(0, 6, n).astype(float)
    ages[rng.random(n) < 0.3] = 0.0  # many share the newest time
    t_s = t_now - ages * DT
    kind = rng.random(n)
    t_s[kind < 0.08] = -np.inf
    t_s[(kind >= 0.08) & (kind < 0.12)] = t_now - rng.uniform(0, 0.2)  # off the grid
    t_s[(kind >= 0.12) & (kind < 0.14)] = t_now + 3 * DT  # from the future
    t_s[(kind >= 0.14) & (kind < 0.16)] = t_now - 100 * DT  # beyond the horizon
    t_s[(kind >= 0.16) & (kind < 0.18)] = np.nan
    state = rng.normal(0, 20, (n, 6))
    state[rng.random(n) < 0.06] = np.nan
    state[rng.random(n) < 0.05, 3] = -0.0
    return state, t_s


def follow_log(rng, n, t_now):
    """Vehicles following since ever, never, disengaged (failsafe) at some step, re-engaged."""
    log = FollowLog(n)
    k = rng.random(n)
    log.engage(k < 0.8, -1e300)
    log.disengage((k > 0.4) & (k < 0.6), t_now - rng.integers(0, 8) * DT)
    log.engage((k > 0.5) & (k < 0.6), t_now - rng.integers(0, 3) * DT)
    return log


def holds(rng, n):
    hold = np.full((n, 2), np.nan)
    hold[:, 0] = rng.normal(50, 5, n)
    hold[rng.random(n) < 0.3, 0] = np.nan
    hold[:, 1] = rng.normal(0, 0.3, n)
    hold[rng.random(n) < 0.3, 1] = np.nan
    return hold


def case(seed, n):
    rng = np.random.default_rng(seed)
    t_now = 100.0 + 0.02 * int(rng.integers(0, 50))
    p, pj = predictor(rng, n, bool(rng.random() < 0.6), bool(rng.random() < 0.3))
    h = history(rng, n, t_now, offgrid=bool(rng.random() < 0.3))
    state, t_s = samples(rng, n, t_now)
    fb = rng.normal(0, 5, (n, 3))
    follows = follow_log(rng, n, t_now) if rng.random() < 0.5 else rng.random(n) < 0.8
    hold = holds(rng, n) if rng.random() < 0.8 else None
    return rng, t_now, (p, pj), h, state, t_s, fb, follows, hold


SIZES = [1, 2, 7, 40]
KERNELS = ("numpy", "numba" if kern.select("auto").jit is not None else "numpy")
"""The backends compared (numba when it imports: the ``test`` extra has it)."""


@pytest.mark.parametrize("n", SIZES)
def test_replay_many_is_the_replays_one_by_one(n):
    for seed in range(30):
        rng, t_now, (p, pj), h, state, t_s, fb, follows, hold = case(seed, n)
        est = rng.integers(0, 21, n)
        if rng.random() < 0.3:
            est[:] = est[0]  # one lag for the whole fleet
        t_cmd = t_now + int(rng.integers(0, 4)) * DT
        targets = [t_cmd] + [t_now + L * DT for L in OTHER_LAGS]
        lags = [est] + [np.full(n, L, dtype=np.intp) for L in OTHER_LAGS]
        if rng.random() < 0.2:
            lags[1] = None
        want = np.stack(
            [
                ref_replay(p, state, t_s, tt, h, fb, follows, lg, hold)
                for tt, lg in zip(targets, lags, strict=True)
            ]
        )
        got = fused.replay_many(p, state, t_s, targets, h, fb, follows, lags, hold)
        assert close(got, want), seed
        jit = fused.replay_many(pj, state, t_s, targets, h, fb, follows, lags, hold)
        assert same(jit, got), seed
        one = fused.replay(p, state, t_s, targets[0], h, fb, follows, lags[0], hold)
        assert same(one, got[0]), seed
        one = fused.replay(pj, state, t_s, targets[0], h, fb, follows, lags[0], hold)
        assert same(one, got[0]), seed


@pytest.mark.parametrize("n", SIZES)
def test_predict_path_is_the_previous_one(n):
    for seed in range(30):
        rng, _, (p, pj), h, state, t_s, fb, follows, hold = case(seed, n)
        lag = rng.integers(0, 21, n) if rng.random() < 0.7 else None
        for steps in (0, 1, 2, 7, 30):
            want = ref_predict_path(p, state, t_s, steps, h, fb, follows, lag, hold)
            got = fused.predict_path(p, state, t_s, steps, h, fb, follows, lag, hold)
            assert close(got, want), (seed, steps)
            jit = fused.predict_path(pj, state, t_s, steps, h, fb, follows, lag, hold)
            assert same(jit, got), (seed, steps)


@pytest.mark.parametrize("n", SIZES)
def test_lag_estimator_update_is_the_previous_one(n):
    for seed in range(20):
        rng, t_now, (p, pj), h, _, _, fb, _, _ = case(seed, n)
        for max_lag in (0, 3, 20):
            new, ref = LagEstimator(n, max_lag), RefLagEstimator(n, max_lag)
            jit = LagEstimator(n, max_lag)
            for k in range(4):
                prev = rng.normal(0, 20, (n, 6))
                prev[rng.random(n) < 0.05] = np.nan
                t_prev = np.full(n, t_now - (3 - k) * DT)
                if rng.random() < 0.5:  # vehicles at their own sample times
                    t_prev = t_prev - rng.integers(0, 4, n) * DT
                    t_prev[rng.random(n) < 0.1] = -np.inf
                cur = prev + rng.normal(0, 1, (n, 6))
                mask = rng.random(n) < 0.8
                args = (p, prev, t_prev, cur, h, fb, mask)
                new.update(*args)
                ref.update(*args)
                jit.update(pj, *args[1:])
                assert close(new.score, ref.score), (seed, max_lag, k)
                assert same(new.lag, ref.lag)
                assert same(jit.score, new.score) and same(jit.seen, new.seen)


@pytest.mark.parametrize("n", SIZES)
def test_reads_ahead_are_the_same_with_the_kernels(n):
    """read_ahead past the newest samples (kernels.replay.path_reads): the numpy code's
    values to the bit, on the path's points, between them, past its end, far past it
    (at = +inf), paths of one point, vehicles without samples."""
    if KERNELS[1] == "numpy":
        pytest.skip("numba does not import")
    jit = Predictor(1.2, 0.8, 0.5, DT, n, 40, kernels="numba").jit
    for seed in range(20):
        rng = np.random.default_rng(seed)
        tr = TrackStore(n, depth=16)
        t = 10.0
        for _ in range(12):
            rows = np.flatnonzero(rng.random(n) < 0.8)
            tr.add_many(rows, np.full(rows.size, t), rng.normal(0, 9, (rows.size, 6)))
            t += DT
        steps = int(rng.integers(0, 6))
        path = rng.normal(0, 9, (n, steps + 1, 6))
        path[rng.random(n) < 0.1] = np.nan
        e = 5 * n
        who = rng.integers(0, n, e)
        at = t - rng.uniform(-0.3, 0.3, e)
        at[::7] = t + rng.integers(0, steps + 3, at[::7].size) * DT  # on the points
        at[::11] = np.inf
        at[::13] = np.nan
        with np.errstate(invalid="ignore"):  # floor(inf) cast to an index
            want = read_ahead(tr, path, DT, who, at)
        got = read_ahead(tr, path, DT, who, at, jit)
        assert same(got, want), seed


@pytest.mark.parametrize("depth", [4, 8, 16])
def test_track_reads_are_the_stores_reads(depth):
    """kernels.replay.track_reads (read_ahead's reads of the samples with the kernels):
    TrackStore.read's values to the bit, between samples, on them, before the oldest, past
    the newest, at NaN and ±inf; vehicles with no sample or one; late and duplicate
    samples; a store that once held a NaN time (every column counted); depths at, below
    and above the newest columns compared first (TAIL)."""
    if KERNELS[1] == "numpy":
        pytest.skip("numba does not import")
    jit = Predictor(1.2, 0.8, 0.5, DT, 4, 40, kernels="numba").jit
    n = 60
    for seed in range(12):
        rng = np.random.default_rng(900 + seed)
        tr = TrackStore(n, depth=depth)
        t = 10.0
        for _ in range(int(rng.integers(1, 2 * depth))):
            rows = np.flatnonzero(rng.random(n) < 0.7)
            rows = rows[rows >= 2]  # vehicle 0 never reports, vehicle 1 once (below)
            tr.add_many(
                rows,
                t + rng.uniform(-0.5, 0.5) * DT * (rows % 3 == 0),
                rng.normal(0, 9, (rows.size, 6)),
            )
            t += DT
        tr.add(1, t - 0.05, rng.normal(0, 9, 6))
        for i in rng.integers(2, n, 5):  # late (inserted in order) and duplicate samples
            tr.add(int(i), float(t - rng.uniform(0, 0.3)), rng.normal(0, 9, 6))
            tr.add(int(i), float(tr.times[i, -1]), rng.normal(0, 9, 6))
        if seed % 3 == 2:
            tr.add(3, np.nan, rng.normal(0, 9, 6))
            for k in range(1, TrackStore.TAIL + 2):  # later samples go in before the NaN
                tr.add(3, t + k * DT, rng.normal(0, 9, 6))
            assert tr.unordered
        e = 8 * n
        who = rng.integers(0, n, e)
        at = t - rng.uniform(-0.2, 0.1 + 0.03 * depth, e)
        on = rng.random(e) < 0.2  # exactly on a stored time
        at[on] = tr.times[who[on], rng.integers(0, depth, on.sum())]
        at[::17] = np.nan
        at[::19] = np.inf
        at[::23] = -np.inf
        with np.errstate(invalid="ignore"):
            want = tr.read(who, at)[0]
        got = np.full((e, 6), 7.0)
        rows = np.flatnonzero(rng.random(e) < 0.9)
        jit.track_reads(tr.times, tr.states, tr.count, tr.unordered, tr.TAIL, who, at, rows, got)
        assert same(got[rows], want[rows]), seed
        assert np.all(got[np.setdiff1d(np.arange(e), rows)] == 7.0)  # the other rows untouched


def _fly(tick, jit, ref, rng, n, ticks, lockstep):
    """Three ticks through the same hostile flight (the new code with numpy and with its
    numba kernels, the old code): compare everything they produce."""
    true_lag = rng.integers(0, 7, n)  # a different uplink lag per vehicle
    all_ticks = (tick, jit, ref)
    t = 100.0
    x = tick.scenario.initial_state.astype(float).copy()
    rows = np.arange(n)
    for _ in range(30):  # keeping course before takeover
        x[:, :3] += x[:, 3:] * DT
        for tk in all_ticks:
            tk.tracks.add_many(rows[1:], np.full(n - 1, t), x[1:])  # vehicle 0 never reports
        t += DT
    for tk in all_ticks:
        tk.engaged[:] = True
        tk.hold(t)
        tk.take_over(t, 0.0)
    p = ref.predictor
    phi1, gam1 = p.step
    worst = 0.0
    for k in range(ticks):
        # the plant: every vehicle flies the references sent, `true_lag` steps late
        r = ref_at(ref.sent, np.full(n, t) - true_lag * DT, np.zeros((n, 3)))
        x = x @ phi1 + r @ gam1
        keep = rng.random(n) > 0.1  # lost samples
        keep[0] = False
        sample = x.copy()
        if k % 17 == 5:
            sample[3] = np.nan  # a NaN track
        for tk in all_ticks:
            tk.tracks.add_many(rows[keep], np.full(int(keep.sum()), t), sample[keep])
        t += DT
        send = np.ones(n, dtype=bool)
        if 10 <= k < 40:
            send[2] = False  # vehicle 2 gets no setpoint: it fails safe to HOLD
        for tk in all_ticks:
            tk.offboard_timeouts(t)
            if k == 25:
                tk.note_modes(t, np.arange(n) != 4)  # vehicle 4 leaves OFFBOARD
            if k in (50, 55):
                tk.engage_accepted(2 if k == 50 else 4, t)  # and both re-engage
        for tk in (jit, ref):
            assert same(tick.follow.on, tk.follow.on) and same(tick.follow.off, tk.follow.off)
        alive = np.ones(n, dtype=bool)
        a, aj, b = (tk.step(t, alive) for tk in all_ticks)
        assert close(a, b), k
        assert same(aj, a), k
        worst = max(worst, float(np.nanmax(np.abs(a - b), initial=0.0)))
        assert same(tick.lag.lag, ref.lag.lag) and same(jit.lag.lag, tick.lag.lag), k
        if not lockstep:
            assert close(tick.lag.score, ref.lag.score), k
            assert same(jit.lag.score, tick.lag.score), k
        assert close(tick.at, ref.at) and same(jit.at, tick.at), k
        lead = int(np.median(ref.lag.lag)) * DT
        s1, st1 = tick.predict_with_starts(t + lead, t)
        sj, stj = jit.predict_with_starts(t + lead, t)
        s2, st2 = ref.predict_with_starts(t + lead, t)
        assert close(s1, s2) and (st1 is None) == (st2 is None), k
        assert same(sj, s1) and (stj is None) == (st1 is None), k
        assert st1 is None or (close(st1, st2) and same(stj, st1)), k
        e = tick.ctl.edges
        at = t + lead - rng.uniform(0, 0.1, e.rows)
        got = tick.read_tracks(e.src, at, t + lead)
        assert close(got, ref.read_tracks(e.src, at, t + lead))
        assert same(jit.read_tracks(e.src, at, t + lead), got)
        home = np.zeros(n)
        ga, oka = tick.guarded(t, a, home, send)
        gj, okj = jit.guarded(t, aj, home, send)
        gb, okb = ref.guarded(t, b, home, send)
        assert close(ga, gb) and same(oka, okb), k
        assert same(gj, ga) and same(okj, oka), k
    return true_lag, worst


@pytest.mark.timeout(240)
@pytest.mark.parametrize("lockstep", [False, True])
def test_the_tick_commands_predicts_and_estimates_what_it_did(lockstep):
    n = 9
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    kw = {"lockstep": lockstep, "lockstep_lead": 2} if lockstep else {}
    tick = ControlTick(sc, TrackStore(n), [], kernels="numpy", **kw)
    jit = ControlTick(sc, TrackStore(n), [], kernels=KERNELS[1], **kw)
    ref = RefTick(sc, RefTracks(n), [], **kw)
    rng = np.random.default_rng(3)
    _, worst = _fly(tick, jit, ref, rng, n, 90, lockstep)
    assert tick.offboard_lost == jit.offboard_lost == ref.offboard_lost >= 1
    assert worst < 1e-9  # m/s, m: the commands moved by rounding only
    if not lockstep:  # the estimator saw different lags
        assert np.unique(ref.lag.lag).size > 1


def test_history_and_track_reads_are_the_previous_ones():
    rng = np.random.default_rng(5)
    n, depth = 5, 16
    new, ref = RefsHistory(n, depth), RefHistory(n, depth)
    ref.times[:] = -np.inf  # as the previous constructor made them
    ref.refs[:] = 0.0
    for k in range(5 * depth):
        refs = rng.normal(0, 5, (n, 3))
        new.push(0.02 * k, refs)
        ref.push(0.02 * k, refs)
        assert same(new.times, ref.times) and same(new.refs, ref.refs), k
    for nan_time in (False, True):
        tr = TrackStore(n, depth=24)
        t = 10.0
        for k in range(40):
            rows = np.flatnonzero(rng.random(n) < 0.8)
            tt = np.full(rows.size, t) + rng.normal(0, 1e-3, rows.size) * (rng.random() < 0.2)
            tr.add_many(rows, tt, rng.normal(0, 9, (rows.size, 6)))
            if k % 7 == 3:  # a late sample, inserted in order
                tr.add(int(rng.integers(n)), t - 0.05, rng.normal(0, 9, 6))
            if nan_time and k == 20:
                tr.add(1, np.nan, rng.normal(0, 9, 6))
            t += 0.02
            who = rng.integers(0, n, 60)
            at = t - rng.uniform(-0.1, 1.0, 60)
            at[::13] = np.nan
            at[::17] = -np.inf
            got, want = tr.read(who, at), ref_read(tr, who, at)
            assert same(got[0], want[0]) and same(got[1], want[1]), (nan_time, k)
        assert tr.unordered == nan_time


# --- the small-fleet shortcuts of the lookups (a formation agent's 2-6 rows) -------------
def _groups_general(t0, lag):
    """:func:`gcs.core.predict._groups` by np.unique and the (time, lag) key, as it was
    before the shortcuts (one group per time when all times are equal aside)."""
    ut, inv = np.unique(t0, return_inverse=True)
    inv = inv.reshape(-1)
    lag = np.asarray(lag)
    lo = int(lag.min(initial=0))
    span = int(lag.max(initial=0)) - lo + 1
    uk, ginv = np.unique(inv * span + (lag - lo), return_inverse=True)
    return ut[uk // span], (uk % span + lo).astype(lag.dtype), ginv.reshape(-1)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 16, 17, 40])
def test_the_small_fleet_groups_are_np_uniques(n):
    """_unique_times sorts up to SMALL_UNIQUE times in Python and _groups takes one lag
    for all as the groups of the times: the same values, dtypes and inverses as np.unique
    and the general (time, lag) key, for repeated, distinct, negative and zero times."""
    rng = np.random.default_rng(n)
    pool = np.array([0.0, -0.0, 100.0, 99.99, 99.98, -3.5, 1e9 + 0.01, 5e-324])
    for _ in range(200):
        t0 = rng.choice(pool, n) if rng.random() < 0.7 else np.round(rng.normal(100, 1, n), 2)
        ut, inv = fused._unique_times(t0)
        want_ut, want_inv = np.unique(t0, return_inverse=True)
        if not (t0 == t0[0]).all():  # (all equal: one group, its first time; as before)
            np.testing.assert_array_equal(ut, want_ut)
            np.testing.assert_array_equal(inv, want_inv.reshape(-1))
            assert ut.dtype == want_ut.dtype and inv.dtype == want_inv.dtype
        np.testing.assert_array_equal(ut[inv], t0)
        for lag in (
            np.full(n, int(rng.integers(0, 21)), dtype=np.intp),
            rng.integers(0, 4, n).astype(np.intp),
        ):
            g_t, g_lag, ginv = fused._groups(t0, lag)
            w_t, w_lag, w_inv = _groups_general(t0, lag)
            np.testing.assert_array_equal(g_t, w_t)
            np.testing.assert_array_equal(g_lag, w_lag)
            np.testing.assert_array_equal(ginv, w_inv)
            assert g_lag.dtype == w_lag.dtype and ginv.dtype == w_inv.dtype
    # not finite: np.unique's own order (NaN last)
    t0 = np.array([np.nan, 1.0, -np.inf, 1.0])
    ut, inv = fused._unique_times(t0)
    np.testing.assert_array_equal(ut, np.unique(t0))


def test_the_ticks_median_lag_is_np_medians():
    """ControlTick's lead: median_lag is int(np.median(lag)) (odd and even fleets, ties,
    a lag far from the others)."""
    from gcs.service.tick import median_lag

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 5, 6, 7, 64):
        for _ in range(100):
            lag = rng.integers(0, 21, n).astype(np.intp)
            if rng.random() < 0.3:
                lag[:] = lag[0]
            assert median_lag(lag) == int(np.median(lag))


@pytest.mark.parametrize("n", SIZES)
def test_replays_of_one_lag_each_looked_up_together_are_the_replays_alone(n):
    """replay_many looks the history up once for all replays whose lag is one value for
    every vehicle (the lag starts; _one_lag_lookups): each replay is, to the bit, the same
    replay run alone (one lag, looked up by itself), with both backends, beside replays of
    per-vehicle lags, of no lag and of lags in another integer type, on the hostile cases."""
    for seed in range(30):
        rng, t_now, (p, pj), h, state, t_s, fb, follows, hold = case(seed, n)
        est = rng.integers(0, 21, n)
        if rng.random() < 0.5:
            est[:] = est[0]
        t_cmd = t_now + int(rng.integers(0, 4)) * DT
        targets = [t_cmd] + [t_now + L * DT for L in OTHER_LAGS]
        lags = [est] + [np.full(n, L, dtype=np.intp) for L in OTHER_LAGS]
        if rng.random() < 0.3:
            lags[2] = None
        if rng.random() < 0.3:
            lags[3] = lags[3].astype(np.int32)
        for pred in (p, pj):
            got = fused.replay_many(pred, state, t_s, targets, h, fb, follows, lags, hold)
            for j, (tt, lg) in enumerate(zip(targets, lags, strict=True)):
                alone = fused.replay_many(pred, state, t_s, [tt], h, fb, follows, [lg], hold)
                assert same(got[j], alone[0]), (seed, j)
