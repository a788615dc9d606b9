"""The shrinking rounds with the compiled kernels (``gcs.core.robust._Rounds``, session 15)
compute what the numpy rounds (``_rounds_numpy``, with and without the compiled pre-test)
compute, to the bit: the points, the bounds they leave and the fallbacks, on the service's
options and on random and hostile fleets, with tiny active sets (one or two vehicles
still violating after the first round), rounds that do not converge, crossed bounds,
undefined headings and non-finite inputs. Also the compiled climb-rate interval
(``jit.robust_climb``) against ``gcs.core.climbrate.robust_climb``'s numpy, its
``remainder`` against ``np.mod``, the whole projection with both backends, and the
warm-up loading every kernel of a round."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_robust_equivalence import DT, PAPER, fleet_case, random_limits

from gcs.core import climbrate, robust
from gcs.core import kernels as kern
from gcs.core.model import discretise
from gcs.core.scenario import Limits
from tests.platform_math import numpy_atan2_is_libm

try:
    NUMBA = kern.select("numba")
except ValueError:  # numba is optional: nothing to compare then
    NUMBA = None
needs_numba = pytest.mark.skipif(NUMBA is None, reason="numba does not import")


def _bits(a) -> tuple:
    a = np.asarray(a)
    return a.dtype.str, a.shape, a.tobytes()


def _rounds(starts, w_des, lim, disc, hold, jit, fast: bool):
    """One backend's rounds on these starts: (w, fallback, lo, hi, a_lo, a_hi) after them
    (before the back-off), and the vehicles evaluated in each round."""
    sv, parts = robust._start_velocities(starts, jit)
    tr = robust._Transitions(sv, disc.e, lim, DT, hold, jit, parts)
    vk = sv[0]
    speed = np.abs(vk)
    lo, hi = robust.rate_band(speed, lim.v_min, lim.v_max, lim.a_min, lim.a_max, DT)
    a_lo = np.full(speed.shape, lim.omega_min * DT)
    a_hi = np.full(speed.shape, lim.omega_max * DT)
    on = (lo.copy(), hi.copy(), a_lo.copy(), a_hi.copy())
    bounds = (lo, hi, a_lo, a_hi)
    fallback = np.zeros(speed.shape, dtype=bool)
    scale = np.maximum(np.maximum(speed, np.abs(w_des)), 1.0)
    sizes: list[int] = []
    if fast:
        assert robust._rounds_apply(tr, w_des, disc.e, jit)
        rounds = robust._Rounds(tr, w_des, disc.e, speed, jit)
        got_b, got_on, got_scale = rounds.bounds()  # the compiled set-up: numpy's bits
        for a, b in zip((*got_b, *got_on, got_scale), (*bounds, *on, scale), strict=True):
            assert _bits(a) == _bits(b)
        bounds, on, scale = got_b, got_on, got_scale
        real = rounds.evaluate

        def spy(rows, *a):
            sizes.append(rows.size)
            return real(rows, *a)

        rounds.evaluate = spy
        w = rounds.run(bounds, on, fallback, scale)
        # _Rounds moves the bounds in place; the numpy rounds' last np.where copies are
        # the ones _horizontal goes on with, which are the on-time ones where it fell back
        out = (w, fallback, *bounds)
    else:
        w = robust._rounds_numpy(tr, w_des, disc.e, bounds, on, fallback, scale, jit)
        out = (w, fallback)
    return out, sizes


def _fused(starts, w_des, lim, disc, hold, numpy_angles=False):
    """The rounds in one compiled call (robust._rounds_fused; ``numpy_angles``: the
    compiled generator that leaves the angles to numpy's arctan2): (w, fallback, on-time
    bounds)."""
    sv, parts = robust._start_velocities(starts, NUMBA.jit)
    tr = robust._Transitions(sv, disc.e, lim, DT, hold, NUMBA.jit, parts)
    fallback = np.zeros(sv.shape[1], dtype=bool)
    w, on = robust._rounds_fused(
        tr, w_des, disc.e, np.abs(sv[0]), fallback, NUMBA.jit, numpy_angles
    )
    return w, fallback, on


def _assert_rounds_same(starts, w_des, lim, disc, hold):
    """The compiled rounds (numpy's complex arithmetic kept, and in one compiled call with
    it reproduced) against the numpy rounds with the compiled pre-test and without it: the
    same points and fallbacks, bit for bit (and the whole horizontal projection, back-off
    included). Returns the round sizes of the compiled ones."""
    with np.errstate(all="ignore"):
        (w, fb, *_), sizes = _rounds(starts, w_des, lim, disc, hold, NUMBA.jit, True)
        (w_old, fb_old), _ = _rounds(starts, w_des, lim, disc, hold, NUMBA.jit, False)
        (w_np, fb_np), _ = _rounds(starts, w_des, lim, disc, hold, None, False)
        for a, b, c in ((w, w_old, w_np), (fb, fb_old, fb_np)):
            assert _bits(a) == _bits(b) == _bits(c)
        if robust._complex_ops_exact(NUMBA.jit):
            w_f, fb_f, _ = _fused(starts, w_des, lim, disc, hold)
            assert _bits(w_f) == _bits(w) and _bits(fb_f) == _bits(fb)
        if robust._complex_ops_exact(NUMBA.jit, angles=False):
            w_f, fb_f, _ = _fused(starts, w_des, lim, disc, hold, numpy_angles=True)
            assert _bits(w_f) == _bits(w) and _bits(fb_f) == _bits(fb)
        got = robust.robust_horizontal(starts, w_des, lim, disc, DT, hold, NUMBA)
        want = robust.robust_horizontal(starts, w_des, lim, disc, DT, hold, kern.select("numpy"))
        for a, b in zip(got, want, strict=True):
            assert _bits(a) == _bits(b)
    return sizes


@needs_numba
@pytest.mark.parametrize("seed", range(8))
def test_the_service_options_give_the_same_rounds(seed):
    """What a wall-clock tick passes (hold-safe: ``hold`` 1; plain robust: slack + 1),
    paper limits, 20 steps of slip and 5 extra starts."""
    rng = np.random.default_rng(seed)
    for n in (1, 2, 7, 40):
        starts, w_des, disc, hold = fleet_case(rng, n, PAPER, 20, 5)
        _assert_rounds_same(starts, w_des, PAPER, disc, 1)
        _assert_rounds_same(starts, w_des, PAPER, disc, hold)


@needs_numba
@pytest.mark.parametrize("seed", range(30))
def test_random_and_hostile_fleets_give_the_same_rounds(seed):
    rng = np.random.default_rng(5000 + seed)
    lim = PAPER if seed % 3 == 0 else random_limits(rng)
    slack = int(rng.choice([1, 2, 5, 20]))
    extra = int(rng.choice([0, 1, 5]))
    n = int(rng.choice([1, 3, 30, 200]))
    starts, w_des, disc, hold = fleet_case(rng, n, lim, slack, extra, hostile=seed % 2 == 1)
    _assert_rounds_same(starts, w_des, lim, disc, int(rng.choice([1, hold])))


@needs_numba
def test_the_cases_reach_tiny_rounds_fallbacks_and_unconverged_rounds():
    """Equality above proves something: later rounds on one or two vehicles, rounds that
    reach ROUNDS without converging, bounds that cross (fallback) all occur."""
    rng = np.random.default_rng(17)
    tiny = long = crossed = 0
    for seed in range(40):
        lim = PAPER if seed % 3 == 0 else random_limits(rng)
        starts, w_des, disc, _ = fleet_case(rng, 30, lim, 20, 5, hostile=seed % 2 == 1)
        sizes = _assert_rounds_same(starts, w_des, lim, disc, 1)
        tiny += any(0 < s <= 2 for s in sizes[1:])
        long += len(sizes) == robust.ROUNDS + 1
        with np.errstate(all="ignore"):
            (_, fb, *_), _ = _rounds(starts, w_des, lim, disc, 1, NUMBA.jit, True)
        crossed += int(fb.any())
    assert tiny > 0 and long > 0 and crossed > 0, (tiny, long, crossed)


@needs_numba
def test_undefined_headings_and_non_finite_inputs_give_the_same_rounds():
    """Vehicles at rest (no heading: the point keeps w_des's direction), a w_des of 0,
    NaN and infinite velocities and commands."""
    rng = np.random.default_rng(23)
    starts, w_des, disc, _ = fleet_case(rng, 16, PAPER, 5, 2, hostile=True)
    starts[:, 0, 3:5] = 0.0  # at rest in every start
    starts[0, 1, 3:5] = 1e-12  # below eps on time only
    w_des[2] = 0.0
    starts[:, 3, 3] = np.nan
    starts[:, 4, 4] = np.inf
    starts[3:, 5, 3] = -np.inf
    w_des[6] = complex(np.nan, 1.0)
    w_des[7] = complex(np.inf, 0.0)
    sizes = _assert_rounds_same(starts, w_des, PAPER, disc, 1)
    assert len(sizes) > 1
    _assert_rounds_same(starts, w_des, PAPER, disc, 3)


@needs_numba
def test_wide_heading_bounds_give_the_same_rounds():
    """ω·Δt ≥ π (the plain heading test) and a free heading band (≥ 2π)."""
    rng = np.random.default_rng(3)
    for w in (400.0, 700.0):
        lim = Limits(10, 600, -5 * 9.81, 5 * 9.81, -w, w, -30, 30, -5, 5)
        starts, w_des, disc, hold = fleet_case(rng, 20, lim, 5, 2)
        _assert_rounds_same(starts, w_des, lim, disc, hold)


@needs_numba
def test_limits_with_empty_on_time_bands_give_the_same_rounds():
    """Limits no mission validates (ω_min > ω_max, a_min > a_max, v_min > v_max): the
    on-time rectangle is empty for some vehicles from the start, so they fall back in the
    first round whether or not their point broke a limit."""
    rng = np.random.default_rng(29)
    cases = [
        Limits(10, 600, -50, 50, 0.2, 0.1, -30, 30, -5, 5),
        Limits(10, 600, 30, -30, -1, 1, -30, 30, -5, 5),
        Limits(300, 200, -50, 50, -1, 1, -30, 30, -5, 5),
    ]
    for lim in cases:
        starts, w_des, disc, _ = fleet_case(rng, 12, lim, 5, 2)
        _assert_rounds_same(starts, w_des, lim, disc, 1)
    # slow vehicles (no heading test below 0.1 m/s) among fast ones: an empty heading band
    # breaks no limit of theirs, yet they fall back in the first round
    lim = Limits(0, 600, -50, 50, 0.2, 0.1, -30, 30, -5, 5)
    starts, w_des, disc, _ = fleet_case(rng, 12, lim, 5, 2)
    starts[:, :6, 3:5] = 0.03
    w_des[:6] = complex(0.03, 0.03)
    with np.errstate(all="ignore"):
        (_, fb, *_), _ = _rounds(starts, w_des, lim, disc, 1, NUMBA.jit, True)
    assert fb[:6].all()
    _assert_rounds_same(starts, w_des, lim, disc, 1)


@needs_numba
def test_remainder_is_numpys_mod():
    """jit.remainder against np.mod: signs, zeros, multiples of the divisor, huge, tiny
    and non-finite values, and random angles against 2π."""
    jit = NUMBA.jit
    tau = 2 * math.pi
    special = [0.0, -0.0, 1e-300, -1e-300, 5e-324, math.pi, -math.pi, tau, -tau, 2 * tau]
    special += [1e300, -1e300, np.inf, -np.inf, np.nan, 3.0, -3.0]
    rng = np.random.default_rng(1)
    xs = np.concatenate([special, rng.normal(0, 10, 2000), rng.uniform(-7, 7, 2000)])
    for b in (2 * math.pi, -2 * math.pi, 3.0, 1e-300, np.inf, 0.0):
        with np.errstate(all="ignore"):
            want = np.mod(xs, b)
        got = np.array([jit.remainder(float(x), float(b)) for x in xs])
        assert _bits(got) == _bits(want), b


def _climb_case(rng, n, hostile):
    tau_z = rng.uniform(0.1, 1.0, n) if hostile else 0.3
    disc = discretise(3.0, tau_z, 0.3, DT, n)
    zdot = rng.uniform(-40, 40, n)
    d_des = rng.normal(0, 10, n)
    if hostile:
        pick = rng.integers(0, 6, n)
        zdot = np.select([pick == 0, pick == 1, pick == 2], [0.0, -0.0, 30.0], zdot)
        d_des = np.select([pick == 3, pick == 4], [0.0, -0.0], d_des)
    return zdot, d_des, disc


@needs_numba
@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_climb_interval_is_numpys(seed):
    rng = np.random.default_rng(seed)
    lim = PAPER if seed % 3 == 0 else random_limits(rng)
    if seed % 4 == 1:  # a band narrower than a step of slip moves z̈: empty robust sets
        lim = Limits(10, 600, -50, 50, -1, 1, -30, 30, -0.5, 0.5)
    n = int(rng.choice([1, 5, 300]))
    zdot, d_des, disc = _climb_case(rng, n, seed % 2 == 1)
    slip = int(rng.choice([1, 10, 20]))
    for clamp in (None, 1.0, rng.uniform(0.5, 2.0, n)):
        want = climbrate.robust_climb(zdot, d_des, lim, disc, DT, slip, clamp)
        got = climbrate.robust_climb(zdot, d_des, lim, disc, DT, slip, clamp, NUMBA.jit)
        for a, b in zip(want, got, strict=True):
            assert _bits(a) == _bits(b)
    assert climbrate._climb_jit_applies(zdot, d_des, lim, disc, None)


@needs_numba
def test_the_compiled_climb_interval_with_non_finite_inputs_and_strided_rates():
    """NaN and infinite climb rates and offsets, and ż a column of the state (strided)."""
    rng = np.random.default_rng(4)
    state = rng.normal(0, 20, (9, 6))
    state[0, 5] = np.nan
    state[1, 5] = np.inf
    state[2, 5] = -np.inf
    d_des = rng.normal(0, 5, 9)
    d_des[3] = np.nan
    d_des[4] = -np.inf
    disc = discretise(3.0, 0.3, 0.3, DT, 9)
    with np.errstate(all="ignore"):
        want = climbrate.robust_climb(state[:, 5], d_des, PAPER, disc, DT, 20, 1.0)
        got = climbrate.robust_climb(state[:, 5], d_des, PAPER, disc, DT, 20, 1.0, NUMBA.jit)
    for a, b in zip(want, got, strict=True):
        assert _bits(a) == _bits(b)


def test_the_climb_kernel_is_not_used_where_numpy_would_compute_otherwise():
    """float32 limits or gains (numpy computes their products in float32): numpy's path."""
    disc = discretise(3.0, 0.3, 0.3, DT, 3)
    z = np.zeros(3)
    lim32 = Limits(10, 600, -50, 50, -1, 1, np.float32(-30), 30, -5, 5)
    assert not climbrate._climb_jit_applies(z, z, lim32, disc, None)
    assert not climbrate._climb_jit_applies(z, z, PAPER, disc, np.ones(3, dtype=np.float32))
    assert not climbrate._climb_jit_applies(z, z.astype(np.float32), PAPER, disc, None)
    assert climbrate._climb_jit_applies(z, z, PAPER, disc, np.ones(3))


@needs_numba
@pytest.mark.parametrize("hold_safe", [False, True])
def test_project_robust_is_the_same_with_both_backends(hold_safe):
    """End to end with the service's options (climb-rate form, 20 steps of slip, extra
    starts): numba's setpoints are numpy's, bit for bit."""
    rng = np.random.default_rng(11)
    for n in (3, 24, 120):
        starts, _, disc, _ = fleet_case(rng, n, PAPER, 20, 5)
        state = starts[0]
        prev = rng.normal(0, 1, (20, n, 3)) + state[None, :, 3:6]
        u = rng.normal(0, 30, (n, 3))
        args = (state, u, prev, PAPER, disc, 0.3, 0.3, DT)
        kw = {"slack": 20, "climb_rate": True, "extra_starts": starts[41:], "hold_safe": hold_safe}
        got = robust.project_robust(*args, **kw, kernels=NUMBA, work={})
        want = robust.project_robust(*args, **kw, kernels=kern.select("numpy"))
        for a, b in zip(got, want, strict=True):
            assert _bits(a) == _bits(b)


def _round_kernels_loaded() -> None:
    """Run in a fresh process: which of a round's kernels warm_rare_paths alone loads."""
    from gcs.core.kernels import jit

    robust.warm_rare_paths(PAPER, 0.02, 1, kern.select("numba"))
    names = ["round_setup", "round_point", "round_radial", "round_scan", "round_worst"]
    names += ["round_bounds", "complex_ops"]
    if robust._complex_ops_exact(jit):  # the rounds in one call too
        names.append("rounds_run")
    elif robust._complex_ops_exact(jit, angles=False):  # with numpy's angles
        names.append("rounds_steps")
    print(json.dumps({k: bool(getattr(jit, k).signatures) for k in names}))


@needs_numba
@pytest.mark.timeout(240)
def test_the_rare_paths_warm_up_loads_every_kernel_of_a_round():
    from test_kernel_warmup import _fresh

    got = json.loads(_fresh("import test_rounds_jit as t; t._round_kernels_loaded()"))
    assert all(got.values()), got


def _scan_inputs(rng, S, k, hostile):
    """robust_scan's arguments for random starts and references (with ``hostile``: at
    rest, at the heading threshold, half turns, NaN and infinite parts, limits with empty
    or infinite bands, the heading pre-test off)."""
    speed = rng.uniform(0, 300, (S, k))
    hdg = rng.uniform(-math.pi, math.pi, (S, k))
    re, im = speed * np.cos(hdg), speed * np.sin(hdg)
    e = rng.uniform(0.3, 0.999, k)
    vc = rng.normal(0, 200, k) + 1j * rng.normal(0, 200, k)
    f = (1.0 - e) * vc
    lim = [10.0, 600.0, -49.0 * 0.01, 49.0 * 0.01]
    heading = True
    w_lo, w_hi = -math.pi / 2 * 0.01, math.pi / 2 * 0.01
    if hostile:
        pick = rng.integers(0, 8, (S, k))
        re = np.where(pick == 0, 0.0, re)
        im = np.where(pick == 0, 0.0, im)
        re = np.where(pick == 1, 0.1 * (1 + rng.normal(0, 1e-9, (S, k))), re)
        im = np.where(pick == 1, 0.0, im)
        re = np.where(pick == 2, np.nan, re)
        im = np.where(pick == 3, np.inf, im)
        half = rng.integers(0, k, max(1, k // 4))  # the reference opposite the start
        with np.errstate(all="ignore"):
            f[half] = -(1.0 + e[half]) * (re[0, half] + 1j * im[0, half]) * rng.uniform(1, 3)
        lim = [float(x) for x in rng.choice([0.0, 10.0, 300.0, np.inf], 2)] + lim[2:]
        lim[2] = float(rng.choice([-0.49, -np.inf, 0.2]))
        heading = bool(rng.integers(0, 2))
        w_lo, w_hi = -rng.uniform(0, 0.05), rng.uniform(0, 0.05)
    c_hi, s_hi, c_lo, s_lo = math.cos(w_hi), math.sin(w_hi), math.cos(w_lo), math.sin(w_lo)
    parts = [np.ascontiguousarray(x) for x in (re, im, e, f.real, f.imag)]
    tols = (robust.MIN_SPEED_FOR_HEADING, robust.SPEED_TOL)
    angles = (c_hi, s_hi, c_lo, s_lo, w_hi, w_lo, robust.HEADING_TOL)
    return (*parts, 1, *lim, *tols, heading, *angles)


@needs_numba
@pytest.mark.parametrize("seed", range(24))
def test_the_one_step_scan_flags_what_the_general_scan_flags(seed):
    """robust_scan with ``hold`` 1 (its one-step passes) against the general passes with
    ``hold`` 1: the same flags and flagged starts, on easy and hostile inputs."""
    rng = np.random.default_rng(900 + seed)
    jit = NUMBA.jit
    for S, k in ((1, 1), (3, 2), (26, 50), (26, 400)):
        args = _scan_inputs(rng, S, k, hostile=seed % 2 == 1)
        got_f = np.empty((S, k), dtype=np.uint8)
        want_f = np.empty((S, k), dtype=np.uint8)
        with np.errstate(all="ignore"):
            got = jit.robust_scan(*args, got_f)
            want = jit.scan_general(*args, want_f)
        assert _bits(got_f) == _bits(want_f)
        for a, b in zip(got, want, strict=True):
            assert _bits(a) == _bits(b)


@needs_numba
def test_the_scan_cases_flag_starts_of_every_kind():
    """The inputs above flag speed and heading bounds, and force starts (NaN, half turns),
    so equal flags prove something."""
    rng = np.random.default_rng(3)
    seen = np.zeros(16, dtype=bool)
    for seed in range(12):
        args = _scan_inputs(rng, 26, 400, hostile=seed % 2 == 1)
        flags = np.empty((26, 400), dtype=np.uint8)
        with np.errstate(all="ignore"):
            NUMBA.jit.robust_scan(*args, flags)
        seen[np.unique(flags)] = True
    for bit in (1, 2, 4, 8):
        assert any(seen[v] for v in range(16) if v & bit), bit


@needs_numba
def test_float32_limits_take_the_numpy_rounds():
    """A float32 limit (numpy computes its products in float32): the numpy rounds, with
    the same results as the numpy backend."""
    rng = np.random.default_rng(8)
    lim = Limits(10, 600, np.float32(-49.0), 49.0, -1.5, 1.5, -30, 30, -5, 5)
    starts, w_des, disc, _ = fleet_case(rng, 10, lim, 5, 2)
    sv, parts = robust._start_velocities(starts, NUMBA.jit)
    tr = robust._Transitions(sv, disc.e, lim, DT, 1, NUMBA.jit, parts)
    assert not robust._rounds_apply(tr, w_des, disc.e, NUMBA.jit)
    got = robust.robust_horizontal(starts, w_des, lim, disc, DT, 1, NUMBA)
    want = robust.robust_horizontal(starts, w_des, lim, disc, DT, 1, kern.select("numpy"))
    for a, b in zip(got, want, strict=True):
        assert _bits(a) == _bits(b)


@needs_numba
def test_the_complex_reproductions_are_numpys_here():
    """The compiled complex multiply, abs, division, exp and cos are numpy's to the bit on
    this machine, and atan2 where numpy's arctan2 is libm's (not on a CPU with AVX-512,
    whose arctan2 numpy computes in SIMD code of its own: ``tests/platform_math.py``); the
    probe says so, and so the one-call rounds run exactly where they are numpy's. And the
    probe would see a difference: a product without its fused multiply-add differs from
    numpy's."""
    rng = np.random.default_rng(2)
    a = rng.normal(0, 10, 1000) * 10.0 ** rng.uniform(-5, 5, 1000)
    a = a + 1j * rng.normal(0, 10, 1000)
    b = rng.normal(0, 10, 1000) + 1j * rng.normal(0, 10, 1000)
    c = rng.uniform(-7, 7, 1000)
    want = [a * b, a * b.conj(), np.abs(a), a / b.real, np.exp(1j * c), np.cos(c), np.angle(a)]
    out = np.empty(a.size, dtype=complex)
    for kind, ref in enumerate(want):
        NUMBA.jit.complex_ops(kind, a, b, c, out)
        got = out if ref.dtype == complex else np.ascontiguousarray(out.real)
        assert (_bits(got) == _bits(ref)) == (kind != 6 or numpy_atan2_is_libm()), kind
    assert robust._complex_ops_exact(NUMBA.jit) == numpy_atan2_is_libm()
    assert robust._complex_ops_exact(NUMBA.jit, angles=False)  # on either kind of machine
    plain = a.real * b.real - a.imag * b.imag
    assert not np.array_equal(plain, (a * b).real)  # so the probe's test has teeth


@needs_numba
@pytest.mark.skipif(numpy_atan2_is_libm(), reason="the tests above run the one-call rounds here")
@pytest.mark.timeout(600)
def test_the_one_call_rounds_are_numpys_where_numpys_arctan2_is_libms():
    """On a machine whose numpy takes AVX-512 arctan2 the one-call rounds are off (above),
    so the tests above do not compare them: this runs those tests again in a process whose
    numpy takes libm's (``NPY_DISABLE_CPU_FEATURES=X86_V4``, as on an AVX2 machine), where
    the probe holds and they do."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES="X86_V4")
    env.pop("PYTEST_XDIST_WORKER", None)
    ask = "complex_reproductions or service_options or hostile_fleets"
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0",
         __file__, "-k", ask],
        env=env, capture_output=True, text=True, timeout=540, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "skipped" not in run.stdout.splitlines()[-1]


@needs_numba
def test_a_nan_point_leaves_the_rounds_to_numpy():
    """A NaN point (garbage in): the one-call rounds give the rounds with numpy's complex
    arithmetic, whose NaNs are numpy's (the probe allows any NaN for a NaN)."""
    rng = np.random.default_rng(31)
    starts, w_des, disc, _ = fleet_case(rng, 6, PAPER, 5, 2)
    w_des[1] = complex(np.nan, 0.0)
    w_des[2] = complex(1e308, 1e308)  # overflows in the products
    with np.errstate(all="ignore"):
        (w, fb, *_), _ = _rounds(starts, w_des, PAPER, disc, 1, NUMBA.jit, True)
        for numpy_angles in (False, True):
            w_f, fb_f, _ = _fused(starts, w_des, PAPER, disc, 1, numpy_angles)
            assert np.isnan(w_f).any()
            assert _bits(w_f) == _bits(w) and _bits(fb_f) == _bits(fb)


@needs_numba
def test_the_generator_rounds_take_numpys_angles():
    """The rounds as a generator (``jit.rounds_steps``) with the angles numpy's arctan2
    gives, against :class:`robust._Rounds`, on the service's options: the same bits. Where
    numpy's arctan2 is not libm's (AVX-512) the same generator taking libm's angles itself
    (``jit.rounds_run``) gives other points for some fleets, so the batches of angles it
    hands out are the ones that decide (and a batch given wrong would be seen)."""
    rng = np.random.default_rng(41)
    differ = 0
    for _ in range(12):
        starts, w_des, disc, _ = fleet_case(rng, 200, PAPER, 20, 5)
        with np.errstate(all="ignore"):
            (w, fb, *_), _ = _rounds(starts, w_des, PAPER, disc, 1, NUMBA.jit, True)
            w_g, fb_g, _ = _fused(starts, w_des, PAPER, disc, 1, numpy_angles=True)
            w_l, _, _ = _fused(starts, w_des, PAPER, disc, 1, numpy_angles=False)
        assert _bits(w_g) == _bits(w) and _bits(fb_g) == _bits(fb)
        differ += _bits(w_l) != _bits(w)
    assert (differ > 0) == (not numpy_atan2_is_libm()), differ
