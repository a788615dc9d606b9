"""The SITL engine without sockets: exact sim time, setpoints, failsafe, commands, protocols."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.core import model
from protocol.codec import Decoder, encode
from protocol.enums import MavCmd, MavFrame, MavLandedState, MavMissionResult, MavResult
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandAck,
    CommandInt,
    CommandLong,
    ExtendedSysState,
    GlobalPositionInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Message,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionCurrent,
    MissionItem,
    MissionItemInt,
    MissionItemReached,
    MissionRequestInt,
    MissionRequestList,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    Ping,
    SetPositionTargetGlobalInt,
    SetPositionTargetLocalNed,
    Statustext,
    Timesync,
)
from protocol.px4 import Px4Mode
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Mode
from vehicle_sim.params import wire_to_value
from vehicle_sim.profiles import FIXED_WING, MULTICOPTER
from vehicle_sim.telemetry import DEFAULT_RATES_HZ

NAN = math.nan
GCS = {"system": 245, "component": 190}
QUIET = dict.fromkeys(DEFAULT_RATES_HZ, 0.0)  # no telemetry: for long physics-only runs


class Gcs:
    """A test GCS talking to an engine directly (frames in, frames out)."""

    def __init__(self, engine: SitlEngine) -> None:
        self.eng = engine
        self.dec = Decoder()
        self.events: list[tuple[float, int, Message]] = []

    def send(self, k: int, msg: Message) -> list[Message]:
        out = []
        for d in self.eng.receive(k, encode(msg, **GCS)):
            out += self.dec.decode(d)
        return out

    def cmd(self, k: int, command: int, *p: float) -> tuple[int, list[Message]]:
        params = list(p) + [NAN] * (7 - len(p))
        sysid = int(self.eng.sysids[k])
        out = self.send(k, CommandLong(sysid, 1, command, 0, *params))
        acks = [m for m in out if isinstance(m, CommandAck)]
        assert len(acks) == 1 and acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == (245, 190)
        assert acks[0].src_component == 1
        return acks[0].result, [m for m in out if not isinstance(m, CommandAck)]

    def mode(self, k: int, px4: Px4Mode) -> int:
        armed = 128 if self.eng.fleet.armed[k] else 0
        return self.cmd(k, MavCmd.DO_SET_MODE, 1 | armed, px4.main, px4.sub)[0]

    def step(self, n: int = 1, decode: bool = False) -> list[tuple[int, Message]]:
        got = []
        for _ in range(n):
            out = self.eng.step()
            t = self.eng.now()
            for k, d in out.events:
                for m in self.dec.decode(d):
                    self.events.append((t, k, m))
            if decode:
                for k, d in out.datagrams():
                    got += [(k, m) for m in self.dec.decode(bytes(d))]
        return got

    def texts(self, k: int | None = None) -> list[str]:
        return [
            m.text
            for _, kk, m in self.events
            if isinstance(m, Statustext) and (k is None or kk == k)
        ]

    def velocity_sp(self, k, vn, ve, vd, yaw=0.0):
        return self.send(
            k,
            SetPositionTargetLocalNed(
                0, int(self.eng.sysids[k]), 1, MavFrame.LOCAL_NED, 0x9C7, 0, 0, 0, vn, ve, vd
            ),
        )


def mc(count=1, telemetry=False, **kw) -> tuple[SitlEngine, Gcs]:
    if not telemetry:
        kw.setdefault("rates_hz", QUIET)
    eng = SitlEngine(FleetConfig(count=count, profile=MULTICOPTER, **kw))
    return eng, Gcs(eng)


def airborne_mc(g: Gcs, k: int = 0) -> None:
    assert g.cmd(k, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED
    assert g.cmd(k, MavCmd.NAV_TAKEOFF)[0] == MavResult.ACCEPTED
    for _ in range(2000):
        g.step()
        if g.eng.fleet.mode[k] == Mode.HOLD:
            return
    raise AssertionError("takeoff did not complete")


def fixed_wing(**kw) -> tuple[SitlEngine, Gcs]:
    state = np.array([[0.0, 0.0, 100.0, 20.0, 0.0, 0.0]])
    kw.setdefault("rates_hz", QUIET)
    eng = SitlEngine(FleetConfig(count=1, profile=FIXED_WING, initial_state=state, **kw))
    return eng, Gcs(eng)


# ----------------------------------------------------------------------------- failsafe


@pytest.mark.parametrize("loss_t", [0.5, 1.2])
def test_offboard_loss_failsafe_fires_after_its_timeout_and_holds(loss_t):
    eng, g = mc()
    if loss_t != 0.5:
        (pv,) = g.send(0, ParamSet(1, 1, "COM_OF_LOSS_T", loss_t, 9))
        assert pv.param_value == pytest.approx(loss_t)
    airborne_mc(g)
    g.velocity_sp(0, 2.0, 0.0, 0.0)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    t_last = eng.now()
    for _ in range(100):  # 1 s of setpoints at 20 Hz
        g.step(5)
        assert eng.fleet.mode[0] == Mode.OFFBOARD
        g.velocity_sp(0, 2.0, 0.0, 0.0)
        t_last = eng.now()
    assert eng.fleet.speed()[0] == pytest.approx(2.0, abs=0.01)
    while eng.fleet.mode[0] == Mode.OFFBOARD:
        t_before = eng.now()
        g.step()
        assert eng.now() - t_last < loss_t + 0.1
    # The step that starts at t_before > t_last + loss_t is the first that fails safe.
    assert t_before - t_last > loss_t
    assert t_before - t_last <= loss_t + eng.config.dt + 1e-9
    assert eng.fleet.mode[0] == Mode.HOLD
    assert any("offboard signal lost" in t for t in g.texts(0))
    p_fail = eng.fleet.state[0, 0:3].copy()
    g.step(1500)
    assert eng.fleet.speed()[0] < 0.05
    assert np.linalg.norm(eng.fleet.state[0, 0:3] - p_fail) < 0.2


def test_offboard_needs_a_setpoint_stream():
    _, g = mc()
    airborne_mc(g)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.DENIED
    g.velocity_sp(0, 1.0, 0.0, 0.0)
    g.step(60)  # the setpoint is now older than COM_OF_LOSS_T
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.DENIED
    g.velocity_sp(0, 1.0, 0.0, 0.0)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED  # duplicate: idempotent


def test_fixed_wing_offboard_loss_loiters_within_its_limits():
    eng, g = fixed_wing()
    f = eng.fleet
    sp = SetPositionTargetLocalNed(0, 1, 1, MavFrame.LOCAL_NED, 0xDE3, 0, 0, -120.0, 0.0, 30.0)
    g.send(0, sp)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(200):
        g.step(5)
        g.send(0, sp)
    g.step(60)
    assert f.mode[0] == Mode.HOLD
    assert any("loitering" in t for t in g.texts(0))
    centre = f.target_pos[0, 0:2].copy()
    speeds, radii = [], []
    for _ in range(6000):  # 60 s
        g.step()
        speeds.append(f.speed()[0])
        radii.append(np.hypot(*(f.state[0, 0:2] - centre)))
    assert min(speeds) >= 10.0 * 0.99  # a fixed-wing never drops below v_min
    late = np.array(radii[-2500:])  # more than a full circle (25 s at 20 m/s, R = 80 m)
    assert abs(late.mean() - 80.0) < 8.0 and late.std() < 4.0
    assert abs(np.mean(speeds[-2500:]) - 20.0) < 1.0


# ----------------------------------------------------------------------------- setpoints


def _ned(v_enu):
    return np.array([v_enu[1], v_enu[0], -v_enu[2]])


def test_velocity_altitude_setpoint_is_applied_at_the_next_step_and_held():
    """The engine's trajectory equals Eq. 5 stepped with (v_xc, v_yc, z_c) = the setpoint."""
    eng, g = fixed_wing(params={"SIM_CLAMP_SP": 0})
    f = eng.fleet
    # Mission-spawned vehicles fly straight at their initial velocity: check that first.
    x = f.state.copy()
    g.step()
    d = model.discretise(10.0, 0.3, 0.3, 0.01, 1)
    want = model.step(x, np.array([[20.0, 0.0, 100.0]]), d)
    np.testing.assert_allclose(f.state, want, rtol=0, atol=1e-9)
    rng = np.random.default_rng(7)
    first = True
    for _ in range(40):
        # float32 on the wire: draw values that survive it exactly.
        vn, ve, z_ned = (float(np.float32(v)) for v in rng.uniform([-40, -40, -150], [40, 40, -50]))
        g.send(0, SetPositionTargetLocalNed(0, 1, 1, 1, 0xDE3, NAN, NAN, z_ned, vn, ve, NAN))
        if first:
            assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
            first = False
        refs = np.array([[ve, vn, f.home[0, 2] - z_ned]])
        for _ in range(rng.integers(1, 5)):
            x = f.state.copy()
            g.step()
            np.testing.assert_allclose(f.state, model.step(x, refs, d), rtol=0, atol=1e-9)


def test_velocity_setpoint_tracks_horizontal_and_vertical_velocity():
    eng, g = mc()
    airborne_mc(g)
    g.velocity_sp(0, 1.5, -2.0, -1.0)  # north, west, climbing 1 m/s
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(100):
        g.step(5)
        g.velocity_sp(0, 1.5, -2.0, -1.0)
    v_ned = _ned(eng.fleet.state[0, 3:6])
    np.testing.assert_allclose(v_ned, [1.5, -2.0, -1.0], atol=0.02)


@pytest.mark.parametrize("mask", [0x9F8, 0x9C0])
def test_position_setpoints_reach_the_target(mask):
    eng, g = mc()
    airborne_mc(g)
    target_ned = np.array([6.0, -3.0, -4.0])
    sp = SetPositionTargetLocalNed(0, 1, 1, 1, mask, *target_ned, 0.0, 0.0, 0.0, NAN, NAN, NAN)
    g.send(0, sp)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(400):
        g.step(5)
        g.send(0, sp)
    f = eng.fleet
    local_ned = _ned(f.state[0, 0:3] - f.home[0])
    np.testing.assert_allclose(local_ned, target_ned, atol=0.05)


def test_velocity_altitude_setpoint_on_a_multicopter():
    eng, g = mc()
    airborne_mc(g)
    sp = SetPositionTargetLocalNed(0, 1, 1, 1, 0xDE3, NAN, NAN, -6.0, 0.0, 1.0, NAN)
    g.send(0, sp)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(300):
        g.step(5)
        g.send(0, sp)
    f = eng.fleet
    assert f.state[0, 2] == pytest.approx(6.0, abs=0.02)
    np.testing.assert_allclose(_ned(f.state[0, 3:6]), [0.0, 1.0, 0.0], atol=0.02)


def test_global_int_setpoints():
    eng, g = mc()
    airborne_mc(g)
    frame = LocalFrame(*eng.config.origin)
    lat, lon, _ = frame.to_geodetic(np.array([5.0, 8.0, 0.0]))
    sp = SetPositionTargetGlobalInt(
        0,
        1,
        1,
        MavFrame.GLOBAL_RELATIVE_ALT_INT,
        0x9F8,
        round(float(lat) * 1e7),
        round(float(lon) * 1e7),
        7.0,
    )
    g.send(0, sp)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(400):
        g.step(5)
        g.send(0, sp)
    np.testing.assert_allclose(eng.fleet.state[0, 0:3], [5.0, 8.0, 7.0], atol=0.05)


@pytest.mark.parametrize(
    ("mask", "frame", "fields"),
    [
        (0x9C3, 1, (0, 0, 0, 1, 1, 1)),  # acceleration "used": unsupported
        (0xFFF, 1, (0, 0, 0, 1, 1, 1)),  # nothing used
        (0xBC7, 1, (0, 0, 0, 1, 1, 1)),  # FORCE_SET
        (0x9C7, 11, (0, 0, 0, 1, 1, 1)),  # terrain frame
        (0x9C7, 1, (0, 0, 0, 1, NAN, 1)),  # a used field is NaN
        (0xDE3, 1, (0, 0, NAN, 1, 1, 0)),  # the altitude is NaN
    ],
)
def test_unsupported_setpoints_are_refused_whole_with_a_statustext(mask, frame, fields):
    eng, g = mc()
    airborne_mc(g)
    f = eng.fleet
    g.velocity_sp(0, 0.5, 0.0, 0.0)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    before = (f.sp_kind.copy(), f.sp_pos.copy(), f.sp_vel.copy(), f.sp_time.copy())
    g.step()
    out = g.send(0, SetPositionTargetLocalNed(0, 1, 1, frame, mask, *fields))
    assert any(isinstance(m, Statustext) and "Setpoint refused" in m.text for m in out)
    after = (f.sp_kind, f.sp_pos, f.sp_vel, f.sp_time)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)  # nothing half-applied, watchdog not fed
    (pv,) = g.send(0, ParamRequestRead(1, 1, "SIM_RX_REFUSED", -1))
    assert wire_to_value(pv.param_type, pv.param_value) == 1


def test_nan_in_unused_setpoint_fields_is_fine():
    _, g = mc()
    airborne_mc(g)
    out = g.send(
        0, SetPositionTargetLocalNed(0, 1, 1, 1, 0x9C7, NAN, NAN, NAN, 1, 0, 0, NAN, NAN, NAN)
    )
    assert out == []
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED


def test_setpoint_clamped_to_the_profile_limits():
    eng, g = mc()
    airborne_mc(g)
    for _ in range(200):
        g.velocity_sp(0, 40.0, 0.0, -20.0)  # beyond 15 m/s and 3 m/s climb
        if eng.fleet.mode[0] != Mode.OFFBOARD:
            assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
        g.step(5)
    v = eng.fleet.state[0, 3:6]
    assert np.hypot(v[0], v[1]) == pytest.approx(15.0, abs=0.01)
    assert v[2] == pytest.approx(3.0, abs=0.01)


# ----------------------------------------------------------------------------- commands


def test_takeoff_hold_land_and_auto_disarm_like_px4():
    eng, g = mc(telemetry=True)
    f = eng.fleet
    assert f.on_ground[0] and not f.armed[0]
    assert g.cmd(0, MavCmd.NAV_TAKEOFF)[0] == MavResult.DENIED  # disarmed
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1, NAN)[0] == MavResult.ACCEPTED
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1, NAN)[0] == MavResult.ACCEPTED  # duplicate
    assert g.cmd(0, MavCmd.NAV_TAKEOFF)[0] == MavResult.ACCEPTED
    assert g.cmd(0, MavCmd.NAV_TAKEOFF)[0] == MavResult.ACCEPTED  # duplicate
    g.step(50)
    (es,) = [m for _, m in g.step(100, decode=True) if isinstance(m, ExtendedSysState)]
    assert es.landed_state == MavLandedState.TAKEOFF
    airborne_mc(g)  # waits for HOLD
    assert f.state[0, 2] == pytest.approx(2.5, abs=0.1)  # MIS_TAKEOFF_ALT
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 0)[0] == MavResult.DENIED  # in the air
    hold_point = f.target_pos[0].copy()
    assert g.mode(0, Px4Mode.HOLD) == MavResult.ACCEPTED  # already holding: no change
    np.testing.assert_array_equal(f.target_pos[0], hold_point)
    assert g.cmd(0, MavCmd.NAV_LAND)[0] == MavResult.ACCEPTED
    while not f.on_ground[0]:
        g.step()
        assert f.state[0, 5] >= -0.7 - 1e-6  # MPC_LAND_SPEED
    assert f.armed[0]
    g.step(150)
    assert f.armed[0]
    g.step(60)  # COM_DISARM_LAND = 2 s
    assert not f.armed[0]
    assert "Landing detected" in g.texts(0)


def test_forced_disarm_and_nan_arm_parameter():
    eng, g = mc()
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, NAN)[0] == MavResult.DENIED
    airborne_mc(g)
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 0, 21196)[0] == MavResult.ACCEPTED
    assert not eng.fleet.armed[0]


def test_unknown_commands_and_bad_mode_requests():
    eng, g = mc()
    assert g.cmd(0, 31000)[0] == MavResult.UNSUPPORTED
    assert g.cmd(0, MavCmd.DO_SET_MODE, 0, 4, 3)[0] == MavResult.DENIED  # no custom flag
    assert g.cmd(0, MavCmd.DO_SET_MODE, 1, 4, NAN)[0] == MavResult.DENIED
    assert g.cmd(0, MavCmd.DO_SET_MODE, 1, 9, 0)[0] == MavResult.DENIED  # no such mode
    assert g.mode(0, Px4Mode.MISSION) == MavResult.DENIED  # no mission uploaded
    assert g.mode(0, Px4Mode.HOLD) == MavResult.ACCEPTED
    # COMMAND_INT goes through the same handler.
    out = g.send(0, CommandInt(1, 1, 0, MavCmd.COMPONENT_ARM_DISARM, 0, 0, 1.0, NAN, NAN, NAN))
    assert [m.result for m in out if isinstance(m, CommandAck)] == [MavResult.ACCEPTED]
    assert eng.fleet.armed[0]


def test_messages_for_another_system_are_ignored_and_counted():
    eng, g = mc(count=2)
    out = g.send(0, CommandLong(2, 1, MavCmd.COMPONENT_ARM_DISARM, 0, 1, *[NAN] * 6))
    assert out == [] and not eng.fleet.armed.any()
    out = g.send(0, CommandLong(1, 99, MavCmd.COMPONENT_ARM_DISARM, 0, 1, *[NAN] * 6))
    assert out == [] and not eng.fleet.armed.any()  # another component
    (pv,) = g.send(0, ParamRequestRead(1, 1, "SIM_RX_OTHER_SYS", -1))
    assert wire_to_value(pv.param_type, pv.param_value) == 2
    # Broadcast (target 0) is for everyone.
    out = g.send(1, CommandLong(0, 0, MavCmd.COMPONENT_ARM_DISARM, 0, 1, *[NAN] * 6))
    assert eng.fleet.armed.tolist() == [False, True]


def test_request_message_and_message_intervals():
    _, g = mc(telemetry=True)
    res, extra = g.cmd(0, MavCmd.REQUEST_MESSAGE, 148)
    assert res == MavResult.ACCEPTED
    (av,) = extra
    assert av.capabilities & 4  # MAV_PROTOCOL_CAPABILITY_MISSION_INT
    res, extra = g.cmd(0, MavCmd.REQUEST_MESSAGE, 242)
    assert res == MavResult.ACCEPTED and isinstance(extra[0], HomePosition)
    assert g.cmd(0, MavCmd.REQUEST_MESSAGE, 9999)[0] == MavResult.DENIED
    assert g.cmd(0, MavCmd.REQUEST_AUTOPILOT_CAPABILITIES, 1)[1][0].capabilities & 4
    # 10 Hz GLOBAL_POSITION_INT, LOCAL_POSITION_NED off.
    assert g.cmd(0, MavCmd.SET_MESSAGE_INTERVAL, 33, 100_000)[0] == MavResult.ACCEPTED
    assert g.cmd(0, MavCmd.SET_MESSAGE_INTERVAL, 32, -1)[0] == MavResult.ACCEPTED
    assert g.cmd(0, MavCmd.SET_MESSAGE_INTERVAL, 12345, 1e6)[0] == MavResult.DENIED
    got = g.step(100, decode=True)
    assert sum(isinstance(m, GlobalPositionInt) for _, m in got) == 10
    assert not any(isinstance(m, LocalPositionNed) for _, m in got)
    res, (mi,) = g.cmd(0, MavCmd.GET_MESSAGE_INTERVAL, 33)
    assert (mi.message_id, mi.interval_us) == (33, 100_000)
    assert g.cmd(0, MavCmd.SET_MESSAGE_INTERVAL, 32, 0)[0] == MavResult.ACCEPTED  # default
    got = g.step(100, decode=True)
    assert sum(isinstance(m, LocalPositionNed) for _, m in got) == 50


# ----------------------------------------------------------------------------- telemetry


def test_telemetry_frames_homes_and_sim_timestamps():
    eng, g = mc(count=3, telemetry=True)
    got = g.step(100, decode=True)
    frame = LocalFrame(*eng.config.origin)
    homes = {m.src_system: m for _, m in got if isinstance(m, HomePosition)}
    assert len({(h.latitude, h.longitude) for h in homes.values()}) == 3  # distinct homes
    for k in range(3):
        sysid = k + 1
        hb = [m for kk, m in got if kk == k and isinstance(m, Heartbeat)]
        assert len(hb) == 1 and hb[0].autopilot == 12 and hb[0].type == 2
        assert hb[0].base_mode & 1 and hb[0].custom_mode == Px4Mode.HOLD.custom_mode
        lp = [m for kk, m in got if kk == k and isinstance(m, LocalPositionNed)]
        gp = [m for kk, m in got if kk == k and isinstance(m, GlobalPositionInt)]
        assert len(lp) == len(gp) == 50
        assert lp[-1].time_boot_ms == gp[-1].time_boot_ms <= 1000
        assert lp[-1].time_boot_ms >= 980
        # LOCAL is relative to this vehicle's home, which is 5 m east per vehicle.
        assert (lp[-1].x, lp[-1].y, lp[-1].z) == (0.0, 0.0, 0.0)
        lat, lon, _ = frame.to_geodetic(np.array([5.0 * k, 0.0, 0.0]))
        assert homes[sysid].latitude == round(float(lat) * 1e7)
        assert homes[sysid].longitude == round(float(lon) * 1e7)
        assert (gp[-1].lat, gp[-1].lon) == (homes[sysid].latitude, homes[sysid].longitude)
    # Fly vehicle 2 somewhere: GLOBAL = home + LOCAL through the same frame.
    airborne_mc(g, 1)
    g.velocity_sp(1, 3.0, 4.0, 0.0)
    assert g.mode(1, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(60):
        g.velocity_sp(1, 3.0, 4.0, 0.0)
        got = g.step(5, decode=True)
    lp = [m for kk, m in got if kk == 1 and isinstance(m, LocalPositionNed)][-1]
    gp = [m for kk, m in got if kk == 1 and isinstance(m, GlobalPositionInt)][-1]
    assert lp.time_boot_ms == gp.time_boot_ms  # the same step
    assert 0 <= eng.now() * 1000 - lp.time_boot_ms < 20.5
    assert lp.x > 5 and lp.y > 8
    enu = frame.to_enu(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3)
    local_from_global = enu - np.array([5.0, 0.0, 0.0])
    np.testing.assert_allclose(local_from_global, [lp.y, lp.x, -lp.z], atol=0.015)
    assert gp.relative_alt == round(-lp.z * 1000)
    assert (gp.vx, gp.vy) == (round(lp.vx * 100), round(lp.vy * 100))


def test_timesync_and_ping():
    _, g = mc()
    g.step(123)
    (ts,) = g.send(0, Timesync(0, 987654321))
    assert ts.ts1 == 987654321 and ts.tc1 == round(1.23 * 1e9)
    assert g.send(0, Timesync(5, 6)) == []  # not a request
    (p,) = g.send(0, Ping(42, 7, 0, 0))
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (42, 7, 245, 190)


class _StepWall:
    """A wall clock that moves only when told (for pacing without sleeping)."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def unix(self) -> float:
        return 1.7e9 + self.t


@pytest.mark.parametrize("lockstep", [False, True])
def test_timesync_between_paced_steps_reads_the_clock_not_the_last_step(lockstep):
    """A paced fleet answers TIMESYNC with its clock between steps (the last step's time
    plus the wall time since, x speed, capped at one step); sim time alone moves in steps
    of dt, so a peer's offset estimate would wander by up to dt. In lockstep the clock
    stands still between steps, as a lockstep SITL autopilot's does."""
    from protocol.clock import SimClock

    wall = _StepWall()
    clock = SimClock(0.01, speed=2.0, wall=wall)
    eng = SitlEngine(
        FleetConfig(count=1, profile=MULTICOPTER, rates_hz=QUIET), clock=clock, lockstep=lockstep
    )
    g = Gcs(eng)
    clock.anchor()
    g.step(5)
    wall.t += 0.002  # 2 ms of wall time at speed 2: 4 ms of the vehicle's clock
    (ts,) = g.send(0, Timesync(0, 1))
    assert ts.tc1 == (round(0.05 * 1e9) if lockstep else round(0.054 * 1e9))
    wall.t += 1.0  # the next step is late: the clock does not run past it
    (ts,) = g.send(0, Timesync(0, 2))
    assert ts.tc1 == (round(0.05 * 1e9) if lockstep else round(0.06 * 1e9))
    assert eng.now() == pytest.approx(0.05)  # sim time itself is the step's


# ----------------------------------------------------------------------------- parameters


def test_parameter_protocol():
    eng, g = mc()
    out = g.send(0, ParamRequestList(1, 1))
    names = [m.param_id for m in out]
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "SIM_TAU_V", "SIM_RX_BAD_CRC"} <= set(names)
    assert all(m.param_count == len(out) for m in out)
    assert sorted(m.param_index for m in out) == list(range(len(out)))
    (v,) = g.send(0, ParamRequestRead(1, 1, "", names.index("MIS_TAKEOFF_ALT")))
    assert v.param_id == "MIS_TAKEOFF_ALT" and v.param_value == pytest.approx(2.5)
    (v,) = g.send(0, ParamSet(1, 1, "MIS_TAKEOFF_ALT", 4.0, 9))
    assert (v.param_id, v.param_value, v.param_type) == ("MIS_TAKEOFF_ALT", 4.0, 9)
    airborne_mc(g)
    assert eng.fleet.state[0, 2] == pytest.approx(4.0, abs=0.1)
    out = g.send(0, ParamSet(1, 1, "SIM_RX_BAD_CRC", 5.0, 6))  # read-only: echo unchanged
    v = next(m for m in out if isinstance(m, ParamValue))
    assert wire_to_value(6, v.param_value) == 0
    assert any(isinstance(m, Statustext) and "read-only" in m.text for m in out)
    (e,) = g.send(0, ParamRequestRead(1, 1, "NO_SUCH_PARAM", -1))  # PARAM_ERROR
    assert (e.msg_name, e.values["param_id"], e.values["error"]) == (
        "PARAM_ERROR",
        "NO_SUCH_PARAM",
        1,
    )
    out = g.send(0, ParamSet(1, 1, "COM_OF_LOSS_T", NAN, 9))
    v = next(m for m in out if isinstance(m, ParamValue))
    assert v.param_value == pytest.approx(0.5)  # NaN refused


def test_time_constant_parameters_change_the_model():
    eng, g = mc()
    airborne_mc(g)
    g.send(0, ParamSet(1, 1, "SIM_TAU_V", 2.0, 9))
    g.velocity_sp(0, 1.0, 0.0, 0.0)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(40):  # 2 s = one time constant
        g.step(5)
        g.velocity_sp(0, 1.0, 0.0, 0.0)
    assert eng.fleet.state[0, 4] == pytest.approx(1 - math.exp(-1), abs=0.01)


# ----------------------------------------------------------------------------- missions


def _item(seq, lat, lon, alt, cmd=16, frame=6, p1=0.0, p2=0.0, current=0):
    return MissionItemInt(1, 1, seq, frame, cmd, current, 1, p1, p2, 0.0, NAN, lat, lon, alt, 0)


def _upload(g: Gcs, items) -> MissionAck:
    (req,) = g.send(0, MissionCount(1, 1, len(items), 0))
    assert isinstance(req, MissionRequestInt) and req.seq == 0
    out: list[Message] = []
    for it in items:
        out = g.send(0, it)
    (ack,) = [m for m in out if isinstance(m, MissionAck)]
    return ack


def _wp(eng, e, n, alt, seq, **kw):
    lat, lon, _ = LocalFrame(*eng.config.origin).to_geodetic(np.array([e, n, 0.0]))
    return _item(seq, round(float(lat) * 1e7), round(float(lon) * 1e7), alt, **kw)


def test_mission_upload_download_and_flight():
    eng, g = mc()
    items = [
        _item(0, 0, 0, 3.0, cmd=MavCmd.NAV_TAKEOFF, current=1),
        MissionItemInt(1, 1, 1, 2, MavCmd.DO_CHANGE_SPEED, 0, 1, 1, 3.0, -1, 0, 0, 0, NAN),
        _wp(eng, 10.0, 0.0, 5.0, 2),
        _wp(eng, 10.0, 10.0, 5.0, 3, p1=1.0),
        MissionItemInt(1, 1, 4, 2, 2000, 0, 1, 0, 0, 0, 0, 0, 0, 0),  # a camera item: skipped
        _wp(eng, 0.0, 10.0, 5.0, 5, cmd=MavCmd.NAV_LAND),
    ]
    # Out-of-order and duplicate items are answered by re-requesting the expected one.
    (req,) = g.send(0, MissionCount(1, 1, len(items), 0))
    assert req.seq == 0
    (req,) = g.send(0, items[1])
    assert req.seq == 0
    (req,) = g.send(0, items[0])
    assert req.seq == 1
    (req,) = g.send(0, items[0])
    assert req.seq == 1
    for it in items[1:-1]:
        (req,) = g.send(0, it)
    (ack,) = [m for m in g.send(0, items[-1]) if isinstance(m, MissionAck)]
    assert ack.type == MavMissionResult.ACCEPTED
    (ack2,) = g.send(0, items[-1])  # our ACK got lost, the GCS resends: ACK again
    assert ack2.type == MavMissionResult.ACCEPTED
    # Download gives the same items back.
    (cnt,) = g.send(0, MissionRequestList(1, 1, 0))
    assert cnt.count == len(items)
    for i, it in enumerate(items):
        (back,) = g.send(0, MissionRequestInt(1, 1, i, 0))
        assert isinstance(back, MissionItemInt)
        assert (back.seq, back.command, back.x, back.y, back.z, back.frame) == (
            i,
            it.command,
            it.x,
            it.y,
            it.z,
            it.frame,
        ) or (math.isnan(it.z) and math.isnan(back.z))
        assert (back.target_system, back.target_component) == (245, 190)
    # Fly it.
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED
    assert g.mode(0, Px4Mode.MISSION) == MavResult.ACCEPTED
    f = eng.fleet
    for _ in range(12000):
        g.step()
        if not f.armed[0]:
            break
    reached = [m.seq for _, _, m in g.events if isinstance(m, MissionItemReached)]
    assert reached == [0, 2, 3, 5]
    assert f.on_ground[0] and not f.armed[0]
    np.testing.assert_allclose(f.state[0, 0:2], [0.0, 10.0], atol=0.5)
    current = [m for _, _, m in g.events if isinstance(m, MissionCurrent)]
    assert current[-1].mission_state == 5  # MISSION_STATE_COMPLETE


def test_bad_missions_are_rejected_whole_and_the_old_one_kept():
    eng, g = mc()
    good = [_wp(eng, 1.0, 1.0, 5.0, 0, current=1), _wp(eng, 2.0, 2.0, 5.0, 1)]
    ack = _upload(g, good)
    assert ack.type == MavMissionResult.ACCEPTED
    bad_cmd = [_wp(eng, 1.0, 1.0, 5.0, 0), _wp(eng, 2.0, 2.0, 5.0, 1, cmd=84)]  # VTOL takeoff
    ack = _upload(g, bad_cmd)
    assert ack.type == MavMissionResult.UNSUPPORTED
    bad_frame = [_wp(eng, 1.0, 1.0, 5.0, 0, frame=1)]
    ack = _upload(g, bad_frame)
    assert ack.type == MavMissionResult.UNSUPPORTED_FRAME
    (cnt,) = g.send(0, MissionRequestList(1, 1, 0))
    assert cnt.count == 2  # the good one is still there
    (ack,) = g.send(0, MissionItem(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 1, 1, 1, 0))
    assert ack.type == MavMissionResult.UNSUPPORTED  # legacy float items
    (ack,) = [m for m in g.send(0, MissionClearAll(1, 1, 0)) if isinstance(m, MissionAck)]
    assert ack.type == MavMissionResult.ACCEPTED
    (cnt,) = g.send(0, MissionRequestList(1, 1, 0))
    assert cnt.count == 0


# ----------------------------------------------------------------------------- bad input


def test_garbage_is_counted_in_parameters_sys_status_and_a_statustext():
    eng, g = mc(telemetry=True)
    good = encode(CommandLong(1, 1, MavCmd.COMPONENT_ARM_DISARM, 0, 1, *[NAN] * 6), **GCS)
    bad = bytearray(good)
    bad[-2] ^= 0x55
    assert eng.receive(0, bytes(bad)) == []
    assert not eng.fleet.armed[0]  # the corrupted command was not acted on
    eng.receive(0, b"\x00\x01\x02 not mavlink")
    eng.receive(
        0, bytes([0xFD, 1, 0, 0, 0, 245, 190]) + (50_000).to_bytes(3, "little") + b"\x00\x00\x00"
    )
    g.step(300)
    texts = [t for t in g.texts(0) if t.startswith("RX drop")]
    assert texts and "crc 1" in texts[0] and "unk 1" in texts[0]
    vals = {}
    for name in ("SIM_RX_BAD_CRC", "SIM_RX_MALFORMED", "SIM_RX_UNKNOWN"):
        (pv,) = g.send(0, ParamRequestRead(1, 1, name, -1))
        vals[name] = wire_to_value(pv.param_type, pv.param_value)
    assert vals == {"SIM_RX_BAD_CRC": 1, "SIM_RX_MALFORMED": 1, "SIM_RX_UNKNOWN": 1}
    sys_status = [m for _, m in g.step(100, decode=True) if m.msg_name == "SYS_STATUS"]
    assert sys_status[0].errors_count1 == 1 and sys_status[0].errors_comm == 3
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED  # still answers


def test_fixed_wing_takes_off_loiters_and_lands_without_hovering():
    eng = SitlEngine(FleetConfig(count=1, profile=FIXED_WING, rates_hz=QUIET))
    g = Gcs(eng)
    f = eng.fleet
    assert f.on_ground[0] and not f.armed[0]  # no mission: parked at home
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED
    assert g.cmd(0, MavCmd.NAV_TAKEOFF)[0] == MavResult.ACCEPTED
    lift_speed = None
    for _ in range(6000):
        g.step()
        if lift_speed is None and not f.on_ground[0]:
            lift_speed = f.speed()[0]
        if f.mode[0] == Mode.HOLD:
            break
    assert lift_speed is not None and lift_speed >= 10.0  # rotates at v_min, not before
    assert f.state[0, 2] == pytest.approx(30.0, abs=1.0)  # MIS_TAKEOFF_ALT (fixed-wing)
    g.step(2000)
    assert min(f.speed()[0], 100) >= 10.0 and f.state[0, 2] == pytest.approx(30.0, abs=1.0)
    assert g.cmd(0, MavCmd.NAV_LAND)[0] == MavResult.ACCEPTED
    airborne_speeds = []
    for _ in range(10000):
        g.step()
        if not f.on_ground[0]:
            airborne_speeds.append(f.speed()[0])
        if not f.armed[0]:
            break
    assert min(airborne_speeds) >= 10.0 * 0.99  # never below v_min in the air
    assert f.on_ground[0] and not f.armed[0] and f.speed()[0] == 0.0
    assert "Landing detected" in g.texts(0)


def test_return_to_launch_flies_home_and_lands():
    eng, g = mc()
    airborne_mc(g)
    g.velocity_sp(0, 4.0, 3.0, 0.0)
    assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
    for _ in range(60):
        g.step(5)
        g.velocity_sp(0, 4.0, 3.0, 0.0)
    f = eng.fleet
    assert np.hypot(*(f.state[0, 0:2] - f.home[0, 0:2])) > 10
    assert g.cmd(0, MavCmd.NAV_RETURN_TO_LAUNCH)[0] == MavResult.ACCEPTED
    for _ in range(8000):
        g.step()
        if not f.armed[0]:
            break
    assert f.mode[0] == Mode.RTL and f.on_ground[0] and not f.armed[0]
    np.testing.assert_allclose(f.state[0, 0:2], f.home[0, 0:2], atol=1.2)  # NAV_ACC_RAD


def test_cli_arguments_and_errors(capsys):
    from vehicle_sim.cli import build_parser, config_from_args, main

    args = build_parser().parse_args(
        ["--count", "3", "--profile", "fixed-wing", "--home", "46.5,6.6,400", "--dt", "0.02"]
    )
    cfg = config_from_args(args)
    assert (cfg.count, cfg.profile.name, cfg.origin, cfg.dt) == (
        3,
        "fixed-wing",
        (46.5, 6.6, 400.0),
        0.02,
    )
    mission = str(__import__("sitl_helpers").ROOT / "missions" / "paper-section4.yaml")
    cfg = config_from_args(build_parser().parse_args(["--mission", mission]))
    assert cfg.count == 6 and cfg.profile.limits.v_min == 10.0 and cfg.ids == (1, 2, 3, 4, 5, 6)
    assert main(["--mission", mission, "--count", "3"]) == 2
    assert "mission has 6 vehicles" in capsys.readouterr().err
    assert main(["--mission", mission, "--profile", "multicopter"]) == 2
    assert main(["--listen", "notaport"]) == 2
    with pytest.raises(SystemExit):
        main(["--speed", "0"])
    with pytest.raises(SystemExit):
        main(["--home", "95,0,0"])


def test_offboard_touchdown_and_lift_off_again():
    eng, g = mc()
    f = eng.fleet
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED

    def fly(z_ned: float, seconds: float) -> None:
        sp = SetPositionTargetLocalNed(0, 1, 1, 1, 0xDE3, NAN, NAN, z_ned, 0.0, 0.0)
        for _ in range(round(seconds * 20)):
            g.send(0, sp)
            if f.mode[0] != Mode.OFFBOARD:
                assert g.mode(0, Px4Mode.OFFBOARD) == MavResult.ACCEPTED
            g.step(5)

    fly(-3.0, 8.0)  # offboard from the ground: lifts off
    assert not f.on_ground[0] and f.state[0, 2] == pytest.approx(3.0, abs=0.05)
    fly(1.0, 4.0)  # commanded below the ground: touches down (~3.3 s), still armed
    assert f.on_ground[0] and f.state[0, 2] == 0.0 and f.armed[0]
    fly(-2.0, 8.0)  # climbs again from the ground
    assert not f.on_ground[0] and f.state[0, 2] == pytest.approx(2.0, abs=0.05)
    fly(1.0, 6.0)  # down again, and auto-disarmed after COM_DISARM_LAND
    assert f.on_ground[0] and not f.armed[0]
    assert g.cmd(0, MavCmd.COMPONENT_ARM_DISARM, 1)[0] == MavResult.ACCEPTED  # re-armed
    fly(-2.0, 8.0)  # in OFFBOARD still: climbs
    assert not f.on_ground[0] and f.state[0, 2] == pytest.approx(2.0, abs=0.05)
