"""How many vehicles one formation-service process flies at 50 Hz (prints a table).

    .venv/bin/python benchmarks/bench_service.py [--sizes 50 100 200 300] [--seconds 20]

For each fleet size N, ``vehicle_sim`` subprocesses (at most 250 vehicles each: MAVLink
sysids are 1..255 per link) fly a synthetic ring fleet in real time with a 50 Hz physics
step and 50 Hz position telemetry; the service runs in this process on the wall clock
with a 50 Hz control tick (telemetry in, setpoints out). Reported: control ticks, ticks
skipped because the process fell behind, the tick's latency (p50/p99, ms), datagrams
dropped at the service's receive queue, position samples received per vehicle per
second, and the service's CPU use. Goal (issue 4): 300 vehicles, p99 < 5 ms, no drops.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.mission.synthetic import synthetic, to_mission_yaml  # noqa: E402
from gcs.service.service import FormationService, ServiceOptions  # noqa: E402
from protocol.clock import WallClock  # noqa: E402

CHUNK = 250


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def one(n: int, seconds: float, base: int, tmp: Path) -> dict:
    sc = synthetic(n, "ring", duration=seconds, dt=0.02)
    ids: list[int] = []
    procs = []
    for c, start in enumerate(range(0, n, CHUNK)):
        rows = range(start, min(n, start + CHUNK))
        chunk_ids = [k + 1 for k in range(len(rows))]
        ids += chunk_ids
        path = tmp / f"fleet-{n}-{c}.yaml"
        path.write_text(to_mission_yaml(sc, rows, chunk_ids))
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "vehicle_sim",
                    "--mission",
                    str(path),
                    "--target",
                    f"127.0.0.1:{base + start}",
                    "--rate",
                    "LOCAL_POSITION_NED=50",
                    "--log-level",
                    "WARNING",
                ],
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
    sc = replace(sc, vehicle_ids=tuple(ids))
    svc = FormationService(
        sc, ServiceOptions(base_port=base, telemetry_hz=50, connect_timeout=60), WallClock()
    )
    try:
        cpu0 = cpu_seconds()
        wall0 = time.perf_counter()
        res = asyncio.run(svc.run())
        cpu = cpu_seconds() - cpu0
        wall = time.perf_counter() - wall0
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=10)
    ex = res.extra
    flown = max(res.record_times[-1] if res.record_times.size else 0.0, 1e-9)
    samples = sum(lk["position_samples"] for lk in ex["links"]) / n
    return {
        "n": n,
        "ticks": ex["control_ticks"],
        "skipped": ex["skipped_ticks"],
        "p50_ms": 1e3 * (ex["tick_latency_p50_s"] or 0),
        "p99_ms": 1e3 * (ex["tick_latency_p99_s"] or 0),
        "dropped": ex["inbox_dropped"],
        "rate_hz": samples / (flown + 5.0),  # samples also arrive while connecting
        "cpu": cpu / wall,
        "formation_m": res.summary()["formation_error_m"],
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 300])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--base-port", type=int, default=30000)
    args = ap.parse_args()
    print(
        f"{'N':>5} {'ticks':>6} {'skipped':>8} {'tick p50 ms':>12} {'tick p99 ms':>12} "
        f"{'rx dropped':>11} {'samples/s/veh':>14} {'service CPU':>12}"
    )
    with tempfile.TemporaryDirectory() as d:
        for n in args.sizes:
            r = one(n, args.seconds, args.base_port, Path(d))
            print(
                f"{r['n']:>5} {r['ticks']:>6} {r['skipped']:>8} {r['p50_ms']:>12.2f} "
                f"{r['p99_ms']:>12.2f} {r['dropped']:>11} {r['rate_hz']:>14.1f} "
                f"{100 * r['cpu']:>11.0f}%",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
