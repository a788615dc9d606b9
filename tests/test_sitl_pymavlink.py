"""A raw pymavlink client (its own MAVLink class over a UDP socket) against the vehicles.

It flies with the formation service's velocity + altitude setpoint (type_mask 0xDE3),
runs the mission protocol message by message, and floods garbage.
"""

from __future__ import annotations

import asyncio
import math
import random

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import NAN, RawClient, free_port_block, serving

from protocol.px4 import Px4Mode
from vehicle_sim.engine import FleetConfig
from vehicle_sim.profiles import MULTICOPTER

SPEED = 4.0
PARAMS = {"COM_OF_LOSS_T": 0.5 * SPEED}  # PX4's 0.5 s of wall time at SPEED x (sim time)
HOLD, OFFBOARD = Px4Mode.HOLD.custom_mode, Px4Mode.OFFBOARD.custom_mode


def _is(name):
    return lambda m: m.get_type() == name


def _hb_mode(mode):
    return lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == mode


def _velocity_altitude(vn: float, ve: float, z: float):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0xDE3, NAN, NAN, z, vn, ve, NAN,
        NAN, NAN, NAN, NAN, NAN,
    )  # fmt: skip


async def _raw_flight() -> dict:
    port = free_port_block(1)
    facts: dict = {}
    cfg = FleetConfig(count=1, profile=MULTICOPTER, params=PARAMS)
    async with serving(cfg, speed=SPEED, target=("127.0.0.1", port)) as (eng, _):
        c = await RawClient.open(port)
        try:
            hb = await c.wait_for(_is("HEARTBEAT"))
            facts["heartbeat"] = hb
            c.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
            facts["arm"] = await c.command(1, 400, 1)
            facts["takeoff"] = await c.command(1, 22)
            await c.wait_for(_hb_mode(HOLD), 15, since=c.mark())
            sp = {"vn": 2.0, "ve": -1.0, "z": -2.5}

            async def stream() -> None:
                while True:  # 20 Hz wall, like MAVSDK; cancelled below
                    c.send(_velocity_altitude(sp["vn"], sp["ve"], sp["z"]))
                    await asyncio.sleep(0.05)

            async with asyncio.TaskGroup() as tg:
                c.send(_velocity_altitude(sp["vn"], sp["ve"], sp["z"]))  # before the mode
                streamer = tg.create_task(stream(), name="setpoints")
                facts["offboard"] = await c.command(1, 176, 129, 6, 0)
                await c.wait_for(_hb_mode(OFFBOARD), 5, since=c.mark())
                await eng.clock.sleep(3.0)
                m1 = await c.wait_for(_is("LOCAL_POSITION_NED"), since=c.mark())
                await eng.clock.sleep(4.0)
                m2 = await c.wait_for(_is("LOCAL_POSITION_NED"), since=c.mark())
                facts["leg"] = (m1, m2)
                sp.update(vn=0.0, ve=0.0, z=-5.0)
                facts["climb"] = await c.wait_for(
                    lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + 5.0) < 0.05,
                    15,
                    since=c.mark(),
                )
                facts["hold"] = await c.command(1, 176, 129, 4, 3)
                streamer.cancel()
            await c.wait_for(_hb_mode(HOLD), 5, since=c.mark())
            facts["land"] = await c.command(1, 21)
            facts["landed"] = await c.wait_for(
                lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 1, 30
            )
            facts["disarmed"] = await c.wait_for(
                lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, 15
            )
            # Offboard again (from the ground), then the stream stops: the failsafe.
            assert await c.command(1, 400, 1) == 0
            c.send(_velocity_altitude(0.0, 0.0, -3.0))
            assert await c.command(1, 176, 129, 6, 0) == 0
            for _ in range(10):
                await asyncio.sleep(0.05)
                c.send(_velocity_altitude(0.0, 0.0, -3.0))
                t_last = eng.now()  # the vehicle gets it at this sim time or just after
            since = c.mark()
            facts["failsafe_text"] = await c.wait_for(
                lambda m: m.get_type() == "STATUSTEXT" and "offboard" in m.text, 5, since=since
            )
            facts["failsafe_after"] = eng.now() - t_last
            facts["failsafe_hb"] = await c.wait_for(_hb_mode(HOLD), 5, since=since)
        finally:
            c.close()
    return facts


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("pymavlink-flight")


@pytest.fixture(scope="module")
def raw_flight() -> dict:
    return asyncio.run(_raw_flight())


@SHARED_FIXTURE
def test_raw_client_sees_a_px4_multicopter(raw_flight):
    hb = raw_flight["heartbeat"]
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@SHARED_FIXTURE
def test_raw_client_flies_with_the_velocity_altitude_mask(raw_flight):
    f = raw_flight
    assert (f["arm"], f["takeoff"], f["offboard"], f["hold"], f["land"]) == (0, 0, 0, 0, 0)
    m1, m2 = f["leg"]
    dt = (m2.time_boot_ms - m1.time_boot_ms) / 1000.0  # sim time stamps
    assert dt == pytest.approx(4.0, abs=0.3)
    for m in (m1, m2):
        assert (m.vx, m.vy, m.vz) == pytest.approx((2.0, -1.0, 0.0), abs=0.02)
        assert m.z == pytest.approx(-2.5, abs=0.05)
    assert m2.x - m1.x == pytest.approx(2.0 * dt, abs=0.05)
    assert m2.y - m1.y == pytest.approx(-1.0 * dt, abs=0.05)
    assert f["climb"].z == pytest.approx(-5.0, abs=0.05)
    assert f["landed"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


@SHARED_FIXTURE
def test_raw_client_offboard_loss_fails_safe_and_says_so(raw_flight):
    f = raw_flight
    assert f["failsafe_text"].severity == mavlink.MAV_SEVERITY_WARNING
    assert "holding position" in f["failsafe_text"].text
    assert f["failsafe_hb"].custom_mode == HOLD
    # COM_OF_LOSS_T (2 s here) after the last setpoint, in sim time (+ delivery slack).
    assert 2.0 - 0.02 <= f["failsafe_after"] < 2.5


def _mission_item(i: int):
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, i, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
        int(i == 0), 1, 0, 1.0, 0, NAN, 473977420 + 100 * i, 85455940 + 50 * i, 10.0 + i, 0,
    )  # fmt: skip


async def _raw_mission() -> dict:
    port = free_port_block(1)
    facts: dict = {}
    async with serving(FleetConfig(count=1, profile=MULTICOPTER), target=("127.0.0.1", port)):
        c = await RawClient.open(port)
        try:
            await c.wait_for(_is("HEARTBEAT"))
            items = [_mission_item(i) for i in range(4)]
            since = c.mark()
            c.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), 0))
            requested = []
            while True:
                m = await c.wait_for(
                    lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), since=since
                )
                since = c.received.index(m) + 1
                if m.get_type() == "MISSION_ACK":
                    facts["upload_ack"] = m
                    break
                requested.append(m.seq)
                c.send(items[m.seq])
            facts["requested"] = requested
            # Download.
            since = c.mark()
            c.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
            count = await c.wait_for(_is("MISSION_COUNT"), since=since)
            back = []
            for i in range(count.count):
                since = c.mark()
                c.send(mavlink.MAVLink_mission_request_int_message(1, 1, i, 0))
                back.append(await c.wait_for(_is("MISSION_ITEM_INT"), since=since))
            c.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, 0))
            facts["items"], facts["back"] = items, back
            since = c.mark()
            c.send(mavlink.MAVLink_mission_request_message(1, 1, 0, 0))  # legacy: refused
            facts["legacy"] = await c.wait_for(_is("MISSION_ACK"), since=since)
        finally:
            c.close()
    return facts


def test_raw_mission_upload_and_download():
    f = asyncio.run(_raw_mission())
    assert f["requested"] == [0, 1, 2, 3]
    ack = f["upload_ack"]
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert (ack.target_system, ack.target_component) == (245, 190)
    assert len(f["back"]) == 4
    for sent, got in zip(f["items"], f["back"], strict=True):
        assert (got.seq, got.command, got.frame, got.x, got.y) == (
            sent.seq, sent.command, sent.frame, sent.x, sent.y,
        )  # fmt: skip
        assert got.z == pytest.approx(sent.z) and got.param2 == pytest.approx(1.0)
        assert got.current == (1 if got.seq == 0 else 0)
    assert f["legacy"].type == mavlink.MAV_MISSION_UNSUPPORTED


async def _param(c: RawClient, name: str) -> float:
    since = c.mark()
    c.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
    m = await c.wait_for(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, since=since
    )
    if m.param_type == mavlink.MAV_PARAM_TYPE_INT32:  # PX4 byte-wise encoding
        import struct

        return float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
    return float(m.param_value)


async def _flood() -> dict:
    port = free_port_block(1)
    facts: dict = {}
    async with serving(FleetConfig(count=1, profile=MULTICOPTER), target=("127.0.0.1", port)) as (
        eng,
        srv,
    ):
        c = await RawClient.open(port)
        try:
            await c.wait_for(_is("HEARTBEAT"))
            since = c.mark()
            arm = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, *[NAN] * 6)
            bad = bytearray(arm.pack(c.mav))
            bad[-1] ^= 0xA5  # a valid command, corrupted checksum
            c.send_raw(bytes(bad))
            c.send(mavlink.MAVLink_command_long_message(7, 1, 400, 0, 1, *[NAN] * 6))  # sysid 7
            hdr = bytes([0xFD, 2, 0, 0, 9, 245, 190]) + (58_000).to_bytes(3, "little")
            c.send_raw(hdr + b"\x01\x02\x00\x00")  # unknown message id
            good = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(c.mav))
            c.send_raw(good[:-4])  # cut short
            rng = random.Random(5)
            c.send_raw(bytes(rng.randrange(256) for _ in range(300)))  # noise
            # A round trip through the same socket: everything above has been handled.
            facts["bad_crc"] = await _param(c, "SIM_RX_BAD_CRC")
            facts["other_sys"] = await _param(c, "SIM_RX_OTHER_SYS")
            facts["unknown"] = await _param(c, "SIM_RX_UNKNOWN")
            facts["malformed"] = await _param(c, "SIM_RX_MALFORMED")
            facts["acks_for_bad"] = c.of_type("COMMAND_ACK", since=since)
            facts["armed_after_bad"] = bool(eng.fleet.armed[0])
            # The flood: 3000 datagrams of garbage and corrupted frames, far above the
            # 2000/s per-vehicle receive limit.
            for i in range(3000):
                if i % 3:
                    c.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80))))
                else:
                    c.send_raw(bytes(bad))
                if i % 100 == 99:
                    await asyncio.sleep(0)
            t_flood = eng.now()
            facts["heartbeats_after"] = [
                await c.wait_for(_is("HEARTBEAT"), 3.0, since=c.mark()) for _ in range(3)
            ]
            facts["sim_elapsed"] = eng.now() - t_flood
            facts["arm_after"] = await c.command(1, 400, 1)
            facts["dropped"] = await _param(c, "SIM_RX_DROPPED")
            facts["bad_crc_after"] = await _param(c, "SIM_RX_BAD_CRC")
            facts["statustext"] = await c.wait_for(
                lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("RX drop"), 5
            )
            facts["lag"] = srv.stats().lag
        finally:
            c.close()
    return facts


def test_garbage_and_floods_are_counted_dropped_and_survived():
    f = asyncio.run(_flood())
    assert f["acks_for_bad"] == [] and not f["armed_after_bad"]  # corrupted command ignored
    assert f["bad_crc"] == 1
    assert f["other_sys"] == 1
    assert f["unknown"] == 1
    assert f["malformed"] >= 2
    assert len(f["heartbeats_after"]) == 3 and f["sim_elapsed"] < 4.0  # still 1 Hz
    assert f["arm_after"] == mavlink.MAV_RESULT_ACCEPTED  # still answering
    assert f["dropped"] > 1000  # the flood was dropped by the receive limit, and counted
    assert f["bad_crc_after"] > 1  # what got through was counted
    assert "crc" in f["statustext"].text
    assert abs(f["lag"]) < 0.5  # physics kept pace


async def _listen() -> dict:
    base = free_port_block(2)
    facts: dict = {}
    cfg = FleetConfig(count=2, profile=MULTICOPTER)
    async with serving(cfg, listen=("127.0.0.1", base)):
        clients = [
            await RawClient.open(free_port_block(1), peer=("127.0.0.1", base + i)) for i in range(2)
        ]
        try:
            for c in clients:  # nothing is sent to a listener until it is talked to
                c.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
            for i, c in enumerate(clients):
                hb = await c.wait_for(_is("HEARTBEAT"))
                facts[f"sysid{i}"] = hb.get_srcSystem()
                facts[f"ack{i}"] = await c.command(i + 1, 511, 33, 1e5)
        finally:
            for c in clients:
                c.close()
    return facts


def test_listen_mode_answers_whoever_talks_to_it():
    f = asyncio.run(_listen())
    assert (f["sysid0"], f["sysid1"]) == (1, 2)
    assert f["ack0"] == f["ack1"] == mavlink.MAV_RESULT_ACCEPTED


def test_nan_parameters_round_trip():
    # Guard for the harness itself: pymavlink carries NaN parameters unchanged.
    m = mavlink.MAVLink_command_long_message(1, 1, 22, 0, *[NAN] * 7)
    (back,) = mavlink.MAVLink(None, 1, 1).parse_buffer(m.pack(mavlink.MAVLink(None, 2, 1)))
    assert all(math.isnan(getattr(back, f"param{i}")) for i in range(1, 8))
