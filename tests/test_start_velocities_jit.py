"""``jit.start_velocities``'s finite test (a sum of x − x since session 18, so that its
pass runs in vector lanes): False for an infinite or NaN part anywhere (either part, any
start, any vehicle, among the largest finite values), True where every part is finite;
and its parts in both layouts, whatever the test says."""

from __future__ import annotations

import numpy as np
import pytest

numba = pytest.importorskip("numba")
from gcs.core.kernels import jit  # noqa: E402


def _run(st):
    S, n = st.shape[:2]
    sv = np.empty((S, n), dtype=complex)
    parts = (np.empty((S, n)), np.empty((S, n)), np.empty((n, S)), np.empty((n, S)))
    ok = jit.start_velocities(st, sv, *parts)
    return ok, sv, parts


@pytest.mark.parametrize("S,n", [(1, 1), (3, 7), (26, 1000), (47, 33)])
def test_the_finite_test_sees_every_non_finite_part(S, n):
    rng = np.random.default_rng(S * 1000 + n)
    st = rng.normal(0, 300, (S, n, 6))
    st[..., 3:5] *= 10.0 ** rng.integers(-300, 306, (S, n, 2))  # up to ~1e308
    ok, sv, (re, im, re_t, im_t) = _run(st)
    assert ok
    assert re.tobytes() == (st[..., 3] + 0.0).tobytes()
    assert im.tobytes() == (st[..., 4] + 0.0).tobytes()
    assert re_t.tobytes() == np.ascontiguousarray(re.T).tobytes()
    assert im_t.tobytes() == np.ascontiguousarray(im.T).tobytes()
    assert np.array_equal(sv.real, re) and np.array_equal(sv.imag, im)
    for value in (np.inf, -np.inf, np.nan):
        for part in (3, 4):
            for j, i in ((0, 0), (S - 1, n - 1), (S // 2, n // 2)):
                bad = st.copy()
                bad[j, i, part] = value
                assert not _run(bad)[0], (value, part, j, i)
    other = st.copy()
    other[..., (0, 1, 2, 5)] = np.nan  # the other components are not read
    assert _run(other)[0]
