"""The hold-safe search's segment certificate (gcs.core.kernels.held, issue 12): a run of
a round's in-band points is feasible at once where every start keeps every limit over a
disc holding the run (``_segment_pass`` on ``_run_disc``'s disc), without a test of each
point. It must clear nothing the plain search's exact evaluation (numpy: the first step
and held forever) would not: wherever it clears, every point of the run and of the
capsule around it (the segment between the run's ends widened by how far its points lie
off it) is feasible; and it must clear (on switch-like ticks the search with it tests
fewer starts, with the same stops, statuses and hints as without).

The cases put each of the certificate's bounds near its limit (the held path's
acceleration and heading rate, a(0) braking, the speed maximum at v_max, the path's
distance from 0 near v_min, starts just above v_max whose first step must return), with
runs from 1e-6 to 20 m/s long whose inner points lie off the segment by up to half its
length: removing any one of the terms by which a bound moves over the disc (each R and
C term, the off-segment distance, the half length), or any one of its tests, makes
``test_every_point_of_a_cleared_run_is_feasible`` fail (checked once by hand for each,
docs/benchmarks.md, session 17)."""

import dataclasses
import math

import numpy as np
import pytest
from test_held_prune import _ascending, _captured_calls
from test_hold_safe_equivalence import DT
from test_robust_equivalence import PAPER, random_limits

from gcs.core import holdsafe, robust
from gcs.core.scenario import Limits

pytest.importorskip("numba")
from gcs.core.kernels import held

MODES = ("random", "along", "across", "band", "near zero", "above v_max")


def _exact_feasible(q, vcs, tv, et, lim):
    """The plain search's exact evaluation (numpy, :func:`gcs.core.robust._exact_bad`) of
    the references ``vcs`` (P,) from the starts ``q`` (S,) of one vehicle: feasible (P,)."""
    sv = np.ascontiguousarray(q[:, None])
    e = np.array([et])
    tr = robust._Transitions(sv, e, lim, DT, 1)
    ii = np.zeros(vcs.size, dtype=np.int64)
    with np.errstate(all="ignore"):
        bad = robust._exact_bad(tr, sv, ii, vcs, np.array([tv]), e, lim, DT)
    return ~bad


def _starts(rng, lim, speed):
    """A vehicle's starts as after a switch: the current velocity and three arms of eight
    points along lines up to ~12 m/s long (scaled), a little spread across them."""
    q0 = speed * np.exp(1j * rng.uniform(-math.pi, math.pi))
    scale = float(rng.choice([0.01, 0.3, 1.0]))
    arms = [[q0]]
    for _ in range(3):
        u = np.exp(1j * rng.uniform(-math.pi, math.pi))
        t = np.linspace(0.1, 1.0, 8) * scale * rng.uniform(0.5, 12.0)
        arms.append(q0 + t * u + scale * rng.normal(0, 0.05, 8) * 1j * u)
    q = np.concatenate(arms)
    return q0, q[np.abs(q) > 0]


def _case(rng, lim, tv, et, mode):
    """(starts, the run's points (P,) complex) for one mode."""
    v_min, v_max = float(lim.v_min), float(lim.v_max)
    wl = max(min(lim.omega_max, -lim.omega_min), 1e-3)
    speed = rng.uniform(max(v_min, 1.0) + 1.0, min(v_max, 200.0))
    if mode == "above v_max":
        speed = v_max * (1.0 + rng.uniform(1e-4, 3e-3))
    elif mode == "band":
        speed = rng.uniform(0.8, 0.999) * v_max
    elif mode == "near zero":
        speed = rng.uniform(max(v_min, 1.0) * 1.2, max(v_min, 1.0) * 4.0 + 10.0)
    c, q = _starts(rng, lim, speed)
    u = c / abs(c)
    step = abs(lim.a_max) * DT / (1.0 - et)
    if mode == "random":
        mid = c + rng.uniform(0.0, 1.3) * step * np.exp(1j * rng.uniform(-math.pi, math.pi)) * u
    elif mode == "along":  # a(0) or the acceleration maximum near its limit
        sign = float(rng.choice([1.0, -1.0]))
        mid = c + sign * rng.uniform(0.8, 1.1) * step * np.exp(1j * rng.normal(0.0, 0.3)) * u
    elif mode == "across":  # the heading rate |c|·r/(τ|c|²) near its limit
        r = rng.uniform(0.7, 1.1) * wl * tv * abs(c)
        mid = c + r * np.exp(1j * (math.pi / 2 * rng.choice([-1.0, 1.0]) + rng.normal(0, 0.2))) * u
    elif mode == "band":  # the speed maximum at v_max
        mid = u * np.exp(1j * rng.normal(0.0, 0.02)) * v_max * (1.0 + rng.normal(0.0, 2e-3))
    elif mode == "near zero":  # back past 0: the path's distance from 0 near v_min
        k, side = rng.uniform(0.2, 1.5), float(rng.choice([-1.0, 1.0]))
        mid = -k * c + 1j * side * u * rng.uniform(0.6, 1.6) * max(v_min, 1.0) * (1.0 + k)
    else:  # above v_max, slowing down along c, slower than the first step must
        mid = c * rng.uniform(0.97, 0.9999) * np.exp(1j * rng.normal(0.0, 1e-3))
    ell = float(rng.choice([1e-6, 0.01, 0.3, 3.0, 20.0])) * rng.uniform(0.2, 1.0)
    w = np.exp(1j * rng.uniform(-math.pi, math.pi))
    P = int(rng.integers(3, 8))
    t = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(size=P - 2)]))
    off = float(rng.choice([0.0, 1e-9, 0.05, 0.5, 4.0])) * ell
    noise = np.concatenate([[0.0], rng.uniform(-1.0, 1.0, P - 2) * off, [0.0]])
    pts = mid + (t - 0.5) * ell * w + noise * 1j * w
    return q, pts


def _certify(q, pts, tv, et, lim):
    """(cleared, the run's disc) for the run ``pts`` from the starts ``q``."""
    vr = np.ascontiguousarray(pts.real)[:, None]
    vi = np.ascontiguousarray(pts.imag)[:, None]
    mr, mi, R, Vx = held._run_disc(vr, vi, 0, 0, pts.size - 1)
    n = held._segment_pass(
        np.ascontiguousarray(q.real), np.ascontiguousarray(q.imag), np.abs(q), mr, mi, R, Vx,
        tv, et, lim.v_min, lim.v_max, lim.a_min, lim.a_max, lim.omega_min, lim.omega_max,
        holdsafe.HELD_TOL, DT,
    )  # fmt: skip
    return n == q.size, R


def _capsule(rng, pts, R):
    """The run's points and 24 more in the capsule around the segment between its ends,
    of radius how far the run's points lie off it (R less half the segment's length),
    among them its four extreme points."""
    a, b = pts[0], pts[-1]
    ell = abs(b - a)
    w = (b - a) / ell if ell > 0 else 1.0
    off = max(R - 0.5 * ell * (1.0 + 1e-12), 0.0)
    t = np.concatenate([[0.0, 0.0, 1.0, 1.0], rng.uniform(size=20)])
    side = np.concatenate([[-1.0, 1.0, -1.0, 1.0], rng.uniform(-1.0, 1.0, 20)])
    return np.concatenate([pts, a + t * (b - a) + side * off * 1j * w])


@pytest.mark.parametrize("seed", range(6))
def test_every_point_of_a_cleared_run_is_feasible(seed):
    """Runs of 3-7 points near every limit (the modes of :func:`_case`): wherever the
    certificate clears every start, every point of the run and of its capsule is feasible
    by the plain search's exact evaluation. Every mode is cleared and refused often."""
    rng = np.random.default_rng(9700 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    yes = dict.fromkeys(MODES, 0)
    no = dict.fromkeys(MODES, 0)
    for k in range(1800):
        mode = MODES[k % len(MODES)]
        tv = float(rng.choice([0.5, 3.0, 10.0]))
        et = math.exp(-DT / tv)
        q, pts = _case(rng, lim, tv, et, mode)
        cleared, R = _certify(q, pts, tv, et, lim)
        if not cleared:
            no[mode] += 1
            continue
        yes[mode] += 1
        feasible = _exact_feasible(q, _capsule(rng, pts, R), tv, et, lim)
        assert feasible.all(), (mode, np.flatnonzero(~feasible))
    for mode in MODES:
        if mode != "above v_max":  # never cleared (the first step must return)
            assert yes[mode] >= 8, (mode, yes, no)
        assert no[mode] >= 8, (mode, yes, no)


def test_the_certificate_refuses_what_it_cannot_know():
    """No clearance for a NaN start or reference, an infinite disc, a start above v_max,
    a disc holding a start's way through 0, or limits without room (a_max ≤ 0)."""
    lim = PAPER
    tv, et = 10.0, math.exp(-DT / 10.0)
    q = np.array([50.0 + 10.0j, 51.0 + 10.0j])
    pts = q[0] + 3.0 + np.array([0.0, 0.5, 1.0])
    assert _certify(q, pts, tv, et, lim)[0]
    assert not _certify(np.array([complex(math.nan, 0.0), q[1]]), pts, tv, et, lim)[0]
    assert not _certify(q, np.array([pts[0], complex(math.nan, 0.0), pts[2]]), tv, et, lim)[0]
    assert not _certify(q, np.array([pts[0], pts[1], complex(math.inf, 0.0)]), tv, et, lim)[0]
    above = np.array([601.0 + 0.0j, 600.5 + 0.0j])
    assert not _certify(above, 599.0 + np.array([0.0, 0.1, 0.2]), tv, et, lim)[0]
    assert not _certify(q, -q[0] + np.array([0.0, 0.5, 1.0]), tv, et, lim)[0]
    assert not _certify(q, pts, tv, et, dataclasses.replace(PAPER, a_max=0.0))[0]


def _pruned(calls, stats_len):
    """Run each captured call through held_search_pruned again: (stats, stops, statuses,
    hints) summed and listed."""
    stats = np.zeros(stats_len, dtype=np.int64)
    out = []
    for before, _, _, _ in calls:
        n = before[0].shape[0]
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
        held.held_search_pruned(*a, np.full(n, -1, np.int64), np.empty(n), stats)
        out.append((a[21][a[18]], a[22][a[18]], a[20]))
    return stats, out


def test_the_certificate_clears_runs_on_switch_ticks(monkeypatch):
    """On switch-like ticks (every search kernel call of robust_horizontal_held captured,
    its top-down rounds turned lowest first) the certificate clears whole runs of points:
    the search with it gives the stops, statuses and hints of held_search, and clears
    points (stats[4]) that the search would otherwise have tested start by start."""
    cleared = 0
    for seed in (1, 2, 5):
        calls = _ascending(_captured_calls(seed, monkeypatch))
        stats, out = _pruned(calls, 5)
        for (before, stop, status, hint), got in zip(calls, out, strict=True):
            a = [x.copy() if isinstance(x, np.ndarray) else x for x in before[:23]]
            held.held_search(*a)
            assert np.array_equal(a[21][a[18]], got[0]) and np.array_equal(got[0], stop[a[18]])
            assert np.array_equal(a[22][a[18]], got[1]) and np.array_equal(got[1], status[a[18]])
            assert np.array_equal(a[20], got[2]) and np.array_equal(got[2], hint)
        cleared += stats[4]
        assert stats[3] <= stats[2]
    assert cleared > 10  # 21 here since session 18 (its rounds run highest first)


def _assert_run_feasible(run, q, tv, et, lim, what) -> None:
    """Every one of 33 points along a cleared run (its first to its last) passes the exact
    evaluation."""
    line = run[0] + np.linspace(0.0, 1.0, 33) * (run[-1] - run[0])
    feasible = _exact_feasible(q, line, tv, et, lim)
    assert feasible.all(), (what, np.flatnonzero(~feasible))


def _edge_run(q, mid, w, tv, et, lim):
    """The longest run (3 points along w about ``mid``, up to 40 m/s) the certificate
    clears, by bisection on its length (None where even a 1e-9 m/s run is refused)."""

    def run(ell):
        return mid + np.array([-0.5, 0.0, 0.5]) * ell * w

    if not _certify(q, run(1e-9), tv, et, lim)[0]:
        return None
    lo, hi = 1e-9, 40.0
    if _certify(q, run(hi), tv, et, lim)[0]:
        return run(hi)
    for _ in range(40):
        mid_ell = math.sqrt(lo * hi)
        lo, hi = (mid_ell, hi) if _certify(q, run(mid_ell), tv, et, lim)[0] else (lo, mid_ell)
    return run(lo)


@pytest.mark.parametrize("seed", range(4))
def test_the_longest_cleared_run_is_feasible(seed):
    """At the certificate's own edge (the longest run along a random direction that it
    clears, where the bound that stops it is at its limit), every point of the run is
    feasible by the exact evaluation: a bound that gives less than its terms say moves the
    edge past where the limits hold."""
    rng = np.random.default_rng(9800 + seed)
    lim = PAPER if seed % 2 == 0 else random_limits(rng)
    edges = 0
    for k in range(900):
        mode = MODES[k % (len(MODES) - 1)]  # a start above v_max is never cleared
        tv = float(rng.choice([0.5, 3.0, 10.0]))
        et = math.exp(-DT / tv)
        q, pts = _case(rng, lim, tv, et, mode)
        got = _edge_run(
            q, pts[len(pts) // 2], np.exp(1j * rng.uniform(-math.pi, math.pi)), tv, et, lim
        )
        if got is None:
            continue
        edges += 1
        _assert_run_feasible(got, q, tv, et, lim, mode)
    assert edges > 150


def _isolated(bound, rng):
    """Limits under which only ``bound`` can stop the certificate (the others far away)."""
    big = 1e4
    if bound == "acceleration":
        a = rng.uniform(1.0, 60.0)
        return Limits(0.0, big, -big, a, -90.0, 90.0, -30, 30, -5, 5)
    if bound == "a(0)":
        a = rng.uniform(1.0, 60.0)
        return Limits(0.0, big, -a, big, -90.0, 90.0, -30, 30, -5, 5)
    if bound == "heading rate":
        w = rng.uniform(0.05, 3.0)
        return Limits(0.0, big, -big, big, -w, w, -30, 30, -5, 5)
    v_min = rng.uniform(0.5, 30.0)  # the speed minimum
    return Limits(v_min, big, -big, big, -90.0, 90.0, -30, 30, -5, 5)


@pytest.mark.parametrize("bound", ["acceleration", "a(0)", "heading rate", "speed minimum"])
def test_each_bound_alone_holds_at_the_edge(bound):
    """Each of the held path's bounds alone (the other limits too far to bind): at the
    longest run along a random direction that the certificate clears, every point of the
    run is feasible. References from any direction and distance of a start (paths that
    turn, brake, pass near 0), a start or a small cluster of them."""
    rng = np.random.default_rng(9900 + len(bound))
    edges = 0
    for _ in range(700):
        lim = _isolated(bound, rng)
        tv = float(rng.choice([0.5, 3.0, 10.0]))
        et = math.exp(-DT / tv)
        speed = rng.uniform(lim.v_min + 1.0, lim.v_min + 200.0)
        q0 = speed * np.exp(1j * rng.uniform(-math.pi, math.pi))
        q = q0 + float(rng.choice([0.0, 0.01, 1.0])) * rng.normal(0, 1, 6) * np.exp(
            2j * math.pi * rng.uniform(size=6)
        )
        mid = q0 + speed * rng.uniform(0.05, 4.0) * np.exp(1j * rng.uniform(-math.pi, math.pi))
        if bound == "acceleration" and rng.uniform() < 0.7:  # the limit just above mid's
            top = float(holdsafe.held_extremes(q, mid, tv)["acc_max"].max())
            if top > 0.0:
                lim = dataclasses.replace(lim, a_max=top * rng.uniform(1.001, 1.3))
        got = _edge_run(q, mid, np.exp(1j * rng.uniform(-math.pi, math.pi)), tv, et, lim)
        if got is None:
            continue
        edges += 1
        _assert_run_feasible(got, q, tv, et, lim, bound)
    assert edges > 100
