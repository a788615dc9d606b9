"""The cheaper hold-safe search (gcs.core.robust.robust_horizontal_held with
gcs.core.holdsafe.held_breaks, issue 12) computes exactly what the plain one does: the
reference below evaluates every start's closed-form extremes for every candidate point
and keeping course for every vehicle. Results must be equal to the bit, on the service's
options and on random and hostile states and limits, with the numpy backend and (where
numba imports) the compiled one.

The search's order changed in session 18 (the band's grid point first, then each round's
highest feasible point instead of its longest run from the bottom: ``reference_held``);
the implementation before it is kept verbatim (``reference_held_before``), and the two
give the same points wherever a vehicle's feasible grid points are the ones up to some J,
and otherwise a point that keeps every limit further along the segment
(``test_the_search_order_changes_only_gapped_segments``)."""

import math
from dataclasses import replace

import numpy as np
import pytest
from test_robust_equivalence import PAPER, _backends, fleet_case, random_limits

from gcs.core import holdsafe, robust
from gcs.core.holdsafe import held_breaks, held_excess, held_extremes
from gcs.core.model import discretise
from gcs.core.robust import _Transitions, robust_horizontal
from gcs.core.scenario import Limits

DT = 0.01


@pytest.fixture(params=_backends())
def backend(request):
    return request.param


# --- the implementation before session 18, verbatim (slow reference) ---------------------
HELD_ROUNDS = 4
HELD_POINTS = 7


def reference_held_before(starts, w_des, lim, disc, dt, kernels):
    w, _, fallback = robust_horizontal(starts, w_des, lim, disc, dt, 1, kernels)
    w = w.copy()  # it may be w_des itself
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    e, tau_v = disc.e, disc.tau_v
    tr = _Transitions(sv, e, lim, dt, 1, kernels.jit)

    def feasible(w, idx):
        """(…, m) candidate points w for the vehicles idx (m,): feasible masks."""
        shape = w.shape
        k = int(np.prod(shape[:-1], dtype=int))
        ii = np.tile(idx, k)
        wf = w.reshape(-1)
        vc = (wf - e[ii] * vk[ii]) / (1.0 - e[ii])
        s = sv[:, ii]
        bad = np.zeros(len(ii), dtype=bool)
        step = tr.excess(ii, vc)
        for x in (*step, *held_excess(s, vc, tau_v[ii], e[ii], lim, dt)):
            bad |= x > 0
        return ~bad.reshape(shape)

    every = np.arange(len(vk))
    both = feasible(np.stack([w, vk]), every)
    good, keep = both[0], both[1]
    idx = np.flatnonzero(~good)
    if len(idx):
        ok = keep[idx]
        seg = w[idx] - vk[idx]
        lo = np.zeros(len(idx))
        width = np.ones(len(idx))
        frac = np.arange(1, HELD_POINTS + 1)[:, None] / (HELD_POINTS + 1.0)
        for _ in range(HELD_ROUNDS):
            pts = lo + frac * width  # (K, m)
            g = feasible(vk[idx] + pts * seg, idx)
            # the longest run of feasible points from lo: lo stays feasible
            run = np.cumprod(g, axis=0).sum(axis=0)
            lo = lo + run * width / (HELD_POINTS + 1.0)
            width = width / (HELD_POINTS + 1.0)
        w[idx] = np.where(ok, vk[idx] + lo * seg, w[idx])
        fallback[idx] = ~ok
    fallback[good] = False  # the step-by-step fallback point is then robust after all
    return w, w == w_des, fallback


# --- the search since session 18, every point evaluated (slow reference) ------------------
GRID = (HELD_POINTS + 1) ** HELD_ROUNDS


def reference_held(starts, w_des, lim, disc, dt, kernels):
    """As reference_held_before, but the search: the band's grid point j
    (robust._band_seed) where point j is feasible and point j + 1 not, else HELD_ROUNDS
    rounds each moving lo to the highest feasible of its HELD_POINTS points (lo where
    none is); keeping course only where that finds nothing (lo 0): the fallback where
    it breaks a limit too."""
    w, _, fallback = robust_horizontal(starts, w_des, lim, disc, dt, 1, kernels)
    w = w.copy()
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    e, tau_v = disc.e, disc.tau_v
    tr = _Transitions(sv, e, lim, dt, 1, kernels.jit)

    def feasible(w, idx):
        shape = w.shape
        k = int(np.prod(shape[:-1], dtype=int))
        ii = np.tile(idx, k)
        vc = (w.reshape(-1) - e[ii] * vk[ii]) / (1.0 - e[ii])
        bad = np.zeros(len(ii), dtype=bool)
        for x in (*tr.excess(ii, vc), *held_excess(sv[:, ii], vc, tau_v[ii], e[ii], lim, dt)):
            bad |= x > 0
        return ~bad.reshape(shape)

    every = np.arange(len(vk))
    both = feasible(np.stack([w, vk]), every)
    good, keep = both[0], both[1]
    idx = np.flatnonzero(~good)
    vv = vk[idx]
    seg = w[idx] - vv
    lo = np.zeros(len(idx))
    j = robust._band_seed(vv, seg, e[idx] * vv, 1.0 - e[idx], lim)
    for i in range(len(idx)):
        if j[i] >= 0:
            g = feasible(vv[i] + np.array([[j[i]], [j[i] + 1.0]]) / GRID * seg[i], idx[i : i + 1])
            if g[0, 0] and not g[1, 0]:
                lo[i] = j[i] / GRID
                continue
        width = 1.0
        for _ in range(HELD_ROUNDS):
            pts = lo[i] + np.arange(1, HELD_POINTS + 1)[:, None] / (HELD_POINTS + 1.0) * width
            g = feasible(vv[i] + pts * seg[i], idx[i : i + 1])[:, 0]
            top = np.flatnonzero(g)
            lo[i] = lo[i] + (top[-1] + 1 if top.size else 0) * width / (HELD_POINTS + 1.0)
            width = width / (HELD_POINTS + 1.0)
    ok = (lo > 0) | keep[idx]
    w[idx] = np.where(ok, vv + lo * seg, w[idx])
    fallback[idx] = ~ok
    fallback[good] = False
    return w, w == w_des, fallback


# --- held_breaks against the plain held_excess --------------------------------------------


def plain_breaks(s, vc, tau, e, lim):
    return np.logical_or.reduce([x > 0 for x in held_excess(s, vc, tau, e, lim, DT)])


def near_limit_case(rng, n, S):
    """Starts and references whose extremes sit on the limits to the last bits: the
    limits are set from the extremes of one start, nudged by a few ulps either way."""
    tau = rng.choice([0.5, 3.0, 10.0], n)
    q = (rng.uniform(5, 200, (S, n))) * np.exp(1j * rng.uniform(-4, 4, (S, n)))
    vc = q[0] + rng.normal(0, 300, n) * np.exp(1j * rng.uniform(-4, 4, n))
    k = int(rng.integers(0, n))
    if rng.random() < 0.3:  # one start exactly at rest or on the reference
        q[int(rng.integers(0, S)), k] = 0.0 if rng.random() < 0.5 else vc[k]
    x = held_extremes(q[:, k], vc[k], tau[k])
    nudge = 1.0 + rng.integers(-3, 4) * 2.0**-52
    lim = Limits(
        float(min(x["speed_min"].min() * nudge, np.abs(vc[k]))),
        float(max(x["speed_max"].max() * nudge, np.abs(vc[k]))),
        float(min(x["acc_min"].min() * nudge, -1e-3)),
        float(max(x["acc_max"].max() * nudge, 1e-3)),
        float(min(x["omega_min"].min() * nudge, -1e-3)),
        float(max(x["omega_max"].max() * nudge, 1e-3)),
        -30, 30, -5, 5,
    )  # fmt: skip
    return q, vc, tau, lim


@pytest.mark.parametrize("seed", range(30))
def test_held_breaks_is_the_plain_test(seed, backend):
    """held_breaks (with the compiled scan where numba imports) equals
    any(held_excess(...) > 0) on random starts, on extremes a few
    ulps from the limits, on paths through 0 and under odd (negative, infinite) and wide limits."""
    rng = np.random.default_rng(seed)
    n, S = 200, 9
    e = np.exp(-DT / rng.uniform(0.5, 20, n))
    q, vc, tau, lim = near_limit_case(rng, n, S)
    cases = [(q, vc, tau, lim)]
    base = random_limits(rng)
    cases.append((q, vc, tau, base))
    cases.append((q, vc, tau, replace(base, a_max=math.inf, omega_min=-math.inf)))
    cases.append((q, vc, tau, replace(base, a_max=-1.0, omega_max=-0.1)))
    radial = q * rng.uniform(-2, 2, (S, n))  # segments through 0 and along the radius
    cases.append((radial, q[0] * rng.uniform(-3, 3, n), tau, lim))
    cases.append((q, vc, tau, Limits(0, 1e4, -1e4, 1e4, -1e3, 1e3, -30, 30, -5, 5)))
    hits = 0
    for s, v, t, lm in cases:
        want = plain_breaks(s, v, t, e, lm)
        got = held_breaks(s, v, t, e, lm, DT, backend.jit)
        assert got.dtype == bool and got.shape == want.shape
        assert np.array_equal(got, want), np.flatnonzero(got != want)
        hits += int(want.sum())
    assert 0 < hits < n * len(cases)  # both answers occur


def test_held_breaks_evaluates_the_costly_extremes_for_few_starts(monkeypatch):
    """The bounds do rule starts out on the service's inputs: held_extremes runs on a
    fraction of the (start, vehicle) pairs (else the shortcut would cost, not save)."""
    seen = []
    real = holdsafe.held_extremes

    def spy(q, vc, tau):
        seen.append(np.size(q))
        return real(q, vc, tau)

    rng = np.random.default_rng(5)
    n = 200
    starts, w_des, disc, _ = fleet_case(rng, n, PAPER, 20, 5)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vc = (w_des - disc.e * sv[0]) / (1.0 - disc.e)
    want = plain_breaks(sv, vc, disc.tau_v, disc.e, PAPER)
    monkeypatch.setattr(holdsafe, "held_extremes", spy)
    got = held_breaks(sv, vc, disc.tau_v, disc.e, PAPER, DT)
    assert np.array_equal(got, want)
    assert 0 < want.sum() < n
    assert sum(seen) < 0.25 * sv.size, (sum(seen), sv.size)


# --- the whole hold-safe projection against the reference ---------------------------------


def assert_same(starts, w_des, lim, disc, backend):
    want = reference_held(starts, w_des, lim, disc, DT, backend)
    got = robust.robust_horizontal_held(starts, w_des, lim, disc, DT, backend)
    for a, b in zip(want, got, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b), (a[a != b], b[a != b])
    return want


@pytest.mark.parametrize("seed", range(4))
def test_service_options_give_the_same_hold_safe_setpoints(seed, backend):
    """What a wall-clock tick passes: 20 steps of slip, 5 extra starts, paper limits."""
    rng = np.random.default_rng(seed)
    for _ in range(2):
        starts, w_des, disc, _ = fleet_case(rng, 40, PAPER, 20, 5)
        assert_same(starts, w_des, PAPER, disc, backend)


def test_the_cases_reach_the_held_search():
    """The service-like cases are not all easy: the held search moves some points off
    the step-by-step result (else equality would prove little)."""
    kernels = robust.select("numpy")
    moved = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        for _ in range(2):
            starts, w_des, disc, _ = fleet_case(rng, 40, PAPER, 20, 5)
            w, _, _ = reference_held(starts, w_des, PAPER, disc, DT, kernels)
            step = robust_horizontal(starts, w_des, PAPER, disc, DT, 1, kernels)[0]
            moved += int((w != step).sum())
    assert moved > 0


@pytest.mark.parametrize("seed", range(16))
def test_random_and_hostile_cases_give_the_same_hold_safe_result(seed, backend):
    rng = np.random.default_rng(2000 + seed)
    lim = PAPER if seed % 3 == 0 else random_limits(rng)
    slack = int(rng.choice([1, 2, 5, 20]))
    extra = int(rng.choice([0, 1, 5]))
    starts, w_des, disc, _ = fleet_case(rng, 30, lim, slack, extra, hostile=seed % 2 == 1)
    assert_same(starts, w_des, lim, disc, backend)


def test_a_fleet_large_enough_for_numpy_to_elide_its_products(backend):
    """Arrays of 256 KiB and more take numpy's in-place paths (robust.ELIDE_BYTES): the
    plain evaluation's held extremes of 46 starts × 2 × 300 vehicles did; the subsets
    evaluated now do not."""
    rng = np.random.default_rng(77)
    starts, w_des, disc, _ = fleet_case(rng, 300, PAPER, 20, 5)
    assert 16 * starts.shape[0] * 2 * 300 >= robust.ELIDE_BYTES
    assert_same(starts, w_des, PAPER, disc, backend)


def _numba():
    from gcs.core import kernels

    try:
        return kernels.select("numba").jit
    except ValueError:
        pytest.skip("numba does not import")


@pytest.mark.parametrize("seed", range(30))
def test_the_compiled_held_scan_is_never_wrong_when_it_decides(seed):
    """held_scan's sure answers (1 breaks, 0 keeps) agree with the plain test on extremes
    a few ulps from the limits; only its undecided candidates (2) go to numpy."""
    jit = _numba()
    rng = np.random.default_rng(100 + seed)
    n, S = 300, 7
    q, vc, tau, lim = near_limit_case(rng, n, S)
    e = np.exp(-DT / tau)
    want = plain_breaks(q, vc, tau, e, lim)
    flags = np.empty(n, dtype=np.uint8)
    cols = np.arange(n)
    jit.held_scan(np.ascontiguousarray(q.real), np.ascontiguousarray(q.imag), np.abs(q), cols,
                  vc.real.copy(), vc.imag.copy(), tau, lim.v_min, lim.v_max, lim.a_min,
                  lim.a_max, lim.omega_min, lim.omega_max, holdsafe.HELD_TOL, flags,
                  False, tau, 0.0, 0.0)  # fmt: skip
    assert set(np.unique(flags)) <= {0, 1, 2}
    assert np.all(want[flags == 1]) and not np.any(want[flags == 0])
    assert (flags == 2).sum() <= 0.05 * n  # few left undecided


def test_the_compiled_held_scan_decides_the_service_cases():
    """On a service-like fleet the scan leaves few candidates to numpy."""
    jit = _numba()
    rng = np.random.default_rng(9)
    starts, w_des, disc, _ = fleet_case(rng, 300, PAPER, 20, 5)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    flags = np.empty(300, dtype=np.uint8)
    vc = (w_des - disc.e * vk) / (1.0 - disc.e)
    jit.held_scan(np.ascontiguousarray(sv.real), np.ascontiguousarray(sv.imag), np.abs(sv),
                  np.arange(300), vc.real.copy(), vc.imag.copy(), disc.tau_v.copy(),
                  PAPER.v_min, PAPER.v_max, PAPER.a_min, PAPER.a_max, PAPER.omega_min,
                  PAPER.omega_max, holdsafe.HELD_TOL, flags, False, disc.e, 0.0, 0.0)  # fmt: skip
    want = plain_breaks(sv, vc, disc.tau_v, disc.e, PAPER)
    assert np.all(want[flags == 1]) and not np.any(want[flags == 0])
    assert (flags == 1).sum() > 0 and (flags == 0).sum() > 0
    assert (flags == 2).sum() <= 3


@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_scan_with_the_first_step_is_never_wrong_when_it_decides(seed):
    """held_scan with ``step`` (the first step of v_c from each start, as _Transitions
    tests it with hold 1, and the held path): its sure answers agree with numpy's."""
    jit = _numba()
    rng = np.random.default_rng(300 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    n = 200
    starts, w_des, disc, _ = fleet_case(rng, n, lim, 20, 5, hostile=seed % 3 == 2)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    w = vk + (w_des - vk) * rng.uniform(0, 1, n)
    vc = (w - disc.e * vk) / (1.0 - disc.e)
    step = _Transitions(sv, disc.e, lim, DT, 1, None).excess(None, vc)
    want = np.logical_or.reduce([x > 0 for x in step]) | plain_breaks(
        sv, vc, disc.tau_v, disc.e, lim
    )
    flags = np.empty(n, dtype=np.uint8)
    jit.held_scan(np.ascontiguousarray(sv.real), np.ascontiguousarray(sv.imag), np.abs(sv),
                  np.arange(n), vc.real.copy(), vc.imag.copy(), disc.tau_v.copy(),
                  lim.v_min, lim.v_max, lim.a_min, lim.a_max, lim.omega_min, lim.omega_max,
                  holdsafe.HELD_TOL, flags, True, disc.e.copy(), DT,
                  robust.MIN_SPEED_FOR_HEADING)  # fmt: skip
    assert np.all(want[flags == 1]) and not np.any(want[flags == 0])
    assert (flags == 2).sum() <= 0.1 * n


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_band_split_is_numpys(seed):
    """jit.band_split, what _HeldSearch.run hands the compiled search: the candidates'
    parts and band test as numpy computes them (speeds at, inside and outside the band,
    NaN, infinite; 1 − e of either sign and 0)."""
    pytest.importorskip("numba")
    jit = robust.select("numba").jit
    rng = np.random.default_rng(seed)
    K, m = int(rng.integers(1, 8)), int(rng.integers(1, 50))
    vc = rng.normal(0, 300, (K, m)) + 1j * rng.normal(0, 300, (K, m))
    pick = rng.integers(0, 10, vc.shape)
    vc[pick == 0] = complex(np.nan, 1.0)
    vc[pick == 1] = complex(np.inf, 0.0)
    vc[pick == 2] = PAPER_V_MAX
    avc = np.abs(vc)
    g = rng.choice([-0.5, 0.0, 0.3, 1.0], m)
    with np.errstate(invalid="ignore"):  # 0·inf: NaN, as in flight
        want = (g * (avc - PAPER_V_MAX) > 0) | (g * (10.0 - avc) > 0)
    re, im = np.empty(vc.shape), np.empty(vc.shape)
    got = np.empty(vc.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        jit.band_split(vc, avc, g, 10.0, PAPER_V_MAX, re, im, got)
    assert np.array_equal(got, want)
    assert re.tobytes() == np.ascontiguousarray(vc.real).tobytes()
    assert im.tobytes() == np.ascontiguousarray(vc.imag).tobytes()


PAPER_V_MAX = 600.0


def _grid_feasible(starts, w_des, lim, disc, kernels):
    """Per searching vehicle (its index, the plain test's feasible mask over the grid
    points 0 … GRID − 1 of its segment from v_k to the step-by-step point)."""
    w = robust_horizontal(starts, w_des, lim, disc, DT, 1, kernels)[0]
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk, e, tau_v = sv[0], disc.e, disc.tau_v
    tr = _Transitions(sv, e, lim, DT, 1, kernels.jit)
    out = {}
    for i in range(len(vk)):
        pts = vk[i] + np.arange(GRID + 1) / GRID * (w[i] - vk[i])
        vc = (pts - e[i] * vk[i]) / (1.0 - e[i])
        ii = np.full(vc.size, i)
        bad = np.zeros(vc.size, dtype=bool)
        for x in (*tr.excess(ii, vc), *held_excess(sv[:, ii], vc, tau_v[ii], e[ii], lim, DT)):
            bad |= x > 0
        if bad[-1]:  # w not hold-safe: it searches
            out[i] = ~bad[:GRID]
    return out


def test_the_search_order_changes_only_gapped_segments():
    """The search since session 18 against the one before, on service-like fleets (and
    hostile ones, where keeping course can break a limit): the same point for every
    vehicle whose feasible grid points are 0 … J (the search then finds J either way); a
    different one only where the feasible points have a gap, and then a feasible grid
    point further along; where keeping course breaks a limit, a feasible grid point if
    there is one (the search before fell back to the step-by-step point), else the same
    fallback. The first two kinds occur (else this proves little)."""
    kernels = robust.select("numpy")
    same = gapped = 0
    for seed, hostile in ((2, False), (5, False), (8, False), (3, True), (7, True)):
        rng = np.random.default_rng(seed)
        starts, w_des, disc, _ = fleet_case(rng, 40, PAPER, 20, 5, hostile=hostile)
        new, _, fb_new = reference_held(starts, w_des, PAPER, disc, DT, kernels)
        old, _, fb_old = reference_held_before(starts, w_des, PAPER, disc, DT, kernels)
        step = robust_horizontal(starts, w_des, PAPER, disc, DT, 1, kernels)[0]
        vk = starts[0, :, 3] + 1j * starts[0, :, 4]
        with np.errstate(all="ignore"):
            frac = ((new - vk) / (step - vk)).real, ((old - vk) / (step - vk)).real
        for i, g in _grid_feasible(starts, w_des, PAPER, disc, kernels).items():
            if not g[0]:  # keeping course breaks a limit
                assert fb_old[i] and old[i] == step[i]
                assert fb_new[i] == (not g.any())
                if g.any():
                    assert g[round(float(frac[0][i]) * GRID)]
                else:
                    assert new[i] == step[i]
                continue
            at_new, at_old = (round(float(f[i]) * GRID) for f in frac)
            assert g[at_new] and g[at_old] and not fb_new[i] and not fb_old[i]
            if g.all() or np.flatnonzero(~g)[0] > np.flatnonzero(g)[-1]:  # 0 … J
                assert new[i] == old[i]
                same += 1
            elif new[i] != old[i]:
                assert at_new > at_old
                gapped += 1
    assert same > 10 and gapped > 0


def keep_course_case(rng, n):
    """(starts (3, n, 6), w_des, disc): τ_v 1 s, two off-time starts up to ±30 % and tens
    of degrees off the velocity, commands up to a few steps of a_max: keeping course
    breaks a limit from an off-time start for ~15 % of the vehicles, and for a third of
    those some point of the segment keeps them all."""
    disc = discretise(1.0, 0.3, 0.3, DT, n)
    v = rng.uniform(30, 200, n) * np.exp(1j * rng.uniform(-math.pi, math.pi, n))
    q = np.stack(
        [
            v,
            v * rng.uniform(0.7, 1.3, n) * np.exp(1j * rng.normal(0, 0.5, n)),
            v * np.exp(1j * rng.normal(0, 0.3, n)),
        ]
    )
    starts = np.zeros((3, n, 6))
    starts[..., 2] = 100.0
    starts[..., 3], starts[..., 4] = q.real, q.imag
    w_des = v + disc.g * rng.normal(0, 2 * PAPER.a_max, n) * np.exp(1j * rng.uniform(-4, 4, n))
    return starts, w_des, disc


@pytest.mark.parametrize("seed", range(3))
def test_a_vehicle_whose_keeping_course_breaks_takes_a_feasible_point(seed, backend):
    """Where keeping course breaks a limit from some start, the search may still find a
    grid point of the segment that keeps every limit, and returns it (not a fallback;
    before session 18 the vehicle fell back to its step-by-step point, which is not
    hold-safe); where no grid point does, the fallback. The plain reference's results to
    the bit, both kinds present."""
    rng = np.random.default_rng(900 + seed)
    starts, w_des, disc = keep_course_case(rng, 200)
    assert_same(starts, w_des, PAPER, disc, backend)
    w, _, fb = robust.robust_horizontal_held(starts, w_des, PAPER, disc, DT, backend)
    step = robust_horizontal(starts, w_des, PAPER, disc, DT, 1, backend)[0]
    vk = starts[0, :, 3] + 1j * starts[0, :, 4]
    taken = fell = 0
    for i, g in _grid_feasible(starts, w_des, PAPER, disc, robust.select("numpy")).items():
        if g[0]:
            continue
        if not fb[i]:
            assert g[round(float(((w[i] - vk[i]) / (step[i] - vk[i])).real) * GRID)]
            taken += 1
        else:  # none found (the grid search can miss a short feasible stretch)
            assert w[i] == step[i]
            fell += 1
    assert taken > 0 and fell > 0
