"""The control tick's shortcuts give what the general paths give, to the bit (issue 12):

* :meth:`ControlTick.step` computes its replays' common inputs once
  (:meth:`ControlTick._newest`) for the neighbour reads and the prediction: the same
  references, predictions and history as a tick that recomputes them in each (the
  previous code), through engage switches, failsafes and vehicles never heard;
* :meth:`TrackStore.add_many` of every vehicle in order (whole columns) stores what
  :meth:`TrackStore.add` one sample at a time stores;
* :meth:`Recorder.sample_many` of every vehicle in order pairs and keeps what it does for
  the same rows one at a time;
* :meth:`LinkHealth.update` (no nan_to_num where all is finite) and
  :meth:`SetpointGuard.check` (kinds nothing was changed for skipped) against their
  previous formulations.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from gcs.core.kernels import select as select_kernels
from gcs.core.tracks import TrackStore, is_every_row
from gcs.mission.synthetic import synthetic
from gcs.service.link import LinkHealth
from gcs.service.plausibility import GUARD_KINDS, SetpointGuard, guard_setpoints
from gcs.service.recorder import Recorder
from gcs.service.tick import ControlTick

DT = 0.02


def same(a, b) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


class RecomputingTick(ControlTick):
    """The previous tick: the neighbour reads and the prediction each compute the lags,
    steady references and HOLD themselves (no step-wide :attr:`_pre`)."""

    def read_tracks(self, who, at, t_cmd):
        self._pre = None
        return super().read_tracks(who, at, t_cmd)

    def predict_with_starts(self, t_cmd, t):
        self._pre = None
        return super().predict_with_starts(t_cmd, t)


def _fly(cls, kernels: str, n: int, ticks: int, seed: int):
    rng = np.random.default_rng(seed)
    sc = synthetic(n, "ring", duration=3600.0, dt=DT)
    tracks = TrackStore(n)
    tick = cls(sc, tracks, [], kernels=kernels)
    rows = np.arange(n)
    state = sc.initial_state.astype(float).copy()
    t = 100.0
    heard = rows[1:]  # vehicle 0 is never heard: NaN reads
    for _ in range(40):
        state[:, :3] += state[:, 3:] * DT
        tracks.add_many(heard, np.full(n - 1, t), state[1:])
        t += DT
    tick.engaged[:] = True
    tick.hold(t)
    tick.take_over(t, 0.0)
    out = []
    home_up = np.zeros(n)
    for k in range(ticks):
        sample = tick.predict(t)
        sample = sample + rng.normal(0.0, 0.05, sample.shape)  # a plant off the model
        some = heard[rng.random(n - 1) < 0.9]  # a few samples lost every step
        tracks.add_many(some, np.full(some.size, t), sample[some])
        t += DT
        if k == 5:  # a vehicle leaves OFFBOARD (HOLD), one comes back later
            off = np.ones(n, dtype=bool)
            off[3] = False
            tick.note_modes(t, off)
        if k == 12:
            tick.engage_accepted(3, t)
        if k == 9:  # a direct write: the step's follow sync dates it
            tick.engaged[5] = False
        alive = np.ones(n, dtype=bool)
        alive[rng.integers(0, n)] = False
        refs = tick.step(t, alive)
        refs, ok = tick.guarded(t, refs, home_up, alive)
        out.append((refs.copy(), ok.copy(), tick.at.copy(), tick.lag.lag.copy()))
    return out, tick


@pytest.mark.timeout(300)
@pytest.mark.parametrize("kernels", ["numpy", "numba"])
@pytest.mark.parametrize("seed", [0, 1])
def test_step_with_shared_inputs_is_the_recomputing_step(kernels: str, seed: int) -> None:
    if kernels == "numba":
        pytest.importorskip("numba")
    got, a = _fly(ControlTick, kernels, 40, 30, seed)
    want, b = _fly(RecomputingTick, kernels, 40, 30, seed)
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        for x, y in zip(g, w, strict=True):
            assert same(x, y), k
    assert same(a.sent.refs, b.sent.refs) and same(a.sent.times, b.sent.times)
    assert same(a.follow.on, b.follow.on) and same(a.follow.off, b.follow.off)
    assert a._pre is None  # nothing of a step kept past it


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(6))
def test_add_many_of_every_vehicle_is_add_one_by_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, depth = int(rng.integers(1, 40)), int(rng.integers(2, 10))
    fast, ref = TrackStore(n, depth), TrackStore(n, depth)
    rows = np.arange(n)
    t = np.zeros(n)
    for _ in range(3 * depth):
        t = t + rng.choice([DT, 0.0, -DT], size=n, p=[0.85, 0.1, 0.05])  # late, duplicate
        st = rng.normal(0, 9, (n, 6))
        fast.add_many(rows, t, st)
        for i in range(n):
            ref.add(i, float(t[i]), st[i])
        assert same(fast.times, ref.times) and same(fast.states, ref.states)
        assert same(fast.count, ref.count)
        assert (fast.late, fast.duplicates) == (ref.late, ref.duplicates)
    assert is_every_row(rows, n) and not is_every_row(rows[:-1], n)
    assert n == 1 or not is_every_row(rows[::-1], n)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(6))
def test_sample_many_of_every_vehicle_is_sample_one_by_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    fast, ref = Recorder(sc.limits, DT, n, 0.1), Recorder(sc.limits, DT, n, 0.1)
    rows = np.arange(n)
    t = np.full(n, 1.0)
    for k in range(12):
        t = t + rng.choice([DT, 0.0, -DT], size=n, p=[0.8, 0.1, 0.1])
        own = t + rng.choice([0.0, 1e-3], size=n)
        st = rng.normal(0, 9, (n, 6))
        t0 = None if k < 2 else 1.0
        fast.sample_many(rows, t, st, t0, own)
        for i in range(n):
            ref.sample(i, float(t[i]), st[i], t0, float(own[i]))
        for name in ("_last_t", "_last_s", "_last_own"):
            assert same(getattr(fast, name), getattr(ref, name)), (k, name)
        pf = [np.concatenate([p[j] for p in fast._pairs]) if fast._pairs else [] for j in range(3)]
        pr = [np.concatenate([p[j] for p in ref._pairs]) if ref._pairs else [] for j in range(3)]
        for x, y in zip(pf, pr, strict=True):
            assert same(x, y), k


def _ref_update(h: LinkHealth, now: float) -> np.ndarray:
    """LinkHealth.update as it was (nan_to_num every call)."""
    since = now - h.last
    h._streak[since > h.gap] = np.nan
    stale = since >= h.lost_after
    lost = h.alive & stale
    steady = np.nan_to_num(now - h._streak, nan=-1.0)
    join = ~h.alive & ~stale & ~np.isnan(h._streak)
    join &= (steady >= h.rejoin_after) | ~h._ever
    h.alive[lost] = False
    h.alive[join] = True
    h._ever |= join
    h.switches += int(lost.sum() + join.sum())
    return h.alive.copy()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(4))
def test_link_health_update_is_the_previous_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 50
    a, b = LinkHealth(n, 0.5, 0.2), LinkHealth(n, 0.5, 0.2)
    now = 0.0
    for _ in range(300):
        now += DT
        got = rng.random(n) < rng.choice([0.1, 0.9, 1.0])
        rows = np.flatnonzero(got)
        a.arrived_many(rows, now)
        b.arrived_many(rows, now)
        assert same(a.update(now), _ref_update(b, now))
        assert same(a._streak, b._streak) and a.switches == b.switches


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(6))
def test_guard_check_is_the_previous_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    fast = SetpointGuard(sc, logging.getLogger("test"))
    ref = SetpointGuard(sc, None)
    told: list = []
    for _ in range(20):
        refs = rng.normal(0, 1, (n, 3)) * rng.choice([1.0, 30.0], (n, 1))
        refs[:, 2] += 20.0
        refs[rng.random(n) < 0.05, rng.integers(0, 3)] = rng.choice([np.nan, np.inf])
        state = rng.normal(0, 3, (n, 6))
        state[:, 2] += 20.0
        home_up = np.where(rng.random(n) < 0.03, np.nan, 0.0)
        send = rng.random(n) < 0.9
        out, ok = fast.check(refs, state, home_up, send)
        # the previous check: every kind's mask from guard_setpoints
        r_out, r_ok, flags = guard_setpoints(refs, state, home_up, ref.last_ok, ref.bounds)
        r_ok = r_ok & send
        for c, kind in enumerate(GUARD_KINDS):
            ref.counts[:, c] += flags[kind] & send
            told += [(i, kind) for i in np.flatnonzero(flags[kind] & send).tolist()]
        ref.unsent += send & ~r_ok
        ref.last_ok[r_ok] = r_out[r_ok]
        assert same(out, r_out) and same(ok, r_ok)
        assert same(fast.counts, ref.counts) and same(fast.unsent, ref.unsent)
        assert same(fast.last_ok, ref.last_ok)
    assert fast._told == set(told) and fast.counts.sum() > 0


class _NumpyCtl:
    """A controller's reference and mode with the numpy backend."""

    def __init__(self, ctl) -> None:
        self.reference, self.mode = ctl.reference, ctl.mode
        self.kernels = select_kernels("numpy")


@pytest.mark.timeout(300)
def test_metrics_with_compiled_reads_are_the_numpy_ones() -> None:
    """Recorder.metrics with a numba controller (the compiled track reads and formation
    bound) records the numpy series to the bit; 500 vehicles (the bound's regime), a
    few samples lost every step (reads between two samples)."""
    pytest.importorskip("numba")
    n = 500
    _, tick = _fly(ControlTick, "numba", n, 6, 3)
    assert tick.ctl.kernels.jit is not None
    rng = np.random.default_rng(3)
    sc = tick.scenario
    fast, ref = Recorder(sc.limits, DT, n, 0.1), Recorder(sc.limits, DT, n, 0.1)
    tracks = tick.tracks
    t = float(np.nanmax(np.where(np.isfinite(tracks.latest_time), tracks.latest_time, np.nan)))
    rows = np.arange(n)
    for _ in range(8):
        t += DT
        some = rows[rng.random(n) < 0.9]
        st = tick.predict(t)[some] + rng.normal(0.0, 0.05, (some.size, 6))
        tracks.add_many(some, np.full(some.size, t), st)
        for rec in (fast, ref):
            rec.sample_many(some, np.full(some.size, t), st, tick.t0, np.full(some.size, t))
        fast.metrics(tracks, sc, tick.ctl, tick.t0, tick.tau0, tick.t_first)
        ref.metrics(tracks, sc, _NumpyCtl(tick.ctl), tick.t0, tick.tau0, tick.t_first)
    assert len(fast._t) > 3
    for name in ("_t", "_ef", "_ev", "_ez", "_rec_t"):
        assert same(getattr(fast, name), getattr(ref, name)), name
    assert same(np.stack(fast._rec_s), np.stack(ref._rec_s))
    assert fast.viol.counts == ref.viol.counts and fast.viol.worst == ref.viol.worst
