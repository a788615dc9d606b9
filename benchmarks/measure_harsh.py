"""Re-measure the README's harsh-network table: the paper mission through the link emulator
with its delays multiplied and packets lost, in lockstep (the demo's default).

    .venv/bin/python benchmarks/measure_harsh.py                       # the README's five runs
    .venv/bin/python benchmarks/measure_harsh.py --runs 10x0.2 3x0.1   # some of them
    .venv/bin/python benchmarks/measure_harsh.py --no-lockstep --speed 1  # on the wall clock

Each run is ``python -m gcs demo --delay-scale C --loss P`` in a temporary directory; the
table gives the formation error at the end, the convergence time (< 0.5 m), the limit
exceedances over 1 % per limit with the worst relative one, the wall time and the load
average during the run, after the conditions (date, commit, nproc, Python). The offline
convergence with the same delays (``gcs offline --delay-scale C``) is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_readme import LoadSampler, short_commit

ROOT = Path(__file__).resolve().parents[1]
MISSION = "missions/paper-section4.yaml"
LIMITS = ("speed", "accel", "heading_rate", "climb_rate", "climb_accel")
README_RUNS = ("1x0", "10x0", "3x0.1", "1x0.2", "10x0.2")


def parse_run(text: str) -> tuple[float, float]:
    scale, _, loss = text.partition("x")
    try:
        return float(scale), float(loss or 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SCALExLOSS, e.g. 10x0.2") from None


def fly(scale: float, loss: float, out: Path, args: argparse.Namespace, port: int) -> dict:
    cmd = [sys.executable, "-m", "gcs", "demo", "--mission", MISSION, "--out", str(out)]
    cmd += ["--delay-scale", str(scale), "--loss", str(loss), "--no-progress"]
    cmd += ["--vehicle-port", str(port), "--gcs-port", str(port + 100)]
    if args.no_lockstep:
        cmd.append("--no-lockstep")
    if args.speed is not None:
        cmd += ["--speed", str(args.speed)]
    if args.duration is not None:
        cmd += ["--duration", str(args.duration)]
    t0 = time.perf_counter()
    with LoadSampler() as load:
        proc = subprocess.run(
            cmd, cwd=ROOT, capture_output=True, text=True, timeout=3600, check=False
        )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    details = json.loads((out / "details.json").read_text())
    return {"summary": summary, "details": details, "wall_s": wall, "load": load.samples}


def offline_convergence(scale: float, out: Path) -> float | None:
    cmd = [sys.executable, "-m", "gcs", "offline", MISSION, "--out", str(out)]
    cmd += ["--delay-scale", str(scale), "--no-progress"]
    subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True, timeout=600)
    return json.loads((out / "summary.json").read_text())["convergence_time_s"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", type=parse_run, metavar="SCALExLOSS")
    ap.add_argument("--no-lockstep", action="store_true", help="fly on the wall clock")
    ap.add_argument("--speed", type=float, help="the demo's --speed (default: its own)")
    ap.add_argument("--duration", type=float, help="mission seconds (default: all 150 s)")
    ap.add_argument("--base-port", type=int, default=28540, help="first UDP port used")
    ap.add_argument("--json", type=Path, help="also write the runs as JSON")
    args = ap.parse_args(argv)
    runs = args.runs or [parse_run(r) for r in README_RUNS]
    commit = short_commit(ROOT, check=False)
    print(
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, commit {commit}, nproc {os.cpu_count()}, "
        f"Python {platform.python_version()}, load before {os.getloadavg()[0]:.1f}, "
        f"{'wall clock' if args.no_lockstep else 'lockstep'}"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        offline: dict[float, float | None] = {}
        for k, (scale, loss) in enumerate(runs):
            if scale not in offline:
                offline[scale] = offline_convergence(scale, Path(tmp) / f"off{k}")
            r = fly(scale, loss, Path(tmp) / f"run{k}", args, args.base_port + 200 * k)
            r.update(scale=scale, loss=loss, offline_convergence_s=offline[scale])
            rows.append(r)
            s, d = r["summary"], r["details"]
            viol = s.get("violations", {})
            worst = d.get("worst_relative_exceedance", {})
            exc = ", ".join(
                f"{lim} {viol.get(lim, 0)} (worst {100 * worst.get(lim, 0):.1f} %)"
                for lim in LIMITS
                if viol.get(lim, 0)
            )
            conv = s["convergence_time_s"]
            load = r["load"] or [os.getloadavg()[0]]
            print(
                f"{scale:g}x delays, {100 * loss:g} % loss: "
                f"formation {s['formation_error_m']:.2g} m, "
                f"converged {'never' if conv is None else f'{conv:.1f} s'} "
                f"(offline {offline[scale]} s), exceedances > 1 %: {exc or '0'}, "
                f"wall {r['wall_s']:.0f} s, speed {s.get('achieved_speed') or 0:.2f}x, "
                f"load {min(load):.1f}-{max(load):.1f}",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
