"""Formation agents across processes (issue 14): one `gcs agent` per vehicle, a simulated
fleet (vehicle_sim), a real Mosquitto broker, and the paper's per-edge delays injected on
the real path by the link emulator's TCP proxy mode (gcs.agent.netem), on loopback.

What is flown, and why it is not the whole paper run: the paper's mission (gains, limits,
topologies G1→G2→G3 every 0.5 s, the sinusoidal delays τ2/τ3) at Δt = 0.1 s, at speed 1,
from a start near the arrowhead (``near_formation_text``: ±5 m, every vehicle at ζ*)
instead of Table 1's.

* Δt: not the paper's 0.01 s: seven Python processes at 100 Hz take ~1.8 of this 2-core
  machine's cores, so they converge there only with nothing else running
  (``benchmarks/bench_agents_paper.py --dt 0.01``: 0.003-0.006 m at 75 s, docs/benchmarks.md),
  not beside the rest of the suite; at 0.05 s, with other work holding the load at 8-10,
  the agents starved (states 1 s apart, neighbours dropped out). Offline the law
  converges alike at 0.1 and 0.05 s (below).
* The start: from Table 1 the formation error is 760 m at takeover and takes ~80 s of
  mission to fall below 0.05 m (plus minutes of start-up at the half speed this needed).
  From the near start the offline simulator with the service's controller options gives
  10.3 m → 0.10 m at 40 s → 0.034 m at 50 s → 0.011 m at 60 s at Δt = 0.1 (0.040 / 0.013 m
  at 50 / 60 s at Δt = 0.05; the slow mode is the speed loop, τ_v = 10 s). The agents
  converge more slowly than that on a loaded machine (their measured delays are 0.2-0.3 s
  there, not the paper's ≤ 0.08 s: 0.09 m at 50 s, 0.037 m at 60 s at load 11), so the test
  flies up to 75 s of mission and the claim holds with a margin: the agents converge to
  < 0.05 m with the paper's delays on the real path. The flight ends as soon as that has
  happened (the median of the last 5 samples below 0.05 m), not at 75 s.

Wall-clock assertions hold under load: the formation error is read from the agents' own
time-stamped states (the median of the last samples, so one stalled sample does not decide);
the measured edge delays are checked against the proxy's held times from below (no
message arrives before its delay) and, for the fastest message of each edge, from above.

Why the fleet converges only since 2026-12-16: ``vehicle_sim`` answers TIMESYNC with its
sim time, a multiple of Δt, so each agent's TIMESYNC offset was up to Δt = 0.1 s low and
changed by tens of ms at a time; every change moved the agent's own stamps, so its vehicle
appeared to jump metres along its track (50 m/s) and the law steered the jump out over
τ_v = 10 s (0.23 m at 32 s, then 1-3 m). The agents now map their own vehicle's samples
through one steady, causal offset (gcs.agent.stamps).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import time

import pytest
from agent_helpers import (
    Observer,
    Processes,
    agent_cmd,
    clear_retained,
    fleet_cmd,
    fleet_name,
    near_formation_text,
    netem_cmd,
    publish_start,
    start_broker,
    wait_for,
    wait_port,
)
from network_helpers import MISSIONS, free_port_block

from gcs.agent.payload import mission_tag
from gcs.mission import load_mission

DT = 0.1
FLY = 75.0
"""Mission seconds flown by the convergence test."""


def _mission(tmp_path, duration: float = 90.0):
    path = tmp_path / "paper-near.yaml"
    text = near_formation_text(
        (MISSIONS / "paper-section4.yaml").read_text(), dt=DT, duration=duration
    )
    path.write_text(text)
    return path, load_mission(path), mission_tag(text)


def _agent(mission, k, base, fleet, mqtt, *extra):
    cmd = agent_cmd(mission, k, base + k - 1, fleet, *extra)
    cmd[cmd.index("--mqtt") + 1] = mqtt
    return cmd


def _all(obs, sc, mode):
    return len(obs.status) == sc.n and all(s.get("mode") == mode for s in obs.status.values())


def _took_over(obs, sc):
    """Every agent took the start and flies the mission (the law, or holding: under load a
    starved neighbour makes an agent hold for a moment, so "all flying at once" is not
    what to wait for)."""
    return len(obs.status) == sc.n and all(
        s.get("mode") in ("flying", "holding") and s.get("mission_time_s") is not None
        for s in obs.status.values()
    )


def _lost_neighbours(log_text: str) -> bool:
    return "all neighbours lost" in log_text or any(
        "agent " in ln and " lost at mission time" in ln for ln in log_text.splitlines()
    )


def _held(log_text: str) -> bool:
    return "all neighbours lost" in log_text


CONVERGED_M = 0.05
"""The formation error the convergence test asserts the agents reach within ``FLY``."""


def _last(errors: list[tuple[float, float]]) -> float:
    """The formation error at the end of ``errors``: the median of its last 5 samples (1 s
    apart), so that one stalled sample does not decide."""
    return statistics.median(e for _, e in errors[-5:])


def _converged(errors: list[tuple[float, float]]) -> bool:
    """What the convergence test asserts has happened: 5 samples at least, and the last 5
    below ``CONVERGED_M``. The flight ends there instead of flying out its ``FLY`` s (quiet,
    the agents are below 5 cm at ~45 s of mission; at load 11, 60 s), and a fleet that has
    not converged by ``FLY`` fails as before."""
    return len(errors) >= 5 and _last(errors) < CONVERGED_M


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_six_agents_converge_over_the_real_broker_with_the_paper_delays(tmp_path):
    mission, sc, tag = _mission(tmp_path)
    fleet = fleet_name()
    base = free_port_block(2 * sc.n)
    listen = base + sc.n
    obs = Observer(sc, fleet).start()
    errors: list[tuple[float, float]] = []
    try:
        with Processes(tmp_path) as procs:
            out = tmp_path / "netem.json"
            procs.start("netem", netem_cmd(mission, fleet, 1883, listen, "--json", str(out)))
            assert wait_port(listen + sc.n - 1), procs.log("netem")
            procs.start("fleet", fleet_cmd(mission, base))
            for i, k in enumerate(sc.vehicle_ids):
                mqtt = f"mqtt://127.0.0.1:{listen + i}"
                extra = ("--forever", "--lost-after", "2")
                procs.start(f"agent{k}", _agent(mission, k, base, fleet, mqtt, *extra))
            assert wait_for(lambda: _all(obs, sc, "engaging"), 60), (obs.modes(), procs.tails())
            t0 = time.time() + 1.0
            publish_start(fleet, t0, tag)
            assert wait_for(lambda: _took_over(obs, sc), 30), (obs.modes(), procs.tails())
            while time.time() < t0 + FLY and not _converged(errors):
                time.sleep(1.0)
                errors.append((time.time() - t0, obs.formation_error()))
            status = dict(obs.status)
            procs.stop("netem")
            held = json.loads(out.read_text())
            # a neighbour dropped out of an agent's law during the flight, or all of them
            # (the broker's own loss when the proxy stops, just above, is not that)
            logs = {k: procs.log(f"agent{k}") for k in sc.vehicle_ids}
            lost = [k for k in sc.vehicle_ids if _lost_neighbours(logs[k])]
            starved = [k for k in sc.vehicle_ids if _held(logs[k])]
    finally:
        obs.close()
        clear_retained(fleet, sc.vehicle_ids)
    print("formation error (mission s, m):", [(round(t), round(e, 4)) for t, e in errors])
    print("agents that lost a neighbour:", lost, "held:", starved, "load", os.getloadavg())
    print("own clocks:", {v: st.get("own_clock") for v, st in status.items()})
    first = errors[0][1]
    last = _last(errors)
    assert first > 1.0, errors  # the fleet started off its formation ...
    if starved:
        # Every neighbour silent for 2 s on loopback is a process starved of CPU (other
        # work on a shared 2-core machine), not the protocol: the agent then holds as
        # designed and the formation cannot converge in the time flown. Said, not
        # asserted. One neighbour lost is asserted through: the law flies on with the
        # links left (measured: agent 4 lost neighbour 3 for 3 s at 69 s, 0.011 m at 75 s).
        pytest.skip(
            f"agents {starved} lost all their neighbours (CPU starvation, load "
            f"{os.getloadavg()[0]:.1f}): formation error {last:.3f} m after {errors[-1][0]:.0f} s"
        )
    held_mean = {
        tuple(int(v) for v in r["key"].strip("()").split(",")): r["delay_mean_s"]
        for r in held["keys"]
        if r["key"] is not None and r["direction"] == "from_broker"
    }
    assert set(held_mean) == {(sc.vehicle_ids[s], sc.vehicle_ids[d]) for s, d in sc.links}
    for (s, d), c in sc.links.items():
        cls = sc.delay_classes[c]
        mean = held_mean[(sc.vehicle_ids[s], sc.vehicle_ids[d])]
        assert abs(mean - cls.bound / 2) < 0.2 * cls.bound, (s, d, mean)  # sinusoid's mean
    bound = {
        (sc.vehicle_ids[s], sc.vehicle_ids[d]): sc.delay_classes[c].bound
        for (s, d), c in sc.links.items()
    }
    for vid, st in status.items():
        assert st["ticks"] > 0 and st["mission_tag"] == f"{tag:08x}"
        edges = {e["from"]: e for e in st["edges"]}
        assert set(edges) == {sc.vehicle_ids[s] for (s, d) in sc.links if sc.vehicle_ids[d] == vid}
        for j, e in edges.items():
            # measured = held + broker + telemetry age ± the agents' clock residual (ms)
            assert e["count"] > 0 and e["mean_s"] > held_mean[(j, vid)] - 0.01, (vid, e)
            # ... and the fastest one came within 0.25 s of its edge's largest delay (the
            # mean does not say it: under load 15 it reached 0.6 s, queued in starved
            # processes; a clock mapped wrong by more shows in every message, the fastest too)
            assert e["min_s"] < bound[(j, vid)] + 0.25, (vid, e)
    clocks = {v: (st["own_clock"], st["overruns"]) for v, st in status.items()}
    assert last < CONVERGED_M, (errors, clocks)  # ... and the agents brought it to < 5 cm


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_restarted_agent_rejoins_and_a_lost_broker_makes_every_agent_hold(tmp_path):
    mission, sc, tag = _mission(tmp_path)
    fleet = fleet_name()
    base = free_port_block(sc.n + 1)
    port = base + sc.n
    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        mqtt = f"mqtt://127.0.0.1:{port}"
        obs = Observer(sc, fleet, port=port).start()
        procs.start("fleet", fleet_cmd(mission, base))
        for k in sc.vehicle_ids:
            procs.start(f"agent{k}", _agent(mission, k, base, fleet, mqtt, "--forever"))
        assert wait_for(lambda: _all(obs, sc, "engaging"), 60), (obs.modes(), procs.tails())
        publish_start(fleet, time.time() + 1.0, tag, port=port)
        assert wait_for(lambda: _took_over(obs, sc), 30), (obs.modes(), procs.tails())

        # vehicle 4 hears 3 (G3) and 5 (G1): 3 killed drops out of its law ...
        procs.stop("agent3", signal.SIGKILL)
        assert wait_for(lambda: 3 not in obs.status[4]["neighbours_alive"], 20), obs.status[4]
        # ... and the restarted agent takes over at the mission time in force, rejoins
        procs.start("agent3", _agent(mission, 3, base, fleet, mqtt, "--forever"))
        assert wait_for(lambda: 3 in obs.status[4]["neighbours_alive"], 60), obs.status[4]
        again = lambda: obs.status[3].get("mode") in ("flying", "holding")  # noqa: E731
        assert wait_for(again, 30), obs.status[3]
        assert obs.status[3]["mission_time_s"] > 3.0
        assert "neighbour 3 lost" in procs.log("agent4")
        assert "neighbour 3 rejoined" in procs.log("agent4")
        obs.close()

        # the broker gone: every agent notices, keeps course, then commands HOLD (or was
        # holding already: under load a starved neighbour can have made it hold before)
        logs = lambda k: procs.log(f"agent{k}")  # noqa: E731
        mark = {k: len(logs(k)) for k in sc.vehicle_ids}
        procs.stop(f"mosquitto-{port}")

        def holding(k: int) -> bool:
            after = logs(k)[mark[k] :]
            before = logs(k)[: mark[k]]
            return "commanding HOLD" in after or (
                before.rfind("commanding HOLD") > before.rfind("flying the law again")
            )

        noticed = lambda: all("broker lost (" in logs(k)[mark[k] :] for k in sc.vehicle_ids)  # noqa: E731
        assert wait_for(noticed, 30), [logs(k)[-500:] for k in sc.vehicle_ids]
        assert wait_for(lambda: all(holding(k) for k in sc.vehicle_ids), 30), [
            logs(k)[-500:] for k in sc.vehicle_ids
        ]
        # back: they reconnect and fly the law again
        mark = {k: len(logs(k)) for k in sc.vehicle_ids}
        start_broker(port, tmp_path, procs)

        def back() -> bool:
            return all("flying the law again" in logs(k)[mark[k] :] for k in sc.vehicle_ids)

        assert wait_for(back, 40), [logs(k)[-500:] for k in sc.vehicle_ids]
