"""Formation agents across processes (issue 14): one `gcs agent` per vehicle, a simulated
fleet (vehicle_sim), and a real Mosquitto broker, on loopback.

The paper's mission is flown with a control period of 0.05 s instead of 0.01 s and at
half speed (vehicle_sim --speed 0.5, gcs agent --speed 0.5): thirteen processes at 100 Hz
of wall time do not fit on a shared 2-core machine (each got ~5 % of a core and fell
seconds behind). What must hold whatever the load: every agent takes the start message
and flies the law, the formation error falls, the measured per-edge delays are reported;
an agent killed and restarted rejoins its neighbours; with the broker gone every agent
holds, and flies again once it is back. The figures at full rate are in docs/agents.md.
"""

from __future__ import annotations

import signal
import time

import pytest
from agent_helpers import (
    Observer,
    Processes,
    agent_cmd,
    clear_retained,
    fleet_cmd,
    fleet_name,
    publish_start,
    start_broker,
    wait_for,
)
from network_helpers import MISSIONS, free_port_block

from gcs.agent.agent import SCALED_EPOCH
from gcs.agent.payload import mission_tag
from gcs.mission import load_mission

SPEED = 0.5
DT = "0.05"


def _mission(tmp_path):
    path = tmp_path / "paper-dt.yaml"
    text = (MISSIONS / "paper-section4.yaml").read_text().replace("dt: 0.01 ", f"dt: {DT} ")
    path.write_text(text)
    return path, load_mission(path), mission_tag(text)


def _vnow() -> float:
    return SCALED_EPOCH + (time.time() - SCALED_EPOCH) * SPEED


def _launch(procs, mission, sc, fleet, base, mqtt, *extra):
    procs.start("fleet", fleet_cmd(mission, base, "--speed", str(SPEED)))
    for k in sc.vehicle_ids:
        procs.start(f"agent{k}", _agent(mission, k, base, fleet, mqtt, *extra))


def _agent(mission, k, base, fleet, mqtt, *extra):
    cmd = agent_cmd(mission, k, base + k - 1, fleet, "--speed", str(SPEED), *extra)
    cmd[cmd.index("--mqtt") + 1] = mqtt
    return cmd


def _all(obs, sc, mode):
    return len(obs.status) == sc.n and all(s.get("mode") == mode for s in obs.status.values())


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_six_agents_fly_the_paper_mission_over_the_real_broker(tmp_path):
    mission, sc, tag = _mission(tmp_path)
    fleet = fleet_name()
    base = free_port_block(sc.n)
    obs = Observer(sc, fleet).start()
    try:
        with Processes(tmp_path) as procs:
            _launch(procs, mission, sc, fleet, base, "mqtt://127.0.0.1:1883", "--forever")
            assert wait_for(lambda: _all(obs, sc, "engaging"), 180), obs.status
            t0 = _vnow() + 2 * SPEED
            publish_start(fleet, t0, tag)
            assert wait_for(lambda: _all(obs, sc, "flying"), 60), obs.status
            time.sleep(4)
            first = obs.formation_error()
            while _vnow() < t0 + 60:
                time.sleep(2)
            last = obs.formation_error()
            status = dict(obs.status)
    finally:
        obs.close()
        clear_retained(fleet, sc.vehicle_ids)
    assert last < 0.25 * first, (first, last)
    for vid, st in status.items():
        assert st["ticks"] > 0 and st["mission_tag"] == f"{tag:08x}"
        edges = {e["from"]: e for e in st["edges"]}
        assert set(edges) == set(
            {sc.vehicle_ids[s] for (s, d) in sc.links if sc.vehicle_ids[d] == vid}
        )
        assert all(e["count"] > 0 and e["min_s"] < 1.0 for e in edges.values()), edges


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_restarted_agent_rejoins_and_a_lost_broker_makes_every_agent_hold(tmp_path):
    mission, sc, tag = _mission(tmp_path)
    fleet = fleet_name()
    base = free_port_block(sc.n + 1)
    port = base + sc.n
    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        mqtt = f"mqtt://127.0.0.1:{port}"
        obs = Observer(sc, fleet, port=port).start()
        _launch(procs, mission, sc, fleet, base, mqtt, "--forever")
        assert wait_for(lambda: _all(obs, sc, "engaging"), 180), obs.status
        publish_start(fleet, _vnow() + 2 * SPEED, tag, port=port)
        assert wait_for(lambda: _all(obs, sc, "flying"), 60), obs.status

        # vehicle 4 hears 3 (G3) and 5 (G1): 3 killed drops out of its law ...
        procs.stop("agent3", signal.SIGKILL)
        assert wait_for(lambda: 3 not in obs.status[4]["neighbours_alive"], 60), obs.status[4]
        # ... and the restarted agent takes over at the mission time in force, rejoins
        procs.start("agent3", _agent(mission, 3, base, fleet, mqtt, "--forever"))
        assert wait_for(lambda: 3 in obs.status[4]["neighbours_alive"], 180), obs.status[4]
        assert wait_for(lambda: obs.status[3].get("mode") == "flying", 60), obs.status[3]
        assert obs.status[3]["mission_time_s"] > 5.0
        assert "neighbour 3 lost" in procs.log("agent4")
        assert "neighbour 3 rejoined" in procs.log("agent4")
        obs.close()

        # the broker gone: every agent keeps course, then commands HOLD
        procs.stop(f"mosquitto-{port}")
        held = lambda: all(  # noqa: E731
            "commanding HOLD" in procs.log(f"agent{k}") for k in sc.vehicle_ids
        )
        assert wait_for(held, 60), [procs.log(f"agent{k}")[-500:] for k in sc.vehicle_ids]
        assert all("the broker lost" in procs.log(f"agent{k}") for k in sc.vehicle_ids)
        # back: they reconnect and fly the law again
        start_broker(port, tmp_path, procs)
        back = lambda: all(  # noqa: E731
            "flying the law again" in procs.log(f"agent{k}") for k in sc.vehicle_ids
        )
        assert wait_for(back, 90), [procs.log(f"agent{k}")[-500:] for k in sc.vehicle_ids]
