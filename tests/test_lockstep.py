"""Lockstep coupling of the simulated fleet to the service's setpoints (no sockets but one
server test): held setpoints apply at the step they are for, the fleet waits for them,
and a service that stops costs one bounded wait, counted."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from protocol.clock import SimClock
from protocol.codec import encode
from protocol.enums import MavFrame
from protocol.messages import SetPositionTargetLocalNed
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.profiles import MULTICOPTER
from vehicle_sim.server import SitlServer

pytestmark = [pytest.mark.timeout(60), pytest.mark.filterwarnings("error::RuntimeWarning:gcs")]

GCS = {"system": 245, "component": 190}


def _sp(step: int, dt: float, vn: float, sysid: int = 1) -> bytes:
    """A velocity setpoint for ``step`` (time_boot_ms names the step)."""
    msg = SetPositionTargetLocalNed(
        round(step * dt * 1000), sysid, 1, MavFrame.LOCAL_NED, 0x9C7, 0, 0, 0, vn, 0.0, 0.0
    )
    return encode(msg, **GCS)


def _engine(lockstep: bool = True) -> SitlEngine:
    return SitlEngine(FleetConfig(count=2, profile=MULTICOPTER), lockstep=lockstep)


def test_a_setpoint_for_a_later_step_is_held_until_that_step():
    eng = _engine()
    dt = eng.clock.dt
    eng.receive(0, _sp(0, dt, 1.0))
    assert eng.fleet.sp_vel[0, 1] == 1.0  # for the current step: applied at once
    eng.receive(0, _sp(3, dt, 5.0))
    assert eng.fleet.sp_vel[0, 1] == 1.0  # held
    for step in (1, 2):
        eng.step()
        assert eng.clock.step == step and eng.fleet.sp_vel[0, 1] == 1.0
    eng.step()  # step 3 reached
    eng.step()  # integrated from step 3 with the held setpoint
    assert eng.fleet.sp_vel[0, 1] == 5.0  # (LOCAL_NED north is ENU y)
    assert eng.fleet.sp_time[0] == pytest.approx(3 * dt)  # applied at step 3, not on arrival
    assert eng.lockstep.late == 0


def test_only_coupled_vehicles_are_waited_for_and_an_expiry_decouples():
    eng = _engine()
    dt = eng.clock.dt
    assert eng.lockstep_missing().size == 0  # nobody coupled: the fleet runs on its own
    eng.receive(1, _sp(0, dt, 1.0, sysid=2))
    assert eng.lockstep_missing().size == 0  # vehicle 2 has its setpoint for step 0
    eng.step()
    assert eng.lockstep_missing().tolist() == [1]  # step 1: vehicle 2's is missing
    eng.receive(1, _sp(1, dt, 1.0, sysid=2))
    assert eng.lockstep_missing().size == 0
    eng.step()
    eng.lockstep.expire(eng.lockstep_missing())
    assert eng.lockstep.timeouts == 1 and eng.lockstep_missing().size == 0
    eng.receive(1, _sp(1, dt, 1.0, sysid=2))  # a late one re-couples and is counted
    assert eng.lockstep.late == 1 and eng.lockstep.coupled[1]


def test_a_setpoint_for_another_vehicle_does_not_couple():
    eng = _engine()
    eng.receive(0, _sp(0, eng.clock.dt, 1.0, sysid=9))
    assert not eng.lockstep.coupled.any()


def test_without_lockstep_a_stamped_setpoint_applies_on_arrival():
    eng = _engine(lockstep=False)
    eng.receive(0, _sp(50, eng.clock.dt, 4.0))
    assert eng.fleet.sp_vel[0, 1] == 4.0 and eng.lockstep is None


def test_the_server_waits_for_the_setpoint_then_times_out_and_runs_on():
    """A coupled fleet does not step without its setpoint; when the service goes quiet
    it waits at most lockstep_timeout, counts it, and keeps stepping."""
    clock = SimClock(0.01, speed=math.inf)
    eng = SitlEngine(FleetConfig(count=1, profile=MULTICOPTER), clock, lockstep=True)
    server = SitlServer(eng, target=("127.0.0.1", 9), lockstep_timeout=0.3)  # discard port

    async def main():
        task = asyncio.create_task(server.run())
        await server.ready.wait()
        await asyncio.sleep(0.05)
        for _ in range(3):  # couple at the current step and a few ahead
            s = clock.step
            for k in range(s, s + 3):
                eng.receive(0, _sp(k, clock.dt, 1.0))
            await asyncio.sleep(0.05)
        held_at = clock.step
        await asyncio.sleep(0.1)  # < timeout: the fleet must still stand
        stood = clock.step
        await asyncio.sleep(0.6)  # > timeout: it ran on
        ran = clock.step
        server.stop()
        await task
        return held_at, stood, ran

    held_at, stood, ran = asyncio.run(main())
    assert stood == held_at
    assert ran > stood + 10
    assert server.stats().lockstep_timeouts == 1
    assert np.isfinite(eng.fleet.state).all()


def test_the_pre_step_settle_ends_early_only_once_in_flight_datagrams_are_through():
    """The fleet's settle before each lockstep step (vehicle_sim.server.settle) must let a
    datagram already sent travel a whole in-process relay chain (fleet -> emulator ->
    service -> emulator -> fleet, each hop a socket read and a task woken through an
    inbox) before it returns, and must end well before its cap once the loop is idle."""
    from protocol.udp import UdpEndpoint
    from vehicle_sim.server import _SETTLE_ITERATIONS, settle

    hops = 4

    async def relay(src, dst):  # a consumer task, as the emulator's and service's loops
        while True:
            for dg in await src.inbox.get():
                dst.send(dg.data)

    async def main():
        eps = [await UdpEndpoint.open(bind=("127.0.0.1", 0)) for _ in range(hops + 1)]
        out = [await UdpEndpoint.open(bind=("127.0.0.1", 0)) for _ in range(hops)]
        for i in range(hops):  # out[i] sends to eps[i + 1]
            out[i].target = eps[i + 1].local_address
        tasks = [asyncio.create_task(relay(eps[i], out[i])) for i in range(hops)]
        try:
            idle_turns = await settle()  # nothing in flight: ends at once
            turns = []
            for k in range(20):
                eps[0]._sock.sendto(bytes([k]), eps[0].local_address)
                turns.append(await settle())
                got = eps[hops].inbox.get_nowait()
                assert [dg.data for dg in got] == [bytes([k])]  # through all hops
        finally:
            for t in tasks:
                t.cancel()
            for ep in eps + out:
                ep.close()
        return idle_turns, turns

    idle_turns, turns = asyncio.run(main())
    assert idle_turns <= 3
    assert max(turns) < _SETTLE_ITERATIONS  # ended early, not at the cap
