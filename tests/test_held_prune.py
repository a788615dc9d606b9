"""The hold-safe search's group test (gcs.core.kernels.held, issue 12): a candidate
whose every start a disc test clears is feasible without the starts' own tests
(``held_search_pruned``). It must decide nothing the per-start test would not: the same
stop, status and hints as ``held_search`` on the searches of property-generated
topology-switch-like ticks (every call captured from ``robust_horizontal_held``), every
start in a cleared disc passing ``held_candidate``'s test, and it must prune (fewer
start tests than the search without it)."""

import math

import numpy as np
import pytest
from test_hold_safe_equivalence import DT
from test_robust_equivalence import PAPER, random_limits

from gcs.core import holdsafe, robust
from gcs.core.kernels import select
from gcs.core.model import discretise
from gcs.core.robust import timing_starts

pytest.importorskip("numba")
from gcs.core.kernels import held, jit


def _switch_tick(seed):
    """(starts (26, n, 6), w_des (n,), lim, disc): a fleet of 160 flying at 20-80 m/s
    with the service's 26 starts (slack 10: previous references a few per cent and
    degrees off the velocity, and five other lags) whose commands jump by up to a few
    steps' acceleration, as at a topology switch (most vehicles search); the paper's
    limits, or random ones for every third seed."""
    rng = np.random.default_rng(4200 + seed)
    lim = PAPER if seed % 3 else random_limits(rng)
    n, slack = 160, 10
    tau_v = float(rng.choice([3.0, 10.0]))
    disc = discretise(tau_v, 0.3, 0.3, DT, n)
    speed = rng.uniform(20.0, 80.0, n)
    v = speed * np.exp(1j * rng.uniform(-math.pi, math.pi, n))
    state = np.column_stack(
        [rng.uniform(-100, 100, (n, 2)), rng.uniform(0, 300, n), v.real, v.imag,
         rng.uniform(-2, 2, n)]
    )  # fmt: skip
    prev = np.empty((slack, n, 3))
    for j in range(slack):
        rot = np.exp(1j * rng.normal(0, 0.02, n)) * rng.normal(1.0, 0.02, n) * v
        prev[j] = np.column_stack([rot.real, rot.imag, state[:, 2] + state[:, 5]])
    starts = timing_starts(state, prev, disc, slack)
    ex = np.repeat(state[None], 5, axis=0)
    rot = v * np.exp(1j * rng.normal(0, 0.01, (5, n))) * rng.normal(1.0, 0.01, (5, n))
    ex[..., 3], ex[..., 4] = rot.real, rot.imag
    starts = np.concatenate([starts, ex])
    jump = rng.uniform(0.2, 3.0, n) * abs(lim.a_max) * DT
    w_des = v + jump * np.exp(2j * math.pi * rng.uniform(size=n))
    return starts, w_des, lim, disc


KERNELS = {"pruned": "held_search_pruned", "top": "held_search_top"}


def _captured_calls(seed, monkeypatch):
    """Every held_search_pruned and held_search_top call of one robust_horizontal_held,
    as (which kernel, arguments before the call, stop, status, hint after it), and the
    fleet's discs and counts."""
    starts, w_des, lim, disc = _switch_tick(seed)
    calls = []

    def spy(kind):
        real = getattr(jit, KERNELS[kind])

        def call(*a):
            before = [x.copy() if isinstance(x, np.ndarray) else x for x in a]
            real(*a)
            calls.append((kind, before, a[21].copy(), a[22].copy(), a[20].copy()))

        return call

    for kind, name in KERNELS.items():
        monkeypatch.setattr(jit, name, spy(kind))
    kern = select("numba")
    robust.robust_horizontal_held(starts, w_des, lim, disc, DT, kern)
    monkeypatch.undo()
    return calls


def _ascending(calls):
    """The captured calls as held_search_pruned calls, (arguments, stop, status, hint):
    a top-down call's points turned lowest first (the order of the search before session
    18, whose runs of in-band points the segment certificate clears) with held_search's
    stop, status and hint on them."""
    out = []
    for kind, before, *after in calls:
        if kind == "pruned":
            out.append((before, *after))
            continue
        up = list(before)
        for i in (4, 5, 6):
            up[i] = np.ascontiguousarray(up[i][::-1])
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in up[:23]]
        held.held_search(*a)
        out.append((up, a[21], a[22], a[20]))
    return out


def _top_by_points(a):
    """held_search_top's answer (stop, status) for the rows of its arguments ``a``, each
    point decided alone by held_candidate over every start: points outside the band or
    breaking a limit passed over, the first that keeps every limit (0) or that it cannot
    decide (2) ends the row (status 1, stop K: none does)."""
    q_re, q_im, q_abs, cols, vc_re, vc_im, band_bad, tau, e = a[:9]
    lims, rows, begin = a[9:18], a[18], a[19]
    K, S = vc_re.shape[0], q_re.shape[1]
    stop, status = a[21].copy(), a[22].copy()
    for t in rows:
        k, st = begin[t], 1
        while k < K:
            if not band_bad[k, t]:
                flag, _ = held.held_candidate(
                    q_re, q_im, q_abs, cols[t], vc_re[k, t], vc_im[k, t], tau[t], *lims[:7],
                    True, e[t], *lims[7:], 0, S, np.zeros(S, np.uint8),
                )  # fmt: skip
                if flag != 1:
                    st = flag
                    break
            k += 1
        stop[t], status[t] = k, st
    return stop, status


@pytest.mark.parametrize("seed", range(8))
def test_the_pruned_search_is_the_search(seed, monkeypatch):
    """On every captured call, held_search (no group test) gives the same stop, status
    and hints as the pruned search did, the top-down search the stops and statuses of
    its points decided one by one, and the group test cleared some candidates."""
    calls = _captured_calls(seed, monkeypatch)
    assert {k for k, *_ in calls} == {"pruned", "top"} and len(calls) >= 3
    cleared = 0
    for kind, before, stop, status, hint in calls:
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        rows = a[18]
        if kind == "pruned":
            held.held_search(*a)
            assert np.array_equal(a[21][rows], stop[rows])
            assert np.array_equal(a[22][rows], status[rows])
            assert np.array_equal(a[20], hint)
        else:
            want_stop, want_status = _top_by_points(a)
            assert np.array_equal(want_stop[rows], stop[rows])
            assert np.array_equal(want_status[rows], status[rows])
        n = before[0].shape[0]
        stats = np.zeros(2, dtype=np.int64)
        b = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        getattr(held, KERNELS[kind])(*b, np.full(n, -1, np.int64), np.empty(n), stats)
        assert np.array_equal(b[21][rows], stop[rows])
        cleared += stats[0]
    assert cleared > 0


def _prune_counts(calls):
    """(start tests with the group test, start tests without it, candidates cleared)."""
    got = np.zeros(2, dtype=np.int64)
    without = np.zeros(2, dtype=np.int64)
    for kind, before, stop, _, _ in calls:
        n = before[0].shape[0]
        kernel = getattr(held, KERNELS[kind])
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        kernel(*a, np.full(n, -1, np.int64), np.empty(n), got)
        b = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        # a disc of infinite radius clears nothing: the per-start search alone
        kernel(*b, np.zeros(n, np.int64), np.full(n, np.inf), without)
        assert np.array_equal(a[21], b[21]) and np.array_equal(a[22], b[22])
        assert np.array_equal(a[21][a[18]], stop[a[18]])
    return got[1], without[1], got[0]


def test_the_group_test_prunes_start_tests(monkeypatch):
    """On switch-like ticks the group test clears candidates and the starts given to the
    per-start passes fall (by ~40 % with the search's rounds lowest first, as on
    bench_tick's switch tick before session 18; by ~18 % since its rounds run highest
    first and test far fewer points, most near the end of the feasible run: a regression
    that turns it off fails here)."""
    tested = untested = cleared = 0
    for seed in (1, 2, 4, 5):
        a, b, c = _prune_counts(_captured_calls(seed, monkeypatch))
        tested, untested, cleared = tested + a, untested + b, cleared + c
    assert cleared > 300
    assert tested <= 0.9 * untested


def _full_flag(q, vc, tv, et, lim, tol=holdsafe.HELD_TOL):
    """held_candidate's flag for the reference vc from every start q (S,) complex."""
    S = q.size
    qa = np.abs(q)[None]
    flag, _ = held.held_candidate(
        np.ascontiguousarray(q.real)[None], np.ascontiguousarray(q.imag)[None], qa, 0,
        vc.real, vc.imag, tv, lim.v_min, lim.v_max, lim.a_min, lim.a_max, lim.omega_min,
        lim.omega_max, tol, True, et, DT, robust.MIN_SPEED_FOR_HEADING, 0, S,
        np.zeros(S, dtype=np.uint8),
    )  # fmt: skip
    return flag


def _group(c, rho, vc, tv, et, lim):
    b_hi, b_lo, cross_ok, *_ = held._turn_bounds(lim.omega_min, lim.omega_max, DT)
    return held._group_clear(
        c.real, c.imag, abs(c), rho, vc.real, vc.imag, tv, et, lim.v_min, lim.v_max,
        lim.a_min, lim.a_max, lim.omega_min, lim.omega_max, holdsafe.HELD_TOL, DT,
        robust.MIN_SPEED_FOR_HEADING, cross_ok, b_hi, b_lo,
    )  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_every_start_in_a_cleared_disc_passes_the_full_test(seed):
    """Random centres, radii and references near the limits (a step's speed change, a
    turn near its bound, a held path near its acceleration and heading-rate limits):
    wherever the group test clears the disc of 47 starts (random in it, on its rim, and
    the rim's points nearest and furthest from 0 and across and along v − c),
    held_candidate finds every one feasible for sure. Both answers occur often."""
    rng = np.random.default_rng(9100 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    yes = no = 0
    for _ in range(500):
        tv = float(rng.choice([0.5, 3.0, 10.0]))
        et = math.exp(-DT / tv)
        speed = rng.uniform(max(lim.v_min, 1.0), min(lim.v_max, 200.0))
        c = speed * np.exp(1j * rng.uniform(-math.pi, math.pi))
        rho = float(rng.choice([1e-6, 0.01, 0.3, 3.0])) * rng.uniform(0.2, 1.0)
        # a reference whose first step moves by up to ~1.3 a_max·Δt and whose held path
        # reaches about the limits
        reach = rng.uniform(0.0, 1.3) * abs(lim.a_max) * DT / (1.0 - et)
        turn = rng.uniform(-math.pi, math.pi)
        if rng.uniform() < 0.5:  # about along ±c: the first step's speed change near its band
            reach = rng.uniform(0.9, 1.1) * abs(lim.a_max) * DT / (1.0 - et)
            turn = rng.normal(0.0, 0.3) + math.pi * rng.integers(0, 2)
        vc = c + reach * np.exp(1j * turn) * c / abs(c)
        ang = rng.uniform(0, 2 * math.pi, 16)
        inside = c + rho * np.sqrt(rng.uniform(size=24)) * np.exp(
            2j * math.pi * rng.uniform(size=24)
        )
        u, w = c / abs(c), (vc - c) / abs(vc - c)
        q = np.concatenate(
            [
                [c],
                inside,
                c + rho * np.exp(1j * ang),
                c + rho * np.array([u, -u, w, -w, 1j * w, -1j * w]),
            ]
        )
        # the disc as _group_disc bounds a vehicle's starts: the computed distances' largest
        if not _group(c, np.abs(q - c).max() * (1.0 + 1e-9), vc, tv, et, lim):
            no += 1
            continue
        yes += 1
        assert _full_flag(q, vc, tv, et, lim) == 0
    assert yes > 50 and no > 50


def test_the_group_test_refuses_what_it_cannot_know():
    """No clearance for non-finite values, an infinite radius, a start at v, or a disc
    holding 0."""
    lim = PAPER
    tv, et = 10.0, math.exp(-DT / 10.0)
    c = 50.0 + 10.0j
    vc = c + 3.0
    assert _group(c, 0.1, vc, tv, et, lim)
    assert not _group(c, math.inf, vc, tv, et, lim)
    assert not _group(c, math.nan, vc, tv, et, lim)
    assert not _group(c, 0.1, complex(math.nan, 0.0), tv, et, lim)
    assert not _group(c, 0.1, c, tv, et, lim)  # the reference is a start
    assert not _group(c, abs(c) + 1.0, vc, tv, et, lim)  # the disc holds 0
    q_re = np.array([[1.0, math.nan, 2.0]])
    centre, rho = np.full(1, -1, np.int64), np.empty(1)
    held._group_disc(q_re, q_re.copy(), 0, centre, rho)
    assert rho[0] == math.inf


@pytest.mark.parametrize("seed", range(4))
def test_starts_along_lines_in_a_cleared_disc_pass_the_full_test(seed):
    """Starts as after a topology switch (the previous references jumped): three arms
    from the current velocity, the history, the late-slip starts and the extra lags,
    each ten points along a line up to ~12 m/s long with a little spread across it, the
    disc as :func:`held._group_disc` bounds them (centre the start nearest their mean);
    references near the limits as above, and across the centre with the held path's
    heading rate near its limit. Wherever the group test clears, held_candidate
    finds every start feasible for sure; both answers occur."""
    rng = np.random.default_rng(9300 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    yes = no = 0
    for _ in range(400):
        tv = float(rng.choice([0.5, 3.0, 10.0]))
        et = math.exp(-DT / tv)
        speed = rng.uniform(max(lim.v_min, 1.0), min(lim.v_max, 200.0))
        q0 = speed * np.exp(1j * rng.uniform(-math.pi, math.pi))
        scale = float(rng.choice([0.05, 0.3, 1.0]))
        arms = []
        for _arm in range(3):
            length = scale * rng.uniform(0.5, 12.0)
            u = np.exp(1j * rng.uniform(-math.pi, math.pi))
            t = np.linspace(0.1, 1.0, 10) ** rng.uniform(0.8, 1.2)
            arms.append(q0 + length * t * u + scale * rng.normal(0, 0.05, 10) * 1j * u)
        q = np.concatenate([[q0], *arms])
        q = q[np.abs(q) > 0]
        qr, qi = np.ascontiguousarray(q.real)[None], np.ascontiguousarray(q.imag)[None]
        centre, rho = np.full(1, -1, np.int64), np.empty(1)
        held._group_disc(qr, qi, 0, centre, rho)
        c = q[centre[0]]
        reach = rng.uniform(0.0, 1.3) * abs(lim.a_max) * DT / (1.0 - et)
        turn = rng.uniform(-math.pi, math.pi)
        mode = rng.uniform()
        if mode < 0.4:
            reach = rng.uniform(0.9, 1.1) * abs(lim.a_max) * DT / (1.0 - et)
            turn = rng.normal(0.0, 0.3) + math.pi * rng.integers(0, 2)
        elif mode < 0.7:  # across c: the held path's heading rate |c|·r/(τ|c|²) near its limit
            wl = max(min(lim.omega_max, -lim.omega_min), 1e-3)
            reach = rng.uniform(0.7, 1.1) * wl * tv * abs(c)
            turn = math.pi / 2 * (2 * rng.integers(0, 2) - 1) + rng.normal(0.0, 0.2)
        vc = c + reach * np.exp(1j * turn) * c / abs(c)
        if not _group(c, rho[0], vc, tv, et, lim):
            no += 1
            continue
        yes += 1
        assert _full_flag(q, vc, tv, et, lim) == 0
    assert yes > 30 and no > 30


@pytest.mark.parametrize("S", [1, 3, 4, 5, 9, 33])
def test_the_padded_passes_decide_as_unpadded(S, monkeypatch):
    """held_search_pruned runs the per-start passes over a vehicle's starts padded to a
    multiple of held.PASS_LANES with copies of its first start: with a number of starts
    that leaves 0 to 3 pads (and the 26-start fleets above, 2), the same stop, status and
    hints as held_search on every captured call, cut to the first S starts (repeated to
    33)."""
    calls = _ascending(_captured_calls(3, monkeypatch))
    tests = 0
    for before, _, _, _ in calls:
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        idx = np.arange(S) % a[0].shape[1]
        for i in range(3):
            a[i] = np.ascontiguousarray(a[i][:, idx])
        a[20] = a[20] % S
        b = [x.copy() if isinstance(x, np.ndarray) else x for x in a]
        held.held_search(*a)
        n = b[0].shape[0]
        stats = np.zeros(2, dtype=np.int64)
        held.held_search_pruned(*b, np.full(n, -1, np.int64), np.empty(n), stats)
        rows = a[18]
        assert np.array_equal(a[21][rows], b[21][rows])
        assert np.array_equal(a[22][rows], b[22][rows])
        assert np.array_equal(a[20], b[20])
        tests += stats[1]
    assert tests > 0
