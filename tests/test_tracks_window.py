"""The sample store's sliding window (issue 12) gives every reader what the store that
moved every sample each fleet step gave (tests/tracks_oracle.py's
:class:`OldTrackStore`), to the bit:

* the same arrays (``times``, ``states``, ``count``, the newest column and the counters)
  and the same :meth:`TrackStore.read` results after every operation of a random stream:
  fleet steps in order (the window slides), fleet steps in parts with no read between
  them (the deferred shifts), fleet steps with late, duplicate and NaN
  times, batches of some vehicles, single samples (in order, late, duplicate, older than
  every one kept, NaN), resets and ``drop_after``, through many compactions (small
  ``slack``), also of the compiled reads (:func:`gcs.core.kernels.replay.track_reads`);
* the same references, setpoint checks, reference history and lag estimates of whole
  :class:`ControlTick` steps, numpy and numba;
* an array taken before a fleet step is read-only after it (a write through it raises),
  and the window is C-contiguous, as the compiled kernels' signatures expect.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from tracks_oracle import OldTrackStore

from gcs.core.tracks import TrackStore
from gcs.mission.synthetic import synthetic
from gcs.service.tick import ControlTick

DT = 0.02


def bits(a) -> np.ndarray:
    """The bytes of ``a`` (NaN payloads and −0.0 included)."""
    a = np.ascontiguousarray(a)
    return a.view(np.uint8).reshape(-1)


def assert_same_bits(a, b, what) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, what
    assert np.array_equal(bits(a), bits(b)), what


def assert_same_store(new: TrackStore, old: OldTrackStore, what) -> None:
    for name in ("times", "states", "count", "latest_time"):
        assert_same_bits(getattr(new, name), getattr(old, name), (what, name))
    assert_same_bits(new.latest_state(), old.latest_state(), (what, "latest_state"))
    assert (new.late, new.duplicates, new.unordered) == (old.late, old.duplicates, old.unordered)
    for arr in (new.times, new.states):  # what the compiled kernels are typed on
        assert arr.flags.c_contiguous and arr.flags.aligned and arr.flags.writeable, what


def _read_rows(rng, new, old, t_top: float):
    """Random (who, at): past the newest samples, among them, before the oldest, ±inf,
    NaN, and vehicles never heard."""
    n, d = new.n, new.depth
    e = int(rng.integers(1, 3 * n + 2))
    who = rng.integers(0, n, e).astype(np.intp)
    kind = rng.integers(0, 6, e)
    at = np.where(
        kind == 0,
        t_top + rng.uniform(0, 0.1, e),
        np.where(
            kind == 1,
            t_top - rng.uniform(0, d * DT, e),
            np.where(kind == 2, t_top - 10 * d * DT, np.where(kind == 3, np.inf, -np.inf)),
        ),
    )
    at[kind == 5] = rng.choice([np.nan, t_top - DT * rng.integers(0, d)], int((kind == 5).sum()))
    return who, at


def _compare_reads(rng, new, old, t_top: float, jit) -> None:
    who, at = _read_rows(rng, new, old, t_top)
    every = np.arange(new.n)
    cases = [(who, at), (every, np.full(new.n, t_top + 0.01))]  # the general, the present
    with np.errstate(all="ignore"):
        for w, a in cases:
            got, want = new.read(w, a.copy()), old.read(w, a.copy())
            assert_same_bits(got[0], want[0], "read states")
            assert_same_bits(got[1], want[1], "read times")
            if jit is not None:
                outs = []
                for s in (new, old):
                    out = np.full((w.shape[0], 6), 7.0)
                    rows = np.arange(w.shape[0])
                    jit.track_reads(
                        s.times, s.states, s.count, s.unordered, s.TAIL, w, a, rows, out
                    )
                    outs.append(out)
                assert_same_bits(outs[0], outs[1], "compiled reads")


def _stream(seed: int, jit) -> int:
    """A random sample stream through both stores, compared after every operation;
    returns how many compactions the new store made."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 25))
    depth = int(rng.choice([2, 3, 8, 9, 12, 64]))  # TrackStore.TAIL = 8: both read paths
    slack = int(rng.choice([1, 2, 5, 37]))
    nan_from = 220 if seed % 3 == 0 else 10**9  # a NaN time makes every read count all
    new, old = TrackStore(n, depth, slack=slack), OldTrackStore(n, depth)
    top = np.full(n, 10.0)  # every vehicle's newest time in order
    for step in range(300):
        op = rng.random()
        if op < 0.25:  # a fleet step in parts (several batches a step), with no read
            # between them (the store defers their shifts): sometimes a part missing (a
            # silent vehicle), sometimes some vehicles' next sample before the rest
            order = rng.permutation(n)
            cuts = np.sort(rng.choice(np.arange(1, n + 1), int(rng.integers(1, 4))))
            parts = np.split(order, cuts)
            if rng.random() < 0.3 and len(parts) > 1:
                parts = parts[:-1]
            if rng.random() < 0.3:
                parts.append(order[: int(rng.integers(1, n + 1))])
            for rows in parts:
                if not rows.size:
                    continue
                top[rows] = top[rows] + DT
                st = rng.normal(0, 9, (rows.size, 6))
                new.add_many(rows, top[rows].copy(), st)
                old.add_many(rows, top[rows].copy(), st)
        elif op < 0.55:  # a fleet step: every vehicle, in order, newer (the window slides)
            top = top + DT
            st = rng.normal(0, 9, (n, 6))
            new.add_many(np.arange(n), top, st)
            old.add_many(np.arange(n), top, st)
        elif op < 0.65:  # a fleet step with late and duplicate times (and NaN)
            choices = [DT, 0.0, -DT, -3 * DT, -100.0]
            tt = top + rng.choice(choices, size=n, p=[0.6, 0.15, 0.1, 0.1, 0.05])
            top = np.maximum(top, tt)
            if step >= nan_from:
                tt[rng.random(n) < 0.1] = np.nan
            st = rng.normal(0, 9, (n, 6))
            new.add_many(np.arange(n), tt, st)
            old.add_many(np.arange(n), tt, st)
        elif op < 0.78:  # a batch of some vehicles, in any order
            rows = rng.permutation(n)[: int(rng.integers(1, n + 1))]
            tt = top[rows] + rng.choice([DT, 0.0, -DT], size=rows.size, p=[0.8, 0.1, 0.1])
            top[rows] = np.maximum(top[rows], tt)
            st = rng.normal(0, 9, (rows.size, 6))
            new.add_many(rows, tt, st)
            old.add_many(rows, tt, st)
        elif op < 0.9:  # one sample: in order, late, duplicate, older than all, NaN
            i = int(rng.integers(0, n))
            ti = float(top[i] + rng.choice([DT, -DT / 2, 0.0, -1e3]))
            top[i] = max(top[i], ti)
            if step >= nan_from and rng.random() < 0.2:
                ti = float("nan")
            s = rng.normal(0, 9, 6)
            assert new.add(i, ti, s) == old.add(i, ti, s)
        elif op < 0.94:
            i = int(rng.integers(0, n))
            new.reset(i)
            old.reset(i)
        else:  # a clock restart: the samples after some time go
            i = int(rng.integers(0, n))
            cut = float(top[i] - DT * rng.integers(0, depth + 2))
            assert new.drop_after(i, cut) == old.drop_after(i, cut)
            top[i] = cut
        assert_same_store(new, old, (seed, step))
        _compare_reads(rng, new, old, float(top.max()), jit if step % 10 == 0 else None)
    return new.compactions


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(12))
def test_stream_reads_as_the_old_store(seed: int) -> None:
    compactions = _stream(seed, None)
    assert compactions >= 2  # the window went round more than once


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", range(3))
def test_stream_compiled_reads_as_the_old_store(seed: int) -> None:
    pytest.importorskip("numba")
    from gcs.core.kernels import replay

    assert _stream(seed, replay) >= 2


@pytest.mark.timeout(60)
def test_an_array_taken_before_a_fleet_step_is_read_only_after_it() -> None:
    tracks = TrackStore(3, 4, slack=2)
    rows = np.arange(3)
    for k in range(8):  # through compactions too
        before_t, before_s = tracks.times, tracks.states
        tracks.add_many(rows, np.full(3, 1.0 + k), np.full((3, 6), float(k)))
        with pytest.raises(ValueError, match="read-only"):
            before_t[0, -1] = 0.0
        with pytest.raises(ValueError, match="read-only"):
            before_s[0, -1] = 0.0
        assert tracks.times.flags.writeable and tracks.states.flags.writeable
        assert (tracks.latest_time == 1.0 + k).all() and (tracks.latest_state() == k).all()
    assert tracks.compactions == 2
    with pytest.raises(AttributeError):
        tracks.times = np.zeros((3, 4))  # the window is the store's to move
    # a batch of some vehicles, a single sample or a reset moves no window
    same_t = tracks.times
    tracks.add_many(np.array([0, 2]), np.array([9.0, 9.0]), np.zeros((2, 6)))
    tracks.add(1, 9.5, np.zeros(6))
    tracks.reset(1)
    assert tracks.times is same_t and same_t.flags.writeable


@pytest.mark.timeout(60)
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_store_slides_on_its_own_buffers(how: str) -> None:
    rng = np.random.default_rng(3)
    n = 5
    new, old = TrackStore(n, 4, slack=3), OldTrackStore(n, 4)
    rows = np.arange(n)

    def step(k: int) -> None:
        st = rng.normal(0, 9, (n, 6))
        for s in (new, old):
            s.add_many(rows, np.full(n, 1.0 + k), st)

    for k in range(5):
        step(k)
    dup = copy.deepcopy if how == "deepcopy" else lambda s: pickle.loads(pickle.dumps(s))
    new, old, was = dup(new), dup(old), new
    frozen = was.times.copy()
    for s in (new, old):  # writes into the copy's window before it slides
        s.add(2, 4.5, np.ones(6))
        s.reset(3)
    for k in range(5, 14):  # through compactions of the copy
        step(k)
        assert_same_store(new, old, k)
    assert new.compactions >= 3 and np.array_equal(was.times, frozen)  # the original kept


def _fly(store, kernels: str, n: int, ticks: int, seed: int):
    """ControlTick steps on tracks ``store`` fed every step (mostly the whole fleet in
    order; some steps lose samples, resend one late, repeat one, or reset a vehicle)."""
    rng = np.random.default_rng(seed)
    sc = synthetic(n, "ring", duration=3600.0, dt=DT)
    tracks = store(n)
    tick = ControlTick(sc, tracks, [], kernels=kernels)
    rows = np.arange(n)
    state = sc.initial_state.astype(float).copy()
    t = 100.0
    for _ in range(40):
        state[:, :3] += state[:, 3:] * DT
        tracks.add_many(rows, np.full(n, t), state)
        t += DT
    tick.engaged[:] = True
    tick.hold(t)
    tick.take_over(t, 0.0)
    out = []
    home_up = np.zeros(n)
    for k in range(ticks):
        sample = tick.predict(t)
        sample = sample + rng.normal(0.0, 0.05, sample.shape)  # a plant off the model
        if k % 7 == 3:  # a few samples lost
            some = rows[rng.random(n) < 0.8]
            tracks.add_many(some, np.full(some.size, t), sample[some])
        else:
            tracks.add_many(rows, np.full(n, t), sample)
        if k % 5 == 1:  # one of the previous step's, late; one repeated
            i = int(rng.integers(0, n))
            tracks.add(i, t - DT / 2, sample[i])
            tracks.add(int(rng.integers(0, n)), t, sample[i])
        if k == 17:  # a vehicle's clock restarted: its newest samples go
            tracks.drop_after(4, t - 3 * DT)
        if k == 23:
            tracks.reset(6)
        t += DT
        alive = np.ones(n, dtype=bool)
        alive[rng.integers(0, n)] = False
        refs = tick.step(t, alive)
        refs, ok = tick.guarded(t, refs, home_up, alive)
        out.append(
            (refs.copy(), ok.copy(), tick.at.copy(), tick.lag.lag.copy(), tick.sent.refs.copy())
        )
        out.append((tracks.times.copy(), tracks.states.copy(), tracks.count.copy()))
    return out, tracks


@pytest.mark.timeout(300)
@pytest.mark.parametrize("kernels", ["numpy", "numba"])
def test_tick_on_the_window_is_the_tick_on_the_old_store(kernels: str) -> None:
    if kernels == "numba":
        pytest.importorskip("numba")
    got, tracks = _fly(lambda n: TrackStore(n, slack=3), kernels, 30, 60, 0)
    want, _ = _fly(OldTrackStore, kernels, 30, 60, 0)
    assert tracks.compactions >= 20
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        for x, y in zip(g, w, strict=True):
            assert_same_bits(x, y, k)
