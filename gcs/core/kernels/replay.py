"""The tick's prediction compiled with numba: the replays of :mod:`gcs.core.predict`.

Kernels, each one pass over vehicles and steps with the state in registers, of what
the numpy code in :mod:`gcs.core.predict` ("the replays, element-wise") computes with
whole-array calls per step:

* :func:`replay_rows`: :func:`gcs.core.predict.replay_many` and
  :func:`gcs.core.predict.predict_path` (every replay of a tick, each vehicle stopping at
  its own step count; the HOLD steps of vehicles that left OFFBOARD);
* :func:`lag_scores`: :meth:`gcs.core.predict.LagEstimator.update`'s error per candidate
  lag and the score update;
* :func:`replays_direct` and :func:`lag_direct`: the same with the history lookups and
  follow masks that numpy glue computed for the two (what the functions above take as
  sources) made in the kernel; the tick's path (:func:`gcs.core.predict.replay_many`,
  :func:`gcs.core.predict.predict_path`, :meth:`~gcs.core.predict.LagEstimator.update`
  with numba), the two above where these refuse (a history not sorted) and in the tests
  (``tests/test_replay_direct.py``).

And the reads and masks around them in a service tick: :func:`track_reads`,
:func:`path_reads` and both in one pass (:func:`reads_ahead`,
:func:`gcs.core.predict.read_ahead`); :func:`lag_fresh`, :func:`lag_followed`,
:func:`hold_prep` and :func:`follow_changed` (:class:`gcs.service.tick.ControlTick`'s
lag observation, HOLD inputs and follow sync; ``tests/test_step_glue.py``).

The same IEEE operations in the same order as the numpy code (only ×, +, −, ÷ and abs; the
cos and sin of a loiter's turn are evaluated by numpy and passed in; no fused multiply-add:
numba does not contract without ``fastmath``), so the results are equal to the bit
(``tests/test_replay_fused.py``). One step of the Eq. 5 model per state component c is
``(x_c·A_c + x_{b(c)}·B_c) + r_{j(c)}·G_c`` with b = (3, 4, 5, 3, 4, 2) and
j = (0, 1, 2, 0, 1, 2): the nonzeros of Φ₁ and Γ₁ (:class:`gcs.core.predict.StepMap`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_BIG = 1.7976931348623157e308
"""The largest float (np.nan_to_num's image of +inf)."""


@numba.njit(**_JIT)
def _hold_drive(x2, x3, x4, r0, r1, r2, c_, s_, g3, want):
    """A vehicle's own HOLD within a replay step: what it flies (its velocity (x3, x4)
    turned by (c_, s_), the altitude ``want``) minus the reference r, as the drive the
    step adds (times G); the altitude's part as np.nan_to_num makes it."""
    d0 = (x3 + ((c_ * x3 - s_ * x4) - x3) / g3) - r0
    d1 = (x4 + ((s_ * x3 + c_ * x4) - x4) / g3) - r1
    d2 = want - r2
    if math.isnan(d2):  # np.nan_to_num
        d2 = 0.0
    elif d2 == math.inf:
        d2 = _BIG
    elif d2 == -math.inf:
        d2 = -_BIG
    return d0, d1, d2


@numba.njit(**_JIT)
def replay_rows(
    x0, hist, fb, A, B, G, src_u, src_n, kind, m, held, cos_t, sin_t, hold_z, climb, out, path
):
    """Replays j = 0..J−1 of the fleet from ``x0`` (n, 6): out[j, i] is vehicle i after
    m[j, i] steps. Step k of replay j reads the references of row s = src_u[j, k] when
    kind[j] < 0, else src_n[kind[j], i, k]: ``hist[s, i]`` ((W, n, 3), the history
    window) for s < W, the fallback ``fb[i]`` (n, 3) for s = W. ``A``, ``B``, ``G``
    (1 or n, 6): the step's coefficients.
    ``held`` (n, Qh) bool (Qh = 0: none): vehicle i flew its own HOLD in its step k
    (velocity turned by (cos_t, sin_t)[i] (n,), altitude ``hold_z`` (n,), an offset from z
    when ``climb``). ``path`` (n, Q + 1, 6) or empty: every state of replay 0 on the way.
    """
    n = x0.shape[0]
    J = m.shape[0]
    w = hist.shape[0]
    shared = A.shape[0] == 1
    qh = held.shape[1]
    keep = path.shape[0] > 0
    for j in range(J):
        kj = kind[j]
        for i in range(n):
            v = 0 if shared else i
            a0, a1, a2, a3, a4, a5 = A[v, 0], A[v, 1], A[v, 2], A[v, 3], A[v, 4], A[v, 5]
            b0, b1, b2, b3, b4, b5 = B[v, 0], B[v, 1], B[v, 2], B[v, 3], B[v, 4], B[v, 5]
            g0, g1, g2, g3, g4, g5 = G[v, 0], G[v, 1], G[v, 2], G[v, 3], G[v, 4], G[v, 5]
            x0_, x1, x2, x3, x4, x5 = x0[i, 0], x0[i, 1], x0[i, 2], x0[i, 3], x0[i, 4], x0[i, 5]
            if keep and j == 0:
                path[i, 0, 0], path[i, 0, 1], path[i, 0, 2] = x0_, x1, x2
                path[i, 0, 3], path[i, 0, 4], path[i, 0, 5] = x3, x4, x5
            for k in range(m[j, i]):
                s = src_u[j, k] if kj < 0 else src_n[kj, i, k]
                if s < w:
                    r0, r1, r2 = hist[s, i, 0], hist[s, i, 1], hist[s, i, 2]
                else:
                    r0, r1, r2 = fb[i, 0], fb[i, 1], fb[i, 2]
                n0 = (x0_ * a0 + x3 * b0) + r0 * g0
                n1 = (x1 * a1 + x4 * b1) + r1 * g1
                n2 = (x2 * a2 + x5 * b2) + r2 * g2
                n3 = (x3 * a3 + x3 * b3) + r0 * g3
                n4 = (x4 * a4 + x4 * b4) + r1 * g4
                n5 = (x5 * a5 + x2 * b5) + r2 * g5
                if k < qh and held[i, k]:  # its own HOLD: what it flies minus r, driven
                    want = hold_z[i] - x2 if climb else hold_z[i]
                    d0, d1, d2 = _hold_drive(x2, x3, x4, r0, r1, r2, cos_t[i], sin_t[i], g3, want)
                    n0 = n0 + d0 * g0
                    n1 = n1 + d1 * g1
                    n2 = n2 + d2 * g2
                    n3 = n3 + d0 * g3
                    n4 = n4 + d1 * g4
                    n5 = n5 + d2 * g5
                if not math.isfinite(n0 + n1 + n2 + n3 + n4 + n5):  # StepMap.spread_nan
                    n0 = n1 = n2 = n3 = n4 = n5 = math.nan
                x0_, x1, x2, x3, x4, x5 = n0, n1, n2, n3, n4, n5
                if keep and j == 0:
                    path[i, k + 1, 0], path[i, k + 1, 1], path[i, k + 1, 2] = x0_, x1, x2
                    path[i, k + 1, 3], path[i, k + 1, 4], path[i, k + 1, 5] = x3, x4, x5
            out[j, i, 0], out[j, i, 1], out[j, i, 2] = x0_, x1, x2
            out[j, i, 3], out[j, i, 4], out[j, i, 5] = x3, x4, x5


@numba.njit(**_JIT)
def lag_scores(prev, new, hist, fb, A, B, G, src_u, src_n, uniform, memory, mask, score):
    """:meth:`gcs.core.predict.LagEstimator.update`'s score, in place: for every vehicle
    in ``mask`` (n,) and candidate lag l, the step prev (n, 6) → new (n, 6) predicted
    under the references of row s = src_u[l] (``uniform``) or src_n[i, l] (as
    :func:`replay_rows`: ``hist`` (W, n, 3), then the fallback ``fb`` (n, 3)),
    its velocity error Σ_c |pred_c − new_c| (c = 3, 4, 5 in turn) folded into score (n, L)
    as m·score + (1 − m)·err."""
    n = prev.shape[0]
    L = score.shape[1]
    w = hist.shape[0]
    shared = A.shape[0] == 1
    keep = 1.0 - memory
    for i in range(n):
        if not mask[i]:
            continue
        v = 0 if shared else i
        whole = math.isfinite(
            prev[i, 0] + prev[i, 1] + prev[i, 2] + prev[i, 3] + prev[i, 4] + prev[i, 5]
        )
        f3 = prev[i, 3] * A[v, 3] + prev[i, 3] * B[v, 3]
        f4 = prev[i, 4] * A[v, 4] + prev[i, 4] * B[v, 4]
        f5 = prev[i, 5] * A[v, 5] + prev[i, 2] * B[v, 5]
        for ll in range(L):
            s = src_u[ll] if uniform else src_n[i, ll]
            if s < w:
                r0, r1, r2 = hist[s, i, 0], hist[s, i, 1], hist[s, i, 2]
            else:
                r0, r1, r2 = fb[i, 0], fb[i, 1], fb[i, 2]
            err = abs((f3 + r0 * G[v, 3]) - new[i, 3])
            err = err + abs((f4 + r1 * G[v, 4]) - new[i, 4])
            err = err + abs((f5 + r2 * G[v, 5]) - new[i, 5])
            if not whole:  # StepMap.spread_nan
                err = math.nan
            score[i, ll] = memory * score[i, ll] + keep * err


_IMIN = -9223372036854775808
"""What numpy's float → intp cast gives for NaN and out-of-range values (x86)."""


@numba.njit(**_JIT)
def path_reads(path, dt, w, rel, out, rows):
    """:func:`gcs.core.predict.read_ahead` past the newest samples: out[rows[r]] (6,) is
    vehicle w[r]'s predicted ``path`` (n, Q + 1, 6) read at ``rel[r]`` steps past its
    first point, cubic Hermite between two points, at constant velocity past the last."""
    for r in range(w.shape[0]):
        _path_read(path, dt, w[r], rel[r], out, rows[r])


@numba.njit(**_JIT)
def _path_read(path, dt, v, x, out, o):
    """One row of :func:`path_reads`: vehicle v at ``x`` steps, into out[o]."""
    steps = path.shape[1] - 1
    hi = max(steps - 1, 0)
    f = math.floor(x)
    q = int(f) if -9.223372036854775808e18 <= f < 9.223372036854775808e18 else _IMIN
    q0 = min(max(q, 0), hi)
    th = x - q0
    beyond = th > 1.0
    th_c = th if th < 1.0 or math.isnan(th) else 1.0
    th2 = th_c * th_c
    h01 = th2 * (3.0 - 2.0 * th_c)
    h11 = th2 * (th_c - 1.0) * dt
    h10 = h11 + (th_c - th2) * dt
    for c in range(3):
        ap = path[v, q0, c]
        av = path[v, q0, c + 3]
        if steps == 0:
            bp = ap + dt * av
            bv = av
        else:
            bp = path[v, q0 + 1, c]
            bv = path[v, q0 + 1, c + 3]
        pos = ((ap + h01 * (bp - ap)) + h10 * av) + h11 * bv
        vel = av + th_c * (bv - av)
        if beyond:
            pos = pos + (th - 1.0) * dt * vel
        out[o, c] = pos
        out[o, c + 3] = vel


@numba.njit(**_JIT)
def track_reads(times, states, count, unordered, tail, who, at, rows, out):
    """:meth:`gcs.core.tracks.TrackStore.read` of the rows ``rows`` of (``who``, ``at``)
    (E,), into out[rows[r]] (6,): ``times`` (n, depth), ``states`` (n, depth, 6),
    ``count`` (n,) and ``unordered`` the store's, ``tail`` its ``TAIL``. As
    :meth:`TrackStore._read_any` (its extrapolation past the newest sample is
    :meth:`TrackStore._read_past_newest`'s, the same bits): how many stored times are
    ≤ ``at`` (the newest ``tail`` compared first when the row is sorted), then cubic
    Hermite between the bracketing samples, straight-line flight before the oldest and
    past the newest; NaN for a vehicle without samples. The same operations in the same
    order as numpy's (the neighbour reads of the tick at n = 1000: 1667 rows, 0.8 ms in
    numpy)."""
    for r in range(rows.shape[0]):
        o = rows[r]
        _track_read(times, states, count, unordered, tail, who[o], at[o], out, o)


@numba.njit(**_JIT)
def _track_read(times, states, count, unordered, tail, v, t, out, o):
    """One row of :func:`track_reads`: vehicle v at time t, into out[o]."""
    d = times.shape[1]
    k = 0
    if unordered or d <= tail or not t >= times[v, d - tail]:
        for c in range(d):
            k += t >= times[v, c]
    else:
        k = d - tail
        for c in range(d - tail, d):
            k += t >= times[v, c]
    i1 = min(k, d - 1)
    i0 = max(i1 - 1, 0)
    t0 = times[v, i0]
    t1 = times[v, i1]
    if count[v] == 0:
        for c in range(6):
            out[o, c] = math.nan
        return
    if not 0 < k < d or not math.isfinite(t0):
        # past the newest or before the oldest: straight from the newest / oldest
        for c in range(3):
            out[o, c] = states[v, i1, c] + (t - t1) * states[v, i1, c + 3]
            out[o, c + 3] = states[v, i1, c + 3]
        return
    h = t1 - t0
    th = (t - t0) / h
    th2 = th * th
    h01 = th2 * (3.0 - 2.0 * th)
    h11 = th2 * (th - 1.0) * h
    h10 = h11 + (th - th2) * h
    for c in range(3):
        ap = states[v, i0, c]
        av = states[v, i0, c + 3]
        bp = states[v, i1, c]
        bv = states[v, i1, c + 3]
        out[o, c] = ((ap + h01 * (bp - ap)) + h10 * av) + h11 * bv
        out[o, c + 3] = av + th * (bv - av)


@numba.njit(**_JIT)
def reads_ahead(times, states, count, unordered, tail, path, dt, who, at, out):
    """:func:`gcs.core.predict.read_ahead` in one pass: row r of (``who``, ``at``) (E,)
    reads vehicle who[r]'s predicted ``path`` (as :func:`path_reads`, at (at − t_n)/Δt
    steps) where ``at`` is past its newest sample time t_n (finite), else its samples
    (as :func:`track_reads`); the same operations, without the masks, index lists and
    gathers that split the rows between the two kernels."""
    d = times.shape[1]
    for r in range(who.shape[0]):
        v = who[r]
        tn = times[v, d - 1]
        t = at[r]
        if math.isfinite(tn) and t > tn:
            _path_read(path, dt, v, (t - tn) / dt, out, r)
        else:
            _track_read(times, states, count, unordered, tail, v, t, out, r)


# -- the replays with their history lookups ------------------------------------------------
# replay_rows and lag_scores read sources that numpy glue computed first (groups of sample
# times and lags, np.searchsorted of every query time, the window of history rows, the
# follow masks: ~30 numpy calls a tick at n = 1000, 0.3 ms, more than the kernels' own
# arithmetic). The kernels below compute each source where they read it, with the same
# operations: a query time's row is the count of history times ≤ it + 1e-9, less one
# (np.searchsorted side="right" of a sorted array), found once per distinct (sample time,
# lag) and walked forward along the steps; the follow mask is FollowLog.at's comparisons.
# They refuse (status 2) a history whose times are not sorted or hold a NaN, where
# np.searchsorted's result is its own; the caller then takes the general path.


@numba.njit(**_JIT)
def _sorted_times(times):
    """Whether ``times`` is non-decreasing and NaN-free (np.searchsorted's domain)."""
    for c in range(times.shape[0]):
        if math.isnan(times[c]):
            return False
        if c and times[c] < times[c - 1]:
            return False
    return True


@numba.njit(**_JIT)
def _count_le(times, v, lo):
    """How many of the sorted ``times`` are ≤ v, knowing at least ``lo`` are."""
    d = times.shape[0]
    hi = d
    if lo < d and times[lo] > v:
        return lo
    while lo < hi:  # invariant: times[:lo] ≤ v, times[hi:] > v
        mid = (lo + hi) // 2
        if times[mid] <= v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(**_JIT)
def _rows_of(times, t0, lf, dt, lag_first, q, rows):
    """rows[k] (k < q): the history row read by step k of a replay from sample time t0
    with lag lf·Δt already multiplied (``lf``), or −1 (no such row: the fallback), as
    :func:`gcs.core.predict._index` gives it for the query time (t0 + kΔt) − lf
    (``lag_first``: (t0 − lf) + kΔt, :func:`gcs.core.predict.predict_path`'s order)."""
    c = 0
    for k in range(q):
        tq = ((t0 - lf) + float(k) * dt) if lag_first else ((t0 + float(k) * dt) - lf)
        c = _count_le(times, tq + 1e-9, c)
        kk = max(c - 1, 0)
        rows[k] = kk if c - 1 >= 0 and math.isfinite(times[kk]) else -1


@numba.njit(**_JIT)
def replays_direct(
    x0, t_state, targets, lags, times, refs, fb, on, off, log_mode, fol, hold, cos_t, sin_t,
    climb, A, B, G, dt, max_steps, path_steps, out, path, rows,
):  # fmt: skip
    """:func:`gcs.core.predict.replay_many` (``path_steps`` < 0) or
    :func:`gcs.core.predict.predict_path` (``path_steps`` ≥ 0 steps into ``path`` (n,
    path_steps + 1, 6)) with the history lookups and follow masks computed here (see the
    comment above), the steps :func:`replay_rows`'s. ``x0`` (n, 6) and ``t_state`` (n,)
    the samples; ``targets`` (J,) s; ``lags`` (J, n) steps (0 for none: the same query
    times); ``times`` (d,), ``refs`` (d, n, 3) the history of references sent, ``fb``
    (n, 3) the fallback; ``log_mode`` 1: a FollowLog (``on``, ``off`` (n,)), 0: the mask
    ``fol`` (n,); ``hold`` (n, 2) or (0, 2) (none); ``cos_t``, ``sin_t`` (n,) the HOLD's
    turn per step, or empty if not computed; ``rows`` (J, max_steps + 1) work. Returns 0
    (done), 1 (a HOLD step needs ``cos_t``, ``sin_t``: call again with them) or 2 (the
    history's times are not sorted: nothing done)."""
    if not _sorted_times(times):
        return 2
    n = x0.shape[0]
    J = targets.shape[0]
    shared = A.shape[0] == 1
    keep = path_steps >= 0
    has_hold = hold.shape[0] > 0
    have_cs = cos_t.shape[0] > 0
    # vehicle by vehicle, every replay of one in turn (its history entries stay in cache);
    # each replay's lookups kept while the sample time and lag repeat
    key_t = np.full(J, math.nan)
    key_l = np.full(J, math.nan)
    key_q = np.zeros(J, dtype=np.intp)  # how many steps' rows are known
    for i in range(n):
        ts = t_state[i]
        fin = math.isfinite(ts)
        t0 = ts if fin else 0.0
        now = False
        always = fol[i]  # (a mask: it follows at every step or none)
        if log_mode:
            now = on[i] > off[i] and on[i] < math.inf
            # FollowLog.at is True at every t0 + kΔt ≥ t0 (gcs.core.predict._all_follow)
            always = now and t0 + 1e-9 >= on[i]
        held_z = has_hold and log_mode == 1 and math.isfinite(hold[i, 0])
        v = 0 if shared else i
        a0, a1, a2, a3, a4, a5 = A[v, 0], A[v, 1], A[v, 2], A[v, 3], A[v, 4], A[v, 5]
        b0, b1, b2, b3, b4, b5 = B[v, 0], B[v, 1], B[v, 2], B[v, 3], B[v, 4], B[v, 5]
        g0, g1, g2, g3, g4, g5 = G[v, 0], G[v, 1], G[v, 2], G[v, 3], G[v, 4], G[v, 5]
        for j in range(J):
            if keep:
                m = path_steps
                ok = True
            else:
                mf = np.rint((targets[j] - ts) / dt)
                if not math.isfinite(mf):  # (a vehicle without a sample: no step)
                    mf = 0.0
                ok = 0.0 <= mf <= max_steps
                m = int(mf) if ok and fol[i] else 0
            if not ok or (not keep and not fol[i]):
                # a vehicle that ignores the setpoints, or out of range: it keeps its velocity
                dd = targets[j] - ts if fin else 0.0
                for c in range(3):
                    out[j, i, c] = x0[i, c] + dd * x0[i, c + 3]
                    out[j, i, c + 3] = x0[i, c + 3]
                continue
            lf = float(lags[j, i]) * dt
            if m and not (t0 == key_t[j] and lf == key_l[j] and m <= key_q[j]):
                _rows_of(times, t0, lf, dt, keep, m, rows[j])
                key_t[j], key_l[j], key_q[j] = t0, lf, m
            if keep and not fin:  # no sample: NaN (predict_path)
                x0_ = x1 = x2 = x3 = x4 = x5 = math.nan
            else:
                x0_, x1, x2, x3, x4, x5 = x0[i, 0], x0[i, 1], x0[i, 2], x0[i, 3], x0[i, 4], x0[i, 5]
            if keep:
                path[i, 0, 0], path[i, 0, 1], path[i, 0, 2] = x0_, x1, x2
                path[i, 0, 3], path[i, 0, 4], path[i, 0, 5] = x3, x4, x5
            if always:  # (the usual replay: one loop without the HOLD's tests)
                for k in range(m):
                    s = rows[j, k]
                    if s >= 0:
                        r0, r1, r2 = refs[s, i, 0], refs[s, i, 1], refs[s, i, 2]
                    else:
                        r0, r1, r2 = fb[i, 0], fb[i, 1], fb[i, 2]
                    n0 = (x0_ * a0 + x3 * b0) + r0 * g0
                    n1 = (x1 * a1 + x4 * b1) + r1 * g1
                    n2 = (x2 * a2 + x5 * b2) + r2 * g2
                    n3 = (x3 * a3 + x3 * b3) + r0 * g3
                    n4 = (x4 * a4 + x4 * b4) + r1 * g4
                    n5 = (x5 * a5 + x2 * b5) + r2 * g5
                    if not math.isfinite(n0 + n1 + n2 + n3 + n4 + n5):  # StepMap.spread_nan
                        n0 = n1 = n2 = n3 = n4 = n5 = math.nan
                    x0_, x1, x2, x3, x4, x5 = n0, n1, n2, n3, n4, n5
                    if keep:
                        path[i, k + 1, 0], path[i, k + 1, 1], path[i, k + 1, 2] = n0, n1, n2
                        path[i, k + 1, 3], path[i, k + 1, 4], path[i, k + 1, 5] = n3, n4, n5
                m = 0  # (done)
            for k in range(m):
                if always:
                    own = True
                elif log_mode:  # FollowLog.at(t0 + kΔt)
                    tk = t0 + float(k) * dt
                    in_now = tk + 1e-9 >= on[i]
                    before_off = tk + 1e-9 < off[i]
                    own = (in_now or before_off) if now else (in_now and before_off)
                else:
                    own = False
                s = rows[j, k]
                if s >= 0 and own:
                    r0, r1, r2 = refs[s, i, 0], refs[s, i, 1], refs[s, i, 2]
                else:
                    r0, r1, r2 = fb[i, 0], fb[i, 1], fb[i, 2]
                n0 = (x0_ * a0 + x3 * b0) + r0 * g0
                n1 = (x1 * a1 + x4 * b1) + r1 * g1
                n2 = (x2 * a2 + x5 * b2) + r2 * g2
                n3 = (x3 * a3 + x3 * b3) + r0 * g3
                n4 = (x4 * a4 + x4 * b4) + r1 * g4
                n5 = (x5 * a5 + x2 * b5) + r2 * g5
                if held_z and not own:  # its own HOLD: what it flies minus r, driven
                    if not have_cs:
                        return 1
                    want = hold[i, 0] - x2 if climb else hold[i, 0]
                    d0, d1, d2 = _hold_drive(x2, x3, x4, r0, r1, r2, cos_t[i], sin_t[i], g3, want)
                    n0 = n0 + d0 * g0
                    n1 = n1 + d1 * g1
                    n2 = n2 + d2 * g2
                    n3 = n3 + d0 * g3
                    n4 = n4 + d1 * g4
                    n5 = n5 + d2 * g5
                if not math.isfinite(n0 + n1 + n2 + n3 + n4 + n5):  # StepMap.spread_nan
                    n0 = n1 = n2 = n3 = n4 = n5 = math.nan
                x0_, x1, x2, x3, x4, x5 = n0, n1, n2, n3, n4, n5
                if keep:
                    path[i, k + 1, 0], path[i, k + 1, 1], path[i, k + 1, 2] = x0_, x1, x2
                    path[i, k + 1, 3], path[i, k + 1, 4], path[i, k + 1, 5] = x3, x4, x5
            if not keep:
                out[j, i, 0], out[j, i, 1], out[j, i, 2] = x0_, x1, x2
                out[j, i, 3], out[j, i, 4], out[j, i, 5] = x3, x4, x5
    return 0


@numba.njit(**_JIT)
def lag_direct(prev, t_prev, new, times, refs, fb, A, B, G, dt, memory, mask, score, rows):
    """:func:`lag_scores` with the sources computed here: candidate lag l of vehicle i
    reads the history row of the query time t_prev[i] − l·Δt (0 where that is not finite)
    as :meth:`gcs.core.predict.LagEstimator.update` looks it up, else the fallback.
    ``rows`` (L,) work. Returns False (nothing done) when the history's times are not
    sorted."""
    if not _sorted_times(times):
        return False
    n = prev.shape[0]
    L = score.shape[1]
    shared = A.shape[0] == 1
    keep = 1.0 - memory
    key = math.nan
    for i in range(n):
        if not mask[i]:
            continue
        tp = t_prev[i]
        if tp != key:  # (NaN: always)
            key = tp
            for ll in range(L):
                tr = tp - float(ll) * dt
                if not math.isfinite(tr):
                    tr = 0.0
                # the query times fall with the lag: a fresh search each
                c = _count_le(times, tr + 1e-9, 0)
                kk = max(c - 1, 0)
                rows[ll] = kk if c - 1 >= 0 and math.isfinite(times[kk]) else -1
        v = 0 if shared else i
        whole = math.isfinite(
            prev[i, 0] + prev[i, 1] + prev[i, 2] + prev[i, 3] + prev[i, 4] + prev[i, 5]
        )
        f3 = prev[i, 3] * A[v, 3] + prev[i, 3] * B[v, 3]
        f4 = prev[i, 4] * A[v, 4] + prev[i, 4] * B[v, 4]
        f5 = prev[i, 5] * A[v, 5] + prev[i, 2] * B[v, 5]
        for ll in range(L):
            s = rows[ll]
            if s >= 0:
                r0, r1, r2 = refs[s, i, 0], refs[s, i, 1], refs[s, i, 2]
            else:
                r0, r1, r2 = fb[i, 0], fb[i, 1], fb[i, 2]
            err = abs((f3 + r0 * G[v, 3]) - new[i, 3])
            err = err + abs((f4 + r1 * G[v, 4]) - new[i, 4])
            err = err + abs((f5 + r2 * G[v, 5]) - new[i, 5])
            if not whole:  # StepMap.spread_nan
                err = math.nan
            score[i, ll] = memory * score[i, ll] + keep * err
    return True


@numba.njit(**_JIT)
def lag_fresh(times, lag_last, engaged, dt, near_tol, fresh):
    """The first half of :meth:`gcs.service.tick.ControlTick.observe_lag`'s masks: into
    ``fresh`` (n,), the vehicles whose two newest sample times (``times`` (n, d), d ≥ 2)
    are both finite, one step ``dt`` apart (within ``near_tol``), the newest later than
    ``lag_last`` (n,), and ``engaged`` (n,). Returns (whether any vehicle has two finite
    newest times, the latest of their newest times)."""
    d = times.shape[1]
    some = False
    top = -math.inf
    for i in range(times.shape[0]):
        t_new = times[i, d - 1]
        t_prev = times[i, d - 2]
        both = math.isfinite(t_new) and math.isfinite(t_prev)
        fresh[i] = False
        if not both:
            continue
        if not some or t_new > top:
            top = t_new
        some = True
        fresh[i] = t_new > lag_last[i] and abs((t_new - t_prev) - dt) <= near_tol and engaged[i]
    return some, top


@numba.njit(**_JIT)
def lag_followed(times, on, off, fresh, lag_last):
    """The second half: ``fresh`` (n,) kept where the vehicle followed the references in
    its step from the previous sample (:meth:`gcs.core.predict.FollowLog.at` of ``on``,
    ``off`` (n,)), and ``lag_last`` (n,) set to every finite newest time, in place.
    Returns whether any vehicle stays fresh."""
    d = times.shape[1]
    some = False
    for i in range(times.shape[0]):
        t_new = times[i, d - 1]
        if fresh[i]:
            t = times[i, d - 2]
            in_now = t + 1e-9 >= on[i]
            before_off = t + 1e-9 < off[i]
            if on[i] > off[i] and on[i] < math.inf:
                fresh[i] = in_now or before_off
            else:
                fresh[i] = in_now and before_off
            some = some or fresh[i]
        if math.isfinite(t_new):
            lag_last[i] = t_new
    return some


@numba.njit(**_JIT)
def follow_changed(on, off, engaged):
    """Whether some vehicle's ``engaged`` (n,) flag differs from what the follow log
    (``on``, ``off`` (n,), :class:`gcs.core.predict.FollowLog`) says it does now."""
    for i in range(on.shape[0]):
        now = on[i] > off[i] and on[i] < math.inf
        if engaged[i] != now:
            return True
    return False


@numba.njit(**_JIT)
def hold_prep(times, hold_z, on, off, out):
    """:meth:`gcs.service.tick.ControlTick.holding` but the turn rates: out (n, 2) the
    HOLD's altitudes ``hold_z`` (n,) and turn rates 0. Returns whether some vehicle's two
    newest samples (``times`` (n, d)) were both taken in its HOLD (its turn rate is then
    numpy's to compute)."""
    d = times.shape[1]
    some = False
    for i in range(times.shape[0]):
        out[i, 0] = hold_z[i]
        out[i, 1] = 0.0
        t_new = times[i, d - 1]
        t_prev = times[i, d - 2]
        if not (math.isfinite(t_new) and math.isfinite(t_prev) and t_new > t_prev):
            continue
        now = on[i] > off[i] and on[i] < math.inf
        if math.isfinite(off[i]) and not now and t_prev >= off[i]:
            some = True
    return some
