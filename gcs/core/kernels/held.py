"""The hold-safe search's compiled kernels (issue 12): the per-candidate test of
:func:`gcs.core.holdsafe.held_breaks` with the first step (:func:`held_candidate`, the
tests of :func:`gcs.core.kernels.jit.held_scan`), the segment search of
:func:`gcs.core.robust.robust_horizontal_held` run per vehicle (:func:`held_search`), and
the first step alone for the back-off bisection (:func:`step_scan`).

As ``held_scan``, not a reproduction of numpy's bits: a candidate is decided here only
for sure (margins far above rounding, :data:`gcs.core.holdsafe.HELD_TOL`), and numpy
decides the others exactly, so the search computes what the plain one does
(``tests/test_held_search.py``, ``tests/test_hold_safe_equivalence.py``).

What the search saves: within a round only the longest run of feasible points from the
segment's known-good end counts (``run = cumprod(g).sum()``), so a vehicle's points are
evaluated in order and the round stops at the first that is not feasible for sure; a
candidate stops at the first start that breaks a limit, and the start that broke the
vehicle's previous candidate is tried first (the next point along the segment usually
breaks from the same start). A feasible candidate needs every start: a branch-free pass
over the vehicle's starts (:func:`_clear`, vectorised) clears those that keep every limit
by more than the margins without an angle or a cube root, a second (:func:`_clear_acc`)
those whose only open test is the held path's acceleration, by an upper bound from the
cubic's root approached from above; only the rest take the full test.

Before those, :func:`held_search_pruned` (what the service runs) tries a group test: a
vehicle's starts lie in a small disc of the velocity plane (:func:`_group_disc`, once per
tick), and :func:`_group_clear` bounds how far each test's value can move over it
(Lipschitz bounds in q, with margins far above rounding), so that a candidate whose every
start keeps every limit for sure is cleared at the cost of about one start (on a switch
tick at n = 1000 it spares 41 % of the start tests; docs/benchmarks.md, session 15), and
runs the per-start passes over each vehicle's starts padded to whole vectors.

After a topology switch the group test clears little in the search's last rounds (its
disc of starts is wide, and the points are near the feasible run's end): there
:func:`held_search_pruned` first tries a segment certificate, the transpose of the
group test: over a disc of references holding a vehicle's whole run of in-band points
(the round's points lie on one segment), each start's held-path tests bounded by
Lipschitz bounds in v (:func:`_segment_pass`, branch-free over the starts); where every
start keeps them, the run is feasible without a test of each point.

Since session 18 :func:`gcs.core.robust.robust_horizontal_held` runs its rounds through
:func:`held_search_top`: a round's points from the highest down to the first feasible one,
each trying the start that broke the vehicle's last candidate first. Beyond the end of
the feasible run a point usually breaks from that start or lies outside the speed band,
so a round costs about one feasible point's tests where the search from the bottom paid
for every feasible point of the run (the segment certificate, which clears such runs,
is then off the service's path; :func:`held_search_pruned` keeps it for its callers).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}

ROOT_STEPS = 4
"""Newton steps :func:`_clear` takes towards the root of the held path's acceleration
maximum, from above: each iterate bounds the maximum from above, more tightly the closer
it is (a start whose bound stays too loose is tested in full)."""


@numba.njit(**_JIT)
def _side(value, limit, margin):
    """1 if value − limit > margin (breaks for sure), 0 if < −margin (keeps it for sure),
    2 otherwise (NaN included): decide exactly."""
    x = value - limit
    if x > margin:
        return 1
    if x < -margin:
        return 0
    return 2


@numba.njit(**_JIT)
def _turn_bounds(w_min, w_max, dt):
    """The heading-rate limits as turns of one step, (b_hi, b_lo), whether a turn can be
    tested against them by cross products (``cross_ok``: both within (−π, π) and around
    0), and their cosines and sines for that test (c_hi, s_hi, c_lo, s_lo)."""
    b_hi = w_max * dt
    b_lo = w_min * dt
    cross_ok = 0.0 <= b_hi < math.pi and -math.pi < b_lo <= 0.0
    c_hi = math.cos(b_hi) if cross_ok else 1.0
    s_hi = math.sin(b_hi) if cross_ok else 0.0
    c_lo = math.cos(b_lo) if cross_ok else 1.0
    s_lo = math.sin(b_lo) if cross_ok else 0.0
    return b_hi, b_lo, cross_ok, c_hi, s_hi, c_lo, s_lo


@numba.njit(**_JIT)
def _acc_sides(qr, qi, aq, dr, di, D, inv, qd, tv, a_min, a_max, tol):
    """:func:`held_candidate`'s test of the held path's tangential acceleration from one
    start (|d| = D > 0, inv = 1/D, qd = Re(conj(q)·d)): the sides (as :func:`_side`) of
    its maximum against a_max and of its minimum against a_min."""
    c = qd * inv  # along d/|d|; τ·a(0) = |d|·c/|q|
    K = c + D
    ma = tol * (aq + D + 1.0) / tv
    a0 = qd / aq if aq > 0 else 0.0
    # τ·a ≤ max(0, min(K, |d|)) along the path: the root only where that can
    # reach a_max
    ax = 0.0
    if _side(max(0.0, min(K, D)) / tv, a_max, ma) != 0:
        h = (dr * qi - di * qr) * inv
        p3 = 2.0 * h * h
        half = 0.5 * K * h * h
        disc = math.sqrt(half * half + (p3 / 3.0) ** 3)
        a = np.cbrt(half + disc if half >= 0 else half - disc)
        x = a - p3 / (3.0 * a) if abs(a) > 0 else 0.0
        fp = 3.0 * x * x + p3
        if fp > 0:
            x = x - (x * x * x + p3 * x - 2.0 * half) / fp
        x = min(max(x, c), K)
        rx = math.sqrt(x * x + h * h)
        ax = (K - x) * x / rx if rx > 0 else 0.0
    acc_max = max(a0, ax, 0.0) / tv
    acc_min = min(a0, 0.0) / tv
    ra = _side(acc_max, a_max, ma)
    rb = _side(a_min, acc_min, ma)
    return ra, rb


@numba.njit(**_JIT)
def _step_side(
    qr, qi, aq, vr, vi, et, v_min, v_max, a_min, a_max, tol, dt, min_speed, cross_ok, c_hi,
    s_hi, c_lo, s_lo, b_hi, b_lo,
):  # fmt: skip
    """The first step of the reference (vr, vi) from the start q (|q| = aq, numpy's), as
    :meth:`gcs.core.robust._Transitions.excess` tests it with ``hold`` 1 (see
    :func:`gcs.core.kernels.jit.held_scan`'s ``step``): 1 breaks a limit for sure, 0 keeps
    them all for sure, 2 undecided."""
    undecided = False
    g = 1.0 - et
    er = et * qr + g * vr
    ei = et * qi + g * vi
    s1 = math.sqrt(er * er + ei * ei)
    lo = min(max(v_min, aq + a_min * dt), aq + a_max * dt)
    hi = max(min(v_max, aq + a_max * dt), aq + a_min * dt)
    mv = tol * (aq + s1 + abs(a_min * dt) + abs(a_max * dt) + 1.0)
    r = _side(s1, hi, mv)
    r_min = _side(lo, s1, mv)
    if r == 1 or r_min == 1:
        return 1
    if r == 2 or r_min == 2:
        undecided = True
    m_s = tol * (aq + 1.0)
    m_e = tol * (s1 + 1.0)
    if _side(aq, min_speed, m_s) == 2 or _side(s1, min_speed, m_e) == 2:
        undecided = True
    elif aq > min_speed and s1 > min_speed:
        zx = er * qr + ei * qi
        zy = ei * qr - er * qi
        mz = tol * aq * s1
        # a turn in the right half-plane strictly between the bounds (cross
        # products: sin(angle − b)·|z|) needs no angle
        clear = cross_ok and zx > mz and zy * c_hi - zx * s_hi < -mz and zx * s_lo - zy * c_lo < -mz
        if not clear:
            ang = math.atan2(zy, zx)
            if abs(ang) > math.pi - tol:
                undecided = True
            else:
                r = _side(ang, b_hi, tol)
                r_min = _side(b_lo, ang, tol)
                if r == 1 or r_min == 1:
                    return 1
                if r == 2 or r_min == 2:
                    undecided = True
    return 2 if undecided else 0


@numba.njit(**_JIT)
def held_candidate(
    q_re, q_im, q_abs, col, vr, vi, tv, v_min, v_max, a_min, a_max, w_min, w_max, tol, step,
    et, dt, min_speed, first, count, skip,
):  # fmt: skip
    """One candidate of :func:`gcs.core.kernels.jit.held_scan` (its doc says what is
    tested and with which margins): the reference (vr, vi) held forever from the starts
    ``q[col]`` (``q_*`` (n, S), ``q_abs`` their speeds), with ``step`` also its first
    step (``et`` the vehicle's exp(−Δt/τ_v)). Returns (flag, start): flag 1 breaks for
    sure (``start`` the start that breaks), 0 keeps every limit for sure, 2 undecided.
    The ``count`` starts from ``first`` on (wrapping) are tried, but for those with
    ``skip[j]`` 1 (known to pass, :func:`_clear`), and for those with 2 only the
    acceleration. The flag does not depend on the order (each start's test is its own,
    and any start breaking for sure makes it 1)."""
    S = q_re.shape[1]
    b_hi, b_lo, cross_ok, c_hi, s_hi, c_lo, s_lo = _turn_bounds(w_min, w_max, dt)
    avc = math.sqrt(vr * vr + vi * vi)
    undecided = False
    for jj in range(count):
        j = first + jj
        if j >= S:
            j -= S
        if skip[j] == 1:
            continue
        qr = q_re[col, j]
        qi = q_im[col, j]
        dr = vr - qr
        di = vi - qi
        aq = q_abs[col, j]
        D = math.sqrt(dr * dr + di * di)
        if skip[j] == 2:  # only the acceleration is not known to keep its limits
            qd = qr * dr + qi * di
            ra, rb = _acc_sides(qr, qi, aq, dr, di, D, 1.0 / D, qd, tv, a_min, a_max, tol)
            if ra == 1 or rb == 1:
                return 1, j
            if ra == 2 or rb == 2:
                undecided = True
            continue
        ms = tol * (aq + D + avc + 1.0)
        if D == 0 and (dr != 0 or di != 0):  # |d| underflowed here: numpy decides
            undecided = True
            continue
        # speed above max(v_max, |q|): max(|q|, |v_c|) − max(v_max, |q|) > 0 exactly
        # when |v_c| > max(v_max, |q|) (else it is ≤ 0 in any rounding)
        r = _side(avc, max(v_max, aq), ms)
        # below min(v_min, |q|); a path leaving 0 for sure has its minimum at q, where
        # numpy's |q + 0·d| is |q| itself: no excess
        qd = qr * dr + qi * di
        inv = 1.0 / D if D > 0 else 0.0
        sm = -qd * inv * inv if D > 0 else -1.0
        if D == 0 or sm < -tol * (1.0 + aq * inv):
            r_min = 0
        else:
            sm = min(max(sm, 0.0), 1.0)
            pr = qr + sm * dr
            pi = qi + sm * di
            r_min = _side(min(v_min, aq), math.sqrt(pr * pr + pi * pi), ms)
        if r == 1 or r_min == 1:
            return 1, j
        if r == 2 or r_min == 2:
            undecided = True
        if step:
            rs = _step_side(
                qr, qi, aq, vr, vi, et, v_min, v_max, a_min, a_max, tol, dt, min_speed,
                cross_ok, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo,
            )  # fmt: skip
            if rs == 1:
                return 1, j
            if rs == 2:
                undecided = True
        if D > 0:
            ra, rb = _acc_sides(qr, qi, aq, dr, di, D, inv, qd, tv, a_min, a_max, tol)
            # heading rate at s* = clip(1 − |v_c|/|d|, 0, 1)
            cross = qr * vi - qi * vr
            ss = min(max(1.0 - avc * inv, 0.0), 1.0)
            pr = qr + ss * dr
            pi = qi + ss * di
            r2 = pr * pr + pi * pi
            if r2 > 0:
                ws = cross * (1.0 - ss) / (tv * r2)
                mw = tol * (abs(ws) + aq * avc / (tv * r2))
                rc = _side(max(ws, 0.0), w_max, mw)
                rd = _side(w_min, min(ws, 0.0), mw)
            else:
                rc = 2
                rd = 2
        else:  # no motion, no acceleration, no turn: only odd limits break (numpy says)
            ra = 2 if a_max <= 0.0 or a_min >= 0.0 or w_max <= 0.0 or w_min >= 0.0 else 0
            rb = rc = rd = ra
        if ra == 1 or rb == 1 or rc == 1 or rd == 1:
            return 1, j
        if ra == 2 or rb == 2 or rc == 2 or rd == 2:
            undecided = True
    return (2 if undecided else 0), first


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clear(
    q_re, q_im, q_abs, vr, vi, tv, v_min, v_max, a_min, a_max, w_min, w_max, tol, et, dt,
    min_speed, cross_ok, c_hi, s_hi, c_lo, s_lo, out,
):  # fmt: skip
    """Which of one vehicle's starts (``q_*`` (S,) contiguous) certainly pass
    :func:`held_candidate`'s tests (with ``step``) for the reference (vr, vi): out[j] 1
    where every test keeps its limit by more than its margin along the paths that need
    neither an angle (the heading test by cross products) nor the cubic root (the
    acceleration by its bound max(0, min(K, |d|))), 2 where only that bound fails (the
    acceleration is then tested alone, :func:`_clear_acc`), else 0 (tested in full).
    Returns how many are 1 and how many 2. Without branches, so the loop vectorises.

    The first step's tests are :func:`held_candidate`'s operations; the held path's
    (speed minimum, acceleration, heading rate) are the same inequalities multiplied
    out (by τ_v, |q| and |p|², the speed minimum squared), so that a start costs one
    division and two square roots instead of eight and four (at n = 1000 this pass is
    most of the hold-safe search). Their values then differ from held_candidate's by a
    few ulps, so they keep twice its margins, widened by the limits' own scale (far above
    any rounding, :data:`gcs.core.holdsafe.HELD_TOL`): a start cleared here passes
    held_candidate's test too."""
    S = q_re.shape[0]
    avc = math.sqrt(vr * vr + vi * vi)
    g = 1.0 - et
    gr = g * vr
    gi = g * vi
    tol2 = 2.0 * tol
    a_scale = tv * (abs(a_max) + abs(a_min))
    w_scale = abs(w_max) + abs(w_min)
    n = 0
    n2 = 0
    for j in range(S):
        qr = q_re[j]
        qi = q_im[j]
        aq = q_abs[j]
        dr = vr - qr
        di = vi - qi
        D = math.sqrt(dr * dr + di * di)
        ms = tol * (aq + D + avc + 1.0)
        ok = D > 0.0
        inv = 1.0 / (D if ok else 1.0)
        ok &= avc - max(v_max, aq) < -2.0 * ms
        qd = qr * dr + qi * di
        sm = -qd * inv * inv
        smc = min(max(sm, 0.0), 1.0)
        pr = qr + smc * dr
        pi = qi + smc * di
        # min(v_min, |q|) − |p| < −2·ms, squared
        base = min(v_min, aq) + 2.0 * ms
        far = (base < 0.0) | (base * base < pr * pr + pi * pi)
        ok &= (sm < -tol * (1.0 + aq * inv)) | far
        # the first step
        er = et * qr + gr
        ei = et * qi + gi
        s1 = math.sqrt(er * er + ei * ei)
        lo = min(max(v_min, aq + a_min * dt), aq + a_max * dt)
        hi = max(min(v_max, aq + a_max * dt), aq + a_min * dt)
        mv = tol * (aq + s1 + abs(a_min * dt) + abs(a_max * dt) + 1.0)
        ok &= (s1 - hi < -mv) & (lo - s1 < -mv)
        m_s = tol * (aq + 1.0)
        m_e = tol * (s1 + 1.0)
        xs = aq - min_speed
        xe = s1 - min_speed
        ok &= ((xs > m_s) | (xs < -m_s)) & ((xe > m_e) | (xe < -m_e))
        zx = er * qr + ei * qi
        zy = ei * qr - er * qi
        mz = tol * aq * s1
        clear = (zx > mz) & (zy * c_hi - zx * s_hi < -mz) & (zx * s_lo - zy * c_lo < -mz)
        ok &= (cross_ok & clear) | ~((aq > min_speed) & (s1 > min_speed))
        # held: the acceleration in units of τ_v·a (a(0) = q·d/|q| times |q|), by the
        # simple bound max(0, min(K, |d|)) (the root only where it can reach a_max)
        K = qd * inv + D
        ma = tol2 * (aq + D + 1.0 + a_scale)
        a_hi = tv * a_max - ma
        a_lo = tv * a_min + ma
        aqs = aq if aq > 0 else 1.0
        gate = max(0.0, min(K, D)) < a_hi
        acc = gate & (max(qd, 0.0) < a_hi * aqs) & (min(qd, 0.0) > a_lo * aqs)
        # heading rate at s*, times τ_v·|p|²
        cross = qr * vi - qi * vr
        ss = min(max(1.0 - avc * inv, 0.0), 1.0)
        pr = qr + ss * dr
        pi = qi + ss * di
        r2 = pr * pr + pi * pi
        T = tv * r2
        W = cross * (1.0 - ss)
        mw = tol2 * (abs(W) + aq * avc + T * w_scale)
        ok &= (r2 > 0) & (max(W, 0.0) - w_max * T < -mw) & (w_min * T - min(W, 0.0) < -mw)
        full = ok & acc
        out[j] = np.uint8(full) + np.uint8(2) * np.uint8(ok & ~acc)
        n += np.int64(full)
        n2 += np.int64(ok & ~acc)
    return n, n2


ACC_WORK_ROWS = 6
""":func:`_clear_acc`'s scratch rows: per start y, κ, |h|, |d|, q·d and K."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clear_acc(q_re, q_im, q_abs, vr, vi, tv, a_min, a_max, tol, out, work):
    """The starts :func:`_clear` left to the acceleration test alone (out[j] 2): 1 where
    an upper bound of the held path's τ·a maximum keeps a_max by more than the margin
    (and the minimum a_min), else they stay 2. Returns how many it cleared. ``work``:
    (:data:`ACC_WORK_ROWS`, S) float scratch, overwritten.

    The maximum of (K − x)·x/√(x² + h²) over [c, K] is at most its maximum over [0, K]
    (it is ≤ 0 for x ≤ 0), at the root x* of x³ + 2h²x − Kh² (increasing), where the
    cubic gives K − x* = x*(x*² + h²)/h², so the maximum is |h|·y*²·√(y*² + 1) with
    x* = |h|·y*, y*³ + 2y* = κ = K/|h|: increasing in y*, so any y ≥ y* bounds it.
    Newton from y₀ = min(κ/2, √|κ|) (≥ y*) stays above y* (the cubic is convex there);
    after :data:`ROOT_STEPS` steps y is raised by 1e-9 relative and kept only where the
    cubic is positive there by far more than its rounding. The limits are compared in
    units of τ_v·a, with :func:`_clear`'s margins. Branch-free: vectorises.

    In passes over the starts (issue 12, the topology-switch tick): one for each start's
    numbers before the root, one for each Newton step, one for the bound, the numbers
    kept in ``work`` between them. One loop doing all of a start's work (before session
    14) ran its Newton steps one after the other inside each start; with a pass per step
    each loop's starts are independent of one another, and the search kernel took 14-16 %
    less CPU time on a switch tick's points (docs/benchmarks.md). Each start goes through
    the same operations on the same numbers as in that loop, so every value, and ``out``,
    is the same to the bit (``tests/test_held_passes.py`` keeps the one loop as its
    oracle)."""
    S = q_re.shape[0]
    ys = work[0]
    ks = work[1]
    hs = work[2]
    Ds = work[3]
    qds = work[4]
    Ks = work[5]
    for j in range(S):
        qr = q_re[j]
        qi = q_im[j]
        dr = vr - qr
        di = vi - qi
        D = math.sqrt(dr * dr + di * di)
        inv = 1.0 / (D if D > 0.0 else 1.0)
        qd = qr * dr + qi * di
        c = qd * inv
        K = c + D
        hh = abs((dr * qi - di * qr) * inv)
        kap = K / (hh if hh > 0.0 else 1.0)
        ys[j] = min(0.5 * kap, math.sqrt(abs(kap)))
        ks[j] = kap
        hs[j] = hh
        Ds[j] = D
        qds[j] = qd
        Ks[j] = K
    for _ in range(ROOT_STEPS):
        for j in range(S):
            y = ys[j]
            y2 = y * y
            ys[j] = y - (y2 * y + 2.0 * y - ks[j]) / (3.0 * y2 + 2.0)
    ma0 = 2.0 * tol
    a_scale = tv * (abs(a_max) + abs(a_min))
    n = 0
    for j in range(S):
        aq = q_abs[j]
        kap = ks[j]
        hh = hs[j]
        D = Ds[j]
        qd = qds[j]
        K = Ks[j]
        ma = ma0 * (aq + D + 1.0 + a_scale)
        a_hi = tv * a_max - ma
        a_lo = tv * a_min + ma
        aqs = aq if aq > 0 else 1.0
        y = ys[j] * (1.0 + 1e-9)
        y2 = y * y
        res = y2 * y + 2.0 * y - kap
        above = (hh > 0.0) & (K > 0.0) & (res > 1e-12 * (abs(y2 * y) + 2.0 * abs(y) + abs(kap)))
        top = hh * y2 * math.sqrt(y2 + 1.0) * (1.0 + 1e-12)
        top = top if top > 0.0 else 0.0
        acc = above & (D > 0.0) & (top < a_hi)
        acc &= (max(qd, 0.0) < a_hi * aqs) & (min(qd, 0.0) > a_lo * aqs)
        yes = acc & (out[j] == 2)
        out[j] = np.uint8(1) if yes else out[j]
        n += np.int64(yes)
    return n


@numba.njit(**_JIT)
def held_search(
    q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
    w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status,
):  # fmt: skip
    """One round of the hold-safe search for the vehicles ``rows`` (r,) (indices into the
    round's m searching vehicles): each one's candidates ``vc`` (K, m) (``band_bad`` those
    whose |v_c| is outside [v_min, v_max], numpy's test) evaluated in order from
    ``begin[t]`` with :func:`held_candidate` (the first step and held forever, ``cols``
    (m,) the vehicles' columns of the starts ``q`` (S, n), ``tau``, ``e`` (m,)) until
    one is not feasible for sure: ``stop[t]`` its index (K: every point feasible),
    ``status[t]`` 0 every point from ``begin`` on feasible, 1 point ``stop`` breaks a
    limit, 2 it is undecided (numpy decides it, and the search resumes after it if it is
    feasible). ``hint`` (n,): per vehicle the start tried first, the one that broke its
    last candidate (updated)."""
    K = vc_re.shape[0]
    S = q_re.shape[1]
    _, _, cross_ok, c_hi, s_hi, c_lo, s_lo = _turn_bounds(w_min, w_max, dt)
    none = np.zeros(S, dtype=np.uint8)
    clear = np.empty(S, dtype=np.uint8)
    work = np.empty((ACC_WORK_ROWS, S))
    for r in range(rows.shape[0]):
        t = rows[r]
        col = cols[t]
        st = np.uint8(0)
        k = begin[t]
        while k < K:
            if band_bad[k, t]:
                st = np.uint8(1)
                break
            vr = vc_re[k, t]
            vi = vc_im[k, t]
            first = hint[col]
            # the start that broke the last candidate first (only for the first point: a
            # point after a feasible one passes it 96 % of the time, in the service's
            # bench, and the full pass below tries it first anyway), then every start
            # the branch-free pass cannot clear
            flag = np.uint8(0)
            j = first
            if k == begin[t]:
                flag, j = held_candidate(
                    q_re, q_im, q_abs, col, vr, vi, tau[t], v_min, v_max, a_min, a_max,
                    w_min, w_max, tol, True, e[t], dt, min_speed, first, 1, none,
                )  # fmt: skip
            if flag != 1:
                n, n2 = _clear(
                    q_re[col], q_im[col], q_abs[col], vr, vi, tau[t], v_min, v_max, a_min,
                    a_max, w_min, w_max, tol, e[t], dt, min_speed, cross_ok, c_hi, s_hi, c_lo,
                    s_lo, clear,
                )  # fmt: skip
                if n2:
                    n += _clear_acc(
                        q_re[col], q_im[col], q_abs[col], vr, vi, tau[t], a_min, a_max, tol,
                        clear, work,
                    )  # fmt: skip
                if n < S:
                    if k == begin[t]:
                        clear[first] = 1
                    f2, j = held_candidate(
                        q_re, q_im, q_abs, col, vr, vi, tau[t], v_min, v_max, a_min, a_max,
                        w_min, w_max, tol, True, e[t], dt, min_speed, first, S, clear,
                    )  # fmt: skip
                    flag = f2 if f2 == 1 or flag == 0 else flag
            if flag == 1:
                hint[col] = j
                st = np.uint8(1)
                break
            if flag == 2:
                st = np.uint8(2)
                break
            k += 1
        stop[t] = k
        status[t] = st


@numba.njit(**_JIT)
def step_scan(
    q_re, q_im, q_abs, cols, vc_re, vc_im, e, v_min, v_max, a_min, a_max, w_min, w_max, tol,
    dt, min_speed, flags,
):  # fmt: skip
    """Per candidate t, whether the reference ``vc[t]`` breaks a limit in its first step
    from some start of vehicle ``cols[t]`` (``q_*`` (n, S)): flags (m,) 1 breaks for sure,
    0 keeps every limit for sure, 2 undecided (numpy decides). The first-step tests of
    :func:`held_candidate` (:func:`_step_side`) alone: the back-off bisection's question
    (:func:`gcs.core.robust._back_off` with ``hold`` 1)."""
    S = q_re.shape[1]
    b_hi, b_lo, cross_ok, c_hi, s_hi, c_lo, s_lo = _turn_bounds(w_min, w_max, dt)
    for t in range(cols.shape[0]):
        col = cols[t]
        f = np.uint8(0)
        for j in range(S):
            rs = _step_side(
                q_re[col, j], q_im[col, j], q_abs[col, j], vc_re[t], vc_im[t], e[t], v_min,
                v_max, a_min, a_max, tol, dt, min_speed, cross_ok, c_hi, s_hi, c_lo, s_lo,
                b_hi, b_lo,
            )  # fmt: skip
            if rs == 1:
                f = np.uint8(1)
                break
            if rs == 2:
                f = np.uint8(2)
        flags[t] = f


GROUP_MARGIN = 3.0
""":func:`_group_clear` keeps its limits by this many times :data:`gcs.core.holdsafe.HELD_TOL`'s
margins (:func:`held_candidate` keeps one): one for held_candidate's own test, one for
the few ulps by which its computed values differ from the exact ones, one for this
test's own rounding (each far above any rounding)."""


@numba.njit(**_JIT)
def _group_disc(q_re, q_im, col, centre, rho):
    """One vehicle's starts ``q[col]`` (S,) bounded by a disc in the velocity plane: its
    centre the start nearest their mean (``centre[col]``, an index), its radius ρ ≥ every
    start's distance from it (``rho[col]``, raised by 1e-9 relative over the computed
    distances; +inf when a start is not finite, so that no group test clears)."""
    S = q_re.shape[1]
    mr = 0.0
    mi = 0.0
    for j in range(S):
        mr += q_re[col, j]
        mi += q_im[col, j]
    mr /= S
    mi /= S
    best = 0
    bd = math.inf
    finite = True
    for j in range(S):
        x = (q_re[col, j] - mr) ** 2 + (q_im[col, j] - mi) ** 2
        finite &= math.isfinite(q_re[col, j]) and math.isfinite(q_im[col, j])
        if x < bd:
            bd = x
            best = j
    cr = q_re[col, best]
    ci = q_im[col, best]
    r = 0.0
    for j in range(S):
        x = math.sqrt((q_re[col, j] - cr) ** 2 + (q_im[col, j] - ci) ** 2)
        r = max(r, x)
    centre[col] = best
    rho[col] = r * (1.0 + 1e-9) if finite else math.inf


@numba.njit(**_JIT)
def group_discs(sv_re, sv_im, centre, rho):
    """:func:`_group_disc` of every vehicle at once, from its starts laid out (S, n)
    (``sv_re``, ``sv_im``, the vehicles innermost, so that each pass runs over them in
    vector lanes): the same operations in the same order for each vehicle, so the same
    ``centre`` and ``rho`` (n,) to the bit. The hold-safe search fills them before its
    first call (:class:`gcs.core.robust._HeldSearch`): one vehicle at a time over its 26
    starts they cost ~0.1 ms of every tick at n = 1000 (the test of w reaches every
    vehicle's group test), ~15 µs so (docs/benchmarks.md, session 18)."""
    S, n = sv_re.shape
    mr = np.zeros(n)
    mi = np.zeros(n)
    for j in range(S):
        for i in range(n):
            mr[i] += sv_re[j, i]
            mi[i] += sv_im[j, i]
    for i in range(n):
        mr[i] /= S
        mi[i] /= S
    best = np.zeros(n, dtype=np.int64)
    bd = np.full(n, math.inf)
    finite = np.ones(n, dtype=np.bool_)
    for j in range(S):
        for i in range(n):
            x = (sv_re[j, i] - mr[i]) ** 2 + (sv_im[j, i] - mi[i]) ** 2
            finite[i] &= math.isfinite(sv_re[j, i]) and math.isfinite(sv_im[j, i])
            if x < bd[i]:
                bd[i] = x
                best[i] = j
    cr = np.empty(n)
    ci = np.empty(n)
    for i in range(n):
        cr[i] = sv_re[best[i], i]
        ci[i] = sv_im[best[i], i]
    r = np.zeros(n)
    for j in range(S):
        for i in range(n):
            x = math.sqrt((sv_re[j, i] - cr[i]) ** 2 + (sv_im[j, i] - ci[i]) ** 2)
            r[i] = max(r[i], x)
    for i in range(n):
        centre[i] = best[i]
        rho[i] = r[i] * (1.0 + 1e-9) if finite[i] else math.inf


@numba.njit(**_JIT)
def _group_clear(  # noqa: PLR0911 (each test a sure exit)
    cr, ci, ca, rho, vr, vi, tv, et, v_min, v_max, a_min, a_max, w_min, w_max, tol, dt,
    min_speed, cross_ok, b_hi, b_lo,
):  # fmt: skip
    """Whether every start q in the disc |q − c| ≤ ρ (c = cr + i·ci, |c| = ``ca``,
    numpy's) certainly passes :func:`held_candidate`'s test (with ``step``) for the
    reference v = (vr, vi): True only for sure, from the centre's numbers and bounds of
    how far each test's value can move over the disc; False is "not known" (the caller
    then tests the starts one by one). A vehicle's starts lie in its disc
    (:func:`_group_disc`), so a True clears a candidate in the cost of about one start.

    Every value of a start q below is exact (real numbers); held_candidate computes each
    within a few ulps of its magnitudes, far below its margins (HELD_TOL = 1e-9 relative),
    and every test here keeps :data:`GROUP_MARGIN` times those margins, taken at upper
    bounds of their scales over the disc (|q| ≤ A = |c| + ρ, |d| ≤ |d_c| + ρ with d = v − q,
    |v| = V). Bounds over the disc, for every q in it (d_c = v − c, P the distance from 0
    to the segment [c, v], so that the distance pm(q) from 0 to [q, v] is ≥ Pm = P − ρ, each
    point q + s·d being within (1 − s)·ρ of c + s·d_c):

    * |d| ≥ |d_c| − ρ > 0 (no start at v), |q| ≥ |c| − ρ > 0, pm(q) ≥ Pm > 0;
    * speed: |v| < max(v_max, |c| − ρ) and pm(q) > min(v_min, A) (the held path's speed
      above max(v_max, |q|) or below min(v_min, |q|));
    * the first step e = e_t·q + g·v (g = 1 − e_t): |e| within ρ of |e_c| (e_t ≤ 1), and
      f(q) = |e| − |q| has gradient e_t·ê − q̂, where |ê − q̂| ≤ 2|e − q|/|e| and
      e − q = g·d + (g − (1 − e_t))·q (g rounded), sharpened to 2|e − q|/(|e| + |q|)
      (Dunkl–Williams): |∇f| ≤ L₃ = g + 2(g·|d| + 1e-15·A)/(|e| + |q|),
      so f(q) ≤ f(c) + L₃ρ and ≥ f(c) − L₃ρ; the step's band hi ≥ min(v_max, |q| + a_max·Δt)
      and lo ≤ max(v_min, |q| + a_min·Δt), so |e| − hi ≤ max(|e| − v_max, f − a_max·Δt) and
      lo − |e| ≤ max(v_min − |e|, a_min·Δt − f); |q| and |e| both above min_speed;
    * its turn θ(q) = arg(e/q) = arg(e_t + g·v/q): |∇θ| ≤ g·|v|/(|e|·|q|) = L₅ (the
      argument's gradient is 1/|·|, that of v/q has norm |v|/|q|²), θ(c) by atan2; with
      θ within (b_lo, b_hi) ⊂ (−π, π) either held_candidate's cross products clear it or its
      atan2 keeps the bounds by its margin;
    * the held path's acceleration maximum M(q) = max_s φ(s, q), φ = τ·a = (1 − s)·p̂·d,
      p = (1 − s)·q + s·v: ∂φ/∂q along a unit u is (1 − s)(−p̂·u + (1 − s)·d⊥·u/|p|)
      with |d⊥| = |cross(p, d)|/|p| = |cross(q, v)|/|p|, so |∇φ| ≤ 1 + C/Pm² = L₆ with
      C = |cross(c, v)| + ρ|v| ≥ |cross(q, v)|, and the maximum of L₆-Lipschitz functions is
      L₆-Lipschitz: M(q) ≤ U(c) + L₆ρ, U(c) ≥ M(c) the bound of :func:`_clear`
      (max(0, min(K, |d|))) or, tighter, of :func:`_clear_acc` (the cubic's root from
      above); the minimum a(0) = q̂·d ≥ max(−|d|, a_c(0) − (1 + |v|/|q|)·ρ) (∇(q̂·v) has
      norm ≤ |v|/|q|);
    * the heading rate's magnitude Ω(q) = max_s |cross(q, v)|(1 − s)/(τ|p|²):
      |∇| ≤ (|v|/pm² + 2C/pm³)/τ = L₈ (cross(u, v) ≤ |v|, ∂|p|² = 2(1 − s)·p·u), Ω(c) the
      value at s* (its maximiser) raised by 1e-10 relative for its rounding; kept below
      min(ω_max, −ω_min).

    The tests computed here round too: each is kept by a further margin of the same size,
    millions of times what its rounding can be. NaN fails every comparison: False."""
    if not (rho < math.inf and tv > 0.0 and 0.0 < et <= 1.0 and cross_ok):
        return False
    M = GROUP_MARGIN * tol
    V = math.sqrt(vr * vr + vi * vi)
    dr = vr - cr
    di = vi - ci
    Dc = math.sqrt(dr * dr + di * di)
    A = ca + rho
    Am = ca - rho
    Dm = Dc + rho
    if not (Am > 0.0 and Dc - rho > M * (Dc + 1.0)):
        return False
    ms = M * (A + Dm + V + 1.0)
    if not (max(v_max, Am) - ms > V):
        return False
    # the speed minimum
    inv = 1.0 / Dc
    qd = cr * dr + ci * di
    sm = min(max(-qd * inv * inv, 0.0), 1.0)
    pr = cr + sm * dr
    pi = ci + sm * di
    Pm = math.sqrt(pr * pr + pi * pi) - 1e-12 * (ca + Dc) - rho
    if not (Pm > 0.0 and Pm > min(v_min, A) + ms):
        return False
    # the first step: its speed band and min_speed
    g = 1.0 - et
    er = et * cr + g * vr
    ei = et * ci + g * vi
    s1 = math.sqrt(er * er + ei * ei)
    s1m = s1 - rho
    if not (s1m > 0.0):
        return False
    f = s1 - ca
    L3 = g + 2.0 * (g * Dm + 1e-15 * A) / (s1m + Am)
    mv = M * (A + s1 + rho + abs(a_min * dt) + abs(a_max * dt) + 1.0)
    ok = s1 + rho - v_max < -mv
    ok &= f + L3 * rho - a_max * dt < -mv
    ok &= v_min - s1m < -mv
    ok &= a_min * dt - f + L3 * rho < -mv
    ok &= Am > min_speed + M * (A + 1.0)
    ok &= s1m > min_speed + M * (s1 + rho + 1.0)
    if not ok:
        return False
    # its turn
    zx = er * cr + ei * ci
    zy = ei * cr - er * ci
    th = math.atan2(zy, zx)
    L5 = g * V / (Am * s1m)
    if not (th + L5 * rho < b_hi - M and th - L5 * rho > b_lo + M):
        return False
    # the held path's acceleration
    if not (a_max > 0.0 and a_min < 0.0):
        return False
    ma = M * (A + Dm + 1.0)
    cross = cr * vi - ci * vr
    C = abs(cross) + rho * V + 1e-12 * ca * V
    P2 = Pm * Pm
    K = qd * inv + Dc
    U = max(0.0, min(K, Dc))
    hh = abs((dr * ci - di * cr) * inv)
    if hh > 0.0 and K > 0.0:  # the cubic's root from above, as _clear_acc
        kap = K / hh
        y = min(0.5 * kap, math.sqrt(abs(kap)))
        for _ in range(ROOT_STEPS):
            y2 = y * y
            y = y - (y2 * y + 2.0 * y - kap) / (3.0 * y2 + 2.0)
        y = y * (1.0 + 1e-9)
        y2 = y * y
        res = y2 * y + 2.0 * y - kap
        if res > 1e-12 * (abs(y2 * y) + 2.0 * abs(y) + abs(kap)):
            top = hh * y2 * math.sqrt(y2 + 1.0) * (1.0 + 1e-12)
            U = min(U, max(top, 0.0))
    U += 1e-12 * (ca + Dc + U)
    if not (U + (1.0 + C / P2) * rho < tv * a_max - ma):
        return False
    a0 = qd / ca - 1e-12 * (ca + Dc) - (1.0 + V / Am) * rho
    if not (min(max(a0, -Dm), 0.0) > tv * a_min + ma):
        return False
    # the held path's heading rate
    wl = min(w_max, -w_min)
    ss = min(max(1.0 - V * inv, 0.0), 1.0)
    pr = cr + ss * dr
    pi = ci + ss * di
    r2 = pr * pr + pi * pi
    if not (r2 > 0.0 and wl > 0.0):
        return False
    om = abs(cross) * (1.0 - ss) / (tv * r2) * (1.0 + 1e-10) + 1e-12 * ca * V / (tv * P2)
    L8 = (V / P2 + 2.0 * C / (P2 * Pm)) / tv
    mw = M * (wl + A * V / (tv * P2))
    return om + L8 * rho < wl - mw


PASS_LANES = 4
""":func:`held_search_pruned` runs the per-start passes over a vehicle's starts padded to a
multiple of this many (AVX2's four doubles) with copies of its first start: the service's
26 starts leave two to the vectorised loops' scalar remainder, which costs about as much
as the vector body's six (docs/benchmarks.md, session 15)."""


@numba.njit(**_JIT)
def _pad_starts(q_re, q_im, q_abs, col, pad_re, pad_im, pad_abs):
    """Vehicle ``col``'s starts (S,) into the padded copies (SP,) (SP ≥ S), the rest copies
    of its first start. A start's tests are its own, so a pass decides start j < S as it
    would unpadded, and a copy as the first start: it clears all SP exactly when all S."""
    S = q_re.shape[1]
    for j in range(pad_re.shape[0]):
        jj = j if j < S else 0
        pad_re[j] = q_re[col, jj]
        pad_im[j] = q_im[col, jj]
        pad_abs[j] = q_abs[col, jj]


SEGMENT_MIN = 3
""":func:`held_search_pruned` tries the segment certificate (:func:`_segment_pass`) on a
vehicle's run of in-band points when it has at least this many (fewer: the per-point tests
cost about what the certificate does)..."""

SEGMENT_SPAN = 32.0
"""... and when the disc holding them has a radius below 1/SEGMENT_SPAN of its centre's
speed: on the service's switch ticks the search's first two rounds (runs ~600 and ~60 m/s
long at ~580 m/s) it clears in 1 % and 6 % of the vehicles, its last two (~8 and ~1 m/s)
in 42–45 %."""


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _dist0(pr, pi, dr, di):
    """The distance from 0 to the segment p + s·d, s ∈ [0, 1] (computed)."""
    dd = dr * dr + di * di
    s = -(pr * dr + pi * di) / (dd if dd > 0.0 else 1.0)
    s = min(max(s, 0.0), 1.0)
    xr = pr + s * dr
    xi = pi + s * di
    return math.sqrt(xr * xr + xi * xi)


@numba.njit(**_JIT)
def _run_delta(vc_re, vc_im, t, k0, k1):
    """How far the points vc[k0 … k1, t] lie from the segment between the first and the
    last of them, at most (raised for its rounding; +inf where one is not finite): numpy
    computes the points from one straight segment, so they are off it by a few ulps of
    their division by 1 − e."""
    ar = vc_re[k0, t]
    ai = vc_im[k0, t]
    dr = vc_re[k1, t] - ar
    di = vc_im[k1, t] - ai
    worst = 0.0
    for k in range(k0 + 1, k1):
        x = _dist0(ar - vc_re[k, t], ai - vc_im[k, t], dr, di)
        if not x <= worst:  # NaN too: then no disc holds the points
            worst = x if math.isfinite(x) else math.inf
    scale = abs(ar) + abs(ai) + abs(vc_re[k1, t]) + abs(vc_im[k1, t])
    return worst * (1.0 + 1e-6) + 1e-12 * scale


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _newton(y, kap):
    """One Newton step towards the root of y³ + 2y − κ (from above it stays above)."""
    y2 = y * y
    return y - (y2 * y + 2.0 * y - kap) / (3.0 * y2 + 2.0)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _acc_top(qr, qi, aq, dr, di):
    """(U, |d|, q·d, 1/|d|): an upper bound U of the held path's τ·a maximum from q under
    the reference q + d (max(0, min(K, |d|)), tightened by the cubic's root from above
    where that is sure, as :func:`_group_clear`), raised for its rounding."""
    D = math.sqrt(dr * dr + di * di)
    inv = 1.0 / (D if D > 0.0 else 1.0)
    qd = qr * dr + qi * di
    K = qd * inv + D
    U = max(0.0, min(K, D))
    hh = abs((dr * qi - di * qr) * inv)
    kap = K / (hh if hh > 0.0 else 1.0)
    y = min(0.5 * kap, math.sqrt(abs(kap)))
    # ROOT_STEPS (4) Newton steps, unrolled: a loop here would keep the caller's loop
    # over the starts from vectorising
    y = _newton(_newton(_newton(_newton(y, kap), kap), kap), kap)
    y = y * (1.0 + 1e-9)
    y2 = y * y
    res = y2 * y + 2.0 * y - kap
    sure = (hh > 0.0) & (K > 0.0) & (res > 1e-12 * (abs(y2 * y) + 2.0 * abs(y) + abs(kap)))
    top = max(hh * y2 * math.sqrt(y2 + 1.0) * (1.0 + 1e-12), 0.0)
    U = min(U, top) if sure else U  # a select: the loop stays branch-free
    return U + 1e-12 * (aq + D + U), D, qd, inv


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _segment_pass(
    q_re, q_im, q_abs, mr, mi, R, Vx, tv, et, v_min, v_max, a_min, a_max, w_min, w_max,
    tol, dt,
):  # fmt: skip
    """How many of one vehicle's starts (``q_*`` (S,) contiguous) certainly keep every
    limit, in the first step and held forever (the plain search's exact test, less the
    |v_c| band, which the caller has), for every reference v in the disc |v − m| ≤ R
    (m = (mr, mi)) whose speed is ≤ ``Vx``: a run of a round's points inside it is then
    feasible at once, without a test of each point (:func:`held_search_pruned`; finite
    m, R and Vx). Branch-free: vectorises.

    The held path's tests are :func:`held_candidate`'s with :data:`GROUP_MARGIN` times
    its margins (taken at upper bounds of their scales over the disc), bounded over the
    disc from their values at m by how far they can move (|v − m| ≤ R, |d| ≤ |m − q| + R):

    * the speed maximum max(|q|, |v|) by ``Vx``, below v_max;
    * the path from q to v lies within s·R ≤ R of the path to m (p(s) = q + s(v − q)), so
      its distance from 0 is ≥ Pm = dist(0, [q, m]) − R: the speed minimum keeps
      min(v_min, |q|) by that, and Pm bounds the constants below;
    * a(0) = q̂·v − |q| (τ·a at s = 0; the acceleration's minimum along the path is
      a(0) or 0) within R of its value at m;
    * the acceleration maximum M(v) = max_s φ(s, v), φ = τ·a = (1 − s)·p̂·d: ∂φ/∂v along a
      unit u is (1 − s)(p̂·u + s·d⊥·u/|p|), |d⊥| = |cross(q, v)|/|p|, so |∇_v φ| ≤
      (1 − s)(1 + s·C/Pm²) ≤ 1 + C/(4Pm²) = L (C = |cross(q, m)| + |q|·R ≥ |cross(q, v)|):
      M(v) ≤ U(m) + L·R, U the upper bound of :func:`_acc_top`;
    * the heading rate's magnitude Ω(v) = max_s |cross(q, v)|(1 − s)/(τ|p_v(s)|²) ≤
      C·max_s (1 − s)/|p_v(s)|²/τ, and |p_v(s)| ≥ |p_m(s)| − s·R ≥ |p_m(s)|·Pm/P0
      (P0 = Pm + R ≤ |p_m(s)|), so Ω(v) ≤ C·F(m)·(P0/Pm)²/τ with F(m) = max_s (1 −
      s)/|p_m(s)|² = (1 − s*)/|p_m(s*)|², s* = clip(1 − |m|/|m − q|, 0, 1) (the only
      stationary point), kept below min(ω_max, −ω_min).

    The first step (to e = e_t·q + (1 − e_t)·v, the path's point after Δt) then keeps its
    limits too, so it is not tested: its speed change is the integral of the path's
    acceleration over Δt, inside ((a_min + m_a/τ)·Δt, (a_max − m_a/τ)·Δt) (m_a the
    acceleration's margin), and its speed inside (min(v_min, |q|), v_max) by the held
    speed bounds, so inside the rate band [lo, hi] of :func:`gcs.core.projection.rate_band`
    for a start below v_max (hi ≥ min(v_max, |q| + a_max·Δt) there; a start above v_max
    must return at a_min, which the held path need not: not cleared); its turn is the
    integral of the heading rate, of magnitude below ω_l·Δt·(1 − m) < π (e_t =
    exp(−Δt/τ), the model's). Each by a margin (m_a·Δt/τ, m·ω_l·Δt) kept above 1e-13 of
    the step's speeds and 1e-12 rad, a hundred times and more the few ulps by which
    numpy's first-step test rounds (else nothing clears).

    NaN fails every comparison (a start with a NaN part is not counted)."""
    S = q_re.shape[0]
    M = GROUP_MARGIN * tol
    wl = min(w_max, -w_min)
    # the first step's turn by the heading rate's margin, well above its rounding
    odd = (a_max > 0.0) & (a_min < 0.0) & (wl > 0.0) & (tv > 0.0) & (et > 0.0) & (et < 1.0)
    odd &= (wl * dt < 1.0) & (M * wl * dt > 1e-12 * (1.0 + wl * dt))
    step = abs(a_min * dt) + abs(a_max * dt)
    Vm = math.sqrt(mr * mr + mi * mi)
    n = 0
    for j in range(S):
        qr = q_re[j]
        qi = q_im[j]
        aq = q_abs[j]
        ok = odd & (qr - qr == 0.0) & (qi - qi == 0.0) & (aq - aq == 0.0) & (aq < v_max)
        dr = mr - qr
        di = mi - qi
        U, Dm, qd, inv = _acc_top(qr, qi, aq, dr, di)
        Dx = Dm + R
        ms = M * (aq + Dx + Vx + 1.0)
        ok &= Vx < v_max - ms
        # the held paths' distance from 0 (the path to m's, as _dist0 with 1/|d| known)
        sm = min(max(-qd * inv * inv, 0.0), 1.0)
        pr = qr + sm * dr
        pi = qi + sm * di
        Pm = math.sqrt(pr * pr + pi * pi) - R - 1e-12 * (aq + Vx)
        ok &= (Pm > 0.0) & (Pm > min(v_min, aq) + ms)
        # the acceleration's margin, over Δt, well above the first step's rounding
        ma = M * (aq + Dx + 1.0)
        ok &= ma * dt > 1e-13 * tv * (aq + Vx + step)
        # the held path's acceleration at s = 0 (τ units): q·d/|q| − R > tv·a_min + ma,
        # times |q| > 0
        a0 = qd - (R + 1e-12 * (aq + Dx)) * aq
        ok &= (aq > 0.0) & (a0 > (tv * a_min + ma) * aq) & (tv * a_min + ma < 0.0)
        # its maximum: U + (1 + C/(4Pm²))·R < tv·a_max − ma, times 4Pm² > 0
        cross = abs(qr * mi - qi * mr)
        C = cross + aq * R + 1e-12 * aq * Vx
        P2 = Pm * Pm
        ok &= (U + R - (tv * a_max - ma)) * (4.0 * P2) + C * R < 0.0
        # the heading rate: C·F(m)·(P0/Pm)²/τ < wl − mw, F(m) = (1 − s*)/|p(s*)|² at
        # s* = clip(1 − |m|/|d|), times τ·Pm²·|p(s*)|² > 0
        ss = min(max(1.0 - Vm * inv, 0.0), 1.0)
        pr = qr + ss * dr
        pi = qi + ss * di
        r2 = pr * pr + pi * pi
        P0 = Pm + R
        left = C * (1.0 - ss) * (1.0 + 1e-10) * (P0 * P0)
        right = (wl * tv * P2 - M * (wl * tv * P2 + aq * Vx)) * r2
        ok &= (r2 > 0.0) & (left < right)
        n += np.int64(ok)
    return n


@numba.njit(**_JIT)
def _run_disc(vc_re, vc_im, t, k0, k1):
    """(m_re, m_im, R, Vx) of the points vc[k0 … k1, t] (k1 > k0): the disc about the
    middle of the segment between the first and the last, of radius half its length plus
    how far any point lies off it (:func:`_run_delta`), holds every point, and Vx bounds
    their speeds (|v| is convex: the ends' largest, plus that distance)."""
    ar = vc_re[k0, t]
    ai = vc_im[k0, t]
    br = vc_re[k1, t]
    bi = vc_im[k1, t]
    delta = _run_delta(vc_re, vc_im, t, k0, k1)
    R = 0.5 * math.sqrt((br - ar) ** 2 + (bi - ai) ** 2) * (1.0 + 1e-12) + delta
    Vx = max(math.sqrt(ar * ar + ai * ai), math.sqrt(br * br + bi * bi)) + delta
    return 0.5 * (ar + br), 0.5 * (ai + bi), R, Vx


@numba.njit(**_JIT)
def held_search_pruned(
    q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
    w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status, centre, rho, stats,
):  # fmt: skip
    """:func:`held_search` (the same arguments, and the same stop, status and hints but
    for the case below) with a segment certificate and a group test first: a candidate
    whose every start :func:`_group_clear` clears at once (the vehicle's disc
    ``centre``/``rho`` (n,), filled on first use where ``centre`` is −1,
    :func:`_group_disc`) is feasible for sure, without a start's own test. Only a sure
    answer is taken (a start it clears passes held_candidate's test), and a candidate's
    flag does not depend on which starts are tested, so the results are held_search's.
    Within a call a vehicle stops trying the group test at its first failure (its later
    points are nearer the end of the feasible run, where one start's margin is small).
    ``stats`` (2,) or (5,) int64, added to: candidates cleared by the group test, starts
    given to the per-start passes (:func:`_clear`); with five, also the segment
    certificates tried, those whose first start passed, and the points they cleared. The
    passes run over the vehicle's starts padded to a multiple of :data:`PASS_LANES`
    (:func:`_pad_starts`, copied once per vehicle): the same flags for its S starts, 4–10 %
    less time on the switch ticks (docs/benchmarks.md, session 15, "after the switch").

    Before a vehicle's points, the segment certificate (:func:`_segment_pass`): where its
    run of in-band points from ``begin`` has :data:`SEGMENT_MIN` or more, a disc holding
    them all (:func:`_run_disc`) is tested for the start that broke its last candidate
    alone, then for all of them; where every start keeps every limit over the disc, the
    whole run is feasible and the search goes on at its end (the band stops it there).
    Its held-path tests keep three times held_candidate's margins, and the first step,
    which it does not test, follows from them with margins of 3e-9·Δt/τ_v of the speeds
    (6e-12 in the service), not held_candidate's 1e-9: so it may clear a point that
    held_search leaves undecided (status 2, its first step within 1e-9 of a band) and
    that the exact evaluation the caller then makes finds feasible (the search resumes
    after it): the caller's runs are held_search's in every case
    (``tests/test_held_segment.py``; on the service's switch ticks it clears ~40 % of
    rounds 3–4's points, docs/benchmarks.md, session 17)."""
    _search_pruned(
        q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
        w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status, centre, rho, stats,
        False,
    )  # fmt: skip


@numba.njit(**_JIT)
def held_search_top(
    q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
    w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status, centre, rho, stats,
):  # fmt: skip
    """:func:`held_search_pruned` the other way round: each vehicle's points from
    ``begin`` in order up to the first that keeps every limit for sure (status 0, or 1
    where none does: ``stop`` is then K) or that it cannot decide (status 2, as there).
    A point outside the speed band, or one that breaks a limit, is passed over; every
    point tries the start that broke the vehicle's last candidate first (a point past the
    end of the feasible run usually breaks from it, at the cost of one start). No segment
    certificate (the first feasible point ends the call). The caller gives a round's points
    highest first, so that ``stop`` counts those above its highest feasible one: where a
    vehicle's feasible points are the ones up to some J, the run :func:`held_search_pruned`
    finds from the lowest, for one feasible test instead of a test of each
    (:func:`gcs.core.robust._segment_search`)."""
    _search_pruned(
        q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
        w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status, centre, rho, stats,
        True,
    )  # fmt: skip


@numba.njit(**_JIT)
def _search_pruned(
    q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e, v_min, v_max, a_min, a_max,
    w_min, w_max, tol, dt, min_speed, rows, begin, hint, stop, status, centre, rho, stats,
    top,
):  # fmt: skip
    """:func:`held_search_pruned` (``top`` False) and :func:`held_search_top` (True)."""
    K = vc_re.shape[0]
    S = q_re.shape[1]
    b_hi, b_lo, cross_ok, c_hi, s_hi, c_lo, s_lo = _turn_bounds(w_min, w_max, dt)
    none = np.zeros(S, dtype=np.uint8)
    SP = -(-S // PASS_LANES) * PASS_LANES
    clear = np.empty(SP, dtype=np.uint8)
    work = np.empty((ACC_WORK_ROWS, SP))
    pad_re = np.empty(SP)
    pad_im = np.empty(SP)
    pad_abs = np.empty(SP)
    padded = -1  # the vehicle whose starts the padded copies hold
    for r in range(rows.shape[0]):
        t = rows[r]
        col = cols[t]
        st = np.uint8(0)
        k = begin[t]
        group = True
        kb = k  # the vehicle's run of in-band points from k
        while kb < K and not band_bad[kb, t] and not top:
            kb += 1
        if kb - k >= SEGMENT_MIN:
            mr, mi, R, Vx = _run_disc(vc_re, vc_im, t, k, kb - 1)
            h = hint[col]
            if stats.shape[0] > 2:
                stats[2] += 1
            # only a short run (a round's last points: one as long as its speed over
            # SEGMENT_SPAN seldom clears) and the start that broke the vehicle's last
            # candidate first (alone), then all
            short = math.sqrt(mr * mr + mi * mi) > R * SEGMENT_SPAN
            if short and math.isfinite(mr + mi + R + Vx) and _segment_pass(
                q_re[col, h : h + 1], q_im[col, h : h + 1], q_abs[col, h : h + 1], mr, mi, R,
                Vx, tau[t], e[t], v_min, v_max, a_min, a_max, w_min, w_max, tol, dt,
            ):  # fmt: skip
                if padded != col:
                    _pad_starts(q_re, q_im, q_abs, col, pad_re, pad_im, pad_abs)
                    padded = col
                if stats.shape[0] > 2:
                    stats[3] += 1
                if (
                    _segment_pass(
                        pad_re, pad_im, pad_abs, mr, mi, R, Vx, tau[t], e[t], v_min, v_max,
                        a_min, a_max, w_min, w_max, tol, dt,
                    )
                    == SP
                ):  # fmt: skip
                    if stats.shape[0] > 2:
                        stats[4] += kb - k
                    k = kb  # every point before kb feasible
        if top:
            st = np.uint8(1)  # until a feasible point is found
        while k < K:
            if band_bad[k, t]:
                if top:
                    k += 1
                    continue
                st = np.uint8(1)
                break
            vr = vc_re[k, t]
            vi = vc_im[k, t]
            if group:
                if centre[col] < 0:
                    _group_disc(q_re, q_im, col, centre, rho)
                jc = centre[col]
                if _group_clear(
                    q_re[col, jc], q_im[col, jc], q_abs[col, jc], rho[col], vr, vi, tau[t],
                    e[t], v_min, v_max, a_min, a_max, w_min, w_max, tol, dt, min_speed,
                    cross_ok, b_hi, b_lo,
                ):  # fmt: skip
                    stats[0] += 1
                    if top:
                        st = np.uint8(0)
                        break
                    k += 1
                    continue
                group = False
            first = hint[col]
            flag = np.uint8(0)
            j = first
            alone = top or k == begin[t]  # the hint's start alone first
            if alone:
                flag, j = held_candidate(
                    q_re, q_im, q_abs, col, vr, vi, tau[t], v_min, v_max, a_min, a_max,
                    w_min, w_max, tol, True, e[t], dt, min_speed, first, 1, none,
                )  # fmt: skip
            if flag != 1:
                stats[1] += S
                if padded != col:
                    _pad_starts(q_re, q_im, q_abs, col, pad_re, pad_im, pad_abs)
                    padded = col
                n, n2 = _clear(
                    pad_re, pad_im, pad_abs, vr, vi, tau[t], v_min, v_max, a_min, a_max, w_min,
                    w_max, tol, e[t], dt, min_speed, cross_ok, c_hi, s_hi, c_lo, s_lo, clear,
                )  # fmt: skip
                if n2:
                    n += _clear_acc(
                        pad_re, pad_im, pad_abs, vr, vi, tau[t], a_min, a_max, tol, clear, work
                    )
                if n < SP:
                    if alone:
                        clear[first] = 1
                    f2, j = held_candidate(
                        q_re, q_im, q_abs, col, vr, vi, tau[t], v_min, v_max, a_min, a_max,
                        w_min, w_max, tol, True, e[t], dt, min_speed, first, S, clear,
                    )  # fmt: skip
                    flag = f2 if f2 == 1 or flag == 0 else flag
            if flag == 1:
                hint[col] = j
                if top:
                    k += 1
                    continue
                st = np.uint8(1)
                break
            if flag == 2:
                st = np.uint8(2)
                break
            if top:
                st = np.uint8(0)
                break
            k += 1
        stop[t] = k
        status[t] = st
