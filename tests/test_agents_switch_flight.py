"""A mission switch in flight, end to end (slow): six simulated vehicles, six `gcs agent`
processes and the supervisor through a private Mosquitto, the paper's mission at
Δt = 0.05 s and half speed; at mission time ~2 s an operator uploads the reconfiguration
mission (`gcs upload`'s client).

What must hold on a loaded machine: the upload's ack comes back accepted only after every
agent acknowledged, with the switch's flight time; every agent switched, once, at its
first tick at or after that mission time, and flies the new mission's tag; the
supervisor's record switched at the same time and stayed finite. The windows used and
the delays they came from are printed (docs/agents.md, switching in flight)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from agent_helpers import Processes, fleet_name, fly_and_upload, start_broker
from network_helpers import MISSIONS, free_port_block

from gcs.agent.demo import AgentsDemoOptions, with_dt
from gcs.agent.mission_msg import body_tag
from gcs.service.mqtt import MqttSettings

DURATION = 12.0
MIN_WINDOW = 3.0
"""Mission s (6 s of wall time at half speed) the agents have at least to acknowledge: on a
2-core machine running other suites beside this one, six agents compiling the new mission
at once took longer than the 1.8 s window measured from the delays and the supervisor's
own validation (the switch was then cancelled for all, as it should be, and the test
failed: it asserts the switch applied, not how tight the window can be). The window now
also holds twice what the agents report of their own compile (``validation_s``); one run
at load 6.3-6.9 applied the switch with the default 1 s floor (agents' 0.10 s), but one
run does not show that the agents' figure at start covers six compiles in flight, so the
floor stays."""
SPEED = 0.5


def sw_before_end(switches, duration: float) -> bool:
    return bool(switches) and switches[0]["apply_at_s"] < duration


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_agents_switch_missions_in_flight_at_one_mission_time(tmp_path):
    text, sc = with_dt((MISSIONS / "paper-section4.yaml").read_text(), 0.05)
    new_text, new = with_dt((MISSIONS / "paper-reconfigure.yaml").read_text(), 0.05)
    base = free_port_block(sc.n + 1)
    port = base + sc.n
    held = []
    acks = []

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
            switch_min_window=MIN_WINDOW,
        )
        res = asyncio.run(fly_and_upload(sc, text, opt, new_text, 2.0, held, acks))
    sup = held[0]
    switches = res.extra["switches"]
    print(f"acks: {acks}\nswitches: {switches}")
    print("state delays to the supervisor:", res.extra["state_delays_to_supervisor"])
    assert acks and acks[0] is not None, "no ack to the upload"
    ack = acks[0]
    assert sw_before_end(switches, DURATION), "the switch fell after the flight's end"
    assert ack["accepted"], ack
    assert len(switches) == 1 and switches[0]["outcome"] == "applied", switches
    sw = switches[0]
    assert ack["effective_at_s"] == pytest.approx(sw["apply_at_s"])
    assert sw["acks"] == {str(v): True for v in sc.vehicle_ids}
    assert sw["lead_s"] >= 2 * sw["ack_window_s"]
    # the window holds what the agents reported of their own compile (on two busy cores
    # six agents compiling at once took longer than the supervisor's worker: a window of
    # the delays and the supervisor's validation alone, 1.8 s, was missed)
    assert sw["agents_validation_s"] > 0
    assert sw["ack_window_s"] >= 2 * sw["agents_validation_s"], sw
    for vid, st in res.extra["agents"].items():
        assert st is not None and st["mission_error"] is None, (vid, st)
        assert st["mission_tag"] == f"{body_tag(new_text):08x}", (vid, st)
        # the switch's attestation, before or after its own tick: not a mission superseded
        assert st["supersessions"] == 0 and st["hold_reason"] is None, (vid, st)
        (done,) = st["switches"]
        # its first tick at or after the switch time; late only by skipped ticks
        assert sw["apply_at_s"] - 1e-6 <= done["t"] < sw["apply_at_s"] + 2.0, (vid, done)
        assert done["switch_id"] == ack["switch_id"]
    assert sup.rec.switches == [{"t": pytest.approx(sw["apply_at_s"]), "mission": new.name}]
    assert sup.scenario.name == new.name and sup.flown.tag == body_tag(new_text)
    assert np.isfinite(res.formation_error).all() and not res.diverged
