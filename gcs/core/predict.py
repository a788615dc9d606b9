"""Predicting a vehicle's state forward with its own autopilot model (docs/paper.md S2, S6).

The service computes a command for the time it will take effect, from telemetry that is
a step or two old. Extrapolating at constant velocity is not good enough for the
altitude channel (z̈ changes by metres per second squared within a step, and the
projection bounds z̈ over one step), so the newest sample is propagated with the exact
Eq. 5 step under the references the vehicle is flying: ``x(t_s + mΔt) = Φ_m x + Γ_m r``.
Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np

from gcs.core.climbrate import climb_step_matrices
from gcs.core.kernels import Kernels, select
from gcs.core.model import discretise


class Predictor:
    """Exact m-step propagation (m = 0..max_steps) for n vehicles with the given constants.

    ``climb_rate``: the references' third component is the offset d = z_c − z that the
    autopilot re-applies from its own altitude every step (a climb-rate setpoint,
    :mod:`gcs.core.climbrate`) instead of a held z_c. ``kernels``: the backend of the
    replays (:mod:`gcs.core.kernels`; default :func:`gcs.core.kernels.select` for n
    vehicles): the numpy code or its numba kernels (:mod:`gcs.core.kernels.replay`),
    the same values either way.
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
        kernels: str | Kernels | None = None,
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
        self.map = StepMap(*self.step)
        """The one-step map by its nonzeros: what the replays compute with."""
        self.kernels = kernels if isinstance(kernels, Kernels) else select(kernels, n)
        self.jit = None
        """:mod:`gcs.core.kernels.replay` when the backend is numba, else None."""
        if self.kernels.jit is not None:
            from gcs.core.kernels import replay as jit

            self.jit = jit


_BIDX = np.array([3, 4, 5, 3, 4, 2])
"""The state component each component's second term reads (x, y: their velocity; z: v_z;
v_z: z; v_x, v_y: themselves, with a zero coefficient)."""
_JIDX = np.array([0, 1, 2, 0, 1, 2])
"""The reference each state component is driven by (v_xc, v_yc, z_c or the offset d)."""


class StepMap:
    """One Eq. 5 step, ``x⁺ = x Φ₁ + r Γ₁`` (row vectors), by the nonzeros of Φ₁ and Γ₁,
    evaluated element-wise (:meth:`advance`): component c of x⁺ is
    ``(x_c·A_c + x_{b(c)}·B_c) + r_{j(c)}·G_c`` (b = :data:`_BIDX`, j = :data:`_JIDX`).
    Each vehicle's x and y follow their own first-order velocity lag, z a second-order
    lag (with climb-rate references z is driven by z + d): no other entry of Φ₁ or Γ₁ is
    nonzero (checked). ``A``, ``B``, ``G`` (1, 6) for one airframe, else (n, 6).

    Why not ``x @ Φ₁`` (gemm): BLAS fuses multiply-adds in an order of its own kernel's,
    which compiled code cannot reproduce; these products and sums are the same IEEE
    operations in numpy and in :mod:`gcs.core.kernels.replay`, and fewer (12 products
    instead of 36 per row).
    """

    def __init__(self, phi1: np.ndarray, gam1: np.ndarray) -> None:
        P = phi1 if phi1.ndim == 3 else phi1[None]
        Gm = gam1 if gam1.ndim == 3 else gam1[None]
        c = np.arange(6)
        self.A = np.ascontiguousarray(P[:, c, c])
        B = P[:, _BIDX, c].copy()
        B[:, 3:5] = 0.0  # v_x, v_y: their own lag only (A)
        self.B = np.ascontiguousarray(B)
        self.G = np.ascontiguousarray(Gm[:, _JIDX, c])
        on = np.eye(6, dtype=bool)
        on[[3, 4, 5, 2], [0, 1, 2, 5]] = True
        gon = np.zeros((3, 6), dtype=bool)
        gon[_JIDX, c] = True
        if P.shape[0] and ((P[:, ~on] != 0).any() or (Gm[:, ~gon] != 0).any()):
            raise ValueError("the one-step map is not Eq. 5's (nonzeros off its pattern)")
        self._tile: dict = {}

    def _tiles(self, rows: int, width: int):
        """The coefficients and gather indices for ``rows`` contiguous rows of ``width``
        (6: states, A, B, b; 3: references, G, j), as flat arrays: numpy's element-wise
        loops then run over one long contiguous axis instead of an axis of 6 (3× faster
        at 1400 rows). Cached per size."""
        key = (rows, width)
        got = self._tile.get(key)
        if got is None:
            if len(self._tile) > 64:
                self._tile.clear()
            k = rows // self.A.shape[0]
            if width == 6:
                got = (
                    np.tile(self.A, (k, 1)).ravel(),
                    np.tile(self.B, (k, 1)).ravel(),
                    (np.arange(rows)[:, None] * 6 + _BIDX).ravel(),
                )
            else:
                got = (
                    np.tile(self.G, (k, 1)).ravel(),
                    (np.arange(rows)[:, None] * 3 + _JIDX).ravel(),
                )
            self._tile[key] = got
        return got

    def advance(self, x: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
        """x Φ₁ (…, n, 6) into ``out`` (``tmp``: work array of the same shape):
        ``x·A + x_b·B`` per component."""
        if x.flags.c_contiguous and out.flags.c_contiguous and tmp.flags.c_contiguous:
            A, B, idx = self._tiles(x.size // 6, 6)
            xf, of, tf = x.reshape(-1), out.reshape(-1), tmp.reshape(-1)
            np.multiply(xf, A, out=of)
            np.take(xf, idx, out=tf, mode="clip")
            tf *= B
            of += tf
            return out
        np.multiply(x, self.A, out=out)
        np.take(x, _BIDX, axis=-1, out=tmp, mode="clip")
        tmp *= self.B
        out += tmp
        return out

    @staticmethod
    def spread_nan(x: np.ndarray) -> None:
        """Rows of x (…, 6) with a component not finite made NaN, in place, as x Φ₁ + r Γ₁
        through gemm made them (0·NaN = NaN in every column): a NaN reference or state
        component leaves no component of the step finite. (gemm kept an infinite
        component infinite in the columns it has a nonzero coefficient in; here it is NaN.)
        Whether a row is finite is decided by its sum (any order: only an overflowing
        sum of finite components would tell otherwise)."""
        if math.isfinite(x.sum()):
            return
        bad = ~np.isfinite(x.sum(axis=-1))
        if bad.any():
            x[bad] = np.nan

    def drive(self, refs: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """r Γ₁ (…, n, 6) of references (…, n, 3): ``r_j·G`` per component (into ``out``)."""
        if out is None:
            out = np.empty((*refs.shape[:-1], 6))
        if refs.flags.c_contiguous and out.flags.c_contiguous:
            G, jdx = self._tiles(refs.size // 3, 3)
            of = out.reshape(-1)
            np.take(refs.reshape(-1), jdx, out=of, mode="clip")
            of *= G
            return out
        np.take(refs, _JIDX, axis=-1, out=out, mode="clip")
        out *= self.G
        return out

    def hold_delta(self, x, ref, hold_z, cs, climb_rate: bool) -> np.ndarray:
        """What a vehicle at x (…, n, 6) flies in its own HOLD minus the references ``ref``
        (…, n, 3) it ignores there (…, n, 3): the v_c that turns its velocity by the angle
        whose cos and sin are ``cs`` (n,) in one step (v + (R v − v)/gain, its speed kept:
        a loiter), and its HOLD's altitude ``hold_z`` (n,) (an offset from z with
        climb-rate references; NaN differences count 0, infinite ones the largest
        float). Its drive (:meth:`drive`) is added to the step's."""
        gain = self.G[:, 3]
        c, s_ = cs
        vx, vy = x[..., 3], x[..., 4]
        out = np.empty(ref.shape)
        out[..., 0] = (vx + ((c * vx - s_ * vy) - vx) / gain) - ref[..., 0]
        out[..., 1] = (vy + ((s_ * vx + c * vy) - vy) / gain) - ref[..., 1]
        want = hold_z - x[..., 2] if climb_rate else hold_z
        out[..., 2] = np.nan_to_num(want - ref[..., 2])
        return out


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
        # ``times`` and ``refs`` are views of a buffer twice as deep that slides by one
        # row per push and is copied back to its start once per ``depth`` pushes (instead
        # of shifting all n·depth references every tick: 0.4 ms at n = 1000)
        self._times = np.full(2 * depth, -np.inf)
        self._refs = np.zeros((2 * depth, n, 3))
        self._start = 0
        self.depth = depth
        self.times = self._times[:depth]
        self.refs = self._refs[:depth]
        self.n = n

    def push(self, t: float, refs: np.ndarray) -> None:
        d, s = self.depth, self._start
        if s + d < self._times.shape[0]:
            s += 1
        else:
            self._times[: d - 1] = self._times[s + 1 : s + d]
            self._refs[: d - 1] = self._refs[s + 1 : s + d]
            s = 0
        self._start = s
        self._times[s + d - 1] = t
        self._refs[s + d - 1] = refs
        self.times = self._times[s : s + d]
        self.refs = self._refs[s : s + d]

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
        self._now: tuple | None = None

    @property
    def now(self) -> np.ndarray:
        """(n,) vehicles following the references now (their last switch was in);
        read-only, kept until ``on`` or ``off`` is replaced (they are replaced, never
        written in place: a tick asks for it five to seven times between switches)."""
        on, off = self.on, self.off
        got = self._now
        if got is not None and got[0] is on and got[1] is off:
            return got[2]
        now = (on > off) & (on < np.inf)
        now.flags.writeable = False
        self._now = (on, off, now)
        return now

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
    x ← x Φ₁ + r Γ₁ (:class:`StepMap`, element-wise) for all vehicles at once (each
    vehicle stops at its own m).
    """
    return replay_many(
        predictor, state, t_state, [t_target], history, fallback, follows, [lag], hold
    )[0]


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
        jit = predictor.jit
        sm = predictor.map
        if jit is not None:  # the lookups in the kernel too (kernels.replay.lag_direct)
            score = np.array(self.score, dtype=float)
            rows = _scratch(predictor).get("lag_rows", (score.shape[1],), np.intp)
            if jit.lag_direct(
                np.ascontiguousarray(prev, dtype=float),
                np.ascontiguousarray(t_prev, dtype=float),
                np.ascontiguousarray(new, dtype=float),
                history.times, history.refs, np.ascontiguousarray(fallback, dtype=float),
                sm.A, sm.B, sm.G, float(dt), float(self.memory), np.ascontiguousarray(mask),
                score, rows,
            ):  # fmt: skip
                self.score = score
                self.seen += mask
                return
        lags = np.arange(self.max_lag + 1)
        # every vehicle with the same previous sample time reads the same history rows
        g_t, _, ginv = _groups(t_prev, None)
        t_ref = g_t[:, None] - lags[None, :] * dt  # (G, L)
        kq, known = _index(history.times, np.where(np.isfinite(t_ref), t_ref, 0.0))
        src = _Sources(kq, known, ginv, None)
        buf = _scratch(predictor)
        win = _Window(history, fallback, [src], buf)
        if jit is not None:  # the same operations, one pass (kernels.replay.lag_scores)
            score = np.array(self.score, dtype=float)
            src_n = src.src if not src.uniform else np.zeros((1, 1), dtype=np.intp)
            src_u = src.src if src.uniform else np.zeros(1, dtype=np.intp)
            jit.lag_scores(
                np.ascontiguousarray(prev, dtype=float),
                np.ascontiguousarray(new, dtype=float),
                win.hist, win.fallback, sm.A, sm.B, sm.G, src_u, np.ascontiguousarray(src_n),
                src.uniform, float(self.memory), np.ascontiguousarray(mask), score,
            )  # fmt: skip
            self.score = score
            self.seen += mask
            return
        # the velocity components of prev Φ₁ (StepMap.advance's operations)
        free = prev[:, 3:] * sm.A[:, 3:] + prev[:, _BIDX[3:]] * sm.B[:, 3:]
        table = win.drive(sm)
        if src.uniform:  # lag-major (L, n): rows of the drive table
            drive = table[src.src][:, :, 3:]
            new_v = new[None, :, 3:]
            free = free[None]
        else:  # (n, L, 3)
            drive = table[src.src, np.arange(prev.shape[0])[:, None]][:, :, 3:]
            new_v = new[:, None, 3:]
            free = free[:, None]
        # Σ_c |pred_c − new_c|, c = v_x, v_y, v_z in turn
        err = np.abs((free[..., 0] + drive[..., 0]) - new_v[..., 0])
        err = err + np.abs((free[..., 1] + drive[..., 1]) - new_v[..., 1])
        err = err + np.abs((free[..., 2] + drive[..., 2]) - new_v[..., 2])
        if src.uniform:
            err = err.T
        whole = np.isfinite(prev.sum(axis=1))  # (StepMap.spread_nan)
        if not whole.all():
            err = np.where(whole[:, None], err, np.nan)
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
    if predictor.jit is not None:  # the lookups in the kernel too (kernels.replay)
        got = _direct(
            predictor, state, t_state, None, history, fallback, follows, [lag], hold, steps
        )
        if got is not None:
            return got
    dt = predictor.dt
    n = state.shape[0]
    known = np.isfinite(t_state)
    t0 = np.where(known, t_state, 0.0)
    q = np.arange(steps) * dt
    use = np.ones((n, 1), dtype=bool)
    held = None
    if isinstance(follows, FollowLog) and not _all_follow(follows, t0):
        own = follows.at(t0[:, None] + q)
        held = _held(own, hold)
        use = own
    elif not isinstance(follows, FollowLog):
        use = np.asarray(follows, dtype=bool)[:, None] & use
    path = np.empty((n, steps + 1, 6))
    x = np.where(known[:, None], state, np.nan)  # (n, 6)
    path[:, 0] = x
    if not steps:
        return path
    # vehicles with the same sample time and lag read the same history rows
    g_t0, g_lag, ginv = _groups(t0, lag)
    if g_lag is not None:
        g_t0 = g_t0 - g_lag * dt
    kq, kn = _index(history.times, g_t0[:, None] + q)
    src = _Sources(kq, kn, ginv, np.broadcast_to(use, (n, steps)))
    buf = _scratch(predictor)
    win = _Window(history, fallback, [src], buf)
    sm = predictor.map
    cs = _turns(predictor, hold) if held is not None else None
    if predictor.jit is not None:  # the same operations, one pass (kernels.replay)
        _run_jit(
            predictor, x, win, [src], np.full((1, n), steps, dtype=np.intp), held, hold, cs,
            np.empty((1, n, 6)), path,
        )  # fmt: skip
        return path
    table = win.drive(sm)  # each history row's (and the fallback's) drive, r Γ₁
    nxt = np.empty((n, 6))
    tmp = np.empty((n, 6))
    for k in range(steps):
        sm.advance(x, nxt, tmp)
        d = _take(table, src.src, k, src.uniform)
        if held is not None and held[:, k].any():
            ref = _take(win.refs, src.src, k, src.uniform)
            dh = sm.drive(sm.hold_delta(x, ref, hold[:, 0], cs, predictor.climb_rate))
            nxt += d
            nxt = np.where(held[:, k, None], nxt + dh, nxt)
        else:
            nxt += d
        sm.spread_nan(nxt)
        path[:, k + 1] = nxt
        x, nxt = nxt, x
    return path


def read_ahead(
    tracks, path: np.ndarray, dt: float, who: np.ndarray, at: np.ndarray, jit=None
) -> np.ndarray:
    """States (E, 6) of vehicles ``who`` at times ``at``: the received samples where
    ``at`` lies within them (:meth:`gcs.core.tracks.TrackStore.read`), the predicted
    ``path`` (:func:`predict_path` from each vehicle's newest sample) past the newest
    one, instead of extrapolating at constant velocity.

    Why: the formation service reads neighbour j at t − τ_ij(t), later than j's newest
    sample whenever the downlink delay exceeds τ_ij (10× the paper's delays put 0.7 s
    on the downlink, τ_ij stays the mission's). A constant-velocity extrapolation over
    0.7 s misses metres in a turn; the service knows every reference j was sent, so j's
    own model predicts it as exactly as the service predicts each vehicle's own state.
    Between two path points the read is cubic Hermite, as between samples. ``jit``:
    :mod:`gcs.core.kernels.replay` (a :class:`Predictor`'s ``jit``) for the compiled
    reads (of the samples and past the newest ones), the same values; None: numpy.
    """
    if jit is not None:  # the same values, one pass (kernels.replay.reads_ahead)
        out = np.empty((who.shape[0], 6))
        jit.reads_ahead(
            tracks.times, tracks.states, tracks.count, tracks.unordered, tracks.TAIL,
            np.ascontiguousarray(path), float(dt), who, np.asarray(at, dtype=float), out,
        )  # fmt: skip
        return out
    t_n = tracks.latest_time[who]
    past = np.isfinite(t_n) & (at > t_n)
    if not past.any() and jit is None:
        return tracks.read(who, at)[0]
    out = np.empty((who.shape[0], 6))
    within = ~past
    if jit is not None:  # the same values, one pass (kernels.replay.track_reads)
        rows = np.flatnonzero(within)
        if rows.size:
            jit.track_reads(
                tracks.times, tracks.states, tracks.count, tracks.unordered, tracks.TAIL,
                who, np.asarray(at, dtype=float), rows, out,
            )  # fmt: skip
        if rows.size == who.shape[0]:
            return out
    elif within.any():  # the reads are row by row: the rows past the newest sample need none
        out[within] = tracks.read(who[within], at[within])[0]
    w = who[past]
    rel = (at[past] - t_n[past]) / dt
    if jit is not None:  # the same operations, one pass (kernels.replay.path_reads)
        jit.path_reads(np.ascontiguousarray(path), float(dt), w, rel, out, np.flatnonzero(past))
        return out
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


# -- the fused replays ------------------------------------------------------------------
# What the functions above and below compute, restated so that one tick's replays (the
# prediction and every lag start) run as one loop over stacked rows, and every lookup of
# the history is made once per distinct (sample time, lag) instead of once per vehicle:
#
# * a query time depends on the vehicle only through its sample time and its lag, so
#   vehicles sharing both (a whole fleet, usually) share its history index;
# * each step is :class:`StepMap`'s element-wise products and sums, the drive r Γ₁ of
#   every row of the history window (the rows any query reads, and the fallback) computed
#   once and gathered; a HOLD step adds the drive of what the HOLD flies minus the
#   references (:meth:`StepMap.hold_delta`).
#
# The replays, element-wise: with numba (Predictor.jit) one compiled pass over replays,
# vehicles and steps does the same IEEE operations in the same order
# (gcs.core.kernels.replay), so both backends give the same bits
# (tests/test_replay_fused.py). The previous formulation (x @ Φ₁ and r @ Γ₁ through BLAS
# gemm, whose fused multiply-adds compiled code cannot reproduce) gave results that differ
# from these in the last bits (docs/benchmarks.md, "The tick's prediction compiled").


class _Scratch:
    """Work arrays kept between calls, one set per :class:`Predictor`: the replays' stacks
    and history windows reuse memory instead of having fresh pages mapped (and faulted
    in) for every call, which cost as much as the arithmetic at n = 1000. Not for
    concurrent calls on one predictor from several threads."""

    def __init__(self) -> None:
        self._a: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple, dtype=float) -> np.ndarray:
        size = math.prod(shape)
        a = self._a.get(name)
        if a is None or a.size < size or a.dtype != dtype:
            a = self._a[name] = np.empty(size, dtype)
        return a[:size].reshape(shape)


def _scratch(predictor) -> _Scratch:
    got = getattr(predictor, "_scratch", None)
    if got is None:
        got = predictor._scratch = _Scratch()
    return got


SMALL_UNIQUE = 16
"""Up to this many values :func:`_unique` sorts them in Python: np.unique costs 15 µs a
call whatever the size, and the groups of sample times and lags (:func:`_groups`) called
it ~10 times a tick, a large part of a formation agent's replays (3 rows at Δt 0.01 s)."""


def _unique_times(t0: np.ndarray):
    """(distinct values (G,), inverse (n,)) of sample times, as ``np.unique(t0,
    return_inverse=True)``: one group when all are equal."""
    if t0.size and (t0 == t0[0]).all():
        return t0[:1], np.zeros(t0.shape[0], dtype=np.intp)
    return _unique(t0)


def _unique(a: np.ndarray):
    """``np.unique(a, return_inverse=True)`` of a 1-D array (the inverse 1-D), sorted in
    Python for up to :data:`SMALL_UNIQUE` finite floats or integers."""
    if a.ndim == 1 and a.shape[0] <= SMALL_UNIQUE and a.dtype.kind in "fiu":
        vals = a.tolist()
        if a.dtype.kind != "f" or all(map(math.isfinite, vals)):
            u = sorted(set(vals))
            pos = {v: k for k, v in enumerate(u)}
            return np.array(u, dtype=a.dtype), np.array([pos[v] for v in vals], dtype=np.intp)
    u, inv = np.unique(a, return_inverse=True)
    return u, inv.reshape(-1)


def _groups(t0: np.ndarray, lag: np.ndarray | None, base=None):
    """Vehicles grouped by (sample time, lag): (t0 (G,), lag (G,) or None, inverse (n,));
    ``base``: :func:`_unique_times` of t0, if known."""
    ut, inv = _unique_times(t0) if base is None else base
    if lag is None:
        return ut, None, inv
    lag = np.asarray(lag)
    if lag.dtype.kind not in "iu":  # not whole steps: one group per vehicle
        return t0, lag, np.arange(t0.shape[0])
    if lag.size and (lag == lag[0]).all():  # one lag: the groups of the times
        return ut, (lag[:1] if ut.shape[0] == 1 else np.full(ut.shape, lag[0])), inv
    lo = int(lag.min(initial=0))
    span = int(lag.max(initial=0)) - lo + 1
    key = inv * span + (lag - lo)
    uk, ginv = _unique(key)
    return ut[uk // span], (uk % span + lo).astype(lag.dtype), ginv


def _all_follow(log: FollowLog, t0: np.ndarray) -> bool:
    """Whether :meth:`FollowLog.at` is True for every vehicle at every t0 + q·Δt (q ≥ 0):
    all follow now, and switched in by t0 (t + ε ≥ on then holds for every later t)."""
    on, off = log.on, log.off
    return bool(((on > off) & (on < np.inf) & (t0 + 1e-9 >= on)).all())


def _index(times: np.ndarray, tq: np.ndarray):
    """:meth:`RefsHistory.at`'s lookup: (row, known) of the history for query times tq."""
    k = np.searchsorted(times, tq + 1e-9, side="right") - 1
    kk = np.maximum(k, 0)
    known = (k >= 0) & np.isfinite(times[kk])
    return kk, known


class _Sources:
    """Which history row (or the fallback) each vehicle's step q of one replay reads.

    ``uniform``: one source per step for every vehicle, ``src`` (Q,); else ``src`` (n, Q).
    Sources index a table of W + 1 rows per vehicle: the history window, then the
    fallback (row W).
    """

    def __init__(self, kq, known, ginv, use) -> None:
        self.kq, self.known, self.ginv, self.use = kq, known, ginv, use
        self.uniform = False
        self.src = np.zeros(0, dtype=np.intp)

    def resolve(self, lo: int, fb: int) -> None:
        """Sources as rows of the window starting at history row ``lo``, the fallback at
        row ``fb``."""
        kq, known, use = self.kq, self.known, self.use
        if kq.shape[0] == 1 and (use is None or use.all()):
            self.uniform = True
            self.src = np.where(known[0], kq[0] - lo, fb)
        else:
            self.uniform = False
            ok = known[self.ginv]
            if use is not None:
                ok = ok & use  # (n, Q) or (n, 1)
            self.src = np.where(ok, kq[self.ginv] - lo, fb)


class _Window:
    """The history rows the queries read (``lo`` .. ``lo + W − 1``: ``hist``, a view) and
    the fallback (``fb``, row W of the sources); :attr:`refs` both as one table
    (W + 1, n, 3), :meth:`drive` its r Γ₁ (the numpy path's; the kernels read ``hist``
    and ``fb`` as they are)."""

    def __init__(self, history, fallback, sources, scratch=None) -> None:
        self._buf = scratch if scratch is not None else _Scratch()
        ks = [s.kq[s.known] for s in sources]
        ks = np.concatenate(ks) if ks else np.zeros(0, dtype=np.intp)
        n = fallback.shape[0]
        if ks.size:
            lo, hi = int(ks.min()), int(ks.max())
            win = history.refs[lo : hi + 1]
        else:
            lo = 0
            win = np.zeros((0, n, 3))
        self.lo = lo
        self.fb = win.shape[0]
        for s in sources:
            s.resolve(lo, self.fb)
        self.hist = win if win.flags.c_contiguous else np.ascontiguousarray(win)
        self.fallback = np.ascontiguousarray(fallback, dtype=float)
        self._refs = None

    @property
    def refs(self) -> np.ndarray:
        """(W + 1, n, 3): the window's references, then the fallback."""
        if self._refs is None:
            win = self.hist
            refs = self._buf.get("win_refs", (win.shape[0] + 1, *self.fallback.shape))
            refs[:-1] = win
            refs[-1] = self.fallback
            self._refs = refs
        return self._refs

    def drive(self, sm: StepMap) -> np.ndarray:
        """(W + 1, n, 6) r Γ₁ of :attr:`refs`."""
        refs = self.refs
        return sm.drive(refs, self._buf.get("win_drive", (*refs.shape[:2], 6)))


def _take(table: np.ndarray, src: np.ndarray, k: int, uniform: bool) -> np.ndarray:
    """Rows (n, c) of ``table`` (W + 1, n, c) that step k reads."""
    if uniform:
        return table[src[k]]
    s = src[:, k]
    return table[s, np.arange(table.shape[1])]


def _turns(predictor, hold) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin (n,) of each vehicle's HOLD turn over one step."""
    w = np.nan_to_num(hold[:, 1]) * predictor.dt
    return np.cos(w), np.sin(w)


def _run_jit(predictor, x0, win, srcs, m, held, hold, cs, out, path) -> None:
    """:func:`gcs.core.kernels.replay.replay_rows` of replays whose sources are ``srcs``
    (J; None: no step), ``m`` (J, n) steps each, into ``out`` (J, n, 6) (and ``path``)."""
    n = x0.shape[0]
    J = len(srcs)
    q = max([s.src.shape[-1] for s in srcs if s is not None], default=0)
    kind = np.full(J, -1, dtype=np.intp)
    src_u = np.zeros((J, max(q, 1)), dtype=np.intp)
    per = [s for s in srcs if s is not None and not s.uniform]
    src_n = np.zeros((max(len(per), 1), n if per else 1, max(q, 1)), dtype=np.intp)
    k = 0
    for j, s in enumerate(srcs):
        if s is None:
            continue
        if s.uniform:
            src_u[j, : s.src.shape[0]] = s.src
        else:
            src_n[k, :, : s.src.shape[1]] = s.src
            kind[j] = k
            k += 1
    sm = predictor.map
    if held is None:
        held_a, cos_t, sin_t, hold_z = _NO_HOLD, _NONE, _NONE, _NONE
    else:
        held_a = np.ascontiguousarray(held)
        cos_t, sin_t = cs
        hold_z = np.ascontiguousarray(hold[:, 0], dtype=float)
    predictor.jit.replay_rows(
        np.ascontiguousarray(x0, dtype=float), win.hist, win.fallback, sm.A, sm.B, sm.G,
        src_u, src_n, kind, m, held_a, cos_t, sin_t, hold_z, predictor.climb_rate, out, path,
    )  # fmt: skip


_NO_HOLD = np.zeros((0, 0), dtype=bool)
_NONE = np.zeros(0)
_NO_PATH = np.zeros((0, 1, 6))


def _replay_stack(predictor, x0, win, srcs, steps, m_ok, held, hold, cs, res, buf) -> None:
    """The replays of :func:`replay_many` with numpy: one loop over the stacked rows of the
    replays still running (longest first; each vehicle stops at its own step count
    ``m_ok`` (J, n)), each replay's end state into ``res`` (J, n, 6)."""
    J, n = m_ok.shape
    sm = predictor.map
    table = win.drive(sm)
    order = np.argsort(-steps, kind="stable")
    st_sorted = steps[order]
    m_sorted = m_ok[order]
    ss = [srcs[j] for j in order]
    # replays in which some vehicle stops before the last step (the others run on)
    ragged = (m_sorted != st_sorted[:, None]).any(axis=1)
    su = None
    live = [s for s in ss if s is not None]
    if all(s.uniform for s in live):
        su = np.zeros((J, int(st_sorted[0]) if J else 0), dtype=np.intp)
        for jj, s in enumerate(ss):
            if s is not None:
                su[jj, : s.src.shape[0]] = s.src
    cur = buf.get("stack_a", (J, n, 6))
    cur[:] = x0
    nxt = buf.get("stack_b", (J, n, 6))
    tmp = buf.get("stack_t", (J, n, 6))
    a_prev = J
    for k in range(int(st_sorted[0]) if J else 0):
        a = int((st_sorted > k).sum())
        for jj in range(a, a_prev):  # replays done after step k − 1
            res[order[jj]] = cur[jj]
        a_prev = a
        sm.advance(cur[:a], nxt[:a], tmp[:a])
        dh = None
        if held is not None and held[:, k].any():
            ref = np.stack([_take(win.refs, s.src, k, s.uniform) for s in ss[:a]])
            dh = sm.drive(sm.hold_delta(cur[:a], ref, hold[:, 0], cs, predictor.climb_rate))
        if su is not None:  # every replay reads one row per step: one gather
            nxt[:a] += table[su[:a, k]]
        else:
            for jj in range(a):
                s = ss[jj]
                nxt[jj] += _take(table, s.src, k, s.uniform)
        if dh is not None:
            nxt[:a] = np.where(held[:, k, None], nxt[:a] + dh, nxt[:a])
        sm.spread_nan(nxt[:a])
        if ragged[:a].any():
            live = k < m_sorted[:a]
            nxt[:a] = np.where(live[..., None], nxt[:a], cur[:a])
        cur, nxt = nxt, cur
    for jj in range(a_prev):
        res[order[jj]] = cur[jj]


def _one_lag(lag) -> bool:
    """Whether a replay's lags (n,) are one whole number of steps for every vehicle."""
    if lag is None:
        return False
    lag = np.asarray(lag)
    return bool(lag.dtype.kind in "iu" and lag.size and (lag == lag[0]).all())


def _one_lag_lookups(history, base, lags, steps, qdt, dt: float) -> dict:
    """The history lookups (row, known) (G, steps[j]) of :func:`replay_many`'s replays j
    whose lag is one value L_j for every vehicle (the lag starts), when there are several:
    their query times t_g + q·Δt − L_j·Δt and lookups as one array, each replay's a view
    of it. The same operations as one replay at a time (:func:`_groups` of one lag are
    the groups of the times): the same values. {j: (row, known)}; empty when fewer than
    two replays have one lag."""
    js = [j for j in range(len(lags)) if steps[j] and _one_lag(lags[j])]
    if len(js) < 2:
        return {}
    ut = base[0]
    q = int(max(steps[j] for j in js))
    g_lag = np.array([np.asarray(lags[j]).reshape(-1)[0] for j in js])
    tq = (ut[None, :, None] + qdt[None, None, :q]) - (g_lag * dt)[:, None, None]
    kq, known = _index(history.times, tq)
    return {j: (kq[k, :, : int(steps[j])], known[k, :, : int(steps[j])]) for k, j in enumerate(js)}


_NO_HOLD2 = np.zeros((0, 2))
_NO_OUT = np.zeros((0, 0, 6))


def _lag_table(lags, J: int, n: int, buf) -> np.ndarray | None:
    """(J, n) whole-step lags of the replays (0 for None: the same query times), or None
    when one is not whole steps per vehicle (the general path's groups then)."""
    out = buf.get("lags", (J, n), np.intp)
    for j, lg in enumerate(lags):
        if lg is None:
            out[j] = 0
            continue
        a = np.asarray(lg)
        if a.dtype.kind not in "iu" or a.shape != (n,):
            return None
        out[j] = a
    return out


def _direct(predictor, state, t_state, targets, history, fallback, follows, lags, hold, steps=-1):
    """:func:`replay_many` (``targets``; ``steps`` < 0) or :func:`predict_path` (``steps``
    ≥ 0; ``lags`` [its lag]) by one kernel that also makes the history lookups and follow
    masks (:func:`gcs.core.kernels.replay.replays_direct`): the same operations as the
    kernels after the numpy lookups, the same values. None when it does not apply (lags
    not whole steps, a history whose times are not sorted): the caller's path then."""
    n = state.shape[0]
    J = 1 if steps >= 0 else len(targets)
    buf = _scratch(predictor)
    lags = [None] * J if lags is None else lags
    if len(lags) != J:
        return None
    lag_a = _lag_table(lags, J, n, buf)
    if lag_a is None:
        return None
    if isinstance(follows, FollowLog):
        mode, on, off = 1, follows.on, follows.off
        fol = buf.get("fol_all", (n,), bool)
        fol[:] = True
    else:
        mode, on, off = 0, _NONE, _NONE
        fol = np.ascontiguousarray(np.broadcast_to(np.asarray(follows, dtype=bool), (n,)))
    if steps >= 0:
        tg = np.zeros(1)  # (one replay: its step count is ``steps``)
        out = _NO_OUT
        path = np.empty((n, steps + 1, 6))
        q = steps
    else:
        tg = np.asarray(targets, dtype=float).reshape(-1)
        out = np.empty((J, n, 6))
        path = _NO_PATH
        q = predictor.max_steps
    hz = _NO_HOLD2 if hold is None else np.ascontiguousarray(hold, dtype=float)
    rows = buf.get("rows", (J, max(q, 1)), np.intp)
    sm = predictor.map
    args = (
        np.ascontiguousarray(state, dtype=float), np.ascontiguousarray(t_state, dtype=float),
        tg, lag_a, history.times, history.refs, np.ascontiguousarray(fallback, dtype=float),
        np.ascontiguousarray(on, dtype=float), np.ascontiguousarray(off, dtype=float), mode,
        fol, hz,
    )  # fmt: skip
    tail = (
        bool(predictor.climb_rate), sm.A, sm.B, sm.G, float(predictor.dt),
        int(predictor.max_steps), int(steps), out, path, rows,
    )  # fmt: skip
    got = predictor.jit.replays_direct(*args, _NONE, _NONE, *tail)
    if got == 1:  # a HOLD step: its turn's cos and sin (numpy's, as the general path)
        got = predictor.jit.replays_direct(*args, *_turns(predictor, hz), *tail)
    if got != 0:
        return None
    return path if steps >= 0 else out


def replay_many(
    predictor: Predictor,
    state: np.ndarray,
    t_state: np.ndarray,
    targets,
    history: RefsHistory,
    fallback: np.ndarray,
    follows: np.ndarray | FollowLog,
    lags=None,
    hold: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`replay` to several targets at once (J, n, 6): row j is
    ``replay(..., targets[j], ..., lags[j], hold)`` (``lags``: a sequence of J (n,) lag
    arrays or None entries, or None), to the last bit, in one loop over the stacked
    replays (see the comment above)."""
    if predictor.jit is not None:  # the lookups in the kernel too (kernels.replay)
        got = _direct(predictor, state, t_state, targets, history, fallback, follows, lags, hold)
        if got is not None:
            return got
    dt = predictor.dt
    n = state.shape[0]
    J = len(targets)
    log = follows if isinstance(follows, FollowLog) else None
    fol = np.ones(n, dtype=bool) if log is not None else np.asarray(follows, dtype=bool)
    lags = [None] * J if lags is None else list(lags)
    x0 = np.array(state, dtype=float)
    m = np.rint((np.asarray(targets, dtype=float)[:, None] - t_state) / dt)  # (J, n)
    m = np.where(np.isfinite(m), m, 0).astype(np.intp)
    ok = (m >= 0) & (m <= predictor.max_steps)
    m_ok = np.where(ok, m, 0)
    steps = m_ok.max(axis=1, initial=0) if n else np.zeros(J, dtype=np.intp)
    res = np.empty((J, n, 6))
    q_max = int(steps.max(initial=0))
    if not q_max or predictor.jit is None:
        res[:] = x0
    if q_max:
        t0 = np.where(np.isfinite(t_state), t_state, 0.0)
        qdt = np.arange(q_max) * dt
        own = held = cs = None
        if log is not None and not _all_follow(log, t0):  # own steps, not lag-shifted
            own = log.at(t0[:, None] + qdt)
            held = _held(own, hold)
            if held is not None:
                cs = _turns(predictor, hold)
        fol_all = bool(fol.all())
        use_all = fol[:, None] if own is None else fol[:, None] & own  # (n, Q) or (n, 1)
        base = _unique_times(t0)
        srcs: list[_Sources | None] = [None] * J
        shared = _one_lag_lookups(history, base, lags, steps, qdt, dt)
        for j in range(J):
            sj = int(steps[j])
            if not sj:
                continue
            if j in shared:
                kq, known = shared[j]
                ginv = base[1]
            else:
                g_t0, g_lag, ginv = _groups(t0, lags[j], base)
                tq = g_t0[:, None] + qdt[:sj]
                if g_lag is not None:
                    tq = tq - (g_lag * dt)[:, None]
                kq, known = _index(history.times, tq)
            use = (
                None if fol_all and own is None else use_all[:, :sj] if own is not None else use_all
            )
            srcs[j] = _Sources(kq, known, ginv, use)
        live_srcs = [s for s in srcs if s is not None]
        buf = _scratch(predictor)
        win = _Window(history, fallback, live_srcs, buf)
        if predictor.jit is not None:  # the same operations, one pass (kernels.replay)
            # (vehicles that do not follow need no steps: they are set below)
            _run_jit(
                predictor, x0, win, srcs, np.where(fol, m_ok, 0), held, hold, cs, res,
                _NO_PATH,
            )  # fmt: skip
        else:
            _replay_stack(predictor, x0, win, srcs, steps, m_ok, held, hold, cs, res, buf)
    # a vehicle that ignores our setpoints keeps its velocity; so does one whose horizon
    # is out of range
    bad_all = ~ok | ~fol  # (J, n); tested once: usually nothing is
    if not bad_all.any():
        return res
    for j, tt in enumerate(targets):
        bad = bad_all[j]
        if bad.any():
            out = res[j]
            out[bad] = state[bad]
            out[bad, :3] += (
                np.where(np.isfinite(t_state[bad]), tt - t_state[bad], 0.0)[:, None]
                * state[bad, 3:]
            )
    return res
