"""The formation service's parts, each without sockets: the control tick against the
offline simulator, the recorder, persistence, mission switching, the status snapshot."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

import numpy as np
import pytest
from network_helpers import near_formation, section4

from fcbase.errors import ConfigError
from gcs.core.model import discretise, step
from gcs.core.scenario import with_overrides
from gcs.core.tracks import TrackStore
from gcs.demo import progress_line
from gcs.offline import simulate
from gcs.service.fleet_links import FleetLinks, parse_url
from gcs.service.persistence import RunFiles, resume_point
from gcs.service.recorder import Recorder
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.switching import MissionSwitch, check_fits
from gcs.service.tick import ControlTick, NeighbourWatch, controller_options
from protocol.clock import SimClock

pytestmark = [
    pytest.mark.timeout(60),
    # arithmetic on the tracks' -inf times before the first samples is a bug here
    pytest.mark.filterwarnings("error::RuntimeWarning:gcs"),
]


def _closed_loop(sc, steps: int):
    """Fly ``sc`` for ``steps`` with the ControlTick in the loop: each step's plant state
    goes into the tracks as a sample at its step time (no network, no delay of its own),
    the tick's references drive the Eq. 5 plant. Returns (states (steps+1, n, 6), refs)."""
    n, dt = sc.n, sc.dt
    tracks = TrackStore(n)
    init = np.array(sc.initial_state, dtype=float)
    # before its first sample a track extrapolates straight-line flight: the offline
    # history's initial function (docs/paper.md S7)
    for i in range(n):
        tracks.add(i, 0.0, init[i])
    events: list = []
    tick = ControlTick(sc, tracks, events, lockstep=True, guard_speed_band=False)
    tick.engaged[:] = True
    tick.take_over(0.0, 0.0)
    ap = sc.autopilot
    plant = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, dt, n)
    alive = np.ones(n, dtype=bool)
    state = init.copy()
    states, refs = [state.copy()], []
    for k in range(steps):
        r = tick.step(k * dt, alive)
        refs.append(r.copy())
        state = step(state, r, plant)
        for i in range(n):
            tracks.add(i, (k + 1) * dt, state[i])
        states.append(state.copy())
    return np.stack(states), np.stack(refs), tick, events


def test_the_tick_fed_with_synthetic_tracks_flies_the_offline_controller():
    """With the mission's delays injected: the tick's reads of the tracks at t − τ_ij, its
    prediction and its controller give the offline simulator's trajectory."""
    sc = with_overrides(near_formation(section4()), duration=3.0)
    steps = round(sc.duration / sc.dt)
    states, refs, tick, _ = _closed_loop(sc, steps)
    off = simulate(sc, **controller_options(lockstep=True))
    np.testing.assert_allclose(states[-1], off.final_state, rtol=0, atol=1e-9)
    rec = round(0.1 / sc.dt)
    np.testing.assert_allclose(states[::rec], off.record_states, rtol=0, atol=1e-9)
    assert tick.topology_switches >= 1 and tick.t_first == 0.0
    # every reference went into the history the prediction replays
    assert np.all(np.isfinite(refs))


def test_the_tick_on_the_wall_clock_options_builds_the_timing_robust_law():
    sc = section4()
    tick = ControlTick(sc, TrackStore(sc.n), [], lockstep=False)
    for i in range(sc.n):
        tick.tracks.add(i, 0.0, sc.initial_state[i])
    tick.take_over(0.0, 5.0)
    assert tick.ctl.timing_robust  # the wall clock's law (CONTROLLER_OPTIONS)
    assert tick.mission_time(2.0) == pytest.approx(7.0)  # resumed at mission time 5 s
    assert ControlTick(sc, TrackStore(sc.n), []).mission_time(1.0) is None  # not yet


def test_a_mission_switch_restarts_the_law_from_the_predicted_state():
    sc = with_overrides(near_formation(section4()), duration=3.0)
    _, _, tick, events = _closed_loop(sc, 50)
    other = replace(sc, name="other")
    t = 50 * sc.dt
    tick.step(t, np.ones(sc.n, dtype=bool), switch_to=other)
    assert tick.scenario is other and tick.t0 == t and tick.tau0 == 0.0
    assert events[-1] == {"t": pytest.approx(t), "event": "mission", "mission": "other"}
    assert tick.mission_time(t + 1.0) == pytest.approx(1.0)


def test_the_neighbour_watch_logs_a_lost_vehicle_and_a_lost_spanning_tree(caplog):
    sc = section4()
    events: list = []
    watch = NeighbourWatch(sc.n, 2.0, 1.0, events)
    alive = np.ones(sc.n, dtype=bool)
    watch.update(sc, 0.0, alive)
    assert events == []  # the first mask is no change
    alive[0] = False
    with caplog.at_level(logging.WARNING, logger="gcs.service"):
        watch.update(sc, 1.5, alive)
    assert events[0] == {"t": 1.5, "event": "link", "vehicle": sc.vehicle_ids[0], "alive": False}
    assert "lost (no telemetry for 2 s)" in caplog.text
    watch.update(sc, 1.6, alive)  # unchanged: nothing more
    assert len(events) == len([e for e in events if e["t"] == 1.5])


def test_the_recorder_series_violations_and_result():
    sc = section4()
    n = sc.n
    ticks = iter(np.arange(0.0, 100.0, 0.5))
    rec = Recorder(sc.limits, sc.dt, n, record_every=0.1, perf_counter=lambda: next(ticks))
    tracks = TrackStore(n)
    r = sc.formations[sc.phases[0].formation]
    tick = ControlTick(sc, tracks, rec.events)
    state = np.zeros((n, 6))
    state[:, :3] = r  # exactly in formation
    for i in range(n):
        tracks.add(i, 0.0, state[i])
        rec.sample(i, 0.0, state[i], None)
    tick.take_over(0.0, 0.0)
    rec.start_flight()
    for k in (1, 2):
        for i in range(n):
            tracks.add(i, k * sc.dt, state[i])
            rec.sample(i, k * sc.dt, state[i], 0.0)
        rec.metrics(tracks, sc, tick.ctl, 0.0, 0.0, 0.0)
        rec.ticks += 1
    m = rec.latest()
    assert m.t_s == pytest.approx(2 * sc.dt) and m.formation_error_m == pytest.approx(0.0)
    assert rec.tick_gap(0.01, 0) is False and rec.tick_gap(0.3, 2) is True
    assert (rec.skipped_ticks, rec.stalls, rec.longest_tick_gap) == (2, 1, 0.3)
    res = rec.result(sc, "corrected", "tangential", {"k": 1})
    assert res.control_steps == 2 and res.extra == {"k": 1}
    assert res.times.tolist() == pytest.approx([sc.dt, 2 * sc.dt])
    assert res.record_states.shape == (1, n, 6)  # record_every 0.1 s: one record
    assert res.wall_time_s > 0 and rec.achieved_speed() > 0
    # at rest, in formation: no speed band violation counted between the two samples
    assert res.summary()["formation_error_m"] == pytest.approx(0.0)


def test_link_stats_never_count_a_negative_age():
    from gcs.service.recorder import LinkStats

    st = LinkStats()
    st.arrived(t=10.0, now=10.25)
    st.arrived(t=11.0, now=10.5)  # mapped after its arrival: an offset error of 0.5 s
    assert st.ages == [0.25, 0.0] and st.ahead == 1 and st.ahead_max_s == 0.5


def test_persistence_round_trip(tmp_path):
    files = RunFiles(tmp_path, unix_time=lambda: 1.7e9)
    src = tmp_path / "source.yaml"
    src.write_text("name: a\n")
    files.keep_mission(src)
    assert (tmp_path / "mission.yaml").read_text() == "name: a\n"
    files.keep_mission("mqtt", "name: b\n")  # an upload: its text, no file
    files.keep_progress("b", 12.5, 40.0)
    doc = json.loads((tmp_path / "progress.json").read_text())
    assert doc == {
        "mission": "b",
        "mission_time_s": 12.5,
        "flight_time_s": 40.0,
        "unix_time": 1.7e9,
    }
    point = resume_point(tmp_path)
    assert point.mission.read_text() == "name: b\n" and point.mission_time_s == 12.5
    assert not list(tmp_path.glob("*.tmp"))  # replaced atomically


def test_persistence_without_a_run_directory_writes_nothing(tmp_path):
    files = RunFiles(None, unix_time=lambda: 0.0)
    files.keep_mission(tmp_path / "missing.yaml", "x: 1\n")
    files.keep_progress("m", 1.0, 1.0)
    assert resume_point(tmp_path) is None
    (tmp_path / "mission.yaml").write_text("x: 1\n")
    assert resume_point(tmp_path).mission_time_s == 0.0  # no progress yet: from the start


def test_switching_refuses_another_fleet_or_another_dt_and_the_last_request_wins():
    sc = section4()
    with pytest.raises(ConfigError, match="is not the fleet in flight"):
        check_fits(sc, replace(sc, vehicle_ids=tuple(reversed(sc.vehicle_ids))))
    with pytest.raises(ConfigError, match=r"simulation\.dt 0\.02 differs"):
        check_fits(sc, replace(sc, dt=0.02))
    sw = MissionSwitch()
    with pytest.raises(ConfigError):
        sw.request(sc, replace(sc, dt=0.02))
    assert sw.pending is None  # a refused mission does not wait
    a, b = replace(sc, name="a"), replace(sc, name="b")
    sw.request(sc, a, "text a")
    sw.request(sc, b)
    got = sw.take()
    assert got.scenario is b and got.text is None and sw.take() is None


def test_fleet_links_check_their_urls():
    assert parse_url("udpout://10.0.0.2:14550") == ("udpout", "10.0.0.2", 14550)
    for bad in ("udp://h:1", "udpin://h:0", "udpin://:14540", "udpin://h:x"):
        with pytest.raises(ConfigError):
            parse_url(bad)
    with pytest.raises(ConfigError, match="2 vehicle links given for 3 vehicles"):
        FleetLinks(
            (1, 2, 3),
            (("udpin", "h", 1), ("udpin", "h", 2)),
            SimClock(0.01),
            lambda: 0.0,
            (0, 0, 0),
        )


def test_the_status_of_a_service_before_it_flies():
    sc = section4()
    clock = SimClock(sc.dt)
    svc = FormationService(sc, ServiceOptions(), clock)
    st = svc.status()
    assert st.mission == sc.name and not st.flying and st.mission_time_s is None
    assert st.metrics is None and st.edges == () and st.vehicles_online == []
    assert [v.sysid for v in st.vehicles] == list(sc.vehicle_ids)
    assert not any(v.heard for v in st.vehicles)
    with pytest.raises(AttributeError):
        st.mission = "other"  # frozen
    assert progress_line(st, 0.0).startswith("connecting")
    assert st.skipped_ticks == st.overruns == 0  # (the former name still reads)


def test_skipped_ticks_are_step_slots_without_a_tick_not_slow_ticks_or_lockstep_waits():
    """What summary.json's skipped_ticks counts: a tick that wakes k steps after the
    previous one skips k - 1 slots (the vehicles fly the previous setpoint that much
    longer); a slow tick or an expired lockstep wait is not one."""
    sc = section4()
    rec = Recorder(sc.limits, sc.dt, sc.n, record_every=0.1)
    dt = sc.dt
    for gap in (dt, dt, 4 * dt, dt, 2 * dt):
        rec.tick_gap(gap, round(gap / dt) - 1)
    rec.tick_took(0.5)  # half a second in one tick: slow, but nothing skipped by it
    assert rec.skipped_ticks == 3 + 1
    svc = FormationService(sc, ServiceOptions(), SimClock(dt))
    svc._wait_expired(1.0, np.ones(sc.n, dtype=bool))
    assert svc.rec.skipped_ticks == 0 and svc.rec.lockstep_waits_expired == 1
    from gcs.core.result import NETWORK_SUMMARY_KEYS

    s = rec.result(sc, "corrected", "tangential", {"skipped_ticks": 4, "overruns": 9}).summary()
    assert s["skipped_ticks"] == 4 and "overruns" not in s  # what summary.json carries
    assert {"control_ticks", "skipped_ticks", "lockstep_waits_expired"} <= set(NETWORK_SUMMARY_KEYS)


def test_the_status_follows_the_tracks_and_the_takeover():
    sc = section4()
    clock = SimClock(sc.dt)
    svc = FormationService(sc, ServiceOptions(), clock)
    for i in range(sc.n):
        svc.tracks.add(i, 0.0, sc.initial_state[i])
        svc.health.arrived(i, 0.0)
    clock.advance(10)
    svc.tick.take_over(0.0, 0.0)
    svc.rec.metrics(svc.tracks, sc, svc.ctl, 0.0, 0.0, 0.0)
    st = svc.status()
    assert st.flying and st.mission_time_s == pytest.approx(0.1)
    assert st.topology == svc.ctl.topology_at(0.1) and st.phase_index == 0
    assert st.vehicles_online == list(sc.vehicle_ids)
    v = st.vehicles[0]
    assert v.heard and v.link_age_s == pytest.approx(0.1)
    assert v.position_m == tuple(sc.initial_state[0, :3])
    assert st.edges and all(e.src in sc.vehicle_ids and e.delay_s >= 0 for e in st.edges)
    line = progress_line(st, clock.now())
    assert line.startswith("t=   0.0 s  formation") and f"{sc.vehicle_ids[0]}: 100" in line


def test_the_pacer_holds_samples_until_their_tick_and_reports_an_expired_wait():
    import asyncio

    from gcs.service.pacing import TickPacer

    dt = 0.01
    clock = SimClock(dt)
    tracks = TrackStore(2)
    got, expired = [], []

    def ingest(i, t, state):
        got.append((i, round(t, 6)))
        tracks.add(i, t, state)

    pacer = TickPacer(
        clock,
        tracks,
        dt,
        ingest,
        lambda t, late: expired.append((t, late.tolist())),
        lockstep=True,
        lead=1,
        horizon=2,
        lockstep_timeout=0.05,
    )
    assert pacer.buffering and pacer.stamp_lead == pytest.approx(dt)
    x = np.zeros(6)
    for t in (-dt, 0.0):
        for i in (0, 1):
            pacer.sample(i, t, x)
    assert got == []  # held: the jitter buffer of the downlink bound
    pacer.release(0.0)
    assert sorted(got) == [(0, -0.01), (0, 0.0), (1, -0.01), (1, 0.0)]
    pacer.sample(0, dt, x)
    # the tick at 3 dt needs step 1's telemetry (horizon 2): vehicle 2 never sends it
    asyncio.run(pacer.await_telemetry(3 * dt))
    assert expired == [(3 * dt, [False, True])]
    assert got[-1] == (0, 0.01)  # released for the tick all the same


def test_no_arithmetic_on_missing_samples_before_the_first_ones():
    """Before a vehicle has two samples (its track times are -inf) the lag estimator and
    the lockstep wait neither warn nor count it: the RuntimeWarnings of NaN subtractions
    are errors in this file."""
    import asyncio

    from gcs.service.pacing import TickPacer

    sc = with_overrides(near_formation(section4()), duration=1.0)
    dt = sc.dt
    tracks = TrackStore(sc.n)
    tick = ControlTick(sc, tracks, [], lockstep=False)
    tick.engaged[:] = True
    tick.observe_lag()  # no samples at all
    tracks.add(0, 0.0, np.array(sc.initial_state[0]))
    tick.observe_lag()  # one vehicle with one sample
    assert np.isfinite(tick._lag_last).sum() == 1
    expired = []
    pacer = TickPacer(
        SimClock(dt),
        tracks,
        dt,
        tracks.add,
        lambda t, late: expired.append(late.tolist()),
        lockstep=True,
        lockstep_timeout=0.02,
    )
    pacer.sample(1, 0.0, np.zeros(6))
    asyncio.run(pacer.await_telemetry(0.0))
    assert expired == []  # vehicle 1's one sample is the tick's; nobody else is live


def test_the_pacer_finds_the_vehicles_step_phase():
    from gcs.service.pacing import TickPacer

    dt = 0.01
    tracks = TrackStore(3)
    for k in range(5):
        for i in range(3):
            tracks.add(i, 100.0 + 0.003 + k * dt, np.zeros(6))
    pacer = TickPacer(SimClock(dt), tracks, dt, lambda *a: None, lambda *a: None)
    assert pacer.measure_phase() == pytest.approx(0.003, abs=1e-9)
    assert pacer.phi == pacer.measure_phase() and pacer.tick_offset == 0.0


def test_a_status_read_of_link_health_does_not_move_its_hysteresis():
    from gcs.service.link import LinkHealth

    rng = np.random.default_rng(3)
    a, b = LinkHealth(4, 2.0, 1.0), LinkHealth(4, 2.0, 1.0)
    now = 0.0
    for _ in range(400):
        now += float(rng.uniform(0.0, 0.4))
        for i in np.nonzero(rng.random(4) < 0.5)[0]:
            a.arrived(int(i), now)
            b.arrived(int(i), now)
        peeked = a.peek(now)  # as often as a reader likes: b is never peeked at
        np.testing.assert_array_equal(peeked, a.update(now))
        np.testing.assert_array_equal(peeked, b.update(now))
    assert a.switches == b.switches > 0


def test_a_resumed_tick_gives_the_controller_its_reads_in_mission_time():
    """Taken over at mission time τ0 ≠ 0 (a resumed run, an agent joining late), the tick
    hands the controller each read's sample time in mission time (τ − its age), as it does
    the command time: the reference frame and its segment boundaries are mission-time
    functions, and service time minus t0 alone is τ0 behind."""
    sc = with_overrides(near_formation(section4()), duration=3.0)
    tracks = TrackStore(sc.n)
    for i in range(sc.n):
        tracks.add(i, 0.0, np.array(sc.initial_state[i], dtype=float))
    tick = ControlTick(sc, tracks, [], lockstep=True, guard_speed_band=False)
    tick.engaged[:] = True
    tau0, t = 40.0, 0.5
    tick.take_over(0.0, tau0)
    seen = {}
    command = tick.ctl.command

    def spy(tau, state, reads, sample_times, links, starts=None):
        seen.update(tau=tau, s=np.array(sample_times))
        return command(tau, state, reads, sample_times, links, starts)

    tick.ctl.command = spy
    tick.step(t, np.ones(sc.n, dtype=bool))
    ages = tick.ctl.row_ages(seen["tau"])
    assert seen["tau"] == pytest.approx(tau0 + t)  # lockstep: no uplink lead
    np.testing.assert_allclose(seen["s"], seen["tau"] - ages, rtol=0, atol=1e-12)


def _general_read(tracks: TrackStore, who, at):
    """The read without its past-the-newest shortcut (the reference it must equal)."""
    return tracks._read_any(np.asarray(who), np.asarray(at, dtype=float))


@pytest.mark.timeout(60)
def test_a_track_read_past_every_newest_sample_is_the_general_read_bit_for_bit():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 40))
        tr = TrackStore(n, depth=int(rng.integers(2, 9)))
        for _ in range(int(rng.integers(0, 12))):
            rows = rng.choice(n, int(rng.integers(1, n + 1)), replace=False)
            t = rng.uniform(0, 5, rows.size).round(2)  # late and duplicate ones too
            s = rng.normal(0, 50, (rows.size, 6))
            if trial % 5 == 0:  # hostile states: NaN, inf, huge
                s[rng.random(s.shape) < 0.1] = rng.choice([np.nan, np.inf, -np.inf, 3.4e38])
            if trial % 10 == 5:  # a NaN time too (the rows are then not known sorted)
                t[0] = np.nan
            tr.add_many(rows, t, s)
        if trial % 7 == 0:
            tr.reset(int(rng.integers(n)))
        who = rng.integers(0, n, int(rng.integers(1, 3 * n)))
        newest = tr.latest_time[who]
        at = np.where(np.isfinite(newest), newest, 0.0) + rng.choice([0.0, 0.01, 3.0], who.size)
        with np.errstate(all="ignore"):  # inf · 0 in the hostile states, on both paths
            got, used = tr.read(who, at)
            want, want_used = _general_read(tr, who, at)
            back = at - rng.uniform(0, 6, who.size)
            got_back, want_back = tr.read(who, back)[0], _general_read(tr, who, back)[0]
        np.testing.assert_array_equal(got, want)  # NaN where NaN, same bits elsewhere
        np.testing.assert_array_equal(used, want_used)
        # and a read that is not past every newest sample still takes the general path
        np.testing.assert_array_equal(got_back, want_back)


@pytest.mark.timeout(60)
def test_adding_many_samples_at_once_is_adding_them_one_by_one():
    rng = np.random.default_rng(11)
    for trial in range(150):
        n = int(rng.integers(1, 80))
        depth = int(rng.integers(2, 9))
        many, one = TrackStore(n, depth), TrackStore(n, depth)
        t_now = np.zeros(n)
        for _ in range(int(rng.integers(1, 25))):
            k = int(rng.integers(1, n + 1))
            kind = trial % 3
            if kind == 0:  # a few runs of consecutive vehicles (a fleet's batch), shuffled
                start = int(rng.integers(0, n - k + 1))
                rows = rng.permutation(np.arange(start, start + k))
            elif kind == 1:  # any distinct vehicles (many runs)
                rows = rng.choice(n, k, replace=False)
            else:  # everyone
                rows = np.arange(n)
            t_now[rows] += rng.choice([0.02, 0.04, 0.0, -0.02], rows.size, p=[0.7, 0.1, 0.1, 0.1])
            t = t_now[rows].copy()
            s = rng.normal(0, 30, (rows.size, 6))
            s[rng.random(s.shape) < 0.02] = np.nan  # hostile values travel as they are
            many.add_many(rows, t, s)
            for j in range(rows.size):
                one.add(int(rows[j]), float(t[j]), s[j])
        np.testing.assert_array_equal(many.times, one.times)
        np.testing.assert_array_equal(many.states, one.states)
        np.testing.assert_array_equal(many.count, one.count)
        assert (many.late, many.duplicates) == (one.late, one.duplicates)


@pytest.mark.timeout(180)  # numba compiles its kernels once per checkout (cache=True)
def test_warming_the_compiled_kernels_up_leaves_the_service_as_it_was(monkeypatch, caplog):
    # before engaging, a numba backend's kernels are loaded by one step on a throwaway
    # tick (the first real tick took 1.4 s at 1000 vehicles, past the offboard-loss
    # timeout); the service's own tracks, tick and record must not see it
    pytest.importorskip("numba")
    import gcs.service.service as service_mod
    from gcs.core import kernels

    sc = section4()
    svc = FormationService(sc, ServiceOptions(), SimClock(sc.dt))
    built = []
    real = service_mod.ControlTick

    def spy(*a, **kw):
        built.append(kw.get("kernels"))
        return real(*a, **kw)

    monkeypatch.setattr(service_mod, "ControlTick", spy)
    svc.kernels = kernels.select("numba", sc.n)
    with caplog.at_level(logging.INFO, logger="gcs.service"):
        svc.warm_kernels()
    assert built == [svc.kernels]  # one throwaway tick, on the service's backend
    # a first run's minutes of compiling are announced before they start, not silent
    said = [r.getMessage() for r in caplog.records]
    assert said[0] == service_mod.KERNELS_LOADING and "2 minutes" in said[0]
    assert said[-1].startswith("control kernels loaded in")
    assert not np.isfinite(svc.tracks.times).any() and svc.tracks.count.sum() == 0
    assert svc.ctl is None and svc.t0 is None and not svc.engaged.any()
    assert svc.rec.events == [] and svc.rec.ticks == 0
    assert not np.isfinite(svc.tick.sent.times).any()
    # a numpy backend needs no warm-up: nothing is run
    svc.kernels = kernels.select("numpy")
    svc.warm_kernels()
    assert built == [kernels.select("numba", sc.n)]


def test_the_service_picks_numba_from_fewer_vehicles_than_an_offline_run(monkeypatch):
    # a daemon pays numba's start-up once, before engaging: auto picks it from
    # SERVICE_MIN_VEHICLES for the service, from AUTO_MIN_VEHICLES elsewhere; the tick's
    # controller and replays run on the service's choice
    pytest.importorskip("numba")
    from gcs.core import kernels
    from gcs.mission.synthetic import synthetic

    monkeypatch.delenv(kernels.ENV, raising=False)
    assert kernels.SERVICE_MIN_VEHICLES < kernels.AUTO_MIN_VEHICLES
    n = kernels.SERVICE_MIN_VEHICLES
    assert kernels.select(None, n).name == "numpy"
    sc = synthetic(n, "ring", duration=10.0, dt=0.02)
    svc = FormationService(sc, ServiceOptions(), SimClock(sc.dt))
    assert svc.kernels.name == "numba" and svc.tick.kernels is svc.kernels
    assert svc.tick.predictor.kernels.name == "numba"
    small = FormationService(section4(), ServiceOptions(), SimClock(0.01))
    assert small.kernels.name == "numpy"  # 6 vehicles: no numba start-up
    monkeypatch.setenv(kernels.ENV, "numpy")  # the variable still decides
    assert FormationService(sc, ServiceOptions(), SimClock(sc.dt)).kernels.name == "numpy"


def test_a_never_heard_vehicle_reads_nan_at_any_time_without_a_warning():
    """An agent reads a never-heard in-neighbour at its newest time, −inf: the row is NaN
    (its edges are cut), quietly, and the heard rows beside it keep their values."""
    tracks = TrackStore(3, 8)
    tracks.add(0, 1.0, np.ones(6))
    tracks.add(0, 2.0, np.ones(6))
    who = np.array([0, 1])
    for at, heard in [(1.5, [1.0] * 6), (3.0, [2, 2, 2, 1, 1, 1])]:
        for never in (-np.inf, np.inf, np.nan, 1.5):
            states, used = tracks.read(who, np.array([at, never]))
            assert np.array_equal(states[0], heard)
            assert np.isnan(states[1]).all() and used[1] == -np.inf


def test_the_neighbour_watch_logs_a_fleet_lost_at_once_in_one_line(caplog):
    """A link's whole fleet lost in one tick (or a starved service's): one line per kind
    of change that counts and lists them, not a line per vehicle; every vehicle is still
    in the events. A few at once keep a line each."""
    from dataclasses import replace

    from gcs.mission.synthetic import synthetic
    from gcs.service.tick import LOG_EACH_UP_TO, LOG_LISTED

    sc = replace(synthetic(60, "ring"), duration=1.0)
    events: list = []
    watch = NeighbourWatch(sc.n, 2.0, 1.0, events)
    alive = np.ones(sc.n, dtype=bool)
    watch.update(sc, 0.0, alive)
    alive[5:55] = False  # 50 lost
    with caplog.at_level(logging.WARNING, logger="gcs.service"):
        watch.update(sc, 3.0, alive)
    lines = [r.getMessage() for r in caplog.records if "topology switch" in r.getMessage()]
    assert lines == [
        "topology switch: 50 vehicles lost (no telemetry for 2 s) at mission time 3.00 s: "
        + ", ".join(str(v) for v in sc.vehicle_ids[5 : 5 + LOG_LISTED])
        + f" and {50 - LOG_LISTED} more (each one in the run's events)"
    ]
    assert [e["vehicle"] for e in events] == list(sc.vehicle_ids[5:55])
    assert not any(e["alive"] for e in events)
    caplog.clear()
    alive[5 : 5 + LOG_EACH_UP_TO] = True  # a few back, one line each
    with caplog.at_level(logging.WARNING, logger="gcs.service"):
        watch.update(sc, 4.0, alive)
    lines = [r.getMessage() for r in caplog.records if "topology switch" in r.getMessage()]
    assert len(lines) == LOG_EACH_UP_TO
    assert all("rejoined (after 1 s of steady telemetry)" in x for x in lines)
    assert [e["vehicle"] for e in events[50:]] == list(sc.vehicle_ids[5 : 5 + LOG_EACH_UP_TO])
