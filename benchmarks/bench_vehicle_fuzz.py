"""Soak the simulated vehicles with hostile datagrams: 10^6 by default (about 10 min).

Two engines (a multicopter and a fixed-wing fleet, ``--vehicles`` each, airborne, the
default work budget on unless ``--no-budget``) take turns receiving the seeded hostile
traffic of ``tests/vehicle_fuzzing.py`` through their bytes-in entry point
(``SitlEngine.receive_from``, four peers), one physics step every ``--per-step``
datagrams; every ``--check-every`` steps the invariants are checked (finite state
inside the vehicles' limits, parameters in range, limit pairs ordered). An exception
escaping the engine or a broken invariant is counted as a crash and the soak goes on.
Prints a table: datagrams by kind, the engines' refusals by kind, crashes, invariant
failures, rate and maximum RSS. This is not a timed test.

    .venv/bin/python benchmarks/bench_vehicle_fuzz.py                 # 10^6 datagrams
    .venv/bin/python benchmarks/bench_vehicle_fuzz.py --datagrams 100000 --seed 2
"""

from __future__ import annotations

import argparse
import logging
import resource
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
from vehicle_fuzzing import KINDS, Envelope, HostileTraffic, check_invariants  # noqa: E402

from vehicle_sim.engine import FleetConfig, SitlEngine  # noqa: E402
from vehicle_sim.profiles import FIXED_WING, MULTICOPTER  # noqa: E402


def _fleets(n: int, budget: bool) -> list[SitlEngine]:
    kw: dict[str, object] = {} if budget else {"rx_budget": None}
    mc = np.array([[5.0 * k, 0, 10, 1, 0, 0] for k in range(n)])
    fw = np.array([[60.0 * k, 0, 100, 20, 0, 0] for k in range(n)])
    return [
        SitlEngine(FleetConfig(count=n, profile=MULTICOPTER, initial_state=mc, **kw)),  # type: ignore[arg-type]
        SitlEngine(FleetConfig(count=n, profile=FIXED_WING, initial_state=fw, **kw)),  # type: ignore[arg-type]
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datagrams", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--vehicles", type=int, default=2, help="vehicles per engine")
    ap.add_argument("--per-step", type=int, default=5, help="datagrams per physics step")
    ap.add_argument("--check-every", type=int, default=10, help="steps between checks")
    ap.add_argument("--no-budget", action="store_true", help="switch the work budget off")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)  # refusals are counted, not logged here

    engines = _fleets(args.vehicles, not args.no_budget)
    envs = [Envelope.of(e) for e in engines]
    names = tuple(s.name for s in engines[0].params.specs)
    traffic = [
        HostileTraffic(seed=args.seed * 2 + j, sysids=tuple(map(int, e.sysids)), param_names=names)
        for j, e in enumerate(engines)
    ]
    kinds: Counter[str] = Counter()
    crashes = broken = 0
    replies = reply_bytes = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    steps = 0
    for i in range(args.datagrams):
        j = i % 2
        eng = engines[j]
        d = traffic[j].next()
        kinds[d.kind] += 1
        try:
            out = eng.receive_from(i // 2 % eng.n, d.data, d.peer).replies
            replies += len(out)
            reply_bytes += sum(len(r) for r in out)
        except Exception:
            crashes += 1
            if crashes <= 5:
                traceback.print_exc()
        if i % (2 * args.per_step) == 2 * args.per_step - 1:
            steps += 1
            for e, env in zip(engines, envs, strict=True):
                try:
                    e.step()
                    if steps % args.check_every == 0:
                        check_invariants(e, env)
                except AssertionError:
                    broken += 1
                    if broken <= 5:
                        traceback.print_exc()
                except Exception:
                    crashes += 1
                    if crashes <= 5:
                        traceback.print_exc()
        if i and i % 100_000 == 0:
            print(f"  {i:>9,} datagrams, {time.perf_counter() - t0:6.0f} s", file=sys.stderr)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    for e, env in zip(engines, envs, strict=True):
        try:
            check_invariants(e, env)
        except AssertionError:
            broken += 1
            traceback.print_exc()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    refused: Counter[str] = Counter()
    for e in engines:
        refused.update(e.rx_stats())

    print(
        f"\nvehicle_sim fuzz soak: seed {args.seed}, {args.vehicles} vehicles x 2 engines "
        f"(multicopter, fixed-wing), budget {'off' if args.no_budget else 'on'}, "
        f"{args.per_step} datagrams per step"
    )
    print("\n| datagrams by kind | count |\n|---|---:|")
    for k in KINDS:
        print(f"| {k} | {kinds[k]:,} |")
    print(f"| **total** | **{sum(kinds.values()):,}** |")
    print("\n| refused / dropped (engines' counters) | count |\n|---|---:|")
    for k, v in refused.items():
        if v:
            print(f"| {k} | {v:,} |")
    print("\n| figure | value |\n|---|---:|")
    print(f"| crashes (exceptions escaping the engine) | {crashes} |")
    print(f"| invariant failures | {broken} |")
    print(f"| sim time per engine | {engines[0].now():,.1f} s |")
    print(f"| replies | {replies:,} datagrams, {reply_bytes / 1e6:,.1f} MB |")
    print(f"| rate | {sum(kinds.values()) / wall:,.0f} datagrams/s ({wall:,.0f} s wall) |")
    print(f"| CPU | {cpu:,.0f} s ({sum(kinds.values()) / cpu:,.0f} datagrams per CPU second) |")
    print(f"| max RSS | {rss_mb:,.0f} MB |")
    return 1 if crashes or broken else 0


if __name__ == "__main__":
    raise SystemExit(main())
