"""The hold-safe search's discs of every vehicle at once (``jit.group_discs``, session
18) against the kernel's own, one vehicle at a time (``held._group_disc``): the same
centre and radius to the bit, on random, clustered and hostile starts (ties, identical
starts, one start, NaN and infinite parts), and the search filling them that way gives
the lazily filled discs and the same results."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core import kernels as kern
from gcs.core import robust

try:
    NUMBA = kern.select("numba")
except ValueError:  # numba is optional: nothing to compare then
    NUMBA = None
pytestmark = pytest.mark.skipif(NUMBA is None, reason="numba does not import")


def _starts(rng, S, n, hostile):
    speed = rng.uniform(0, 600, n)
    hdg = rng.uniform(-np.pi, np.pi, n)
    base = speed * np.exp(1j * hdg)
    spread = 10.0 ** rng.uniform(-9, 2, n)
    sv = base + spread * (rng.normal(size=(S, n)) + 1j * rng.normal(size=(S, n)))
    re, im = np.ascontiguousarray(sv.real), np.ascontiguousarray(sv.imag)
    if hostile:
        pick = rng.integers(0, 10, (S, n))
        re = np.where(pick == 0, re[0], re)  # repeats of the first start: ties
        im = np.where(pick == 0, im[0], im)
        re[:, : n // 8] = re[:1, : n // 8]  # every start the same
        im[:, : n // 8] = im[:1, : n // 8]
        re = np.where(pick == 1, np.nan, re)
        im = np.where(pick == 2, np.inf, im)
        re = np.where(pick == 3, -np.inf, re)
        re = np.where(pick == 4, 0.0, re)
        im = np.where(pick == 4, -0.0, im)
        re, im = np.ascontiguousarray(re), np.ascontiguousarray(im)
    return re, im


def _one_at_a_time(re, im):
    from gcs.core.kernels import held

    n = re.shape[1]
    q_re, q_im = np.ascontiguousarray(re.T), np.ascontiguousarray(im.T)
    centre = np.full(n, -1, dtype=np.int64)
    rho = np.empty(n)
    for col in range(n):
        held._group_disc(q_re, q_im, col, centre, rho)
    return centre, rho


@pytest.mark.parametrize("seed", range(12))
def test_the_discs_at_once_are_the_kernels_own(seed):
    rng = np.random.default_rng(700 + seed)
    seen_inf = seen_centre = seen_zero = False
    for S, n in ((1, 5), (2, 40), (26, 1000), (47, 300)):
        re, im = _starts(rng, S, n, hostile=seed % 2 == 1)
        centre = np.full(n, -1, dtype=np.int64)
        rho = np.empty(n)
        with np.errstate(all="ignore"):
            NUMBA.jit.group_discs(re, im, centre, rho)
            want_c, want_r = _one_at_a_time(re, im)
        assert np.array_equal(centre, want_c)
        assert rho.tobytes() == want_r.tobytes()
        seen_inf |= bool(np.isinf(rho).any())
        seen_centre |= bool((centre > 0).any())
        seen_zero |= bool((rho == 0).any())
    # the cases reach centres other than the first start, and (hostile) radii of 0
    # (every start the same) and infinite ones (a start not finite)
    assert seen_centre
    assert (seen_inf and seen_zero) == (seed % 2 == 1)


def test_the_search_with_its_discs_filled_at_once_gives_the_same_results():
    """A fleet's hold-safe projection with the discs filled up front and with the kernel
    filling them on first use (``group_discs`` made a no-op that leaves every centre −1):
    the same setpoints to the bit, and the kernel's discs the ones given."""
    from test_robust_equivalence import PAPER, fleet_case

    rng = np.random.default_rng(5)
    jit = NUMBA.jit
    real = jit.group_discs
    made = []
    real_init = robust._HeldSearch.__init__

    def init(self, *a):
        real_init(self, *a)
        made.append(self)

    for _ in range(4):
        starts, w_des, disc, _ = fleet_case(rng, 300, PAPER, 20, 5)
        w_des = w_des * rng.uniform(0.5, 3.0, w_des.shape)  # some vehicles search
        robust._HeldSearch.__init__ = init
        try:
            got = robust.robust_horizontal_held(starts, w_des, PAPER, disc, 0.02, NUMBA)
            jit.group_discs = lambda *a: None
            want = robust.robust_horizontal_held(starts, w_des, PAPER, disc, 0.02, NUMBA)
        finally:
            jit.group_discs = real
            robust._HeldSearch.__init__ = real_init
        for a, b in zip(got, want, strict=True):
            assert a.tobytes() == b.tobytes()
        given, lazy = made[-2], made[-1]
        used = lazy.centre >= 0  # the discs the kernel filled itself
        assert used.sum() > 100
        assert np.array_equal(given.centre[used], lazy.centre[used])
        assert given.rho[used].tobytes() == lazy.rho[used].tobytes()
