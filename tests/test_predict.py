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


def test_replay_of_a_mixed_fleet_steps_each_vehicle_with_its_own_constants():
    """Vehicles with different autopilot constants (the per-vehicle one-step maps), some
    horizons out of range or negative, a vehicle without a sample: each as the plant
    stepped alone with its own constants, at constant velocity where out of range, as it
    is where it has no sample."""
    rng = np.random.default_rng(3)
    n = 5
    tv = np.array([1.0, 2.5, 0.7, 1.0, 4.0])
    tz = np.array([1.5, 0.9, 2.0, 1.5, 3.0])
    tzd = np.array([0.6, 0.4, 1.1, 0.6, 0.8])
    p = Predictor(tv, tz, tzd, DT, n, max_steps=12)
    assert p.step[0].shape == (n, 6, 6)  # not one shared map
    h = history_of(n, 80, rng)
    x0 = rng.normal(0, 10, (n, 6))
    # 10 steps, 4, 20 (beyond max_steps), -10 (behind the sample), no sample
    t0 = np.array([1.0, 1.06, 0.9, 1.2, -np.inf])
    got = replay(p, x0, t0, 1.1, h, np.zeros((n, 3)), np.ones(n, bool))
    for i in range(2):
        d = discretise(tv[i], tz[i], tzd[i], DT, 1)
        x, t = x0[i][None].copy(), t0[i]
        while t < 1.1 - 1e-9:
            k = np.searchsorted(h.times, t + 1e-9, side="right") - 1
            x = step(x, h.refs[k, i][None], d)
            t += DT
        np.testing.assert_allclose(got[i], x[0], atol=1e-10)
    for i in (2, 3):  # out of range: constant velocity from the sample
        np.testing.assert_allclose(got[i, :3], x0[i, :3] + (1.1 - t0[i]) * x0[i, 3:], atol=1e-12)
        np.testing.assert_array_equal(got[i, 3:], x0[i, 3:])
    np.testing.assert_array_equal(got[4], x0[4])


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


def test_predict_path_is_the_replay_at_every_step():
    from gcs.core.predict import predict_path

    rng = np.random.default_rng(5)
    n = 4
    p = Predictor(*TAUS, DT, n, max_steps=60)
    h = history_of(n, 120, rng)
    x0 = rng.normal(0, 10, (n, 6))
    t0 = np.array([1.0, 1.02, 0.95, 1.1])
    lag = np.array([0, 1, 2, 0])
    follows = np.array([True, True, False, True])
    fb = rng.normal(0, 5, (n, 3))
    path = predict_path(p, x0, t0, 50, h, fb, follows, lag)
    assert path.shape == (n, 51, 6)
    for m in (0, 1, 7, 50):
        for i in range(n):
            target = t0[i] + m * DT
            want = replay(p, x0, t0, target, h, fb, follows, lag)
            if follows[i]:
                np.testing.assert_allclose(path[i, m], want[i], atol=1e-9)
    # a vehicle not following flies its fallback references under the model (not the
    # constant-velocity shortcut replay uses): stepping the plant gives the same
    d = discretise(*TAUS, DT, 1)
    x = x0[2][None].copy()
    for _ in range(50):
        x = step(x, fb[2][None], d)
    np.testing.assert_allclose(path[2, 50], x[0], atol=1e-9)
    # no sample: NaN
    t_none = t0.copy()
    t_none[1] = -np.inf
    assert np.isnan(predict_path(p, x0, t_none, 5, h, fb, follows, lag)[1]).all()


def test_reads_past_the_newest_sample_follow_the_model_not_a_straight_line():
    """A vehicle in a turn, its samples 0.7 s old (10x the paper's downlink delay): reading
    it at 'now' from the predicted path is the true state, a constant-velocity
    extrapolation is metres off."""
    from gcs.core.predict import predict_path, read_ahead
    from gcs.core.tracks import TrackStore

    n = 1
    taus = (1.0, 0.3, 0.5)
    d = discretise(*taus, DT, 1)
    p = Predictor(*taus, DT, n, max_steps=100)
    h = RefsHistory(n, depth=200)
    tracks = TrackStore(n)
    x = np.array([[0.0, 0.0, 100.0, 50.0, 0.0, 0.0]])
    truth = []
    for k in range(150):  # a coordinated turn at 0.3 rad/s, climbing
        t = k * DT
        psi = 0.3 * t
        r = np.array([[50 * np.cos(psi), 50 * np.sin(psi), 100.0 + 5 * t]])
        h.push(t, r)
        truth.append((t, x[0].copy()))
        if k <= 80:
            tracks.add(0, t, x[0])
        x = step(x, r, d)
    t_n = float(tracks.latest_time[0])
    assert t_n == 80 * DT
    path = predict_path(
        p, tracks.latest_state(), tracks.latest_time, 70, h, np.zeros((1, 3)), np.ones(1, bool)
    )
    who = np.zeros(4, dtype=np.intp)
    at = np.array([0.5, 0.8, 1.2, 1.485])  # within the samples, at the newest, ahead
    got = read_ahead(tracks, path, DT, who, at)
    inside, _ = tracks.read(who[:2], at[:2])
    np.testing.assert_array_equal(got[:2], inside)
    true_12 = truth[120][1]
    np.testing.assert_allclose(got[2], true_12, atol=1e-9)
    # between two grid points: cubic Hermite of the predicted path, mm-close to the truth
    mid = 0.5 * (truth[148][1][:3] + truth[149][1][:3])
    assert np.linalg.norm(got[3, :3] - mid) < 1e-3
    straight, _ = tracks.read(who[2:3], at[2:3])
    assert np.linalg.norm(straight[0, :3] - true_12[:3]) > 0.5  # what the old read missed (0.4 s)


def test_a_vehicle_out_of_offboard_is_replayed_with_its_own_hold_then_its_setpoints_again():
    """FollowLog: vehicle 0 followed until its failsafe at 1.05 s, held its altitude
    (z_c = 120 m) and turned at 0.2 rad/s (a loiter) until it re-engaged at 1.12 s, then
    flew the references sent again; vehicle 1 followed throughout. The replay equals
    stepping the plant under exactly that, and differs from replaying the references
    over the hold (what the service predicted before it knew which ones were flown)."""
    from gcs.core.predict import FollowLog, predict_path

    rng = np.random.default_rng(3)
    n = 2
    p = Predictor(*TAUS, DT, n, max_steps=40)
    h = history_of(n, 80, rng)
    log = FollowLog(n)
    log.engage(np.ones(n, bool), 0.0)
    log.disengage(np.array([True, False]), 1.05)
    log.engage(np.array([True, False]), 1.12)
    assert log.now.all() and log.at(np.array([[1.07], [1.07]]))[:, 0].tolist() == [False, True]
    hold = np.array([[120.0, 0.2], [np.nan, np.nan]])
    x0 = np.array([[0.0, 0.0, 110.0, 30.0, 5.0, 2.0], [5.0, 1.0, 90.0, 25.0, -3.0, -1.0]])
    t0 = np.array([1.0, 1.0])
    fallback = np.zeros((n, 3))
    got = replay(p, x0, t0, 1.2, h, fallback, log, None, hold)
    path = predict_path(p, x0, t0, 20, h, fallback, log, None, hold)
    np.testing.assert_allclose(path[:, -1], got, rtol=0, atol=1e-9)
    d = discretise(*TAUS, DT, 1)
    g = d.phi_t[0, 3, 3]  # v_{k+1} = g v_k + (1 - g) v_c (row-vector maps)
    for i in range(n):
        x, t = x0[i][None].copy(), 1.0
        while t < 1.2 - 1e-9:
            k = np.searchsorted(h.times, t + 1e-9, side="right") - 1
            r = h.refs[k, i].copy()
            if i == 0 and 1.05 - 1e-9 <= t < 1.12 - 1e-9:
                v = x[0, 3:5]
                c, s = np.cos(0.2 * DT), np.sin(0.2 * DT)
                turned = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
                r[:2] = v + (turned - v) / (1 - g)
                r[2] = 120.0
            x = step(x, r[None], d)
            t += DT
        np.testing.assert_allclose(got[i], x[0], rtol=0, atol=1e-9)
    naive = replay(p, x0, t0, 1.2, h, fallback, np.ones(n, bool))
    assert np.abs(naive[0] - got[0]).max() > 0.1
    np.testing.assert_allclose(naive[1], got[1], rtol=0, atol=1e-9)
