"""Offline simulator and control-step speed (prints a table; not a timed test).

    .venv/bin/python benchmarks/bench_offline.py [--quick]

Rows: simulated seconds per wall second of a whole offline run (controller, plant,
history, metrics) for the paper mission and for ring / random sparse fleets with per-link
delays, and the time of one control step (delayed reads + consensus + projection +
inversion) at each size. Goals (issue 2): paper scenario >= 100x real time, n = 10 000
faster than real time, control step < 0.2 ms at n = 1000.
"""

from __future__ import annotations

import argparse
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


def control_step_us(sc, repeats: int) -> float:
    """Median wall time (µs) of reads + command at a steady mid-run state."""
    ctl = FormationController(sc)
    hist = History(sc.initial_state, sc.dt, ctl.delays.max_delay + 2 * sc.dt)
    state = np.array(sc.initial_state)
    times = []
    for k in range(repeats):
        t = k * sc.dt
        t0 = time.perf_counter()
        ages = ctl.row_ages(t)
        reads = hist.read(ages, ctl.edges.src)
        ctl.command(t, state, reads, t - ages, ctl.links(t))
        times.append(time.perf_counter() - t0)
        hist.push(state)
    return float(np.median(times) * 1e6)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer sizes, shorter runs")
    args = ap.parse_args()
    cases = [("paper-section4", None, 150.0)]
    sizes = [100, 1000] if args.quick else [100, 1000, 10000]
    for n in sizes:
        dur = 20.0 if n <= 1000 else 3.0
        cases += [(f"ring-{n}", ("ring", n), dur), (f"random-{n}", ("random", n), dur)]
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    print(
        f"{'scenario':>16} {'n':>6} {'rows':>7} {'sim s':>6} {'wall s':>7} "
        f"{'x real time':>11} {'step ms':>8} {'control step us':>16}"
    )
    for name, kind, dur in cases:
        if kind is None:
            sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
        else:
            sc = synthetic(kind[1], kind[0], duration=dur)
        r = simulate(sc, record_states=False)
        ctl = FormationController(sc)
        us = control_step_us(sc, 200 if sc.n <= 1000 else 30)
        wall = r.wall_time_s
        print(
            f"{name:>16} {sc.n:>6} {ctl.edges.rows:>7} {dur:>6.0f} {wall:>7.2f} "
            f"{dur / wall:>11.1f} {1e3 * wall / r.steps:>8.3f} {us:>16.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
