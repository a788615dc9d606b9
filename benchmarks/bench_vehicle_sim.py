"""How many vehicles one ``vehicle_sim`` process keeps in real time, and how fast it runs.

For each fleet size N (default streams: 50 Hz GLOBAL_POSITION_INT and
LOCAL_POSITION_NED, 20 Hz ATTITUDE, 1 Hz HEARTBEAT/SYS_STATUS/...; physics at 100 Hz)
and scenario (``--scenario``):

* ``loiter`` (default): fixed-wing, airborne, every vehicle in HOLD flying its loiter
  circle (the most expensive guidance law);
* ``cruise``: fixed-wing, airborne, flying straight at the paper mission's initial
  velocities (N > 6 repeat Table 1 with offsets);
* ``ground``: multicopters landed and disarmed (physics nearly idle: telemetry only).

* **real time**: serve the fleet over UDP at ``--speed 1`` for a few wall seconds and
  report the achieved real-time factor (sim s / wall s), pacing overruns, the
  process's CPU use and the datagrams sent per second;
* **free-running**: the same with ``speed = inf``: the real-time factor reached is the
  speed-up available at that N.

The simulator process is pinned to one core; a sink process on the other core binds
the N target ports and drains them (counting what arrives), so every datagram is
really sent and received. Prints a table; this is not a timed test.

    .venv/bin/python benchmarks/bench_vehicle_sim.py                # the default sizes
    .venv/bin/python benchmarks/bench_vehicle_sim.py --sizes 6 500 --seconds 5
    .venv/bin/python benchmarks/bench_vehicle_sim.py --scenario ground
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import resource
import select
import signal
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # ports.py: the tests' free port blocks

import numpy as np  # noqa: E402
from ports import free_port_block  # noqa: E402

from gcs.mission import load_mission  # noqa: E402
from protocol.clock import SimClock, WallClock  # noqa: E402
from vehicle_sim.engine import FleetConfig, SitlEngine  # noqa: E402
from vehicle_sim.modes import Mode  # noqa: E402
from vehicle_sim.profiles import MULTICOPTER, profile_for_scenario  # noqa: E402
from vehicle_sim.server import SitlServer  # noqa: E402

SCENARIOS = ("loiter", "cruise", "ground")


def fleet(n: int, scenario: str) -> FleetConfig:
    """The benchmark fleet: n vehicles of ``scenario``."""
    if scenario == "ground":
        return FleetConfig(count=n, profile=MULTICOPTER)
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    x0 = np.array(sc.initial_state)
    reps = -(-n // len(x0))
    init = np.tile(x0, (reps, 1))[:n].copy()
    init[:, 0] += 500.0 * (np.arange(n) // len(x0))  # copies of Table 1, 500 m apart
    return FleetConfig(count=n, profile=profile_for_scenario(sc), dt=sc.dt, initial_state=init)


def _cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def sink_main(base: int, n: int) -> int:
    """Bind base..base+n-1, drain until SIGTERM, print the datagram count."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, n + 64)), hard))
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {1})
    ep = select.epoll()
    socks = {}
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        socks[s.fileno()] = s
        ep.register(s.fileno(), select.EPOLLIN)
    count = 0
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    print("ready", flush=True)
    while not stop:
        for fd, _ in ep.poll(0.2):
            s = socks[fd]
            while True:
                try:
                    s.recv(65536)
                except BlockingIOError:
                    break
                count += 1
    print(count, flush=True)
    return 0


async def _run(n: int, scenario: str, speed: float, seconds: float, base: int) -> dict[str, float]:
    cfg = fleet(n, scenario)
    engine = SitlEngine(cfg, SimClock(cfg.dt, speed=speed))
    if scenario == "loiter":
        for k in range(n):
            engine.autopilot.set_mode(k, Mode.HOLD)
    server = SitlServer(engine, target=("127.0.0.1", base))
    wall = WallClock()
    async with asyncio.TaskGroup() as tg:
        tg.create_task(server.run(), name="sitl-server")
        await server.ready.wait()
        await asyncio.sleep(0.5)  # warm up
        s0 = server.stats()
        cpu0, w0 = _cpu_seconds(), wall.now()
        tx0 = sum(ep.stats.tx_datagrams for ep in server.endpoints)
        await asyncio.sleep(seconds)
        s1 = server.stats()
        cpu1, w1 = _cpu_seconds(), wall.now()
        tx1 = sum(ep.stats.tx_datagrams for ep in server.endpoints)
        server.stop()
    dw = w1 - w0
    return {
        "rtf": (s1.sim_time - s0.sim_time) / dw,
        "cpu": 100.0 * (cpu1 - cpu0) / dw,
        "tx": (tx1 - tx0) / dw,
        "overruns": float(s1.overruns - s0.overruns),
        "lag": s1.lag,
    }


def measure(n: int, scenario: str, seconds: float) -> dict[str, float]:
    base = free_port_block(n)
    sink = subprocess.Popen(
        [sys.executable, __file__, "--sink", str(base), str(n)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sink.stdout is not None
        if sink.stdout.readline().strip() != "ready":
            raise RuntimeError("sink did not start")
        real = asyncio.run(_run(n, scenario, 1.0, seconds, base))
        free = asyncio.run(_run(n, scenario, math.inf, seconds, base))
    finally:
        sink.send_signal(signal.SIGTERM)
        out, _ = sink.communicate(timeout=10)
    received = int(out.split()[-1]) if out.split() else -1
    return {
        "n": n,
        "rt_rtf": real["rtf"],
        "rt_cpu": real["cpu"],
        "rt_tx": real["tx"],
        "rt_overruns": real["overruns"],
        "free_rtf": free["rtf"],
        "free_cpu": free["cpu"],
        "received": received,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[6, 50, 100, 250, 500, 750, 1000])
    p.add_argument("--seconds", type=float, default=4.0, help="wall seconds per measurement")
    p.add_argument("--scenario", choices=SCENARIOS, default="loiter")
    p.add_argument("--sink", type=int, nargs=2, metavar=("BASE", "N"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sink:
        return sink_main(*args.sink)
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {0})  # one core for the simulator
    import logging

    logging.basicConfig(level=logging.ERROR)
    print(
        f"vehicle_sim benchmark: scenario {args.scenario}, dt 0.01 s, "
        f"50 Hz position streams, {args.seconds} s per measurement"
    )
    print(
        f"{'N':>6} | {'RT factor':>9} {'CPU %':>6} {'datagrams/s':>11} {'overruns':>8} | "
        f"{'free-run x':>10} {'CPU %':>6}"
    )
    rows = []
    for n in args.sizes:
        r = measure(n, args.scenario, args.seconds)
        rows.append(r)
        print(
            f"{n:>6} | {r['rt_rtf']:>9.3f} {r['rt_cpu']:>6.1f} {r['rt_tx']:>11.0f} "
            f"{int(r['rt_overruns']):>8} | {r['free_rtf']:>10.2f} {r['free_cpu']:>6.1f}",
            flush=True,
        )
    keeps = [r["n"] for r in rows if r["rt_rtf"] >= 0.99 and r["rt_overruns"] == 0]
    six = next((r for r in rows if r["n"] == 6), None)
    print()
    print(f"largest N kept in real time (RT factor >= 0.99, no overruns): {max(keeps, default=0)}")
    if six is not None:
        print(f"speed-up at N = 6 (free-running): {six['free_rtf']:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
