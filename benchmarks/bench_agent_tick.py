"""One formation agent's control tick, in one process: CPU per tick and a digest of every
setpoint, for the six agents of the paper's mission at its Δt.

    .venv/bin/python benchmarks/bench_agent_tick.py --dt 0.01 --ticks 3000

No sockets, broker or fleet processes, so the figure does not depend on a fleet keeping
real time on a shared machine (``bench_agents.py`` measures the whole agent, MAVLink and
MQTT included). The six agents of ``missions/paper-section4.yaml`` started near their
arrowhead (as ``bench_agents_paper.py`` flies it) are :class:`gcs.agent.law.AgentTick` s
with the options ``gcs agent`` gives them (wall-clock law: timing-robust, hold-safe
climb-rate setpoints). Each tick every agent

* takes its own vehicle's sample of the step (the plant is the model's own prediction
  under the references sent, so the fleet flies what the agents command) and its
  in-neighbours' samples ``--delay`` steps old (what the broker brings);
* runs what :meth:`gcs.agent.agent.FormationAgent._tick` runs for a flying agent:
  the neighbours' health, :meth:`AgentTick.step`, the last guard and the wire fields.

The backend is the agent's (``--kernels``, else ``GCS_KERNELS``, else numba when it imports:
:data:`gcs.core.kernels.AGENT_MIN_VEHICLES`). Printed: CPU ms per agent tick (median, p99,
mean over the measured ticks; the plant and the samples' intake are not timed), the
kernels' backend and the load; and ``digest``, the SHA-256 of every setpoint the six agents
sent (the guarded references and their wire fields, as float64 bytes): a change that keeps
the setpoints bit for bit keeps it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

CLOCK = time.process_time


def build(dt: float, kernels: str | None):
    from agent_helpers import near_formation_text

    from gcs.agent.law import AgentTick
    from gcs.agent.local import fleet_reference, neighbourhood
    from gcs.core.kernels import AGENT_MIN_VEHICLES
    from gcs.core.kernels import select as select_kernels
    from gcs.core.tracks import TrackStore
    from gcs.mission.compile import load_mission_text
    from gcs.service.link import LinkHealth

    text = near_formation_text(
        (ROOT / "missions" / "paper-section4.yaml").read_text(), dt=dt, duration=120.0
    )
    sc = load_mission_text(text, "paper-near")
    ref = fleet_reference(sc)
    agents = []
    for k in sc.vehicle_ids:
        nb = neighbourhood(sc, k)
        tracks = TrackStore(nb.scenario.n)
        tick = AgentTick(
            nb.scenario,
            tracks,
            [],
            ref,
            slip_steps=max(1, round(0.2 / dt)),
            lost_after=1.0,
            rejoin_after=1.0,
            kernels=select_kernels(kernels, nb.scenario.n, auto_min=AGENT_MIN_VEHICLES),
        )
        health = LinkHealth(nb.scenario.n, 1.0, 1.0)
        agents.append((nb, tracks, tick, health))
    return sc, agents


def run(dt: float, ticks: int, warm: int, delay: int, kernels: str | None) -> dict:
    sc, agents = build(dt, kernels)
    n = sc.n
    state = sc.initial_state.astype(float).copy()
    t = 100.0
    # samples of every vehicle, per step, for the neighbours' delayed reads
    past: list[tuple[float, np.ndarray]] = []

    def deliver(t_now: float, own: np.ndarray) -> None:
        past.append((t_now, own.copy()))
        del past[: -delay - 1]
        ts, old = past[0]
        for nb, tracks, _tick, health in agents:
            tracks.add(0, t_now, own[nb.fleet_index[0]])
            health.arrived(0, t_now)
            for r, g in enumerate(nb.fleet_index[1:], start=1):
                if tracks.add(r, ts, old[g]):
                    health.arrived(r, t_now)

    # before takeover: a fleet keeping course, every vehicle engaged
    for _ in range(60):
        state[:, :3] += state[:, 3:] * dt
        deliver(t, state)
        t += dt
    home_up = np.zeros(1)
    send = np.ones(1, dtype=bool)
    for _nb, _tracks, tick, _health in agents:
        tick.engaged[0] = True
        tick.hold(t)
        tick.take_over(t, 0.0)
    digest = hashlib.sha256()
    per_tick: list[float] = []
    own = np.empty((n, 6))
    for k in range(warm + ticks):
        for i, (_nb, _tracks, tick, _health) in enumerate(agents):
            own[i] = tick.predict(t)[0]
        deliver(t, own)
        t += dt
        spent = 0.0
        for nb, _tracks, tick, health in agents:
            c0 = CLOCK()
            alive = health.update(t)
            refs = tick.step(t, alive)
            hu = np.full(nb.scenario.n, np.nan)
            hu[0] = home_up[0]
            snd = np.zeros(nb.scenario.n, dtype=bool)
            snd[0] = send[0]
            out, ok = tick.guarded(t, refs, hu, snd)
            climb_rate, vertical = tick.wire(out, np.array([0]), hu)
            spent += CLOCK() - c0
            digest.update(np.ascontiguousarray(out[:1], dtype=np.float64).tobytes())
            for key in sorted(vertical):
                digest.update(key.encode() + np.asarray(vertical[key], np.float64).tobytes())
            digest.update(bytes([bool(ok[0]), bool(climb_rate)]))
        if k >= warm:
            per_tick.append(spent / n)
    a = np.array(per_tick) * 1e3
    ctl = agents[0][2].ctl
    return {
        "dt": dt,
        "ticks": ticks,
        "delay_steps": delay,
        "cpu_ms_per_tick_p50": round(float(np.median(a)), 4),
        "cpu_ms_per_tick_p99": round(float(np.percentile(a, 99)), 4),
        "cpu_ms_per_tick_mean": round(float(a.mean()), 4),
        "kernels": agents[0][2].predictor.kernels.name,
        "robust_fallbacks": sum(a_[2].ctl.robust_fallbacks for a_ in agents if a_[2].ctl),
        "timing_robust": bool(ctl.timing_robust) if ctl else None,
        "digest": digest.hexdigest(),
        "load": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser()
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--warm", type=int, default=50)
    ap.add_argument("--delay", type=int, default=3, help="neighbours' samples' age, steps")
    ap.add_argument("--kernels", default=None, help="numpy | numba | auto (GCS_KERNELS)")
    ap.add_argument("--profile", metavar="FILE", help="write a cProfile of the run")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    if args.profile:
        import cProfile

        prof = cProfile.Profile(CLOCK)
        r = prof.runcall(run, args.dt, args.ticks, args.warm, args.delay, args.kernels)
        prof.dump_stats(args.profile)
    else:
        r = run(args.dt, args.ticks, args.warm, args.delay, args.kernels)
    print(json.dumps(r))
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
