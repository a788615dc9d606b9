"""Time of a mission's stability check (prints a table; not a timed test).

    .venv/bin/python benchmarks/bench_check.py [--sizes 12,24,48,100] [--kinds ring,random]
        [--no-full] [--no-paper] [--repeats N] [--dt S]

Rows: the paper mission (missions/paper-section4.yaml) and synthetic ring / random fleets
(gcs.mission.synthetic, written out with to_mission_yaml and loaded like a file). Columns:
``load`` = load_mission_text (schema, compile, safety checks: the verdict-only stability
check), ``verdict`` = check_scenario(critical_scale=False) alone, ``full`` =
check_scenario() (what ``gcs check`` prints, with the switching margin's bisection), the
largest switching-cycle state D evaluated (2·n·slots at the search cap; above
gcs.core.analysis.MAX_STATE the switching view is skipped) and the verdict. ``--dt`` sets
the synthetic fleets' step: the history has ceil(delay/dt) + 1 slots, so dt 0.02 halves D.
Each time is the best of ``--repeats`` runs (on a shared machine the load only adds time).
The environment (OPENBLAS_NUM_THREADS) is whatever the caller set; the table prints it
with the 1-minute load average.
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.core.analysis import MAX_STATE, SWITCH_SCALE_CAP, _state_size, check_scenario  # noqa: E402
from gcs.mission.compile import load_mission_text  # noqa: E402
from gcs.mission.synthetic import synthetic, to_mission_yaml  # noqa: E402

VERDICT_ONLY = "critical_scale" in inspect.signature(check_scenario).parameters
"""False on a tree before check_scenario(critical_scale=...) (to time older trees)."""


def best(fn, repeats: int) -> tuple[float, object]:
    out, t_best = None, float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        t_best = min(t_best, time.perf_counter() - t0)
    return t_best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="12,24,48,100")
    ap.add_argument("--kinds", default="ring,random")
    ap.add_argument("--no-full", action="store_true", help="skip the full check_scenario()")
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--dt", type=float, default=0.01, help="the synthetic fleets' step (s)")
    args = ap.parse_args(argv)

    cases: list[tuple[str, str, str]] = []
    if not args.no_paper:
        path = ROOT / "missions" / "paper-section4.yaml"
        cases.append(("paper-section4", path.read_text(), str(path)))
    for n in (int(x) for x in args.sizes.split(",") if x):
        for kind in args.kinds.split(","):
            cases.append(
                (f"{kind}-{n}", to_mission_yaml(synthetic(n, kind, dt=args.dt)), f"<{kind}-{n}>")
            )

    print(
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '(unset)')}, "
        f"load average {os.getloadavg()[0]:.1f}, cpus {os.cpu_count()}, best of {args.repeats}"
    )
    print(f"{'mission':<16}{'n':>5}{'D':>7}{'load s':>9}{'verdict s':>11}{'full s':>9}  verdict")
    for name, text, source in cases:
        t_load, sc = best(lambda t=text, s=source: load_mission_text(t, s), args.repeats)
        verdict, full = "-", "-"
        rep = None
        if VERDICT_ONLY:
            t_verdict, rep = best(
                lambda s=sc: check_scenario(s, critical_scale=False), args.repeats
            )
            verdict = f"{t_verdict:.3f}"
        if not args.no_full or rep is None:
            t_full, rep_full = best(lambda s=sc: check_scenario(s), args.repeats)
            assert rep is None or rep_full.verdict == rep.verdict, (name, rep_full.verdict)
            rep = rep_full
            full = f"{t_full:.3f}"
        size = _state_size(sc, SWITCH_SCALE_CAP)
        note = "" if size <= MAX_STATE else " (switching not analysed)"
        print(
            f"{name:<16}{sc.n:>5}{size:>7}{t_load:>9.3f}{verdict:>11}{full:>9}  "
            f"{rep.verdict}{note}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
