"""The compiled proof that sample pairs change no violation count
(gcs.core.kernels.pairs.pairs_quiet, issue 12) is sound: wherever it answers (a count of
|Δv|/Δt exceedances, ≥ 0), numpy's ViolationCounter.update_pairs changes no count and no
worst value, and adds exactly that many to total_accel_over; and a Recorder with a numba
controller keeps the numpy recorder's violation record on pairs near and over every
limit."""

from __future__ import annotations

import copy

import numpy as np
import pytest

pytest.importorskip("numba")

from gcs.core.kernels import pairs
from gcs.core.metrics import ViolationCounter
from gcs.core.scenario import Limits
from gcs.service.recorder import Recorder

LIM = Limits(10.0, 30.0, -5.0, 4.0, -0.5, 0.6, -3.0, 2.0, -4.0, 4.0)
DT = 0.02


def _pairs(rng, m, scale):
    """Pairs with speeds, turns, climbs and accelerations from well inside the limits to
    past them (``scale`` 1: up to the limits' edges), a few NaN or tiny-Δt pairs."""
    ang = rng.uniform(-np.pi, np.pi, m)
    sp0 = rng.uniform(0.0, 35.0, m) if scale > 1 else rng.uniform(11.0, 29.0, m)
    turn = rng.uniform(-1, 1, m) * 0.5 * DT * scale
    dsp = rng.uniform(-1, 1, m) * 4.0 * DT * scale
    prev = np.zeros((m, 6))
    prev[:, 3], prev[:, 4] = sp0 * np.cos(ang), sp0 * np.sin(ang)
    prev[:, 5] = rng.uniform(-2.5, 1.8, m)
    nxt = prev.copy()
    sp1 = sp0 + dsp
    nxt[:, 3], nxt[:, 4] = sp1 * np.cos(ang + turn), sp1 * np.sin(ang + turn)
    nxt[:, 5] = np.clip(prev[:, 5] + rng.uniform(-1, 1, m) * 3.9 * DT * scale, -3.5, 2.5)
    dt = np.full(m, DT)
    if scale > 1:
        nxt[rng.random(m) < 0.01, 3] = np.nan
        dt[rng.random(m) < 0.01] = 1e-7
    return prev, nxt, dt


def _args(v):
    lim = v.limits
    return (
        lim.v_min, lim.v_max, lim.a_min, lim.a_max, lim.omega_min, lim.omega_max,
        lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, v.min_speed_for_heading,
        max(abs(lim.a_min), abs(lim.a_max)) * (1 + v.tol),
    )  # fmt: skip


@pytest.mark.parametrize("scale", [0.5, 0.99, 1.2, 3.0])
def test_a_proven_block_changes_nothing_but_the_accel_count(scale):
    answered = unproven = 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        prev, nxt, dt = _pairs(rng, int(rng.integers(1, 40)), scale)
        v = ViolationCounter(LIM, DT)
        v.worst = {k: float(rng.choice([0.0, rng.uniform(0, 0.1)])) for k in v.worst}
        v.total_accel_over = 3
        before = copy.deepcopy(v)
        got = pairs.pairs_quiet(prev, nxt, dt, *_args(v))
        v.update_pairs(prev, nxt, dt)
        if got < 0:
            unproven += 1
            continue
        answered += 1
        assert v.counts == before.counts, seed
        assert v.worst == before.worst, seed
        assert v.total_accel_over == before.total_accel_over + got, seed
    if scale <= 1.0:  # inside the limits: mostly proven
        assert answered > 100
    else:  # over them: never proven where numpy counts
        assert unproven > 100


@pytest.mark.parametrize(
    "crossed", ["speed_hi", "speed_lo", "climb", "accel", "decel", "turn", "climb_accel", "nan"]
)
def test_each_limit_crossed_alone_is_not_proven(crossed):
    """Pairs inside every limit with one pair past one of them: numpy counts it, so the
    proof must not answer."""
    for seed in range(20):
        rng = np.random.default_rng(seed)
        prev, nxt, dt = _pairs(rng, 20, 0.5)
        v = ViolationCounter(LIM, DT)
        assert pairs.pairs_quiet(prev, nxt, dt, *_args(v)) >= 0, seed
        i = int(rng.integers(20))
        sp = np.hypot(prev[i, 3], prev[i, 4])
        u = prev[i, 3:5] / sp
        if crossed == "speed_hi":
            nxt[i, 3:5] = u * 30.5
            prev[i, 3:5] = u * 30.45
        elif crossed == "speed_lo":
            nxt[i, 3:5] = u * 9.5
            prev[i, 3:5] = u * 9.55
        elif crossed == "climb":
            prev[i, 5] = nxt[i, 5] = 2.05
        elif crossed == "accel":
            nxt[i, 3:5] = u * (sp + 4.2 * DT)
        elif crossed == "decel":
            nxt[i, 3:5] = u * (sp - 5.2 * DT)
        elif crossed == "turn":
            w = 0.65 * DT
            c, s_ = np.cos(w), np.sin(w)
            nxt[i, 3:5] = (c * prev[i, 3] - s_ * prev[i, 4], s_ * prev[i, 3] + c * prev[i, 4])
        elif crossed == "climb_accel":
            nxt[i, 5] = prev[i, 5] + 4.2 * DT
        else:
            nxt[i, 4] = np.nan
        before = copy.deepcopy(v)
        v.update_pairs(prev, nxt, dt)
        if crossed != "nan":
            assert v.counts != before.counts or v.worst != before.worst, seed
        assert pairs.pairs_quiet(prev, nxt, dt, *_args(v)) == -1, seed


@pytest.mark.timeout(300)
def test_the_recorders_violations_with_numba_are_numpys():
    """Recorder.metrics with a numba controller (the pairs' proof first) and with numpy
    (update_pairs every point) on a flight whose samples sometimes jump past the limits:
    the same counts, worst values, |Δv| exceedances and series."""
    from test_tick_fastpaths import _fly, _NumpyCtl

    from gcs.service.tick import ControlTick

    n = 80
    _, tick = _fly(ControlTick, "numba", n, 4, 5)
    assert tick.ctl.kernels.jit is not None
    rng = np.random.default_rng(5)
    sc = tick.scenario
    fast, ref = Recorder(sc.limits, DT, n, 0.1), Recorder(sc.limits, DT, n, 0.1)
    tracks = tick.tracks
    t = float(np.nanmax(np.where(np.isfinite(tracks.latest_time), tracks.latest_time, np.nan)))
    rows = np.arange(n)
    t_start = t
    proven = []
    real = Recorder._pairs_quiet

    def spy(self):
        proven.append(real(self))
        return proven[-1]

    for k in range(40):
        t += DT
        some = rows[rng.random(n) < 0.9]
        # a fleet turning gently at 20 m/s, climbing at 1 m/s; every fifth step a jump:
        # speed, turn, climb and accelerations past their limits
        head = 0.3 * (t - t_start) + rows[some] * 0.1
        st = np.zeros((some.size, 6))
        st[:, 0], st[:, 1] = rows[some] * 50.0, 20.0 * (t - t_start)
        st[:, 2] = 50.0 + (t - t_start)
        st[:, 3], st[:, 4], st[:, 5] = 20.0 * np.cos(head), 20.0 * np.sin(head), 1.0
        if k % 5 == 3:
            st = st + rng.normal(0.0, 3.0, st.shape)
        tracks.add_many(some, np.full(some.size, t), st)
        for rec in (fast, ref):
            rec.sample_many(some, np.full(some.size, t), st, tick.t0, np.full(some.size, t))
        if k % 2:
            Recorder._pairs_quiet = spy
            try:
                fast.metrics(tracks, sc, tick.ctl, tick.t0, tick.tau0, tick.t_first)
            finally:
                Recorder._pairs_quiet = real
            ref.metrics(tracks, sc, _NumpyCtl(tick.ctl), tick.t0, tick.tau0, tick.t_first)
            assert fast.viol.counts == ref.viol.counts, k
            assert fast.viol.worst == ref.viol.worst, k
            assert fast.viol.total_accel_over == ref.viol.total_accel_over, k
    assert sum(ref.viol.counts.values()) > 0
    assert -1 in proven and any(p >= 0 for p in proven)  # both ways taken
    for name in ("_t", "_ef", "_ev", "_ez"):
        assert getattr(fast, name) == getattr(ref, name), name
