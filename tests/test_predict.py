"""Model replay of sent references and the uplink-lag estimator (gcs.core.predict)."""

import numpy as np

from gcs.core.model import discretise, step
from gcs.core.predict import LagEstimator, Predictor, RefsHistory, replay, steady_refs

DT = 0.01
TAUS = (10.0, 0.3, 0.3)


def history_of(n, ticks, rng, t0=0.9, sent=None):
    h = RefsHistory(n)
    for k in range(ticks):
        refs = rng.normal(0, 30, (n, 3))
        h.push(t0 + k * DT, refs)
        if sent is not None:
            sent.append(refs)
    return h


def step_by_step(x0, t0, target, h, i, lag=0):
    d = discretise(*TAUS, DT, 1)
    x, t = x0[None].copy(), t0
    while t < target - 1e-9:
        k = np.searchsorted(h.times, t - lag * DT + 1e-9, side="right") - 1
        x = step(x, h.refs[k, i][None], d)
        t += DT
    return x[0]


def test_replay_equals_stepping_the_plant_under_the_sent_references():
    rng = np.random.default_rng(0)
    n = 4
    p = Predictor(*TAUS, DT, n, max_steps=30)
    h = history_of(n, 80, rng)
    x0 = rng.normal(0, 10, (n, 6))
    t0 = np.array([1.0, 1.02, 0.95, 1.1])
    lag = np.array([0, 1, 2, 0])
    got = replay(p, x0, t0, 1.1, h, np.zeros((n, 3)), np.ones(n, bool), lag)
    for i in range(n):
        np.testing.assert_allclose(
            got[i], step_by_step(x0[i], t0[i], 1.1, h, i, lag[i]), atol=1e-10
        )


def test_vehicles_not_following_keep_their_velocity():
    n = 2
    p = Predictor(*TAUS, DT, n)
    h = history_of(n, 40, np.random.default_rng(1))
    x0 = np.array([[0.0, 0, 100, 50, 0, 2], [0.0, 0, 100, 50, 0, 2]])
    steady = steady_refs(x0, TAUS[1], TAUS[2])
    got = replay(p, x0, np.array([1.0, 1.0]), 1.1, h, steady, np.array([False, True]))
    np.testing.assert_allclose(got[0], [5.0, 0, 100.2, 50, 0, 2], atol=1e-9)
    assert not np.allclose(got[1], got[0])


def test_lag_estimator_recovers_each_vehicles_lag():
    rng = np.random.default_rng(2)
    n, true_lag = 3, np.array([0, 1, 3])
    p = Predictor(*TAUS, DT, n)
    sent: list[np.ndarray] = []
    h = history_of(n, 200, rng, t0=0.0, sent=sent)
    est = LagEstimator(n)
    d = discretise(*TAUS, DT, n)
    x = rng.normal(0, 10, (n, 6))
    for k in range(150, 190):  # within the 128 ticks the history keeps
        t = k * DT
        refs = np.stack([sent[k - true_lag[i]][i] for i in range(n)])
        nxt = step(x, refs, d)
        est.update(p, x, np.full(n, t), nxt, h, np.zeros((n, 3)), np.ones(n, bool))
        x = nxt
    assert est.lag.tolist() == true_lag.tolist()
