"""The optimised timing-robust horizontal projection (gcs.core.robust, issue 12) computes
exactly what the plain one did: the reference below is the implementation it replaced
(every round and every bisection step over every vehicle and every transition, np.angle
of every transition), kept verbatim. Results must be equal to the bit, on the service's
options (20 steps of slip, extra starts) and on random and hostile states and limits,
with the numpy backend and (where numba imports) with the compiled pre-test."""

import math

import numpy as np
import pytest

from fcbase.units import G0
from gcs.core import kernels as kern
from gcs.core import robust
from gcs.core.model import discretise
from gcs.core.projection import project_polar, rate_band
from gcs.core.robust import project_robust, timing_starts
from gcs.core.scenario import Limits

DT = 0.01
PAPER = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)


def _backends():
    out = [pytest.param(kern.select("numpy"), id="numpy")]
    try:
        numba = kern.select("numba")
    except ValueError:  # numba is optional: the numpy backend is tested alone then
        numba = None
    mark = pytest.mark.skipif(numba is None, reason="numba does not import")
    out.append(pytest.param(numba, id="numba", marks=mark))
    return out


@pytest.fixture(params=_backends())
def backend(request):
    return request.param


# --- the previous implementation, verbatim (slow reference) -----------------------------
MIN_SPEED_FOR_HEADING = 0.1
ROUNDS = 8
BACKOFF_ITERATIONS = 30
calls = {"back_off": 0}


def _transitions(starts_v, vc, e, hold=2):
    seq = [starts_v]
    for _ in range(hold):
        seq.append(e * seq[-1] + (1.0 - e) * vc)
    return np.concatenate(seq[:-1]), np.concatenate(seq[1:])


def _excess(start, end, lim, dt):
    s0 = np.abs(start)
    s1 = np.abs(end)
    lo, hi = rate_band(s0, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    over = (s1 - hi).max(axis=0)
    under = (lo - s1).max(axis=0)
    moving = (s0 > MIN_SPEED_FOR_HEADING) & (s1 > MIN_SPEED_FOR_HEADING)
    d = np.angle(end * start.conj())
    h_over = np.where(moving, d - lim.omega_max * dt, -np.inf).max(axis=0)
    h_under = np.where(moving, lim.omega_min * dt - d, -np.inf).max(axis=0)
    return over, under, h_over, h_under


def reference_horizontal(starts, w_des, lim, disc, dt, hold=2):
    to_c = np.array([1.0, 1.0j])
    sv = starts[..., 3:5] @ to_c
    vk = sv[0]
    e = disc.e
    speed = np.abs(vk)
    lo, hi = rate_band(speed, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    on_lo, on_hi = lo.copy(), hi.copy()
    a_lo = np.full(speed.shape, lim.omega_min * dt)
    a_hi = np.full(speed.shape, lim.omega_max * dt)
    on_alo, on_ahi = a_lo.copy(), a_hi.copy()
    fallback = np.zeros(speed.shape, dtype=bool)
    scale = np.maximum(np.maximum(speed, np.abs(w_des)), 1.0)
    for _ in range(ROUNDS):
        w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        bad = ((over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)) & ~fallback
        if not bad.any():
            break
        tiny = 1e-12 * scale
        rho = np.abs(w)
        ang = np.angle(w * vk.conj())
        act = ~fallback
        hi = np.where(act & (over > 0), np.minimum(hi, rho - over - tiny), hi)
        lo = np.where(act & (under > 0), np.maximum(lo, rho + under + tiny), lo)
        a_hi = np.where(act & (h_over > 0), np.minimum(a_hi, ang - h_over - 1e-13), a_hi)
        a_lo = np.where(act & (h_under > 0), np.maximum(a_lo, ang + h_under + 1e-13), a_lo)
        crossed = (lo > hi) | (a_lo > a_hi)
        if crossed.any():
            fallback |= crossed
            lo = np.where(fallback, on_lo, lo)
            hi = np.where(fallback, on_hi, hi)
            a_lo = np.where(fallback, on_alo, a_lo)
            a_hi = np.where(fallback, on_ahi, a_hi)
    else:
        w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        fallback |= (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
    if fallback.any():
        w_on, _ = project_polar(vk, w_des, on_lo, on_hi, on_alo, on_ahi)
        w = np.where(fallback, w_on, w)
        idx = np.flatnonzero(fallback)
        w_bo, ok = _back_off(sv[:, idx], vk[idx], w_on[idx], e[idx], lim, dt, hold)
        w[idx] = w_bo
        fallback[idx] = ~ok
    return w, w == w_des, fallback


def _back_off(sv, vk, w_on, e, lim, dt, hold):
    calls["back_off"] += vk.size

    def feasible(w):
        vc = (w - e * vk) / (1.0 - e)
        start, end = _transitions(sv, vc, e, hold)
        over, under, h_over, h_under = _excess(start, end, lim, dt)
        return (over <= 0) & (under <= 0) & (h_over <= 0) & (h_under <= 0)

    ok = feasible(vk)
    lo = np.zeros(vk.shape)
    hi = np.ones(vk.shape)
    for _ in range(BACKOFF_ITERATIONS):
        mid = 0.5 * (lo + hi)
        good = feasible(vk + mid * (w_on - vk))
        lo = np.where(good, mid, lo)
        hi = np.where(good, hi, mid)
    return np.where(ok, vk + lo * (w_on - vk), w_on), ok


# --- cases --------------------------------------------------------------------------------


def fleet_case(rng, n, lim, slack, extra, hostile=False):
    """(starts (S, n, 6), w_des (n,), disc, hold): a fleet turning and braking hard, with
    previous references that differ from its velocity (so early and late starts differ)
    and extra starts off the predicted path."""
    tau_v = rng.choice([3.0, 10.0, 20.0])
    disc = discretise(tau_v, 0.3, 0.3, DT, n)
    lo_v = 0.0 if hostile else 0.5 * lim.v_min
    hi_v = 1.2 * lim.v_max if hostile else min(1.1 * lim.v_max, 200.0)
    speed = rng.uniform(lo_v, hi_v, n)
    if hostile:  # at rest, at the heading threshold, at the band's edges
        pick = rng.integers(0, 6, n)
        speed = np.select(
            [pick == 0, pick == 1, pick == 2, pick == 3],
            [0.0, MIN_SPEED_FOR_HEADING * (1 + rng.normal(0, 1e-9, n)), lim.v_min, lim.v_max],
            speed,
        )
    hdg = rng.uniform(-math.pi, math.pi, n)
    state = np.column_stack(
        [
            rng.uniform(-100, 100, (n, 2)),
            rng.uniform(0, 300, n),
            speed * np.cos(hdg),
            speed * np.sin(hdg),
            rng.uniform(-20, 20, n),
        ]
    )
    turn = rng.normal(0, 0.4, (slack, n))
    gain = rng.uniform(0.5, 1.5, (slack, n))
    prev = np.empty((slack, n, 3))
    for j in range(slack):
        rot = np.exp(1j * turn[j]) * gain[j] * (state[:, 3] + 1j * state[:, 4])
        prev[j] = np.column_stack([rot.real, rot.imag, state[:, 2] + state[:, 5]])
    starts = timing_starts(state, prev, disc, slack)
    if extra:
        ex = np.repeat(state[None], extra, axis=0)
        rot = np.exp(1j * rng.normal(0, 0.2, (extra, n))) * rng.uniform(0.8, 1.2, (extra, n))
        v = (state[:, 3] + 1j * state[:, 4]) * rot
        ex[..., 3], ex[..., 4] = v.real, v.imag
        starts = np.concatenate([starts, ex])
    scale = rng.choice([0.01, 0.3, 3.0, 100.0]) * abs(lim.a_max) * DT
    w_des = state[:, 3] + 1j * state[:, 4]
    w_des = w_des + disc.g * rng.normal(0, scale / DT, n) * np.exp(1j * rng.uniform(-4, 4, n))
    if hostile:  # opposite to the velocity, zero, exactly the velocity
        pick = rng.integers(0, 5, n)
        v = state[:, 3] + 1j * state[:, 4]
        w_des = np.select([pick == 0, pick == 1, pick == 2], [-v, 0.0 * v, v], w_des)
    return starts, w_des, disc, slack + 1


def random_limits(rng):
    v_min = rng.uniform(0, 30)
    a = rng.uniform(0.5, 6 * G0)
    w_lo, w_hi = rng.uniform(0.05, 3.0), rng.uniform(0.05, 3.0)
    return Limits(v_min, v_min + rng.uniform(5, 400), -a, a * rng.uniform(0.3, 1.5),
                  -w_lo, w_hi, -30, 30, -5, 5)  # fmt: skip


def assert_same(starts, w_des, lim, disc, hold, backend):
    want = reference_horizontal(starts, w_des, lim, disc, DT, hold)
    got = robust.robust_horizontal(starts, w_des, lim, disc, DT, hold, backend)
    for a, b in zip(want, got, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b), (a[a != b], b[a != b])
    return want


@pytest.mark.parametrize("seed", range(6))
def test_service_options_give_the_same_setpoints(seed, backend):
    """What a wall-clock tick passes: 20 steps of slip, 5 extra starts, paper limits."""
    rng = np.random.default_rng(seed)
    for _ in range(3):
        starts, w_des, disc, hold = fleet_case(rng, 40, PAPER, 20, 5)
        assert_same(starts, w_des, PAPER, disc, hold, backend)


@pytest.mark.parametrize("seed", range(40))
def test_random_and_hostile_states_and_limits_give_the_same_result(seed, backend):
    rng = np.random.default_rng(1000 + seed)
    lim = PAPER if seed % 3 == 0 else random_limits(rng)
    slack = int(rng.choice([1, 2, 5, 20]))
    extra = int(rng.choice([0, 1, 5]))
    starts, w_des, disc, hold = fleet_case(rng, 30, lim, slack, extra, hostile=seed % 2 == 1)
    assert_same(starts, w_des, lim, disc, hold, backend)


def test_the_cases_reach_every_path(backend):
    """The cases above are not all easy ones: shrinking rounds, the back-off bisection
    and the fallback all occur (else equality would prove little)."""
    rng = np.random.default_rng(7)
    before = calls["back_off"]
    fallback = changed = 0
    for seed in range(12):
        lim = PAPER if seed % 3 == 0 else random_limits(rng)
        starts, w_des, disc, hold = fleet_case(rng, 30, lim, 20, 5, hostile=seed % 2 == 1)
        _, same, fb = assert_same(starts, w_des, lim, disc, hold, backend)
        fallback += int(fb.sum())
        changed += int((~same).sum())
    assert calls["back_off"] > before
    assert fallback > 0
    assert changed > 0


def test_wide_heading_bounds_take_the_plain_heading_test(backend):
    """ω·Δt ≥ π: the cross-product pre-test does not apply; the plain test gives the same."""
    rng = np.random.default_rng(3)
    lim = Limits(10, 600, -5 * G0, 5 * G0, -400.0, 400.0, -30, 30, -5, 5)
    starts, w_des, disc, hold = fleet_case(rng, 20, lim, 5, 2)
    assert_same(starts, w_des, lim, disc, hold, backend)


def test_project_robust_with_the_service_options_is_unchanged(monkeypatch, backend):
    """End to end (vertical climb-rate form included): the module's projection with its
    horizontal part replaced by the reference gives the same commands."""
    rng = np.random.default_rng(11)
    n = 24
    starts, _, disc, _ = fleet_case(rng, n, PAPER, 20, 5)
    state = starts[0]
    prev = rng.normal(0, 1, (20, n, 3)) + state[None, :, 3:6]
    u = rng.normal(0, 30, (n, 3))
    args = (state, u, prev, PAPER, disc, 0.3, 0.3, DT)
    kw = {"slack": 20, "climb_rate": True, "extra_starts": starts[41:]}
    got = project_robust(*args, **kw, kernels=backend)
    monkeypatch.setattr(robust, "robust_horizontal", lambda *a: reference_horizontal(*a[:-1]))
    want = project_robust(*args, **kw)
    for a, b in zip(want, got, strict=True):
        assert np.array_equal(a, b)


def test_non_finite_velocities_give_the_same_result(backend):
    """Garbage in (a NaN or infinite velocity, a NaN command): the same garbage out, and
    the other vehicles' results unaffected by it."""
    rng = np.random.default_rng(5)
    starts, w_des, disc, hold = fleet_case(rng, 12, PAPER, 5, 2)
    starts[:, 0, 3] = np.nan
    starts[:, 1, 4] = np.inf
    starts[3:, 2, 3] = -np.inf  # one start of one vehicle only
    w_des[4] = complex(np.nan, 1.0)
    with np.errstate(all="ignore"):
        want = reference_horizontal(starts, w_des, PAPER, disc, DT, hold)
        got = robust.robust_horizontal(starts, w_des, PAPER, disc, DT, hold, backend)
    for a, b in zip(want, got, strict=True):
        assert np.array_equal(a, b, equal_nan=True)


def test_the_starts_velocities_are_the_products_bits():
    """The starts' complex velocities (robust._velocities, without the product when this
    numpy's product gives the same bits, robust._direct_is_exact) are the product
    starts[..., 3:5] @ [1, 1j] to the bit: random fleets of several sizes with signed
    zeros, subnormal and huge components, and with infinite and NaN ones (the product's
    NaN + NaN·j)."""
    rng = np.random.default_rng(12)
    specials = np.array([0.0, -0.0, 5e-324, -3e-310, 1e308, -1e308, np.inf, -np.inf, np.nan])
    for shape in ((1, 1, 6), (3, 5, 6), (26, 7, 6), (46, 1000, 6)):
        for finite in (True, False):
            st = rng.normal(0, 20, shape)
            pick = specials[:6] if finite else specials
            for c in (3, 4):
                where = rng.random(shape[:2]) < 0.2
                st[..., c][where] = rng.choice(pick, where.sum())
            with np.errstate(invalid="ignore"):
                want = st[..., 3:5] @ np.array([1.0, 1.0j])
                got = robust._velocities(st)
                assert got.tobytes() == want.tobytes(), (shape, finite)
                if robust._direct_is_exact():
                    assert robust._velocities_direct(st).tobytes() == want.tobytes()


def test_the_compiled_pre_test_selects_few_starts(monkeypatch):
    """What makes the numba backend fast: of a service tick's starts, numpy evaluates only
    those the scan selects (here under 5 % of them; every one of them, unselected, would be
    evaluated by the numpy backend)."""
    pytest.importorskip("numba")
    numba = kern.select("numba")
    rng = np.random.default_rng(2)
    starts, w_des, disc, hold = fleet_case(rng, 200, PAPER, 20, 5)
    seen = []
    scan = numba.jit.robust_scan

    def spy(*a):
        got = scan(*a)
        flags = a[-1]
        # what it returns is np.nonzero of the flags it wrote, in that order
        for x, y in zip(got, np.nonzero(flags), strict=True):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        seen.append((flags.size, int(np.count_nonzero(flags))))
        return got

    monkeypatch.setattr(numba.jit, "robust_scan", spy)
    assert_same(starts, w_des, PAPER, disc, hold, numba)
    total = sum(s for s, _ in seen)
    chosen = sum(c for _, c in seen)
    print(f"{chosen} of {total} starts selected in {len(seen)} scans")
    assert seen and 0 < chosen < 0.05 * total


def test_a_fleet_large_enough_for_numpy_to_elide_its_products(backend):
    """From 16 384 vehicles even the on-time projection's own products (n complex values,
    256 KiB) are evaluated with swapped operands by numpy; the rounds over a few vehicles
    must still give what the plain code computed over all of them."""
    rng = np.random.default_rng(9)
    n = robust.ELIDE_BYTES // 16
    starts, w_des, disc, hold = fleet_case(rng, n, PAPER, 1, 1)
    _, same, _ = assert_same(starts, w_des, PAPER, disc, hold, backend)
    assert (~same).sum() > 100  # many vehicles were projected, some over several rounds


def reference_timing_starts(state, prev_refs, disc, slack=1, extra=None):
    """timing_starts before its one-airframe path (one matmul per drive and step), verbatim."""
    phi_t, gam_t, inv_t = robust._maps(disc)
    prev = np.asarray(prev_refs, dtype=float)
    if prev.ndim == 2:
        prev = prev[None]
    m = 0 if extra is None else len(extra)
    out = np.empty((1 + 2 * slack + m, *np.shape(state)), dtype=np.result_type(state, float))
    out[0] = state
    x = state
    for j in range(slack):
        x = robust._apply(x - robust._apply(prev[min(j, len(prev) - 1)], gam_t), inv_t)
        out[1 + j] = x
    x = state
    forced = robust._apply(prev[0], gam_t)
    for j in range(slack):
        x = robust._apply(x, phi_t) + forced
        out[1 + slack + j] = x
    if m:
        out[1 + 2 * slack :] = extra
    return out


@pytest.mark.parametrize("seed", range(6))
def test_the_timing_starts_are_the_plain_ones(seed):
    """One airframe (the stacked drives, the steps written in place) and mixed ones (per
    vehicle maps): the starts of the plain evaluation to the bit, for 1 to 60 vehicles,
    slips of 1 to 20 steps, fewer previous references than steps, one (n, 3) previous
    reference, extra starts, a work array, and NaN and infinite states."""
    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 6, 60):
        for slack in (1, 2, 20):
            mixed = rng.random() < 0.3
            tau_v = rng.choice([3.0, 10.0, 20.0], n) if mixed else rng.choice([3.0, 10.0])
            disc = discretise(tau_v, 0.3, 0.3, DT, n)
            state = rng.normal(0, 60, (n, 6))
            if rng.random() < 0.3:
                state[rng.integers(0, n), rng.integers(0, 6)] = rng.choice([np.nan, np.inf])
            m = int(rng.choice([1, max(1, slack // 2), slack]))
            prev = rng.normal(0, 60, (m, n, 3))
            if rng.random() < 0.2:
                prev = prev[0]  # r_{k-1} alone
            extra = rng.normal(0, 60, (3, n, 6)) if rng.random() < 0.5 else None
            with np.errstate(invalid="ignore", over="ignore"):  # (the NaN and inf cases)
                want = reference_timing_starts(state, prev, disc, slack, extra)
                got = timing_starts(state, prev, disc, slack, extra)
                work = np.full_like(want, 7.0)
                again = timing_starts(state, prev, disc, slack, extra, work)
            assert got.tobytes() == want.tobytes(), (n, slack, mixed)
            assert again is work and work.tobytes() == want.tobytes()


def _excess_max_numpy(sp, d, r_idx, k, lim, dt):
    """What _Transitions._excess_jit computed with numpy from the flagged starts' speeds
    and turns before jit.excess_max (the oracle)."""
    s0, s1 = sp[:-1], sp[1:]
    lo, hi = rate_band(s0, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
    moving = (s0 > MIN_SPEED_FOR_HEADING) & (s1 > MIN_SPEED_FOR_HEADING)
    out = [np.full(k, -np.inf) for _ in range(4)]
    pair = (
        (s1 - hi).max(axis=0),
        (lo - s1).max(axis=0),
        np.where(moving, d - lim.omega_max * dt, -np.inf).max(axis=0),
        np.where(moving, lim.omega_min * dt - d, -np.inf).max(axis=0),
    )
    for o, p in zip(out, pair, strict=True):
        np.maximum.at(o, r_idx, p)
    return out


@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_excess_maxima_are_numpys(seed):
    """jit.excess_max gives every vehicle's worst excesses as the numpy it replaced: the
    same values (a zero's sign and a NaN's payload aside, which no caller sees: they test
    > 0), on speeds at rest, at the heading threshold, at and beyond the band's edges,
    infinite and NaN, turns of ±π and NaN, vehicles with many, one or no flagged starts."""
    pytest.importorskip("numba")
    jit = kern.select("numba").jit
    rng = np.random.default_rng(seed)
    lim = PAPER if seed % 3 == 0 else random_limits(rng)
    hold = int(rng.choice([1, 2, 3]))
    k = int(rng.choice([1, 5, 40]))
    m = int(rng.integers(1, 4 * k + 2))
    r_idx = np.sort(rng.integers(0, k, m))
    sp = rng.uniform(0.0, 1.3 * lim.v_max, (hold + 1, m))
    pick = rng.integers(0, 12, sp.shape)
    special = [0.0, MIN_SPEED_FOR_HEADING, lim.v_min, lim.v_max, np.inf, np.nan]
    for j, v in enumerate(special):
        sp[pick == j] = v
    d = rng.uniform(-0.2, 0.2, (hold, m)) * rng.choice([0.01, 1.0, 10.0])
    pick = rng.integers(0, 12, d.shape)
    d[pick == 0], d[pick == 1], d[pick == 2] = math.pi, -math.pi, np.nan
    with np.errstate(invalid="ignore"):  # inf − inf: NaN, as in flight
        want = _excess_max_numpy(sp, d, r_idx, k, lim, DT)
    got = np.empty((4, k))
    jit.excess_max(
        sp, d, r_idx, float(lim.v_min), float(lim.v_max), float(lim.a_min * DT),
        float(lim.a_max * DT), MIN_SPEED_FOR_HEADING, float(lim.omega_max * DT),
        float(lim.omega_min * DT), got,
    )  # fmt: skip
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(np.isnan(w), np.isnan(g))
        assert np.array_equal(w, g, equal_nan=True)
        assert np.array_equal(w > 0, g > 0)


@pytest.mark.parametrize("seed", range(8))
def test_the_compiled_round_update_is_numpys(seed):
    """jit.tighten moves the violated bounds of a shrinking round as the numpy it
    replaced (gcs.core.robust._horizontal without numba): the same values, with excesses
    positive, zero, negative, infinite and NaN, bounds that cross, one or many vehicles."""
    pytest.importorskip("numba")
    jit = kern.select("numba").jit
    rng = np.random.default_rng(seed)
    n = int(rng.choice([1, 7, 300]))
    k = int(rng.integers(1, n + 1))
    rows = np.sort(rng.choice(n, k, replace=False))
    excess = rng.normal(0, 1, (4, k)) * rng.choice([1e-9, 1.0, 30.0])
    pick = rng.integers(0, 10, excess.shape)
    excess[pick == 0], excess[pick == 1], excess[pick == 2] = 0.0, np.inf, np.nan
    over, under, h_over, h_under = excess
    bad = (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
    at = np.flatnonzero(bad)
    sel = rows[at]
    rho = rng.uniform(0, 300, at.size)
    ang = rng.uniform(-0.1, 0.1, at.size)
    scale = np.maximum(rng.uniform(0, 300, n), 1.0)
    bounds = [rng.uniform(0, 300, n), rng.uniform(0, 300, n)]
    bounds += [rng.uniform(-0.05, 0.0, n), rng.uniform(0.0, 0.05, n)]
    lo, hi, a_lo, a_hi = (b.copy() for b in bounds)
    with np.errstate(invalid="ignore"):
        o, u, ho, hu = over[at], under[at], h_over[at], h_under[at]
        tiny = 1e-12 * scale[sel]
        hi[sel] = np.where(o > 0, np.minimum(hi[sel], rho - o - tiny), hi[sel])
        lo[sel] = np.where(u > 0, np.maximum(lo[sel], rho + u + tiny), lo[sel])
        a_hi[sel] = np.where(ho > 0, np.minimum(a_hi[sel], ang - ho - 1e-13), a_hi[sel])
        a_lo[sel] = np.where(hu > 0, np.maximum(a_lo[sel], ang + hu + 1e-13), a_lo[sel])
    got = [b.copy() for b in bounds]
    jit.tighten(sel, at, over, under, h_over, h_under, rho, ang, scale, *got)
    for want, g in zip((lo, hi, a_lo, a_hi), got, strict=True):
        assert np.array_equal(want, g, equal_nan=True)
    assert at.size or k < 3


def test_the_compiled_start_velocities_are_the_products_bits():
    """robust._start_velocities with numba: the velocities _velocities gives, bit for bit
    (signed zeros, subnormal and large components), and their parts in both layouts;
    non-finite components and arrays the kernel does not take give numpy's, no parts."""
    pytest.importorskip("numba")
    jit = kern.select("numba").jit
    vals = np.array([0.0, -0.0, 1.5, -2.5, 5e-324, -3e-310, 1e-300, 1e308, -1e308])
    x, y = (a.ravel() for a in np.meshgrid(vals, vals))
    for n in (1, 3, 64):
        st = np.zeros((x.size, n, 6))
        st[..., 3] = x[:, None]
        st[..., 4] = y[:, None]
        want = robust._velocities(st)
        got, parts = robust._start_velocities(st, jit)
        assert got.tobytes() == want.tobytes()
        if robust._velocities is robust._velocities_direct:
            re, im, re_t, im_t = parts
            assert re.tobytes() == np.ascontiguousarray(want.real).tobytes()
            assert im.tobytes() == np.ascontiguousarray(want.imag).tobytes()
            assert re_t.tobytes() == np.ascontiguousarray(want.real.T).tobytes()
            assert im_t.tobytes() == np.ascontiguousarray(want.imag.T).tobytes()
        bad = st.copy()
        bad[0, 0, 4] = np.nan
        got, parts = robust._start_velocities(bad, jit)
        assert parts is None
        assert got.tobytes() == robust._velocities_matmul(bad).tobytes()
        strided = np.concatenate([st, st], axis=2)[..., :6]
        got, parts = robust._start_velocities(strided, jit)
        assert parts is None and got.tobytes() == want.tobytes()
