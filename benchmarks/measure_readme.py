"""Re-measure every figure README.md quotes, and print them with the conditions they hold under.

    python3 benchmarks/measure_readme.py --fresh-clone    # what a new user meets (make measure)
    .venv/bin/python benchmarks/measure_readme.py         # this checkout, no install step

With ``--fresh-clone`` the committed HEAD of this repository is cloned into a temporary
directory and ``make demo`` is run there step by step on a fresh virtual environment:
``make demo-install`` (venv + pip install from PyPI), ``make demo-offline`` (``gcs compare`` of
the Section 4 mission) and ``make demo-network`` (``gcs demo``), each timed on the wall clock.
Without it, the two flights run in this checkout with the running interpreter and the install
step is not measured.

Printed (and with ``--json FILE`` written as JSON): the conditions (date, commit, nproc, load
average before, during and after, Python and numpy versions), the wall time of each step, the
offline comparison table (corrected vs paper mode) and the network demo's figures (errors,
convergence, limit exceedances with the worst relative one, mission seconds per wall second),
and the figures docs/paper.md quotes (the delay margin from ``gcs check``, the Fig. 4
reconfiguration mission flown offline).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MISSION = "missions/paper-section4.yaml"
RECONFIGURE = "missions/paper-reconfigure.yaml"
LIMITS = ("speed", "accel", "heading_rate", "climb_rate", "climb_accel")


def short_commit(cwd: Path, check: bool = True) -> str:
    """The short hash of HEAD in ``cwd``."""
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        cwd=cwd,
        capture_output=True,
        text=True,
        check=check,
    ).stdout.strip()


class LoadSampler:
    """Samples the 1-minute load average every ``period`` seconds in a daemon thread."""

    def __init__(self, period: float = 5.0) -> None:
        self.period = period
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.samples.append(os.getloadavg()[0])

    def __enter__(self) -> LoadSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def run_step(name: str, cmd: list[str], cwd: Path, log_dir: Path, env: dict) -> float:
    """Run one step, its output to ``log_dir/name.log``; return its wall time in seconds."""
    log = log_dir / f"{name}.log"
    print(f"  {name}: {' '.join(cmd)}  (log: {log})", flush=True)
    t0 = time.monotonic()
    with log.open("w") as fh:
        proc = subprocess.run(
            cmd, check=False, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT, env=env
        )
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-20:]
        raise SystemExit(f"{name} failed (exit {proc.returncode}):\n" + "\n".join(tail))
    print(f"  {name}: {wall:.1f} s", flush=True)
    return wall


def versions(python: str) -> dict:
    code = "import sys, numpy; print(sys.version.split()[0], numpy.__version__)"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True)
    py, np_version = out.stdout.split()
    return {"python": py, "numpy": np_version}


def mmss(seconds: float) -> str:
    return f"{int(seconds // 60)}:{seconds % 60:04.1f}"


def measure(args) -> dict:
    started = datetime.now(UTC)
    load_before = os.getloadavg()
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # the clone (or this checkout) must import its own code
    if args.no_pip_cache:
        env["PIP_NO_CACHE_DIR"] = "1"
    tmp = None
    if args.fresh_clone:
        tmp = Path(tempfile.mkdtemp(prefix="measure-readme-"))
        work = tmp / "clone"
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(work)], check=True)
        out = work / "out" / "demo"
        log_dir = tmp
    else:
        work = ROOT
        out = Path(args.out).resolve()
        log_dir = out
        env["PYTHONPATH"] = str(ROOT)
    log_dir.mkdir(parents=True, exist_ok=True)
    commit = short_commit(work)
    print(f"measuring in {work} (commit {commit})", flush=True)
    steps: dict[str, float | None] = {}
    with LoadSampler() as load:
        if args.fresh_clone:
            steps["install"] = run_step("install", ["make", "demo-install"], work, log_dir, env)
            steps["compare"] = run_step("compare", ["make", "demo-offline"], work, log_dir, env)
            steps["network"] = run_step("network", ["make", "demo-network"], work, log_dir, env)
            python = str(work / ".venv" / "bin" / "python")
        else:
            python = sys.executable
            steps["install"] = None
            gcs = [python, "-m", "gcs"]
            steps["compare"] = run_step(
                "compare",
                [*gcs, "compare", MISSION, "--out", str(out / "offline"), "--no-progress"],
                work,
                log_dir,
                env,
            )
            steps["network"] = run_step(
                "network",
                [
                    *gcs,
                    "demo",
                    "--mission",
                    MISSION,
                    "--out",
                    str(out / "network"),
                    "--no-progress",
                ],
                work,
                log_dir,
                env,
            )
    paper_md = paper_figures(python, work, out, env)
    offline = json.loads((out / "offline" / "comparison.json").read_text())
    details = {
        mode: json.loads((out / "offline" / mode / "details.json").read_text()) for mode in offline
    }
    network = json.loads((out / "network" / "summary.json").read_text())
    network_details = json.loads((out / "network" / "details.json").read_text())
    result = {
        "conditions": {
            "date_utc": started.strftime("%Y-%m-%d %H:%M"),
            "commit": commit,
            "fresh_clone": bool(args.fresh_clone),
            "pip_cache": not args.no_pip_cache,
            "nproc": os.cpu_count(),
            "machine": platform.machine(),
            "processor": _cpu_model(),
            "load_before": [round(x, 2) for x in load_before],
            "load_during_1min": _span(load.samples),
            "load_after": [round(x, 2) for x in os.getloadavg()],
            **versions(python),
        },
        "wall_time_s": {**steps, "total": sum(v for v in steps.values() if v is not None)},
        "offline": {m: _figures(s, details[m]) for m, s in offline.items()},
        "network": _figures(network, network_details),
        "paper_md": paper_md,
    }
    if tmp is not None and not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        print(f"kept {tmp}")
    return result


def paper_figures(python: str, work: Path, out: Path, env: dict) -> dict:
    """The figures docs/paper.md quotes: the delay margin (``gcs check``) and Fig. 4."""
    check = subprocess.run(
        [python, "-m", "gcs", "check", MISSION],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    margin = [ln.strip() for ln in check.splitlines() if "margin" in ln]
    run = out / "reconfigure"
    subprocess.run(
        [python, "-m", "gcs", "offline", RECONFIGURE, "--out", str(run), "--no-progress"],
        cwd=work,
        env=env,
        capture_output=True,
        check=True,
    )
    summary = json.loads((run / "summary.json").read_text())
    with (run / "timeseries.csv").open() as fh:
        rows = [(float(r["t_s"]), float(r["formation_error_m"])) for r in csv.DictReader(fh)]
    event = _event_time(work / RECONFIGURE)
    before = [e for t, e in rows if t < event - 1e-9][-1]
    return {
        "margin": margin,
        "reconfigure_at_s": event,
        "formation_error_before_event_m": before,
        "formation_error_end_m": summary["formation_error_m"],
        "convergence_time_s": summary["convergence_time_s"],
        "sim_time_s": summary["sim_time_s"],
    }


def _event_time(mission: Path) -> float:
    """The first ``at:`` of the mission's events (a plain scan: this script needs no YAML)."""
    in_events = False
    for line in mission.read_text().splitlines():
        if line.startswith("events:"):
            in_events = True
        elif in_events and line.strip().startswith("- at:"):
            return float(line.split(":", 1)[1].split("#")[0])
    raise SystemExit(f"{mission}: no events")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _span(samples: list[float]) -> list[float] | None:
    return [round(min(samples), 2), round(max(samples), 2)] if samples else None


def _figures(summary: dict, details: dict) -> dict:
    worst = details.get("worst_relative_exceedance", {})
    return {
        "formation_error_m": summary["formation_error_m"],
        "velocity_error_mps": summary["velocity_error_mps"],
        "altitude_error_m": summary["altitude_error_m"],
        "convergence_time_s": summary["convergence_time_s"],
        "violations": summary["violations"],
        "worst_relative_exceedance": {k: worst.get(k, 0.0) for k in LIMITS},
        "steps": summary["steps"],
        "vehicles": summary["vehicles"],
        "vehicle_steps": summary["steps"] * summary["vehicles"],
        "sim_time_s": summary["sim_time_s"],
        "wall_time_s": summary["wall_time_s"],
        "achieved_speed": summary["sim_time_s"] / max(summary["wall_time_s"], 1e-9),
    }


def format_tables(r: dict) -> str:
    c = r["conditions"]
    lines = [
        "conditions",
        f"  date (UTC)        {c['date_utc']}",
        f"  commit            {c['commit']}"
        + (" (fresh clone, fresh venv)" * c["fresh_clone"])
        + ("" if c["pip_cache"] else ", pip cache off"),
        f"  machine           {c['nproc']} cores, {c['processor']} ({c['machine']})",
        f"  python / numpy    {c['python']} / {c['numpy']}",
        f"  load average      before {c['load_before']}, 1-min during "
        f"{c['load_during_1min']}, after {c['load_after']}",
        "",
        "make demo wall time",
    ]
    for step, v in r["wall_time_s"].items():
        lines.append(f"  {step:<17} {'not measured' if v is None else mmss(v)}")
    lines += ["", "limits in the order " + ", ".join(LIMITS), "", "offline (gcs compare)"]
    modes = list(r["offline"])
    lines.append(_rows([r["offline"][m] for m in modes], modes))
    lines += ["", "network (gcs demo, corrected mode, the mission's delays on every link)"]
    lines.append(_rows([r["network"]], ["network"]))
    pm = r["paper_md"]
    lines += [
        "",
        "docs/paper.md",
        *(f"  {m}" for m in pm["margin"]),
        f"  {RECONFIGURE}: change at {pm['reconfigure_at_s']:g} s, formation error just before "
        f"it {pm['formation_error_before_event_m']:.3g} m, at {pm['sim_time_s']:g} s "
        f"{pm['formation_error_end_m']:.2g} m, converged (< 0.5 m) at "
        f"{_fmt(pm['convergence_time_s'], '.1f')} s",
    ]
    return "\n".join(lines)


def _fmt(v, spec: str) -> str:
    return "never" if v is None else format(v, spec)


def _rows(figs: list[dict], titles: list[str]) -> str:
    rows = [
        ("formation error (m)", lambda f: _fmt(f["formation_error_m"], ".2g")),
        ("velocity error (m/s)", lambda f: _fmt(f["velocity_error_mps"], ".2g")),
        ("altitude error (m)", lambda f: _fmt(f["altitude_error_m"], ".1g")),
        ("converged (< 0.5 m) at (s)", lambda f: _fmt(f["convergence_time_s"], ".1f")),
        (
            "exceedances > 1 %",
            lambda f: ", ".join(str(f["violations"][k]) for k in LIMITS),
        ),
        (
            "worst relative exceedance",
            lambda f: ", ".join(f"{f['worst_relative_exceedance'][k]:.2g}" for k in LIMITS),
        ),
        ("vehicle-steps", lambda f: str(f["vehicle_steps"])),
        ("mission s / wall s", lambda f: f"{f['sim_time_s']:g} / {f['wall_time_s']:.1f}"),
        ("mission s per wall s", lambda f: f"{f['achieved_speed']:.2f}"),
    ]
    width = max(len(label) for label, _ in rows) + 2
    colw = max(16, *(len(fn(f)) + 2 for f in figs for _, fn in rows))
    out = ["  " + " " * width + "".join(t.rjust(colw) for t in titles)]
    for label, fn in rows:
        out.append("  " + label.ljust(width) + "".join(fn(f).rjust(colw) for f in figs))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Re-measure the figures README.md quotes and print them with their conditions.",
        epilog="Example: python3 benchmarks/measure_readme.py --fresh-clone (about 5 minutes).",
    )
    p.add_argument(
        "--fresh-clone",
        action="store_true",
        help="clone HEAD into a temporary directory and time make demo there on a fresh venv",
    )
    p.add_argument(
        "--out",
        default="out/measure",
        help="output directory of the flights without --fresh-clone (default: out/measure)",
    )
    p.add_argument(
        "--no-pip-cache",
        action="store_true",
        help="install without pip's cache (PIP_NO_CACHE_DIR=1): every wheel from PyPI, as on a "
        "new machine",
    )
    p.add_argument("--keep", action="store_true", help="keep the temporary clone and its logs")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON to FILE")
    args = p.parse_args(argv)
    result = measure(args)
    print()
    print(format_tables(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
