"""The last guard's compiled test (gcs.service.guardjit.guard_quiet, issue 12) changes
nothing: a SetpointGuard that asks it first gives numpy's guard to the bit (references,
the sendable mask, counts per kind, warnings, last references), on ticks where nothing
changes (its shortcut) and on ticks with each kind of change, rows at the bounds' edges
included; and a tick's guarded rows read the tracks as TrackStore.read does."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("numba")

from gcs.core.tracks import TrackStore
from gcs.mission.synthetic import synthetic
from gcs.service import guardjit
from gcs.service.plausibility import SetpointGuard
from gcs.service.tick import ControlTick

DT = 0.02


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == np.float64 and b.dtype == np.float64:
        return a.shape == b.shape and bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))
    return a.dtype == b.dtype and bool(np.array_equal(a, b))


def _tick_inputs(rng, n, b, kind):
    """References inside every bound (``kind`` None), or with rows broken one way."""
    ang = rng.uniform(-np.pi, np.pi, n)
    sp = rng.uniform(b.v_min, b.v_max, n)
    sp[rng.random(n) < 0.1] = b.v_max * (1 + 0.5 * b.tol)  # inside the band's tolerance: kept
    sp[rng.random(n) < 0.1] = b.v_min * (1 - 0.5 * b.tol)
    state = rng.normal(0, 3, (n, 6))
    state[:, 2] += 40.0
    state[rng.random(n) < 0.05, 2] = np.nan  # no altitude: no climb test
    dz_hi = b.zdot_max * b.climb_horizon + b.climb_margin
    refs = np.stack([sp * np.cos(ang), sp * np.sin(ang), state[:, 2] + rng.uniform(-2, 2, n)], 1)
    refs[np.isnan(state[:, 2]), 2] = 40.0
    home_up = np.zeros(n)
    home_up[rng.random(n) < 0.03] = np.nan  # nothing may go out
    i = rng.integers(0, n, 3)
    if kind == "non_finite":
        refs[i, rng.integers(0, 3)] = rng.choice([np.nan, np.inf, -np.inf])
    elif kind == "speed":
        refs[i, :2] *= rng.choice([0.0, 1e-3, 5.0])
    elif kind == "altitude":
        refs[i, 2] = home_up[i] + rng.choice([b.alt_min - 1.0, b.alt_max + 1.0])
    elif kind == "climb":
        refs[i, 2] = state[i, 2] + dz_hi * 1.5
    elif kind == "edge":  # exactly on the climb window's edge: kept
        ok = np.isfinite(state[:, 2])
        refs[ok, 2] = state[ok, 2] + dz_hi
    return refs, state, home_up


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", [None, "edge", "non_finite", "speed", "altitude", "climb"])
def test_the_guard_with_its_compiled_test_is_numpys(kind):
    n = 200
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    fast = SetpointGuard(sc, logging.getLogger("test"))
    fast.jit = guardjit
    ref = SetpointGuard(sc, logging.getLogger("test"))
    calls = []
    quiet = guardjit.guard_quiet

    class Spy:  # the compiled module, its answers recorded
        @staticmethod
        def guard_quiet(*a):
            calls.append(quiet(*a))
            return calls[-1]

    fast.jit = Spy
    for seed in range(25):
        rng = np.random.default_rng(seed)
        refs, state, home_up = _tick_inputs(rng, n, fast.bounds, kind)
        send = rng.random(n) < 0.95
        out, ok = fast.check(refs, state, home_up, send)
        r_out, r_ok = ref.check(refs, state, home_up, send)
        assert same(out, r_out) and same(ok, r_ok), seed
        assert same(fast.counts, ref.counts) and same(fast.unsent, ref.unsent), seed
        assert same(fast.last_ok, ref.last_ok) and fast._told == ref._told, seed
    if kind in (None, "edge"):  # nothing changed: the shortcut every tick
        assert calls == [True] * 25 and ref.counts.sum() == 0
    else:
        assert not any(calls) and ref.counts.sum() > 0


@pytest.mark.timeout(120)
def test_the_ticks_reads_now_are_the_tracks_reads():
    n = 80
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    rng = np.random.default_rng(2)
    tracks = TrackStore(n)
    tick = ControlTick(sc, tracks, [], kernels="numba")
    assert tick.guard.jit is guardjit
    t = 10.0
    for k in range(80):
        rows = np.flatnonzero(rng.random(n) < 0.8)
        rows = rows[rows > 0]  # vehicle 0 never heard: NaN
        tracks.add_many(rows, np.full(rows.size, t), rng.normal(0, 9, (rows.size, 6)))
        if k % 9 == 4:  # a late sample
            tracks.add(int(rng.integers(1, n)), t - 0.05, rng.normal(0, 9, 6))
        t += DT
        for at in (t, t - 0.5 * DT, t - 3 * DT):
            want = tracks.read(np.arange(n), np.full(n, at))[0]
            assert same(tick.read_now(at), want), k
