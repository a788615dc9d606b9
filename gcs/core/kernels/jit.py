"""The control step's hot loops compiled with numba (optional: ``pip install '.[fast]'``).

Each kernel is one pass over rows or vehicles that does what several whole-array numpy
calls do in :mod:`gcs.core.history`, :mod:`gcs.core.consensus`,
:mod:`gcs.core.projection` and :mod:`gcs.core.inversion`, without their temporaries and
their per-call cost (2–5 µs each, 30–40 calls per step). Those numpy functions are the
reference; every kernel performs the *same* IEEE operations in the same order, so the
results are identical to the last bit (``tests/test_kernels.py``). What makes that hold:

* only +, −, ×, ÷ and sqrt (correctly rounded on both sides) and ``hypot`` (libm on both
  sides); no ``arctan2``, ``abs(complex)`` or complex division, whose numpy versions use
  SIMD code (SVML on AVX-512) or Smith's reciprocal that libm and numba do not
  reproduce: the numpy references are written with the same real operations;
* no fused multiply-add: numba emits separate ``fmul``/``fadd`` without ``fastmath``
  (not set here), as numpy's element-wise ufuncs compute;
* sums in row order, starting from 0.0: the numpy reference sums with ``bincount``.

Only the sign of a zero may differ (0.0 + (−0.0)); ``==`` does not see it.

One kernel is not a reproduction: :func:`robust_scan` only *selects* which transitions of
the timing-robust projection numpy must evaluate (it needs complex abs and angle, whose
numpy bits libm does not give), with margins far above rounding; the results are numpy's
(``tests/test_robust_equivalence.py``). :func:`held_scan` is another: it decides, with
margins, the hold-safe search's candidates it can (:func:`gcs.core.holdsafe.held_breaks`),
numpy the others (``tests/test_hold_safe_equivalence.py``); the hold-safe search itself,
one compiled search per vehicle on the same tests, is :mod:`gcs.core.kernels.held`
(re-exported here: ``held_search``, ``held_search_pruned``, ``held_search_top``,
``held_candidate``, ``step_scan``). Around numpy's
complex abs and angle, which stay numpy's, the timing-robust projection's other steps are
reproductions again: the starts' velocities (:func:`start_velocities`), the flagged
starts' worst excesses (:func:`excess_max`), a shrinking round's bound updates
(:func:`tighten`) and the search's candidates (:func:`band_split`), each with its numpy
kept as oracle in ``tests/test_robust_equivalence.py`` or
``tests/test_hold_safe_equivalence.py``; so are a shrinking round's steps
(:func:`round_point` … :func:`round_bounds`, ``tests/test_rounds_jit.py``).

The exception to the first two rules: :func:`rounds_run`, the shrinking rounds in one
call, reproduces numpy's complex arithmetic itself, as numpy's AVX2 loops compute it
(:func:`cmul` with one product of each part fused by an explicit :func:`fma`,
:func:`cabs`, :func:`cdiv`, :func:`cexp_i`; cos and atan2 are libm's on both sides). That
is numpy's choice of code, not IEEE's, so it is used only where a probe
(:func:`gcs.core.robust._complex_ops_exact`, through :func:`complex_ops`) finds these
numpy's to the bit on this machine; where all but atan2 are (numpy's arctan2 is SVML's on
AVX-512), the same rounds run as a generator (:func:`rounds_steps`) that hands each batch
of angles to numpy's arctan2; elsewhere the rounds' complex arithmetic stays numpy's.
The reproductions divide by zero as IEEE does (``error_model="numpy"``).

``cache=True`` keeps the compiled code next to this file (``__pycache__``; numba falls
back to a user cache directory when that is not writable), so only the first process on a
machine compiles (about 3 s for the whole set); later processes load it in milliseconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core.extending import intrinsic

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_IEEE = {**_JIT, "error_model": "numpy"}
"""For the reproductions of numpy's complex arithmetic: a division by zero gives IEEE's
inf or NaN, as numpy's does, instead of raising."""


@numba.njit(**_JIT)
def _max(a, b):
    """np.maximum for two floats (NaN propagates)."""
    return a if (a > b or math.isnan(a)) else b


@numba.njit(**_JIT)
def _min(a, b):
    """np.minimum for two floats (NaN propagates)."""
    return a if (a < b or math.isnan(a)) else b


@numba.njit(**_JIT)
def consensus(
    reads, row_off, frame_mode, fvel, times, frame, k1, c, starts, weights, coupling_d, vnow,
    k3, bias, u,
):  # fmt: skip
    """:func:`gcs.core.consensus.row_values_t` + :func:`consensus_command_t`: u (n, 3).

    ``reads`` (E, 6); ``row_off`` (E, 3) the senders' formation offsets; the frame added
    to them: ``frame_mode`` 0 none, 1 ``fvel[j]·times[r]`` (one reference segment:
    :meth:`ReferenceTrajectory.frame`), 2 ``frame[r, j]`` (precomputed). ``starts`` (n,)
    each receiver's first row, ``weights`` (E,), ``coupling_d``, ``vnow`` (n, 3), ``bias``
    (1 or n, 3). Each receiver's three sums run over its rows in order, from 0.0.
    """
    n = starts.shape[0]
    total = reads.shape[0]
    one_bias = bias.shape[0] == 1
    acc = np.empty(3)
    own = np.empty(3)
    for i in range(n):
        r0 = starts[i]
        r1 = starts[i + 1] if i + 1 < n else total
        bi = 0 if one_bias else i
        acc[:] = 0.0
        for r in range(r0, r1):
            w = weights[r]
            for j in range(3):
                off = row_off[r, j]
                if frame_mode == 1:
                    off = off + fvel[j] * times[r]
                elif frame_mode == 2:
                    off = off + frame[r, j]
                y = k1 * reads[r, j]
                y += c * reads[r, j + 3]
                y -= off * k1
                if r == r0:
                    own[j] = y
                acc[j] += y * w
        for j in range(3):
            val = acc[j] - own[j] * coupling_d[i, j]
            val -= k3 * vnow[i, j]
            val += bias[bi, j]
            u[i, j] = val


@numba.njit(**_JIT)
def tangential_step(
    v,
    u,
    g,
    g_scalar,
    v_min,
    v_max,
    a_min,
    a_max,
    cos_lo,
    sin_lo,
    cos_hi,
    sin_hi,
    cos_mid,
    sin_mid,
    eps,
    dt,
    out,
    changed,
):
    """:func:`gcs.core.projection.project_tangential` with the wedge (scalar sector bounds
    ang_lo ≤ 0 ≤ ang_hi, span < π), per vehicle: out (n, 2), changed (n,).

    ``g`` (n,) or, with ``g_scalar``, ``g[0]`` for every vehicle; ``cos_*``/``sin_*`` the
    real and imaginary parts of the rays e^{iβ} and of e^{−iμ}
    (:func:`gcs.core.projection._wedge_rays`). The operations of
    :func:`gcs.core.projection._tangential_wedge`, in its order.

    The libm calls (``np.hypot``: |v|, |w|) are made only where their bits matter. A
    vehicle inside the sector whose |w| lies clearly inside the band of its |v| keeps
    u: decided from sqrt(x² + y²), within 1e-12 relative (+1e-140) of hypot (which
    it is to a few ulp), since the band's ends are monotone in |v| (rounding is);
    NaN and overflow fail that test and take the exact path.
    """
    for i in range(v.shape[0]):
        gi = g[0] if g_scalar else g[i]
        vx = v[i, 0]
        vy = v[i, 1]
        ux = u[i, 0]
        uy = u[i, 1]
        wx = ux * gi + vx
        wy = uy * gi + vy
        qx = wx * vx + wy * vy
        qy = wy * vx - wx * vy
        in_sector = (
            (cos_lo * qy - sin_lo * qx >= 0.0)
            and (qx * sin_hi - qy * cos_hi >= 0.0)
            and (qx * cos_mid - qy * sin_mid >= 0.0)
        )
        if in_sector:
            sa = math.sqrt(vx * vx + vy * vy)
            ra = math.sqrt(wx * wx + wy * wy)
            m = 1e-12 * (sa + ra) + 1e-140
            s_hi = sa + m
            s_lo = sa - m
            lo_top = _min(_max(v_min, s_hi + a_min * dt), s_hi + a_max * dt)
            hi_bottom = _max(_min(v_max, s_lo + a_max * dt), s_lo + a_min * dt)
            if ra - m > lo_top and ra + m < hi_bottom:
                out[i, 0] = ux
                out[i, 1] = uy
                changed[i] = False
                continue
        speed = np.hypot(vx, vy)
        reach_lo = speed + a_min * dt
        reach_hi = speed + a_max * dt
        lo = _min(_max(v_min, reach_lo), reach_hi)
        hi = _max(_min(v_max, reach_hi), reach_lo)
        # |w| (a libm call) only where it is used: the band test inside the sector and
        # the radial projection; outside the sector the boundary ray replaces it
        rho = np.hypot(wx, wy) if in_sector else 0.0
        if in_sector and rho <= hi and rho >= lo:
            out[i, 0] = ux
            out[i, 1] = uy
            changed[i] = False
            continue
        undefined = speed < eps
        if undefined and not in_sector:
            rho = np.hypot(wx, wy)
        sp = 1.0 if undefined else speed
        hx = vx / sp
        hy = vy / sp
        if in_sector or undefined:
            if rho > 0:
                dx = wx / rho
                dy = wy / rho
            elif undefined:
                dx = 1.0
                dy = 0.0
            else:
                dx = hx
                dy = hy
            radial = rho
        else:
            if qx * sin_mid + qy * cos_mid >= 0.0:
                rx, ry = cos_hi, sin_hi
            else:
                rx, ry = cos_lo, sin_lo
            dx = hx * rx - hy * ry
            dy = hx * ry + hy * rx
            radial = wx * dx + wy * dy
        r_new = _min(_max(radial, lo), hi)
        nx = (r_new * dx - vx) / gi
        ny = (r_new * dy - vy) / gi
        out[i, 0] = nx
        out[i, 1] = ny
        changed[i] = nx != ux or ny != uy


@numba.njit(**_JIT)
def vertical_step(zdot, uz, zd_min, zd_max, zdd_min, zdd_max, A, B, dt, out, changed):
    """:func:`gcs.core.projection.project_vertical` per vehicle: out (n,), changed (n,)."""
    for i in range(zdot.shape[0]):
        x = zdot[i]
        reach_lo = x + zdd_min * dt
        reach_hi = x + zdd_max * dt
        lo = _min(_max(zd_min, reach_lo), reach_hi)
        hi = _max(_min(zd_max, reach_hi), reach_lo)
        base = A[i] * x
        u_hi = (hi - base) / B[i]
        u_lo = (lo - base) / B[i]
        o = _min(_max(uz[i], u_lo), u_hi)
        out[i] = o
        changed[i] = o != uz[i]


@numba.njit(**_JIT)
def invert(u, state, tv, ratio, tz, v_min, v_max, refs, outside):
    """:class:`gcs.core.inversion.Inversion` and the controller's speed-band flag:
    refs (n, 3) = (v_x + τ_v u_x, v_y + τ_v u_y, (z + (τ_z/τ_ż) ż) + τ_z u_z), outside (n,)
    = |v_c| ∉ [v_min, v_max]. ``tv``, ``ratio``, ``tz`` (n,).

    The flag needs |v_c| (``np.hypot``, libm) only near the band's edges: a² + b² more
    than a relative 1e-9 inside (v_min², v_max²) puts hypot(a, b) (error < 1 ulp)
    strictly inside [v_min, v_max], more than 1e-9 outside it strictly outside (a² + b²
    errs by under 2 ulp; the bounds keep clear of overflow and underflow); NaN, ±inf
    and the rest take hypot."""
    lo2 = max(v_min * v_min * (1.0 + 1e-9), 1e-190) if v_min > 0 else -1.0
    hi2 = v_max * v_max * (1.0 - 1e-9) if 0.0 < v_max < 1e150 else -1.0
    below = v_min * v_min * (1.0 - 1e-9) if 1e-95 < v_min < 1e150 else -1.0
    above = v_max * v_max * (1.0 + 1e-9) if 1e-95 < v_max < 1e150 else np.inf
    for i in range(u.shape[0]):
        a = state[i, 3] + tv[i] * u[i, 0]
        b = state[i, 4] + tv[i] * u[i, 1]
        refs[i, 0] = a
        refs[i, 1] = b
        refs[i, 2] = (state[i, 2] + ratio[i] * state[i, 5]) + tz[i] * u[i, 2]
        s2 = a * a + b * b
        inside = (s2 > lo2) & (s2 < hi2)  # & and |, not branches: in or out is random
        out = (s2 < below) | ((s2 > above) & (s2 < np.inf))
        if inside | out:
            outside[i] = out
        else:
            vc = np.hypot(a, b)
            outside[i] = vc < v_min or vc > v_max


@numba.njit(**_JIT)
def robust_scan(
    sv_re, sv_im, e, f_re, f_im, hold, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
    heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
):  # fmt: skip
    """The pre-test of :meth:`gcs.core.robust._Transitions.excess`: which starts of which
    vehicles can hold a vehicle's worst excess of a bound, if it is positive: flags (S, k)
    uint8 (bit 1 speed above, 2 below, 4 heading above, 8 below).

    Not bit for bit, on purpose: numpy's complex abs and angle are SIMD code that libm
    does not reproduce, so this only selects, with margins far above rounding, and the
    selected starts are evaluated exactly by numpy. A start is selected for a bound when
    its approximate worst excess (over its ``hold`` transitions) is above minus its
    margin and within two margins of the vehicle's approximate worst over all starts.

    ``sv_re``, ``sv_im`` (S, k) the starts' velocities, ``e`` (k,), ``f_re``, ``f_im``
    (k,) (1 − e)·v_c; ``a_*_dt`` the acceleration limits times Δt; ``margin`` relative
    (of the speeds) on the speed bounds; ``heading``: test the heading bounds by cross
    products (else select every start that moves); (c, s) cos and sin of the heading
    bounds ``b_hi``, ``b_lo`` (rad a step); ``heading_tol`` the relative margin of
    :data:`gcs.core.robust.HEADING_TOL`, also the margin (rad) on the angles, computed
    (atan2) only where the cross product cannot rule out an excess; a transition turning
    by about π (either side of atan2's cut) selects its start. NaN selects. The
    inner loops run over the vehicles, branch-free where it matters, so they vectorise.
    """
    if hold == 1:
        return _scan_one(
            sv_re, sv_im, e, f_re, f_im, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
            heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
        )  # fmt: skip
    return scan_general(
        sv_re, sv_im, e, f_re, f_im, hold, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
        heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
    )  # fmt: skip


@numba.njit(**_JIT)
def scan_general(
    sv_re, sv_im, e, f_re, f_im, hold, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
    heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
):  # fmt: skip
    """:func:`robust_scan` for any ``hold``, as it was written first (its oracle for
    ``hold`` 1, ``tests/test_rounds_jit.py``)."""
    S, k = sv_re.shape
    slow = min_speed * (1.0 - 1e-9)
    da = abs(a_min_dt) + abs(a_max_dt) + 1.0
    x0 = np.empty(k)
    y0 = np.empty(k)
    s0 = np.empty(k)
    ex = np.full((4, S, k), -np.inf)
    tl = np.zeros((S, k))
    force = np.zeros((S, k), dtype=np.uint8)  # selected whatever the others are
    turn = np.zeros((S, k), dtype=np.uint8)  # may exceed a heading bound: angles below
    # pass 1, vectorised over the vehicles: speeds, and the heading bounds' cross test
    for j in range(S):
        for i in range(k):
            x0[i] = sv_re[j, i]
            y0[i] = sv_im[j, i]
            s0[i] = math.sqrt(x0[i] * x0[i] + y0[i] * y0[i])
        for _ in range(hold):
            for i in range(k):
                xa = x0[i]
                ya = y0[i]
                sa = s0[i]
                x1 = e[i] * xa + f_re[i]
                y1 = e[i] * ya + f_im[i]
                s1 = math.sqrt(x1 * x1 + y1 * y1)
                reach_lo = sa + a_min_dt
                reach_hi = sa + a_max_dt
                lo = min(max(v_min, reach_lo), reach_hi)
                hi = max(min(v_max, reach_hi), reach_lo)
                tol = margin * (sa + s1 + da)
                tl[j, i] = tol if tol > tl[j, i] else tl[j, i]
                over = s1 - hi
                under = lo - s1
                ex[0, j, i] = over if over > ex[0, j, i] else ex[0, j, i]
                ex[1, j, i] = under if under > ex[1, j, i] else ex[1, j, i]
                nan = math.isnan(over) or math.isnan(under) or math.isnan(tol)
                force[j, i] |= np.uint8(3 * nan)
                moving = not (sa <= slow or s1 <= slow)
                zx = x1 * xa + y1 * ya
                zy = y1 * xa - x1 * ya
                thr = -heading_tol * (sa * s1)
                up = not (zy * c_hi - zx * s_hi <= thr) or not heading
                down = not (zx * s_lo - zy * c_lo <= thr) or not heading
                turn[j, i] |= np.uint8(4 * (moving and up)) | np.uint8(8 * (moving and down))
                x0[i] = x1
                y0[i] = y1
                s0[i] = s1
    # pass 2, the few starts whose turns may exceed a heading bound: their angles
    for j in range(S):
        for i in range(k):
            if turn[j, i] == 0:
                continue
            xa = sv_re[j, i]
            ya = sv_im[j, i]
            sa = math.sqrt(xa * xa + ya * ya)
            for _ in range(hold):
                x1 = e[i] * xa + f_re[i]
                y1 = e[i] * ya + f_im[i]
                s1 = math.sqrt(x1 * x1 + y1 * y1)
                if not (sa <= slow or s1 <= slow):
                    zx = x1 * xa + y1 * ya
                    zy = y1 * xa - x1 * ya
                    thr = -heading_tol * (sa * s1)
                    up = not (zy * c_hi - zx * s_hi <= thr) or not heading
                    down = not (zx * s_lo - zy * c_lo <= thr) or not heading
                    if up or down:
                        d = math.atan2(zy, zx)
                        if math.isnan(d) or (zx < 0.0 and not (abs(zy) > -thr)):
                            # NaN, or a half turn: numpy's angle may be +π or −π; the
                            # start is selected, and kept out of the others' maximum
                            force[j, i] |= np.uint8(4 * up) | np.uint8(8 * down)
                        else:
                            if up and d - b_hi > ex[2, j, i]:
                                ex[2, j, i] = d - b_hi
                            if down and b_lo - d > ex[3, j, i]:
                                ex[3, j, i] = b_lo - d
                xa = x1
                ya = y1
                sa = s1
    # pass 3: per vehicle and bound, the starts near its approximate worst: the maxima
    # over the starts first (each in the starts' order), then the flags, both with the
    # vehicles innermost, as the arrays lie (a vehicle at a time strode through them)
    t_row = np.zeros(k)
    top = np.full((4, k), -np.inf)
    for j in range(S):
        for i in range(k):
            t_row[i] = _max(t_row[i], tl[j, i])
        for b in range(4):
            for i in range(k):
                top[b, i] = _max(top[b, i], ex[b, j, i])
    count = 0
    for j in range(S):
        for i in range(k):
            f = force[j, i]
            for b in range(4):
                tb = t_row[i] if b < 2 else heading_tol
                t = tl[j, i] if b < 2 else heading_tol
                x = ex[b, j, i]
                if not (x <= -t) and not (x < top[b, i] - 2.0 * tb):
                    f |= np.uint8(1 << b)
            flags[j, i] = f
            count += f != 0
    # np.nonzero(flags), in its order
    j_idx = np.empty(count, dtype=np.int64)
    r_idx = np.empty(count, dtype=np.int64)
    c = 0
    for j in range(S):
        for i in range(k):
            if flags[j, i] != 0:
                j_idx[c] = j
                r_idx[c] = i
                c += 1
    return j_idx, r_idx


@numba.njit(**_JIT)
def _one_step(xa, ya, e, f_re, f_im, v_min, v_max, a_min_dt, a_max_dt, margin, da):
    """One start's transition for :func:`_scan_one`: (x1, y1, |start|, |end|, speed
    excess above, below, their margin), the operations of :func:`scan_general`."""
    sa = math.sqrt(xa * xa + ya * ya)
    x1 = e * xa + f_re
    y1 = e * ya + f_im
    s1 = math.sqrt(x1 * x1 + y1 * y1)
    reach_lo = sa + a_min_dt
    reach_hi = sa + a_max_dt
    lo = min(max(v_min, reach_lo), reach_hi)
    hi = max(min(v_max, reach_hi), reach_lo)
    tol = margin * (sa + s1 + da)
    return x1, y1, sa, s1, s1 - hi, lo - s1, tol


@numba.njit(**_JIT)
def _scan_one(
    sv_re, sv_im, e, f_re, f_im, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
    heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
):  # fmt: skip
    """:func:`robust_scan` for ``hold`` 1 (the hold-safe projection's rounds), the same
    flags with a fraction of its memory traffic: a start has one transition, so one pass
    (two loops a start row: the values, then the tests on them, each with few arrays, so
    they vectorise) computes each start's speed excesses, margin, NaN and turn tests,
    keeps the vehicles' maxima as it goes (no value kept is NaN: the maxima are those of
    :func:`_max`) and marks in ``flags`` the few starts a flag can concern (bit 32: an
    excess above minus its margin, which a speed bit needs, every other start's speed bits
    being 0; bit 16: a turn the cross products cannot rule out). Then, for the marked
    starts only, the same values again, the turns' angles and the flags (a start with no
    turn to test has the heading bits of an excess of −inf: 0 unless the tolerance is
    not finite, then each such start takes them)."""
    S, k = sv_re.shape
    slow = min_speed * (1.0 - 1e-9)
    da = abs(a_min_dt) + abs(a_max_dt) + 1.0
    nohead = not heading
    t_row = np.zeros(k)
    top = np.full((4, k), -np.inf)
    n_mark = 0
    top0 = np.full(k, -np.inf)
    top1 = np.full(k, -np.inf)
    ov = np.empty(k)
    un = np.empty(k)
    tl = np.empty(k)
    fl = np.empty(k, dtype=np.uint8)
    for j in range(S):
        for i in range(k):
            xa = sv_re[j, i]
            ya = sv_im[j, i]
            sa = math.sqrt(xa * xa + ya * ya)
            x1 = e[i] * xa + f_re[i]
            y1 = e[i] * ya + f_im[i]
            s1 = math.sqrt(x1 * x1 + y1 * y1)
            reach_lo = sa + a_min_dt
            reach_hi = sa + a_max_dt
            lo = min(max(v_min, reach_lo), reach_hi)
            hi = max(min(v_max, reach_hi), reach_lo)
            tol = margin * (sa + s1 + da)
            over = s1 - hi
            under = lo - s1
            nan = math.isnan(over) | math.isnan(under) | math.isnan(tol)
            moving = (not (sa <= slow)) & (not (s1 <= slow))
            zx = x1 * xa + y1 * ya
            zy = y1 * xa - x1 * ya
            thr = -heading_tol * (sa * s1)
            up = (not (zy * c_hi - zx * s_hi <= thr)) | nohead
            down = (not (zx * s_lo - zy * c_lo <= thr)) | nohead
            turn = moving & (up | down)
            ov[i] = over
            un[i] = under
            tl[i] = tol
            fl[i] = np.uint8(3) * np.uint8(nan) | np.uint8(16) * np.uint8(turn)
        for i in range(k):
            tol = tl[i]
            over = ov[i]
            under = un[i]
            tol = tol if tol > 0.0 else 0.0
            over = over if over > -np.inf else -np.inf
            under = under if under > -np.inf else -np.inf
            t_row[i] = tol if tol > t_row[i] else t_row[i]
            top0[i] = over if over > top0[i] else top0[i]
            top1[i] = under if under > top1[i] else top1[i]
            near = (not (over <= -tol)) | (not (under <= -tol))
            f = fl[i]
            flags[j, i] = f | np.uint8(32) * np.uint8(near)
            n_mark += np.int64((f >= 16) | near)
    for i in range(k):
        top[0, i] = top0[i]
        top[1, i] = top1[i]
    # the marked starts' rows and vehicles (not one index: its division by k cost ~5 ns
    # a mark in the two passes below, ~6,000 marks in a first round after a switch)
    mj = np.empty(n_mark, dtype=np.int64)
    mi = np.empty(n_mark, dtype=np.int64)
    p = 0
    if n_mark:
        for j in range(S):
            for i in range(k):
                if flags[j, i] >= 16:
                    mj[p] = j
                    mi[p] = i
                    p += 1
    # the turns the cross products could not rule out: their angles
    h_ex = np.full((n_mark, 2), -np.inf)
    for p in range(n_mark):
        j = mj[p]
        i = mi[p]
        if not flags[j, i] & np.uint8(16):
            continue
        xa = sv_re[j, i]
        ya = sv_im[j, i]
        x1, y1, sa, s1, _, _, _ = _one_step(
            xa, ya, e[i], f_re[i], f_im[i], v_min, v_max, a_min_dt, a_max_dt, margin, da
        )
        zx = x1 * xa + y1 * ya
        zy = y1 * xa - x1 * ya
        thr = -heading_tol * (sa * s1)
        up = not (zy * c_hi - zx * s_hi <= thr) or not heading
        down = not (zx * s_lo - zy * c_lo <= thr) or not heading
        d = math.atan2(zy, zx)
        if math.isnan(d) or (zx < 0.0 and not (abs(zy) > -thr)):
            # NaN, or a half turn: numpy's angle may be +π or −π; the start is selected,
            # and kept out of the others' maximum
            flags[j, i] |= np.uint8(4 * up) | np.uint8(8 * down)
        else:
            if up and d - b_hi > h_ex[p, 0]:
                h_ex[p, 0] = d - b_hi
            if down and b_lo - d > h_ex[p, 1]:
                h_ex[p, 1] = b_lo - d
        top[2, i] = _max(top[2, i], h_ex[p, 0])
        top[3, i] = _max(top[3, i], h_ex[p, 1])
    # the flags of the marked starts: speed bits from their excesses again, heading bits
    # of the turns from their angles
    two_h = 2.0 * heading_tol
    for p in range(n_mark):
        j = mj[p]
        i = mi[p]
        f = flags[j, i]
        if f & np.uint8(32):
            _, _, _, _, over, under, tol = _one_step(
                sv_re[j, i], sv_im[j, i], e[i], f_re[i], f_im[i], v_min, v_max, a_min_dt,
                a_max_dt, margin, da,
            )  # fmt: skip
            tol = tol if tol > 0.0 else 0.0
            tb = 2.0 * t_row[i]
            b1 = (not (over <= -tol)) and not (over < top[0, i] - tb)
            b2 = (not (under <= -tol)) and not (under < top[1, i] - tb)
            f |= np.uint8(b1) | (np.uint8(2) * np.uint8(b2))
        if f & np.uint8(16):
            x2 = h_ex[p, 0]
            x3 = h_ex[p, 1]
            b4 = not (x2 <= -heading_tol) and not (x2 < top[2, i] - two_h)
            b8 = not (x3 <= -heading_tol) and not (x3 < top[3, i] - two_h)
            f |= np.uint8(4 * b4) | np.uint8(8 * b8)
        flags[j, i] = f
    x = -np.inf
    for i in range(k):
        b4 = not (x <= -heading_tol) and not (x < top[2, i] - two_h)
        b8 = not (x <= -heading_tol) and not (x < top[3, i] - two_h)
        if b4 or b8:  # a start with no turn to test (bit 16 clear) takes them
            rest = np.uint8(4 * b4) | np.uint8(8 * b8)
            for j in range(S):
                if not flags[j, i] & np.uint8(16):
                    flags[j, i] |= rest
    count = 0
    for j in range(S):
        for i in range(k):
            f = flags[j, i] & np.uint8(15)
            flags[j, i] = f
            count += np.int64(f != 0)
    j_idx = np.empty(count, dtype=np.int64)
    r_idx = np.empty(count, dtype=np.int64)
    c = 0
    if count:
        for j in range(S):
            for i in range(k):
                if flags[j, i] != 0:
                    j_idx[c] = j
                    r_idx[c] = i
                    c += 1
    return j_idx, r_idx


@numba.njit(**_JIT)
def excess_max(sp, d, r_idx, v_min, v_max, a_min_dt, a_max_dt, min_speed, b_hi, b_lo, out):
    """The worst excesses of :meth:`gcs.core.robust._Transitions._excess_jit` from the
    flagged starts' exact speeds and turns: out (4, k) (speed above, below, heading
    above, below), each vehicle's maximum over its flagged starts' transitions, −inf
    where it has none. ``sp`` (hold + 1, m) the speeds along each flagged start's held
    steps and ``d`` (hold, m) its turns (numpy's ``np.abs`` and ``np.angle``: not
    reproducible here), ``r_idx`` (m,) each start's vehicle; ``a_*_dt`` the acceleration
    limits times Δt and ``b_*`` the heading limits times Δt, as numpy multiplies them.

    The numpy it replaces, to the bit: :func:`gcs.core.projection.rate_band` of the
    start speeds, ``s1 − hi``, ``lo − s1``, ``np.where(moving, d − b_hi, −inf)`` and
    ``b_lo − d``, the max over the held steps and ``np.maximum.at`` into −inf: only −, +
    and NaN-propagating max/min (a maximum does not depend on the order, but for the sign
    of a zero and which NaN, which no caller sees: they test ``> 0``)."""
    hold, m = d.shape
    for b in range(4):
        for r in range(out.shape[1]):
            out[b, r] = -np.inf
    for h in range(hold):
        for c in range(m):
            r = r_idx[c]
            s0 = sp[h, c]
            s1 = sp[h + 1, c]
            reach_lo = s0 + a_min_dt
            reach_hi = s0 + a_max_dt
            lo = _min(_max(v_min, reach_lo), reach_hi)
            hi = _max(_min(v_max, reach_hi), reach_lo)
            out[0, r] = _max(out[0, r], s1 - hi)
            out[1, r] = _max(out[1, r], lo - s1)
            if s0 > min_speed and s1 > min_speed:
                out[2, r] = _max(out[2, r], d[h, c] - b_hi)
                out[3, r] = _max(out[3, r], b_lo - d[h, c])


@numba.njit(**_JIT)
def tighten(sel, at, over, under, h_over, h_under, rho, ang, scale, lo, hi, a_lo, a_hi):
    """One shrinking round of :func:`gcs.core.robust._horizontal`: each violated bound of
    the vehicles ``sel`` (m,) moved to where the on-time point is now, minus the excess.
    ``at`` (m,) the vehicles' places in the round's excesses ``over`` … ``h_under`` (k,);
    ``rho``, ``ang`` (m,) the point's |w| and turn (numpy's abs and angle); ``scale``,
    ``lo``, ``hi``, ``a_lo``, ``a_hi`` (n,), the bounds updated in place.

    The numpy it replaces, to the bit (``np.where(over > 0, np.minimum(hi, ρ − over −
    1e-12·scale), hi)`` and the three others): only −, +, × and NaN-propagating min/max
    (of a zero's sign aside, as :func:`_min` and :func:`_max`)."""
    for c in range(sel.shape[0]):
        i = sel[c]
        b = at[c]
        if over[b] > 0:
            hi[i] = _min(hi[i], rho[c] - over[b] - 1e-12 * scale[i])
        if under[b] > 0:
            lo[i] = _max(lo[i], rho[c] + under[b] + 1e-12 * scale[i])
        if h_over[b] > 0:
            a_hi[i] = _min(a_hi[i], ang[c] - h_over[b] - 1e-13)
        if h_under[b] > 0:
            a_lo[i] = _max(a_lo[i], ang[c] + h_under[b] + 1e-13)


@numba.njit(**_JIT)
def round_setup(speed, rho, v_min, v_max, a_min_dt, a_max_dt, w_min_dt, w_max_dt, out):
    """The starting bounds of :func:`gcs.core.robust._horizontal`'s rounds in one pass:
    ``out`` (9, n) rows lo, hi (:func:`_band` of the speeds, the rate band of
    :func:`gcs.core.projection.rate_band`), a_lo, a_hi (the heading limits times Δt),
    the same four again (the on-time rectangle), and the margins' scale
    max(max(|v_k|, |w_des|), 1) (``speed``, ``rho``: numpy's abs). The numpy it replaces:
    rate_band, ``np.full``, the copies and ``np.maximum`` (NaN-propagating, as
    :func:`_max`)."""
    for i in range(speed.shape[0]):
        lo, hi = _band(speed[i], v_min, v_max, a_min_dt, a_max_dt)
        out[0, i] = lo
        out[1, i] = hi
        out[2, i] = w_min_dt
        out[3, i] = w_max_dt
        out[4, i] = lo
        out[5, i] = hi
        out[6, i] = w_min_dt
        out[7, i] = w_max_dt
        out[8, i] = _max(_max(speed[i], rho[i]), 1.0)


@numba.njit(**_JIT)
def remainder(a, b):
    """np.remainder (np.mod) of two floats, as numpy's loop computes it (npy_remainder):
    fmod (exact), moved by b where its sign is not b's, and a zero result given b's sign
    (a NaN stays NaN; b = 0 gives fmod's NaN)."""
    mod = np.fmod(a, b)
    if b == 0.0:
        return mod
    if mod != 0.0:
        if (b < 0.0) != (mod < 0.0):
            mod += b
    else:
        mod = math.copysign(0.0, b)
    return mod


@numba.njit(**_JIT)
def round_point(
    rows, w_des, forced_des, rho, delta, lo, hi, a_lo, a_hi, undef, two_pi, w, forced, bad,
    beta, arg,
):  # fmt: skip
    """The real arithmetic of a shrinking round's on-time points
    (:func:`gcs.core.robust._rounds_jit`: :func:`gcs.core.projection._project_angles` for
    the vehicles ``rows`` (k,), from their |w_des| ``rho`` and arg(w_des·v̄_k) ``delta``
    (n,), numpy's, computed once): which points lie outside the rectangle [lo, hi] ×
    [a_lo, a_hi] (their places in ``rows`` into ``bad``; returns how many), the boundary
    angle β of each (``beta``, 0 where the heading is undefined, ``undef``) and δ − β
    (``arg``, whose cos numpy takes). A point inside is w_des itself: ``w`` and
    ``forced`` (n,) get w_des and (1 − e)·v_c of it (``forced_des``) there.

    The numpy it replaces, element by element: ``ang_hi − ang_lo ≥ 2π``, the sector and
    band tests, ``np.mod`` (:func:`remainder`) of δ − ang_hi and ang_lo − δ, the
    ``np.where`` choices of β."""
    nb = 0
    for c in range(rows.shape[0]):
        i = rows[c]
        r = rho[i]
        d = delta[i]
        al = a_lo[i]
        ah = a_hi[i]
        inside = (ah - al >= two_pi) or (d <= ah and d >= al)
        if r <= hi[i] and r >= lo[i] and inside:
            w[i] = w_des[i]
            forced[i] = forced_des[i]
            continue
        b = d
        if not inside:  # the nearer boundary ray
            b = ah if remainder(d - ah, two_pi) <= remainder(al - d, two_pi) else al
        if undef[i]:
            b = 0.0
        bad[nb] = c
        beta[nb] = b
        arg[nb] = d - b
        nb += 1
    return nb


@numba.njit(**_JIT)
def round_radial(
    rows, bad, cos_arg, rho, lo, hi, undef, base, ekv, one_e, r_new, base_b, ekv_b, g_b
):
    """After :func:`round_point` and numpy's cos of its ``arg``: the radius of each point
    outside, ``r_new`` = clip(|w|·cos(δ − β), lo, hi) (|w| itself where the heading is
    undefined), and its vehicle's v̂ (``base``), e·v_k (``ekv``) and 1 − e (``one_e``)
    gathered into ``base_b``, ``ekv_b``, ``g_b`` (the numpy products that follow take
    them). The numpy it replaces: ``rho * cos``, ``np.where(undefined, rho, radial)``,
    ``np.minimum(np.maximum(radial, lo), hi)`` (NaN-propagating, as :func:`_min`,
    :func:`_max`)."""
    for t in range(cos_arg.shape[0]):
        i = rows[bad[t]]
        radial = rho[i] if undef[i] else rho[i] * cos_arg[t]
        r_new[t] = _min(_max(radial, lo[i]), hi[i])
        base_b[t] = base[i]
        ekv_b[t] = ekv[i]
        g_b[t] = one_e[i]


@numba.njit(**_JIT)
def round_scan(
    rows, whole, bad, w_b, f_b, w, forced, sv, sv_re, sv_im, s0, e, hold, v_min, v_max,
    a_min_dt, a_max_dt, min_speed, margin, heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo,
    heading_tol,
):  # fmt: skip
    """A shrinking round's points into place, then :func:`robust_scan` of the vehicles
    ``rows`` (k,): the new points ``w_b`` and their (1 − e)·v_c ``f_b`` (numpy's) of the
    vehicles ``rows[bad]`` written into ``w``, ``forced`` (n,); the scan's inputs gathered
    from the fleet's (S, n) ``sv_re``, ``sv_im`` and ``e`` (n,); and of each flagged start
    (j, r) its velocity ``sv[j, rows[r]]``, speed ``s0[j, rows[r]]``, e and (1 − e)·v_c,
    which numpy evaluates exactly (``whole``: ``rows`` is every vehicle in order, and the
    scan reads the fleet's arrays without gathering them). Returns (j_idx, r_idx, start,
    speed, e, forced) of the flagged starts, in ``np.nonzero``'s order."""
    for t in range(w_b.shape[0]):
        i = rows[bad[t]]
        w[i] = w_b[t]
        forced[i] = f_b[t]
    S = sv_re.shape[0]
    k = rows.shape[0]
    f_re = np.empty(k)
    f_im = np.empty(k)
    for c in range(k):
        f_re[c] = forced[rows[c]].real
        f_im[c] = forced[rows[c]].imag
    if whole:  # rows is every vehicle in order (a first round): the fleet's own arrays
        re, im, ek = sv_re, sv_im, e
    else:
        re = np.empty((S, k))
        im = np.empty((S, k))
        ek = np.empty(k)
        for c in range(k):
            ek[c] = e[rows[c]]
        for j in range(S):
            for c in range(k):
                re[j, c] = sv_re[j, rows[c]]
                im[j, c] = sv_im[j, rows[c]]
    flags = np.empty((S, k), dtype=np.uint8)
    j_idx, r_idx = robust_scan(
        re, im, ek, f_re, f_im, hold, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin,
        heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol, flags,
    )  # fmt: skip
    m = r_idx.shape[0]
    start = np.empty(m, dtype=np.complex128)
    speed = np.empty(m)
    e_p = np.empty(m)
    f_p = np.empty(m, dtype=np.complex128)
    for c in range(m):
        i = rows[r_idx[c]]
        j = j_idx[c]
        start[c] = sv[j, i]
        speed[c] = s0[j, i]
        e_p[c] = e[i]
        f_p[c] = forced[i]
    return j_idx, r_idx, start, speed, e_p, f_p


@numba.njit(**_JIT)
def round_worst(
    speed, s_end, d, r_idx, rows, w, vk, v_min, v_max, a_min_dt, a_max_dt, min_speed, b_hi,
    b_lo, out,
):  # fmt: skip
    """After numpy's exact speeds and turns of the flagged starts (``speed`` (m,) at each
    start, ``s_end`` (hold, m) after each held step, ``d`` (hold, m) each step's turn):
    each vehicle's worst excesses into ``out`` (4, k), as :func:`excess_max` computes them
    from ``sp`` = [speed; s_end], and the vehicles with one above 0 (NaN is not): returns
    (at, sel, w_sel, vk_sel), their places in ``rows``, the vehicles, and their points and
    v_k (gathered for numpy's abs and angle of the bound update). The numpy it replaces:
    ``(over > 0) | (under > 0) | …``, ``np.flatnonzero``, ``rows[at]`` and the gathers."""
    hold, m = d.shape
    k = out.shape[1]
    for b in range(4):
        for r in range(k):
            out[b, r] = -np.inf
    for h in range(hold):
        for c in range(m):
            r = r_idx[c]
            s0 = speed[c] if h == 0 else s_end[h - 1, c]
            s1 = s_end[h, c]
            reach_lo = s0 + a_min_dt
            reach_hi = s0 + a_max_dt
            lo = _min(_max(v_min, reach_lo), reach_hi)
            hi = _max(_min(v_max, reach_hi), reach_lo)
            out[0, r] = _max(out[0, r], s1 - hi)
            out[1, r] = _max(out[1, r], lo - s1)
            if s0 > min_speed and s1 > min_speed:
                out[2, r] = _max(out[2, r], d[h, c] - b_hi)
                out[3, r] = _max(out[3, r], b_lo - d[h, c])
    count = 0
    for c in range(k):
        if out[0, c] > 0 or out[1, c] > 0 or out[2, c] > 0 or out[3, c] > 0:
            count += 1
    at = np.empty(count, dtype=np.int64)
    sel = np.empty(count, dtype=np.int64)
    w_sel = np.empty(count, dtype=np.complex128)
    vk_sel = np.empty(count, dtype=np.complex128)
    t = 0
    for c in range(k):
        if out[0, c] > 0 or out[1, c] > 0 or out[2, c] > 0 or out[3, c] > 0:
            i = rows[c]
            at[t] = c
            sel[t] = i
            w_sel[t] = w[i]
            vk_sel[t] = vk[i]
            t += 1
    return at, sel, w_sel, vk_sel


@numba.njit(**_JIT)
def round_bounds(
    sel, at, out, rho, ang, scale, lo, hi, a_lo, a_hi, on_lo, on_hi, on_alo, on_ahi,
    fallback, check_all,
):  # fmt: skip
    """The end of a shrinking round: :func:`tighten` of the vehicles ``sel``, then those
    whose bounds crossed (lo > hi or a_lo > a_hi; every vehicle if ``check_all``, else
    ``sel``, the only ones whose bounds moved) fall back: ``fallback`` set, their bounds
    the on-time ones again. Returns the vehicles of ``sel`` that did not fall back (the
    next round's). The numpy it replaces: ``crossed``, ``fallback |= crossed``, the four
    ``np.where(fallback, on_*, *)`` (a vehicle that fell back earlier already has its
    on-time bounds) and ``sel[~fallback[sel]]``."""
    tighten(sel, at, out[0], out[1], out[2], out[3], rho, ang, scale, lo, hi, a_lo, a_hi)
    n_check = lo.shape[0] if check_all else sel.shape[0]
    for c in range(n_check):
        i = c if check_all else sel[c]
        if lo[i] > hi[i] or a_lo[i] > a_hi[i]:
            fallback[i] = True
            lo[i] = on_lo[i]
            hi[i] = on_hi[i]
            a_lo[i] = on_alo[i]
            a_hi[i] = on_ahi[i]
    count = 0
    for c in range(sel.shape[0]):
        if not fallback[sel[c]]:
            count += 1
    nxt = np.empty(count, dtype=np.int64)
    t = 0
    for c in range(sel.shape[0]):
        if not fallback[sel[c]]:
            nxt[t] = sel[c]
            t += 1
    return nxt


@numba.njit(**_JIT)
def _band(x, x_min, x_max, r_min_dt, r_max_dt):
    """:func:`gcs.core.projection.rate_band` of one value (``r_*_dt`` the rate limits
    times Δt, as numpy multiplies them): (lo, hi)."""
    reach_lo = x + r_min_dt
    reach_hi = x + r_max_dt
    return _min(_max(x_min, reach_lo), reach_hi), _max(_min(x_max, reach_hi), reach_lo)


@numba.njit(**_JIT)
def robust_climb(
    zdot, d_des, phi, clamp, zdot_min, zdot_max, zdd_min_dt, zdd_max_dt, reach_dn, reach_up,
    s_min, s_max, out, changed, empty,
):  # fmt: skip
    """:func:`gcs.core.climbrate.robust_climb` for every vehicle in one pass: the offsets
    ``out`` (n,), ``changed`` and ``empty`` (n,) bool. ``phi`` (n, 2, 2) the vertical
    transitions (−P₁₀ and P₁₁ of each); ``clamp`` (1 or n,) the setpoint clamp's gain
    (empty: none); ``zdd_*_dt`` the climb-acceleration limits times Δt, ``reach_*`` how
    far ż moves in the slip, ``s_*`` the climb-rate limits widened by the slip tolerance
    (numpy's scalars, as it computes them).

    The numpy it replaces, element by element in its order: the slipped starts' clips,
    three :func:`_band` s, (lo − p·s)/b, the running NaN-propagating max and min
    (:func:`_max`, :func:`_min`: like np.maximum and np.minimum they give their second
    operand of two equal zeros), the held-forever and clamp bounds, the empty test and the
    clip of ``d_des``."""
    n = zdot.shape[0]
    nc = clamp.shape[0]
    for i in range(n):
        z = zdot[i]
        bi = -phi[i, 1, 0]
        pi = phi[i, 1, 1]
        s_lo = _min(_max(z - reach_dn, s_min), z)
        s_hi = _max(_min(z + reach_up, s_max), z)
        lo1, hi1 = _band(z, zdot_min, zdot_max, zdd_min_dt, zdd_max_dt)
        on_lo = (lo1 - pi * z) / bi
        on_hi = (hi1 - pi * z) / bi
        lo_all = _max(-np.inf, on_lo)
        hi_all = _min(np.inf, on_hi)
        lo1, hi1 = _band(s_lo, zdot_min, zdot_max, zdd_min_dt, zdd_max_dt)
        lo_all = _max(lo_all, (lo1 - pi * s_lo) / bi)
        hi_all = _min(hi_all, (hi1 - pi * s_lo) / bi)
        lo1, hi1 = _band(s_hi, zdot_min, zdot_max, zdd_min_dt, zdd_max_dt)
        lo_all = _max(lo_all, (lo1 - pi * s_hi) / bi)
        hi_all = _min(hi_all, (hi1 - pi * s_hi) / bi)
        lo_all = _max(lo_all, zdot_min * (1.0 - pi) / bi)
        hi_all = _min(hi_all, zdot_max * (1.0 - pi) / bi)
        if nc:
            c = clamp[i if nc > 1 else 0]
            lo_all = _max(lo_all, c * zdot_min)
            hi_all = _min(hi_all, c * zdot_max)
        e = lo_all > hi_all
        if e:
            lo_all = on_lo
            hi_all = on_hi
        o = _min(_max(d_des[i], lo_all), hi_all)
        out[i] = o
        changed[i] = o != d_des[i]
        empty[i] = e


@intrinsic
def fma(typingctx, a, b, c):
    """a·b + c rounded once (LLVM's fma: the FMA instruction, or libm's fma)."""
    sig = numba.types.float64(numba.types.float64, numba.types.float64, numba.types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(**_IEEE)
def cmul(ar, ai, br, bi):
    """numpy's complex multiply of contiguous arrays below its temporary elision (AVX2
    and later: one product of each part fused, ``simd_cmul``): (a·b).real, .imag, with a
    the first operand. :func:`gcs.core.robust._complex_ops_exact` checks it."""
    return fma(ar, br, -(ai * bi)), fma(ar, bi, ai * br)


@numba.njit(**_IEEE)
def cabs(re, im):
    """numpy's complex abs (``simd_cabsolute``): infinite if a part is, NaN if a part is
    NaN, else max·sqrt(1 + (min/max)²) with the square fused."""
    r = abs(re)
    m = abs(im)
    if math.isinf(r) or math.isinf(m):
        return np.inf
    if math.isnan(r) or math.isnan(m):
        return np.nan
    larger = r if r > m else m
    smaller = m if m < r else r
    ratio = smaller / larger if larger != 0.0 else 0.0
    return math.sqrt(fma(ratio, ratio, 1.0)) * larger


@numba.njit(**_IEEE)
def cdiv(ar, ai, br, bi):
    """numpy's complex division (Smith's, as its loop computes it)."""
    abr = abs(br)
    abi = abs(bi)
    if abr >= abi:
        if abr == 0 and abi == 0:
            return ar / abr, ai / abr
        rat = bi / br
        scl = 1.0 / (br + bi * rat)
        return (ar + ai * rat) * scl, (ai - ar * rat) * scl
    rat = br / bi
    scl = 1.0 / (bi + br * rat)
    return (ar * rat + ai) * scl, (ai * rat - ar) * scl


@numba.njit(**_IEEE)
def cexp_i(b):
    """np.exp(1j * b) of a float b: numpy's product 1j·b (:func:`cmul` of (0, 1) and
    (b, 0)), then the complex exp."""
    re, im = cmul(0.0, 1.0, b, 0.0)
    z = np.exp(complex(re, im))
    return z.real, z.imag


@numba.njit(**_IEEE)
def complex_ops(kind, a, b, c, out):
    """The reproductions above on arrays, for the probe that checks them against numpy:
    kind 0 a·b, 1 a·conj(b), 2 |a|, 3 a/b.real, 4 exp(1j·c), 5 cos(c), 6 atan2(a.imag,
    a.real), 7 (c + 0j)·a; ``out`` complex (n,) (real results in its real part)."""
    for i in range(out.shape[0]):
        x = a[i]
        y = b[i]
        if kind == 0:
            re, im = cmul(x.real, x.imag, y.real, y.imag)
        elif kind == 1:
            re, im = cmul(x.real, x.imag, y.real, -y.imag)
        elif kind == 2:
            re, im = cabs(x.real, x.imag), 0.0
        elif kind == 3:
            re, im = cdiv(x.real, x.imag, y.real, 0.0)
        elif kind == 4:
            re, im = cexp_i(c[i])
        elif kind == 5:
            re, im = math.cos(c[i]), 0.0
        elif kind == 6:
            re, im = math.atan2(x.imag, x.real), 0.0
        else:
            re, im = cmul(c[i], 0.0, x.real, x.imag)
        out[i] = complex(re, im)


@numba.njit(**_JIT)
def _violates(out, c):
    """Whether column ``c`` of worst excesses (4, k) has one above 0 (NaN is not)."""
    return out[0, c] > 0 or out[1, c] > 0 or out[2, c] > 0 or out[3, c] > 0


@numba.njit(**_IEEE)
def rounds_run(
    w_des, sv, sv_re, sv_im, s0, e, speed, hold, rounds, bounds, fallback, w, two_pi, eps,
    swaps, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin, heading, c_hi, s_hi, c_lo,
    s_lo, b_hi, b_lo, heading_tol,
):  # fmt: skip
    """The whole of :class:`gcs.core.robust._Rounds`'s shrinking rounds in one call, with
    numpy's complex abs, products, division, exp and angle reproduced (:func:`cmul`,
    :func:`cabs`, :func:`cdiv`, :func:`cexp_i`, libm's cos and atan2; used only where
    :func:`gcs.core.robust._complex_ops_exact` found them numpy's to the bit): the points
    into ``w`` (n,) complex, ``bounds`` (9, n) (lo, hi, a_lo, a_hi, their on-time values,
    the margins' scale, :func:`round_setup`) moved and ``fallback`` set in place. Each
    element takes the operations it takes in :class:`gcs.core.robust._Rounds` (its
    numpy on arrays below the elision threshold; ``swaps``: the flagged starts' product
    end·conj(start) is computed as conj(start)·end, as numpy does on the fleet-sized
    array :func:`gcs.core.robust._conj_product` stands for). :func:`rounds_steps` with
    its angles taken by libm's atan2 here, in the same call."""
    n = w_des.shape[0]
    size = max(n, hold * sv_re.shape[0] * n)
    z = np.empty(size, dtype=np.complex128)
    d = np.empty(size)
    for _ in rounds_steps(
        w_des, sv, sv_re, sv_im, s0, e, speed, hold, rounds, bounds, fallback, w, two_pi,
        eps, swaps, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin, heading, c_hi, s_hi,
        c_lo, s_lo, b_hi, b_lo, heading_tol, z, d, True,
    ):  # fmt: skip
        pass


@numba.njit(**_IEEE)
def _angles(z, d, count):
    """np.angle of ``z[:count]`` into ``d``, by libm's atan2 (numpy's where the probe
    says so)."""
    for p in range(count):
        d[p] = math.atan2(z[p].imag, z[p].real)


@numba.njit(**_IEEE)
def rounds_steps(
    w_des, sv, sv_re, sv_im, s0, e, speed, hold, rounds, bounds, fallback, w, two_pi, eps,
    swaps, v_min, v_max, a_min_dt, a_max_dt, min_speed, margin, heading, c_hi, s_hi, c_lo,
    s_lo, b_hi, b_lo, heading_tol, z, d, own_angles,
):  # fmt: skip
    """:func:`rounds_run`'s rounds as a generator that leaves each batch of angles to
    its caller (where numpy's arctan2 is not libm's: AVX-512 machines,
    ``tests/platform_math.py``, the rest of the probe holding): at each point where the
    rounds need angles it writes the complex values into ``z`` and yields how many; the
    caller writes ``np.angle`` of ``z[:count]`` into ``d`` and resumes it. Three batches:
    arg(w_des·v̄_k) of every vehicle, once; each round's flagged starts' turns
    (``hold`` × m, held step by held step); each round's violating points' arg(w·v̄_k).
    ``z`` and ``d`` hold at least max(n, hold·S·n) values. ``own_angles``: take them by
    libm's atan2 here and yield nothing (:func:`rounds_run`). numpy's arctan2 of an
    element does not depend on where in an array it lies (its SIMD loop loads a partial
    vector padded), so the values are the ones :class:`gcs.core.robust._Rounds` gets."""
    n = w_des.shape[0]
    S = sv_re.shape[0]
    lo, hi, a_lo, a_hi = bounds[0], bounds[1], bounds[2], bounds[3]
    scale = bounds[8]
    rho = np.empty(n)
    delta = np.empty(n)
    one_e = np.empty(n)
    ekv = np.empty(n, dtype=np.complex128)
    forced_des = np.empty(n, dtype=np.complex128)
    base = np.empty(n, dtype=np.complex128)
    forced = np.empty(n, dtype=np.complex128)
    undef_any = False
    for i in range(n):
        vr = sv_re[0, i]
        vi = sv_im[0, i]
        wr = w_des[i].real
        wi = w_des[i].imag
        rho[i] = cabs(wr, wi)
        zr, zi = cmul(wr, wi, vr, -vi)
        z[i] = complex(zr, zi)
        g = 1.0 - e[i]
        one_e[i] = g
        kr, ki = cmul(e[i], 0.0, vr, vi)
        ekv[i] = complex(kr, ki)
        qr, qi = cdiv(wr - kr, wi - ki, g, 0.0)
        fr, fi = cmul(g, 0.0, qr, qi)
        forced_des[i] = complex(fr, fi)
        undef_any = undef_any or speed[i] < eps
    if own_angles:
        _angles(z, d, n)
    else:
        yield n
    for i in range(n):
        delta[i] = d[i]
    for i in range(n):
        if undef_any and speed[i] < eps:
            if rho[i] > 0:
                br, bi = w_des[i].real, w_des[i].imag
            else:
                br, bi = 1.0, 0.0
        else:
            br, bi = sv_re[0, i], sv_im[0, i]
        den = cabs(br, bi) if undef_any else speed[i]
        xr, xi = cdiv(br, bi, den, 0.0)
        base[i] = complex(xr, xi)
    rows = np.arange(n)
    out = np.empty((4, n))
    flags = np.empty((S, n), dtype=np.uint8)
    ek = np.empty(n)
    f_re = np.empty(n)
    f_im = np.empty(n)
    for r in range(rounds + 1):
        k = rows.shape[0]
        # the on-time points (round_point, round_radial and numpy's products)
        for c in range(k):
            i = rows[c]
            dl = delta[i]
            al = a_lo[i]
            ah = a_hi[i]
            inside = (ah - al >= two_pi) or (dl <= ah and dl >= al)
            if rho[i] <= hi[i] and rho[i] >= lo[i] and inside:
                w[i] = w_des[i]
                forced[i] = forced_des[i]
                continue
            b = dl
            if not inside:
                b = ah if remainder(dl - ah, two_pi) <= remainder(al - dl, two_pi) else al
            und = speed[i] < eps
            if und:
                b = 0.0
            cos_arg = math.cos(dl - b)
            radial = rho[i] if und else rho[i] * cos_arg
            r_new = _min(_max(radial, lo[i]), hi[i])
            pr, pi = cmul(r_new, 0.0, base[i].real, base[i].imag)
            xr, xi = cexp_i(b)
            wr, wi = cmul(pr, pi, xr, xi)
            g = one_e[i]
            qr, qi = cdiv(wr - ekv[i].real, wi - ekv[i].imag, g, 0.0)
            fr, fi = cmul(g, 0.0, qr, qi)
            w[i] = complex(wr, wi)
            forced[i] = complex(fr, fi)
        # the pre-test scan (the first round on the fleet's own arrays)
        for c in range(k):
            f_re[c] = forced[rows[c]].real
            f_im[c] = forced[rows[c]].imag
            ek[c] = e[rows[c]]
        if r == 0:
            j_idx, r_idx = robust_scan(
                sv_re, sv_im, e, f_re, f_im, hold, v_min, v_max, a_min_dt, a_max_dt,
                min_speed, margin, heading, c_hi, s_hi, c_lo, s_lo, b_hi, b_lo, heading_tol,
                flags,
            )  # fmt: skip
        else:
            re = np.empty((S, k))
            im = np.empty((S, k))
            for j in range(S):
                for c in range(k):
                    re[j, c] = sv_re[j, rows[c]]
                    im[j, c] = sv_im[j, rows[c]]
            j_idx, r_idx = robust_scan(
                re, im, ek[:k], f_re[:k], f_im[:k], hold, v_min, v_max,
                a_min_dt, a_max_dt, min_speed, margin, heading, c_hi, s_hi, c_lo, s_lo, b_hi,
                b_lo, heading_tol, flags[:, :k],
            )  # fmt: skip
        m = r_idx.shape[0]
        # the flagged starts' transitions, exactly (as _Rounds.evaluate's numpy): speeds,
        # and the turns' products, held step h of start c at z[h·m + c]
        sp = np.empty((hold + 1, m))
        dd = np.empty((hold, m))
        for c in range(m):
            i = rows[r_idx[c]]
            sr = sv[j_idx[c], i].real
            si = sv[j_idx[c], i].imag
            sp[0, c] = s0[j_idx[c], i]
            for h in range(hold):
                er, ei = cmul(e[i], 0.0, sr, si)
                er = er + forced[i].real
                ei = ei + forced[i].imag
                sp[h + 1, c] = cabs(er, ei)
                if swaps:
                    zr, zi = cmul(sr, -si, er, ei)
                else:
                    zr, zi = cmul(er, ei, sr, -si)
                z[h * m + c] = complex(zr, zi)
                sr = er
                si = ei
        if m:
            if own_angles:
                _angles(z, d, hold * m)
            else:
                yield hold * m
        for h in range(hold):
            for c in range(m):
                dd[h, c] = d[h * m + c]
        excess_max(
            sp, dd, r_idx, v_min, v_max, a_min_dt, a_max_dt, min_speed, b_hi, b_lo, out[:, :k]
        )
        count = 0
        for c in range(k):
            if _violates(out, c):
                count += 1
        if count == 0:
            break
        if r == rounds:  # not converged in ROUNDS: those vehicles fall back too
            for c in range(k):
                if _violates(out, c):
                    fallback[rows[c]] = True
            break
        # tighten each violated bound (tighten), then the crossed ones fall back: the
        # points' arg(w·v̄_k) first, the t-th violating vehicle's at z[t]
        t = 0
        for c in range(k):
            if not (_violates(out, c)):
                continue
            i = rows[c]
            zr, zi = cmul(w[i].real, w[i].imag, sv_re[0, i], -sv_im[0, i])
            z[t] = complex(zr, zi)
            t += 1
        if own_angles:
            _angles(z, d, count)
        else:
            yield count
        t = 0
        for c in range(k):
            if not (_violates(out, c)):
                continue
            i = rows[c]
            rho_b = cabs(w[i].real, w[i].imag)
            ang = d[t]
            t += 1
            if out[0, c] > 0:
                hi[i] = _min(hi[i], rho_b - out[0, c] - 1e-12 * scale[i])
            if out[1, c] > 0:
                lo[i] = _max(lo[i], rho_b + out[1, c] + 1e-12 * scale[i])
            if out[2, c] > 0:
                a_hi[i] = _min(a_hi[i], ang - out[2, c] - 1e-13)
            if out[3, c] > 0:
                a_lo[i] = _max(a_lo[i], ang + out[3, c] + 1e-13)
        n_check = n if r == 0 else k
        for c in range(n_check):
            i = c if r == 0 else rows[c]
            if r > 0 and not (_violates(out, c)):
                continue
            if lo[i] > hi[i] or a_lo[i] > a_hi[i]:
                fallback[i] = True
                lo[i] = bounds[4, i]
                hi[i] = bounds[5, i]
                a_lo[i] = bounds[6, i]
                a_hi[i] = bounds[7, i]
        nxt = 0
        for c in range(k):
            if _violates(out, c) and not fallback[rows[c]]:
                nxt += 1
        new_rows = np.empty(nxt, dtype=np.int64)
        t = 0
        for c in range(k):
            if _violates(out, c) and not fallback[rows[c]]:
                new_rows[t] = rows[c]
                t += 1
        rows = new_rows
        if nxt == 0:
            break


@numba.njit(**_IEEE)
def band_seed(vv, seg, ekv, den, v_max2, v_min2, grid, out):
    """:func:`gcs.core.robust._band_seed` into ``out`` (m,), the same bits where the probe
    finds :func:`cdiv` numpy's complex division by a real (``_complex_ops_exact(jit,
    angles=False)``): c0 = (v_k − e·v_k)/(1 − e) and s = seg/(1 − e) by :func:`cdiv`,
    then numpy's real operations element by element (``v_max2``, ``v_min2`` the squared
    limits as Python squares them, ``grid`` HELD_GRID); np.where's two branches as an if,
    np.minimum as :func:`_min`, np.floor, NaN and infinities as IEEE gives them (some 25
    numpy calls, ~50 µs a tick at n = 1000 for ~50–500 searching vehicles)."""
    for t in range(vv.shape[0]):
        g = den[t]
        c0r, c0i = cdiv(vv[t].real - ekv[t].real, vv[t].imag - ekv[t].imag, g, 0.0)
        sr, si = cdiv(seg[t].real, seg[t].imag, g, 0.0)
        a = sr * sr + si * si
        b = c0r * sr + c0i * si
        r2 = c0r * c0r + c0i * c0i
        c = r2 - v_max2
        root = np.sqrt(b * b - a * c)
        t_max = (root - b) / a if b < 0 else -c / (b + root)
        c = r2 - v_min2
        root = np.sqrt(b * b - a * c)
        t_min = c / (root - b) if (b < 0) and (root >= 0) else np.inf
        j = np.floor(_min(t_max, t_min) * grid)
        out[t] = j if (j >= 0) and (j <= grid - 2) else -1.0


@numba.njit(**_JIT)
def start_velocities(starts, sv, re, im, re_t, im_t):
    """The starts' horizontal velocities of :func:`gcs.core.robust._velocities_direct`,
    (v_x + 0.0) + (v_y + 0.0)·j into ``sv`` (S, n) complex, their parts into ``re``,
    ``im`` (S, n) and ``re_t``, ``im_t`` (n, S) (the layouts the compiled scans take), in
    one pass over ``starts`` (S, n, 6). Returns whether every part is finite (else numpy's
    product gives the velocities: its NaN and infinite parts depend on the shape)."""
    S, n = sv.shape
    # the transposed parts in a second pass, a vehicle's starts at a time, and the finite
    # test as a sum (x − x is 0 for a finite x, NaN else), so that the first pass runs
    # in vector lanes (~25 % less time at n = 1000, 26 starts; session 18)
    bad = 0.0
    for j in range(S):
        for i in range(n):
            x = starts[j, i, 3] + 0.0
            y = starts[j, i, 4] + 0.0
            sv[j, i] = complex(x, y)
            re[j, i] = x
            im[j, i] = y
            bad += (x - x) + (y - y)
    for i in range(n):
        for j in range(S):
            re_t[i, j] = re[j, i]
            im_t[i, j] = im[j, i]
    return bad == 0.0


@numba.njit(**_JIT)
def band_split(vc, avc, g, v_min, v_max, re, im, band_bad):
    """The candidates of the compiled hold-safe search (:class:`gcs.core.robust._HeldSearch`)
    as it takes them: v_c (K, m) complex split into ``re``, ``im`` (K, m), and whether
    each |v_c| (``avc``, numpy's abs) leaves the speed band, ``band_bad`` (K, m) bool:
    g·(|v_c| − v_max) > 0 or g·(v_min − |v_c|) > 0 with g (m,) = 1 − e, the numpy it
    replaces, the same operations."""
    K, m = vc.shape
    for k in range(K):
        for c in range(m):
            z = vc[k, c]
            re[k, c] = z.real
            im[k, c] = z.imag
            a = avc[k, c]
            band_bad[k, c] = g[c] * (a - v_max) > 0 or g[c] * (v_min - a) > 0


@numba.njit(**_IEEE)
def held_points(pts, v, sg, ev, dn, g, v_min, v_max, vc, re, im, band_bad):
    """The hold-safe search's candidates of one round (:func:`gcs.core.robust.
    _held_search_jit`'s ``runs``) and what :func:`band_split` makes of them, in one pass:
    vc (K, m) = ((v + pts·sg) − ev)/dn for the fractions ``pts`` (K, m) of the vehicles'
    segments (v, sg, ev (m,) complex: v_k, the segment, e·v_k; dn, g (m,) 1 − e), its
    parts ``re``, ``im`` and ``band_bad`` (|v_c| by :func:`cabs`). numpy's operations
    reproduced (the real fraction times the segment as :func:`cmul` of (pts, 0), the
    division by a real as :func:`cdiv`), used only where the probe finds them numpy's
    (``_complex_ops_exact(jit, angles=False)``): some six numpy calls and a compiled one
    a round (~15 µs at ~200 searching vehicles)."""
    K, m = pts.shape
    for k in range(K):
        for c in range(m):
            xr, xi = cmul(pts[k, c], 0.0, sg[c].real, sg[c].imag)
            yr = (v[c].real + xr) - ev[c].real
            yi = (v[c].imag + xi) - ev[c].imag
            zr, zi = cdiv(yr, yi, dn[c], 0.0)
            vc[k, c] = complex(zr, zi)
            re[k, c] = zr
            im[k, c] = zi
            a = cabs(zr, zi)
            band_bad[k, c] = g[c] * (a - v_max) > 0 or g[c] * (v_min - a) > 0


@numba.njit(**_JIT)
def formation_bound(pos, off, out):
    """:func:`gcs.core.metrics.formation_error`'s bound for n > 400: out (T,).

    ``pos`` (T, n, 3) any layout, ``off`` (1 or T, n, 3). As the numpy code computes it:
    d = ξ − r, its mean over the fleet summed in vehicle order from 0.0 (numpy reduces the
    C-ordered d's fleet axis in order, not pairwise), the squares of d − mean added x, y,
    z, then 2·sqrt of their maximum (NaN propagates, as np.max does).
    """
    T, n = pos.shape[0], pos.shape[1]
    one = off.shape[0] == 1
    mean = np.empty(3)
    for t in range(T):
        o = 0 if one else t
        for k in range(3):
            mean[k] = 0.0
        for i in range(n):
            for k in range(3):
                mean[k] += pos[t, i, k] - off[o, i, k]
        for k in range(3):
            mean[k] = mean[k] / n
        best = -np.inf
        nan = False
        for i in range(n):
            c = (pos[t, i, 0] - off[o, i, 0]) - mean[0]
            sq = c * c
            c = (pos[t, i, 1] - off[o, i, 1]) - mean[1]
            sq = sq + c * c
            c = (pos[t, i, 2] - off[o, i, 2]) - mean[2]
            sq = sq + c * c
            if sq > best:
                best = sq
            elif math.isnan(sq):
                nan = True
        out[t] = 2.0 * math.sqrt(best) if not nan else np.nan


@numba.njit(**_JIT)
def _held_side(value, limit, margin):
    """1 if value − limit > margin (breaks for sure), 0 if < −margin (keeps it for sure),
    2 otherwise (NaN included): decide exactly."""
    x = value - limit
    if x > margin:
        return 1
    if x < -margin:
        return 0
    return 2


@numba.njit(**_JIT)
def held_scan(
    q_re, q_im, q_abs, cols, vc_re, vc_im, tau, v_min, v_max, a_min, a_max, w_min, w_max, tol,
    flags, step, e, dt, min_speed,
):  # fmt: skip
    """The pre-test of :func:`gcs.core.holdsafe.held_breaks`: per candidate, whether the
    reference ``vc`` (m,) held forever from the starts ``q[:, cols]`` (S, ·) (``q_abs``
    their speeds, numpy's ``np.abs``) breaks a
    limit, from the closed-form extremes of :func:`gcs.core.holdsafe.held_extremes`
    computed here with libm: flags (m,) uint8, 1 breaks for sure (some start's
    approximate excess above its margin), 0 keeps every limit for sure (every excess
    below minus its margin), 2 undecided (numpy then evaluates that candidate exactly).

    Not bit for bit, on purpose (complex abs, division and cbrt are not numpy's bits):
    the margins are ``tol`` (relative, :data:`gcs.core.holdsafe.HELD_TOL`) times the
    speeds involved (|q| + |d| + |v_c| + 1 for the speeds, |q| + |d| + 1 over τ_v for
    the accelerations, |ω| + |q|·|v_c|/(τ_v·|p|²) for the heading rate), millions of
    ulps above the few by which either evaluation rounds. NaN is undecided.

    ``step``: also the first step of ``vc`` from each start, as
    :meth:`gcs.core.robust._Transitions.excess` tests it with ``hold`` 1 (``e`` (m,) the
    candidates' exp(−Δt/τ_v), ``dt``, ``min_speed`` the heading threshold): its end speed
    against the rate band of the start's speed (margin as the speeds'), its turn (atan2
    of end·conj(start)) against the heading-rate limits times ``dt`` (margin ``tol``
    rad; a turn within ``tol`` of ±π, or a speed within the margin of ``min_speed``, is
    undecided)."""
    S = q_re.shape[0]
    b_hi = w_max * dt
    b_lo = w_min * dt
    cross_ok = 0.0 <= b_hi < math.pi and -math.pi < b_lo <= 0.0
    c_hi = math.cos(b_hi) if cross_ok else 1.0
    s_hi = math.sin(b_hi) if cross_ok else 0.0
    c_lo = math.cos(b_lo) if cross_ok else 1.0
    s_lo = math.sin(b_lo) if cross_ok else 0.0
    for t in range(cols.shape[0]):
        col = cols[t]
        vr = vc_re[t]
        vi = vc_im[t]
        tv = tau[t]
        avc = math.sqrt(vr * vr + vi * vi)
        undecided = False
        broke = False
        for j in range(S):
            qr = q_re[j, col]
            qi = q_im[j, col]
            dr = vr - qr
            di = vi - qi
            aq = q_abs[j, col]
            D = math.sqrt(dr * dr + di * di)
            ms = tol * (aq + D + avc + 1.0)
            if D == 0 and (dr != 0 or di != 0):  # |d| underflowed here: numpy decides
                undecided = True
                continue
            # speed above max(v_max, |q|): max(|q|, |v_c|) − max(v_max, |q|) > 0 exactly
            # when |v_c| > max(v_max, |q|) (else it is ≤ 0 in any rounding)
            r = _held_side(avc, max(v_max, aq), ms)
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
                r_min = _held_side(min(v_min, aq), math.sqrt(pr * pr + pi * pi), ms)
            if r == 1 or r_min == 1:
                broke = True
                break
            if r == 2 or r_min == 2:
                undecided = True
            if step:
                et = e[t]
                g = 1.0 - et
                er = et * qr + g * vr
                ei = et * qi + g * vi
                s1 = math.sqrt(er * er + ei * ei)
                lo = min(max(v_min, aq + a_min * dt), aq + a_max * dt)
                hi = max(min(v_max, aq + a_max * dt), aq + a_min * dt)
                mv = tol * (aq + s1 + abs(a_min * dt) + abs(a_max * dt) + 1.0)
                r = _held_side(s1, hi, mv)
                r_min = _held_side(lo, s1, mv)
                if r == 1 or r_min == 1:
                    broke = True
                    break
                if r == 2 or r_min == 2:
                    undecided = True
                m_s = tol * (aq + 1.0)
                m_e = tol * (s1 + 1.0)
                if _held_side(aq, min_speed, m_s) == 2 or _held_side(s1, min_speed, m_e) == 2:
                    undecided = True
                elif aq > min_speed and s1 > min_speed:
                    zx = er * qr + ei * qi
                    zy = ei * qr - er * qi
                    mz = tol * aq * s1
                    # a turn in the right half-plane strictly between the bounds (cross
                    # products: sin(angle − b)·|z|) needs no angle
                    clear = (
                        cross_ok
                        and zx > mz
                        and zy * c_hi - zx * s_hi < -mz
                        and zx * s_lo - zy * c_lo < -mz
                    )
                    if not clear:
                        ang = math.atan2(zy, zx)
                        if abs(ang) > math.pi - tol:
                            undecided = True
                        else:
                            r = _held_side(ang, b_hi, tol)
                            r_min = _held_side(b_lo, ang, tol)
                            if r == 1 or r_min == 1:
                                broke = True
                                break
                            if r == 2 or r_min == 2:
                                undecided = True
            if D > 0:
                c = qd * inv  # along d/|d|; τ·a(0) = |d|·c/|q|
                K = c + D
                ma = tol * (aq + D + 1.0) / tv
                a0 = qd / aq if aq > 0 else 0.0
                # τ·a ≤ max(0, min(K, |d|)) along the path: the root only where that can
                # reach a_max
                ax = 0.0
                if _held_side(max(0.0, min(K, D)) / tv, a_max, ma) != 0:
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
                ra = _held_side(acc_max, a_max, ma)
                rb = _held_side(a_min, acc_min, ma)
                # heading rate at s* = clip(1 − |v_c|/|d|, 0, 1)
                cross = qr * vi - qi * vr
                ss = min(max(1.0 - avc * inv, 0.0), 1.0)
                pr = qr + ss * dr
                pi = qi + ss * di
                r2 = pr * pr + pi * pi
                if r2 > 0:
                    ws = cross * (1.0 - ss) / (tv * r2)
                    mw = tol * (abs(ws) + aq * avc / (tv * r2))
                    rc = _held_side(max(ws, 0.0), w_max, mw)
                    rd = _held_side(w_min, min(ws, 0.0), mw)
                else:
                    rc = 2
                    rd = 2
            else:  # no motion, no acceleration, no turn: only odd limits break (numpy says)
                ra = 2 if a_max <= 0.0 or a_min >= 0.0 or w_max <= 0.0 or w_min >= 0.0 else 0
                rb = rc = rd = ra
            if ra == 1 or rb == 1 or rc == 1 or rd == 1:
                broke = True
                break
            if ra == 2 or rb == 2 or rc == 2 or rd == 2:
                undecided = True
        flags[t] = 1 if broke else (2 if undecided else 0)


from gcs.core.kernels.fused import class_consensus, class_values  # noqa: E402, F401
from gcs.core.kernels.held import (  # noqa: E402, F401
    group_discs,
    held_candidate,
    held_search,
    held_search_pruned,
    held_search_top,
    step_scan,
)
