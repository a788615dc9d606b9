"""The last setpoint guard's test compiled with numba (optional).

:meth:`gcs.service.plausibility.SetpointGuard.check` asks :func:`guard_quiet` first when
the service's kernels are numba (:class:`gcs.service.tick.ControlTick` sets it): one loop
over the rows (:func:`guard_scan`) that says whether
:func:`gcs.service.plausibility.guard_setpoints` would change any (a reference not finite,
a speed out of the band, an altitude out of its bounds, a climb too steep) and, where none
would, which rows may be sent, then the check's bookkeeping (rows not sent counted, the
references that go kept). Where some row would change, numpy's guard computes the tick as
before; where none does, its result is the references unchanged, which is what numpy
returns then (the same comparisons on the same values: the thresholds are computed in
Python as numpy's are, the speed is ``hypot``, libm's on both sides as in
:mod:`gcs.core.kernels.jit`; tests/test_guardjit.py). At n = 1000 the numpy test and
bookkeeping cost ~25 whole-array calls a tick.

``cache=True`` keeps the compiled code next to this file, as :mod:`gcs.core.kernels.jit`.
"""

from __future__ import annotations

import math

import numba

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}


@numba.njit(**_JIT)
def guard_scan(refs, state, home_up, band, v_lo, v_hi, alt_min, alt_max, dz_lo, dz_hi, sendable):
    """Whether the guard would change a row of ``refs`` (n, 3) (then ``sendable`` is not
    complete), else False with ``sendable`` (n,) the rows that may go out (finite, with a
    finite home height ``home_up`` (n,)). ``state`` (n, 6): the predicted states (the
    climb test reads their altitude); ``band``: the speed band is kept, [v_lo, v_hi] with
    its tolerance; the altitude above home in [alt_min, alt_max]; the altitude step from
    the predicted one in [dz_lo, dz_hi] (m)."""
    for i in range(refs.shape[0]):
        r0, r1, r2 = refs[i, 0], refs[i, 1], refs[i, 2]
        if not (math.isfinite(r0) and math.isfinite(r1) and math.isfinite(r2)):
            return True  # non_finite
        h = home_up[i]
        ok = math.isfinite(h)
        sendable[i] = ok
        if not ok:
            continue
        if band:
            sp = math.hypot(r0, r1)
            if sp < v_lo or sp > v_hi:
                return True  # speed
        agl = r2 - h
        if agl < alt_min or agl > alt_max:
            return True  # altitude
        z = state[i, 2]
        if math.isfinite(z):
            dz = r2 - z
            if dz < dz_lo or dz > dz_hi:
                return True  # climb
    return False


@numba.njit(**_JIT)
def guard_quiet(
    refs, state, home_up, band, v_lo, v_hi, alt_min, alt_max, dz_lo, dz_hi, send, ok, unsent,
    last_ok,
):  # fmt: skip
    """:meth:`gcs.service.plausibility.SetpointGuard.check` where no row changes: False
    (nothing written) if :func:`guard_scan` says some row would; else True with ``ok``
    (n,) the rows that go (sendable and in ``send`` (n,)), ``unsent`` (n,) counting the
    others of ``send`` and ``last_ok`` (n, 3) holding the references of the rows that
    go, as the check's numpy bookkeeping leaves them."""
    if guard_scan(refs, state, home_up, band, v_lo, v_hi, alt_min, alt_max, dz_lo, dz_hi, ok):
        return False
    for i in range(refs.shape[0]):
        go = ok[i] and send[i]
        ok[i] = go
        if send[i] and not go:
            unsent[i] += 1
        if go:
            last_ok[i, 0] = refs[i, 0]
            last_ok[i, 1] = refs[i, 1]
            last_ok[i, 2] = refs[i, 2]
    return True
