"""The pure fault models of :mod:`protocol.faults`: no sockets, no clock."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcbase import delays
from fcbase.errors import ConfigError, FormationError
from protocol import faults as fm
from protocol.faults import Channel, DirectionFaults, FaultModel, GilbertElliott, Jitter

N = 20_000


def arrivals(n: int = N, dt: float = 0.001) -> np.ndarray:
    return np.arange(n) * dt


def run_channel(ch: Channel, times: np.ndarray) -> list[tuple[float, bytes]]:
    """Send one packet per time (payload = its index), drain, return (deliver_time, payload)."""
    out: list[tuple[float, bytes]] = []
    for i, t in enumerate(times):
        ch.send(float(t), i.to_bytes(4, "big"))
        nd = ch.next_due()
        while nd is not None and nd <= t:
            out.extend((nd, p) for p in ch.pop_due(nd))
            nd = ch.next_due()
    while (nd := ch.next_due()) is not None:
        out.extend((nd, p) for p in ch.pop_due(nd))
    return out


def index(payload: bytes) -> int:
    return int.from_bytes(payload, "big")


def binomial_ok(k: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


# -- purity ------------------------------------------------------------------------------
@pytest.mark.parametrize("module", [fm, delays])
def test_faults_module_is_pure(module):
    tree = ast.parse(Path(module.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
    forbidden = {"asyncio", "socket", "time", "selectors", "threading", "os", "io", "pathlib"}
    assert not imported & forbidden
    assert imported <= {
        "__future__",
        "bisect",
        "heapq",
        "math",
        "collections.abc",
        "dataclasses",
        "typing",
        "numpy",
        "fcbase.errors",
        "fcbase.delays",
    }


# -- delay models ------------------------------------------------------------------------
def test_constant_delay_is_exact():
    out = run_channel(Channel(DirectionFaults(delay=fm.constant(0.05))), arrivals(1000))
    assert [index(p) for _, p in out] == list(range(1000))
    for d, p in out:
        assert d == pytest.approx(index(p) * 0.001 + 0.05, abs=1e-12)


def test_sinusoid_values():
    m = FaultModel(DirectionFaults(delay=fm.sinusoid(0.08, 0.5, 2.0)))
    for t in (0.0, 0.3, 1.7, 12.25):
        ((deliver, _),) = m.process(t, b"")
        assert deliver - t == pytest.approx(0.04 * (1 + math.sin(math.pi * t + 2.0)), abs=1e-12)
    s = m.stats.delay
    assert 0 <= s.min <= s.max <= 0.08


def test_sinusoid_spans_its_bound_over_a_period():
    m = FaultModel(DirectionFaults(delay=fm.sinusoid(0.08, 1.0, 0.0)))
    ds = [m.process(t, b"")[0][0] - t for t in np.linspace(0, 1, 1001)]
    assert min(ds) == pytest.approx(0.0, abs=1e-9)
    assert max(ds) == pytest.approx(0.08, abs=1e-9)


def delays_of(model: FaultModel, times: np.ndarray) -> np.ndarray:
    return np.array([model.process(float(t), b"")[0][0] - t for t in times])


def test_random_delay_bounded_smooth_and_seeded():
    spec = DirectionFaults(delay=fm.random(0.07, 0.1))
    times = np.linspace(0, 250, 25_001)  # crosses two knot blocks (1024 knots = 102.4 s)
    a = delays_of(FaultModel(spec, seed=3, link=2), times)
    assert a.min() >= 0 and a.max() <= 0.07
    assert a.max() - a.min() > 0.05  # it does move
    slope = np.abs(np.diff(a)) / np.diff(times)
    assert slope.max() <= 0.07 / 0.1 + 1e-6  # continuous, also across block boundaries
    np.testing.assert_array_equal(a, delays_of(FaultModel(spec, seed=3, link=2), times))
    assert not np.array_equal(a, delays_of(FaultModel(spec, seed=4, link=2), times))
    assert not np.array_equal(a, delays_of(FaultModel(spec, seed=3, link=1), times))
    up = FaultModel(spec, seed=3, link=2, direction=fm.UPLINK)
    assert not np.array_equal(a, delays_of(up, times))


def test_random_delay_with_its_own_seed_is_the_same_on_every_link():
    spec = DirectionFaults(delay=fm.random(0.07, 0.1, seed=11))
    times = np.linspace(0, 5, 101)
    np.testing.assert_array_equal(
        delays_of(FaultModel(spec, seed=0, link=1), times),
        delays_of(FaultModel(spec, seed=9, link=4, direction=fm.UPLINK), times),
    )


def test_random_delay_knots_are_uniform_on_the_bound():
    m = FaultModel(DirectionFaults(delay=fm.random(0.1, 0.1)), seed=1)
    knots = delays_of(m, np.arange(5000) * 0.1)  # exactly at knots
    assert knots.mean() == pytest.approx(0.05, abs=0.003)
    assert knots.std() == pytest.approx(0.1 / math.sqrt(12), abs=0.003)


def test_trace_interpolates_holds_and_loops():
    tr = fm.trace([0.0, 1.0, 3.0], [0.01, 0.03, 0.01])
    m = FaultModel(DirectionFaults(delay=tr))
    got = delays_of(m, np.array([-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 10.0]))
    np.testing.assert_allclose(got, [0.01, 0.01, 0.02, 0.03, 0.02, 0.01, 0.01], atol=1e-12)
    looped = FaultModel(DirectionFaults(delay=fm.trace([0.0, 1.0, 3.0], [0.01, 0.03, 0.01], True)))
    np.testing.assert_allclose(
        delays_of(looped, np.array([3.5, 4.0, 6.5, 7.0])), [0.02, 0.03, 0.02, 0.03], atol=1e-12
    )


def test_uniform_delay_is_iid_in_range():
    m = FaultModel(DirectionFaults(delay=fm.uniform(0.02, 0.04)), seed=5)
    d = delays_of(m, arrivals(N))
    assert d.min() >= 0.02 and d.max() <= 0.04
    assert d.mean() == pytest.approx(0.03, abs=2e-4)
    assert abs(np.corrcoef(d[:-1], d[1:])[0, 1]) < 0.05


@pytest.mark.parametrize(
    "make",
    [
        lambda: fm.constant(-1),
        lambda: fm.sinusoid(0.1, -1),
        lambda: fm.random(0.1, 0),
        lambda: fm.uniform(0.2, 0.1),
        lambda: fm.trace([0, 0], [0.1, 0.1]),
        lambda: fm.trace([0], [-0.1]),
        lambda: fm.trace([], []),
        lambda: DirectionFaults(loss=1.5),
        lambda: DirectionFaults(reorder=0.1),
        lambda: DirectionFaults(outages=((5, 5),)),
        lambda: GilbertElliott(0.1, 0.0),
    ],
)
def test_bad_configuration_is_a_config_error(make):
    with pytest.raises(ConfigError) as info:
        make()
    assert isinstance(info.value, ValueError) and isinstance(info.value, FormationError)


# -- jitter, loss, duplication, reordering, outages -------------------------------------
def test_uniform_jitter():
    m = FaultModel(DirectionFaults(delay=fm.constant(0.01), jitter=Jitter(bound=0.002)))
    d = delays_of(m, arrivals(N))
    assert d.min() >= 0.01 and d.max() <= 0.012
    assert d.mean() == pytest.approx(0.011, abs=3e-5)


def test_normal_jitter_is_truncated_at_zero():
    m = FaultModel(DirectionFaults(jitter=Jitter("normal", std=0.003)), seed=2)
    d = delays_of(m, arrivals(N))
    assert d.min() >= 0
    # half-normal: mean σ·√(2/π)
    assert d.mean() == pytest.approx(0.003 * math.sqrt(2 / math.pi), rel=0.03)


@pytest.mark.parametrize("p", [0.01, 0.1, 0.5])
def test_loss_rate_is_bernoulli(p):
    ch = Channel(DirectionFaults(loss=p), seed=7)
    out = run_channel(ch, arrivals())
    lost = N - len(out)
    assert ch.stats.dropped_loss == lost
    assert binomial_ok(lost, N, p)


def loss_runs(delivered: set[int], n: int) -> list[int]:
    runs, run = [], 0
    for i in range(n):
        if i in delivered:
            if run:
                runs.append(run)
            run = 0
        else:
            run += 1
    return [*runs, run] if run else runs


def test_gilbert_elliott_makes_bursts_of_the_configured_length():
    ge = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25, loss_bad=1.0)
    ch = Channel(DirectionFaults(burst=ge), seed=1)
    delivered = {index(p) for _, p in run_channel(ch, arrivals())}
    runs = loss_runs(delivered, N)
    assert np.mean(runs) == pytest.approx(1 / 0.25, rel=0.12)
    pi_bad = 0.05 / (0.05 + 0.25)
    assert (N - len(delivered)) / N == pytest.approx(pi_bad, rel=0.15)
    # Bernoulli loss at the same rate gives runs of about 1/(1 - p) ≈ 1.2
    bern = Channel(DirectionFaults(loss=pi_bad), seed=1)
    assert np.mean(loss_runs({index(p) for _, p in run_channel(bern, arrivals())}, N)) < 1.4


def test_outage_drops_exactly_the_packets_inside_the_window():
    ch = Channel(DirectionFaults(delay=fm.constant(0.02), outages=((5.0, 7.5), (1.0, 2.0))))
    times = arrivals(10_000)  # 0 .. 9.999 s
    delivered = {index(p) for _, p in run_channel(ch, times)}
    inside = {i for i, t in enumerate(times) if 1.0 <= t < 2.0 or 5.0 <= t < 7.5}
    assert delivered == set(range(len(times))) - inside
    assert ch.stats.dropped_outage == len(inside) == 1000 + 2500
    assert ch.stats.dropped_loss == 0


def test_outage_windows_are_merged():
    f = DirectionFaults(outages=((3, 5), (1, 2), (4, 6)))
    assert f.outages == ((1.0, 2.0), (3.0, 6.0))
    m = FaultModel(f)
    assert [m.in_outage(t) for t in (0.99, 1, 1.99, 2, 3, 5.5, 5.999, 6)] == [
        False,
        True,
        True,
        False,
        True,
        True,
        True,
        False,
    ]


def test_duplication_rate_and_own_delay_draw():
    ch = Channel(DirectionFaults(duplicate=0.1, jitter=Jitter(bound=0.01)), seed=4)
    out = run_channel(ch, arrivals())
    assert ch.stats.duplicated == len(out) - N
    assert binomial_ok(ch.stats.duplicated, N, 0.1)
    by_index: dict[int, list[float]] = {}
    for d, p in out:
        by_index.setdefault(index(p), []).append(d)
    pairs = [ds for ds in by_index.values() if len(ds) == 2]
    assert len(pairs) == ch.stats.duplicated
    assert sum(a != b for a, b in pairs) == len(pairs)  # each copy drew its own jitter


def test_fifo_forbids_reordering():
    spec = dict(delay=fm.uniform(0.0, 0.1))
    free = Channel(DirectionFaults(**spec), seed=1)
    out_free = run_channel(free, arrivals(5000))
    assert free.stats.reordered > 1000
    fifo = Channel(DirectionFaults(**spec, fifo=True), seed=1)
    out = run_channel(fifo, arrivals(5000))
    assert fifo.stats.reordered == 0
    assert [index(p) for _, p in out] == list(range(5000))
    assert len(out_free) == len(out) == 5000


def test_explicit_reordering():
    ch = Channel(DirectionFaults(delay=fm.constant(0.01), reorder=0.1, reorder_extra=0.05), seed=3)
    out = run_channel(ch, arrivals())
    order = [index(p) for _, p in out]
    assert sorted(order) == list(range(N))
    assert order != list(range(N))
    assert binomial_ok(ch.stats.reordered, N, 0.1)
    assert ch.stats.delay.max == pytest.approx(0.06)


def test_scale_multiplies_every_delay():
    base = dict(delay=fm.sinusoid(0.08, 0.5, 1.0), jitter=Jitter(bound=0.004))
    d1 = delays_of(FaultModel(DirectionFaults(**base), seed=2), arrivals(2000))
    d3 = delays_of(FaultModel(DirectionFaults(**base, scale=3.0), seed=2), arrivals(2000))
    np.testing.assert_allclose(d3, 3 * d1, rtol=1e-12, atol=1e-15)


def test_features_draw_from_independent_streams():
    """Switching duplication on does not change which packets are lost."""
    lossy = run_channel(Channel(DirectionFaults(loss=0.2), seed=5), arrivals(5000))
    both = run_channel(Channel(DirectionFaults(loss=0.2, duplicate=0.3), seed=5), arrivals(5000))
    assert {index(p) for _, p in lossy} == {index(p) for _, p in both}


def test_queue_limit_drops_and_counts():
    ch = Channel(DirectionFaults(delay=fm.constant(1.0)), queue_limit=100)
    for i in range(250):
        ch.send(i * 0.001, b"x")
    assert len(ch) == 100
    assert ch.stats.dropped_queue == 150
    assert ch.stats.balanced()


def test_delay_statistics():
    m = FaultModel(DirectionFaults(delay=fm.uniform(0.01, 0.11)), seed=8)
    delays_of(m, arrivals(N))
    s = m.stats.delay.summary()
    assert s.count == N
    assert s.mean == pytest.approx(0.06, abs=1e-3)
    assert s.p50 == pytest.approx(0.06, rel=0.03)
    assert s.p99 == pytest.approx(0.109, rel=0.03)
    assert s.min >= 0.01 and s.max <= 0.11
    const = FaultModel(DirectionFaults(delay=fm.constant(0.08)))
    delays_of(const, arrivals(10))
    assert const.stats.delay.summary().p99 == pytest.approx(0.08, abs=1e-12)


def test_describe_names_every_fault_and_nothing_for_a_clean_link():
    assert DirectionFaults().transparent
    assert DirectionFaults(fifo=True, scale=2.0).transparent
    text = DirectionFaults(
        delay=fm.sinusoid(0.08, 0.5, 2.0),
        jitter=Jitter(bound=0.002),
        loss=0.01,
        burst=GilbertElliott(0.01, 0.5),
        duplicate=0.02,
        reorder=0.03,
        reorder_extra=0.04,
        outages=((20, 30),),
    ).describe()
    for word in ("sinusoid", "jitter", "loss", "Gilbert", "duplicate", "reorder", "[20, 30)"):
        assert word in text


# -- invariants --------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    loss=st.floats(0, 1),
    dup=st.floats(0, 1),
    reorder=st.floats(0, 1),
    fifo=st.booleans(),
    limit=st.integers(1, 50),
    burst=st.booleans(),
    outage=st.tuples(st.floats(0, 0.2), st.floats(0.001, 0.2)),
    seed=st.integers(0, 2**32),
)
def test_accounting_holds_for_any_configuration(
    loss, dup, reorder, fifo, limit, burst, outage, seed
):
    faults = DirectionFaults(
        delay=fm.uniform(0.0, 0.02),
        jitter=Jitter(bound=0.005),
        loss=loss,
        burst=GilbertElliott(0.1, 0.3) if burst else None,
        duplicate=dup,
        reorder=reorder,
        reorder_extra=0.01,
        fifo=fifo,
        outages=((outage[0], outage[0] + outage[1]),),
    )
    ch = Channel(faults, seed=seed, queue_limit=limit)
    times = arrivals(300)
    out = run_channel(ch, times)
    s = ch.stats
    assert s.received == len(times)
    assert s.balanced()
    assert len(out) == s.forwarded == s.delay.count
    assert all(d >= times[index(p)] for d, p in out)
    delivered_times = [d for d, _ in out]
    assert delivered_times == sorted(delivered_times)
    if fifo:
        assert s.reordered == 0
