"""CPU time of one SITL fleet process's 20 ms step at 50 Hz, in process and on the clock
of this process alone (``time.process_time``), so that a loaded machine slows it down
without changing what it measures.

    .venv/bin/python benchmarks/bench_fleet_step.py --vehicles 250 --steps 400

The fleet is the one ``bench_service.py`` flies (the synthetic ring, rows of 250 a
process, 50 Hz physics and LOCAL_POSITION_NED, the default streams). Each step: the
service's packed setpoints for every vehicle (as ``bench_service.py --fleet-only --feed``
sends them) go through :meth:`vehicle_sim.server.SitlServer.handle_batch`, the fleet
steps, and its telemetry is packed (``--pack 1400``) and sent to a loopback port nobody
reads (the kernel drops what overflows; the ``sendto`` calls are paid all the same).
Printed per part, the median and mean CPU ms per step, and the whole step, for the
batched receive path and the per-frame one (``--per-frame`` only the latter, e.g. on a
tree without the batched path). ``--vehicles`` above ``--per-link`` (250) runs the
fleet over several links in the one process (``vehicle_sim --per-link``: link c its own
endpoint and system ids 1..250, its setpoints arriving on it), the layout
``bench_service.py`` uses above 250; compare with ``--vehicles 250`` times the links,
one process per link. ``--kernels numpy`` encodes the telemetry stream by stream with
numpy, ``numba`` with :mod:`protocol.encodejit` (the same bytes). Not a timed test:
figures only.
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import socket
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_service as bs  # noqa: E402

from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.service.fleet_links import PACK_BYTES  # noqa: E402
from protocol.clock import SimClock  # noqa: E402
from protocol.codec import BatchEncoder  # noqa: E402
from protocol.udp import Datagram, UdpEndpoint  # noqa: E402
from vehicle_sim.engine import FleetConfig, SitlEngine  # noqa: E402
from vehicle_sim.server import SitlServer  # noqa: E402


async def _measure(
    n: int,
    steps: int,
    batched: bool,
    per_link: int = 250,
    kernels: str | None = None,
    senders: str = "one",
) -> dict[str, np.ndarray]:
    sc = synthetic(n, "ring", duration=60.0, dt=bs.DT)
    links = tuple(k // per_link for k in range(n)) if n > per_link else ()
    sysids = tuple(k % per_link + 1 for k in range(n))
    sc = replace(sc, vehicle_ids=tuple(range(1, n + 1)), vehicle_sysids=sysids)
    cfg = FleetConfig.from_scenario(sc, rates_hz={"LOCAL_POSITION_NED": 50.0}, links=links)
    spans = cfg.link_spans
    has_kernels = "kernels" in inspect.signature(SitlEngine).parameters
    eng = SitlEngine(cfg, SimClock(cfg.dt), **({"kernels": kernels} if has_kernels else {}))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    has_path = "batched_rx" in inspect.signature(SitlServer).parameters
    kw = {"batched_rx": batched} if has_path else {}
    srv = SitlServer(eng, target=sink.getsockname(), shared=True, pack_bytes=1400, **kw)  # type: ignore[arg-type]
    eps = [await UdpEndpoint.open(bind=("127.0.0.1", 0), target=sink.getsockname()) for _ in spans]
    srv.endpoints = [eps[c] for c, (a, b) in enumerate(spans) for _ in range(a, b)]
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    gcs = ("127.0.0.1", 14550)
    parts: dict[str, list[float]] = {"receive": [], "step": [], "send": [], "total": []}
    clock = time.process_time
    for s in range(steps + 20):
        batch = [
            Datagram(c, d, gcs if senders == "one" else (gcs[0], gcs[1] + c))
            for c, (a, b) in enumerate(spans)
            for d in bs._setpoint_datagrams(enc, b - a, s * round(1e3 * bs.DT), PACK_BYTES)
        ]
        t0 = clock()
        if hasattr(srv, "handle_batch"):
            await srv.handle_batch(batch)
        else:  # a tree without it: the receive task's per-frame loop
            for d in batch:
                for k, data in srv._route(d.source, d.data):
                    res = eng.receive_from(k, data, d.addr)
                    if res.messages:
                        srv.endpoints[k].add_peer(d.addr)
        t1 = clock()
        out = eng.step()
        t2 = clock()
        srv.send_step(out)
        t3 = clock()
        if s >= 20:  # the first steps make the sender a peer frame by frame
            parts["receive"].append(t1 - t0)
            parts["step"].append(t2 - t1)
            parts["send"].append(t3 - t2)
            parts["total"].append(t3 - t0)
    for ep in eps:
        ep.close()
    sink.close()
    return {k: 1e3 * np.array(v) for k, v in parts.items()}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, default=250, help="one process's fleet")
    ap.add_argument(
        "--per-link", type=int, default=250, help="vehicles per link (system ids 1..M each)"
    )
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--per-frame", action="store_true", help="only the per-frame receive path")
    ap.add_argument("--batched-only", action="store_true", help="only the batched receive path")
    ap.add_argument(
        "--senders",
        choices=("one", "per-link"),
        default="one",
        help="the setpoints of every link from one address, or each link's from its own "
        "(as the service sends them, one port per link)",
    )
    ap.add_argument(
        "--kernels",
        choices=("auto", "numpy", "numba"),
        help="the fleet's telemetry encode (SitlEngine kernels; default: GCS_KERNELS or auto)",
    )
    args = ap.parse_args()
    print(f"{'receive path':>12} {'part':>8} {'median ms':>9} {'mean ms':>8}")
    paths = (False,) if args.per_frame else (True,) if args.batched_only else (False, True)
    for batched in paths:
        res = asyncio.run(
            _measure(args.vehicles, args.steps, batched, args.per_link, args.kernels, args.senders)
        )
        for part, v in res.items():
            print(
                f"{'batched' if batched else 'per frame':>12} {part:>8} "
                f"{np.median(v):>9.3f} {v.mean():>8.3f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
