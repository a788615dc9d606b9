"""The receive path's CPU per stage, per 20 ms step, in process (session 17).

    .venv/bin/python benchmarks/bench_rx_stages.py --n 1000 --steps 300 --per-step 3
    .venv/bin/python benchmarks/bench_rx_stages.py --root OTHER_CHECKOUT  # before

``bench_service_rx.py``'s replay (a packed SITL fleet's traffic through
:meth:`FormationService._received`, no sockets), with a timer (this thread's CPU time)
around each stage of the batched receive path and of the service's intake: the
:class:`gcs.service.rxbatch.BatchReceiver` passes, ``_on_samples``, the pacer, the tracks,
the recorder and the link health (the replay's setup batch not counted). Printed per
stage (inclusive: a stage's time holds the stages it calls): µs a step, calls a step, µs
a call; the best of ``--repeats`` runs (by the whole receive path's time). ``--root``
imports the service from another checkout.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _wrap(acc, calls, cls, name: str) -> None:
    f = getattr(cls, name)
    label = f"{cls.__name__}.{name}"

    def timed(*a, **kw):
        c0 = time.thread_time_ns()
        try:
            return f(*a, **kw)
        finally:
            acc[label] += time.thread_time_ns() - c0
            calls[label] += 1

    setattr(cls, name, timed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--per-step", type=int, default=3, help="batches a step's datagrams come in")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--root", type=Path, default=HERE.parent)
    args = ap.parse_args()
    sys.path.insert(0, str(args.root.resolve()))
    sys.path.insert(1, str(HERE))
    sys.path.insert(1, str(HERE.parent / "tests"))
    import bench_service_rx as replay
    import test_fleet_rounds  # noqa: F401 - bench_service_rx's oracle, loaded before timing

    from gcs.core.tracks import TrackStore
    from gcs.service import link, pacing, recorder, rxbatch, service

    acc: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    for name in ("receive", "_view", "_classify", "_flush", "_positions", "_heartbeats"):
        _wrap(acc, calls, rxbatch.BatchReceiver, name)
    for name in ("_inert_homes", "_timesyncs"):
        _wrap(acc, calls, rxbatch.BatchReceiver, name)
    for name in ("_received", "_on_samples", "_ingest_many"):
        _wrap(acc, calls, service.FormationService, name)
    _wrap(acc, calls, pacing.TickPacer, "sample_many")
    for name in ("add_many", "add", "_settle"):
        if hasattr(TrackStore, name):
            _wrap(acc, calls, TrackStore, name)
    _wrap(acc, calls, service.FormationService, "_on_sample")
    _wrap(acc, calls, recorder.Arrivals, "arrived")
    _wrap(acc, calls, recorder.Recorder, "sample_many")
    _wrap(acc, calls, link.LinkHealth, "arrived_many")
    # the replay's first batch is its setup (every vehicle's home, per frame): not timed
    received = service.FormationService._received
    first = [True]

    def steps_only(svc, batch):
        received(svc, batch)
        if first[0]:
            first[0] = False
            acc.clear()
            calls.clear()

    service.FormationService._received = steps_only
    best = None
    for _ in range(args.repeats):
        first[0] = True
        asyncio.run(replay.run(args.n, args.steps, args.per_step, 1400))
        total = acc["FormationService._received"]
        if best is None or total < best[0]:
            best = (total, dict(acc), dict(calls))
    assert best is not None
    total, a, c = best
    steps = args.steps
    print(f"code from: {args.root.resolve().name}; n {args.n}, {args.per_step} batches a step")
    print("| stage | µs a step | calls a step | µs a call |")
    print("|---|---:|---:|---:|")
    for k in sorted(a, key=a.get, reverse=True):
        print(f"| {k} | {a[k] / steps / 1e3:.0f} | {c[k] / steps:.2f} | {a[k] / c[k] / 1e3:.1f} |")


if __name__ == "__main__":
    main()
