"""The band's seed compiled (``jit.band_seed`` through ``robust._band_seed_jit``, session
18) against ``robust._band_seed``'s numpy: the same grid index to the bit on random
segments of paper and random limits, segments that end on a band edge, and hostile
input (zero, NaN and infinite parts, 1 − e of 0, limits of 0 and infinity); and the
compiled search takes it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_robust_equivalence import DT, PAPER, random_limits

from gcs.core import kernels as kern
from gcs.core import robust
from gcs.core.scenario import Limits

try:
    NUMBA = kern.select("numba")
except ValueError:  # numba is optional: nothing to compare then
    NUMBA = None
pytestmark = pytest.mark.skipif(NUMBA is None, reason="numba does not import")


def _segments(rng, lim, m, hostile):
    with np.errstate(all="ignore"):
        return _make(rng, lim, m, hostile)


def _make(rng, lim, m, hostile):
    tau = rng.choice([3.0, 10.0, 20.0], m)
    e = np.exp(-DT / tau)
    speed = rng.uniform(0.5 * lim.v_min, 1.2 * min(lim.v_max, 600.0), m)
    vv = speed * np.exp(1j * rng.uniform(-math.pi, math.pi, m))
    seg = rng.uniform(0.0, 3.0, m) * 49.0 * DT * np.exp(1j * rng.uniform(-4, 4, m))
    seg[:5] = 0.0
    den = 1.0 - e
    ekv = e * vv
    # segments whose v_c ends on the speed band's edges (|c0 + s| = v_max, = v_min)
    c0 = (vv - ekv) / den
    for k, edge in ((slice(5, 25), lim.v_max), (slice(25, 45), lim.v_min)):
        target = edge * np.exp(1j * rng.uniform(-math.pi, math.pi, 20))
        seg[k] = (target - c0[k]) * den[k]
    if hostile:
        pick = rng.integers(0, 9, m)
        vv = np.where(pick == 0, complex(math.nan, 0.0), vv)
        vv = np.where(pick == 1, complex(math.inf, 1.0), vv)
        seg = np.where(pick == 2, complex(0.0, -math.inf), seg)
        seg = np.where(pick == 3, complex(-0.0, 0.0), seg)
        den = np.where(pick == 4, 0.0, den)
        ekv = np.where(pick == 5, vv, ekv)  # c0 = 0
        vv = np.where(pick == 6, 0.0, vv)
    return vv, seg, ekv, den


@pytest.mark.parametrize("seed", range(10))
def test_the_compiled_seed_is_numpys(seed):
    rng = np.random.default_rng(300 + seed)
    seed_jit = robust._band_seed_jit(NUMBA.jit)
    assert seed_jit is not None  # the probe holds (tests/test_rounds_jit.py)
    limits = [PAPER, random_limits(rng), Limits(0, 600, -49, 49, -1.5, 1.5, -30, 30, -5, 5)]
    limits.append(Limits(10, math.inf, -49, 49, -1.5, 1.5, -30, 30, -5, 5))
    hits = 0
    for lim in limits:
        for hostile in (False, True):
            vv, seg, ekv, den = _segments(rng, lim, 3000, hostile)
            with np.errstate(all="ignore"):
                want = robust._band_seed(vv, seg, ekv, den, lim)
                got = seed_jit(vv, seg, ekv, den, lim)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
            hits += int((want >= 0).sum())
    assert hits > 1000  # the seed is taken (and −1 elsewhere: the cases have both)


def test_other_types_take_numpys_seed():
    """A float32 limit or a complex64 segment: numpy's seed, as the plain search takes."""
    rng = np.random.default_rng(2)
    vv, seg, ekv, den = _segments(rng, PAPER, 50, False)
    seed_jit = robust._band_seed_jit(NUMBA.jit)
    lim32 = Limits(10, np.float32(600), -49, 49, -1.5, 1.5, -30, 30, -5, 5)
    for args, lim in (
        ((vv, seg, ekv, den), lim32),
        ((vv, seg.astype(np.complex64), ekv, den), PAPER),
    ):
        with np.errstate(all="ignore"):
            want = robust._band_seed(*args, lim)
            got = seed_jit(*args, lim)
        assert got.tobytes() == want.tobytes()


def test_the_compiled_search_takes_the_compiled_seed(monkeypatch):
    """robust_horizontal_held with numba calls jit.band_seed (not numpy's _band_seed)
    on a switch-like fleet, with the numpy backend's setpoints."""
    from test_held_prune import _switch_tick

    starts, w_des, lim, disc = _switch_tick(0)
    calls = []
    real = NUMBA.jit.band_seed
    monkeypatch.setattr(NUMBA.jit, "band_seed", lambda *a: calls.append(1) or real(*a))
    got = robust.robust_horizontal_held(starts, w_des, lim, disc, DT, NUMBA)
    want = robust.robust_horizontal_held(starts, w_des, lim, disc, DT, kern.select("numpy"))
    assert calls
    for a, b in zip(got, want, strict=True):
        assert a.tobytes() == b.tobytes()
