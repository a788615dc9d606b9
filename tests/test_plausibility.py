"""The formation service's input checks: the pure gate, reboot detector, stream watchdog
and setpoint guard, and one link driven without sockets with each spoofed kind."""

import math

import numpy as np
import pytest
from spoof_helpers import OFFSET, LinkBench

from gcs.service.plausibility import (
    GUARD_KINDS,
    GateBounds,
    RebootDetector,
    SetpointBounds,
    StreamWatchdog,
    TelemetryGate,
    guard_setpoints,
)
from protocol.codec import Encoder
from protocol.messages import Timesync

B = GateBounds(v_max=30.0, vz_max=5.0)


def s(x=0.0, y=0.0, z=100.0, vx=20.0, vy=0.0, vz=0.0):
    return np.array([x, y, z, vx, vy, vz])


# ------------------------------------------------------------------ gate
def test_the_gate_accepts_an_honest_track_and_refuses_each_kind():
    g = TelemetryGate(B)
    assert g.check(1.0, s(), now=1.01) is None
    assert g.check(1.02, s(x=0.4), now=1.03) is None
    assert g.check(1.04, s(x=np.nan), now=1.05) == "non_finite"
    assert g.check(math.inf, s(), now=1.05) == "non_finite"
    assert g.check(1.04, s(x=2e5), now=1.05) == "range"
    assert g.check(1.04 + 0.6, s(x=0.8), now=1.05) == "future"
    assert g.check(1.04 - 10.5, s(x=0.8), now=1.05) == "past"
    assert g.check(1.04, s(x=0.8, vx=36.0), now=1.05) == "velocity"
    assert g.check(1.04, s(x=0.8, vz=10.1), now=1.05) == "velocity"
    # reachable: 30 m/s · 0.02 s + 5 m; not: 1e6 m, or 6 m up in 0.02 s at 5 m/s
    assert g.check(1.04, s(x=6.0), now=1.05) is None
    assert g.check(1.06, s(x=1e6 / 20), now=1.07) == "teleport"
    assert g.check(1.06, s(x=6.4, z=106.2), now=1.07) == "teleport"
    assert g.check(1.06, s(x=6.4), now=1.07) is None
    assert dict(g.counts) == {
        "non_finite": 2,
        "range": 1,
        "future": 1,
        "past": 1,
        "velocity": 2,
        "teleport": 2,
    }
    assert g.accepted == 4


def test_the_gate_bounds_come_from_the_mission_limits_with_fallbacks():
    from gcs.core.scenario import Limits

    lim = Limits(10, 600, -5, 5, -1, 1, -30, 20, -5, 5)
    b = GateBounds.from_limits(lim)
    assert (b.v_max, b.vz_max) == (600.0, 30.0)
    inf = Limits(0, math.inf, -5, 5, -1, 1, -math.inf, 20, -5, 5)
    b = GateBounds.from_limits(inf)
    assert (b.v_max, b.vz_max) == (150.0, 50.0)


def test_a_consistent_new_track_is_taken_only_when_nothing_else_flows():
    g = TelemetryGate(B)
    assert g.check(0.0, s(), now=0.0) is None
    t = 0.0
    # a spoofer 1 km away interleaved with the honest stream: never taken
    for _ in range(200):
        t += 0.02
        assert g.check(t, s(x=1000 + 20 * t), now=t) == "teleport"
        assert g.check(t + 0.01, s(x=20 * (t + 0.01)), now=t + 0.01) is None
    assert g.reanchored == 0
    # the vehicle really is elsewhere (its estimator reset): after reanchor_after samples
    verdicts = []
    for _ in range(B.reanchor_after):
        t += 0.02
        verdicts.append(g.check(t, s(x=5000 + 20 * t), now=t))
    assert verdicts[:-1] == ["teleport"] * (B.reanchor_after - 1)
    assert verdicts[-1] is None and g.reanchored == 1
    assert g.check(t + 0.02, s(x=5000 + 20 * (t + 0.02)), now=t + 0.02) is None


def test_drop_after_keeps_the_history_before_a_time():
    from gcs.core.tracks import TrackStore

    ts = TrackStore(2, depth=8)
    for t in range(6):
        ts.add(0, float(t), np.full(6, float(t)))
        ts.add(1, float(t), np.full(6, float(t)))
    assert ts.drop_after(0, 3.5) == 2
    assert ts.times[0].tolist() == [-np.inf] * 4 + [0.0, 1.0, 2.0, 3.0]
    assert ts.states[0, -1, 0] == 3.0 and ts.count[0] == 4
    assert ts.drop_after(0, 10.0) == 0
    assert ts.drop_after(1, -np.inf) == 6 and ts.count[1] == 0
    out, _ = ts.read(np.array([0, 1]), np.array([3.0, 3.0]))
    assert out[0, 0] == 3.0 and np.isnan(out[1]).all()


# ------------------------------------------------------------------ reboot, watchdog
def test_reboot_needs_two_agreeing_backward_jumps_and_the_positions_agreeing():
    r = RebootDetector(B)
    assert r.exchange(5.0, None) == "ok"
    assert r.exchange(5.3, 5.0) == "ok"
    assert r.exchange(math.nan, 5.0, True) == "outlier"
    assert r.exchange(-20.0, 5.0, True) == "outlier"  # one backwards exchange: not yet
    assert r.exchange(-50.0, 5.0, True) == "outlier"  # disagrees with the first
    assert r.exchange(-50.02, 5.0, False) == "outlier"  # the positions don't say so
    assert r.exchange(-50.03, 5.0, True) == "reboot"
    assert r.reboots == 1
    # forward: never a reboot; a re-sync only with the same evidence
    assert r.exchange(4.2e6, 5.0, True) == "outlier"
    assert r.exchange(4.2e6 + 0.01, 5.0, False) == "outlier"
    assert r.exchange(4.2e6 + 0.02, 5.0, True) == "resync"
    assert r.reboots == 1
    # the evidence: a sample stamped on the vehicle's clock fits an offset
    assert r.fits(boot_s=12.0, arrival=20.05, offset=-8.0)
    assert not r.fits(boot_s=12.0, arrival=20.05, offset=5.0)


def test_the_watchdog_re_requests_with_backoff_only_while_heartbeats_flow():
    w = StreamWatchdog(timeout=0.5, first=0.5, longest=2.0)
    assert not w.due(1.0, last_heartbeat=1.0, last_sample=0.8, hb_timeout=2.0)
    times = [t / 10 for t in range(10, 80) if w.due(t / 10, t / 10, 0.4, 2.0)]
    assert times == [1.0, 1.5, 2.5, 4.5, 6.5]  # 0.5, 1, 2, 2 s apart
    assert w.requests == 5
    assert not w.due(9.0, last_heartbeat=6.0, last_sample=0.4, hb_timeout=2.0)  # silent
    assert not w.due(9.0, last_heartbeat=9.0, last_sample=8.9, hb_timeout=2.0)  # flowing
    assert w.due(9.6, last_heartbeat=9.6, last_sample=8.9, hb_timeout=2.0)  # backoff reset


# ------------------------------------------------------------------ setpoint guard
SB = SetpointBounds(v_min=10.0, v_max=60.0, zdot_min=-10.0, zdot_max=5.0, alt_min=20.0)


def test_the_guard_passes_feasible_rows_unchanged_and_fixes_every_kind():
    state = np.tile(s(z=120.0), (6, 1))
    home = np.full(6, 20.0)
    last = np.tile([20.0, 0.0, 125.0], (6, 1))
    refs = np.array(
        [
            [30.0, 10.0, 125.0],  # fine
            [np.nan, 10.0, 125.0],  # non-finite -> the last feasible
            [300.0, 400.0, 125.0],  # 500 m/s -> 60 m/s, same direction
            [0.0, 0.0, 125.0],  # 0 m/s -> 10 m/s along the velocity
            [30.0, 0.0, -634812.0],  # below the floor
            [30.0, 0.0, 200.0],  # a climb of 80 m: more than 2 s at 5 m/s + 5 m
        ]
    )
    out, ok, flags = guard_setpoints(refs, state, home, last, SB)
    assert ok.all() and np.isfinite(out).all()
    np.testing.assert_array_equal(out[0], refs[0])
    np.testing.assert_array_equal(out[1], last[1])
    np.testing.assert_allclose(out[2, :2], [36.0, 48.0])
    np.testing.assert_allclose(out[3, :2], [10.0, 0.0])
    assert out[4, 2] >= home[4] + SB.alt_min
    assert out[4, 2] - state[4, 2] >= -10.0 * 2 - 5 - 1e-9
    assert out[5, 2] == pytest.approx(120.0 + 5 * 2 + 5)
    assert flags["non_finite"].tolist() == [0, 1, 0, 0, 0, 0]
    assert flags["speed"].tolist() == [0, 0, 1, 1, 0, 0]
    assert flags["altitude"].tolist() == [0, 0, 0, 0, 1, 0]
    assert flags["climb"].tolist() == [0, 0, 0, 0, 1, 1]


def test_the_guard_holds_without_history_and_sends_nothing_without_a_finite_option():
    state = np.array([s(z=120.0), s(z=np.nan, vx=np.nan)])
    refs = np.full((2, 3), np.inf)
    out, ok, flags = guard_setpoints(refs, state, np.zeros(2), np.full((2, 3), np.nan), SB)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(out[0], [20.0, 0.0, 120.0])  # hold: own velocity, altitude
    assert flags["non_finite"].tolist() == [True, True]


@pytest.mark.parametrize("seed", range(5))
def test_whatever_goes_in_what_may_be_sent_is_finite_and_within_limits(seed):
    rng = np.random.default_rng(seed)
    n = 2000
    pool = np.array([np.nan, np.inf, -np.inf, 0.0, 1e300, -1e300, 3.4e38, 1e-300])
    refs = rng.normal(0, 1e3, (n, 3))
    hit = rng.random((n, 3)) < 0.2
    refs[hit] = rng.choice(pool, int(hit.sum()))
    state = np.column_stack([rng.normal(0, 100, (n, 3)), rng.normal(0, 30, (n, 3))])
    state[rng.random((n, 6)) < 0.05] = np.nan
    home = rng.normal(0, 10, n)
    last = np.where(rng.random((n, 1)) < 0.5, np.nan, [[20.0, 0.0, 50.0]])
    out, ok, _ = guard_setpoints(refs, state, home, last, SB)
    o = out[ok]
    assert np.isfinite(o).all()
    sp = np.hypot(o[:, 0], o[:, 1])
    assert (sp >= SB.v_min * (1 - 1e-6)).all() and (sp <= SB.v_max * (1 + 1e-6)).all()
    agl = o[:, 2] - home[ok]
    assert (agl >= SB.alt_min - 1e-6).all() and (agl <= SB.alt_max + 1e-6).all()
    assert ok.sum() > 0.8 * n


def test_guard_kinds_are_documented():
    text = (__import__("pathlib").Path(__file__).parents[1] / "docs" / "service.md").read_text()
    for kind in GUARD_KINDS:
        assert f"`{kind}`" in text


# ------------------------------------------------------------------ one link, each kind
def test_an_honest_vehicle_is_accepted():
    b = LinkBench()
    b.connect()
    assert b.fly(2.0) == 100
    assert b.link.rejected == {}
    t, st = b.samples[-1]
    assert t == pytest.approx(b.clock.now(), abs=0.01)
    assert np.isfinite(st).all()


def test_spoofed_positions_are_refused_and_counted_by_kind():
    b = LinkBench()
    b.connect()
    b.fly(1.0)
    n0 = len(b.samples)
    b.feed(b.position(boot_ms=0xFFFFFF00), b.position(boot_ms=0xFFFFFF00))  # far future
    b.feed(b.position(boot_ms=1000))  # far past
    b.feed(b.position(x=math.nan), b.position(vz=math.inf))
    b.feed(b.position(x=1e6))  # 1e6 m jump (and out of range)
    b.feed(b.position(x=b.position().x + 2000))  # 2 km jump
    b.feed(b.position(vx=400.0))
    other = Encoder(b.sysid, 191)  # a component that is not the autopilot
    b.feed(b.position(), enc=other)
    b.feed(b.position(), enc=Encoder(77, 1))  # another system id
    b.feed(b.position(), addr=("127.0.0.1", 50000))  # another sender
    assert len(b.samples) == n0  # nothing of that reached the track
    assert b.link.rejected == {
        "future": 2,
        "past": 1,
        "non_finite": 2,
        "range": 1,
        "teleport": 1,
        "velocity": 1,
        "compid": 1,
        "sysid": 1,
        "peer": 1,
    }
    assert b.fly(1.0) == 50  # the honest stream goes on undisturbed
    assert b.tracks.late == 0


def test_a_home_change_is_refused_unless_the_vehicle_rebooted():
    b = LinkBench()
    b.connect()
    home = b.link.status.home_enu.copy()
    b.feed(b.home_msg((b.home[0] + 0.01, b.home[1], b.home[2])))
    b.feed(b.home_msg((91.0, 0.0, 0.0)))
    np.testing.assert_array_equal(b.link.status.home_enu, home)
    assert b.link.rejected == {"home_change": 1, "range": 1}


def test_a_rebooted_vehicle_is_resynchronised_and_may_report_a_new_home():
    b = LinkBench()
    b.connect()
    b.fly(1.0)
    t_reboot = b.clock.now()
    b.offset = -t_reboot  # its boot clock restarts at 0 now
    b.fly(0.3)  # rejected as far past: the link asks for fast TIMESYNC
    assert b.link.rejected.get("past", 0) == 15 and b.link.resync_wanted
    b.timesync_round()
    b.timesync_round()
    assert b.resets == 1 and b.link.reboot_times and b.link.home_open
    assert b.link.timesync.offset == pytest.approx(-t_reboot, abs=0.01)
    assert b.fly(0.5) == 25  # positions flow again on the new clock
    new_home = (b.home[0] + 0.002, b.home[1], b.home[2])
    b.feed(b.home_msg(new_home))
    assert b.link.status.home_lla == pytest.approx(new_home)
    assert not b.link.home_open
    assert b.clock.now() - t_reboot < 3.0


def test_spoofed_timesync_answers_do_not_move_the_offset():
    b = LinkBench()
    b.connect()
    est = b.link.timesync.offset
    for ts1 in range(10):  # answers to requests never sent: ignored
        b.feed(Timesync(tc1=123, ts1=ts1))
    b.link.send_timesync()
    req = __import__("protocol.codec").codec.Decoder().decode(b.ep.sent[-1])[0]
    b.feed(Timesync(tc1=round((b.clock.now() + OFFSET + 3600) * 1e9), ts1=req.ts1))
    # an injector that sees our requests answers two of them alike, 100 s back: the
    # honest positions still fit the estimate, so it is not a reboot
    for _ in range(2):
        b.fly(0.1)
        b.link.send_timesync()
        req = __import__("protocol.codec").codec.Decoder().decode(b.ep.sent[-1])[0]
        b.feed(Timesync(tc1=round((b.clock.now() + OFFSET - 100) * 1e9), ts1=req.ts1))
    assert b.link.timesync.offset == est
    assert b.link.rejected == {"timesync": 3}
    assert b.resets == 0 and not b.link.reboot_times


def test_the_setpoint_guard_counts_per_vehicle_and_kind_and_warns_once(caplog):
    import logging

    from network_helpers import section4

    from gcs.service.plausibility import SetpointGuard

    sc = section4()
    log = logging.getLogger("test.guard")
    g = SetpointGuard(sc, log)
    n = sc.n
    state = np.tile(s(z=300.0, vx=50.0), (n, 1))
    home = np.zeros(n)
    good = np.tile([50.0, 0.0, 300.0], (n, 1))
    send = np.ones(n, dtype=bool)
    out, ok = g.check(good, state, home, send)
    assert ok.all() and np.array_equal(out, good) and g.total() == 0
    bad = good.copy()
    bad[1] = np.nan
    bad[4, 2] = -634812.0
    with caplog.at_level(logging.WARNING, logger="test.guard"):
        for _ in range(10):
            out, ok = g.check(bad, state, home, send)
    assert ok.all()
    np.testing.assert_array_equal(out[1], good[1])  # the last feasible one, not NaN
    assert out[4, 2] >= 300.0 - 2 * 30 - 5 - 1e-9
    d = g.as_dict(sc.vehicle_ids)
    ids = sc.vehicle_ids
    assert d["per_vehicle"][str(ids[1])]["non_finite"] == 10
    assert d["per_vehicle"][str(ids[4])]["altitude"] == 10
    assert d["total"]["non_finite"] == 10 and g.total() == 30  # altitude + climb on 4
    # one warning per vehicle and kind, however often it happens
    assert len(caplog.records) == 3, [r.getMessage() for r in caplog.records]
    # a vehicle that is not being sent to is neither counted nor sent
    out, ok = g.check(bad, state, home, np.arange(n) != 1)
    assert not ok[1] and g.as_dict(ids)["per_vehicle"][str(ids[1])]["non_finite"] == 10


def test_the_guard_keeps_the_missions_altitude_floor():
    """safety.min_altitude of the mission is the guard's floor: a setpoint below it (the
    vehicle low, the law asking lower still) is raised to it and counted."""
    from network_helpers import MISSIONS

    from gcs.mission import load_mission_text
    from gcs.service.plausibility import SetpointGuard

    text = (MISSIONS / "paper-section4.yaml").read_text()
    sc = load_mission_text(
        text.replace("simulation:\n", "safety: {min_altitude: 150}\nsimulation:\n"), "m.yaml"
    )
    assert sc.min_altitude == 150.0
    g = SetpointGuard(sc)
    assert g.bounds.alt_min == 150.0
    n = sc.n
    state = np.tile(s(z=160.0, vx=50.0), (n, 1))
    home = np.full(n, 10.0)
    refs = np.tile([50.0, 0.0, 170.0], (n, 1))
    refs[2, 2] = 150.0  # 140 m above its home: below the floor
    out, ok = g.check(refs, state, home, np.ones(n, dtype=bool))
    assert ok.all()
    assert out[2, 2] == 160.0  # home + floor
    np.testing.assert_array_equal(np.delete(out, 2, axis=0), np.delete(refs, 2, axis=0))
    assert g.as_dict(sc.vehicle_ids)["total"]["altitude"] == 1
