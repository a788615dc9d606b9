"""Whether sample pairs can move the violation counts, compiled with numba (optional).

:meth:`gcs.core.metrics.ViolationCounter.update_pairs` of pairs that keep every limit
strictly changes nothing: each ``_check`` then finds its maximum excess ≤ 0 (no count; a
worst relative excess of 0, which ``max`` with the stored one ≥ 0 leaves as it is), and no
|Δv|/Δt exceeds the bound. :func:`pairs_quiet` proves that for a block of pairs in one
loop, without ``arctan2`` and ``hypot`` (whose numpy bits compiled code need not
reproduce): speeds and the turn angle are bounded from x² + y², the cross and dot products
with margins many orders above their rounding (1e-9 relative and more; a true value within
the margin of a limit is "not proven", not "violated"), the climb rate and climb
acceleration are numpy's own operations compared exactly. Where it cannot prove it (a
limit approached or exceeded, NaN, a speed near the heading's threshold, a pair at most
1 µs apart), the caller runs ``update_pairs``, numpy's, as before: the same counts and
worst values either way (tests/test_pairs_quiet.py).

At the service's metrics stride at n = 1000 (~2000 pairs) ``update_pairs`` costs ~0.3 ms,
mostly four hypot and two arctan2 passes; this test ~10 µs.
"""

from __future__ import annotations

import math

import numba

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}
_REL = 1e-9
"""Relative margin of every bound (rounding of the products and sums is ~1e-16)."""


@numba.njit(**_JIT)
def pairs_quiet(  # noqa: PLR0911 (each failed test ends the proof)
    prev, nxt, dt, v_min, v_max, a_min, a_max, w_min, w_max, zd_min, zd_max, zdd_min,
    zdd_max, s_head, a_over,
):  # fmt: skip
    """How many pairs prev[r] → nxt[r] (m, 6), ``dt[r]`` (m,) s apart, have |Δv|/Δt
    above ``a_over`` (m/s²), if every pair provably keeps every limit: speed |v₁| in
    [v_min, v_max], climb rate ż₁ in [zd_min, zd_max], (|v₁| − |v₀|)/Δt inside (a_min,
    a_max) (a_min < 0 < a_max), the heading rate of pairs moving faster than ``s_head``
    inside (w_min, w_max) (w_min < 0 < w_max), (ż₁ − ż₀)/Δt in [zdd_min, zdd_max], and
    no |Δv|/Δt is within the margin of ``a_over``. −1: not proven (the caller's numpy
    decides)."""
    if not (a_min < 0.0 < a_max and w_min < 0.0 < w_max):
        return -1
    a_bound = min(-a_min, a_max)
    w_bound = min(-w_min, w_max)
    lo2 = v_min * v_min * (1.0 + _REL) if v_min > 0.0 else 0.0
    hi2 = v_max * v_max * (1.0 - _REL)
    h2_lo = s_head * s_head * (1.0 - _REL)
    h2_hi = s_head * s_head * (1.0 + _REL)
    over = 0
    for r in range(prev.shape[0]):
        d = dt[r]
        if not (d > 1e-6 and d < math.inf):
            return -1
        z1 = nxt[r, 5]
        if not (zd_min <= z1 <= zd_max):  # the climb rate, exactly as numpy compares
            return -1
        zdd = (z1 - prev[r, 5]) / d  # numpy's operations: the same value
        if not (zdd_min <= zdd <= zdd_max):
            return -1
        x0, y0 = prev[r, 3], prev[r, 4]
        x1, y1 = nxt[r, 3], nxt[r, 4]
        q0 = x0 * x0 + y0 * y0
        q1 = x1 * x1 + y1 * y1
        if not (lo2 <= q1 <= hi2) or not q0 < 1e16:  # |v₁| in the band (and not huge)
            return -1
        s0 = math.sqrt(q0)
        s1 = math.sqrt(q1)
        # the tangential acceleration; a margin far above the hypots' rounding
        if not abs(s1 - s0) + 1e-12 * (1.0 + s0 + s1) <= a_bound * d * (1.0 - _REL):
            return -1
        # |Δv|/Δt against a_over, away from it by the margin (numpy's v₁ − v₀: these)
        dx, dy = x1 - x0, y1 - y0
        acc = math.sqrt(dx * dx + dy * dy) / d
        if acc > a_over * (1.0 + _REL):
            over += 1
        elif not acc < a_over * (1.0 - _REL):
            return -1
        # the heading: only where both speeds are clearly above s_head (else it counts 0,
        # inside the band); clearly below: nothing to check; in between: not proven
        m0 = q0 > h2_hi
        m1 = q1 > h2_hi
        if m0 and m1:
            dot = x0 * x1 + y0 * y1
            cr = abs(x0 * y1 - y0 * x1)
            e = 1e-12 * s0 * s1
            # angle ≤ tan(angle) = cross/dot ≤ the bound, with the arctan2s' rounding
            if not (dot - e > 0.0 and cr + e <= (dot - e) * (w_bound * d * (1.0 - _REL) - 1e-12)):
                return -1
        elif not (q0 < h2_lo or q1 < h2_lo):
            return -1
    return over
