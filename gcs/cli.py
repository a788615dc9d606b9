"""Command line of the formation toolkit: ``python -m gcs <command>``.

Thin: parse arguments, configure logging, call into the packages.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from gcs.errors import FormationError

log = logging.getLogger("gcs")

SUMMARY_ROWS = (
    ("formation error (m)", "formation_error_m", "{:.3g}"),
    ("velocity error (m/s)", "velocity_error_mps", "{:.3g}"),
    ("altitude error (m)", "altitude_error_m", "{:.3g}"),
    ("converged (< 0.5 m) at (s)", "convergence_time_s", "{:.2f}"),
    ("speed violations", "violations.speed", "{}"),
    ("accel violations", "violations.accel", "{}"),
    ("heading-rate violations", "violations.heading_rate", "{}"),
    ("climb-rate violations", "violations.climb_rate", "{}"),
    ("climb-accel violations", "violations.climb_accel", "{}"),
    ("steps", "steps", "{}"),
    ("wall time (s)", "wall_time_s", "{:.2f}"),
    ("x real time", None, "{:.0f}"),
)


def _get(summary: dict, key: str | None):
    if key is None:
        return summary["sim_time_s"] / max(summary["wall_time_s"], 1e-12)
    cur = summary
    for part in key.split("."):
        cur = cur[part]
    return cur


def format_summaries(summaries: list[dict], titles: list[str]) -> str:
    """A table with one column per run (the terminal summary)."""
    width = max(len(r[0]) for r in SUMMARY_ROWS) + 2
    colw = max(14, *(len(t) + 2 for t in titles))
    lines = [" " * width + "".join(t.rjust(colw) for t in titles)]
    for label, key, fmt in SUMMARY_ROWS:
        cells = []
        for s in summaries:
            v = _get(s, key)
            cells.append(("never" if v is None else fmt.format(v)).rjust(colw))
        lines.append(label.ljust(width) + "".join(cells))
    return "\n".join(lines)


def _add_override_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--delay-scale", type=float, help="multiply every delay by C")
    p.add_argument(
        "--uniform-delay",
        type=float,
        metavar="T",
        help="every delay (self included) constant T seconds",
    )
    p.add_argument("--no-switch", action="store_true", help="fly the union graph, no switching")
    p.add_argument("--duration", type=float, help="override the mission duration (s)")


def _load(args):
    from gcs.mission import load_mission
    from gcs.scenario import with_overrides

    sc = load_mission(args.mission)
    return with_overrides(
        sc,
        delay_scale=args.delay_scale,
        uniform_delay=args.uniform_delay,
        no_switch=args.no_switch,
        duration=args.duration,
    )


def cmd_check(args) -> int:
    from gcs.analysis import check_scenario, format_report
    from gcs.mission import load_mission

    sc = load_mission(args.mission)
    rep = check_scenario(sc)
    print(format_report(sc, rep))
    return 0


def cmd_offline(args) -> int:
    from gcs.offline.run import run_and_write

    sc = _load(args)
    out = Path(args.out)
    result, paths = run_and_write(
        sc, out, args.mode, args.projection, progress=not args.no_progress, plots=not args.no_plots
    )
    s = result.summary()
    print(format_summaries([s], [f"{s['mode']}/{s['projection']}"]))
    print(
        f"report: {paths['summary']}"
        + (f", plots: {paths['figure3']}" if "figure3" in paths else "")
    )
    return 0


def cmd_compare(args) -> int:
    """Fly the same mission in several modes and print them side by side."""
    from gcs.offline.run import compare_plot, run_and_write

    sc = _load(args)
    out = Path(args.out)
    results = []
    for mode in args.modes:
        r, _ = run_and_write(
            sc, out / mode, mode, None, progress=not args.no_progress, plots=not args.no_plots
        )
        results.append(r)
    summaries = [r.summary() for r in results]
    print(f"{sc.name}: {sc.n} vehicles, {sc.duration:g} s simulated, Δt = {sc.dt:g} s")
    print(format_summaries(summaries, [f"{s['mode']}/{s['projection']}" for s in summaries]))
    (out / "comparison.json").write_text(
        json.dumps({s["mode"]: s for s in summaries}, indent=2) + "\n"
    )
    plot = compare_plot(results, out) if not args.no_plots else None
    print(f"reports: {out}/<mode>/summary.json" + (f"; side-by-side plot: {plot}" if plot else ""))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gcs", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check", help="validate a mission and analyse its graphs and delays")
    c.add_argument("mission")
    c.set_defaults(func=cmd_check)

    o = sub.add_parser("offline", help="simulate a mission offline and write a report")
    o.add_argument("mission")
    o.add_argument("--out", required=True, help="output directory")
    o.add_argument("--mode", choices=("corrected", "paper", "basic"))
    o.add_argument("--projection", choices=("tangential", "paper", "off"))
    o.add_argument("--no-progress", action="store_true")
    o.add_argument("--no-plots", action="store_true")
    _add_override_args(o)
    o.set_defaults(func=cmd_offline)

    m = sub.add_parser("compare", help="simulate a mission offline in several modes, side by side")
    m.add_argument("mission")
    m.add_argument("--out", required=True)
    m.add_argument(
        "--modes",
        nargs="+",
        default=["corrected", "paper"],
        choices=("corrected", "paper", "basic"),
    )
    m.add_argument("--no-progress", action="store_true")
    m.add_argument("--no-plots", action="store_true")
    _add_override_args(m)
    m.set_defaults(func=cmd_compare)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except FormationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
