"""TIMESYNC answers taken in arrays (issue 12, session 15).

A TIMESYNC round answers from every vehicle in one receive; the batched path feeds the
answers in line with their link's estimate to the link table's estimators
(:class:`gcs.core.timesync.OffsetBank`) in one numpy pass and leaves the rest (first
answers, outliers, jumps, reboots, duplicates) to the link. Oracles: the estimator object
(:class:`OffsetEstimator`) for the bank, the awaited-requests dict the links kept before
for the table's columns, and the per-link path with the old objects (an
``OffsetEstimator`` and a plain ``RebootDetector`` per link, every answer through
:meth:`VehicleLink.handle`) for the batched receive: the same offsets, round trips, jumps,
windows, verdicts, refusals, reboots, resets and samples, to the bit, after every flush.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_rxbatch import ADDR, OTHER, B, _Clock, _Fleet

from gcs.core.timesync import OffsetBank, OffsetEstimator
from gcs.service.plausibility import RebootDetector
from gcs.service.rxbatch import compiled_kernels
from gcs.service.rxtable import LinkTable
from protocol.codec import Encoder
from protocol.messages import LocalPositionNed, Timesync
from protocol.udp import Datagram


def _est_view(e) -> str:
    """An estimator's whole visible state (repr: NaN equal to NaN, -0.0 told from 0.0)."""
    return repr(
        (
            e.ready,
            float(e.offset).hex() if e.ready else None,
            float(e.rtt).hex() if e.ready else None,
            e.jumps,
            [(float(a).hex(), float(b).hex()) for a, b in e._samples],
        )
    )


def _kernel(compiled: bool):
    if not compiled:
        return None
    jit = compiled_kernels()
    if jit is None:
        pytest.skip("numba is not importable here")
    return jit.offsets_add


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("seed", range(10))
def test_the_bank_is_the_estimator_to_the_bit(seed, compiled):
    """Exchanges for random subsets of rows, in one pass (``add_many``, numpy or
    compiled) or one by one (``row(k).add``), against one :class:`OffsetEstimator` per
    row: queueing jitter, ties, clock steps (the window restarts), drift (the bounds
    disagree), negative round trips, non-finite times (the window turns
    order-dependent), resets."""
    kernel = _kernel(compiled)
    rng = np.random.default_rng(seed)
    n, w = 7, int(rng.choice([4, 16]))
    bank = OffsetBank(n, window=w)
    ref = [OffsetEstimator(window=w) for _ in range(n)]
    off = rng.normal(0, 50, n)
    t = 10.0
    kinds = set()
    for _ in range(400):
        t += 0.2
        rows = np.flatnonzero(rng.random(n) < 0.7)
        sent, remote, recv = [], [], []
        for k in rows.tolist():
            u = rng.random()
            if u < 0.03:
                off[k] += float(rng.choice([0.3, -2.0, 40.0]))  # a step
            off[k] += 1e-4  # drift
            rtt = float(rng.choice([0.004, 0.004, 0.01, 0.05, 0.12]))
            up = rtt * float(rng.choice([0.5, 0.2, 0.9]))
            s, r = t - rtt, t
            rem = s + up + off[k]
            if u > 0.985:
                rem = float(rng.choice([math.nan, math.inf, -math.inf]))
            elif u > 0.97:
                r = s - 0.01  # negative round trip
            sent.append(s)
            remote.append(rem)
            recv.append(r)
        if rng.random() < 0.5:
            bank.add_many(rows, np.array(sent), np.array(remote), np.array(recv), kernel)
            kinds.add("many")
        else:
            for k, s, rem, r in zip(rows.tolist(), sent, remote, recv, strict=True):
                bank.row(k).add(s, rem, r)
            kinds.add("one")
        for k, s, rem, r in zip(rows.tolist(), sent, remote, recv, strict=True):
            ref[k].add(s, rem, r)
        if rng.random() < 0.02:
            k = int(rng.integers(n))
            bank.row(k).reset()
            ref[k].reset()
        for k in range(n):
            assert _est_view(bank.row(k)) == _est_view(ref[k]), k
    assert kinds == {"many", "one"}
    assert sum(e.jumps for e in ref) > 0


def _old_expect(pending: dict, ts1: int, now: float) -> None:
    """VehicleLink.expect_timesync before session 15, verbatim (on a dict)."""
    pending[ts1] = now
    if len(pending) > 32:
        for k in sorted(pending)[:-16]:
            del pending[k]


@pytest.mark.parametrize("seed", range(6))
def test_awaited_requests_are_the_dict_the_links_kept(seed):
    """The table's awaited requests (put one by one or for many links at once, taken by
    answers, trimmed past 32) hold what the links' dicts held."""
    rng = np.random.default_rng(seed)
    n = 5
    tab = LinkTable([B] * n)
    old = [{} for _ in range(n)]
    for step in range(600):
        now = 0.2 * step + float(rng.normal(0, 1e-3))
        ts1 = int(rng.choice([int(now * 1e9), int(rng.integers(-(2**40), 2**40)), 7]))
        u = rng.random()
        if u < 0.3:
            rows = np.flatnonzero(rng.random(n) < 0.8)
            tab.expect_timesync_many(rows, ts1, now)
            for k in rows.tolist():
                _old_expect(old[k], ts1, now)
        elif u < 0.6:
            k = int(rng.integers(n))
            tab.expect_timesync(k, ts1, now)
            _old_expect(old[k], ts1, now)
        else:  # answers: awaited ones, duplicates, unknown ones
            k = int(rng.integers(n))
            keys = list(old[k]) or [ts1]
            q = int(rng.choice(keys)) if rng.random() < 0.8 else ts1 + 1
            assert tab.pop_timesync(k, q) == old[k].pop(q, None)
        for k in range(n):
            assert tab.pending_timesync(k) == old[k]
    assert max(len(p) for p in old) >= 16


# --- the batched receive against the per-link path -------------------------------------


def _fleets(n: int):
    """The oracle (every datagram through its link, the old estimator and detector
    objects), the batched path, and the batched path compiled where numba is."""
    kernels = compiled_kernels()
    clocks = [_Clock() for _ in range(3)]
    fleets = [
        _Fleet(n, clocks[0], batched=False),
        _Fleet(n, clocks[1], batched=True),
        _Fleet(n, clocks[2], batched=True, jit=kernels),
    ]
    for lk in fleets[0].links:  # the per-link objects, as before session 15
        est = OffsetEstimator()
        est.add(99.0, 99.0 + 7.0 + 0.005, 99.01)  # as _Fleet placed it
        lk.timesync = est
        lk.reboot = RebootDetector(B)
        lk.publish_placement()
        assert not fleets[0].table.ts_banked[lk.row]
    for f in fleets[1:]:
        assert f.table.ts_banked.all()
    return clocks, fleets if kernels is not None else fleets[:2]


def _view(f: _Fleet) -> list:
    per, foreign, junk, got = f.figures()
    ts = [
        (
            _est_view(lk.timesync),
            sorted(lk._ts_pending.items()),
            lk.reboot._pending,
            lk.reboot.reboots,
            lk.reboot_times,
            lk.home_open,
            lk.home_wanted,
            lk._clock_run,
            lk._last_good_t,
            float(f.table.offset[lk.row]).hex(),
        )
        for lk in f.links
    ]
    return [per, foreign, junk, got, repr(ts)]


def _rounds(seed: int, n: int, rounds: int):
    """Per round: the request's time, then flushes (arrival time, datagrams) of the
    vehicles' answers (and sometimes positions): in line with jitter, late (an older
    request), duplicated, hostile (tc1 0, unknown ts1, absurd tc1, from another address,
    beside a position), clock steps, reboots (the boot clock restarts: the positions
    then disagree), a vehicle silent for rounds that comes back."""
    rng = np.random.default_rng(seed)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    off = np.full(n, 7.0)  # vehicle boot clock − service clock, s
    silent = np.zeros(n, dtype=np.int64)
    asked: list[int] = []
    out = []
    t = 100.0
    for _ in range(rounds):
        t += float(rng.choice([0.2, 2.0]))
        ts1 = int(t * 1e9)
        asked.append(ts1)
        flushes = []
        arrive = t
        for _ in range(int(rng.integers(1, 3))):
            arrive += float(rng.uniform(0.003, 0.06))
            batch = []
            for k in range(n):
                if silent[k]:
                    continue
                u = rng.random()
                if u < 0.005:
                    silent[k] = int(rng.integers(3, 40))  # gone for a while
                    off[k] -= float(rng.uniform(20, 200))  # and rebooted
                    continue
                if u < 0.012:
                    off[k] -= float(rng.uniform(5, 60))  # a reboot
                elif u < 0.025:
                    off[k] += float(rng.choice([0.08, 0.3, 1.5, 5.0]))  # a clock step
                up = (arrive - t) * float(rng.uniform(0.1, 0.9))
                q = ts1 if rng.random() < 0.85 else int(rng.choice(asked[-6:]))  # late
                tc1 = int((t + up + off[k]) * 1e9)
                v = rng.random()
                src = ADDR
                if v < 0.02:
                    tc1 = 0
                elif v < 0.04:
                    q += 1  # an answer to nothing asked
                elif v < 0.06:
                    tc1 = int(rng.choice([2**62, -(2**62), 1]))  # absurd clocks
                elif v < 0.08:
                    src = OTHER  # an injector
                elif v < 0.10:
                    tc1 += int(rng.choice([3, -3])) * 10**9  # an outlier
                frames = [enc[k].encode(Timesync(tc1=tc1, ts1=q))]
                if rng.random() < 0.05:  # a duplicate in the same datagram
                    frames.append(frames[0])
                if rng.random() < 0.5:  # the vehicle's position, stamped on its clock
                    ms = max(0, int((arrive + off[k] - 0.01) * 1000))
                    pos = enc[k].encode(LocalPositionNed(ms, float(k), 0.0, -1.0))
                    if rng.random() < 0.2:
                        frames.append(pos)  # beside the answer: a per-frame datagram
                    else:
                        batch.append(Datagram(0, pos, ADDR))
                batch.append(Datagram(0, b"".join(frames), src))
                if rng.random() < 0.04:  # the datagram again
                    batch.append(batch[-1])
            rng.shuffle(batch)
            flushes.append((arrive, batch))
        silent[silent > 0] -= 1
        out.append((t, ts1, flushes))
    return out


@pytest.mark.timeout(240)
@pytest.mark.parametrize("seed", range(8))
def test_batched_answers_leave_the_links_as_the_per_link_path(seed):
    n = 12
    clocks, fleets = _fleets(n)
    takes = _count_takes(fleets[1])
    answers = 0
    for t, ts1, flushes in _rounds(seed, n, 160):
        for c in clocks:
            c.t = t
        for f in fleets:
            for lk in f.links:
                lk.expect_timesync(ts1, t)
        for arrive, batch in flushes:
            answers += len(batch)
            for c in clocks:
                c.t = arrive
            for f in fleets:
                f.receive(batch)
            ref = _view(fleets[0])
            for f in fleets[1:]:
                assert _view(f) == ref
    o = fleets[0].links
    # the branches were taken: reboots, resyncs, refused answers, jumps
    assert sum(len(lk.reboot_times) for lk in o) > 0
    assert sum(lk.rejected.get("timesync", 0) for lk in o) > 0
    assert sum(lk.timesync.jumps for lk in o) > 0
    assert sum(lk.resyncs for lk in o) > 0
    for f in fleets[1:]:  # and most answers in arrays (a quarter of the datagrams: the
        # rest are positions, answers beside them, duplicates, answers to nothing asked,
        # outliers: those by the link)
        assert f.rx.timesync_batched > 0.25 * answers
        assert f.rx.timesync_batched > takes[0]


def _count_takes(f: _Fleet) -> list[int]:
    seen = [0]
    for lk in f.links:

        def take(tc1, ts1, now, _take=lk.take_timesync):
            seen[0] += 1
            return _take(tc1, ts1, now)

        lk.take_timesync = take
    return seen


def test_a_round_of_in_line_answers_takes_no_link_call():
    """Every vehicle's in-line answer in one receive: all in arrays (a regression to one
    link call per answer fails this), the estimates moved as the estimator's would."""
    n = 40
    clock = _Clock()
    f = _Fleet(n, clock, batched=True)
    takes = _count_takes(f)
    ref = []
    for _ in f.links:
        e = OffsetEstimator()
        e.add(99.0, 99.0 + 7.0 + 0.005, 99.01)
        ref.append(e)
    for r in range(5):
        t = 101.0 + 2.0 * r
        ts1 = int(t * 1e9)
        f.table.expect_timesync_many(np.arange(n), ts1, t)
        clock.t = t + 0.01
        batch = []
        for k in range(n):
            tc1 = int((t + 0.004 + 7.0 + 1e-4 * k) * 1e9)
            batch.append(Datagram(0, Encoder(k + 1, 1).encode(Timesync(tc1=tc1, ts1=ts1)), ADDR))
            ref[k].add(t, tc1 * 1e-9, clock.t)
        f.receive(batch)
        for k, lk in enumerate(f.links):
            assert _est_view(lk.timesync) == _est_view(ref[k])
            assert f.table.offset[k] == ref[k].offset
            assert lk._ts_pending == {}
    assert takes[0] == 0
    assert f.rx.timesync_batched == 5 * n
