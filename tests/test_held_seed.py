"""The hold-safe search's order since session 18 (gcs.core.robust._segment_search, issue
12): the band's grid point first (``_band_seed``), then rounds that move to their highest
feasible point. The result is always a grid point the exact test found feasible (or 0,
keeping course); where a vehicle's feasible grid points are 0 … J it is J, as the search
from the bottom found; the seed is where the segment leaves the speed band; and it is
taken on switch-like ticks, with the same results from the numpy and compiled tests."""

import math

import numpy as np
import pytest
from test_hold_safe_equivalence import DT
from test_robust_equivalence import PAPER, _backends, random_limits

from gcs.core import robust
from gcs.core.robust import HELD_GRID, _band_seed, _segment_search

G = HELD_GRID


def _table_runs(feasible, calls):
    """A ``runs`` for _segment_search from a table (m, G) of feasible grid points: each
    call's points must be grid points, highest first (recorded in ``calls``)."""

    def runs(pts, sub):
        k = pts * G
        assert np.array_equal(k, np.round(k)) and (k >= 0).all() and (k <= G - 1).all()
        assert (np.diff(k, axis=0) < 0).all()
        calls.append(pts.shape)
        g = feasible[sub, k.astype(int)]  # (K, k), highest first
        return np.where(g.any(axis=0), len(g) - np.argmax(g, axis=0), 0)

    return runs


@pytest.mark.parametrize("seed", range(6))
def test_the_search_finds_the_end_of_a_feasible_run_and_only_feasible_points(seed, monkeypatch):
    """On feasible grids 0 … J the result is J / G whatever the seed (exact, one below,
    one above, at the top, none); on grids with gaps it is a feasible grid point; a
    correct seed takes one call, a wrong one the rounds as well."""
    rng = np.random.default_rng(seed)
    m = 400
    J = rng.integers(0, G, m)
    J[:20] = 0
    J[20:40] = G - 1
    run = np.arange(G)[None] <= J[:, None]
    gaps = run & (rng.random((m, G)) < rng.uniform(0.5, 1.0, (m, 1)))
    gaps[:, 0] = True
    gaps[:, rng.integers(1, G, m)] |= rng.random(m) < 0.5
    for table, interval in ((run, True), (gaps, False)):
        for guess in ("exact", "below", "above", "none", "random"):
            j = {
                "exact": J.astype(float),
                "below": J - 1.0,
                "above": J + 1.0,
                "none": np.full(m, -1.0),
                "random": rng.integers(-1, G - 1, m).astype(float),
            }[guess]
            j = np.where((j >= 0) & (j <= G - 2), j, -1.0)
            monkeypatch.setattr(robust, "_band_seed", lambda *a, j=j: j)
            calls = []
            vv = np.zeros(m, dtype=complex)
            runs = _table_runs(table, calls)
            lo, ok, hits = _segment_search(
                vv, vv + 1, vv, np.ones(m), PAPER, runs, lambda sub, t=table: t[sub, 0]
            )
            assert ok.all()
            at = lo * G
            assert np.array_equal(at, np.round(at))
            assert table[np.arange(m), at.astype(int)].all()
            if interval:
                assert np.array_equal(at, J)
            if guess == "exact" and interval:
                seeded = (J <= G - 2).sum()
                assert hits == seeded and calls[0] == (2, seeded)
                assert len(calls) == 1 + robust.HELD_ROUNDS  # the rest: J = G − 1
            if guess == "none":
                assert hits == 0 and len(calls) == robust.HELD_ROUNDS


def _cells(vv, seg, ekv, den):
    """|v_c| at the grid points 0 … G − 1 as the search computes them (G, m), and the
    least |v_c| on each cell between two of them (G − 1, m)."""
    k = np.arange(G)[:, None]
    v = ((vv + (k / G) * seg) - ekv) / den
    p, d = v[:-1], np.diff(v, axis=0)
    dd = (d.conj() * d).real
    t = np.clip(np.where(dd > 0, -(p.conj() * d).real / np.where(dd > 0, dd, 1.0), 0.0), 0, 1)
    return np.abs(v), np.abs(p + t * d)


@pytest.mark.parametrize("seed", range(5))
def test_the_seed_is_where_the_segment_leaves_the_band(seed):
    """_band_seed's j: v_c's line inside [v_min, v_max] up to grid point j (at every grid
    point and between them), and leaving it before grid point j + 1; −1 where it stays
    inside up to the last grid point, or on non-finite input, without warnings. Cases
    within 1e-9 of a band edge are left out (a seed need only be good)."""
    rng = np.random.default_rng(50 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    m = 2000
    tau = rng.choice([3.0, 10.0, 20.0], m)
    e = np.exp(-DT / tau)
    speed = rng.uniform(lim.v_min, lim.v_max, m)
    vv = speed * np.exp(1j * rng.uniform(-math.pi, math.pi, m))
    seg = rng.uniform(0.0, 3.0, m) * abs(lim.a_max) * DT * np.exp(1j * rng.uniform(-4, 4, m))
    seg[:10] = 0.0
    ekv, den = e * vv, 1.0 - e
    with np.errstate(all="raise"):
        j = _band_seed(vv, seg, ekv, den, lim)
    at, low = _cells(vv, seg, ekv, den)
    tol = 1e-9 * lim.v_max
    near = (np.abs(at - lim.v_max) < tol).any(axis=0) | (np.abs(low - lim.v_min) < tol).any(axis=0)
    # the cell in which the line first leaves the band (G − 1: it does not before the end)
    out = (at[1:] > lim.v_max) | (low < lim.v_min)
    first = np.where(out.any(axis=0), np.argmax(out, axis=0), G - 1)
    want = np.where(first <= G - 2, first, -1.0)
    clean = ~near & (at[0] <= lim.v_max) & (at[0] >= lim.v_min)
    assert clean.mean() > 0.9
    assert np.array_equal(j[clean], want[clean])
    assert 0.2 < (j[clean] >= 0).mean() < 0.99  # both answers
    assert (j[:10] == -1).all()
    bad = np.array([complex(math.nan, 0.0), complex(math.inf, 1.0)])
    with np.errstate(all="raise"):
        got = _band_seed(bad, np.array([1.0 + 0j, 1.0 + 0j]), bad, np.ones(2) * 1e-3, lim)
    assert (got == -1).all()


def _numba():
    try:
        return robust.select("numba")
    except ValueError:
        pytest.skip("numba does not import")


@pytest.mark.parametrize("seed", range(4))
def test_the_seed_is_taken_on_switch_like_ticks_with_one_answer(seed, monkeypatch):
    """On test_held_prune's switch-like fleets most searching vehicles take the band's
    seed, and the numpy and compiled tests give the same setpoints to the bit."""
    from test_held_prune import _switch_tick

    starts, w_des, lim, disc = _switch_tick(seed)
    seen = []
    real = robust._segment_search

    def spy(*a):
        lo, ok, hits = real(*a)
        seen.append((len(lo), hits))
        return lo, ok, hits

    monkeypatch.setattr(robust, "_segment_search", spy)
    outs = [
        robust.robust_horizontal_held(starts, w_des, lim, disc, DT, k.values[0])
        for k in _backends()
        if k.values[0] is not None
    ]
    if len(outs) < 2:
        _numba()
    for a, b in zip(outs[0], outs[1], strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    m, hits = seen[0]
    assert seen[0] == seen[1]
    assert m > 50 and hits > 0, seen


def test_undecided_points_are_resolved_exactly_in_both_orders(monkeypatch):
    """With the compiled tests' margin raised from 1e-9 to 1e-3 most points are left
    undecided (status 2) and numpy decides them exactly, in the rounds from the top as in
    the calls from the bottom: the setpoints are still the plain search's to the bit, and
    both kernels did leave points to numpy."""
    from test_hold_safe_equivalence import reference_held
    from test_robust_equivalence import fleet_case

    kern = _numba()
    from gcs.core.kernels import jit

    undecided = {"held_search_pruned": 0, "held_search_top": 0}

    def spy(name):
        real = getattr(jit, name)

        def call(*a):
            real(*a)
            undecided[name] += int((a[22][a[18]] == 2).sum())

        return call

    for name in undecided:
        monkeypatch.setattr(jit, name, spy(name))
    monkeypatch.setattr(robust, "HELD_TOL", 1e-3)
    rng = np.random.default_rng(300)
    for _ in range(6):
        starts, w_des, disc, _ = fleet_case(rng, 40, PAPER, 20, 5)
        want = reference_held(starts, w_des, PAPER, disc, DT, kern)
        got = robust.robust_horizontal_held(starts, w_des, PAPER, disc, DT, kern)
        for a, b in zip(want, got, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    assert undecided["held_search_pruned"] > 0 and undecided["held_search_top"] > 0, undecided
