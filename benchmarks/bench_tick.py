"""Where one control tick of the formation service goes, by stage, in one process.

    .venv/bin/python benchmarks/bench_tick.py --sizes 50 200 1000 --ticks 100 --json tick.json

No sockets and no fleet processes, so the figures do not depend on a fleet keeping real
time on a shared machine: for a synthetic ring fleet of N vehicles the script runs the
parts of :meth:`gcs.service.service.FormationService._tick` on their own
(:class:`gcs.service.tick.ControlTick` on a :class:`gcs.core.tracks.TrackStore`, the
:class:`gcs.service.recorder.Recorder`, :class:`gcs.service.link.LinkHealth`, the
batched setpoint encode), with the wall-clock options the service flies (timing-robust
projection, climb-rate setpoints). Each tick first hands every vehicle's sample of the
previous step to the tracks (``add_many``, the batched receive path's intake; the
"plant" is the model's own prediction under the references sent, so the fleet flies
what the law commands), then runs the tick. Reported per size, in CPU ms per tick (median
and 99th percentile; this process's CPU time, which another process's load does not
inflate the way it does wall time; the wall time per tick alongside):

* ``robust_ms``: :func:`gcs.core.robust.project_robust` alone (timed around the call);
* ``step_ms``: :meth:`ControlTick.step` without it (lag estimation, neighbour reads,
  prediction, lag starts, consensus, the rest of the projection, inversion);
* ``guard_ms``, ``encode_ms``, ``metrics_ms``, ``intake_ms``, ``health_ms``;
* ``tick_ms``: all of them but the intake (what the service's tick latency measures).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gcs.core.controller as controller_mod  # noqa: E402
from gcs.core.kernels import SERVICE_MIN_VEHICLES  # noqa: E402
from gcs.core.kernels import select as select_kernels  # noqa: E402
from gcs.core.tracks import TrackStore  # noqa: E402
from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.service.fleet_links import px4_setpoint_fields  # noqa: E402
from gcs.service.link import LinkHealth  # noqa: E402
from gcs.service.recorder import Recorder  # noqa: E402
from gcs.service.tick import ControlTick  # noqa: E402
from protocol.codec import BatchEncoder  # noqa: E402
from protocol.messages import SetPositionTargetLocalNed  # noqa: E402

DT = 0.02
CLOCK = time.process_time
"""Stages are timed in this process's CPU time: another process's load preempts this one
(wall time grows with the load), CPU time only by what it shares (caches, memory)."""


class Timed:
    """A callable (here project_robust) with its CPU time by ``clock`` summed into
    ``spent``."""

    def __init__(self, fn, clock=CLOCK) -> None:
        self.fn = fn
        self.clock = clock
        self.spent = 0.0

    def __call__(self, *a, **kw):
        w0 = self.clock()
        try:
            return self.fn(*a, **kw)
        finally:
            self.spent += self.clock() - w0


def run(n: int, ticks: int, warm: int) -> dict:
    sc = synthetic(n, "ring", duration=3600.0, dt=DT)
    tracks = TrackStore(n)
    rec = Recorder(sc.limits, DT, n, 0.1)
    # the service's backend choice (numba from SERVICE_MIN_VEHICLES unless GCS_KERNELS says)
    kern = select_kernels(None, n, auto_min=SERVICE_MIN_VEHICLES)
    tick = ControlTick(sc, tracks, rec.events, kernels=kern)
    health = LinkHealth(n, 2.0, 1.0)
    enc = BatchEncoder(SetPositionTargetLocalNed)
    if kern.jit is not None:  # as the service's warm-up sets (FleetLinks.compile_setpoints)
        from protocol import encodejit

        encodejit.warm()
        enc.jit = encodejit
    rows = np.arange(n)
    sysids = np.arange(1, n + 1)
    state = sc.initial_state.astype(float).copy()
    t = 100.0
    # before takeover: samples of a fleet keeping course, every vehicle engaged
    for _ in range(60):
        state[:, :3] += state[:, 3:] * DT
        tracks.add_many(rows, np.full(n, t), state)
        health.arrived_many(rows, t)
        t += DT
    tick.engaged[:] = True
    tick.hold(t)
    tick.take_over(t, 0.0)
    tick.ctl.warm_kernels()  # what the service's warm-up loads besides a step (the back-off)
    rec.start_flight()
    timed = Timed(controller_mod.project_robust)
    controller_mod.project_robust = timed
    stages = {k: [] for k in ("robust", "step", "guard", "encode", "metrics", "intake", "health")}
    home_up = np.zeros(n)
    wall: list[float] = []
    cpu0 = time.process_time()
    try:
        for k in range(warm + ticks):
            # the previous step's samples: the model's own prediction (a self-consistent
            # plant; the fleet's work, not the service's: not timed)
            sample = tick.predict(t)
            p0 = time.perf_counter()
            w0 = CLOCK()
            tracks.add_many(rows, np.full(n, t), sample)
            rec.sample_many(rows, np.full(n, t), sample, tick.t0, np.full(n, t))
            health.arrived_many(rows, t)
            w1 = CLOCK()
            t += DT
            alive = health.update(t)
            w2 = CLOCK()
            timed.spent = 0.0
            refs = tick.step(t, alive)
            w3 = CLOCK()
            send = alive & np.isfinite(home_up)
            refs, ok = tick.guarded(t, refs, home_up, send)
            idx = np.nonzero(send & ok)[0]
            climb_rate, vertical = tick.wire(refs, idx, home_up)
            tick.form.climb_rates(refs[idx], tick.at[idx])
            w4 = CLOCK()
            batch = enc.encode(
                px4_setpoint_fields(t, sysids, refs, idx, home_up, vertical, climb_rate),
                system=255,
                component=190,
                seq=np.arange(idx.size) & 0xFF,
                n=idx.size,
                channels=idx,
            )
            batch.data.tobytes()
            w5 = CLOCK()
            if k % 2 == 0:  # the service's metrics stride at 50 Hz (every 0.05 s: 2-3 ticks)
                rec.metrics(tracks, tick.scenario, tick.ctl, tick.t0, tick.tau0, tick.t_first)
            w6 = CLOCK()
            if k >= warm:
                wall.append(time.perf_counter() - p0)
                stages["intake"].append(w1 - w0)
                stages["health"].append(w2 - w1)
                stages["robust"].append(timed.spent)
                stages["step"].append(w3 - w2 - timed.spent)
                stages["guard"].append(w4 - w3)
                stages["encode"].append(w5 - w4)
                stages["metrics"].append(w6 - w5)
    finally:
        controller_mod.project_robust = timed.fn
    cpu = time.process_time() - cpu0
    out: dict = {"n": n, "ticks": ticks}
    total = np.zeros(ticks)
    for name, xs in stages.items():
        a = np.array(xs) * 1e3
        out[f"{name}_ms"] = float(np.median(a))
        out[f"{name}_p99_ms"] = float(np.percentile(a, 99))
        if name != "intake":
            total += a
    out["tick_ms"] = float(np.median(total))
    out["tick_p99_ms"] = float(np.percentile(total, 99))
    out["tick_wo_robust_ms"] = float(np.median(total - np.array(stages["robust"]) * 1e3))
    out["cpu_ms_per_tick"] = 1e3 * cpu / (warm + ticks)
    out["wall_tick_p50_ms"] = float(1e3 * np.median(wall))  # intake included
    out["wall_tick_p99_ms"] = float(1e3 * np.percentile(wall, 99))
    out["robust_fallbacks"] = tick.ctl.robust_fallbacks if tick.ctl else 0
    out["kernels"] = kern.name
    out["load"] = os.getloadavg()
    return out


def main() -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 1000])
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--warm", type=int, default=10)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    cols = ("robust", "step", "guard", "encode", "metrics", "health", "intake")
    head = " ".join(f"{c:>8}" for c in (*cols, "tick", "p99", "wall"))
    print(f"{'N':>5} {head} {'load':>5}")
    out = []
    for n in args.sizes:
        r = run(n, args.ticks, args.warm)
        print(
            f"{n:>5} "
            + " ".join(f"{r[c + '_ms']:>8.3f}" for c in cols)
            + f" {r['tick_ms']:>8.3f} {r['tick_p99_ms']:>8.3f} {r['wall_tick_p50_ms']:>8.3f}"
            + f" {r['load'][0]:>5.1f}",
            flush=True,
        )
        out.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
