"""The garbage collector in flight (gcs.service.gcpolicy, in the service's and the agent's
control loops): its passes run between control ticks, never inside one; the start-up state
is frozen out of them; the collector is as it was once the flight ends (also when the
flight fails or the process had turned it off)."""

from __future__ import annotations

import asyncio
import gc
import weakref
from dataclasses import replace

import pytest
from network_helpers import run, section4

from gcs.service.gcpolicy import FlightGc


class _Node:
    """A container in a reference cycle: only the cyclic collector frees it."""

    def __init__(self) -> None:
        self.me = self


def _cycles(k: int) -> weakref.ref:
    """``k`` unreachable cycles (k tracked containers); a weak reference to one of them."""
    first = None
    for _ in range(k):
        node = _Node()
        first = first or weakref.ref(node)
    assert first is not None
    return first


@pytest.fixture
def collector():
    """The collector's state before the test, restored after it whatever the test did."""
    was = gc.isenabled(), gc.get_threshold(), gc.get_freeze_count()
    yield was
    if gc.get_freeze_count() > was[2]:
        gc.unfreeze()
    gc.set_threshold(*was[1])
    (gc.enable if was[0] else gc.disable)()
    FlightGc._active = None


def test_start_freezes_and_turns_automatic_passes_off_and_stop_restores(collector):
    gc.enable()
    frozen0 = gc.get_freeze_count()
    policy = FlightGc()
    policy.start()
    assert policy.active and not gc.isenabled()
    # what is alive at the start is frozen (a full pass then traverses none of it), unless
    # something was frozen before: one unfreeze would undo both
    assert gc.get_freeze_count() > 1000 if frozen0 == 0 else gc.get_freeze_count() == frozen0
    # no automatic pass: ten thresholds' worth of cycles stay until the policy's pass
    ref = _cycles(10 * gc.get_threshold()[0])
    assert ref() is not None
    assert policy.between_ticks() >= 0
    assert ref() is None
    policy.stop()
    assert gc.isenabled() and not policy.active
    assert gc.get_freeze_count() == frozen0
    # automatic passes again: the same cycles go without any call
    ref = _cycles(10 * gc.get_threshold()[0])
    assert ref() is None


def test_between_ticks_runs_the_pass_the_thresholds_say(collector):
    """Once generation 0's count is over threshold 0: the oldest generation whose count
    is over its threshold (generation 1 counts the passes of 0 since its own, 2 those of
    1), as CPython's allocator picks it; nothing while generation 0 is under."""
    gc.enable()
    gc.set_threshold(100, 2, 2)
    policy = FlightGc()
    policy.start()
    assert gc.get_count()[0] < 100
    assert policy.between_ticks() == -1  # nothing due
    gens = []
    for _ in range(16):
        _cycles(150)
        gens.append(policy.between_ticks())
    assert gens == [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 2, 0, 0, 0]
    assert policy.passes == [12, 3, 1]
    policy.stop()
    assert gc.get_threshold() == (100, 2, 2) and gc.isenabled()


def test_a_process_without_the_collector_keeps_it_off(collector):
    gc.disable()
    policy = FlightGc()
    policy.start()
    assert not policy.active and gc.get_freeze_count() == collector[2]
    ref = _cycles(2000)
    assert policy.between_ticks() == -1 and ref() is not None
    policy.stop()
    assert not gc.isenabled()
    gc.collect()
    assert ref() is None


def test_a_disabled_policy_and_a_second_one_change_nothing(collector, monkeypatch):
    gc.enable()
    off = FlightGc(enabled=False)
    off.start()
    assert not off.active and gc.isenabled()
    first, second = FlightGc(), FlightGc()
    first.start()
    # the second start's calls into the collector, seen directly: the permanent
    # generation's count also falls whenever another thread of the process (pytest-xdist's
    # channel, a daemon thread) frees a frozen object, so comparing counts failed once
    # (301334 against 301360) with nothing called
    called: list[str] = []
    for name in ("collect", "freeze", "unfreeze", "disable", "enable", "set_threshold"):
        real = getattr(gc, name)
        monkeypatch.setattr(gc, name, lambda *a, _n=name, _f=real: called.append(_n) or _f(*a))
    second.start()  # one policy at a time: the process's collector is one
    monkeypatch.undo()
    assert not second.active and called == []
    second.stop()
    assert not gc.isenabled()  # the first still holds it
    first.stop()
    assert gc.isenabled()


@pytest.mark.timeout(240)
@pytest.mark.parametrize("between_ticks", [True, False])
def test_a_flight_collects_between_its_ticks_and_restores_the_collector(collector, between_ticks):
    """A lockstep flight whose every tick leaves three thresholds' worth of cycles: with
    the policy no collection pass starts inside a tick and each tick's cycles are gone by
    the next tick; with ``gc_between_ticks`` off (CPython's own passes) they start inside
    the ticks, which is what the check would see if the policy broke. After the flight the
    collector is on again and nothing of the flight's stays frozen."""
    gc.enable()
    frozen0 = gc.get_freeze_count()
    sc = replace(section4(), duration=2.0)
    seen = {"ticks": 0, "in_tick": 0, "auto_in_tick": 0, "left": 0, "frozen": 0}
    inside = [False]

    def on_gc(phase, info):
        if phase == "start" and inside[0]:
            seen["in_tick"] += 1

    async def probe(engine, svc, clock):
        svc.gc.enabled = between_ticks  # before the warm-up: the probe runs first
        tick = svc._tick
        prev: list[weakref.ref] = []

        def traced(t):
            seen["ticks"] += 1
            seen["left"] += sum(r() is not None for r in prev)
            seen["frozen"] = max(seen["frozen"], gc.get_freeze_count())
            seen["auto_in_tick"] += gc.isenabled()
            inside[0] = True
            try:
                tick(t)
                prev[:] = [_cycles(3 * gc.get_threshold()[0])]
            finally:
                inside[0] = False

        svc._tick = traced

    gc.callbacks.append(on_gc)
    try:
        res, _ = run(sc, probe, emulate=False)
    finally:
        gc.callbacks.remove(on_gc)
    assert res.extra["control_ticks"] == seen["ticks"] > 50
    if between_ticks:
        assert seen["in_tick"] == 0 and seen["left"] == 0 and seen["auto_in_tick"] == 0
        assert seen["frozen"] > frozen0
    else:
        assert seen["in_tick"] >= seen["ticks"] and seen["auto_in_tick"] == seen["ticks"]
        assert seen["frozen"] == frozen0
    assert gc.isenabled() and gc.get_freeze_count() == frozen0


class _Instant:
    """A clock whose sleeps return at once, at the time asked for (the agent's loop without
    waiting on the wall)."""

    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)
        await asyncio.sleep(0)

    async def sleep(self, duration: float) -> None:
        await self.sleep_until(self.t + duration)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("between_ticks", [True, False])
def test_an_agents_control_loop_collects_between_its_ticks(collector, between_ticks):
    """The per-vehicle agent's control loop (FormationAgent._control) takes the same
    policy as the service: with ``gc_between_ticks`` no pass starts inside a tick and each
    tick's cycles are gone by the next one; off, CPython's passes start inside the ticks.
    Either way the collector is on again once the loop ends."""
    from gcs.agent.agent import AgentOptions, FormationAgent
    from gcs.service.mqtt import MqttSettings

    gc.enable()
    frozen0 = gc.get_freeze_count()
    opt = AgentOptions(
        vehicle=2,
        mqtt=MqttSettings.from_url("mqtt://127.0.0.1:1", "t"),
        connect_timeout=1e9,
        gc_between_ticks=between_ticks,
    )
    agent = FormationAgent(section4(), opt, _Instant(50.0))
    seen = {"ticks": 0, "in_tick": 0, "left": 0, "auto_in_tick": 0, "frozen": 0}
    inside = [False]
    prev: list[weakref.ref] = []

    def on_gc(phase, info):
        if phase == "start" and inside[0]:
            seen["in_tick"] += 1

    def traced(t):  # the loop's policy is under test, not the law: a tick that leaves cycles
        seen["ticks"] += 1
        seen["left"] += sum(r() is not None for r in prev)
        seen["auto_in_tick"] += gc.isenabled()
        seen["frozen"] = max(seen["frozen"], gc.get_freeze_count())
        inside[0] = True
        try:
            prev[:] = [_cycles(3 * gc.get_threshold()[0])]
        finally:
            inside[0] = False
        if seen["ticks"] == 80:
            agent.request_stop()

    agent._tick = traced
    gc.callbacks.append(on_gc)
    try:
        asyncio.run(asyncio.wait_for(agent._control(), 60))
    finally:
        gc.callbacks.remove(on_gc)
    assert seen["ticks"] == 80
    if between_ticks:
        assert seen["in_tick"] == 0 and seen["left"] == 0 and seen["auto_in_tick"] == 0
        assert seen["frozen"] > frozen0 and sum(agent.gc.passes) == seen["ticks"]
    else:
        assert seen["in_tick"] >= seen["ticks"] and seen["auto_in_tick"] == seen["ticks"]
        assert seen["frozen"] == frozen0
    assert gc.isenabled() and gc.get_freeze_count() == frozen0


@pytest.mark.timeout(240)
def test_the_metric_point_comes_after_the_ticks_time_is_taken():
    """The recorder's metric point (every ``metrics_every``) runs once the tick's
    setpoints are out and its time taken (``FormationService._record``), as the
    collector's passes do: no vehicle waits on it, and the tick's measure is the control
    law's. It reads what the tick left: nothing runs between the two."""
    sc = replace(section4(), duration=2.0)
    order: list[str] = []
    stride = []

    async def probe(engine, svc, clock):
        stride.append(svc._metrics_stride)
        tick, took, metrics = svc._tick, svc.rec.tick_took, svc.rec.metrics

        def traced_tick(t):
            order.append("tick")
            tick(t)

        def traced_took(dt):
            order.append("took")
            took(dt)

        def traced_metrics(*a, **k):
            order.append("metrics")
            return metrics(*a, **k)

        svc._tick, svc.rec.tick_took, svc.rec.metrics = traced_tick, traced_took, traced_metrics

    res, _ = run(sc, probe, emulate=False)
    flight = "".join(x[0] for x in order[order.index("took") - 1 :])  # from the first flown tick
    ticks = flight.count("t") // 2  # "t" of both tick and took
    assert res.extra["control_ticks"] == ticks > 50
    # every flown tick: its tick, its time taken, then (every stride-th) its metric point
    assert stride[0] > 1
    assert flight == "".join("tt" + "m" * (k % stride[0] == 0) for k in range(ticks))
