"""The hold-safe search's candidates compiled (``jit.held_points``, session 18) against
the numpy they replace in ``robust._held_search_jit`` and ``_HeldSearch.run``: v_c =
((v_k + t·seg) − e·v_k)/(1 − e), its parts and its band test, to the bit, on random
and hostile segments (zero, NaN and infinite parts, 1 − e of 0, fractions of 0 and 1);
and the compiled search with them gives the numpy backend's setpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_robust_equivalence import DT, PAPER

from gcs.core import kernels as kern
from gcs.core import robust

try:
    NUMBA = kern.select("numba")
except ValueError:  # numba is optional: nothing to compare then
    NUMBA = None
pytestmark = pytest.mark.skipif(NUMBA is None, reason="numba does not import")


def _case(rng, K, m, hostile):
    e = np.exp(-DT / rng.choice([3.0, 10.0, 20.0], m))
    v = rng.uniform(0, 600, m) * np.exp(1j * rng.uniform(-math.pi, math.pi, m))
    seg = rng.uniform(0, 3, m) * 10.0 ** rng.uniform(-3, 2, m) * np.exp(1j * rng.uniform(-4, 4, m))
    pts = rng.uniform(0, 1, (K, m))
    pts[0, : m // 4] = 1.0
    pts[-1, : m // 4] = 0.0
    if hostile:
        pick = rng.integers(0, 8, m)
        v = np.where(pick == 0, complex(math.nan, 1.0), v)
        seg = np.where(pick == 1, complex(0.0, math.inf), seg)
        seg = np.where(pick == 2, complex(-0.0, 0.0), seg)
        e = np.where(pick == 3, 1.0, e)
        v = np.where(pick == 4, 0.0, v)
    dn = 1.0 - e
    return np.ascontiguousarray(pts), v, seg, e * v, dn


@pytest.mark.parametrize("seed", range(8))
def test_the_compiled_candidates_are_numpys(seed):
    rng = np.random.default_rng(90 + seed)
    assert robust._complex_ops_exact(NUMBA.jit, angles=False)
    inside = outside = 0
    for K, m in ((1, 1), (2, 37), (7, 200), (7, 1000)):
        pts, v, seg, ev, dn = _case(rng, K, m, hostile=seed % 2 == 1)
        with np.errstate(all="ignore"):
            want = ((v + pts * seg) - ev) / dn
            avc = np.abs(want)
            want_bad = (dn * (avc - PAPER.v_max) > 0) | (dn * (PAPER.v_min - avc) > 0)
            vc = np.empty((K, m), dtype=complex)
            re, im, bad = np.empty((K, m)), np.empty((K, m)), np.empty((K, m), bool)
            NUMBA.jit.held_points(
                pts, v, seg, ev, dn, dn, float(PAPER.v_min), float(PAPER.v_max), vc, re, im, bad
            )
        assert vc.tobytes() == want.tobytes()
        assert re.tobytes() == np.ascontiguousarray(want.real).tobytes()
        assert im.tobytes() == np.ascontiguousarray(want.imag).tobytes()
        assert np.array_equal(bad, want_bad)
        inside += int((~bad).sum())
        outside += int(bad.sum())
    assert inside > 100 and outside > 100  # both answers of the band test


def test_the_compiled_search_takes_them_with_the_same_setpoints(monkeypatch):
    """robust_horizontal_held with numba calls jit.held_points for its seed and rounds, and
    gives the numpy backend's setpoints on switch-like fleets."""
    from test_held_prune import _switch_tick

    calls = []
    real = NUMBA.jit.held_points
    monkeypatch.setattr(NUMBA.jit, "held_points", lambda *a: calls.append(1) or real(*a))
    for seed in range(3):
        starts, w_des, lim, disc = _switch_tick(seed)
        got = robust.robust_horizontal_held(starts, w_des, lim, disc, DT, NUMBA)
        want = robust.robust_horizontal_held(starts, w_des, lim, disc, DT, kern.select("numpy"))
        for a, b in zip(got, want, strict=True):
            assert a.tobytes() == b.tobytes()
    assert len(calls) >= 3 * (1 + robust.HELD_ROUNDS) - 3
