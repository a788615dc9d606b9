"""The paper's mission flown by six `gcs agent` processes over a real Mosquitto, in real
time, with the paper's delays on the path: formation error over time and CPU per agent.

    .venv/bin/python benchmarks/bench_agents_paper.py --dt 0.01 --fly 75 --json paper.json

The set-up of ``tests/test_agents_flight.py`` (the convergence test, which flies Δt =
0.1 s) at any Δt, the paper's 0.01 s by default: one ``vehicle_sim`` for the six vehicles
(speed 1), the link emulator's MQTT proxy (``gcs.agent.netem``) between every agent and
the broker holding each neighbour's state for the mission's τ_ij(t) (the sinusoidal τ2/τ3,
≤ 0.08 s), six ``gcs agent`` processes (``--forever --lost-after 2``), the paper's mission
started ±5 m around its arrowhead (every vehicle at ζ*: the error at takeover is the spread,
whatever the start-up took; from Table 1's start the error is 760 m and takes ~80 s of
mission more). Mission time 0 is published once every agent is engaging.

Printed once a second of mission: the formation error (m) of the agents' own published
states (the newest instant every vehicle has a state for), the 1-minute load. At the end
(``--json``: the same as one object):

* per agent: CPU seconds of its process per mission second (``cpu_per_sim_s``: the cores
  one agent takes at this Δt in real time), control ticks and skipped ticks (overruns),
  its measured in-edge delay mean / min (s), neighbours lost (log lines);
* the formation error at 30, 50, 60 and the last five seconds' median at the end;
* the machine: cores, 1-minute load at start and end. On a shared machine these are the
  machine's figures, not the protocol's: say the load with them.

Needs ``mosquitto`` on 127.0.0.1:1883 (``--mqtt-port``) as the tests do.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def _proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def fly(args, tmp: Path) -> dict:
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
        wait_for,
        wait_port,
    )
    from network_helpers import MISSIONS, free_port_block

    from gcs.agent.payload import mission_tag
    from gcs.mission import load_mission

    text = near_formation_text(
        (MISSIONS / "paper-section4.yaml").read_text(),
        dt=args.dt,
        duration=args.fly + 30.0,
    )
    mission = tmp / "paper-near.yaml"
    mission.write_text(text)
    sc, tag = load_mission(mission), mission_tag(text)
    fleet = fleet_name()
    base = free_port_block(2 * sc.n)
    listen = base + sc.n
    obs = Observer(sc, fleet, port=args.mqtt_port).start()
    errors: list[tuple[float, float, float]] = []
    load0 = os.getloadavg()[0]
    try:
        with Processes(tmp) as procs:
            cmd = netem_cmd(mission, fleet, args.mqtt_port, listen)
            procs.start("netem", cmd)
            assert wait_port(listen + sc.n - 1), procs.log("netem")
            procs.start("fleet", fleet_cmd(mission, base))
            agents = {}
            for i, k in enumerate(sc.vehicle_ids):
                cmd = agent_cmd(mission, k, base + k - 1, fleet, "--forever", "--lost-after", "2")
                cmd[cmd.index("--mqtt") + 1] = f"mqtt://127.0.0.1:{listen + i}"
                agents[k] = procs.start(f"agent{k}", cmd)
            launched = time.monotonic()

            def engaging() -> bool:
                st = obs.status
                return len(st) == sc.n and all(s.get("mode") == "engaging" for s in st.values())

            if not wait_for(engaging, args.startup):
                raise RuntimeError(f"agents not engaging after {args.startup} s: {obs.status}")
            startup = time.monotonic() - launched
            t0 = time.time() + 1.0
            publish_start(fleet, t0, tag, port=args.mqtt_port)
            time.sleep(max(0.0, t0 - time.time()))
            cpu0 = {k: _proc_cpu(p.pid) for k, p in agents.items()}
            fleet_cpu0 = _proc_cpu(procs.procs["fleet"].pid)
            m0 = time.monotonic()
            while time.time() < t0 + args.fly:
                time.sleep(1.0)
                e = (time.time() - t0, obs.formation_error(), os.getloadavg()[0])
                errors.append(e)
                print(f"  t {e[0]:5.1f} s  error {e[1]:9.4f} m  load {e[2]:.1f}", flush=True)
            flown = time.monotonic() - m0
            cpu1 = {k: _proc_cpu(p.pid) for k, p in agents.items()}
            fleet_cpu = (_proc_cpu(procs.procs["fleet"].pid) - fleet_cpu0) / flown
            status = dict(obs.status)
            logs = {k: procs.log(f"agent{k}") for k in sc.vehicle_ids}
    finally:
        obs.close()
        clear_retained(fleet, sc.vehicle_ids, port=args.mqtt_port)

    def at(t: float) -> float | None:
        near = [e for s, e, _ in errors if abs(s - t) <= 0.6]
        return round(near[0], 4) if near else None

    per_agent = {}
    for k in sc.vehicle_ids:
        st = status.get(k, {})
        edges = [e for e in st.get("edges", []) if e.get("count")]
        per_agent[k] = {
            "cpu_per_sim_s": round((cpu1[k] - cpu0[k]) / flown, 3),
            "ticks": st.get("ticks"),
            "overruns": st.get("overruns"),
            "delay_mean_s": [round(e["mean_s"], 3) for e in edges],
            "delay_min_s": [round(e["min_s"], 3) for e in edges],
            "lost_lines": sum(" lost" in ln for ln in logs[k].splitlines()),
            "mode": st.get("mode"),
        }
    return {
        "dt": args.dt,
        "fly_s": args.fly,
        "startup_s": round(startup, 1),
        "error_first_m": round(errors[0][1], 4) if errors else None,
        "error_30_m": at(30.0),
        "error_50_m": at(50.0),
        "error_60_m": at(60.0),
        "error_end_m": round(statistics.median(e for _, e, _ in errors[-5:]), 4),
        "agents": per_agent,
        "agents_cores": round(sum(a["cpu_per_sim_s"] for a in per_agent.values()), 2),
        "fleet_cores": round(fleet_cpu, 3),
        "cores": os.cpu_count(),
        "load_start": round(load0, 2),
        "load_end": round(os.getloadavg()[0], 2),
        "series": [(round(s, 1), round(e, 4), round(ld, 1)) for s, e, ld in errors],
    }


def table(r: dict) -> str:
    lines = [
        f"dt {r['dt']} s, {r['fly_s']:.0f} s flown, start-up {r['startup_s']} s, load "
        f"{r['load_start']} -> {r['load_end']} on {r['cores']} cores",
        f"formation error: first {r['error_first_m']} m, 30 s {r['error_30_m']}, "
        f"50 s {r['error_50_m']}, 60 s {r['error_60_m']}, end (median of 5) "
        f"{r['error_end_m']} m",
        f"cores: agents {r['agents_cores']}, vehicle_sim {r['fleet_cores']}",
        f"{'agent':>5} {'cpu/sim_s':>9} {'ticks':>7} {'skipped':>7} {'lost':>4}"
        "  delay mean / min s",
    ]
    for k, a in r["agents"].items():
        lines.append(
            f"{k:>5} {a['cpu_per_sim_s']:>9} {a['ticks']!s:>7} {a['overruns']!s:>7} "
            f"{a['lost_lines']:>4}  {a['delay_mean_s']} / {a['delay_min_s']}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dt", type=float, default=0.01, help="control period, s (paper: 0.01)")
    p.add_argument("--fly", type=float, default=75.0, help="mission seconds flown")
    p.add_argument("--startup", type=float, default=120.0, help="wall s to get engaging")
    p.add_argument("--mqtt-port", type=int, default=1883)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--keep", metavar="DIR", help="keep the logs in DIR")
    args = p.parse_args(argv)
    if args.keep:
        tmp = Path(args.keep)
        tmp.mkdir(parents=True, exist_ok=True)
        row = fly(args, tmp)
    else:
        with tempfile.TemporaryDirectory() as d:
            row = fly(args, Path(d))
    print(table(row))
    if args.json:
        Path(args.json).write_text(json.dumps(row, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
