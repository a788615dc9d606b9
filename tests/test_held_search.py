"""The compiled hold-safe search (gcs.core.kernels.held, issue 12) decides each candidate
as the compiled scan it replaced (jit.held_scan with the first step, the |v_c| band
tested by numpy) does, whatever the start it tries first and whichever starts its
branch-free pass clears; and its sure answers agree with the plain numpy test (the first
step from every start and the held extremes). The whole search against the plain one:
tests/test_hold_safe_equivalence.py (both backends)."""

import numpy as np
import pytest
from test_hold_safe_equivalence import DT, near_limit_case, plain_breaks
from test_robust_equivalence import PAPER, fleet_case, random_limits

from gcs.core import holdsafe, robust
from gcs.core.robust import _Transitions

pytest.importorskip("numba")
from gcs.core.kernels import (
    held,
    jit,
)

K = 5


def _case(seed):
    """(sv (S, n) complex, vc (K, n) candidates, tau, e, lim): service-like fleets (paper
    or random limits, some hostile) with candidates along each vehicle's segment from
    keeping course to its desired point, or extremes a few ulps from the limits."""
    rng = np.random.default_rng(700 + seed)
    if seed % 4 == 3:
        n, S = 120, 9
        q, vc1, tau, lim = near_limit_case(rng, n, S)
        e = np.exp(-DT / tau)
        vc = vc1[None] * (1.0 + rng.integers(-2, 3, (K, n)) * 2.0**-52)
        return q, vc, tau, e, lim
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    n = 120
    starts, w_des, disc, _ = fleet_case(rng, n, lim, 20, 5, hostile=seed % 3 == 1)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    frac = np.sort(rng.uniform(0, 1, (K, n)), axis=0)
    w = vk + frac * (w_des - vk)
    vc = (w - disc.e * vk) / (1.0 - disc.e)
    return sv, vc, disc.tau_v, disc.e, lim


def _acc_work(S):
    """_clear_acc's scratch, filled with NaN (what it holds before must not matter)."""
    return np.full((held.ACC_WORK_ROWS, S), np.nan)


def _band_bad(vc, e, lim):
    avc = np.abs(vc)
    g = 1.0 - e
    return (g * (avc - lim.v_max) > 0) | (g * (lim.v_min - avc) > 0)


def _search(sv, vc, tau, e, lim, hint):
    n = sv.shape[1]
    q = [np.ascontiguousarray(x.T) for x in (sv.real, sv.imag, np.abs(sv))]
    stop = np.empty(n, dtype=np.int64)
    status = np.empty(n, dtype=np.uint8)
    jit.held_search(q[0], q[1], q[2], np.arange(n), np.ascontiguousarray(vc.real),
                    np.ascontiguousarray(vc.imag), _band_bad(vc, e, lim), tau.astype(float),
                    e.astype(float), lim.v_min, lim.v_max, lim.a_min, lim.a_max,
                    lim.omega_min, lim.omega_max, holdsafe.HELD_TOL, DT,
                    robust.MIN_SPEED_FOR_HEADING, np.arange(n), np.zeros(n, dtype=np.int64),
                    hint, stop, status)  # fmt: skip
    return stop, status


def _scan_flags(sv, vc, tau, e, lim):
    """The replaced path: the band by numpy, then held_scan with ``step`` (K, n)."""
    n = sv.shape[1]
    out = np.empty(vc.shape, dtype=np.uint8)
    for k in range(vc.shape[0]):
        flags = np.empty(n, dtype=np.uint8)
        jit.held_scan(np.ascontiguousarray(sv.real), np.ascontiguousarray(sv.imag),
                      np.abs(sv), np.arange(n), vc[k].real.copy(), vc[k].imag.copy(),
                      tau.astype(float), lim.v_min, lim.v_max, lim.a_min, lim.a_max,
                      lim.omega_min, lim.omega_max, holdsafe.HELD_TOL, flags, True,
                      e.astype(float), DT, robust.MIN_SPEED_FOR_HEADING)  # fmt: skip
        out[k] = np.where(_band_bad(vc[k], e, lim), 1, flags)
    return out


@pytest.mark.parametrize("seed", range(16))
def test_the_search_decides_each_candidate_as_the_scan_it_replaced(seed):
    """Each vehicle's run of feasible points and the answer on the point after it are
    those of held_scan on every point, from any start tried first."""
    sv, vc, tau, e, lim = _case(seed)
    n = sv.shape[1]
    flags = _scan_flags(sv, vc, tau, e, lim)
    not_good = flags != 0
    want_stop = np.where(not_good.any(axis=0), not_good.argmax(axis=0), K)
    want_status = np.where(want_stop < K, flags[np.minimum(want_stop, K - 1), np.arange(n)], 0)
    rng = np.random.default_rng(seed)
    for hint in (np.zeros(n, dtype=np.int64), rng.integers(0, sv.shape[0], n)):
        stop, status = _search(sv, vc, tau, e, lim, hint.astype(np.int64))
        assert np.array_equal(stop, want_stop), np.flatnonzero(stop != want_stop)
        assert np.array_equal(status, want_status)
    assert (want_status == 1).sum() > 0 and (want_stop > 0).sum() > 0  # both answers occur


@pytest.mark.parametrize("seed", range(16))
def test_the_search_is_never_wrong_when_it_decides(seed):
    """Points before a vehicle's stop keep every limit by the plain test (the first
    step from every start, as _Transitions evaluates it with hold 1, and the held
    extremes); a stop with status 1 breaks one."""
    sv, vc, tau, e, lim = _case(seed)
    n = sv.shape[1]
    stop, status = _search(sv, vc, tau, e, lim, np.zeros(n, dtype=np.int64))
    tr = _Transitions(sv, e, lim, DT, 1, None)
    plain_bad = np.empty(vc.shape, dtype=bool)
    for k in range(K):
        step = np.logical_or.reduce([x > 0 for x in tr.excess(None, vc[k])])
        plain_bad[k] = step | plain_breaks(sv, vc[k], tau, e, lim)
    for i in range(n):
        assert not plain_bad[: stop[i], i].any(), i
        if status[i] == 1:
            assert plain_bad[stop[i], i], i
    assert (status == 2).sum() <= 0.1 * n  # few left to numpy


def test_the_branch_free_pass_clears_most_starts_of_the_service_cases():
    """On service-like fleets the pass (with its second, on the acceleration alone)
    clears most (start, candidate) pairs (else it would cost, not save), and a start it
    clears passes the full per-start test alone. The second fleet (τ_v 10 s) has held
    paths near the acceleration limit, points near keeping course as the rounds have."""
    lim = PAPER
    b_hi, b_lo = lim.omega_max * DT, lim.omega_min * DT
    cleared = total = by_root = 0
    for seed, frac in ((11, 1.0), (1, 0.2)):
        rng = np.random.default_rng(seed)
        starts, w_des, disc, _ = fleet_case(rng, 200, PAPER, 20, 5)
        sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
        vk = sv[0]
        vc = (vk + frac * (w_des - vk) - disc.e * vk) / (1.0 - disc.e)
        rows = [np.ascontiguousarray(x.T) for x in (sv.real, sv.imag, np.abs(sv))]
        S = sv.shape[0]
        none = np.zeros(S, dtype=np.uint8)
        for i in range(200):
            out = np.empty(S, dtype=np.uint8)
            args = (vc[i].real, vc[i].imag, float(disc.tau_v[i]), lim.v_min, lim.v_max,
                    lim.a_min, lim.a_max, lim.omega_min, lim.omega_max,
                    holdsafe.HELD_TOL)  # fmt: skip
            _, left = held._clear(rows[0][i], rows[1][i], rows[2][i], *args, float(disc.e[i]),
                                  DT, robust.MIN_SPEED_FOR_HEADING, True, np.cos(b_hi),
                                  np.sin(b_hi), np.cos(b_lo), np.sin(b_lo), out)  # fmt: skip
            if left:  # the acceleration bound at an upper bound of the root
                before = out.copy()
                held._clear_acc(rows[0][i], rows[1][i], rows[2][i], *args[:3], lim.a_min,
                                lim.a_max, holdsafe.HELD_TOL, out, _acc_work(S))  # fmt: skip
                assert np.all((out == before) | ((before == 2) & (out == 1)))
                by_root += int(((before == 2) & (out == 1)).sum())
            cleared += int((out == 1).sum())
            total += S
            for j in np.flatnonzero(out == 1):  # alone, in full: keeps every limit for sure
                flag, _ = held.held_candidate(rows[0], rows[1], rows[2], i, *args, True,
                                              float(disc.e[i]), DT,
                                              robust.MIN_SPEED_FOR_HEADING, int(j), 1,
                                              none)  # fmt: skip
                assert flag == 0, (seed, i, j)
    assert cleared > 0.5 * total, (cleared, total)
    assert by_root > 0  # the root's bound clears starts the simple bound cannot


@pytest.mark.parametrize("seed", range(8))
def test_a_start_the_passes_clear_passes_the_full_test(seed):
    """_clear and _clear_acc test the held path multiplied out, with wider margins: on
    random starts around the reference and limits drawn so that every bound (the speed
    band, the held path's minimum speed, its acceleration at the start and at its
    maximum, its heading rate) is sometimes just kept and sometimes just broken, a
    start they clear is one held_candidate alone keeps (flag 0), and both answers
    occur for each pass."""
    rng = np.random.default_rng(40 + seed)
    S, trials = 32, 300
    b_hi, b_lo = 1.2 * DT, -1.3 * DT
    cleared = [0, 0]
    kept = 0
    for _ in range(trials):
        vc = complex(*rng.normal(0, 20, 2))
        scale = rng.choice([0.5, 3.0, 15.0])
        q = vc + scale * (rng.normal(0, 1, S) + 1j * rng.normal(0, 1, S))
        qr, qi = np.ascontiguousarray(q.real), np.ascontiguousarray(q.imag)
        qa = np.abs(q)
        tv = float(rng.choice([0.5, 1.5, 6.0]))
        e = float(np.exp(-DT / tv))
        # the bounds near what these starts show: each test binds for some of them
        a_typ = float(np.median(np.abs(q - vc))) / tv
        v_min = float(rng.uniform(0.0, 1.0) * np.median(qa))
        v_max = float(max(abs(vc), qa.max()) * rng.uniform(0.9, 1.5))
        a_min = -float(a_typ * rng.uniform(0.3, 3.0))
        a_max = float(a_typ * rng.uniform(0.3, 3.0))
        w_min = -float(rng.uniform(0.05, 3.0))
        w_max = float(rng.uniform(0.05, 3.0))
        args = (vc.real, vc.imag, tv, v_min, v_max, a_min, a_max, w_min, w_max,
                holdsafe.HELD_TOL)  # fmt: skip
        out = np.empty(S, dtype=np.uint8)
        held._clear(qr, qi, qa, *args, e, DT, robust.MIN_SPEED_FOR_HEADING, True, np.cos(b_hi),
                    np.sin(b_hi), np.cos(b_lo), np.sin(b_lo), out)  # fmt: skip
        first = out.copy()
        held._clear_acc(qr, qi, qa, *args[:3], a_min, a_max, holdsafe.HELD_TOL, out,
                        _acc_work(S))  # fmt: skip
        assert np.all((out == first) | ((first == 2) & (out == 1)))
        rows = [x[None] for x in (qr, qi, qa)]
        none = np.zeros(S, dtype=np.uint8)
        for j in range(S):
            flag, _ = held.held_candidate(*rows, 0, *args, True, e, DT,
                                          robust.MIN_SPEED_FOR_HEADING, j, 1, none)  # fmt: skip
            kept += flag == 0
            if out[j] == 1:
                assert flag == 0, (seed, j)
                cleared[int(first[j] == 2)] += 1
    assert 0 < cleared[0] < kept and cleared[1] > 0, (cleared, kept)


@pytest.mark.parametrize("seed", range(12))
def test_the_first_step_scan_is_never_wrong_when_it_decides(seed):
    """step_scan (the back-off bisection's question with hold 1): its sure answers agree
    with _Transitions.excess (every excess ≤ 0), on service-like, random and hostile
    fleets and limits, at points along each vehicle's segment."""
    rng = np.random.default_rng(900 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    n = 150
    starts, w_des, disc, _ = fleet_case(rng, n, lim, 20, 5, hostile=seed % 3 == 1)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    w = vk + rng.uniform(0, 1, n) * (w_des - vk)
    vc = (w - disc.e * vk) / (1.0 - disc.e)
    tr = _Transitions(sv, disc.e, lim, DT, 1, None)
    over, under, h_over, h_under = tr.excess(None, vc)
    want = (over <= 0) & (under <= 0) & (h_over <= 0) & (h_under <= 0)
    q = [np.ascontiguousarray(x.T) for x in (sv.real, sv.imag, np.abs(sv))]
    flags = np.empty(n, dtype=np.uint8)
    jit.step_scan(q[0], q[1], q[2], np.arange(n), vc.real.copy(), vc.imag.copy(),
                  disc.e.astype(float), lim.v_min, lim.v_max, lim.a_min, lim.a_max,
                  lim.omega_min, lim.omega_max, holdsafe.HELD_TOL, DT,
                  robust.MIN_SPEED_FOR_HEADING, flags)  # fmt: skip
    assert set(np.unique(flags)) <= {0, 1, 2}
    assert np.all(want[flags == 0]) and not np.any(want[flags == 1])
    assert (flags == 2).sum() <= 0.1 * n
    assert 0 < want.sum() < n  # both answers occur


def test_the_hold_safe_cases_reach_the_compiled_back_off(monkeypatch):
    """tests/test_hold_safe_equivalence.py's random and hostile cases take the back-off
    bisection with hold 1 and numba (step_scan), so their equality to the plain search
    covers it."""
    seen = []
    real = robust._back_off

    def spy(sv, vk, w_on, e, lim, dt, hold, jit_=None):
        if jit_ is not None and hold == 1:
            seen.append(sv.shape[1])
        return real(sv, vk, w_on, e, lim, dt, hold, jit_)

    monkeypatch.setattr(robust, "_back_off", spy)
    kernels = robust.select("numba")
    for seed in range(16):  # test_random_and_hostile_cases_give_the_same_hold_safe_result
        rng = np.random.default_rng(2000 + seed)
        lim = PAPER if seed % 3 == 0 else random_limits(rng)
        slack = int(rng.choice([1, 2, 5, 20]))
        extra = int(rng.choice([0, 1, 5]))
        starts, w_des, disc, _ = fleet_case(rng, 30, lim, slack, extra, hostile=seed % 2 == 1)
        robust.robust_horizontal_held(starts, w_des, lim, disc, DT, kernels)
    assert sum(seen) > 0


def test_the_callers_work_array_does_not_change_results():
    """project_robust with a ``work`` dict kept between calls (as the controller keeps
    it) returns what it returns without, for fleets of different sizes in turn and both
    projections; the starts are written into the kept array."""
    kernels = robust.select("numba")
    work: dict = {}
    for seed, n, hold_safe in ((1, 24, True), (2, 40, False), (3, 24, True)):
        rng = np.random.default_rng(seed)
        starts, _, disc, _ = fleet_case(rng, n, PAPER, 20, 5)
        state = starts[0]
        prev = rng.normal(0, 1, (20, n, 3)) + state[None, :, 3:6]
        u = rng.normal(0, 30, (n, 3))
        args = (state, u, prev, PAPER, disc, 0.3, 0.3, DT)
        kw = {"slack": 20, "climb_rate": True, "extra_starts": starts[41:], "kernels": kernels,
              "hold_safe": hold_safe}  # fmt: skip
        want = robust.project_robust(*args, **kw)
        got = robust.project_robust(*args, **kw, work=work)
        for a, b in zip(want, got, strict=True):
            assert np.array_equal(a, b)
        assert work["starts"].shape == (46, n, 6)
        assert np.array_equal(
            work["starts"], robust.timing_starts(state, prev, disc, 20, starts[41:])
        )
