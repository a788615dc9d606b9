"""The robust projection's tail at n vehicles, tick by tick, on fixed inputs (issue 12).

    .venv/bin/python benchmarks/bench_switch.py --capture ticks.pkl [--n 1000] [--ticks 200]
    .venv/bin/python benchmarks/bench_switch.py --replay ticks.pkl [--repeats 3] [--tree DIR]
    .venv/bin/python benchmarks/bench_switch.py --replay ticks.pkl --kernel-ticks 14-19 40 100

``--capture`` flies :mod:`benchmarks.bench_tick`'s loop (the synthetic ring fleet, the
service's options, ``--warm`` ticks first) and pickles every measured tick's
:func:`gcs.core.robust.project_robust` call, inputs and outputs (about 1 MB a tick at
n = 1000). ``--replay`` calls each again, in ``--repeats`` passes over the ticks in order
after an untimed one (a shared ``work`` dict, as the controller keeps it), and prints, in
CPU ms of each tick's best pass: the projection's p50 / p99 / max, the
hold-safe search kernels' (``jit.held_search_pruned``, or ``jit.held_search`` in a tree
without it, and ``jit.held_search_top`` where the tree has it, timed around their calls),
the numpy
around that search (``_held_search_jit`` less the kernel), and the worst ticks with their
candidate counts (points the kernel evaluated, and how many of them were feasible) and,
with ``held_search_pruned``, the starts its per-start passes tested (0 for a tree without
it). It
also counts the ticks whose outputs differ from the captured ones in any bit: a faster
projection must give 0. ``--tree DIR`` imports ``gcs`` from another source tree (e.g. a
checkout of the previous commit), so that two implementations replay the same inputs.

``--kernel-ticks`` (after the replay) times the search kernel alone on the calls it made
in the untimed pass on those ticks (indices into the capture; ``A-B`` a range): each
tick's calls in order from copies of their inputs, the group test's discs computed
afresh, as in the service, ``--repeats`` times; it prints each tick's median and best CPU
ms and its start tests. Run it with ``--tree`` for each tree in turn to compare kernels on
the same calls without the rest of the projection's noise.
"""

from __future__ import annotations

import argparse
import copy
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLOCK = time.process_time


def _same(a, b) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


def capture(path: str, n: int, ticks: int, warm: int) -> None:
    sys.path.append(str(ROOT))  # for bench_tick; gcs from the tree main() put first
    import gcs.core.controller as controller_mod
    from benchmarks import bench_tick

    calls: list = []
    real = controller_mod.project_robust

    def spy(*a, **kw):
        keep = {k: v for k, v in kw.items() if k not in ("kernels", "work")}
        args = (copy.deepcopy(a), copy.deepcopy(keep))
        out = real(*a, **kw)
        calls.append((*args, copy.deepcopy(out)))
        return out

    controller_mod.project_robust = spy
    try:
        bench_tick.run(n, ticks, warm)
    finally:
        controller_mod.project_robust = real
    with open(path, "wb") as f:
        pickle.dump({"n": n, "calls": calls[-ticks:]}, f)
    print(f"captured {len(calls[-ticks:])} ticks at n = {n} into {path}")


def replay(path: str, repeats: int, kernel_ticks: set[int] = frozenset()) -> None:
    from gcs.core import robust
    from gcs.core.kernels import SERVICE_MIN_VEHICLES, select
    from gcs.core.kernels import jit as jit_mod

    with open(path, "rb") as f:
        data = pickle.load(f)
    n, calls = data["n"], data["calls"]
    kern = select(None, n, auto_min=SERVICE_MIN_VEHICLES)
    acc = {"kernel": 0.0, "search": 0.0, "cand": 0, "feas": 0, "tests": 0}
    name = "held_search_pruned" if hasattr(jit_mod, "held_search_pruned") else "held_search"
    pruned = name == "held_search_pruned"
    real_jit = robust._held_search_jit
    # the search kernels of the tree: held_search_top (since session 18) runs the rounds
    names = [name] + (["held_search_top"] if hasattr(jit_mod, "held_search_top") else [])
    reals = {k: getattr(jit_mod, k) for k in names}

    def search(kind, *a):
        before = int(a[25][1]) if len(a) > 25 else 0  # the pruned search's start tests
        t0 = CLOCK()
        reals[kind](*a)
        acc["kernel"] += CLOCK() - t0
        acc["tests"] += int(a[25][1]) - before if len(a) > 25 else 0
        rows, begin, stop, status = a[18], a[19], a[21], a[22]
        st = status[rows]
        if kind == "held_search_top":  # up to the first feasible point, which ends a row
            acc["cand"] += int((stop[rows] - begin[rows] + (st != 1)).sum())
            acc["feas"] += int((st == 0).sum())
        else:  # up to the first point that is not feasible
            acc["cand"] += int((stop[rows] - begin[rows] + (st != 0)).sum())
            acc["feas"] += int((stop[rows] - begin[rows]).sum())

    def around(*a, **kw):
        t0 = CLOCK()
        try:
            return real_jit(*a, **kw)
        finally:
            acc["search"] += CLOCK() - t0

    kept: dict[int, list] = {}  # the kernel's inputs on kernel_ticks, from the untimed pass
    tick = [-1]

    def keeping(kind):
        def search_keep(*a):
            if tick[0] in kernel_ticks:
                kept.setdefault(tick[0], []).append((kind, [_copy(x) for x in a[:23]]))
            search(kind, *a)

        return search_keep

    for k in names:
        setattr(jit_mod, k, keeping(k))
    robust._held_search_jit = around
    work: dict = {}
    # an untimed pass first: every kernel loaded (the first back-off bisection of a
    # process loads its compiled code, ~5 ms), and every output checked
    differ = 0
    for i, (a, kw, out) in enumerate(calls):
        tick[0] = i
        got = robust.project_robust(*a, **kw, kernels=kern, work=work)
        differ += not _same(got, out)
    tick[0] = -1
    rows = [None] * len(calls)
    for _ in range(repeats):  # passes over the ticks in order, as the service runs them
        for i, (a, kw, _) in enumerate(calls):
            acc.update(kernel=0.0, search=0.0, cand=0, feas=0, tests=0)
            t0 = CLOCK()
            robust.project_robust(*a, **kw, kernels=kern, work=work)
            t = CLOCK() - t0
            if rows[i] is None or t < rows[i][0]:
                rows[i] = (
                    t,
                    acc["kernel"],
                    acc["search"] - acc["kernel"],
                    acc["cand"],
                    acc["feas"],
                    acc["tests"],
                )
    x = np.array(rows)
    ms = x[:, :3] * 1e3
    print(f"gcs from {Path(robust.__file__).resolve().parents[2]}")
    print(f"n = {n}, {len(calls)} ticks, best of {repeats}; CPU ms; load {os.getloadavg()[0]:.1f}")
    print(f"{'':>22} {'p50':>7} {'p99':>7} {'max':>7}")
    for j, name in enumerate(("robust projection", "search kernel", "numpy around it")):
        col = ms[:, j]
        print(f"{name:>22} {np.median(col):7.2f} {np.percentile(col, 99):7.2f} {col.max():7.2f}")
    print(f"ticks whose outputs differ from the captured ones: {differ}")
    head = ("worst tick", "robust", "kernel", "numpy", "points", "feasible", "tests")
    print(" ".join(f"{h:>10}" for h in head))
    for i in np.argsort(-ms[:, 0])[:6]:
        vals = (f"{ms[i, 0]:.2f}", f"{ms[i, 1]:.2f}", f"{ms[i, 2]:.2f}", *map(int, x[i, 3:6]))
        print(f"{i:>10} " + " ".join(f"{v:>10}" for v in vals))
    if kept:
        _time_kernel(reals, pruned, kept, repeats)


def _copy(x):
    return x.copy() if isinstance(x, np.ndarray) else x


def _time_kernel(kernels: dict, pruned: bool, kept: dict, repeats: int) -> None:
    """The search kernels alone on each kept tick's calls (in order, from copies of their
    inputs; the pruned kernels' discs and counts fresh for the tick), ``repeats`` times."""
    print(f"the search kernel alone, {repeats} runs a tick (CPU ms):")
    print(f"{'tick':>6} {'median':>8} {'best':>8} {'calls':>6} {'tests':>8}")
    for i in sorted(kept):
        times, tests = [], 0
        for _ in range(repeats):
            n = kept[i][0][1][0].shape[0]
            state = (np.full(n, -1, np.int64), np.empty(n), np.zeros(2, np.int64))
            t = 0.0
            for kind, a in kept[i]:
                b = [_copy(x) for x in a]
                t0 = CLOCK()
                kernels[kind](*b, *state) if pruned else kernels[kind](*b)
                t += CLOCK() - t0
            times.append(t * 1e3)
            tests = int(state[2][1])
        print(f"{i:>6} {np.median(times):8.2f} {min(times):8.2f} {len(kept[i]):>6} {tests:>8}")


def _ticks(spec: list[str]) -> set[int]:
    out: set[int] = set()
    for part in spec:
        lo, _, hi = part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def main() -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser()
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--capture", metavar="FILE", help="fly bench_tick's loop, pickle its calls")
    mode.add_argument("--replay", metavar="FILE", help="replay a capture, time each tick")
    ap.add_argument("--n", type=int, default=1000, help="vehicles (--capture)")
    ap.add_argument("--ticks", type=int, default=200, help="measured ticks (--capture)")
    ap.add_argument("--warm", type=int, default=10, help="ticks before them (--capture)")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes (--replay)")
    ap.add_argument("--tree", metavar="DIR", help="import gcs from this source tree")
    ap.add_argument(
        "--kernel-ticks", nargs="*", default=[], metavar="T", help="then time the kernel alone"
    )
    args = ap.parse_args()
    sys.path.insert(0, str(Path(args.tree).resolve()) if args.tree else str(ROOT))
    if args.capture:
        capture(args.capture, args.n, args.ticks, args.warm)
    else:
        replay(args.replay, args.repeats, _ticks(args.kernel_ticks))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
