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
(re-exported here: ``held_search``, ``held_search_pruned``, ``held_candidate``,
``step_scan``). Around numpy's
complex abs and angle, which stay numpy's, the timing-robust projection's other steps are
reproductions again: the starts' velocities (:func:`start_velocities`), the flagged
starts' worst excesses (:func:`excess_max`), a shrinking round's bound updates
(:func:`tighten`) and the search's candidates (:func:`band_split`), each with its numpy
kept as oracle in ``tests/test_robust_equivalence.py`` or
``tests/test_hold_safe_equivalence.py``.

``cache=True`` keeps the compiled code next to this file (``__pycache__``; numba falls
back to a user cache directory when that is not writable), so only the first process on a
machine compiles (about 3 s for the whole set); later processes load it in milliseconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}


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
def start_velocities(starts, sv, re, im, re_t, im_t):
    """The starts' horizontal velocities of :func:`gcs.core.robust._velocities_direct`,
    (v_x + 0.0) + (v_y + 0.0)·j into ``sv`` (S, n) complex, their parts into ``re``,
    ``im`` (S, n) and ``re_t``, ``im_t`` (n, S) (the layouts the compiled scans take), in
    one pass over ``starts`` (S, n, 6). Returns whether every part is finite (else numpy's
    product gives the velocities: its NaN and infinite parts depend on the shape)."""
    S, n = sv.shape
    finite = True
    for j in range(S):
        for i in range(n):
            x = starts[j, i, 3] + 0.0
            y = starts[j, i, 4] + 0.0
            sv[j, i] = complex(x, y)
            re[j, i] = x
            im[j, i] = y
            re_t[i, j] = x
            im_t[i, j] = y
            if not (math.isfinite(x) and math.isfinite(y)):
                finite = False
    return finite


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
    held_candidate,
    held_search,
    held_search_pruned,
    step_scan,
)
