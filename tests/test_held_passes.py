"""The hold-safe search's acceleration pass in passes over the starts (session 14,
gcs.core.kernels.held._clear_acc: one pass for each start's numbers before the root, one
per Newton step, one for the bound) computes what the one loop over the starts it
replaced computed, to the bit: kept here as the oracle (``_clear_acc_one_loop``, the
code before the change) for the pass alone, and inside a copy of the whole compiled
search (``_oracle_search``, held_search with the oracle pass) on random fleets and on
adversarial ones: ties (every start the same), no start feasible, everything feasible,
a single candidate, a single start, starts on the reference (|d| = 0), starts in line
with it (h = 0), non-finite starts."""

import dataclasses
import math
import types

import numpy as np
import pytest
from test_hold_safe_equivalence import DT
from test_robust_equivalence import PAPER, fleet_case, random_limits

from gcs.core import holdsafe, robust

numba = pytest.importorskip("numba")
from gcs.core.kernels import held  # noqa: E402

pytestmark = pytest.mark.timeout(300)

ROOT_STEPS = held.ROOT_STEPS


@numba.njit(error_model="numpy")
def _clear_acc_one_loop(q_re, q_im, q_abs, vr, vi, tv, a_min, a_max, tol, out):
    """_clear_acc before session 14: every start's work in one loop (the oracle)."""
    S = q_re.shape[0]
    ma0 = 2.0 * tol
    a_scale = tv * (abs(a_max) + abs(a_min))
    n = 0
    for j in range(S):
        qr = q_re[j]
        qi = q_im[j]
        aq = q_abs[j]
        dr = vr - qr
        di = vi - qi
        D = math.sqrt(dr * dr + di * di)
        inv = 1.0 / (D if D > 0.0 else 1.0)
        qd = qr * dr + qi * di
        c = qd * inv
        K = c + D
        ma = ma0 * (aq + D + 1.0 + a_scale)
        a_hi = tv * a_max - ma
        a_lo = tv * a_min + ma
        aqs = aq if aq > 0 else 1.0
        hh = abs((dr * qi - di * qr) * inv)
        kap = K / (hh if hh > 0.0 else 1.0)
        y = min(0.5 * kap, math.sqrt(abs(kap)))
        for _ in range(ROOT_STEPS):
            y2 = y * y
            y = y - (y2 * y + 2.0 * y - kap) / (3.0 * y2 + 2.0)
        y = y * (1.0 + 1e-9)
        y2 = y * y
        res = y2 * y + 2.0 * y - kap
        above = (hh > 0.0) & (K > 0.0) & (res > 1e-12 * (abs(y2 * y) + 2.0 * abs(y) + abs(kap)))
        top = hh * y2 * math.sqrt(y2 + 1.0) * (1.0 + 1e-12)
        top = top if top > 0.0 else 0.0
        acc = above & (D > 0.0) & (top < a_hi)
        acc &= (max(qd, 0.0) < a_hi * aqs) & (min(qd, 0.0) > a_lo * aqs)
        yes = acc & (out[j] == 2)
        out[j] = np.uint8(1) if yes else out[j]
        n += np.int64(yes)
    return n


@numba.njit(error_model="numpy")
def _oracle_pass(q_re, q_im, q_abs, vr, vi, tv, a_min, a_max, tol, out, work):
    return _clear_acc_one_loop(q_re, q_im, q_abs, vr, vi, tv, a_min, a_max, tol, out)


# the compiled search itself, with the one-loop pass in place of the passes
_oracle_search = numba.njit(
    types.FunctionType(
        held.held_search.py_func.__code__,
        {**held.held_search.py_func.__globals__, "_clear_acc": _oracle_pass},
        "held_search_oracle",
    )
)


def _both_passes(q, vc, tv, a_min, a_max, out0):
    """(n, out) of the passes and of the oracle from the same out0."""
    qr, qi = np.ascontiguousarray(q.real), np.ascontiguousarray(q.imag)
    qa = np.abs(q)
    args = (qr, qi, qa, vc.real, vc.imag, tv, a_min, a_max, holdsafe.HELD_TOL)
    got, want = out0.copy(), out0.copy()
    work = np.full((held.ACC_WORK_ROWS, q.size), np.nan)
    n = held._clear_acc(*args, got, work)
    m = _clear_acc_one_loop(*args, want)
    return (n, got), (m, want)


def _adversarial_starts(rng, vc, S):
    """Start sets built to hit the pass's edges, with a label."""
    ring = vc + 3.0 * np.exp(1j * rng.uniform(0, 2 * np.pi, S))
    line = vc * rng.uniform(-2.0, 3.0, S)  # in line with v_c and 0: h = 0
    odd = ring.copy()
    odd[::3] = vc  # |d| = 0
    odd[1::5] = 0.0  # |q| = 0
    odd[2::7] = np.nan
    odd[3::7] = np.inf
    return [
        ("ties", np.full(S, ring[0])),
        ("line", line),
        ("edges", odd),
        ("one start", ring[:1]),
        ("random", vc + rng.normal(0, 5, S) + 1j * rng.normal(0, 5, S)),
    ]


@pytest.mark.parametrize("seed", range(6))
def test_the_acceleration_passes_are_the_one_loop_to_the_bit(seed):
    """Every out and count of the passes is the oracle's, for start sets with ties, |d|
    = 0, h = 0, non-finite starts and a single start, under limits that clear nothing,
    everything, or some; and each answer (cleared, not) occurs."""
    rng = np.random.default_rng(1400 + seed)
    S = int(rng.choice([5, 26, 33]))
    cleared = left = 0
    for _ in range(40):
        vc = complex(*rng.normal(0, 15, 2))
        tv = float(rng.choice([0.5, 1.5, 6.0]))
        for label, q in _adversarial_starts(rng, vc, S):
            a_typ = float(np.nanmedian(np.abs(q[np.isfinite(q)] - vc)) + 1.0) / tv
            near = (a_typ * rng.uniform(0.3, 3), -a_typ * rng.uniform(0.3, 3))
            for a_max, a_min in ((1e-6, -1e-6), (1e6, -1e6), near):
                out0 = rng.choice(np.array([0, 1, 2], dtype=np.uint8), q.size, p=[0.2, 0.1, 0.7])
                (n, got), (m, want) = _both_passes(q, vc, tv, a_min, a_max, out0)
                assert n == m, label
                assert got.tobytes() == want.tobytes(), label
                cleared += int(((out0 == 2) & (got == 1)).sum())
                left += int((got == 2).sum())
    assert cleared > 0 and left > 0, (cleared, left)


def _search_inputs(sv, vc, tau, e, lim):
    n = sv.shape[1]
    avc = np.abs(vc)
    g = 1.0 - e
    band_bad = (g * (avc - lim.v_max) > 0) | (g * (lim.v_min - avc) > 0)
    q = [np.ascontiguousarray(x.T) for x in (sv.real, sv.imag, np.abs(sv))]
    return (q[0], q[1], q[2], np.arange(n), np.ascontiguousarray(vc.real),
            np.ascontiguousarray(vc.imag), band_bad, tau.astype(float), e.astype(float),
            float(lim.v_min), float(lim.v_max), float(lim.a_min), float(lim.a_max),
            float(lim.omega_min), float(lim.omega_max), holdsafe.HELD_TOL, DT,
            robust.MIN_SPEED_FOR_HEADING)  # fmt: skip


def _run(fn, fixed, n, begin, hint):
    stop = np.full(n, -1, dtype=np.int64)
    status = np.full(n, 9, dtype=np.uint8)
    hint = hint.copy()
    fn(*fixed, np.arange(n), begin.copy(), hint, stop, status)
    return stop, status, hint


def _fleet(seed, K):
    rng = np.random.default_rng(1500 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    n = 60
    starts, w_des, disc, _ = fleet_case(rng, n, lim, 20, 5, hostile=seed % 3 == 1)
    sv = starts[..., 3:5] @ np.array([1.0, 1.0j])
    vk = sv[0]
    frac = np.sort(rng.uniform(0, 1, (K, n)), axis=0)
    vc = (vk + frac * (w_des - vk) - disc.e * vk) / (1.0 - disc.e)
    return rng, sv, vc, disc.tau_v, disc.e, lim


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("case", ["fleet", "one candidate", "ties", "none feasible", "all"])
def test_the_search_with_the_passes_is_the_search_with_the_one_loop(seed, case):
    """held_search returns what the same search with the one-loop pass returns (stop,
    status and the hints it leaves), from zero and random hints and begins, on fleets,
    a single candidate each, every start the same (ties), limits nothing keeps and
    limits everything keeps. (The search's answers do not depend on which starts a pass
    clears, only on its clearing none that breaks: this catches a pass that would.)"""
    K = 1 if case == "one candidate" else 7
    rng, sv, vc, tau, e, lim = _fleet(seed, K)
    if case == "ties":
        sv = np.repeat(sv[:1], sv.shape[0], axis=0)
    elif case == "none feasible":
        lim = dataclasses.replace(lim, a_max=1e-9, a_min=-1e-9)
    elif case == "all":
        lim = dataclasses.replace(
            lim, a_max=1e6, a_min=-1e6, omega_max=1e3, omega_min=-1e3, v_max=1e6, v_min=0.0
        )
    fixed = _search_inputs(sv, vc, tau, e, lim)
    n = sv.shape[1]
    statuses = set()
    for begin, hint in (
        (np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)),
        (rng.integers(0, K, n), rng.integers(0, sv.shape[0], n)),
    ):
        got = _run(held.held_search, fixed, n, begin.astype(np.int64), hint.astype(np.int64))
        want = _run(_oracle_search, fixed, n, begin.astype(np.int64), hint.astype(np.int64))
        for a, b in zip(got, want, strict=True):
            assert a.tobytes() == b.tobytes(), case
        statuses |= set(np.unique(got[1]).tolist())
    if case == "none feasible":
        assert statuses <= {1, 2} and 1 in statuses
    if case == "all":
        assert 0 in statuses
