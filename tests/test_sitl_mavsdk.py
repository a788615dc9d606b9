"""Stock MAVSDK (the native ``mavsdk`` 4.x binding) flies a simulated vehicle over real UDP.

The vehicle runs in this process's event loop at ``SPEED`` × real time; MAVSDK's own
threads talk to it on 127.0.0.1 exactly as they would to PX4 SITL (``udpin://``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable
from typing import Any, TypeVar

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402
from sitl_helpers import free_port_block, serving  # noqa: E402

from protocol.geo import LocalFrame  # noqa: E402
from vehicle_sim.engine import FleetConfig  # noqa: E402
from vehicle_sim.modes import Mode  # noqa: E402
from vehicle_sim.profiles import MULTICOPTER  # noqa: E402

SPEED = 4.0  # sim seconds per wall second; MAVSDK's 20 Hz setpoints are then 5 Hz in sim time
# The offboard-loss timeout is sim time: PX4's 0.5 s of wall time is 2 s at 4x, which
# keeps MAVSDK's wall-clock stream safe from scheduling jitter on a loaded machine.
PARAMS = {"COM_OF_LOSS_T": 0.5 * SPEED}

T = TypeVar("T")


async def first(
    gen: AsyncIterator[T], pred: Callable[[T], bool] = lambda _: True, timeout: float = 10.0
) -> T:
    """The first item of a MAVSDK subscription satisfying ``pred`` (bounded wait)."""
    async with contextlib.aclosing(gen) as g, asyncio.timeout(timeout):  # type: ignore[type-var]
        async for x in g:
            if pred(x):
                return x
    raise AssertionError("subscription ended")


async def _track(gen: AsyncIterator, eng, seconds: float) -> np.ndarray:
    """(k, 3) sim time at arrival, north and east (m) of every position MAVSDK reports over
    ``seconds`` of sim time (bounded wait)."""
    rows = []
    end = eng.now() + seconds
    async with contextlib.aclosing(gen) as g, asyncio.timeout(10.0 + 4.0 * seconds / SPEED):
        async for pv in g:
            rows.append((eng.now(), pv.position.north_m, pv.position.east_m))
            if rows[-1][0] >= end:
                break
    return np.array(rows)


async def _flight() -> dict[str, Any]:
    port = free_port_block(1)
    cfg = FleetConfig(count=1, profile=MULTICOPTER, params=PARAMS)
    facts: dict[str, Any] = {}
    async with serving(cfg, speed=SPEED, target=("127.0.0.1", port)) as (eng, _srv):
        conf = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(conf) as ms:
            await ms.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await ms.first_autopilot(timeout_s=10.0)
            assert system is not None, "MAVSDK did not discover the autopilot"
            facts["sysid"] = await system.get_system_id()
            facts["autopilot"] = await system.autopilot_type()
            tel, act = TelemetryAsync(system), ActionAsync(system)
            ob, mis = OffboardAsync(system), MissionAsync(system)

            # Telemetry and health, as a MAVSDK script waits for them before arming.
            await first(tel.subscribe_health_all_ok(), bool)
            facts["health"] = await tel.health()
            facts["position"] = await first(tel.subscribe_position())
            facts["home"] = await first(tel.subscribe_home())
            facts["battery"] = await first(tel.subscribe_battery())

            # Arm and take off: TAKEOFF, then HOLD at MIS_TAKEOFF_ALT.
            await act.arm()
            await first(tel.subscribe_armed(), bool)
            await act.takeoff()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.TAKEOFF)
            await first(tel.subscribe_in_air(), bool)
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            facts["takeoff_alt"] = (await first(tel.subscribe_position())).relative_altitude_m

            # An offboard velocity leg: 2 m/s north, 1 m/s east.
            await ob.set_velocity_ned(VelocityNedYaw(2.0, 1.0, 0.0, 0.0))
            await ob.start()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            await eng.clock.sleep(3.0)  # let the velocity loop settle (τ_v = 0.5 s)
            pv1 = await first(tel.subscribe_position_velocity_ned())
            track = await _track(tel.subscribe_position_velocity_ned(), eng, 6.0)
            pv2 = await first(tel.subscribe_position_velocity_ned())
            facts["leg"] = (pv1, pv2, track)

            # Change altitude in offboard (position+velocity mask 0x9C0 is the harness's,
            # here MAVSDK's set_position_ned, 0x9F8): climb to 6 m at the current spot.
            n, e = pv2.position.north_m, pv2.position.east_m
            await ob.set_position_ned(PositionNedYaw(n, e, -6.0, 0.0))
            facts["climbed"] = await first(
                tel.subscribe_position(), lambda p: abs(p.relative_altitude_m - 6.0) < 0.1, 20
            )

            # Leave offboard (HOLD), then land: ON_GROUND and auto-disarmed.
            await ob.stop()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            facts["mode_after_offboard"] = eng.fleet.mode[0]
            await act.land()
            await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 20)
            await first(tel.subscribe_armed(), lambda a: not a, 10)

            # Upload a mission (MAVSDK adds a DO_CHANGE_SPEED item per speed), read it
            # back, and fly it from the ground.
            frame = LocalFrame(*eng.config.origin)
            pts = [(0.0, 10.0), (10.0, 10.0), (10.0, 0.0)]
            items = []
            for i, (east, north) in enumerate(pts):
                lat, lon, _ = frame.to_geodetic(np.array([east, north, 0.0]))
                items.append(
                    MissionItem(
                        latitude_deg=float(lat),
                        longitude_deg=float(lon),
                        relative_altitude_m=4.0,
                        speed_m_s=4.0 if i == 0 else None,
                        is_fly_through=True,
                        acceptance_radius_m=1.0,
                    )
                )
            await mis.upload_mission(MissionPlan(items))
            facts["stored_items"] = len(eng.missions.store.items[0])
            facts["downloaded"] = await mis.download_mission()
            await act.arm()
            await mis.start_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION)
            facts["progress"] = await first(
                mis.subscribe_mission_progress(), lambda p: p.current == p.total, 30
            )
            await first(tel.subscribe_position(), lambda p: True)
            facts["end_pos"] = eng.fleet.state[0, 0:3].copy()
            facts["pts"] = pts
    return facts


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("mavsdk-flight")


@pytest.fixture(scope="module")
def flight() -> dict[str, Any]:
    return asyncio.run(_flight())


@SHARED_FIXTURE
def test_mavsdk_discovers_a_px4_autopilot_with_healthy_telemetry(flight):
    assert flight["sysid"] == 1
    assert flight["autopilot"] == Autopilot.PX4
    h = flight["health"]
    assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
    assert h.is_magnetometer_calibration_ok and h.is_local_position_ok
    assert h.is_global_position_ok and h.is_home_position_ok and h.is_armable
    p, home = flight["position"], flight["home"]
    assert p.latitude_deg == pytest.approx(47.397742, abs=1e-7)
    assert p.longitude_deg == pytest.approx(8.545594, abs=1e-7)
    assert p.absolute_altitude_m == pytest.approx(488.0, abs=0.01)
    assert (home.latitude_deg, home.longitude_deg) == pytest.approx((47.397742, 8.545594))
    assert flight["battery"].remaining_percent > 50


@SHARED_FIXTURE
def test_mavsdk_takes_off_to_the_takeoff_altitude(flight):
    assert flight["takeoff_alt"] == pytest.approx(2.5, abs=0.15)


@SHARED_FIXTURE
def test_mavsdk_offboard_velocity_leg_moves_as_commanded(flight):
    pv1, pv2, track = flight["leg"]
    for pv in (pv1, pv2):
        assert pv.velocity.north_m_s == pytest.approx(2.0, abs=0.05)
        assert pv.velocity.east_m_s == pytest.approx(1.0, abs=0.05)
        assert pv.velocity.down_m_s == pytest.approx(0.0, abs=0.05)
    # 6 s of sim time at (2, 1) m/s. The ground speed is the slope of the reported
    # positions against their arrival times, fitted over every report: a report's age
    # (a few tens of ms of wall time, x SPEED in sim time, more on a loaded machine)
    # shifts a single difference of two positions by up to a metre, a fit hardly at all.
    t, north, east = track.T
    assert len(t) >= 10 and t[-1] - t[0] >= 5.5, track
    assert np.polyfit(t, north, 1)[0] == pytest.approx(2.0, abs=0.1)
    assert np.polyfit(t, east, 1)[0] == pytest.approx(1.0, abs=0.05)
    assert north[-1] - north[0] == pytest.approx(2.0 * (t[-1] - t[0]), abs=1.5)
    assert pv2.position.down_m == pytest.approx(-2.5, abs=0.15)  # altitude held


@SHARED_FIXTURE
def test_mavsdk_changes_altitude_leaves_offboard_and_lands(flight):
    assert flight["climbed"].relative_altitude_m == pytest.approx(6.0, abs=0.1)
    assert flight["mode_after_offboard"] == Mode.HOLD


@SHARED_FIXTURE
def test_mavsdk_uploads_downloads_and_flies_a_mission(flight):
    assert flight["stored_items"] == 4  # 3 waypoints + DO_CHANGE_SPEED
    down = flight["downloaded"].mission_items
    assert len(down) == 3
    frame = LocalFrame(47.397742, 8.545594, 488.0)
    for it, (east, north) in zip(down, flight["pts"], strict=True):
        lat, lon, _ = frame.to_geodetic(np.array([east, north, 0.0]))
        assert it.latitude_deg == pytest.approx(float(lat), abs=1e-7)
        assert it.longitude_deg == pytest.approx(float(lon), abs=1e-7)
        assert it.relative_altitude_m == pytest.approx(4.0)
    assert math.isclose(down[0].speed_m_s, 4.0)
    prog = flight["progress"]
    assert prog.current == prog.total == 3
    east, north = flight["pts"][-1]
    assert flight["end_pos"][0] == pytest.approx(east, abs=1.5)
    assert flight["end_pos"][1] == pytest.approx(north, abs=1.5)
    assert flight["end_pos"][2] == pytest.approx(4.0, abs=0.6)
