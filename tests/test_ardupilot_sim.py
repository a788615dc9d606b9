"""The ArduPilot personality of the simulated vehicles (no sockets: the engine driven
directly), and the dialect encodings both ends share."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from protocol.codec import Decoder, Encoder
from protocol.dialect import Dialect, dialect_of, heading_deg, plane_reference_fields
from protocol.enums import MavAutopilot, MavCmd, MavFrame, MavResult, MavType
from protocol.messages import (
    CommandAck,
    CommandInt,
    CommandLong,
    Heartbeat,
    ParamRequestRead,
    ParamSet,
    ParamValue,
)
from protocol.setpoint import velocity_altitude_setpoint
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Guidance, Mode
from vehicle_sim.profiles import PROFILES

pytestmark = pytest.mark.timeout(60)

ENC = Encoder(255, 190)


def _engine(profile: str, autopilots=("px4", "ardupilot"), **params) -> SitlEngine:
    st = np.zeros((len(autopilots), 6))
    st[:, 2] = 100.0
    st[:, 3] = 30.0
    st[:, 0] = 60.0 * np.arange(len(autopilots))
    cfg = FleetConfig(
        count=len(autopilots),
        profile=PROFILES[profile],
        initial_state=st,
        autopilots=tuple(autopilots),
        params=params,
    )
    return SitlEngine(cfg)


def _send(e: SitlEngine, k: int, msg) -> list:
    out = []
    for d in e.receive(k, ENC.encode(msg)):
        out += Decoder().decode(d)
    return out


def _cmd(e, k, command, *p, cls=CommandLong, **kw):
    if cls is CommandLong:
        params = {f"param{i + 1}": v for i, v in enumerate(p)}
        msg = CommandLong(target_system=k + 1, target_component=1, command=command, **params)
    else:
        params = {f"param{i + 1}": v for i, v in enumerate(p)}
        msg = CommandInt(target_system=k + 1, target_component=1, command=command, **params, **kw)
    acks = [m for m in _send(e, k, msg) if isinstance(m, CommandAck)]
    assert len(acks) == 1
    return acks[0].result


def _heartbeat(e, k) -> Heartbeat:
    (hb,) = Decoder().decode(e.telemetry.one(k, Heartbeat.msg_id, e.seq))
    return hb


@pytest.mark.parametrize(
    ("profile", "guided", "loiter"), [("multicopter", 4, 5), ("fixed-wing", 15, 12)]
)
def test_heartbeat_and_modes_are_ardupilots_and_px4_stays_px4(profile, guided, loiter):
    e = _engine(profile)
    px4, ap = _heartbeat(e, 0), _heartbeat(e, 1)
    assert px4.autopilot == MavAutopilot.PX4 and ap.autopilot == MavAutopilot.ARDUPILOTMEGA
    assert ap.type == (MavType.QUADROTOR if profile == "multicopter" else MavType.FIXED_WING)
    # GUIDED needs no setpoint stream (PX4's OFFBOARD does)
    assert _cmd(e, 1, MavCmd.DO_SET_MODE, 1, guided) == MavResult.ACCEPTED
    assert _heartbeat(e, 1).custom_mode == guided
    assert _cmd(e, 0, MavCmd.DO_SET_MODE, 1, 6, 0) == MavResult.DENIED
    assert _cmd(e, 1, MavCmd.DO_SET_MODE, 1, loiter) == MavResult.ACCEPTED
    assert _heartbeat(e, 1).custom_mode == loiter and e.fleet.mode[1] == Mode.HOLD
    # a mode number the vehicle has not: FAILED, as ArduPilot answers
    assert _cmd(e, 1, MavCmd.DO_SET_MODE, 1, 99) == MavResult.FAILED
    assert _cmd(e, 1, MavCmd.DO_SET_MODE, 1, float("nan")) == MavResult.FAILED


def test_copter_takes_velocity_only_in_guided_stops_on_px4s_mask_and_times_out():
    e = _engine("multicopter", ("ardupilot",))
    f = e.fleet
    vel = velocity_altitude_setpoint(1, 5.0, 0.0, -100.0)  # PX4's 0xDE3
    good = replace(vel, type_mask=0xDC7, vz=-1.0)
    _send(e, 0, good)  # not in GUIDED: ignored, not refused
    assert f.sp_kind[0] == 0 and e.rx_stats()["setpoint_refused"] == 0
    assert _cmd(e, 0, MavCmd.DO_SET_MODE, 1, 4) == MavResult.ACCEPTED
    _send(e, 0, good)
    e.step()
    assert np.allclose(f.sp_vel[0], [0.0, 5.0, 1.0]) and f.guidance[0] == Guidance.OFFBOARD
    _send(e, 0, vel)  # velocity + altitude: no valid combination for ArduCopter -> stop
    assert np.allclose(f.sp_vel[0], 0.0) and e.rx_stats()["setpoint_refused"] == 1
    _send(e, 0, good)
    for _ in range(250):  # 2.5 s: inside GUID_TIMEOUT (3 s)
        e.step()
    assert np.allclose(f.sp_vel[0], [0.0, 5.0, 1.0])
    for _ in range(100):  # past it: stopped, still GUIDED (no PX4 offboard-loss failsafe)
        e.step()
    assert np.allclose(f.sp_vel[0], 0.0) and f.mode[0] == Mode.OFFBOARD
    assert _heartbeat(e, 0).custom_mode == 4


def test_plane_guided_change_commands_fly_what_px4_flies_with_the_same_references():
    e = _engine("fixed-wing", ("px4", "ardupilot"), SIM_CLAMP_SP=0)
    # refused outside GUIDED, as ArduPlane does
    assert _cmd(e, 1, MavCmd.GUIDED_CHANGE_SPEED, 0, 30.0, cls=CommandInt) == MavResult.FAILED
    for _ in range(3):  # PX4: a setpoint stream first, then OFFBOARD
        _send(e, 0, velocity_altitude_setpoint(1, 30.0, 0.0, -100.0))
        e.step()
    assert _cmd(e, 0, MavCmd.DO_SET_MODE, 1, 6, 0) == MavResult.ACCEPTED
    assert _cmd(e, 1, MavCmd.DO_SET_MODE, 1, 15) == MavResult.ACCEPTED
    home_up = e.fleet.home[:, 2]
    for k in range(300):
        ref = np.array([[30 + 5 * np.sin(k / 30), 10 * np.cos(k / 50), 100 + 5 * np.sin(k / 40)]])
        _send(e, 0, velocity_altitude_setpoint(1, ref[0, 1], ref[0, 0], -(ref[0, 2])))
        fields = plane_reference_fields(ref, home_up[1:], 0, np.array([50.0]), (0, 1e3))
        for cmd, fl in fields.items():
            kw = {n: v if n in ("x", "frame") else float(np.ravel(v)[0]) for n, v in fl.items()}
            p = {n: kw.pop(n) for n in ("param1", "param2", "param3") if n in kw}
            msg = CommandInt(target_system=2, target_component=1, command=int(cmd), **p, **kw)
            assert _send(e, 1, msg)[0].result == MavResult.ACCEPTED
        e.step()
    s = e.fleet.state
    d = s[1] - s[0]
    d[0] -= 60.0  # the second vehicle started 60 m east
    assert np.abs(d).max() < 1e-4, d  # float32 on the wire: speed and heading degrees
    # no timeout on them: ten seconds without a command, it keeps flying them; the PX4
    # vehicle's offboard-loss failsafe put it in HOLD long ago
    sp = e.fleet.sp_vel[1].copy()
    for _ in range(1000):
        e.step()
    assert e.fleet.mode[1] == Mode.OFFBOARD and e.fleet.guidance[1] == Guidance.OFFBOARD
    assert np.array_equal(e.fleet.sp_vel[1], sp) and e.fleet.mode[0] == Mode.HOLD


def test_plane_refuses_what_arduplane_refuses():
    e = _engine("fixed-wing", ("ardupilot",))
    assert _cmd(e, 0, MavCmd.DO_SET_MODE, 1, 15) == MavResult.ACCEPTED
    v_max = float(e.params.values["SIM_V_MAX"][0])
    speed, heading, alt = (
        MavCmd.GUIDED_CHANGE_SPEED,
        MavCmd.GUIDED_CHANGE_HEADING,
        MavCmd.GUIDED_CHANGE_ALTITUDE,
    )
    assert _cmd(e, 0, speed, 0, v_max + 1, cls=CommandInt) == MavResult.DENIED
    assert _cmd(e, 0, speed, 1, 30.0, cls=CommandInt) == MavResult.DENIED  # groundspeed
    assert _cmd(e, 0, speed, 0, float("nan"), cls=CommandInt) == MavResult.DENIED
    assert _cmd(e, 0, heading, 0, 360.0, 10.0, cls=CommandInt) == MavResult.DENIED
    assert _cmd(e, 0, heading, 2, 90.0, 10.0, cls=CommandInt) == MavResult.DENIED
    rel = int(MavFrame.GLOBAL_RELATIVE_ALT)
    assert _cmd(e, 0, alt, 0, 0, 0, cls=CommandInt, z=0.0, frame=rel) == MavResult.DENIED
    assert _cmd(e, 0, alt, 0, 0, 0, cls=CommandInt, z=-1.0, frame=rel) == MavResult.DENIED
    assert _cmd(e, 0, alt, 0, 0, 0, cls=CommandInt, z=120.0, frame=9) == MavResult.DENIED
    assert _cmd(e, 0, alt, 0, 0, 0, cls=CommandInt, z=120.0, frame=rel) == MavResult.ACCEPTED
    assert _cmd(e, 0, heading, 0, 90.0, 10.0, cls=CommandInt) == MavResult.ACCEPTED
    assert e.fleet.guidance[0] == Guidance.OFFBOARD
    assert np.allclose(e.fleet.sp_pos[0, 2], 120.0)
    assert e.rx_stats()["command_refused"] == 8


@pytest.mark.parametrize(
    ("profile", "name", "internal", "scale"),
    [
        ("multicopter", "WPNAV_SPEED", "MPC_XY_CRUISE", 100.0),
        ("multicopter", "RTL_ALT", "RTL_RETURN_ALT", 100.0),
        ("multicopter", "WPNAV_SPEED_DN", "SIM_VZ_MIN", -100.0),
        ("fixed-wing", "AIRSPEED_MAX", "SIM_V_MAX", 1.0),
        ("fixed-wing", "WP_LOITER_RAD", "NAV_LOITER_RAD", 1.0),
    ],
)
def test_parameters_have_ardupilots_names_and_units(profile, name, internal, scale):
    e = _engine(profile, ("ardupilot",))
    (pv,) = _send(e, 0, ParamRequestRead(1, 1, name, -1))
    assert isinstance(pv, ParamValue) and pv.param_id == name
    assert pv.param_value == pytest.approx(e.params.values[internal][0] * scale, rel=1e-6)
    new = pv.param_value * 0.9
    (pv2,) = _send(e, 0, ParamSet(1, 1, name, new, pv.param_type))
    assert pv2.param_value == pytest.approx(new, rel=1e-6)
    assert e.params.values[internal][0] == pytest.approx(new / scale, rel=1e-6)
    # PX4's name is not there; a refused set changes nothing and says why
    err = _send(e, 0, ParamRequestRead(1, 1, "COM_OF_LOSS_T", -1))
    assert err[0].msg_name == "PARAM_ERROR"
    replies = _send(e, 0, ParamSet(1, 1, name, float("nan"), pv.param_type))
    assert replies[0].msg_name == "PARAM_ERROR" and replies[1].param_value == pytest.approx(new)


def test_guid_timeout_is_a_parameter_and_bounded():
    e = _engine("multicopter", ("ardupilot",))
    (pv,) = _send(e, 0, ParamRequestRead(1, 1, "GUID_TIMEOUT", -1))
    assert pv.param_value == 3.0
    assert _send(e, 0, ParamSet(1, 1, "GUID_TIMEOUT", 9.0, 9))[0].msg_name == "PARAM_ERROR"
    assert _send(e, 0, ParamSet(1, 1, "GUID_TIMEOUT", 1.0, 9))[0].param_value == 1.0


def test_dialects_from_heartbeats_and_their_mode_commands():
    assert dialect_of(MavAutopilot.PX4, MavType.FIXED_WING) is Dialect.PX4
    assert dialect_of(MavAutopilot.ARDUPILOTMEGA, MavType.QUADROTOR) is Dialect.ARDUCOPTER
    assert dialect_of(MavAutopilot.ARDUPILOTMEGA, MavType.FIXED_WING) is Dialect.ARDUPLANE
    assert dialect_of(MavAutopilot.GENERIC, MavType.QUADROTOR) is None
    assert Dialect.PX4.set_mode_params(Dialect.PX4.guided_custom_mode, False) == (1.0, 6.0, 0.0)
    assert Dialect.PX4.set_mode_params(Dialect.PX4.hold_custom_mode, True)[1:] == (4.0, 3.0)
    assert Dialect.ARDUCOPTER.set_mode_params(4, False) == (1.0, 4.0)
    assert Dialect.ARDUPLANE.is_guided(15) and not Dialect.ARDUPLANE.is_guided(4)
    assert Dialect.ARDUPLANE.hold_custom_mode == 12 and Dialect.ARDUCOPTER.hold_custom_mode == 5
    # a course just west of north rounds to 360.0 in float32: sent as 0, not refused
    h = heading_deg(np.array([-1e-9, 1.0, 0.0]), np.array([1.0, 0.0, -1.0]))
    assert h.tolist() == [0.0, 90.0, 180.0]
    f = plane_reference_fields(
        np.array([[3.0, 4.0, 150.0]]), np.array([50.0]), 1234, np.array([9.0]), (10.0, 20.0)
    )
    assert f[MavCmd.GUIDED_CHANGE_SPEED]["param2"].tolist() == [10.0]  # clipped into the band
    assert f[MavCmd.GUIDED_CHANGE_ALTITUDE]["z"].tolist() == [100.0]
    assert f[MavCmd.GUIDED_CHANGE_HEADING]["x"] == 1234
