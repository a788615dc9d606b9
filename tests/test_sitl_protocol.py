"""Unit tests of the protocol layer: codec, geo, clock, setpoint masks, PX4 modes, UDP."""

from __future__ import annotations

import asyncio
import math
import random
import struct
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as pm

from protocol import enums
from protocol.clock import SimClock, WallClock
from protocol.codec import BatchEncoder, Decoder, Encoder, concat_rows, encode
from protocol.geo import LocalFrame, enu_to_ned, ned_to_enu
from protocol.messages import (
    MESSAGE_TYPES,
    CommandLong,
    GenericMessage,
    GlobalPositionInt,
    Heartbeat,
    LocalPositionNed,
    Statustext,
)
from protocol.px4 import Px4Mode, custom_mode, decode_custom_mode, mode_from_main_sub
from protocol.setpoint import (
    SetpointKind,
    classify_type_mask,
    velocity_altitude_setpoint,
    yaw_used,
)
from protocol.udp import Datagram, Inbox, UdpEndpoint, parse_host_port

# ----------------------------------------------------------------------------- codec


def _pm_frame(msg, sysid=1, compid=1, seq=0) -> bytes:
    mav = pm.MAVLink(None, sysid, compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


def _random_value(ftype: str, rng: random.Random):
    if ftype in ("float", "double"):
        return rng.choice([0.0, 1.5, -2.25, 1e6, rng.uniform(-1e3, 1e3)])
    if ftype == "char":
        return "".join(rng.choice("ABCXYZ_019") for _ in range(rng.randrange(0, 10)))
    bits = int("".join(c for c in ftype if c.isdigit()))
    if ftype.startswith("u"):
        return rng.randrange(0, 2**bits)
    return rng.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))


def _random_message(cls, rng: random.Random):
    pmcls = pm.mavlink_map[cls.msg_id]
    types = dict(zip(pmcls.fieldnames, pmcls.fieldtypes, strict=True))
    alen = dict(zip(pmcls.ordered_fieldnames, pmcls.array_lengths, strict=True))
    kw = {}
    for name in pmcls.fieldnames:
        t = types[name]
        if alen[name] and t != "char":
            kw[name] = tuple(
                float(_random_value(t, rng)) if t in ("float", "double") else _random_value(t, rng)
                for _ in range(alen[name])
            )
        else:
            v = _random_value(t, rng)
            kw[name] = float(v) if t in ("float", "double") else v
    return cls(**kw)


def test_typed_messages_match_pymavlink_definitions():
    for msgid, cls in MESSAGE_TYPES.items():
        pmcls = pm.mavlink_map[msgid]
        assert cls.msg_name == pmcls.msgname
        assert tuple(f.name for f in fields(cls) if not f.kw_only) == tuple(pmcls.fieldnames)


@pytest.mark.parametrize("cls", sorted(MESSAGE_TYPES.values(), key=lambda c: c.msg_id))
def test_every_typed_message_round_trips_and_pymavlink_agrees(cls):
    rng = random.Random(cls.msg_id)
    for _ in range(5):
        msg = _random_message(cls, rng)
        frame = encode(msg, system=7, component=1, seq=33)
        # pymavlink decodes our frame to the same values ...
        rx = pm.MAVLink(None, 255, 190)
        (pmmsg,) = rx.parse_buffer(frame)
        assert pmmsg.get_type() == cls.msg_name
        assert (pmmsg.get_srcSystem(), pmmsg.get_seq()) == (7, 33)
        # ... and our decoder gives back the message we encoded (floats via float32).
        dec = Decoder()
        (back,) = dec.decode(frame)
        assert type(back) is cls
        assert (back.src_system, back.src_component, back.packet_seq) == (7, 1, 33)
        for name, want in msg.fields_dict().items():
            got = getattr(back, name)
            if isinstance(want, float):
                assert got == pytest.approx(float(np.float32(want)), rel=1e-7, abs=1e-30)
            elif isinstance(want, tuple) and want and isinstance(want[0], float):
                assert np.allclose(got, np.float32(want))
            else:
                assert got == want, name
        assert dec.counters.messages == 1 and dec.counters.errors == 0


def test_decoder_handles_pymavlink_frames_and_several_per_datagram():
    msgs = [
        pm.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        pm.MAVLink_command_long_message(1, 1, 400, 0, 1, math.nan, 0, 0, 0, 0, 0),
        pm.MAVLink_statustext_message(4, b"hello", 0, 0),
    ]
    data = b"".join(_pm_frame(m, 245, 190, i) for i, m in enumerate(msgs))
    out = Decoder().decode(data)
    assert [type(m) for m in out] == [Heartbeat, CommandLong, Statustext]
    assert math.isnan(out[1].param2) and out[1].param1 == 1.0
    assert out[2].text == "hello"
    assert all(m.src_system == 245 for m in out)


def test_bad_crc_is_counted_and_dropped_and_the_next_frame_survives():
    good = _pm_frame(pm.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    dec = Decoder()
    out = dec.decode(bytes(bad) + good)
    assert len(out) == 1 and isinstance(out[0], CommandLong)
    assert dec.counters.bad_crc == 1
    bad2 = bytearray(good)
    bad2[12] ^= 0x01  # a payload bit
    assert dec.decode(bytes(bad2)) == []
    assert dec.counters.bad_crc == 2


def test_unknown_msgid_truncation_and_garbage_are_counted():
    dec = Decoder()
    # A well-formed MAVLink 2 frame with a message id the dialect does not know.
    payload = b"\x01\x02\x03"
    hdr = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + (60_000).to_bytes(3, "little")
    assert dec.decode(hdr + payload + b"\x00\x00") == []
    assert dec.counters.unknown_msgid == 1
    good = _pm_frame(pm.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))
    assert dec.decode(good[:-3]) == []  # cut short by the end of the datagram
    assert dec.counters.malformed >= 1
    before = dec.counters.malformed
    out = dec.decode(b"garbage!" + good + b"\x00\x01trailing")
    assert len(out) == 1
    assert dec.counters.malformed == before + 2
    assert dec.decode(b"") == []


def test_mavlink1_and_signed_frames_are_parsed():
    v1 = pm.MAVLink(None, 3, 1)
    f1 = bytes(pm.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(v1, force_mavlink1=True))
    signer = pm.MAVLink(None, 4, 1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    f2 = bytes(pm.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(signer))
    seen = []
    dec = Decoder(verify_signature=lambda frame, s, c: seen.append((len(frame), s)) or True)
    out = dec.decode(f1 + f2)
    assert [m.src_system for m in out] == [3, 4]
    assert out[1].signed and not out[0].signed
    assert dec.counters.mavlink1 == 1 and dec.counters.signed == 1
    assert seen == [(len(f2), 4)]
    reject = Decoder(verify_signature=lambda *a: False)
    assert reject.decode(f2) == [] and reject.counters.bad_signature == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_decoder_never_raises_on_garbage(data):
    dec = Decoder()
    out = dec.decode(data)
    assert isinstance(out, list)
    assert dec.counters.datagrams == 1


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 44), st.integers(1, 255))
def test_a_corrupted_byte_never_yields_a_message(pos, flip):
    good = _pm_frame(pm.MAVLink_command_long_message(1, 1, 21, 0, *([math.nan] * 7)))
    bad = bytearray(good)
    bad[pos % len(bad)] ^= flip
    dec = Decoder()
    assert dec.decode(bytes(bad)) == []  # CRC-16 catches every single-byte error
    assert dec.counters.errors >= 1
    # ... and the next, intact frame in the same datagram still comes through.
    out = Decoder().decode(bytes(bad) + good)
    assert len(out) <= 1 and all(isinstance(m, CommandLong) and m.command == 21 for m in out)


def test_generic_message_for_types_without_a_class():
    frame = _pm_frame(pm.MAVLink_vibration_message(5, 0.1, 0.2, 0.3, 1, 2, 3))
    (m,) = Decoder().decode(frame)
    assert isinstance(m, GenericMessage) and m.msg_name == "VIBRATION" and m.msg_id == 241
    assert m.values["clipping_1"] == 2
    with pytest.raises(TypeError):
        m.values["clipping_1"] = 3  # type: ignore[index]
    again = Decoder().decode(encode(m, system=1, component=1))
    assert again[0].values == m.values


def test_encoder_sequence_numbers_wrap():
    enc = Encoder(9, 1, seq=254)
    seqs = [Decoder().decode(enc.encode(Heartbeat()))[0].packet_seq for _ in range(3)]
    assert seqs == [254, 255, 0]


def test_batch_encoder_is_byte_identical_to_pymavlink():
    rng = np.random.default_rng(1)
    n = 64
    be = BatchEncoder(GlobalPositionInt)
    vals = {
        "time_boot_ms": rng.integers(0, 2**32, n),
        "lat": rng.integers(-(2**31), 2**31, n),
        "lon": np.where(rng.random(n) < 0.3, 0, rng.integers(-(2**31), 2**31, n)),
        "alt": rng.integers(-1000, 10**6, n),
        "relative_alt": 0,
        "vx": rng.integers(-3000, 3000, n),
        "vy": 0,
        "vz": np.where(rng.random(n) < 0.5, 0, 5),
        "hdg": np.where(rng.random(n) < 0.5, 0, rng.integers(0, 36000, n)),
    }
    vals["time_boot_ms"][:5] = 0  # exercise an all-zero payload tail
    sysid = rng.integers(1, 256, n)
    seq = rng.integers(0, 256, n)
    batch = be.encode(vals, system=sysid, component=1, seq=seq)
    for i in range(n):
        args = [int(np.broadcast_to(vals[f], (n,))[i]) for f in be.field_names]
        ref = _pm_frame(
            pm.MAVLink_global_position_int_message(*args), int(sysid[i]), 1, int(seq[i])
        )
        assert batch.frame(i) == ref
    # An all-zero payload is truncated to one byte, as pymavlink does.
    zero = BatchEncoder("HEARTBEAT").encode({}, system=1, component=1, seq=0)
    assert zero.frame(0) == _pm_frame(pm.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0))


def test_concat_rows_joins_frames_per_sender_in_order():
    a = BatchEncoder(LocalPositionNed).encode(
        {"x": [1.0, 2.0, 3.0]}, system=[1, 2, 3], component=1, seq=0
    )
    b = BatchEncoder(Heartbeat).encode({"type": 2}, system=[3, 1], component=1, seq=1)
    senders, data, off = concat_rows([(np.array([0, 1, 2]), a), (np.array([2, 0]), b)], 4)
    assert senders.tolist() == [0, 1, 2]
    per = {int(k): Decoder().decode(data[off[j] : off[j + 1]]) for j, k in enumerate(senders)}
    assert [type(m) for m in per[0]] == [LocalPositionNed, Heartbeat]
    assert [type(m) for m in per[1]] == [LocalPositionNed]
    assert per[2][0].x == 3.0 and per[2][1].src_system == 3


def test_enum_values_match_pymavlink():
    for enum_cls, prefix in [
        (enums.MavCmd, "MAV_CMD_"),
        (enums.MavResult, "MAV_RESULT_"),
        (enums.MavFrame, "MAV_FRAME_"),
        (enums.MavType, "MAV_TYPE_"),
        (enums.MavAutopilot, "MAV_AUTOPILOT_"),
        (enums.MavModeFlag, "MAV_MODE_FLAG_"),
        (enums.MavState, "MAV_STATE_"),
        (enums.MavLandedState, "MAV_LANDED_STATE_"),
        (enums.MavSeverity, "MAV_SEVERITY_"),
        (enums.MavParamType, "MAV_PARAM_TYPE_"),
        (enums.MavMissionResult, "MAV_MISSION_"),
        (enums.MavMissionType, "MAV_MISSION_TYPE_"),
        (enums.MissionState, "MISSION_STATE_"),
        (enums.MavProtocolCapability, "MAV_PROTOCOL_CAPABILITY_"),
        (enums.PositionTargetTypemask, "POSITION_TARGET_TYPEMASK_"),
    ]:
        for member in enum_cls:
            want = getattr(pm, prefix + member.name)
            assert int(member) == want, f"{enum_cls.__name__}.{member.name}"
    sensors = {
        "GYRO_3D": "MAV_SYS_STATUS_SENSOR_3D_GYRO",
        "ACCEL_3D": "MAV_SYS_STATUS_SENSOR_3D_ACCEL",
        "MAG_3D": "MAV_SYS_STATUS_SENSOR_3D_MAG",
        "ABSOLUTE_PRESSURE": "MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE",
        "GPS": "MAV_SYS_STATUS_SENSOR_GPS",
        "AHRS": "MAV_SYS_STATUS_AHRS",
        "PREARM_CHECK": "MAV_SYS_STATUS_PREARM_CHECK",
    }
    for member in enums.MavSysStatusSensor:
        assert int(member) == getattr(pm, sensors[member.name])


# ----------------------------------------------------------------------------- geo


def _vincenty(lat1, lon1, lat2, lon2) -> float:
    """Geodesic distance on WGS-84 (Vincenty's inverse formula), m: an independent oracle."""
    a, f = 6378137.0, 1 / 298.257223563
    b = a * (1 - f)
    L = math.radians(lon2 - lon1)
    U1 = math.atan((1 - f) * math.tan(math.radians(lat1)))
    U2 = math.atan((1 - f) * math.tan(math.radians(lat2)))
    sU1, cU1, sU2, cU2 = math.sin(U1), math.cos(U1), math.sin(U2), math.cos(U2)
    lam = L
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        ss = math.hypot(cU2 * sl, cU1 * sU2 - sU1 * cU2 * cl)
        if ss == 0:
            return 0.0
        cs = sU1 * sU2 + cU1 * cU2 * cl
        sig = math.atan2(ss, cs)
        sa = cU1 * cU2 * sl / ss
        c2a = 1 - sa * sa
        c2sm = cs - 2 * sU1 * sU2 / c2a if c2a else 0.0
        C = f / 16 * c2a * (4 + f * (4 - 3 * c2a))
        prev = lam
        lam = L + (1 - C) * f * sa * (sig + C * ss * (c2sm + C * cs * (-1 + 2 * c2sm**2)))
        if abs(lam - prev) < 1e-13:
            break
    u2 = c2a * (a * a - b * b) / (b * b)
    A = 1 + u2 / 16384 * (4096 + u2 * (-768 + u2 * (320 - 175 * u2)))
    B = u2 / 1024 * (256 + u2 * (-128 + u2 * (74 - 47 * u2)))
    ds = (
        B
        * ss
        * (
            c2sm
            + B
            / 4
            * (cs * (-1 + 2 * c2sm**2) - B / 6 * c2sm * (-3 + 4 * ss**2) * (-3 + 4 * c2sm**2))
        )
    )
    return b * A * (sig - ds)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-70, 70),
    st.floats(-179, 179),
    st.floats(-100, 3000),
    st.lists(st.floats(-10_000, 10_000), min_size=3, max_size=3),
)
def test_geo_round_trip_below_a_centimetre(lat0, lon0, alt0, enu):
    f = LocalFrame(lat0, lon0, alt0)
    p = np.array(enu)
    back = f.to_enu(*f.to_geodetic(p))
    assert np.abs(back - p).max() < 1e-4  # far below 1 cm (in fact ~1e-8 m)
    lat, lon, alt = 47.4 + (enu[0] % 0.05), 8.5 + (enu[1] % 0.05), enu[2]
    g = LocalFrame(47.4, 8.5, 400)
    la, lo, al = g.to_geodetic(g.to_enu(lat, lon, alt))
    assert (
        abs(float(la) - lat) < 1e-9 and abs(float(lo) - lon) < 1e-9 and abs(float(al) - alt) < 1e-6
    )


def test_geo_distances_agree_with_the_geodesic_to_centimetres_over_10_km():
    # Vincenty measures on the ellipsoid, so put the origin on it (at altitude h the plane
    # measures distances at that height, (1 + h/R) longer: 0.5 m per 7 km at 488 m).
    f = LocalFrame(47.397742, 8.545594, 0.0)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-7000, 7000, (40, 2))
    pts = np.vstack([pts, [[10_000, 0], [0, 10_000], [-10_000, 0], [7071, -7071]]])
    for e, n in pts:
        lat, lon, _ = f.to_geodetic(np.array([e, n, 0.0]))
        d_plane = math.hypot(e, n)
        d_true = _vincenty(47.397742, 8.545594, float(lat), float(lon))
        assert abs(d_plane - d_true) < 0.01, (e, n, d_plane - d_true)
    # Axes: +x is east, +y is north, z is altitude.
    lat, lon, alt = f.to_geodetic(np.array([0.0, 1000.0, 50.0]))
    assert float(lat) > 47.397742 and abs(float(lon) - 8.545594) < 1e-9 and float(alt) == 50.0
    lat, lon, _ = f.to_geodetic(np.array([1000.0, 0.0, 0.0]))
    assert float(lon) > 8.545594 and abs(float(lat) - 47.397742) < 1e-6


def test_enu_ned_swap():
    a = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert enu_to_ned(a).tolist() == [[2.0, 1.0, -3.0], [5.0, -4.0, 6.0]]
    assert np.array_equal(ned_to_enu(enu_to_ned(a)), a)


# ----------------------------------------------------------------------------- clock


class FakeWall(WallClock):
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


def test_sim_clock_time_is_steps_times_dt_and_wakes_sleepers():
    async def run():
        c = SimClock(0.01)
        woke = []

        async def sleeper(t):
            await c.sleep_until(t)
            woke.append((t, c.step))

        async with asyncio.TaskGroup() as tg:
            tg.create_task(sleeper(0.05))
            tg.create_task(sleeper(0.013))
            await asyncio.sleep(0)
            for _ in range(10):
                c.advance()
                await asyncio.sleep(0)
        assert woke == [(0.013, 2), (0.05, 5)]
        assert c.now() == 10 * 0.01
        await c.sleep_until(0.0)  # already past: returns at once

    asyncio.run(run())


def test_sim_clock_pacing_follows_speed_and_reanchors_when_far_behind():
    wall = FakeWall()
    c = SimClock(0.01, speed=10.0, wall=wall)
    c.anchor()
    assert c.steps_due() == 0
    wall.t += 0.0101  # 0.101 s of sim time at 10x
    assert c.steps_due() == 10
    c.advance(10)
    assert c.steps_due() == 0
    assert c.wall_deadline(11) == pytest.approx(100.011)
    wall.t += 5.0  # far behind: no burst of 5000 steps
    assert c.steps_due(max_steps=1000, max_lag=0.5) == 0 and c.overruns == 1
    free = SimClock(0.01, speed=math.inf, wall=wall)
    assert free.steps_due() == 1
    # slow motion: a step of 0.5 s of wall time (>= max_lag) still runs when it is due
    slow = SimClock(0.05, speed=0.1, wall=wall)
    slow.anchor()
    for k in range(1, 4):
        wall.t += 0.5 + 1e-6
        assert slow.steps_due(max_lag=0.5) == 1 and slow.overruns == 0
        slow.advance()
        assert slow.step == k
    wall.t += 0.5 + 0.6  # the next step due 0.6 s ago: re-anchored, no burst
    assert slow.steps_due(max_lag=0.5) == 0 and slow.overruns == 1
    with pytest.raises(ValueError):
        SimClock(0.0)


# ----------------------------------------------------------------------------- setpoints, PX4


def test_the_service_setpoint_masks_never_command_a_heading():
    """Both forms the service sends leave yaw and yaw rate ignored (0xDE3, 0xDC7) and keep
    their kind: with the yaw bit clear and yaw 0, PX4 would turn a multicopter north."""
    for kind in (SetpointKind.VELOCITY_ALTITUDE, SetpointKind.VELOCITY):
        mask = kind.heading_free_mask
        assert classify_type_mask(mask) is kind and not yaw_used(mask)
        assert mask & 0x800
    assert SetpointKind.VELOCITY.heading_free_mask == 0xDC7
    assert SetpointKind.VELOCITY_ALTITUDE.heading_free_mask == 0xDE3


def test_type_mask_classification():
    assert classify_type_mask(0x9C7) is SetpointKind.VELOCITY
    assert classify_type_mask(0x9F8) is SetpointKind.POSITION
    assert classify_type_mask(0x9C0) is SetpointKind.POSITION_VELOCITY
    assert classify_type_mask(0xDE3) is SetpointKind.VELOCITY_ALTITUDE
    assert classify_type_mask(0x1C7) is SetpointKind.VELOCITY  # yaw bits do not matter
    assert classify_type_mask(0xDC7) is SetpointKind.VELOCITY
    for bad in (0x0, 0xFFF, 0x9C3, 0x9FF, 0x838, 0xBC7):  # acc used, nothing used, FORCE
        assert classify_type_mask(bad) is None
    sp = velocity_altitude_setpoint(3, 1.0, -2.0, -10.0)
    assert (sp.type_mask, sp.target_system, sp.vx, sp.vy, sp.z) == (0xDE3, 3, 1.0, -2.0, -10.0)


def test_px4_custom_modes():
    assert custom_mode(Px4Mode.HOLD) == 50593792
    assert custom_mode(Px4Mode.OFFBOARD) == 393216
    assert custom_mode(Px4Mode.LAND) == 100925440
    assert custom_mode(Px4Mode.TAKEOFF) == 33816576
    for m in Px4Mode:
        assert decode_custom_mode(custom_mode(m)) is m
    assert mode_from_main_sub(6.0, math.nan) is Px4Mode.OFFBOARD
    assert mode_from_main_sub(4.0, math.nan) is None
    assert mode_from_main_sub(math.nan, 3.0) is None
    assert mode_from_main_sub(4.5, 3.0) is None


# ----------------------------------------------------------------------------- udp


def test_parse_host_port():
    assert parse_host_port("10.0.0.1:14550") == ("10.0.0.1", 14550)
    assert parse_host_port("14540") == ("127.0.0.1", 14540)
    with pytest.raises(ValueError):
        parse_host_port("host:notaport")


def test_inbox_bounds_each_source_and_drains_round_robin():
    async def run():
        ib = Inbox(limit=3)
        for i in range(5):
            ib.put(Datagram(0, bytes([i]), ("h", 1)))
        ib.put(Datagram(1, b"x", ("h", 2)))
        assert ib.dropped == 2 and ib.pending() == 4
        got = ib.get_nowait(max_items=10, per_source=1)
        assert [d.source for d in got] == [0, 1, 0, 0]
        with pytest.raises(TimeoutError):
            async with asyncio.timeout(0.05):
                await ib.get()

    asyncio.run(run())


def test_inbox_put_many_is_put_one_by_one():
    rng = random.Random(3)
    for _ in range(200):
        limit = rng.randint(1, 6)
        one, many = Inbox(limit=limit), Inbox(limit=limit)
        for ib in (one, many):
            ib.set_limit(2, limit + 3)
        for _ in range(rng.randint(1, 8)):
            src = rng.randint(0, 2)
            k = rng.randint(0, 9)
            datas = [bytes([rng.randint(0, 255)]) for _ in range(k)]
            addrs = [("h", rng.randint(1, 3)) for _ in range(k)]
            got = [one.put(Datagram(src, d, a)) for d, a in zip(datas, addrs, strict=True)]
            assert many.put_many(src, datas, addrs) == sum(got)  # the first ones fit
            assert got == sorted(got, reverse=True)
            if rng.random() < 0.3:
                m, per = rng.randint(1, 10), rng.randint(1, 4)
                assert one.get_nowait(m, per) == many.get_nowait(m, per)
            assert (one.dropped, one.pending()) == (many.dropped, many.pending())
        assert one.get_nowait(100, 100) == many.get_nowait(100, 100)
        assert all(isinstance(d, Datagram) for d in many.get_nowait(100, 100))


def test_an_endpoint_reads_a_burst_in_order_learns_its_peers_and_rate_limits_it():
    async def run():
        sink = await UdpEndpoint.open(bind=("127.0.0.1", 0), rx_rate=1e-9, rx_burst=5.0)
        txs = [await UdpEndpoint.open(bind=("127.0.0.1", 0)) for _ in range(2)]
        try:
            for k in range(8):  # a burst of 8 from two senders, read in one wake-up
                txs[k % 2].send_to(bytes([k]), sink.local_address)
            await asyncio.sleep(0.05)
            sink._readable()
            got = sink.inbox.get_nowait(100, 100)
            # the token bucket (5 tokens, no refill to speak of) lets the first 5 through
            assert [d.data for d in got] == [bytes([k]) for k in range(5)]
            assert [d.addr for d in got] == [txs[k % 2].local_address for k in range(5)]
            st = sink.stats
            assert (st.rx_datagrams, st.rx_bytes, st.rx_dropped) == (8, 8, 3)
            assert sink.peers() == [txs[0].local_address, txs[1].local_address]
            # sent from one endpoint in one call, counted once each
            txs[0].target = sink.local_address
            txs[0]._dests_valid_until = -math.inf
            txs[0].send_many([b"a", b"bc"])
            assert (txs[0].stats.tx_datagrams, txs[0].stats.tx_bytes) == (6, 7)
        finally:
            for ep in (sink, *txs):
                ep.close()

    asyncio.run(run())


def test_udp_endpoint_target_peers_and_reply_path():
    async def run():
        sink = await UdpEndpoint.open(bind=("127.0.0.1", 0))
        ep = await UdpEndpoint.open(bind=("127.0.0.1", 0), target=sink.local_address)
        try:
            assert ep.send(b"hello") == 1
            async with asyncio.timeout(2):
                d = await sink.recv()
            assert d.data == b"hello" and d.addr == ep.local_address
            # The sink replies to the source address; ep learns nothing new (same peer).
            sink.send_to(b"back", d.addr)
            async with asyncio.timeout(2):
                r = await ep.recv()
            assert r.data == b"back"
            assert ep.destinations() == (sink.local_address,)
            # A third party that talks to ep becomes a destination too.
            other = await UdpEndpoint.open(bind=("127.0.0.1", 0))
            other.send_to(b"hi", ep.local_address)
            async with asyncio.timeout(2):
                await ep.recv()
            assert set(ep.destinations()) == {sink.local_address, other.local_address}
            ep.send(b"both")
            async with asyncio.timeout(2):
                assert (await other.recv()).data == b"both"
            other.close()
            assert ep.stats.tx_datagrams == 3 and ep.stats.rx_datagrams == 2
        finally:
            ep.close()
            sink.close()

    asyncio.run(run())


def test_struct_layout_assumption():
    # COMMAND_LONG's wire order is params first: the decoder must not rely on XML order.
    assert struct.calcsize(pm.MAVLink_command_long_message.unpacker.format) == 33
