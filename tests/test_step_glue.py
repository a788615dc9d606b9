"""The step's glue compiled or done in place (issue 12) gives what the numpy glue gave:

* :meth:`ControlTick.observe_lag` with numba (kernels.replay.lag_fresh, lag_followed):
  the numpy backend's lag scores, seen counts, newest times and follow log, through
  vehicles with one sample or none, NaN and off-step times, late samples, disengaged and
  re-engaged vehicles;
* :meth:`FormationController._keep_refs`: the np.stack of the newest references before the
  kept ones, every step (the caller's array not kept);
* :attr:`gcs.core.predict.FollowLog.now` kept between switches: the mask computed afresh;
* :func:`gcs.core.predict.read_ahead` with numba in one pass (kernels.replay.reads_ahead):
  the numpy reads, rows past the newest sample and within the samples mixed.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from gcs.core.controller import FormationController
from gcs.core.predict import FollowLog, Predictor, read_ahead
from gcs.core.tracks import TrackStore
from gcs.mission.synthetic import synthetic
from gcs.service.tick import ControlTick

DT = 0.02


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype == np.float64:
        return bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))
    return bool(np.array_equal(a, b))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(4))
def test_observe_lag_with_numba_is_numpys(seed):
    rng = np.random.default_rng(seed)
    n = 40
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    ticks = [ControlTick(sc, TrackStore(n), [], kernels=k) for k in ("numpy", "numba")]
    assert ticks[0].predictor.jit is None and ticks[1].predictor.jit is not None
    t = 50.0
    engaged = rng.random(n) < 0.9
    for tk in ticks:
        tk.engaged[:] = engaged
    for k in range(60):
        rows = np.flatnonzero(rng.random(n) < 0.85)
        rows = rows[rows > 1]  # vehicle 0 never heard, vehicle 1 once (below)
        tt = np.full(rows.size, t)
        off = rng.random(rows.size) < 0.1  # off the step grid
        tt[off] += rng.uniform(-0.4, 0.4, off.sum()) * DT
        st = rng.normal(0, 5, (rows.size, 6))
        refs = rng.normal(0, 5, (n, 3))
        for tk in ticks:
            tk.tracks.add_many(rows, tt, st)
            if k == 3:
                tk.tracks.add(1, t, st[0])
            if k % 11 == 7:  # a late sample (inserted in order)
                tk.tracks.add(int(rows[0]), t - 1.5 * DT, st[0])
            if k == 20:
                tk.note_modes(t, np.arange(n) % 7 != 3)  # some leave OFFBOARD
            if k == 30:
                tk.engage_accepted(3, t)
            if k == 35:
                tk.engaged[10] = False  # a direct write: the next sync dates it
            tk.sent.push(t, refs)
        t += DT
        for tk in ticks:
            tk.observe_lag()
        a, b = ticks
        assert same(a._lag_last, b._lag_last), k
        assert same(a.lag.score, b.lag.score) and same(a.lag.seen, b.lag.seen), k
        assert same(a.follow.on, b.follow.on) and same(a.follow.off, b.follow.off), k
    assert a.lag.seen.sum() > 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("slack", [1, 2, 4, 20])
def test_the_kept_references_are_the_stacked_ones(slack):
    """Every step, across the buffer's front several times (session 17: a view of a
    buffer twice as deep, not a stack a step), and after the fleet's shape changes."""
    n = 12
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    ctl = FormationController(
        sc, timing_robust=True, timing_slack=slack, climb_rate=True, kernels="numpy"
    )
    rng = np.random.default_rng(1)
    want = None
    for k in range(6 * slack + 7):
        rows = n if k != 3 * slack + 2 else n - 1  # one step of another shape: anew
        refs = rng.normal(0, 5, (rows, 3))
        ctl._keep_refs(refs)
        keep = [] if want is None or want.shape[1:] != refs.shape else list(want)
        want = np.stack([refs, *keep][:slack])
        assert same(ctl._last_refs, want), k
        refs[:] = np.nan  # the caller's array is not kept
        assert same(ctl._last_refs, want), k


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(6))
def test_reads_ahead_in_one_pass_are_numpys(seed):
    rng = np.random.default_rng(seed)
    n = 30
    jit = Predictor(1.2, 0.8, 0.5, DT, n, 40, kernels="numba").jit
    tr = TrackStore(n, depth=16)
    t = 10.0
    for _ in range(14):
        rows = np.flatnonzero(rng.random(n) < 0.8)
        rows = rows[rows > 0]
        tr.add_many(rows, np.full(rows.size, t), rng.normal(0, 9, (rows.size, 6)))
        t += DT
    if seed % 2:
        tr.add(4, np.nan, rng.normal(0, 9, 6))
    steps = int(rng.integers(0, 5))
    path = rng.normal(0, 9, (n, steps + 1, 6))
    e = 8 * n
    who = rng.integers(0, n, e)
    at = t - rng.uniform(-0.2, 0.4, e)
    at[::9] = np.inf
    at[::13] = np.nan
    with np.errstate(invalid="ignore"):
        want = read_ahead(tr, path, DT, who, at)
    got = read_ahead(tr, path, DT, who, at, jit)
    assert same(got, want)


def test_the_median_lag_of_a_large_fleet_is_np_medians():
    from gcs.service.tick import SMALL_MEDIAN, median_lag

    rng = np.random.default_rng(4)
    for n in (SMALL_MEDIAN + 1, SMALL_MEDIAN + 2, 999, 1000):
        for _ in range(200):
            lag = rng.integers(0, int(rng.integers(1, 22)), n)
            if rng.random() < 0.2:
                lag[:] = lag[0]
            assert median_lag(lag) == int(np.median(lag))
    lag = np.full(1000, -1)  # (not whole non-negative steps: sorted)
    lag[::3] = 4
    assert median_lag(lag) == int(np.median(lag))


@pytest.mark.timeout(120)
def test_holding_with_numba_is_numpys():
    """HOLD altitudes and turn rates, vehicles loitering (both newest samples in their
    HOLD), leaving it, never in it; numba's one pass (and numpy's turn rates where some
    vehicle loiters) against the numpy backend's."""
    rng = np.random.default_rng(8)
    n = 50
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    ticks = [ControlTick(sc, TrackStore(n), [], kernels=k) for k in ("numpy", "numba")]
    t = 20.0
    for tk in ticks:
        tk.engaged[:] = True
        tk._sync_follow(t)
    loiter = 0
    for k in range(40):
        rows = np.flatnonzero(rng.random(n) < 0.9)
        st = rng.normal(0, 5, (rows.size, 6))
        for tk in ticks:
            tk.tracks.add_many(rows, np.full(rows.size, t), st)
            if k == 5:
                tk.note_modes(t, np.arange(n) % 5 != 1)  # a fifth leave OFFBOARD
            if k == 25:
                tk.engage_accepted(6, t)
        t += DT
        a, b = (tk.holding().copy() for tk in ticks)
        assert same(a, b), k
        loiter += int(np.any(a[:, 1] != 0.0))
    assert loiter > 10


def _record_flown_before(tick, t, refs, went):
    """ControlTick.record_flown before the every-row shortcut."""
    tick.last_sent = np.where(went, t, tick.last_sent)
    h = tick.sent
    if h.times[-1] == t:
        prev = h.refs[-2] if np.isfinite(h.times[-2]) else h.refs[-1]
        h.refs[-1] = np.where(went[:, None], refs, prev)
    else:
        prev = h.refs[-1] if np.isfinite(h.times[-1]) else refs
        h.push(t, np.where(went[:, None], refs, prev))


def test_record_flown_is_the_previous_one():
    rng = np.random.default_rng(6)
    n = 20
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    a, b = (ControlTick(sc, TrackStore(n), [], kernels="numpy") for _ in range(2))
    t = 5.0
    for k in range(40):
        refs = rng.normal(0, 5, (n, 3))
        refs[rng.random(n) < 0.05] = np.nan
        went = np.ones(n, dtype=bool) if k % 3 else rng.random(n) < 0.7
        if k % 4 == 1:  # the step's own entry first (then corrected)
            for tk in (a, b):
                tk.sent.push(t, rng.normal(0, 5, (n, 3)) if tk is a else a.sent.refs[-1])
        a.record_flown(t, refs, went)
        _record_flown_before(b, t, refs, went)
        assert same(a.last_sent, b.last_sent), k
        assert same(a.sent.times, b.sent.times) and same(a.sent.refs, b.sent.refs), k
        t += DT


def _bench_flight(kernels: str, n: int, ticks: int):
    """benchmarks/bench_tick.py's flight (the model's prediction as the plant, the
    service's wall-clock options, metrics every second tick): every tick's guarded
    references and mask, predictions, lag scores and history, and the recorder's record."""
    from gcs.service.link import LinkHealth
    from gcs.service.recorder import Recorder

    sc = synthetic(n, "ring", duration=3600.0, dt=DT)
    tracks = TrackStore(n)
    rec = Recorder(sc.limits, DT, n, 0.1)
    tick = ControlTick(sc, tracks, rec.events, kernels=kernels)
    health = LinkHealth(n, 2.0, 1.0)
    rows = np.arange(n)
    state = sc.initial_state.astype(float).copy()
    t = 100.0
    for _ in range(60):
        state[:, :3] += state[:, 3:] * DT
        tracks.add_many(rows, np.full(n, t), state)
        health.arrived_many(rows, t)
        t += DT
    tick.engaged[:] = True
    tick.hold(t)
    tick.take_over(t, 0.0)
    rec.start_flight()
    home_up = np.zeros(n)
    out = []
    for k in range(ticks):
        sample = tick.predict(t)
        tracks.add_many(rows, np.full(n, t), sample)
        rec.sample_many(rows, np.full(n, t), sample, tick.t0, np.full(n, t))
        health.arrived_many(rows, t)
        t += DT
        alive = health.update(t)
        refs = tick.step(t, alive)
        refs, ok = tick.guarded(t, refs, home_up, alive)
        if k % 2 == 0:
            rec.metrics(tracks, tick.scenario, tick.ctl, tick.t0, tick.tau0, tick.t_first)
        out.append((refs.copy(), ok.copy(), tick.at.copy(), tick.lag.score.copy()))
    record = (rec._t, rec._ef, rec._ev, rec._ez, rec.viol.counts, rec.viol.worst)
    return out, record, rec.viol.total_accel_over, tick.sent.refs.copy(), rec.events


@pytest.mark.timeout(300)
def test_the_bench_flight_with_numba_is_numpys(monkeypatch):
    from gcs.service.recorder import Recorder

    answers = []
    real = Recorder._pairs_quiet

    def spy(self):
        answers.append(real(self))
        return answers[-1]

    monkeypatch.setattr(Recorder, "_pairs_quiet", spy)
    n = 300
    a, ra, oa, ha, ea = _bench_flight("numba", n, 60)
    assert any(x > 0 for x in answers)  # the pairs' proof answered, with counts
    b, rb, ob, hb, eb = _bench_flight("numpy", n, 60)
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        for u, v in zip(x, y, strict=True):
            assert same(u, v), k
    assert ra == rb and oa == ob and ea == eb
    assert same(ha, hb)
    assert oa > 0


@pytest.mark.timeout(60)
def test_the_kept_follow_mask_is_the_one_computed_afresh():
    """FollowLog.now (kept until ``on`` or ``off`` is replaced, session 17) against its
    formula after random engages and disengages, masks with no vehicle among them, and
    read-only (a caller writing into it would change the next caller's mask)."""
    n = 30
    log = FollowLog(n)
    rng = np.random.default_rng(7)
    t = 0.0
    for k in range(200):
        t += 0.02
        who = rng.random(n) < (0.0 if k % 4 == 0 else 0.3)
        if rng.random() < 0.5:
            log.engage(who, t)
        else:
            log.disengage(who, t - 0.01 * rng.integers(0, 3))
        want = (log.on > log.off) & (log.on < np.inf)
        got = log.now
        assert np.array_equal(got, want), k
        assert log.now is got  # (kept)
        assert not got.flags.writeable
