"""The service's own control tick, in one process, over loopback UDP, by stage.

    .venv/bin/python benchmarks/bench_service_tick.py --sizes 200 1000 --ticks 200

:mod:`bench_tick` times the tick's parts on their own; this script runs
:meth:`gcs.service.service.FormationService._tick` itself, as the service flies it on
the wall clock (timing-robust projection, climb-rate setpoints), over the fleet's links
opened on loopback UDP ports the way ``bench_service`` maps a fleet (links of up to 250
vehicles, one shared port each, every link's vehicles behind one address), so the
setpoints are encoded, packed and really sent (``sendto``). There is no fleet process:
one socket per link plays its router (it announced each vehicle with a HEARTBEAT in
OFFBOARD and drains what the service sends, untimed), the tracks get every vehicle's
sample of the previous step (the model's own prediction under the references sent, as in
:mod:`bench_tick`, untimed), and every home is at the origin.

Reported per size, in this thread's CPU ms per tick (``time.thread_time``; another
process's load does not inflate it the way it does wall time), median and 99th
percentile: ``tick_ms`` (the whole ``_tick``), ``step_ms`` (:meth:`ControlTick.step`,
the timing-robust projection included), ``robust_ms`` (the projection alone),
``send_refs_ms`` (:meth:`FormationService._send_refs`: the last guard, the wire form, the
encode and the sends, the mode bookkeeping), of it ``send_setpoints_ms``
(:meth:`FleetLinks.send_setpoints`), ``metrics_ms`` (the recorder's metrics, every
``metrics_every``: ``FormationService._record``, after the tick and not in ``tick_ms``,
as in the service's loop), ``other_ms`` (the rest of ``_tick``: health, setpoint
timeouts),
``wo_robust_ms`` (the tick without the projection); and the Python calls (``py_calls``)
and C calls (``c_calls``: numpy functions and methods, builtins) one tick makes, counted
with :func:`sys.setprofile` on ticks not timed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # bench_tick's Timed

from bench_tick import Timed  # noqa: E402

import gcs.core.controller as controller_mod  # noqa: E402
from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.service.service import FormationService, ServiceOptions  # noqa: E402
from protocol.clock import SimClock  # noqa: E402
from protocol.codec import Encoder  # noqa: E402
from protocol.messages import Heartbeat  # noqa: E402
from protocol.px4 import Px4Mode, custom_mode  # noqa: E402
from protocol.udp import Inbox  # noqa: E402

DT = 0.02
CHUNK = 250
CLOCK = time.thread_time


def _heartbeat(sysid: int) -> bytes:
    return Encoder(sysid, 1).encode(
        Heartbeat(
            type=2,
            autopilot=12,
            base_mode=1 | 128,
            custom_mode=custom_mode(Px4Mode.OFFBOARD),
            system_status=4,
        )
    )


def _drain(socks) -> int:
    got = 0
    for s in socks:
        while True:
            try:
                got += len(s.recv(65536))
            except BlockingIOError:
                break
    return got


async def run(n: int, ticks: int, warm: int, base_port: int) -> dict:
    rows_of = [list(range(a, min(n, a + CHUNK))) for a in range(0, n, CHUNK)]
    ports = [base_port + k for k in range(len(rows_of))]
    urls = tuple(f"udpin://127.0.0.1:{ports[k]}" for k, rows in enumerate(rows_of) for _ in rows)
    sysids = tuple(j + 1 for rows in rows_of for j in range(len(rows)))
    sc = synthetic(n, "ring", duration=3600.0, dt=DT)
    sc = replace(sc, vehicle_sysids=sysids, vehicle_links=urls)
    clock = SimClock(DT, step=5000)
    svc = FormationService(sc, ServiceOptions(telemetry_hz=50, gc_between_ticks=False), clock)
    inbox = svc._inbox = Inbox(1 << 16)
    fleet = svc.fleet
    await fleet.open(
        inbox,
        sc.limits,
        svc._on_sample,
        svc._on_reset,
        on_samples=svc._on_samples,
        rx_compiled=svc.kernels.name == "numba",
    )
    routers = []
    try:
        for k, rows in enumerate(rows_of):
            r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            r.bind(("127.0.0.1", 0))
            r.setblocking(False)
            r.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            routers.append(r)
            for a in range(0, len(rows), 20):
                blob = b"".join(_heartbeat(j + 1) for j in range(a, min(len(rows), a + 20)))
                r.sendto(blob, ("127.0.0.1", ports[k]))
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not all(lk.peer is not None for lk in fleet.links):
            try:
                async with asyncio.timeout(0.2):
                    fleet.dispatch(await inbox.get())
            except TimeoutError:
                pass
        assert all(lk.peer is not None for lk in fleet.links), "not every vehicle heard"
        assert fleet.offboard_mask().all(), "not every vehicle in OFFBOARD"
        fleet.table.home_enu[:] = 0.0
        tick = svc.tick
        every = np.arange(n)
        state = sc.initial_state.astype(float).copy()
        t = clock.now()
        for _ in range(60):
            state[:, :3] += state[:, 3:] * DT
            svc.tracks.add_many(every, np.full(n, t), state)
            svc.health.arrived_many(every, t)
            clock.advance()
            t = clock.now()
        svc.warm_kernels()
        tick.engaged[:] = True
        tick.observe_lag()
        svc._send_refs(t, tick.hold(t), np.ones(n, dtype=bool))
        tick.take_over(t, 0.0)
        tick.ctl.warm_kernels()
        svc.rec.start_flight()
        _drain(routers)

        robust = Timed(controller_mod.project_robust, CLOCK)
        controller_mod.project_robust = robust
        step = tick.step = Timed(tick.step, CLOCK)
        send_refs = svc._send_refs = Timed(svc._send_refs, CLOCK)
        send_sp = fleet.send_setpoints = Timed(fleet.send_setpoints, CLOCK)
        metrics = svc.rec.metrics = Timed(svc.rec.metrics, CLOCK)
        parts = (robust, step, send_refs, send_sp, metrics)
        names = ("tick", "step", "robust", "send_refs", "send_setpoints", "metrics", "other")
        stages: dict[str, list[float]] = {k: [] for k in names}
        calls = {"py_calls": [], "c_calls": []}
        counted = {"call": 0, "c_call": 0}

        def prof(frame, event, arg):
            if event in counted:
                counted[event] += 1

        wall = []
        try:
            for k in range(warm + ticks + 20):
                sample = tick.predict(t)
                clock.advance()
                now = clock.now()
                svc.tracks.add_many(every, np.full(n, t), sample)
                svc.rec.sample_many(every, np.full(n, t), sample, tick.t0, np.full(n, t))
                svc.health.arrived_many(every, now)
                t = now
                count = k >= warm + ticks
                for p in parts:
                    p.spent = 0.0
                if count:
                    counted["call"] = counted["c_call"] = 0
                    sys.setprofile(prof)
                p0 = time.perf_counter()
                w0 = CLOCK()
                svc._tick(t)
                w1 = CLOCK()
                p1 = time.perf_counter()
                svc._record()  # after the tick, as in the service's loop (not in tick_ms)
                if count:
                    sys.setprofile(None)
                    calls["py_calls"].append(counted["call"])
                    calls["c_calls"].append(counted["c_call"])
                elif k >= warm:
                    wall.append(p1 - p0)
                    whole = w1 - w0
                    stages["tick"].append(whole)
                    stages["step"].append(step.spent)
                    stages["robust"].append(robust.spent)
                    stages["send_refs"].append(send_refs.spent)
                    stages["send_setpoints"].append(send_sp.spent)
                    stages["metrics"].append(metrics.spent)
                    stages["other"].append(whole - step.spent - send_refs.spent)
                _drain(routers)
        finally:
            controller_mod.project_robust = robust.fn
        out: dict = {"n": n, "ticks": ticks, "kernels": svc.kernels.name}
        for name, xs in stages.items():
            a = np.array(xs) * 1e3
            out[f"{name}_ms"] = round(float(np.median(a)), 4)
            out[f"{name}_p99_ms"] = round(float(np.percentile(a, 99)), 4)
        wo = (np.array(stages["tick"]) - np.array(stages["robust"])) * 1e3
        out["wo_robust_ms"] = round(float(np.median(wo)), 4)
        out["wo_robust_p99_ms"] = round(float(np.percentile(wo, 99)), 4)
        out["wall_tick_p50_ms"] = round(float(1e3 * np.median(wall)), 4)
        for name, xs in calls.items():
            out[name] = int(np.median(xs))
        out["load"] = os.getloadavg()
        return out
    finally:
        for r in routers:
            r.close()
        fleet.close()


def main() -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 1000])
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--warm", type=int, default=20)
    ap.add_argument("--base-port", type=int, default=45000)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    results = []
    cols = ("tick", "step", "robust", "wo_robust", "send_refs", "send_setpoints", "metrics")
    print(
        f"{'n':>5} {'kern':>5} "
        + " ".join(f"{c[:14]:>14}" for c in cols)
        + f" {'other':>6} {'py':>6} {'c':>6}   (CPU ms per tick, p50/p99; calls per tick)"
    )
    for n in args.sizes:
        r = asyncio.run(run(n, args.ticks, args.warm, args.base_port))
        results.append(r)
        print(
            f"{n:>5} {r['kernels']:>5} "
            + " ".join(f"{r[c + '_ms']:>6.3f}/{r[c + '_p99_ms']:<7.3f}" for c in cols)
            + f" {r['other_ms']:>6.3f} {r['py_calls']:>6} {r['c_calls']:>6}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
