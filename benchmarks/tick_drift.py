"""Fly a mission through the service's control tick against the model as the plant, and
save what it flew, to compare two versions of the code bit by bit or within rounding.

    .venv/bin/python benchmarks/tick_drift.py missions/paper-section4.yaml --out a.npz
    .venv/bin/python benchmarks/tick_drift.py ... --out b.npz  (another tree)
    .venv/bin/python benchmarks/tick_drift.py --compare a.npz b.npz

No sockets and no vehicle processes: every step the tick
(:class:`gcs.service.tick.ControlTick`, as the service builds it; ``--lockstep`` for its
lockstep form, altitude setpoints and the plain law, else the wall-clock one, climb-rate
setpoints and the timing-robust projection) computes the references from the tracks,
and the plant flies them one Eq. 5 step later (the tick's own one-step map, so the
replays' model is exact and the prediction sees no model error), sampled on the grid
into the tracks (``--downlink K``: each sample arrives K steps late, so every tick
replays K steps to the present and reads neighbours past their newest samples). Saved:
the final state, the per-step formation error (:func:`gcs.core.metrics.formation_error`)
and the references sent. Uses only what the
service's tick offers, so it runs on older trees too (``PYTHONPATH`` to pick one).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path and not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(ROOT))


def fly(path: str, duration: float | None, lockstep: bool, downlink: int = 0) -> dict:
    from gcs.core.metrics import formation_error
    from gcs.core.tracks import TrackStore
    from gcs.mission import load_mission
    from gcs.service.tick import ControlTick

    sc = load_mission(path)
    if duration is not None:
        sc = replace(sc, duration=duration)
    n, dt = sc.n, sc.dt
    tracks = TrackStore(n)
    kw = {"lockstep": True, "lockstep_lead": 0} if lockstep else {}
    tick = ControlTick(sc, tracks, [], **kw)
    phi1, gam1 = tick.predictor.step
    rows = np.arange(n)
    x = sc.initial_state.astype(float).copy()
    t = 100.0
    tracks.add_many(rows, np.full(n, t), x)
    tick.engaged[:] = True
    tick.hold(t)
    tick.take_over(t, 0.0)
    steps = round(sc.duration / dt)
    ef = np.empty(steps)
    sent = np.empty((steps, n, 3))
    alive = np.ones(n, dtype=bool)
    home = np.zeros(n)
    queue: list = []
    c0 = time.process_time()
    for k in range(steps):
        refs = tick.step(t, alive)
        refs, _ = tick.guarded(t, refs, home, alive)
        sent[k] = refs
        r = tick.sent.refs[-1]  # what the vehicles fly over t → t + Δt (replay form)
        x = (x @ phi1 + r @ gam1) if phi1.ndim == 2 else np.einsum("ni,nij->nj", x, phi1)
        t += dt
        queue.append((t, x))
        if len(queue) > downlink:  # the sample taken `downlink` steps ago arrives
            ts, xs = queue.pop(0)
            tracks.add_many(rows, np.full(n, ts), xs)
        tau = t - tick.t0 + tick.tau0
        off = sc.formations[sc.phase_at(tau).formation]
        ef[k] = formation_error(x[None, :, :3], off)[0]
    return {
        "final": x,
        "ef": ef,
        "sent": sent,
        "dt": dt,
        "cpu_s": time.process_time() - c0,
    }


def compare(a_path: str, b_path: str) -> None:
    a, b = np.load(a_path), np.load(b_path)
    fa, fb = a["final"], b["final"]
    rel = np.abs(fa - fb) / np.maximum(np.abs(fb), 1e-300)
    print(f"final state: max |a − b| {np.abs(fa - fb).max():.3g}, max relative {rel.max():.3g}")
    d = np.abs(a["ef"] - b["ef"])
    print(f"formation error series: max |a − b| {d.max():.3g} m ({a['ef'].size} steps)")
    ds = np.abs(a["sent"] - b["sent"])
    print(f"references sent: max |a − b| {ds.max():.3g}, equal in {np.mean(ds == 0):.4%}")
    for name, z in (("a", a), ("b", b)):
        ef, dt = z["ef"], float(z["dt"])
        conv = np.nonzero(ef >= 0.1)[0]
        tc = "never" if conv.size and conv[-1] + 1 >= ef.size else f"{(conv[-1] + 2) * dt:.2f} s"
        print(
            f"{name}: final e_f {ef[-1]:.12g} m, max {ef.max():.12g} m, "
            f"e_f < 0.1 m from {tc}, {float(z['cpu_s']):.1f} s CPU"
        )


def main() -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    ap = argparse.ArgumentParser()
    ap.add_argument("mission", nargs="?")
    ap.add_argument("--duration", type=float)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--downlink", type=int, default=0, metavar="STEPS")
    ap.add_argument("--out")
    ap.add_argument("--compare", nargs=2, metavar="NPZ")
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
        return 0
    if not args.mission or not args.out:
        ap.error("a mission and --out, or --compare A B")
    np.savez(args.out, **fly(args.mission, args.duration, args.lockstep, args.downlink))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
