"""The agent's parts without sockets: the state payload, the neighbour table's checks,
and that an agent's row of the law is the central controller's row for the same reads."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from network_helpers import section4

from gcs.agent.law import AgentTick
from gcs.agent.local import fleet_reference, neighbourhood
from gcs.agent.neighbours import NeighbourTable, state_topic
from gcs.agent.payload import SIZE, AgentState, PayloadError, decode, encode, mission_tag
from gcs.core.controller import FormationController
from gcs.core.tracks import TrackStore
from gcs.service.link import LinkHealth
from gcs.service.tick import CONTROLLER_OPTIONS

STATE = np.array([10.0, -20.0, 300.0, 50.0, 1.0, -0.5])


def test_a_payload_round_trips_in_68_bytes():
    s = AgentState(7, 0xDEADBEEF, 2**32 + 5, 1.8e9 + 0.125, STATE, flying=True, holding=True)
    data = encode(s)
    assert len(data) == SIZE == 68
    got = decode(data)
    assert (got.vehicle, got.mission, got.seq, got.stamp) == (7, 0xDEADBEEF, 5, 1.8e9 + 0.125)
    assert got.flying and got.holding
    np.testing.assert_array_equal(got.state, STATE)


@pytest.mark.parametrize(
    ("data", "kind"),
    [
        (b"", "size"),
        (encode(AgentState(1, 0, 0, 1.0, STATE)) + b"x", "size"),
        (b"\x02" + encode(AgentState(1, 0, 0, 1.0, STATE))[1:], "version"),
        (b"\x01\x80" + encode(AgentState(1, 0, 0, 1.0, STATE))[2:], "flags"),
        (struct.pack("<BBHIId6d", 1, 0, 0, 0, 0, 1.0, *STATE), "vehicle"),
        (struct.pack("<BBHIId6d", 1, 0, 256, 0, 0, 1.0, *STATE), "vehicle"),
        (struct.pack("<BBHIId6d", 1, 0, 3, 0, 0, math.nan, *STATE), "non_finite"),
        (struct.pack("<BBHIId6d", 1, 0, 3, 0, 0, 1.0, *STATE[:5], math.inf), "non_finite"),
    ],
)
def test_a_malformed_payload_is_refused_with_its_kind(data, kind):
    with pytest.raises(PayloadError) as err:
        decode(data)
    assert err.value.kind == kind


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=80))
def test_random_bytes_only_ever_give_a_state_or_a_payload_error(data):
    try:
        s = decode(data)
    except PayloadError:
        return
    assert 1 <= s.vehicle <= 255 and math.isfinite(s.stamp) and np.isfinite(s.state).all()


def test_the_mission_tag_is_of_the_text():
    assert mission_tag("a: 1\n") == mission_tag("a: 1\n") != mission_tag("a: 2\n")


def _table(now_offset: float = 0.0):
    sc = section4()
    nb = neighbourhood(sc, 1)  # vehicle 1 hears 2 (G1) and 6 (G3)
    tracks = TrackStore(nb.scenario.n)
    health = LinkHealth(nb.scenario.n, 1.0, 1.0)
    table = NeighbourTable(
        "f1", 1, nb.in_neighbours, tracks, health, sc.limits, (42,), lambda s: s - now_offset
    )
    return nb, tracks, health, table


def test_the_neighbour_table_takes_only_plausible_states_of_its_in_neighbours():
    nb, tracks, health, table = _table()
    assert nb.in_neighbours == (2, 6)
    now = 100.0

    def msg(vid=2, mission=42, stamp=99.98, state=STATE, topic_vid=None, fleet="f1"):
        data = encode(AgentState(vid, mission, 1, stamp, state))
        return state_topic(fleet, vid if topic_vid is None else topic_vid), data

    assert table.receive(*msg(), now, now) is None
    assert tracks.latest_time[1] == pytest.approx(99.98)
    assert table.by_id[2].delay.last == pytest.approx(0.02)
    assert health.last[1] == now
    assert table.receive(*msg(vid=3), now, now) == "topic"  # 3 is no in-neighbour of 1
    assert table.receive(*msg(fleet="other"), now, now) == "topic"
    assert table.receive("formation/f1/agents/2/status", b"x", now, now) == "topic"
    assert table.receive(*msg(vid=6, topic_vid=2), now, now) == "vehicle"
    assert table.receive(*msg(mission=43), now, now) == "mission"
    assert table.receive(*msg(stamp=now + 5), now, now) == "future"
    assert table.receive(*msg(stamp=now - 60), now, now) == "past"
    fast = STATE.copy()
    fast[3] = 900.0
    assert table.receive(*msg(stamp=99.99, state=fast), now, now) == "velocity"
    far = STATE.copy()
    far[0] += 5000.0
    assert table.receive(*msg(stamp=99.99, state=far), now, now) == "teleport"
    assert table.receive(state_topic("f1", 2), b"\x00" * 10, now, now) == "size"
    totals = table.rejected_totals()
    assert totals["topic"] == 3 and totals["future"] == 1 and totals["teleport"] == 1
    assert table.accepted == 1


def test_an_agents_row_is_the_central_controllers_row_for_the_same_reads():
    sc = section4()
    rng = np.random.default_rng(3)
    full = FormationController(sc, **CONTROLLER_OPTIONS)
    e = full.edges
    state = sc.initial_state + rng.normal(0, 1, (sc.n, 6))
    reads = state[e.src] + rng.normal(0, 2, (e.rows, 6))
    t = 3.2
    sample_times = t - rng.uniform(0, 0.08, e.rows)
    for vid in sc.vehicle_ids:
        i = sc.vehicle_ids.index(vid)
        ref_ctl = FormationController(sc, **CONTROLLER_OPTIONS)
        want = ref_ctl.command(t, state, reads, sample_times, ref_ctl.links(t)).refs[i]
        nb = neighbourhood(sc, vid)
        local = FormationController(nb.scenario, **CONTROLLER_OPTIONS)
        local.use_reference(fleet_reference(sc))
        le = local.edges
        glob = np.array(nb.fleet_index)
        rows = [
            e.starts[glob[d]] if le.is_self[r] else e.link_index[(glob[le.src[r]], glob[d])]
            for r, d in enumerate(le.dst)
        ]
        got = local.command(t, state[glob], reads[rows], sample_times[rows], local.links(t)).refs[0]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_the_agent_reads_a_neighbour_at_its_measured_delay():
    sc = section4()
    nb = neighbourhood(sc, 1)
    tracks = TrackStore(nb.scenario.n)
    tick = AgentTick(nb.scenario, tracks, [], fleet_reference(sc))
    dt = sc.dt
    for k in range(40):
        for i in range(nb.scenario.n):
            s = nb.scenario.initial_state[i].copy()
            s[:3] += s[3:] * k * dt
            tracks.add(i, k * dt - (0.05 if i else 0.0), s)
    tick.take_over(40 * dt, 0.0)
    tick.row_reads(40 * dt, 0.0)
    e = tick.ctl.edges
    others = e.src != 0
    # neighbours' rows: exactly as old as their newest state (0.01 + 0.05 s here)
    np.testing.assert_allclose(tick.ages[others], 0.06, atol=1e-12)
    assert np.all(tick.ages[~others] == 0.0)
    inject = AgentTick(nb.scenario, tracks, [], fleet_reference(sc), inject_delays=True)
    inject.take_over(40 * dt, 0.0)
    inject.row_reads(40 * dt, 0.0)
    tau = inject.ctl.row_ages(0.0)
    np.testing.assert_allclose(inject.ages[others], np.maximum(tau[others], 0.06))


def _stepped_vehicle(rng, seconds: float, dt: float = 0.1, offset: float = -1200.0):
    """What an agent sees of ``vehicle_sim`` at Δt: a sample stamped k·Δt (vehicle time)
    sent when the step is run, read ``latency`` later (a loaded machine: ms, now and then
    tens of ms); TIMESYNC answered with the last step's time, so the link's estimate is
    the true offset minus up to Δt, and another one every few exchanges.
    Yields (vehicle time, TIMESYNC estimate, arrival, true agent time), agent clock s."""
    est = offset - rng.uniform(0, dt)
    for k in range(1, int(seconds / dt)):
        remote = k * dt
        true = remote - offset
        latency = rng.exponential(0.004) + (rng.uniform(0.01, 0.05) if rng.random() < 0.1 else 0)
        if k % 20 == 0:  # a new TIMESYNC estimate
            est = offset - rng.uniform(0, dt)
        yield remote, est, true + latency, true


def test_own_stamps_hold_one_mapping_where_the_timesync_estimate_wanders():
    from gcs.agent.stamps import OwnStamps

    rng = np.random.default_rng(3)
    own = OwnStamps()
    rows = []
    for remote, est, arrival, true in _stepped_vehicle(rng, 60.0):
        rows.append((own.map(remote, est, arrival), remote - est, arrival, true))
    got, raw, arrival, true = np.array(rows[100:]).T  # after the first 10 s
    # the link's own mapping puts samples up to Δt after they arrived, never twice alike
    assert (raw - arrival).max() > 0.05 and np.ptp(raw - true) > 0.05
    # the agent's: never more than the deadband after arrival, and one steady mapping
    assert (got - arrival).max() <= own.deadband + 1e-12
    assert np.ptp(got - true) < 1e-3
    assert abs(float(np.median(got - true))) < 2e-3
    assert own.steps == 0


def test_own_stamps_follow_a_vehicle_clock_that_steps_and_one_that_drifts():
    from gcs.agent.stamps import OwnStamps

    own = OwnStamps()
    # a simulator that fell 0.5 s behind and re-anchored: its clock now reads 0.5 s less
    for k in range(1, 600):
        remote = k * 0.1 - (0.5 if k >= 300 else 0.0)
        true = k * 0.1
        got = own.map(remote, remote - true - 0.05, true + 0.001)
    assert own.steps == 1
    assert abs(got - (true + 0.001)) < 1e-9  # re-mapped onto its arrival, not 0.5 s early
    # a crystal 50 ppm slow, 1000 s: 50 ms of drift, followed to within the deadband plus
    # the window's 1.5 ms of drift plus the 1 ms latency
    own = OwnStamps()
    worst = 0.0
    for k in range(1, 10000):
        true = k * 0.1
        remote = true * (1 - 5e-5)
        got = own.map(remote, -math.inf, true + 0.001)
        worst = max(worst, abs(got - true))
    assert worst < own.deadband + 0.0015 + 0.001 + 0.001
    assert own.lowered_s > 0.02 and own.steps == 0


def test_an_agent_that_fell_behind_for_seconds_keeps_its_mapping():
    from gcs.agent.stamps import OwnStamps

    rng = np.random.default_rng(5)
    own = OwnStamps()
    for k in range(1, 300):
        own.map(k * 0.1, -math.inf, k * 0.1 + 0.001)
    own.hold_steady()
    before = own.offset
    # 8 s of a starved agent: every sample read 0.3-0.9 s late, a few at a time
    for k in range(300, 380):
        own.map(k * 0.1, -math.inf, (k - k % 4) * 0.1 + 0.6 + rng.uniform(0, 0.3))
    for k in range(380, 500):
        got = own.map(k * 0.1, -math.inf, k * 0.1 + 0.001)
    assert own.steps == 0 and own.offset == before
    assert abs(got - (k * 0.1 + 0.001)) < 1e-9


def test_in_flight_a_better_bound_is_slewed_to_not_jumped_to():
    from gcs.agent.stamps import OwnStamps

    own = OwnStamps()
    for k in range(1, 100):  # before the flight every sample was read 30 ms late
        own.map(k * 0.1, -math.inf, k * 0.1 + 0.030)
    assert abs(own.offset + 0.030) < 1e-12
    own.hold_steady()
    before = own.raised
    got = []
    for k in range(100, 400):  # in flight they come 1 ms late: 29 ms better
        got.append(own.map(k * 0.1, -math.inf, k * 0.1 + 0.001) - k * 0.1)
    moves = np.abs(np.diff(got))
    assert moves.max() <= own.slew * 0.1 + 1e-12  # never more than the slew per sample
    assert own.raised == before
    # 30 s at the slew rate, no further than the deadband from the bound
    assert abs(got[-1] - (0.030 - 30 * own.slew)) < 5e-5
    for k in range(400, 2400):
        last = own.map(k * 0.1, -math.inf, k * 0.1 + 0.001) - k * 0.1
    assert abs(last - (0.001 + own.deadband)) < 1e-9
    # a bound past the step is a changed clock, followed at once
    own.map(2400 * 0.1 + 0.5, -math.inf, 2400 * 0.1 + 0.001)
    assert own.raised == before + 1 and abs(own.offset - (0.5 - 0.001)) < 1e-9


def test_own_stamps_refuse_settings_that_cannot_work():
    from gcs.agent.stamps import OwnStamps

    with pytest.raises(ValueError, match="step > deadband"):
        OwnStamps(deadband=0.3, step=0.25)
    with pytest.raises(ValueError):
        OwnStamps(window=0)


def test_the_time_base_takes_the_unix_reading_between_the_closest_clock_readings():
    from gcs.agent.agent import TimeBase

    class Preempted:  # a process preempted between its first two reads
        def __init__(self) -> None:
            self.t = 100.0
            self.reads = 0

        def now(self) -> float:
            self.reads += 1
            self.t += 0.5 if self.reads == 1 else 1e-6
            return self.t

    clock = Preempted()
    base = TimeBase(clock, lambda: clock.t + 1.7e9)
    assert abs(base.offset - 1.7e9) < 1e-5


def _kernels_a_flight_loads() -> None:
    """Run in a fresh process by the test below: an agent's warm-up, then a flight of its
    neighbourhood (its own vehicle the model under the setpoints, the neighbours' states
    3 steps old); prints what the warm-up loaded and what the flight loaded after it."""
    import json

    import numba

    from gcs.agent.agent import AgentOptions, FormationAgent
    from gcs.core.kernels import held, jit, replay
    from gcs.service.mqtt import MqttSettings

    def loaded() -> dict[str, int]:
        return {
            f"{mod.__name__}.{name}": len(f.overloads)
            for mod in (jit, held, replay)
            for name, f in vars(mod).items()
            if isinstance(f, numba.core.registry.CPUDispatcher)
        }

    sc = section4()
    opt = AgentOptions(vehicle=2, mqtt=MqttSettings.from_url("mqtt://127.0.0.1:1", "t"))
    agent = FormationAgent(sc, opt)
    agent.warm_kernels()
    tk, tracks = agent.tick, agent.tracks
    kept = tk.t0 is not None or bool(np.isfinite(tk.sent.times).any() or tracks.count.any())
    warm = loaded()
    n, dt = agent.m, sc.dt
    state = agent.local.scenario.initial_state.astype(float).copy()
    past = []
    t = 50.0
    for k in range(250):
        if tk.t0 is not None:
            state[0] = tk.predict(t)[0]
        else:
            state[:, :3] += state[:, 3:] * dt
        past.append((t, state.copy()))
        ts, old = past[max(0, len(past) - 4)]
        tracks.add(0, t, state[0])
        for r in range(1, n):
            tracks.add(r, ts, old[r])
        t += dt
        if tk.t0 is None:
            tk.engaged[0] = True
            tk.observe_lag()
            tk.hold(t)
            if k == 60:
                tk.take_over(t, 0.0)
            continue
        alive = np.ones(n, dtype=bool)
        refs = tk.step(t, alive)
        send = np.zeros(n, dtype=bool)
        send[0] = True
        tk.guarded(t, refs, np.zeros(n), send)
    after = loaded()
    new = sorted(k for k, v in after.items() if v != warm[k])
    print(json.dumps({"backend": agent.kernels.name, "kept": kept, "warm": warm, "new": new}))


@pytest.mark.timeout(180)
def test_an_agent_loads_its_kernels_before_it_flies():
    """Agents fly numba whenever it imports (kernels.AGENT_MIN_VEHICLES) and load its
    kernels before the link opens (FormationAgent.warm_kernels): in a fresh process, a
    flight after the warm-up loads no kernel the warm-up had not (a load there held the
    control loop for tens of ticks), and the warm-up keeps nothing in the agent's tick."""
    import json
    import subprocess
    import sys

    from agent_helpers import env

    try:
        from gcs.core import kernels

        kernels.select("numba")
    except ValueError:
        pytest.skip("numba does not import")
    e = env()
    e.pop("GCS_KERNELS", None)
    code = "import test_agent_parts as t; t._kernels_a_flight_loads()"
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=e,
        capture_output=True,
        text=True,
        timeout=170,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["backend"] == "numba"
    assert not got["kept"]
    assert sum(got["warm"].values()) >= 5, got["warm"]
    assert got["new"] == [], got["new"]


def test_an_agents_lead_and_lag_are_its_own_vehicles_uplink_lag():
    """A vehicle that applies setpoints two steps late: the agent's every row carries lag 2
    (the neighbours' rows have no uplink of the agent's), so its lead is 2 steps, not the
    median over [2, 0, 0] of its neighbourhood."""
    sc = section4()
    nb = neighbourhood(sc, 1)
    n, dt = nb.scenario.n, sc.dt
    assert n >= 3
    tracks = TrackStore(n)
    tick = AgentTick(nb.scenario, tracks, [], fleet_reference(sc))
    tick.engaged[:] = True
    lag = tick.lag
    lag.score[0] = 5.0
    lag.score[0, 2] = 0.5
    lag.seen[0] = 10
    tick.observe_lag()  # no samples: nothing new scored, the rows still take row 0's lag
    assert np.array_equal(lag.lag, np.full(n, 2))
    from gcs.service.tick import median_lag

    assert median_lag(lag.lag) * dt == pytest.approx(2 * dt)
