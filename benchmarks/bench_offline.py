"""Offline simulator and control-step speed (prints a table; not a timed test).

    .venv/bin/python benchmarks/bench_offline.py [--quick] [--json FILE] [--repeats N]
        [--kernels auto|numpy|numba] [--sizes 1000,10000] [--no-paper]

Rows: simulated seconds per wall second of a whole offline run (controller, plant,
history, metrics) for the paper mission and for ring / random sparse fleets with per-link
delays, and the time of one control step (delayed reads + consensus + projection +
inversion) at each size. Goals (issue 12): control step < 0.2 ms at n = 1000 and < 2 ms at
n = 10 000, paper scenario >= 100x real time, n = 10 000 >= 2x real time.

The control step is timed from the initial state, where vehicles are outside their
admissible sets, so every step takes the projection's full branch (the worst case: once
one vehicle is projected, the whole fleet goes through it). Each run is repeated
``--repeats`` times; the table and the JSON give the best run and the median, since on a
shared machine the load only ever adds time.

``--json FILE`` writes a list with one object per scenario: ``name``, ``n``, ``rows``,
``sim_s``, ``wall_s`` (best run), ``wall_s_median``, ``cpu_s`` (CPU time of the best-CPU
run), ``step_us`` (whole simulator step, best run), ``control_step_us`` (median over the
timed steps of the best repeat), ``control_step_min_us``, ``control_step_cpu_us`` (median
thread CPU time of a control step), the machine's ``load`` (1-minute load average at the
start) and ``kernels`` (the backend that ran, :mod:`gcs.core.kernels`). On a shared machine
the load lengthens wall times much more than CPU times. ``--kernels`` picks the backend
(default: the ``GCS_KERNELS`` environment variable, else numba when it imports and the fleet
is large enough); with numba the kernels are compiled (or loaded from numba's cache) before
anything is timed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.core.controller import FormationController  # noqa: E402
from gcs.core.history import History  # noqa: E402
from gcs.mission import load_mission  # noqa: E402
from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.offline import simulate  # noqa: E402


def control_step_times(sc, repeats: int, kernels=None) -> np.ndarray:
    """Wall and CPU times (µs), (2, repeats), of ``repeats`` control steps (reads +
    command), as the simulator makes them, from the initial state (every step takes the
    full projection). The CPU time is the thread's (``time.thread_time``): on a shared
    machine the load lengthens the wall time of a step, much less its CPU time."""
    kw = {} if kernels is None else {"kernels": kernels}  # none: an older tree, numpy only
    ctl = FormationController(sc, **kw)
    try:
        hist = History(sc.initial_state, sc.dt, ctl.delays.max_delay + 2 * sc.dt, **kw)
    except TypeError:  # the History after it stopped taking a backend
        hist = History(sc.initial_state, sc.dt, ctl.delays.max_delay + 2 * sc.dt)
    state = np.array(sc.initial_state)
    row_class, src = ctl.edges.delay_class, ctl.edges.src
    times = np.empty((2, repeats))
    for k in range(repeats):
        t = k * sc.dt
        c0 = time.thread_time()
        t0 = time.perf_counter()
        tau = ctl.delays.at(t)
        if hasattr(ctl, "command_from_history"):  # the simulator's own call
            ctl.command_from_history(t, state, hist, tau, ctl.links(t))
        else:  # older trees (to time them with this script)
            ages = tau.take(row_class)
            if hasattr(hist, "read_classes"):
                reads = hist.read_classes(tau, row_class, src)
            else:  # the History before read_classes
                reads = hist.read(ages, src)
            ctl.command(t, state, reads, t - ages, ctl.links(t))
        times[0, k] = time.perf_counter() - t0
        times[1, k] = time.thread_time() - c0
        hist.push(state)
    return times * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer sizes, shorter runs")
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    ap.add_argument("--repeats", type=int, default=3, help="whole runs per scenario")
    ap.add_argument("--kernels", choices=["auto", "numpy", "numba"], help="control-step backend")
    ap.add_argument("--sizes", help="comma-separated fleet sizes (default 100,1000,10000)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper scenario")
    args = ap.parse_args()
    kernels = None
    try:
        from gcs.core.kernels import select
    except ImportError:  # an older tree: numpy only
        kname = "numpy"
    else:
        kernels = select(args.kernels)
        kname = kernels.name
        warm = synthetic(20, "random", duration=0.1)  # compile or load the kernels untimed
        simulate(warm, record_states=False, kernels=kernels.name)
        control_step_times(warm, 2, kernels)
    cases = [] if args.no_paper else [("paper-section4", None, 150.0)]
    sizes = [100, 1000] if args.quick else [100, 1000, 10000]
    if args.sizes:
        sizes = [int(x) for x in args.sizes.split(",")]
    for n in sizes:
        dur = 20.0 if n <= 1000 else 3.0
        cases += [(f"ring-{n}", ("ring", n), dur), (f"random-{n}", ("random", n), dur)]
    load = os.getloadavg()[0]
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
        f"{os.cpu_count()} cpus, load {load:.1f}, kernels {kname}"
    )
    print(
        f"{'scenario':>16} {'n':>6} {'rows':>7} {'sim s':>6} {'wall s':>11} "
        f"{'x real time':>11} {'x cpu':>6} {'step us':>8} {'ctl step us':>15} {'cpu us':>7}"
    )
    print(f"{'':>51} {'best':>11} {'best':>6} {'best':>8} {'min / median':>15} {'median':>7}")
    rows = []
    for name, kind, dur in cases:
        if kind is None:
            sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
        else:
            sc = synthetic(kind[1], kind[0], duration=dur)
        walls = []
        cpus = []
        for _ in range(max(1, args.repeats)):
            c0 = time.process_time()
            r = simulate(sc, record_states=False, **({"kernels": kname} if kernels else {}))
            cpus.append(time.process_time() - c0)
            walls.append(r.wall_time_s)
        ctl = FormationController(sc)
        us, cpu = control_step_times(sc, 300 if sc.n <= 1000 else 40, kernels)
        wall = min(walls)
        row = {
            "name": name,
            "n": sc.n,
            "rows": ctl.edges.rows,
            "sim_s": dur,
            "wall_s": round(wall, 4),
            "wall_s_median": round(float(np.median(walls)), 4),
            "cpu_s": round(min(cpus), 4),
            "step_us": round(1e6 * wall / r.steps, 2),
            "control_step_us": round(float(np.median(us)), 2),
            "control_step_min_us": round(float(us.min()), 2),
            "control_step_cpu_us": round(float(np.median(cpu)), 2),
            "load": round(load, 2),
            "kernels": kname,
        }
        rows.append(row)
        print(
            f"{name:>16} {sc.n:>6} {row['rows']:>7} {dur:>6.0f} {wall:>11.2f} "
            f"{dur / wall:>11.1f} {dur / min(cpus):>6.1f} {row['step_us']:>8.1f} "
            f"{row['control_step_min_us']:>7.0f} / {row['control_step_us']:<7.0f} "
            f"{row['control_step_cpu_us']:>7.0f}",
            flush=True,
        )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
