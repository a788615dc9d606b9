"""`gcs demo --agents` end to end (slow): the paper's mission cut to 8 s, at Δt = 0.05 s
and half speed, with six simulated vehicles, six `gcs agent` processes and the supervisor
in this process, through a private Mosquitto; and the central service (`gcs demo`,
lockstep) on the same mission for comparison.

What must hold on a loaded machine: every agent takes the supervisor's mission and flies
it; the supervisor's record spans the flight, is finite and has not diverged; flight.tlog
holds every recorded state as LOCAL_POSITION_NED of its vehicle; this process (the
supervisor's) opens no UDP socket during the flight. The figures (both errors) are
printed; convergence itself is asserted over 60 s of mission in test_agents_flight.py.
"""

from __future__ import annotations

import asyncio
import json
import os
import time

import numpy as np
import pytest
from agent_helpers import Processes, fleet_name, start_broker
from network_helpers import MISSIONS, free_port_block
from test_serve_agents import udp_sockets

from gcs.agent.demo import AgentsDemoOptions, fly_agents, with_dt
from gcs.demo import DemoOptions, fly
from gcs.service.mqtt import MqttSettings

DURATION = 8.0
SPEED = 0.5
"""Half real time: at 1 the fleet's process, starved on a loaded 2-core machine (load
average 6-8 from other work), let its position streams pause for 0.6 s and the agents
lost their neighbours (measured)."""


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_the_agents_demo_flies_the_paper_mission_supervised(tmp_path):
    text, sc = with_dt((MISSIONS / "paper-section4.yaml").read_text(), 0.05)
    base = free_port_block(sc.n + 1)
    port = base + sc.n
    before = set(udp_sockets(os.getpid()))
    during: list[list[str]] = []
    held = []

    async def flight():
        async def probe():
            # polled: the supervisor has no event for mission time 0
            while not held or held[0].mission_time() is None:  # noqa: ASYNC110
                await asyncio.sleep(0.2)
            during.append(sorted(set(udp_sockets(os.getpid())) - before))

        task = asyncio.create_task(probe())
        try:
            return await fly_agents(sc, text, opt, held.append)
        finally:
            task.cancel()

    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        opt = AgentsDemoOptions(
            mqtt=MqttSettings.from_url(f"mqtt://127.0.0.1:{port}", fleet_name()),
            speed=SPEED,
            vehicle_port=base,
            duration=DURATION,
            run_dir=tmp_path / "agents",
            connect_timeout=60.0,
            progress=False,
        )
        wall = time.monotonic()
        res = asyncio.run(flight())
        wall = time.monotonic() - wall
    central, _ = asyncio.run(
        fly(
            sc, DemoOptions(duration=DURATION, progress=False, vehicle_port=base, gcs_port=port + 1)
        )
    )
    sup = held[0]
    print(
        f"agents: formation error {res.formation_error[0]:.1f} -> {res.formation_error[-1]:.1f} m "
        f"in {res.times[-1]:.1f} s (wall {wall:.0f} s, speed {res.extra['achieved_speed']}); "
        f"central: {central.formation_error[0]:.1f} -> {central.formation_error[-1]:.1f} m"
    )
    assert during == [[]], f"the supervisor's process opened UDP sockets: {during}"
    for vid, st in res.extra["agents"].items():
        assert st is not None and st["mission_error"] is None, (vid, st)
        assert st["ticks"] > 0 and st["mission_tag"] == f"{sup.flown.tag:08x}", (vid, st)
        assert all(e["count"] > 0 for e in st["edges"]), (vid, st["edges"])
        # signed by default: the mission time taken from the signed, attested message
        assert st["mission_refused"] == {} and st["in_force_refused"] == {}, (vid, st)
        assert st["start_waiting"] is None and st["validation_s"] > 0, (vid, st)
        assert st["supersessions"] == 0 and st["superseded"] is None, (vid, st)
        marks = json.loads((tmp_path / "agents" / "keys" / f"agent{vid}.replay.json").read_text())
        assert set(marks["fleets"][opt.mqtt.fleet]) == {"mission"}, marks
    # at load average 20 the series had 17 points over 6.6 s (states reach the supervisor
    # in bursts), and the error grew 586 -> 867 m: what holds is a record of the flight
    assert res.times[-1] > 0.5 * DURATION and len(res.times) >= 10, res.extra["states_rejected"]
    assert np.isfinite(res.formation_error).all() and not res.diverged
    assert central.formation_error[-1] < central.formation_error[0]

    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(tmp_path / "agents" / "flight.tlog"))
    seen: dict[int, int] = {}
    while (msg := m.recv_match(type="LOCAL_POSITION_NED")) is not None:
        seen[msg.get_srcSystem()] = seen.get(msg.get_srcSystem(), 0) + 1
    assert sorted(seen) == list(sc.vehicle_ids)
    assert sum(seen.values()) == res.extra["states_accepted"]
