"""Telemetry tracks (irregular samples read at any time) and TIMESYNC offset estimation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.core.timesync import OffsetEstimator
from gcs.core.tracks import TrackStore


def traj(t):
    """A cubic trajectory: Hermite reproduces its positions exactly."""
    return np.array([t**3 - 2 * t, 5 * t**2, 100 - t, 3 * t**2 - 2, 10 * t, -1.0])


def test_reads_between_irregular_samples_are_exact_for_cubics():
    ts = TrackStore(1, depth=16)
    for t in (0.0, 0.013, 0.02, 0.051, 0.07, 0.1):
        ts.add(0, t, traj(t))
    at = np.array([0.005, 0.03, 0.0999, 0.0])
    out, used = ts.read(np.zeros(4, dtype=int), at)
    np.testing.assert_allclose(out[:, :3], [traj(a)[:3] for a in at], atol=1e-12)
    assert used.tolist() == [0.0, 0.02, 0.07, 0.0]


def test_past_the_newest_sample_it_extrapolates_at_constant_velocity():
    ts = TrackStore(1)
    ts.add(0, 1.0, np.array([10.0, 0, 300, 50, 1, 0]))
    out, used = ts.read(np.array([0]), np.array([1.02]))
    np.testing.assert_allclose(out[0], [11.0, 0.02, 300, 50, 1, 0])
    assert used[0] == 1.0
    before, _ = ts.read(np.array([0]), np.array([0.9]))
    np.testing.assert_allclose(before[0, :3], [5.0, -0.1, 300])


def test_late_samples_are_inserted_in_order_and_duplicates_dropped():
    ts = TrackStore(1, depth=8)
    for t in (0.0, 0.02, 0.04):
        ts.add(0, t, traj(t))
    assert ts.add(0, 0.01, traj(0.01))
    assert not ts.add(0, 0.02, traj(0.02))
    assert ts.late == 1 and ts.duplicates == 1
    finite = ts.times[0][np.isfinite(ts.times[0])]
    assert finite.tolist() == [0.0, 0.01, 0.02, 0.04]


def test_vehicles_without_samples_read_nan_and_others_are_unaffected():
    ts = TrackStore(3)
    ts.add(1, 0.5, traj(0.5))
    out, _ = ts.read(np.array([0, 1]), np.array([0.5, 0.5]))
    assert np.isnan(out[0]).all()
    np.testing.assert_allclose(out[1], traj(0.5))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 10), min_size=2, max_size=40, unique=True), st.floats(0, 10))
def test_any_arrival_order_gives_the_same_track(times, at):
    a, b = TrackStore(1, depth=64), TrackStore(1, depth=64)
    for t in sorted(times):
        a.add(0, t, traj(t))
    for t in times:
        b.add(0, t, traj(t))
    ra, _ = a.read(np.array([0]), np.array([at]))
    rb, _ = b.read(np.array([0]), np.array([at]))
    np.testing.assert_allclose(ra, rb)


def test_offset_estimator_picks_the_least_queued_exchange():
    est = OffsetEstimator()
    true_offset = 12.5
    # (send, one-way out, one-way back): the symmetric 1 ms exchange is the best one
    for sent, up, down in ((0.0, 0.030, 0.002), (1.0, 0.001, 0.001), (2.0, 0.004, 0.050)):
        remote = sent + up + true_offset
        est.add(sent, remote, sent + up + down)
    assert est.offset == pytest.approx(true_offset, abs=1e-12)
    assert est.rtt == pytest.approx(0.002)
    assert est.to_local(100.0) == pytest.approx(87.5)


def test_offset_estimator_needs_an_exchange():
    with pytest.raises(LookupError):
        _ = OffsetEstimator().offset


def test_the_offset_does_not_jump_when_its_best_exchange_leaves_the_window():
    """Hysteresis (issue 9.2): under load the least queued exchange expires and the next
    best is 60 ms round trip, asymmetric; the estimate stays while that exchange still
    admits it, instead of jumping by 25 ms (1.25 m of apparent track at 50 m/s)."""
    est = OffsetEstimator(window=4)
    true_offset = 3.0
    est.add(0.0, 0.001 + true_offset, 0.002)  # the best: 2 ms, symmetric
    for k in range(1, 8):  # 60 ms round trips, 55 ms of it on the way out
        sent = float(k)
        est.add(sent, sent + 0.055 + true_offset, sent + 0.060)
        assert est.offset == pytest.approx(true_offset, abs=1e-12)
    # the vehicle clock slews by 40 ms: an exchange whose bound (3.04 ± 0.035) excludes the
    # estimate moves it to the nearest value every exchange in the window admits
    est.add(9.0, 9.0 + 0.035 + true_offset + 0.040, 9.0 + 0.070)
    assert est.offset == pytest.approx(true_offset + 0.005, abs=1e-9)
    # a less queued exchange than any in the window takes over
    est.add(10.0, 10.0 + 0.001 + true_offset + 0.040, 10.0 + 0.002)
    assert est.offset == pytest.approx(true_offset + 0.040, abs=1e-12)
