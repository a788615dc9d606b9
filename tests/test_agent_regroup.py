"""A mission switch in flight that changes an agent's in-neighbours, without sockets: the
tick carried over to the new rows computes the same own row as a tick that held both sets
of rows from the start; the neighbour table subscribes to the new in-neighbours before
the switch, waits for a state from each (or declares it stale), lays the rows out anew at
the switch and unsubscribes the old ones; an agent acknowledges only once ready."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace

import numpy as np
import pytest
from network_helpers import MISSIONS

from gcs.agent.agent import AgentOptions, FormationAgent
from gcs.agent.law import AgentTick
from gcs.agent.local import fleet_reference, neighbourhood, switched_reference
from gcs.agent.mission_msg import CancelMessage, SwitchMessage, body_sha256, body_tag
from gcs.agent.neighbours import NeighbourTable, state_topic
from gcs.agent.payload import AgentState, encode
from gcs.agent.regroup import regroup_tick
from gcs.core.scenario import Topology
from gcs.core.tracks import TrackStore
from gcs.mission import load_mission_text
from gcs.service.link import LinkHealth
from gcs.service.mqtt import MqttSettings

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
# vehicle 1 hears 3 instead of 2 (G1's edge 2 -> 1 becomes 3 -> 1); the others unchanged
MOVED = TEXT.replace("edges: [[2, 1, tau2]", "edges: [[3, 1, tau2]")
WIRE = 1.7e9


class Manual:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def local_over(sc, vehicle: int, ids):
    """The local scenario of ``vehicle`` over the rows ``ids`` (own vehicle first, then
    ``ids``, which may hold vehicles it does not hear: rows with no links)."""
    glob = [sc.vehicle_ids.index(v) for v in (vehicle, *ids)]
    own = glob[0]
    local = {g: k for k, g in enumerate(glob)}
    topologies = {
        name: Topology(name, tuple((local[s], 0) for (s, d) in topo.edges if d == own))
        for name, topo in sc.topologies.items()
    }
    return replace(
        sc,
        vehicle_ids=tuple(sc.vehicle_ids[g] for g in glob),
        initial_state=sc.initial_state[glob],
        formations={k: v[glob] for k, v in sc.formations.items()},
        topologies=topologies,
        links={(local[s], 0): c for (s, d), c in sc.links.items() if d == own},
    )


def _sample(sc, vid: int, t: float) -> np.ndarray:
    """Vehicle ``vid`` at time ``t``: its initial state flown straight on, and a slow
    weave (so the own vehicle's history and its neighbours' delays matter)."""
    s = sc.initial_state[sc.vehicle_ids.index(vid)].copy()
    s[:3] += s[3:] * t
    s[1] += 2.0 * np.sin(0.7 * t + vid)
    s[4] += 1.4 * np.cos(0.7 * t + vid)
    return s


def _feed(tick, sc, t: float) -> None:
    for i, vid in enumerate(tick.scenario.vehicle_ids):
        tick.tracks.add(i, t, _sample(sc, vid, t))


def _tick(local, fleet):
    return AgentTick(
        local, TrackStore(local.n), [], fleet_reference(fleet), inject_delays=True, slip_steps=20
    )


def test_the_tick_carried_to_new_rows_computes_the_row_of_a_tick_that_had_them_all():
    old_sc = load_mission_text(TEXT, "paper.yaml")
    new_sc = load_mission_text(MOVED, "moved.yaml")
    before, after = neighbourhood(old_sc, 1), neighbourhood(new_sc, 1)
    assert (before.in_neighbours, after.in_neighbours) == ((2, 6), (3, 6))
    # neighbourhood() is local_over() on the in-neighbours
    assert local_over(old_sc, 1, (2, 6)).links == before.scenario.links
    union = (2, 6, 3)
    x = _tick(before.scenario, old_sc)  # the agent's: rows 1, 2, 6
    u = _tick(local_over(old_sc, 1, union), old_sc)  # rows 1, 2, 6, 3 all along
    dt = old_sc.dt
    t0 = 100.0
    for k in range(-30, 1):
        for tk in (x, u):
            _feed(tk, old_sc, t0 + k * dt)
    for tk in (x, u):
        tk.engaged[0] = True
        tk.take_over(t0, 5.0)
    alive_x, alive_u = np.ones(3, dtype=bool), np.ones(4, dtype=bool)
    t = t0
    for _ in range(40):  # the old mission: the link-less row changes nothing
        t += dt
        for tk in (x, u):
            _feed(tk, old_sc, t - dt)  # telemetry a step old
        np.testing.assert_allclose(x.step(t, alive_x)[0], u.step(t, alive_u)[0], atol=1e-9)
    # the switch at step time t: the agent's rows become 1, 3, 6 (3 new, 2 dropped)
    t += dt
    at = x.mission_time(t)
    ref = switched_reference(x.reference, at, new_sc)
    tracks = TrackStore(3)
    for i, vid in enumerate(after.scenario.vehicle_ids):
        for k in range(-60, 0):
            tracks.add(i, t + k * dt, _sample(old_sc, vid, t + k * dt))
    x2 = regroup_tick(x, after.scenario, tracks, [0, -1, 2])
    assert x2.n == 3 and x2.tracks is tracks and x2.engaged[0]
    np.testing.assert_array_equal(x2.sent.refs[:, 0], x.sent.refs[:, 0])
    np.testing.assert_array_equal(x2.lag.score[0], x.lag.score[0])
    assert x2.t0 == x.t0 and x2.mission_time(t) == pytest.approx(at)
    x2.retarget(after.scenario, t, ref, tau0=0.0)
    u.retarget(local_over(new_sc, 1, union), t, ref, tau0=0.0)
    for j in range(40):  # the new mission: the same own row
        _feed(x2, old_sc, t - dt)
        _feed(u, old_sc, t - dt)
        got, want = x2.step(t, alive_x)[0], u.step(t, alive_u)[0]
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=f"step {j}")
        t += dt


def test_regroup_tick_refuses_rows_that_lose_the_own_vehicle():
    sc = load_mission_text(TEXT, "paper.yaml")
    loc = neighbourhood(sc, 1).scenario
    tk = _tick(loc, sc)
    with pytest.raises(ValueError, match="row 0"):
        regroup_tick(tk, loc, TrackStore(loc.n), [1, 0, 2])


class FakeClient:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    async def subscribe(self, topic, qos=0):
        self.calls.append(("sub", topic))

    async def unsubscribe(self, topic):
        self.calls.append(("unsub", topic))


def _table(clock, tag=7):
    sc = load_mission_text(TEXT, "paper.yaml")
    loc = neighbourhood(sc, 1).scenario
    tracks = TrackStore(loc.n)
    health = LinkHealth(loc.n, 1.0, 1.0)
    table = NeighbourTable("f1", 1, (2, 6), tracks, health, loc.limits, (tag,), lambda s: s)
    return sc, table


def _state(sc, vid, t, tag=7, seq=0):
    return encode(AgentState(vid, tag, seq, t, _sample(sc, vid, t)))


async def _until(cond, what: str, limit: float = 5.0) -> None:
    async with asyncio.timeout(limit):
        while not cond():  # noqa: ASYNC110 (a condition of the code under test: polled)
            await asyncio.sleep(0.002)


def test_the_table_subscribes_first_waits_for_the_new_neighbour_then_regroups_and_unsubscribes():
    clock = Manual(10.0)
    sc, table = _table(clock)
    client = FakeClient()

    async def main():
        await table.subscribe_all(client)
        keeper = asyncio.create_task(table.keep_subscribed(client))
        try:
            for k in range(5):  # the old neighbours' and the own vehicle's history
                t = 9.5 + 0.1 * k
                table.tracks.add(0, t, _sample(sc, 1, t))
                for vid in (2, 6):
                    assert table.receive(state_topic("f1", vid), _state(sc, vid, t), t, t) is None
            table.health.update(10.0)
            assert table.prepare((3, 6), tag=9) == [3]
            ready = asyncio.create_task(table.ready(clock, deadline=12.0))
            await _until(lambda: ("sub", state_topic("f1", 3)) in client.calls, "subscribed")
            await asyncio.sleep(0.02)
            assert not ready.done()  # subscribed, no state from 3 yet
            # 3 publishes, already on the new mission's tag: taken into its own tracks
            data = _state(sc, 3, 10.0, tag=9)
            assert table.receive(state_topic("f1", 3), data, 10.05, 10.05) is None
            assert await asyncio.wait_for(ready, 2.0) is None
            assert table.unheard() == []
            tracks, health, rows = table.regroup()
            assert rows.tolist() == [0, -1, 2]
            assert list(table.by_id) == [3, 6] and table.by_id[6].index == 2
            np.testing.assert_array_equal(tracks.times[2], table.tracks.times[2])
            assert tracks.count.tolist() == [5, 1, 5]
            assert tracks.latest_time.tolist() == [9.9, 10.0, 9.9]
            assert health.alive[2] and not health.alive[1]  # 6 kept alive; 3 joins on update
            assert health.update(10.06)[1]  # first join: no wait
            await _until(lambda: ("unsub", state_topic("f1", 2)) in client.calls, "unsubscribed")
            # 2's states still in flight: ignored, not refusals
            assert table.receive(state_topic("f1", 2), _state(sc, 2, 10.0), 10.1, 10.1) == "former"
            assert table.rejected_totals() == {}
            assert table.topics() == [state_topic("f1", 3), state_topic("f1", 6)]
            assert table.subscribed == set(table.topics())
        finally:
            keeper.cancel()

    asyncio.run(main())


def test_a_silent_new_neighbour_is_declared_stale_after_lost_after_and_one_not_subscribed_is_late():
    clock = Manual(10.0)
    _sc, table = _table(clock)
    client = FakeClient()

    async def main():
        await table.subscribe_all(client)
        keeper = asyncio.create_task(table.keep_subscribed(client))
        try:
            table.prepare((3, 6))
            ready = asyncio.create_task(table.ready(clock, deadline=20.0))
            await _until(lambda: table.next.since is not None, "subscribed")
            clock.t = 10.9
            await asyncio.sleep(0.02)
            assert not ready.done()
            clock.t = 11.0  # lost_after (1 s) of silence since the subscription: stale
            assert await asyncio.wait_for(ready, 2.0) is None
            assert table.unheard() == [3]
            _, health, _ = table.regroup()
            assert not health.update(11.0)[1]  # its edges start cut
        finally:
            keeper.cancel()
            await asyncio.gather(keeper, return_exceptions=True)
        assert table.subscribed == set()  # the session ended
        # no broker session to subscribe: late once the deadline passes
        table.prepare((2, 3))
        ready = asyncio.create_task(table.ready(clock, deadline=11.5))
        await asyncio.sleep(0.02)
        assert not ready.done()
        clock.t = 11.5
        err = await asyncio.wait_for(ready, 2.0)
        assert err.startswith("late: not subscribed")
        table.drop_next()
        assert table.next is None and state_topic("f1", 2) not in table.topics()

    asyncio.run(main())


def _agent():
    sc = load_mission_text(TEXT, "paper.yaml")
    clock = Manual(50.0)
    opt = AgentOptions(vehicle=1, mqtt=MqttSettings.from_url("mqtt://127.0.0.1", "f1"))
    agent = FormationAgent(
        sc, opt, clock, lambda: clock.now() + WIRE, tag=body_tag(TEXT), text=TEXT
    )
    agent.start_local = 40.0  # mission time 10 s now
    return sc, clock, agent


_SENT = [WIRE + 49.0]


def _sent() -> float:
    _SENT[0] += 1e-3
    return _SENT[0]


def _run_subscribed(agent, client, body) -> None:
    """Run the coroutine function ``body`` with ``agent``'s neighbour table subscribed on
    ``client`` and kept so, then close the agent's links."""

    async def main():
        await agent.table.subscribe_all(client)
        keeper = asyncio.create_task(agent.table.keep_subscribed(client))
        try:
            await body()
        finally:
            keeper.cancel()

    try:
        asyncio.run(main())
    finally:
        agent.links.close()


def test_an_agent_acknowledges_a_switch_to_new_neighbours_only_once_it_hears_them_and_flies_it():
    sc, _clock, agent = _agent()
    client = FakeClient()
    msg = SwitchMessage("s1", "moved", MOVED, body_sha256(TEXT), 20.0, 18.0, _sent())

    async def body():
        answer = asyncio.create_task(agent.switch_message(msg.encode()))
        await _until(lambda: ("sub", state_topic("f1", 3)) in client.calls, "subscribed")
        await asyncio.sleep(0.02)
        assert not answer.done() and agent.pending is None  # not ready: no ack yet
        stamp = WIRE + 50.0
        data = encode(AgentState(3, body_tag(MOVED), 0, stamp, _sample(sc, 3, 50.0)))
        agent.table.receive(state_topic("f1", 3), data, 50.0, stamp)
        ack = json.loads(await asyncio.wait_for(answer, 5.0))
        assert ack == {"switch_id": "s1", "vehicle": 1, "ok": True, "error": None}
        assert agent.pending is not None
        # the switch time: the rows are laid out anew, and the law runs on them
        for k in range(20):
            t = 59.0 + 0.05 * k
            agent.tracks.add(0, t, _sample(sc, 1, t))
            agent.tracks.add(2, t, _sample(sc, 6, t))
        agent.tick.take_over(59.9, 19.9)
        assert agent.switch_due(60.004)
        assert agent.local.in_neighbours == (3, 6) and agent.m == 3
        assert agent.tick.n == 3 and agent.tick.tracks is agent.tracks
        assert agent.tracks.count.tolist() == [20, 1, 20]
        alive = np.ones(3, dtype=bool)
        assert np.isfinite(agent.tick.step(60.01, alive)).all()
        assert [e["from"] for e in agent.status()["edges"]] == [3, 6]
        await _until(lambda: ("unsub", state_topic("f1", 2)) in client.calls, "unsubscribed")

    _run_subscribed(agent, client, body)


def test_a_cancel_while_an_agent_waits_for_new_neighbours_drops_their_subscription():
    _sc, _clock, agent = _agent()
    client = FakeClient()
    msg = SwitchMessage("s2", "moved", MOVED, body_sha256(TEXT), 20.0, 18.0, _sent())

    async def body():
        answer = asyncio.create_task(agent.switch_message(msg.encode()))
        await _until(lambda: ("sub", state_topic("f1", 3)) in client.calls, "subscribed")
        assert await agent.switch_message(CancelMessage("s2", _sent()).encode()) is None
        assert await asyncio.wait_for(answer, 5.0) is None  # decided: not answered
        assert agent.pending is None and agent.table.next is None
        await _until(lambda: ("unsub", state_topic("f1", 3)) in client.calls, "unsubscribed")
        assert agent.local.in_neighbours == (2, 6)

    _run_subscribed(agent, client, body)


def test_a_switch_whose_new_neighbours_set_was_dropped_still_lays_the_rows_out_at_its_time():
    sc, _clock, agent = _agent()
    client = FakeClient()
    msg = SwitchMessage("s3", "moved", MOVED, body_sha256(TEXT), 20.0, 18.0, _sent())
    topic3 = state_topic("f1", 3)

    async def body():
        answer = asyncio.create_task(agent.switch_message(msg.encode()))
        await _until(lambda: ("sub", topic3) in client.calls, "subscribed")
        stamp = WIRE + 50.0
        data = encode(AgentState(3, body_tag(TEXT), 0, stamp, _sample(sc, 3, 50.0)))
        agent.table.receive(topic3, data, 50.0, stamp)
        assert json.loads(await asyncio.wait_for(answer, 5.0))["ok"] is True
        agent.table.drop_next()  # e.g. taken by a later switch that then failed
        await _until(lambda: ("unsub", topic3) in client.calls, "unsubscribed")
        for k in range(20):
            t = 59.0 + 0.05 * k
            agent.tracks.add(0, t, _sample(sc, 1, t))
            agent.tracks.add(2, t, _sample(sc, 6, t))
        agent.tick.take_over(59.9, 19.9)
        assert agent.switch_due(60.004)
        # laid out all the same, 3 subscribed again and not heard yet: its edges cut
        assert agent.local.in_neighbours == (3, 6) and agent.tick.n == 3
        assert agent.tracks.count.tolist() == [20, 0, 20]
        alive = agent.health.update(60.004)
        assert not alive[1]
        alive[0] = True
        assert np.isfinite(agent.tick.step(60.01, alive)).all()
        await _until(lambda: client.calls.count(("sub", topic3)) == 2, "subscribed again")

    _run_subscribed(agent, client, body)
