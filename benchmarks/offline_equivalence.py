"""Bit-for-bit equivalence of the offline simulator between two trees (issue 12).

    PYTHONPATH=OLD_TREE .venv/bin/python benchmarks/offline_equivalence.py capture old.pkl
    PYTHONPATH=NEW_TREE .venv/bin/python benchmarks/offline_equivalence.py capture new.pkl
    .venv/bin/python benchmarks/offline_equivalence.py compare old.pkl new.pkl

``capture`` flies ten runs (the paper missions in corrected, basic, wire and plant-mismatch
form, random and ring fleets up to 10 000 vehicles with both kernel backends) and pickles
every output of ``simulate`` but the wall time; ``compare`` checks them with ``tobytes()``
equality (so 0.0 and −0.0 differ) and exits 1 on any difference. Run from the repository
root (missions/ is read from the working directory).
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np


def dump(r) -> dict:
    fields = (
        "times", "formation_error", "velocity_error", "altitude_error", "record_times",
        "record_states", "final_state", "projection_active_xy", "projection_active_z",
        "head_fallback", "max_ref_speed", "backward_refs",
    )  # fmt: skip
    d = {k: getattr(r, k) for k in fields}
    v = r.violations
    d["viol"] = (dict(v.counts), dict(v.worst), v.total_accel_over)
    d["extra"] = dict(r.extra)
    s = r.summary()
    s.pop("wall_time_s", None)
    d["summary"] = s
    return d


def capture(path: Path) -> None:
    from gcs.core.scenario import Autopilot
    from gcs.core.wire import MavlinkWire
    from gcs.mission import load_mission
    from gcs.mission.synthetic import synthetic
    from gcs.offline import simulate

    root = Path.cwd()
    paper = load_mission(root / "missions" / "paper-section4.yaml")
    ap = paper.autopilot
    mismatch = Autopilot(
        tau_v=np.linspace(0.8, 1.2, 6) * ap.tau_v, tau_z=ap.tau_z * 1.1, tau_zdot=ap.tau_zdot
    )
    rnd = synthetic(500, "random", duration=4.0)
    ring = synthetic(300, "ring", duration=3.0)
    big = synthetic(10000, "random", duration=0.3)
    cases = {
        "paper": lambda: simulate(paper),
        "paper-reconf": lambda: simulate(
            load_mission(root / "missions" / "paper-reconfigure.yaml")
        ),
        "paper-basic": lambda: simulate(paper, mode="basic", block=37),
        "paper-mismatch": lambda: simulate(paper, plant_autopilot=mismatch),
        "paper-wire": lambda: simulate(paper, wire=MavlinkWire(paper.initial_state[:, :3] + 7.3)),
        "random500-numpy": lambda: simulate(rnd, kernels="numpy"),
        "random500-numba": lambda: simulate(rnd, kernels="numba"),
        "ring300-numba": lambda: simulate(ring, kernels="numba", block=64),
        "random10k-numba": lambda: simulate(big, kernels="numba", record_every=0.05),
        "random10k-numpy": lambda: simulate(big, kernels="numpy", record_states=False),
    }
    out = {}
    for name, run in cases.items():
        out[name] = dump(run())
        print(name, "captured", flush=True)
    path.write_bytes(pickle.dumps(out))


def _diff(x, y, path: str, bad: list[str]) -> None:
    if isinstance(x, dict):
        if set(x) != set(y):
            bad.append(f"{path}: keys {sorted(set(x) ^ set(y))}")
            return
        for k in x:
            _diff(x[k], y[k], f"{path}/{k}", bad)
    elif isinstance(x, (list, tuple)):
        if len(x) != len(y):
            bad.append(f"{path}: lengths {len(x)} and {len(y)}")
            return
        for i, (p, q) in enumerate(zip(x, y, strict=True)):
            _diff(p, q, f"{path}[{i}]", bad)
    elif isinstance(x, (np.ndarray, float)) or isinstance(y, (np.ndarray, float)):
        a, b = np.asarray(x), np.asarray(y)
        if a.shape != b.shape or a.dtype != b.dtype or a.tobytes() != b.tobytes():
            bad.append(f"{path}: values differ")
    elif x != y:
        bad.append(f"{path}: {x!r} != {y!r}")


def compare(a: Path, b: Path) -> int:
    old, new = pickle.loads(a.read_bytes()), pickle.loads(b.read_bytes())
    bad: list[str] = []
    _diff(old, new, "", bad)
    print("\n".join(bad) if bad else f"identical: {len(old)} runs")
    return 1 if bad else 0


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "capture":
        capture(Path(sys.argv[2]))
        return 0
    if len(sys.argv) == 4 and sys.argv[1] == "compare":
        return compare(Path(sys.argv[2]), Path(sys.argv[3]))
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
