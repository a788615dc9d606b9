"""The formation service's CPU outside the control tick at N vehicles, in process (issue
12, session 15): what it spends per 20 ms step on a packed SITL fleet's traffic.

    .venv/bin/python benchmarks/bench_service_rx.py --n 1000 --steps 1000
    .venv/bin/python benchmarks/bench_service_rx.py --root OTHER_CHECKOUT  # before

A :class:`gcs.service.service.FormationService` opens its links as in flight (links of
250 vehicles, one ``udpin://`` loopback port each, the batched receive path with its
compiled loops), its vehicles placed (home, clock offset) and heard from their address;
then ``--steps`` steps of what ``vehicle_sim --pack`` sends at its default rates
(LOCAL_POSITION_NED and GLOBAL_POSITION_INT every step, ATTITUDE at 20 Hz; HEARTBEAT,
SYS_STATUS, EXTENDED_SYS_STATE, BATTERY_STATUS, GPS_RAW_INT, HOME_POSITION and
MISSION_CURRENT at 1 Hz, each vehicle at its own phase; every vehicle's TIMESYNC answer
to the service's request in the same step, in datagrams of their own before the step's
telemetry, as the fleet replies between steps) go, packed per link into datagrams of up
to 1400 bytes, through :meth:`FormationService._received` (the batched receive path, the
service's intake: health, recorder arrivals, tracks), ``--per-step`` batches a step
(``--steps-per-batch K``: K steps in one batch, a service that drains its inbox every
K steps; the mean and the percentiles are then over every step, the empty ones too).
Every 0.2 s of steps the TIMESYNC round (:meth:`FleetLinks.timesync`'s work) runs, every
1 s the GCS heartbeat round. No datagram goes through a socket (the reads are
``protocol.udp``'s, measured by ``bench_rx.py``'s ``socket`` row).

Printed: CPU ms per step (``time.process_time``, this process only) of the receive path
(mean over the steps, the TIMESYNC rounds' answers included; p50 and the worst step; the
mean and the worst of the steps whose batch carries every vehicle's TIMESYNC answer),
of the TIMESYNC and heartbeat rounds (mean per step), and their sum; the samples the
tracks took (both trees must agree). ``--root`` imports the service from another
checkout (the code before a change: the same script measures both).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import socket
import sys
import time
from dataclasses import replace
from pathlib import Path

HERE = str(Path(__file__).resolve().parent)
CHUNK = 250
DT = 0.02
OFFSET = 7.0  # vehicle boot clock − service clock, s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--per-step", type=int, default=1, help="batches a step's datagrams come in")
    ap.add_argument(
        "--steps-per-batch",
        type=int,
        default=1,
        help="K: K steps' datagrams in one batch, every K-th step (a service behind)",
    )
    ap.add_argument("--pack", type=int, default=1400, help="packed datagram bytes at most")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument(
        "--sample", metavar="FILE", help="a sampling CPU profile of the steps (bench_service's)"
    )
    args = ap.parse_args()
    root = args.root.resolve()
    sys.path.insert(0, str(root))
    # the link-by-link TIMESYNC round of a tree without FleetLinks.timesync_round, loaded
    # now (with the root's gcs), not inside a timed round
    sys.path.insert(1, str(Path(HERE).parent / "tests"))
    import test_fleet_rounds  # noqa: F401

    logging.basicConfig(level=logging.ERROR)
    print(f"code from: {root.name}; load average before: {os.getloadavg()}")
    print(
        "| N | receive mean | p50 | worst step | answers' step mean | max | TIMESYNC round | "
        "heartbeat round | total | samples |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.n:
        for _ in range(args.repeats):
            r = asyncio.run(
                run(n, args.steps, args.per_step, args.pack, args.sample, args.steps_per_batch)
            )
            print(
                f"| {n} | {r['rx_mean']:.3f} | {r['rx_p50']:.3f} | {r['rx_max']:.2f} | "
                f"{r['burst_mean']:.2f} | {r['burst_max']:.2f} | {r['ts_mean']:.3f} | "
                f"{r['hb_mean']:.3f} | {r['total']:.3f} | {r['samples']} |"
                f" (worst steps {r['worst_steps']}; p10/50/90/95/99 "
                f"{', '.join(f'{x:.2f}' for x in r['rx_pct'])})",
                flush=True,
            )
    print(f"load average after: {os.getloadavg()}")


class _Clock:
    """The service clock, moved by the script."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    async def sleep(self, s: float) -> None:
        await asyncio.sleep(0)


def _stream(n: int, steps: int, pack: int):
    """Per step, the encoded frames of every vehicle (lists of bytes), and per link its
    datagrams of the step: ``(rows of each link, frames[step][k])``."""
    import numpy as np

    from protocol.codec import Encoder
    from protocol.messages import (
        Attitude,
        BatteryStatus,
        ExtendedSysState,
        GlobalPositionInt,
        GpsRawInt,
        Heartbeat,
        HomePosition,
        LocalPositionNed,
        MissionCurrent,
        SysStatus,
    )

    enc = [Encoder(k % CHUNK + 1, 1) for k in range(n)]
    rng = np.random.default_rng(1)
    pos = rng.normal(0, 100, (n, 3))
    hb = Heartbeat(type=2, autopilot=12, base_mode=129 | 28, custom_mode=6 << 16)
    once = [SysStatus(), ExtendedSysState(landed_state=2), BatteryStatus(), GpsRawInt()]
    out = []
    for step in range(steps):
        ms = round((100.0 + OFFSET + DT * (step + 1)) * 1000)
        frames = []
        for k in range(n):
            pos[k, 0] += 0.2
            x, y, z = (float(v) for v in pos[k])
            f = [
                enc[k].encode(LocalPositionNed(ms, x, y, z, 10.0, 0.1, 0.0)),
                enc[k].encode(GlobalPositionInt(ms, 473900000, 85400000, 500000, 12000)),
            ]
            if step % 5 in (0, 2):
                f.append(enc[k].encode(Attitude(ms, 0.01, 0.02, 1.5)))
            if (step + k) % 50 == 0:
                f.append(enc[k].encode(hb))
                f += [enc[k].encode(m) for m in once]
                f.append(enc[k].encode(HomePosition(latitude=473900000 + k, longitude=85400000)))
                f.append(enc[k].encode(MissionCurrent(seq=0)))
            frames.append(f)
        out.append(frames)
    return out


def _datagrams(frames, n: int, pack: int, addr):
    """One step's frames (``frames[k]``: vehicle k's, or None) as the links' packed
    datagrams."""
    import numpy as np

    from protocol.udp import Datagram
    from vehicle_sim.server import pack_spans

    out = []
    for c, start in enumerate(range(0, n, CHUNK)):
        mine = [b"".join(f) for f in frames[start : start + CHUNK] if f]
        if not mine:
            continue
        data = b"".join(mine)
        off = np.r_[0, np.cumsum([len(d) for d in mine])]
        out += [Datagram(c, data[a:b], addr) for a, b in pack_spans(off, pack)]
    return out


async def run(
    n: int, steps: int, per_step: int, pack: int, sample: str | None = None, behind: int = 1
) -> dict:
    import numpy as np

    from gcs.mission.synthetic import synthetic
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.codec import Encoder
    from protocol.messages import HomePosition, Timesync
    from protocol.udp import Inbox

    # where the service's requests go: a socket nobody reads (the kernel drops the rest)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    addr = sink.getsockname()
    parts = [range(s, min(n, s + CHUNK)) for s in range(0, n, CHUNK)]
    ports = []
    for _ in parts:  # free loopback ports for the service's links
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            ports.append(probe.getsockname()[1])
    sc = synthetic(n, "ring", duration=10.0, dt=DT)
    sysids = tuple(k + 1 for rows in parts for k in range(len(rows)))
    urls = tuple(f"udpin://127.0.0.1:{ports[c]}" for c, rows in enumerate(parts) for _ in rows)
    sc = replace(sc, vehicle_sysids=sysids, vehicle_links=urls)
    clock = _Clock()
    svc = FormationService(sc, ServiceOptions(telemetry_hz=50), clock)
    fleet = svc.fleet
    await fleet.open(
        Inbox(4096),
        sc.limits,
        svc._on_sample,
        svc._on_reset,
        on_samples=svc._on_samples,
        rx_compiled=svc.kernels.name == "numba",
    )
    try:
        # placed: a clock offset and a home each, heard from the fleet's address
        for lk in fleet.links:
            lk.timesync.add(99.0, 99.0 + OFFSET + 0.005, 99.01)
            lk.publish_placement()
        homes = [
            [
                Encoder(k % CHUNK + 1, 1).encode(
                    HomePosition(latitude=473900000 + k, longitude=85400000)
                )
            ]
            for k in range(n)
        ]
        svc._received(_datagrams(homes, n, pack, addr))
        frames = _stream(n, steps, pack)
        rx, ts_cpu, hb_cpu = [], 0.0, 0.0
        enc_ts = [Encoder(k % CHUNK + 1, 1) for k in range(n)]
        hb_round = fleet.heartbeats()
        answers = None
        burst: list[int] = []  # the steps whose batch carried every vehicle's answer
        dgs: list = []
        sampler = None
        if sample:
            sys.path.insert(1, HERE)
            from bench_service import _Sampler

            sampler = _Sampler()
            sampler.start()
        for step in range(steps):
            clock.t = 100.0 + DT * (step + 1) + 0.004
            if step % 10 == 0:  # the TIMESYNC round every 0.2 s
                c0 = time.process_time()
                _timesync_round(fleet, clock.t)
                ts_cpu += time.process_time() - c0
                ts1 = int(clock.t * 1e9)
                tab = fleet.table
                if hasattr(tab, "ts_open"):  # the awaited requests in the table (session 15)
                    due = np.flatnonzero((tab.ts_open & (tab.ts_key == ts1)).any(axis=1))
                    due = due.tolist()
                else:
                    due = [lk.row for lk in fleet.links if ts1 in lk._ts_pending]
                if due:  # every vehicle asked answers in its next step's datagram
                    tc1 = int((clock.t + 0.002 + OFFSET) * 1e9)
                    answers = [[] for _ in range(n)]
                    for k in due:
                        answers[k] = [enc_ts[k].encode(Timesync(tc1=tc1, ts1=ts1))]
            if step % 50 == 0:  # the GCS heartbeat every second
                c0 = time.process_time()
                await _one_pass(hb_round)
                hb_cpu += time.process_time() - c0
            # the answers first, in datagrams of their own (the fleet replies between steps)
            if answers is not None:
                dgs += _datagrams(answers, n, pack, addr)
                burst.append(step + (-(step + 1) % behind))  # the step its batch goes in
            dgs += _datagrams(frames[step], n, pack, addr)
            answers = None
            if (step + 1) % behind:  # a service behind: this step's come with the next's
                rx.append(0.0)
                continue
            m = -(-len(dgs) // per_step)
            c0 = time.process_time()
            for i in range(0, len(dgs), m):
                svc._received(dgs[i : i + m])
            rx.append(time.process_time() - c0)
            dgs = []
        hb_round.close()
        if sampler is not None:
            sampler.stop()
            sampler.report(sample, steps)
    finally:
        fleet.close()
        sink.close()
    rx_ms = 1e3 * np.array(rx[10:])
    burst_ms = 1e3 * np.array([rx[k] for k in burst if 10 <= k < len(rx)] or [np.nan])
    return {
        "rx_mean": float(rx_ms.mean()),
        "rx_p50": float(np.median(rx_ms)),
        "rx_max": float(rx_ms.max()),
        "rx_pct": [float(np.percentile(rx_ms, q)) for q in (10, 50, 90, 95, 99)],
        "burst_mean": float(burst_ms.mean()),
        "burst_max": float(burst_ms.max()),
        "ts_mean": 1e3 * ts_cpu / steps,
        "hb_mean": 1e3 * hb_cpu / steps,
        "total": float(rx_ms.mean()) + 1e3 * (ts_cpu + hb_cpu) / steps,
        "samples": int(fleet.table.samples.sum()),
        "worst_steps": [int(k) + 10 for k in np.argsort(rx_ms)[-4:]],
    }


def _timesync_round(fleet, now: float) -> None:
    """One wake-up of FleetLinks.timesync: its round where the code has one (session
    15), else the link-by-link body it had before (verbatim: this checkout's
    tests/test_fleet_rounds.py keeps it as its oracle)."""
    if hasattr(fleet, "timesync_round"):
        fleet.timesync_round(now)
        return
    import math

    from test_fleet_rounds import old_timesync_round  # (imported by main, before timing)

    due = fleet.__dict__.setdefault("_bench_due", [-math.inf] * len(fleet.links))
    old_timesync_round(fleet, due, now)


async def _one_pass(coro) -> None:
    """Run the heartbeats coroutine up to its next sleep (one round)."""
    with contextlib.suppress(StopIteration):
        coro.send(None)


if __name__ == "__main__":
    main()
