"""The replays with their history lookups compiled (gcs.core.kernels.replay.replays_direct
and lag_direct; issue 12) give the bits of the general path they shortcut: the numpy
lookups (groups of sample times and lags, np.searchsorted, the window of history rows,
the follow masks) followed by replay_rows / lag_scores, and so the numpy backend's.

On test_replay_fused's hostile inputs (vehicles without samples, NaN tracks, off-grid,
stale and future sample times, gaps and NaNs in the history, FollowLogs with failsafes and
re-engagements, HOLDs with and without a turn, a lag per vehicle, mixed airframes), and
on histories the kernels must refuse (times not sorted, a NaN time), where the general
path answers."""

from __future__ import annotations

import numpy as np
import pytest
from test_replay_fused import KERNELS, case, same

from gcs.core import predict as fused
from gcs.core.predict import LagEstimator
from gcs.mission.synthetic import synthetic
from gcs.service.tick import OTHER_LAGS

pytestmark = pytest.mark.skipif(KERNELS[1] == "numpy", reason="numba does not import")

DT = 0.02


class _Count:
    """Wraps a kernel, counting its return values."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.seen: dict = {}

    def __call__(self, *a):
        got = self.fn(*a)
        self.seen[got] = self.seen.get(got, 0) + 1
        return got


def _general(monkeypatch):
    """Take the direct kernels out (the general path: numpy lookups, then the kernels)."""
    monkeypatch.setattr(fused, "_direct", lambda *a, **k: None)


def _lags_and_targets(rng, n, t_now):
    est = rng.integers(0, 21, n)
    if rng.random() < 0.3:
        est[:] = est[0]
    t_cmd = t_now + int(rng.integers(0, 4)) * DT
    targets = [t_cmd] + [t_now + L * DT for L in OTHER_LAGS]
    lags = [est] + [np.full(n, L, dtype=np.intp) for L in OTHER_LAGS]
    if rng.random() < 0.2:
        lags[1] = None
    return targets, lags


def _shuffle_times(rng, h) -> None:
    """Make the history's times unsorted (two finite ones swapped) or give it a NaN."""
    fin = np.flatnonzero(np.isfinite(h.times))
    if fin.size >= 2 and rng.random() < 0.5:
        a, b = fin[0], fin[-1]
        h.times[a], h.times[b] = h.times[b], h.times[a]
    else:
        h.times[int(rng.integers(h.times.shape[0]))] = np.nan


@pytest.mark.parametrize("n", [1, 7, 40])
@pytest.mark.parametrize("hostile_history", [False, True])
def test_direct_replays_are_the_general_path(monkeypatch, n, hostile_history):
    from gcs.core.kernels import replay

    count = _Count(replay.replays_direct)
    monkeypatch.setattr(replay, "replays_direct", count)
    for seed in range(30):
        rng, t_now, (p, pj), h, state, t_s, fb, follows, hold = case(seed, n)
        if hostile_history:
            _shuffle_times(rng, h)
        targets, lags = _lags_and_targets(rng, n, t_now)
        lag = lags[0] if rng.random() < 0.7 else None
        steps = int(rng.integers(0, 31))
        with np.errstate(invalid="ignore"):
            got = fused.replay_many(pj, state, t_s, targets, h, fb, follows, lags, hold)
            path = fused.predict_path(pj, state, t_s, steps, h, fb, follows, lag, hold)
            with monkeypatch.context() as m:
                _general(m)
                want = fused.replay_many(pj, state, t_s, targets, h, fb, follows, lags, hold)
                want_path = fused.predict_path(pj, state, t_s, steps, h, fb, follows, lag, hold)
            ref = fused.replay_many(p, state, t_s, targets, h, fb, follows, lags, hold)
            ref_path = fused.predict_path(p, state, t_s, steps, h, fb, follows, lag, hold)
        assert same(got, want) and same(got, ref), seed
        assert same(path, want_path) and same(path, ref_path), seed
    if hostile_history:  # refused every time: the general path answered
        assert set(count.seen) == {2}
    else:  # taken, HOLD turns (a second call with them) included
        assert count.seen.get(2, 0) == 0 and count.seen[0] >= 60 and count.seen.get(1, 0) > 0


@pytest.mark.parametrize("n", [1, 7, 40])
@pytest.mark.parametrize("hostile_history", [False, True])
def test_direct_lag_scores_are_the_general_path(monkeypatch, n, hostile_history):
    from gcs.core.kernels import replay

    for seed in range(20):
        rng, t_now, (p, pj), h, _, _, fb, _, _ = case(seed, n)
        if hostile_history:
            _shuffle_times(rng, h)
        for max_lag in (0, 3, 20):
            direct, general, ref = (LagEstimator(n, max_lag) for _ in range(3))
            for k in range(4):
                prev = rng.normal(0, 20, (n, 6))
                prev[rng.random(n) < 0.05] = np.nan
                t_prev = np.full(n, t_now - (3 - k) * DT)
                if rng.random() < 0.5:
                    t_prev = t_prev - rng.integers(0, 4, n) * DT
                    t_prev[rng.random(n) < 0.1] = -np.inf
                    t_prev[rng.random(n) < 0.05] = np.nan
                cur = prev + rng.normal(0, 1, (n, 6))
                mask = rng.random(n) < 0.8
                args = (prev, t_prev, cur, h, fb, mask)
                direct.update(pj, *args)
                with monkeypatch.context() as m:
                    m.setattr(replay, "lag_direct", lambda *a: False)
                    general.update(pj, *args)
                ref.update(p, *args)
                assert same(direct.score, general.score), (seed, max_lag, k)
                assert same(direct.score, ref.score) and same(direct.seen, ref.seen)
                assert same(direct.lag, ref.lag)


def test_direct_lag_scores_refuse_an_unsorted_history():
    rng, t_now, (_, pj), h, _, _, fb, _, _ = case(4, 5)
    h.times[-1] = np.nan
    score = np.zeros((5, 3))
    rows = np.zeros(3, dtype=np.intp)
    x = rng.normal(0, 1, (5, 6))
    sm = pj.map
    assert not pj.jit.lag_direct(
        x, np.full(5, t_now), x, h.times, h.refs, fb, sm.A, sm.B, sm.G, DT, 0.8,
        np.ones(5, dtype=bool), score, rows,
    )  # fmt: skip
    assert np.all(score == 0.0)


@pytest.mark.timeout(300)
def test_a_tick_with_the_direct_replays_is_the_general_one(monkeypatch):
    """A service tick flown 40 steps through failsafes, re-engagements, lost samples and a
    vehicle never heard at 300 vehicles (numba's from the service's threshold): the same
    references, predictions, lags and scores with the direct kernels, without them, and
    with the numpy backend."""
    from test_tick_fastpaths import _fly

    from gcs.core.kernels import replay
    from gcs.service.tick import ControlTick

    n = 300
    synthetic(n, "ring", duration=60.0, dt=DT)
    count = _Count(replay.replays_direct)
    monkeypatch.setattr(replay, "replays_direct", count)
    direct, td = _fly(ControlTick, "numba", n, 40, 7)
    assert count.seen.get(0, 0) >= 80 and count.seen.get(2, 0) == 0
    with monkeypatch.context() as m:
        _general(m)
        m.setattr(replay, "lag_direct", lambda *a: False)
        general, tg = _fly(ControlTick, "numba", n, 40, 7)
    numpy_, tn = _fly(ControlTick, "numpy", n, 40, 7)
    for k, (a, b, c) in enumerate(zip(direct, general, numpy_, strict=True)):
        for x, y, z in zip(a, b, c, strict=True):
            assert same(x, y) and same(x, z), k
    assert same(td.lag.score, tg.lag.score) and same(td.lag.score, tn.lag.score)
