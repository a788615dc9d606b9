"""The offline simulator's faster metrics give the plain formulas' results, bit for bit.

The references below are the whole-array forms the simulator used before (issue 12): the
rewritten metrics (fewer passes, reductions decided from a block's max and min, a compiled
formation bound) must return exactly their values, not values within a tolerance.
``np.array_equal`` treats 0.0 and −0.0 as equal, the one thing the two may differ in.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gcs.core import kernels as kern
from gcs.core.metrics import (
    ViolationCounter,
    altitude_error,
    formation_error,
    max_hypot,
    velocity_error,
)
from gcs.core.projection import wrap
from gcs.mission import load_mission
from gcs.mission.synthetic import synthetic
from gcs.offline import simulate
from gcs.offline.simulator import metrics_block, phase_formation_index, reference_series

ROOT = Path(__file__).resolve().parents[1]


def _check_ref(counts, worst, name, x, lo, hi, tol=0.01):
    tol_hi = tol * abs(hi) if np.isfinite(hi) else 0.0
    tol_lo = tol * abs(lo) if np.isfinite(lo) else 0.0
    over = x - hi
    under = lo - x
    bad = (over > tol_hi) | (under > tol_lo)
    counts[name] += int(np.count_nonzero(bad))
    rel = 0.0
    if np.isfinite(hi) and hi != 0:
        rel = max(rel, float(np.max(over, initial=-np.inf)) / abs(hi))
    if np.isfinite(lo) and lo != 0:
        rel = max(rel, float(np.max(under, initial=-np.inf)) / abs(lo))
    worst[name] = max(worst[name], rel)


def violations_ref(lim, dt, states):
    """ViolationCounter.update as it was: (counts, worst, total_accel_over)."""
    counts = dict.fromkeys(("speed", "accel", "heading_rate", "climb_rate", "climb_accel"), 0)
    worst = dict.fromkeys(counts, 0.0)
    v = states[:, :, 3:5]
    speed = np.hypot(v[..., 0], v[..., 1])
    _check_ref(counts, worst, "speed", speed[1:], lim.v_min, lim.v_max)
    _check_ref(counts, worst, "climb_rate", states[1:, :, 5], lim.zdot_min, lim.zdot_max)
    _check_ref(counts, worst, "accel", np.diff(speed, axis=0) / dt, lim.a_min, lim.a_max)
    omega = wrap(np.diff(np.arctan2(v[..., 1], v[..., 0]), axis=0)) / dt
    moving = (speed[1:] > 0.1) & (speed[:-1] > 0.1)
    _check_ref(
        counts, worst, "heading_rate", np.where(moving, omega, 0.0), lim.omega_min, lim.omega_max
    )
    zdd = np.diff(states[:, :, 5], axis=0) / dt
    _check_ref(counts, worst, "climb_accel", zdd, lim.zddot_min, lim.zddot_max)
    a_abs = np.sqrt((np.diff(v, axis=0) ** 2).sum(axis=2)) / dt
    a_lim = max(abs(lim.a_min), abs(lim.a_max))
    return counts, worst, int(np.count_nonzero(a_abs > a_lim * (1 + 0.01)))


def formation_bound_ref(pos, offsets):
    d = pos - offsets
    mean = d.mean(axis=1)
    sq = None
    for k in range(3):
        c = d[:, :, k] - mean[:, k, None]
        c *= c
        sq = c if sq is None else np.add(sq, c, out=sq)
    return 2.0 * np.sqrt(sq.max(axis=1))


def velocity_ref(vel, zeta):
    dv = vel - (vel.mean(axis=1, keepdims=True) if zeta is None else zeta.reshape(-1, 1, 3))
    return np.sqrt((dv * dv).sum(axis=2)).max(axis=1)


def _blocks(rng, T, n, scale):
    """The same (T, n, 6) states component-major (the simulator's) and C-ordered."""
    comp = np.empty((6, T, n))
    comp[:3] = rng.normal(0.0, 300.0, (3, T, n))
    # speeds near the band, small steps (few violations) or large ones (many)
    comp[3:5] = 15.0 + np.cumsum(rng.normal(0.0, scale, (2, T, n)), axis=1)
    comp[5] = np.cumsum(rng.normal(0.0, scale, (T, n)), axis=0)
    view = comp.transpose(1, 2, 0)
    return view, np.ascontiguousarray(view)


@pytest.mark.parametrize("scale", [0.001, 0.05, 3.0])
def test_violation_counter_matches_the_whole_array_form(scale):
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    rng = np.random.default_rng(7)
    for block in _blocks(rng, 21, 500, scale):
        states = block.copy() if scale == 3.0 else block
        if scale == 3.0:  # non-finite values and a still vehicle
            states[3, 10, 3] = np.nan
            states[5, 20, 4:6] = np.inf
            states[:, 30, 3:5] = 0.0
        vc = ViolationCounter(sc.limits, sc.dt)
        vc.update(states)
        vc.update(states[:2])
        vc.update(states[:1])  # no transitions
        want = [violations_ref(sc.limits, sc.dt, s) for s in (states, states[:2], states[:1])]
        counts = {k: sum(w[0][k] for w in want) for k in want[0][0]}
        worst = {k: max(0.0, *(w[1][k] for w in want)) for k in want[0][1]}
        assert vc.counts == counts
        assert vc.worst == worst
        assert vc.total_accel_over == sum(w[2] for w in want)
        if scale == 3.0:
            assert sum(counts.values()) > 0 and vc.total_accel_over > 0  # the full path ran
        if scale == 0.001:
            assert sum(counts.values()) == 0  # the shortcut decided


def test_course_difference_wrap_matches_wrap():
    """The in-place wrap of the violation counter: bit for bit np.mod's, over every
    difference two arctan2 values can have, the edges included."""
    from gcs.core.metrics import _wrap_course_diff

    rng = np.random.default_rng(5)
    c = np.arctan2(rng.normal(size=(2, 200_000)), rng.normal(size=(2, 200_000)))
    edges = np.array([np.pi, -np.pi, 0.0, -0.0, np.nextafter(np.pi, 0), np.nan, 1e-300])
    c0 = np.concatenate([c[0], np.repeat(edges, len(edges))])
    c1 = np.concatenate([c[1], np.tile(edges, len(edges))])
    a = c1 - c0
    a = np.concatenate([a, [2 * np.pi, -2 * np.pi, np.pi, -np.pi, np.nextafter(np.pi, 4)]])
    want = wrap(a)
    got = _wrap_course_diff(a.copy())
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(want))


def test_velocity_and_altitude_errors_match_the_whole_array_form():
    rng = np.random.default_rng(3)
    for states in _blocks(rng, 9, 700, 0.5):
        vel = states[:, :, 3:]
        zeta = rng.normal(size=(9, 3))
        for ref in (None, zeta, zeta[0]):
            assert np.array_equal(velocity_error(vel, ref), velocity_ref(vel, ref))
        alt, oz = rng.normal(size=9), rng.normal(size=700)
        want = np.abs(states[:, :, 2] - (alt.reshape(-1, 1) + oz)).max(axis=1)
        assert np.array_equal(altitude_error(states[:, :, 2], alt, oz), want)
        want = np.abs(states[:, :, 2] - (np.asarray(3.0).reshape(-1, 1) + oz)).max(axis=1)
        assert np.array_equal(altitude_error(states[:, :, 2], 3.0, oz), want)


def test_max_hypot_is_the_max_of_hypot():
    """Near-ties (equal up to 1e-16 … 1e-12 relative, along other directions), NaN, ±inf,
    overflowing squares, tiny values and zeros."""
    rng = np.random.default_rng(12)
    for trial in range(300):
        n = int(rng.integers(1, 2000))
        scale = rng.choice([1e-300, 1e-150, 1.0, 600.0, 1e150, 1e200])
        r = rng.uniform(0.0, 1.0, n) * scale
        top = int(np.argmax(r))
        r[rng.integers(0, n, 5)] = r[top] * (1 - rng.choice([0.0, 1e-16, 3e-16, 1e-13, 1e-12], 5))
        ang = rng.uniform(-np.pi, np.pi, n)
        x, y = r * np.cos(ang), r * np.sin(ang)
        if trial % 10 == 1:
            x[rng.integers(0, n)] = rng.choice([np.nan, np.inf, -np.inf])
        if trial % 10 == 2:
            y[:] = 0.0
        got, want = max_hypot(x, y), float(np.hypot(x, y).max())
        assert got == want or (np.isnan(got) and np.isnan(want)), (trial, got, want)
    assert max_hypot(np.zeros((3, 4)), np.zeros((3, 4))) == 0.0
    # pairs whose hypot order is the reverse of their x² + y² order (a few ulp apart)
    r = 50.0 * (1 + rng.integers(-3, 4, 400_000) * 2.0**-52)
    ang = rng.uniform(-np.pi, np.pi, r.size)
    x, y = r * np.cos(ang), r * np.sin(ang)
    h, sq = np.hypot(x, y), x * x + y * y
    flip = np.flatnonzero((h[:-1] > h[1:]) & (sq[:-1] < sq[1:]))
    assert flip.size > 5
    for k in flip:
        assert max_hypot(x[k : k + 2], y[k : k + 2]) == h[k]


def test_compiled_formation_bound_matches_numpy():
    numba = pytest.importorskip("numba")  # noqa: F841
    jit = kern.select("numba").jit
    rng = np.random.default_rng(11)
    for states in _blocks(rng, 13, 1500, 0.5):
        pos = states[:, :, :3]
        for offs in (rng.normal(0, 50, (1500, 3)), rng.normal(0, 50, (13, 1500, 3))):
            want = formation_bound_ref(pos, offs)
            assert np.array_equal(formation_error(pos, offs), want)
            assert np.array_equal(formation_error(pos, offs, jit), want)
    bad = states[:, :, :3].copy()
    bad[4, 77, 1] = np.nan
    got = formation_error(bad, offs, jit)
    assert np.isnan(got[4]) and np.array_equal(got[5:], formation_bound_ref(bad, offs)[5:])


def test_per_step_lookups_match_phase_at_and_the_reference():
    from gcs.core.controller import FormationController

    for name in ("paper-section4", "paper-reconfigure"):
        sc = load_mission(ROOT / "missions" / f"{name}.yaml")
        times = np.arange(round(sc.duration / sc.dt) + 1) * sc.dt
        forms = list(sc.formations)
        want = [forms.index(sc.phase_at(t).formation) for t in times]
        assert phase_formation_index(sc, forms, times).tolist() == want
        ref = FormationController(sc).reference
        zeta, alt = reference_series(ref, times)
        assert np.array_equal(zeta, np.stack([ref.velocity(t) for t in times]))
        assert np.array_equal(alt, np.array([ref.altitude(t) for t in times]))
    assert len(set(want)) > 1  # the reconfiguration changes formation


def test_results_do_not_depend_on_the_metrics_block():
    assert metrics_block(6) == 100 and metrics_block(10_000) == 20 and metrics_block(10**7) == 1
    sc = load_mission(ROOT / "missions" / "paper-reconfigure.yaml")
    sc = replace(sc, duration=min(sc.duration, 40.0))
    a, b = simulate(sc), simulate(sc, block=7)
    for f in ("formation_error", "velocity_error", "altitude_error", "record_states"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    sa, sb = a.summary(), b.summary()
    sa.pop("wall_time_s"), sb.pop("wall_time_s")
    assert sa == sb
    big = synthetic(450, "random", duration=0.5)
    a, b = simulate(big, kernels="numpy", block=3), simulate(big, kernels="numpy")
    assert np.array_equal(a.formation_error, b.formation_error)
    assert a.violations.counts == b.violations.counts
    with pytest.raises(ValueError, match="block must be at least 1"):
        simulate(sc, block=0)


def _pairs_ref(vc, prev, nxt, dt):
    """ViolationCounter.update_pairs as it was written first (np.mod's wrap)."""
    lim = vc.limits
    v0, v1 = prev[:, 3:5], nxt[:, 3:5]
    s0 = np.hypot(v0[:, 0], v0[:, 1])
    s1 = np.hypot(v1[:, 0], v1[:, 1])
    vc._check("speed", s1, lim.v_min, lim.v_max)
    vc._check("climb_rate", nxt[:, 5], lim.zdot_min, lim.zdot_max)
    vc._check("accel", (s1 - s0) / dt, lim.a_min, lim.a_max)
    omega = wrap(np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0])) / dt
    moving = (s0 > vc.min_speed_for_heading) & (s1 > vc.min_speed_for_heading)
    vc._check("heading_rate", np.where(moving, omega, 0.0), lim.omega_min, lim.omega_max)
    vc._check("climb_accel", (nxt[:, 5] - prev[:, 5]) / dt, lim.zddot_min, lim.zddot_max)
    a_abs = np.hypot(*(v1 - v0).T) / dt
    a_lim = max(abs(lim.a_min), abs(lim.a_max))
    vc.total_accel_over += int(np.count_nonzero(a_abs > a_lim * (1 + vc.tol)))


@pytest.mark.parametrize("scale", [0.001, 0.05, 3.0])
def test_violation_pairs_match_the_first_form_bit_for_bit(scale):
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    rng = np.random.default_rng(int(scale * 1000))
    view, _ = _blocks(rng, 2, 3000, scale)
    prev, nxt = np.ascontiguousarray(view[0]), np.ascontiguousarray(view[1])
    dt = rng.choice([sc.dt, 2 * sc.dt, 0.0137], prev.shape[0])
    if scale == 3.0:  # hostile: non-finite values, still vehicles, reversed courses
        prev[::97, 3] = np.nan
        nxt[::89, 4] = np.inf
        prev[::53, 3:5] = 0.0
        nxt[::41, 3:5] = -prev[::41, 3:5]
    got, want = ViolationCounter(sc.limits, sc.dt), ViolationCounter(sc.limits, sc.dt)
    with np.errstate(all="ignore"):
        got.update_pairs(prev, nxt, dt)
        _pairs_ref(want, prev, nxt, dt)
    assert got.counts == want.counts
    assert got.worst == want.worst  # the worst exceedances to the last bit
    assert got.total_accel_over == want.total_accel_over
