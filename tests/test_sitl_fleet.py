"""Fleets from the command line (``python -m vehicle_sim`` as a subprocess) on real UDP.

* the six fixed-wing UAVs of ``missions/paper-section4.yaml``: distinct sysids on their
  ports, their streams at their rates, flying exactly the mission's initial states;
* 100 vehicles from one process: every one heartbeats at 1 Hz and streams position at
  its configured rate, in real time.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from sitl_helpers import ROOT, Sink, free_port_block, run_cli

from gcs.mission import load_mission
from protocol.enums import MavLandedState, MavType
from protocol.geo import LocalFrame
from protocol.messages import (
    Attitude,
    ExtendedSysState,
    GlobalPositionInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
)
from protocol.px4 import Px4Mode

MISSION = ROOT / "missions" / "paper-section4.yaml"
ORIGIN = (47.397742, 8.545594, 488.0)


def _in_window(msgs, t0_ms: int, t1_ms: int) -> int:
    return sum(t0_ms <= m.time_boot_ms < t1_ms for m in msgs)


async def _paper() -> tuple[int, str, Sink]:
    base = free_port_block(6)
    sink = await Sink.open(base, 6)
    try:
        code, err = await run_cli(
            "--mission", str(MISSION), "--target", f"127.0.0.1:{base}",
            "--duration", "4", "--speed", "2", "--log-level", "WARNING",
        )  # fmt: skip
        sink.drain_all()  # loopback delivery is synchronous: all of it is queued by now
    finally:
        sink.close()
    return code, err, sink


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("sitl-fleet-paper")


@pytest.fixture(scope="module")
def paper():
    return asyncio.run(_paper())


@SHARED_FIXTURE
def test_cli_paper_mission_exits_cleanly(paper):
    code, err, _ = paper
    assert code == 0, err


@SHARED_FIXTURE
def test_six_fixed_wing_vehicles_with_distinct_sysids_on_their_ports(paper):
    _, _, sink = paper
    for i in range(6):
        systems = {m.src_system for _, m in sink.messages[i]}
        assert systems == {i + 1}, f"port base+{i} carries sysids {systems}"
        assert all(m.src_component == 1 for _, m in sink.messages[i])
        hbs = sink.of(i, Heartbeat)
        assert len(hbs) == 4  # 1 Hz over 4 s of sim time
        for hb in hbs:
            assert (hb.type, hb.autopilot) == (MavType.FIXED_WING, 12)
            assert hb.base_mode & 128  # armed: spawned airborne
            assert hb.custom_mode == Px4Mode.POSCTL.custom_mode
        es = sink.of(i, ExtendedSysState)
        assert es and all(m.landed_state == MavLandedState.IN_AIR for m in es)


@SHARED_FIXTURE
def test_six_fixed_wing_vehicles_stream_at_their_rates(paper):
    _, _, sink = paper
    for i in range(6):
        assert _in_window(sink.of(i, GlobalPositionInt), 1000, 3000) == 100  # 50 Hz
        assert _in_window(sink.of(i, LocalPositionNed), 1000, 3000) == 100  # 50 Hz
        assert _in_window(sink.of(i, Attitude), 1000, 3000) == 40  # 20 Hz


@SHARED_FIXTURE
def test_six_fixed_wing_vehicles_fly_the_missions_initial_states(paper):
    _, _, sink = paper
    sc = load_mission(MISSION)
    frame = LocalFrame(*ORIGIN)
    x0 = np.array(sc.initial_state)
    for i in range(6):
        p0, v = x0[i, 0:3], x0[i, 3:6]
        (home,) = {(h.latitude, h.longitude, h.altitude) for h in sink.of(i, HomePosition)}
        hlat, hlon, _ = frame.to_geodetic(np.array([p0[0], p0[1], 0.0]))
        assert home == (round(float(hlat) * 1e7), round(float(hlon) * 1e7), 488000)
        lps = sink.of(i, LocalPositionNed)
        assert lps[0].time_boot_ms <= 40
        for m in lps:
            t = m.time_boot_ms / 1000.0
            # Home is the ground point below the spawn point: local = (v t, z0 + vz t).
            want_ned = np.array([v[1] * t, v[0] * t, -(p0[2] + v[2] * t)])
            np.testing.assert_allclose([m.x, m.y, m.z], want_ned, atol=2e-3)
            # The climb rate is held to ~1e-4 m/s (sampled-data effect, see climb_ref).
            np.testing.assert_allclose([m.vx, m.vy, m.vz], [v[1], v[0], -v[2]], atol=5e-4)
        for m in sink.of(i, GlobalPositionInt)[::10]:
            t = m.time_boot_ms / 1000.0
            lat, lon, alt = frame.to_geodetic(p0 + v * t)
            assert abs(m.lat - float(lat) * 1e7) <= 1.0 and abs(m.lon - float(lon) * 1e7) <= 1.0
            assert abs(m.alt - float(alt) * 1000) <= 2.0
            assert m.relative_alt == pytest.approx((p0[2] + v[2] * t) * 1000, abs=2.0)


async def _hundred() -> tuple[int, str, Sink]:
    n = 100
    base = free_port_block(n)
    sink = await Sink.open(base, n)
    try:
        code, err = await run_cli(
            "--count", str(n), "--profile", "multicopter", "--target", f"127.0.0.1:{base}",
            "--duration", "4", "--rate", "LOCAL_POSITION_NED=10", "--log-level", "WARNING",
        )  # fmt: skip
        sink.drain_all()
    finally:
        sink.close()
    return code, err, sink


def test_hundred_vehicles_from_one_process_heartbeat_and_stream_at_their_rates():
    code, err, sink = asyncio.run(_hundred())
    assert code == 0, err
    first_wall, last_wall, last_ms = [], [], []
    for i in range(100):
        assert {m.src_system for _, m in sink.messages[i]} == {i + 1}
        assert len(sink.of(i, Heartbeat)) == 4  # 1 Hz over 4 s
        gps = sink.of(i, GlobalPositionInt)
        assert _in_window(gps, 1000, 3000) == 100  # 50 Hz (default)
        assert _in_window(sink.of(i, LocalPositionNed), 1000, 3000) == 20  # --rate ... =10
        first_wall.append(next(w for w, m in sink.messages[i] if isinstance(m, GlobalPositionInt)))
        last_wall.append(sink.messages[i][-1][0])
        last_ms.append(gps[-1].time_boot_ms)
        assert sink.decoders[i].counters.errors == 0
    # Paced to real time: never faster than 4 s of wall clock for 4 s of sim time (startup
    # excluded). On a loaded machine it may fall behind (the rates above are in sim time
    # and hold regardless); how far behind at which load is benchmarks/bench_vehicle_sim.py's.
    span = max(last_wall) - min(first_wall)
    assert max(last_ms) >= 3980
    assert span > 3.6, span
