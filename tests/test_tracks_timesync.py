"""Telemetry tracks (irregular samples read at any time) and TIMESYNC offset estimation."""

from collections import deque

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


# --- session 14: the estimator's window bounds kept per sample (the old one, verbatim) ---
class OldOffsetEstimator:
    """gcs.core.timesync.OffsetEstimator before session 14, verbatim."""

    def __init__(self, window: int = 16, jump_margin: float = 0.05) -> None:
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (rtt, offset)
        self.jump_margin = jump_margin
        self.jumps = 0
        """Exchanges that showed the vehicle's clock had jumped (the window restarted)."""
        self._est: float | None = None

    def add(self, sent: float, remote: float, received: float) -> None:
        """One exchange: our send time, the vehicle's time, our receive time (s).

        Each exchange bounds the true offset to ``offset ± rtt/2``. When the new bound
        and the current estimate's cannot both hold (they are further apart than the two
        half round trips plus ``jump_margin``, which covers a remote clock that ticks in
        steps), the vehicle's clock has jumped (a simulator that lost time under load, a
        reboot): the older exchanges describe a clock that no longer exists and are
        dropped, instead of holding a wrong offset for up to ``window`` exchanges.
        """
        rtt = received - sent
        if rtt < 0:
            return
        offset = remote - 0.5 * (sent + received)
        if self._samples:
            best_rtt, best = min(self._samples)
            if abs(offset - best) > 0.5 * (rtt + best_rtt) + self.jump_margin:
                self._samples.clear()
                self.jumps += 1
        better = not self._samples or rtt < min(self._samples)[0]
        self._samples.append((rtt, offset))
        if better or self._est is None:
            self._est = offset
            return
        lo = max(o - 0.5 * r for r, o in self._samples)
        hi = min(o + 0.5 * r for r, o in self._samples)
        if lo <= hi:  # keep the estimate while every exchange admits it
            self._est = min(max(self._est, lo), hi)
        else:  # the bounds disagree (a drifting clock): the least queued exchange
            self._est = min(self._samples)[1]

    @property
    def ready(self) -> bool:
        return bool(self._samples)

    @property
    def offset(self) -> float:
        if not self._samples or self._est is None:
            raise LookupError("no TIMESYNC exchange yet")
        return self._est

    @property
    def rtt(self) -> float:
        if not self._samples:
            raise LookupError("no TIMESYNC exchange yet")
        return min(self._samples)[0]

    def to_local(self, remote_time: float) -> float:
        """A vehicle time stamp expressed on the local clock."""
        return remote_time - self.offset

    def reset(self) -> None:
        self._samples.clear()
        self._est = None


def _exchanges(rng, k: int) -> list[tuple[float, float, float]]:
    """TIMESYNC exchanges (sent, remote, received) of one link: queueing that varies,
    ties of round trips and offsets, signed zeros, clock jumps, negative round trips and
    non-finite times."""
    out = []
    off = float(rng.normal(0, 100))
    t = 0.0
    for _ in range(k):
        t += float(rng.choice([0.2, 2.0]))
        u = rng.random()
        if u < 0.05:
            off += float(rng.choice([-17.5, 0.3, 40.0]))  # a jump, a reboot
        rtt = float(rng.choice([0.0, -0.0, 0.004, 0.004, 0.01, 0.05, 0.1])) + (
            0.0 if rng.random() < 0.5 else float(rng.exponential(0.02))
        )
        sent, received = t, t + rtt
        remote = off + 0.5 * (sent + received) + float(rng.choice([0.0, 0.0, 0.001, -0.002]))
        if u > 0.97:
            received = sent - 0.01  # a negative round trip: ignored
        elif u > 0.95:
            remote = float(rng.choice([np.nan, np.inf, -np.inf]))
        elif u > 0.93:
            sent = np.nan
        out.append((sent, remote, received))
    return out


def _view(e) -> tuple:
    def get(name):
        try:
            return getattr(e, name)
        except LookupError:
            return "none"

    return (e.ready, get("offset"), get("rtt"), e.jumps, list(e._samples))


def _same_view(a, b) -> bool:
    return repr(a) == repr(b)  # NaN, signed zeros and types alike


@pytest.mark.parametrize("seed", range(40))
def test_the_estimator_with_bounds_per_sample_is_the_one_of_the_window_scans(seed):
    rng = np.random.default_rng(seed)
    window = int(rng.choice([1, 2, 3, 16]))
    new, old = OffsetEstimator(window), OldOffsetEstimator(window)
    for k, (sent, remote, received) in enumerate(_exchanges(rng, 300)):
        new.add(sent, remote, received)
        old.add(sent, remote, received)
        assert _same_view(_view(new), _view(old)), k
        if rng.random() < 0.02:
            new.reset()
            old.reset()
    assert old.jumps > 0 or window == 1
