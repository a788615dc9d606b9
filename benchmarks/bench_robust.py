"""Cost of the timing-robust projection per control tick (prints a table; not a timed test).

    .venv/bin/python benchmarks/bench_robust.py [--sizes 6,50,200,1000] [--repeats N]
        [--duration S] [--save FILE.npz] [--check FILE.npz] [--tree DIR]

What a wall-clock service tick passes to :func:`gcs.core.robust.project_robust`
(``gcs.service.tick``): slack ``WALL_CLOCK_SLIP`` (20 steps: 41 timing starts, each held
21 steps), ``climb_rate`` True, and one extra start per uplink lag of ``OTHER_LAGS`` other
than the estimated one (5 of the 6 when the estimate is one of them), the previous
``WALL_CLOCK_SLIP`` references newest first.

The inputs are realistic: the paper mission (missions/paper-section4.yaml) flown offline
with the service's controller options for ``--duration`` seconds from its start (the
vehicles turn at up to the heading-rate limit and brake at 5 g to join the arrowhead),
every control step's (state, u, previous references) recorded. A lag-L extra start is
where the vehicle is if its setpoints act L steps late (the service replays the
references sent to t + L·Δt, and predicts the on-time state for its lag estimate, taken
as ``EST_LAG`` = 8, so the lag-L start is the recorded state L − 8 steps after the
step's). A fleet of n vehicles is
the 6 vehicles of ⌈n/6⌉ recorded steps spread over the window, side by side (the
projection is per vehicle; only the discretisation is per fleet).

Each size's calls share one ``work`` dict (the controller's work arrays, kept between
ticks) where ``project_robust`` takes it. Columns: µs per call (median and best wall time
over ``--repeats`` calls on each of
several fleets; the median of the thread's CPU time, which a loaded machine lengthens
much less; and its worst, the tick that pays for a back-off), and per call on average
the vehicles whose shrinking rounds failed (they go through the back-off bisection,
``_back_off``) and those left on the plain on-time projection (``fallback``). ``--save``
writes the outputs of every timed call; ``--check`` compares against such a file (bit
for bit; the same ``--sizes`` and ``--fleets``): an optimised projection must compute
what the saved one did. ``--tree DIR`` imports ``gcs`` from another source tree (e.g. a
checkout of the previous commit, to time the implementation this one replaced on the
same inputs).
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "paper-section4.yaml"
if "--tree" in sys.argv:  # before anything imports gcs
    ROOT = Path(sys.argv[sys.argv.index("--tree") + 1]).resolve()
sys.path.insert(0, str(ROOT))

import gcs.core.controller as controller_mod  # noqa: E402
from gcs.core import robust  # noqa: E402
from gcs.core.climbrate import WALL_CLOCK_SLIP  # noqa: E402
from gcs.core.model import discretise  # noqa: E402
from gcs.mission import load_mission  # noqa: E402
from gcs.offline import simulate  # noqa: E402
from gcs.service.tick import CONTROLLER_OPTIONS, OTHER_LAGS  # noqa: E402

FLEETS = 4
"""Different fleets (sets of recorded steps) timed at each size (``--fleets``)."""
EST_LAG = 8
"""The uplink lag (steps) the service estimated; the state it predicts is for that lag."""


def record(duration: float):
    """The paper mission flown with the service's options: per step (state, u, prev_refs)."""
    sc = replace(load_mission(str(MISSION)), duration=duration)
    calls = []
    real = controller_mod.project_robust

    def spy(state, u, prev_refs, *args, **kw):
        prev = None if prev_refs is None else np.array(prev_refs)
        calls.append((np.array(state), np.array(u), prev))
        return real(state, u, prev_refs, *args, **kw)

    controller_mod.project_robust = spy
    try:
        simulate(sc, **CONTROLLER_OPTIONS)
    finally:
        controller_mod.project_robust = real
    return sc, calls


def fleet(sc, calls, n: int, offset: int, fleets: int = FLEETS):
    """Arguments of one service-like project_robust call for n vehicles."""
    shifts = [L - EST_LAG for L in OTHER_LAGS if L != EST_LAG]
    # steps with a full reference history and every extra start recorded, spread out
    first = max(WALL_CLOCK_SLIP, -min(shifts))
    last = len(calls) - 1 - max(shifts)
    k_count = -(-n // 6)
    ks = np.linspace(first, last, k_count + fleets).astype(int)[offset : offset + k_count]
    state = np.concatenate([calls[k][0] for k in ks])[:n]
    u = np.concatenate([calls[k][1] for k in ks])[:n]
    prev = np.concatenate([calls[k][2] for k in ks], axis=1)[:, :n]
    extra = np.stack([np.concatenate([calls[k + d][0] for k in ks])[:n] for d in shifts])
    ap = sc.autopilot
    disc = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, sc.dt, n)
    args = (state, u, prev, sc.limits, disc, ap.tau_z, ap.tau_zdot, sc.dt)
    kw = {"slack": WALL_CLOCK_SLIP, "climb_rate": True, "extra_starts": extra}
    kw["hold_safe"] = bool(CONTROLLER_OPTIONS.get("hold_safe", False))  # as the service
    return args, kw


def count_paths(args, kw) -> tuple[int, int]:
    """(vehicles that took the back-off bisection, vehicles left on the fallback)."""
    seen = [0]
    real = robust._back_off

    def spy(sv, *rest):
        seen[0] += sv.shape[1]
        return real(sv, *rest)

    robust._back_off = spy
    try:
        out = robust.project_robust(*args, **kw)
    finally:
        robust._back_off = real
    return seen[0], int(np.count_nonzero(out[3]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="6,50,200,1000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--fleets", type=int, default=FLEETS)
    ap.add_argument("--save", type=Path)
    ap.add_argument("--check", type=Path)
    ap.add_argument("--tree", type=Path, help="import gcs from this source tree")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    t0 = time.perf_counter()
    sc, calls = record(a.duration)
    print(
        f"# recorded {len(calls)} steps of {MISSION.name} in {time.perf_counter() - t0:.1f} s; "
        f"slack {WALL_CLOCK_SLIP}, {len(OTHER_LAGS) - 1} extra starts, load "
        f"{os.getloadavg()[0]:.2f}; gcs from {Path(robust.__file__).parents[2].name}"
    )
    saved = {}
    expected = dict(np.load(a.check)) if a.check else None
    mismatches = checked = 0
    print(
        f"{'n':>6} {'median us':>11} {'best us':>10} {'cpu us':>10} {'worst cpu':>10} "
        f"{'back-off':>9} {'fallback':>9}"
    )
    for n in sizes:
        times, cpu, backoff, fallback = [], [], 0, 0
        work: dict = {}  # kept between calls, as the controller keeps it between ticks
        for f in range(a.fleets):
            args, kw = fleet(sc, calls, n, f, a.fleets)
            if "work" in inspect.signature(robust.project_robust).parameters:  # not in --tree
                kw["work"] = work
            bo, fb = count_paths(args, kw)
            backoff += bo
            fallback += fb
            for _ in range(a.repeats):
                t, c = time.perf_counter(), time.thread_time()
                out = robust.project_robust(*args, **kw)
                times.append(time.perf_counter() - t)
                cpu.append(time.thread_time() - c)
            for j, part in enumerate(out):
                key = f"n{n}_f{f}of{a.fleets}_{j}"
                saved[key] = np.asarray(part)
                if expected is None or key not in expected:
                    continue
                checked += 1
                if not np.array_equal(expected[key], saved[key], equal_nan=True):
                    mismatches += 1
                    print(f"  MISMATCH {key}", flush=True)
        us = np.array(times) * 1e6
        print(
            f"{n:>6} {np.median(us):>11.0f} {us.min():>10.0f} {np.median(cpu) * 1e6:>10.0f} "
            f"{max(cpu) * 1e6:>10.0f} {backoff / a.fleets:>9.1f} {fallback / a.fleets:>9.1f}",
            flush=True,
        )
    print(f"# load {os.getloadavg()[0]:.2f} at the end")
    if a.save:
        np.savez(a.save, **saved)
    if expected is not None:
        print(f"# check against {a.check.name}: {mismatches} of {checked} outputs differ")
        sys.exit(1 if mismatches or not checked else 0)


if __name__ == "__main__":
    main()
