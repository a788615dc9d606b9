"""CPU time of the formation service's parts that used to loop over the vehicles (issue
12), old against new, in process at N vehicles (no sockets):

    .venv/bin/python benchmarks/bench_service_loops.py --n 1000 --reps 200

* **send_refs engaging**: :meth:`FormationService._send_refs` of a tick while 85 % of
  the fleet is not yet engaged and has an engage task in flight (the engaging phase, or
  after a failsafe): the old check per vehicle against the fleet mask.
* **lockstep buffer**: one step of lockstep's jitter buffer (horizon 3): the fleet's
  samples in through ``TickPacer.sample_many`` in 4 arrival batches, and the release of
  the step 3 back into the tracks and the recorder (the service's ingest functions).
* **status()**: :meth:`FormationService.status` (served to the live view and MQTT)
  with every vehicle linked and heard.

The old implementations are the references of ``tests/test_service_loops.py`` (kept
verbatim there, where old and new are shown to give the same results). CPU time
(``time.process_time``) per call, median of ``--reps`` calls, with the load average
printed: on a shared machine wall time means little.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_service_loops import (  # noqa: E402
    OldPacer,
    ScriptedFleet,
    _linked_service,
    _scenario,
    old_engage,
    old_send_refs,
    old_vehicles,
)

from gcs.core.tracks import TrackStore  # noqa: E402
from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.service.pacing import TickPacer  # noqa: E402
from gcs.service.recorder import Recorder  # noqa: E402
from gcs.service.service import FormationService, ServiceOptions  # noqa: E402
from protocol.clock import SimClock  # noqa: E402

DT = 0.02


def cpu_median(fn, reps: int) -> float:
    """Median CPU seconds of one call of ``fn``."""
    out = []
    for _ in range(reps):
        c0 = time.process_time()
        fn()
        out.append(time.process_time() - c0)
    return float(np.median(out))


def send_refs(n: int, reps: int, old: bool) -> float:
    """_send_refs while engaging: 15 % engaged, the rest with an engage task pending."""

    async def main() -> float:
        sc = _scenario(n, 0)
        svc = FormationService(sc, ServiceOptions(), SimClock(sc.dt))
        fleet = ScriptedFleet(n, 0)
        fleet.home[:] = 0.0
        forever = asyncio.get_running_loop().create_future()

        async def pending(i: int) -> bool:
            await forever
            return True

        fleet.engage = pending
        svc.fleet = fleet
        if old:
            svc._send_refs = types.MethodType(old_send_refs, svc)
            svc._engage = types.MethodType(old_engage, svc)
        state = np.asarray(sc.initial_state, dtype=float)
        svc.tracks.add_many(np.arange(n), np.zeros(n), state)
        svc.tick.engaged[: int(0.15 * n)] = True
        alive = np.ones(n, dtype=bool)
        refs = svc.tick.hold(0.0)
        async with asyncio.TaskGroup() as tg:
            svc._tg = tg
            svc._send_refs(0.0, refs, alive)  # the engage tasks start
            await asyncio.sleep(0)
            took = cpu_median(lambda: svc._send_refs(0.0, refs, alive), reps)
            forever.cancel()
        return took

    return asyncio.run(main())


def send_refs_part(n: int, reps: int, old: bool) -> float:
    """The engage part alone: the send is the same code old and new (the difference of
    two timings of a whole _send_refs is lost in the noise of a shared machine)."""

    async def main() -> float:
        engaged = np.zeros(n, dtype=bool)
        engaged[: int(0.15 * n)] = True
        idx = np.arange(n)
        send = np.ones(n, dtype=bool)
        busy = ~engaged
        forever = asyncio.get_running_loop().create_future()

        async def pending():
            await forever

        tasks = {i: asyncio.ensure_future(pending()) for i in np.flatnonzero(busy).tolist()}
        await asyncio.sleep(0)

        def old_part():
            for i in idx[~engaged[idx]].tolist():
                if not (i in tasks and not tasks[i].done()):
                    raise AssertionError("all busy")

        def new_part():
            due = send & ~engaged & ~busy
            if due.any():
                raise AssertionError("all busy")

        took = cpu_median(old_part if old else new_part, reps)
        forever.cancel()
        await asyncio.sleep(0)
        return took

    return asyncio.run(main())


def lockstep_buffer(n: int, reps: int, old: bool) -> float:
    """One step of lockstep's jitter buffer at horizon 3 (see the module docstring)."""
    sc = synthetic(n, seed=0)
    tracks = TrackStore(n)
    rec = Recorder(sc.limits, DT, n, 0.1)

    def one(i, t, state):
        tracks.add(i, t, state)
        rec.sample(i, t, state, 0.0, t)

    def many(rows, t, states):
        tracks.add_many(rows, t, states)
        rec.sample_many(rows, t, states, 0.0, t)

    cls = OldPacer if old else TickPacer
    p = cls(
        SimClock(DT),
        tracks,
        DT,
        one,
        lambda t, late: None,
        lockstep=True,
        lead=1,
        horizon=3,
        ingest_many=many,
    )
    rng = np.random.default_rng(0)
    state = np.asarray(sc.initial_state, dtype=float).copy()
    k = [0]

    def step():
        t = k[0] * DT
        order = rng.permutation(n)
        for part in np.array_split(order, 4):
            p.sample_many(part, np.full(part.size, t), state[part])
        p.release(t - 3 * DT)
        state[:, :3] += state[:, 3:] * DT
        k[0] += 1

    for _ in range(5):
        step()
    return cpu_median(step, reps)


def status(n: int, reps: int, old: bool) -> float:
    svc = _linked_service(n, 0)
    svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
    return cpu_median((lambda: old_vehicles(svc)) if old else svc.status, reps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000])
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args()
    rows = [
        ("send_refs engaging (whole)", send_refs),
        ("send_refs engage check alone", send_refs_part),
        ("lockstep buffer, one step", lockstep_buffer),
        ("status() (old: vehicles+edges only)", status),
    ]
    print(f"load average before: {os.getloadavg()}")
    print("| part | N | old CPU ms | new CPU ms | old / new |")
    print("|---|---:|---:|---:|---:|")
    for n in args.n:
        for name, fn in rows:
            a = fn(n, args.reps, True) * 1e3
            b = fn(n, args.reps, False) * 1e3
            print(f"| {name} | {n} | {a:.3f} | {b:.3f} | {a / b if b else float('inf'):.1f} |")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
