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

``--burst`` measures instead what a service's engage burst costs the process: after 20
steps of setpoints, every vehicle's SET_MESSAGE_INTERVAL (LOCAL_POSITION_NED), REQUEST_MESSAGE
(HOME_POSITION), PARAM_REQUEST_READ (COM_OF_LOSS_T) and DO_SET_MODE OFFBOARD, with each
link's HEARTBEAT and TIMESYNC and one step's setpoints, go through the receive task's
inbox and :meth:`vehicle_sim.server.SitlServer.handle_batch` in its batches (``rx_batch``
64, 8 a link in turn); printed are the CPU and wall ms of the whole burst, the
datagrams the fleet sent back, and how many vehicles are in OFFBOARD after it
(``--repeats`` fresh fleets each, the minimum and median).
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
from protocol.codec import BatchEncoder, Encoder  # noqa: E402
from protocol.enums import MavCmd  # noqa: E402
from protocol.messages import (  # noqa: E402
    CommandLong,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    ParamRequestRead,
    Timesync,
)
from protocol.px4 import Px4Mode  # noqa: E402
from protocol.udp import Datagram, Inbox, UdpEndpoint  # noqa: E402
from vehicle_sim.engine import FleetConfig, SitlEngine  # noqa: E402
from vehicle_sim.modes import Mode  # noqa: E402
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


def _engage_burst(m: int) -> list[bytes]:
    """One link's engage burst for system ids 1..m, as the service sends it (one frame a
    datagram, unused command params NaN)."""
    enc = Encoder(255, 190)
    nan = float("nan")

    def cmd(sysid: int, command: int, *p: float) -> bytes:
        q = (list(p) + [nan] * 7)[:7]
        params = {f"param{i + 1}": v for i, v in enumerate(q)}
        return enc.encode(
            CommandLong(target_system=sysid, target_component=1, command=int(command), **params)
        )

    out = [
        enc.encode(Heartbeat(type=6, autopilot=8, system_status=4)),
        enc.encode(Timesync(tc1=0, ts1=1)),
    ]
    for s in range(1, m + 1):
        out.append(cmd(s, MavCmd.SET_MESSAGE_INTERVAL, LocalPositionNed.msg_id, 2e4))
        out.append(cmd(s, MavCmd.REQUEST_MESSAGE, HomePosition.msg_id))
        out.append(
            enc.encode(
                ParamRequestRead(
                    target_system=s, target_component=1, param_id="COM_OF_LOSS_T", param_index=-1
                )
            )
        )
    off = Px4Mode.OFFBOARD
    out += [cmd(s, MavCmd.DO_SET_MODE, 129, off.main, off.sub) for s in range(1, m + 1)]
    return out


async def _burst(n: int, batched: bool, per_link: int = 250) -> dict[str, float]:
    """CPU and wall ms of one engage burst through a fresh fleet's receive path."""
    sc = synthetic(n, "ring", duration=60.0, dt=bs.DT)
    links = tuple(k // per_link for k in range(n)) if n > per_link else ()
    sysids = tuple(k % per_link + 1 for k in range(n))
    sc = replace(sc, vehicle_ids=tuple(range(1, n + 1)), vehicle_sysids=sysids)
    cfg = FleetConfig.from_scenario(sc, rates_hz={"LOCAL_POSITION_NED": 50.0}, links=links)
    spans = cfg.link_spans
    eng = SitlEngine(cfg, SimClock(cfg.dt))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    srv = SitlServer(
        eng, target=sink.getsockname(), shared=True, pack_bytes=1400, batched_rx=batched
    )
    eps = [await UdpEndpoint.open(bind=("127.0.0.1", 0), target=sink.getsockname()) for _ in spans]
    srv.endpoints = [eps[c] for c, (a, b) in enumerate(spans) for _ in range(a, b)]
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    gcs = ("127.0.0.1", 14550)

    def setpoints(s: int) -> list[Datagram]:
        return [
            Datagram(c, d, gcs)
            for c, (a, b) in enumerate(spans)
            for d in bs._setpoint_datagrams(enc, b - a, s * round(1e3 * bs.DT), PACK_BYTES)
        ]

    for s in range(20):  # the sender becomes every vehicle's peer
        await srv.handle_batch(setpoints(s))
        srv.send_step(eng.step())
    inbox = Inbox(10**6)
    for c, (a, b) in enumerate(spans):
        for d in _engage_burst(b - a):
            inbox.put(Datagram(c, d, gcs))
    for d in setpoints(20):
        inbox.put(d)
    sent0 = sum(ep.stats.tx_datagrams for ep in eps)
    c0, w0 = time.process_time(), time.perf_counter()
    while batch := inbox.get_nowait(max_items=srv.rx_batch, per_source=8):
        await srv.handle_batch(batch)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    sent = sum(ep.stats.tx_datagrams for ep in eps) - sent0
    offboard = int((eng.fleet.mode == Mode.OFFBOARD).sum())
    for ep in eps:
        ep.close()
    sink.close()
    return {"cpu_ms": 1e3 * cpu, "wall_ms": 1e3 * wall, "sent": sent, "offboard": offboard}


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
    ap.add_argument("--burst", action="store_true", help="measure the engage burst instead")
    ap.add_argument("--repeats", type=int, default=3, help="with --burst: fresh fleets each")
    args = ap.parse_args()
    if args.burst:
        print(
            f"{'receive path':>12} {'vehicles':>8} {'CPU ms min':>10} {'median':>7} "
            f"{'wall ms min':>11} {'replies':>7} {'in OFFBOARD':>11}"
        )
        for batched in (False,) if args.per_frame else (False, True):
            runs = [
                asyncio.run(_burst(args.vehicles, batched, args.per_link))
                for _ in range(args.repeats)
            ]
            cpu = [r["cpu_ms"] for r in runs]
            print(
                f"{'batched' if batched else 'per frame':>12} {args.vehicles:>8} "
                f"{min(cpu):>10.1f} {np.median(cpu):>7.1f} "
                f"{min(r['wall_ms'] for r in runs):>11.1f} {runs[-1]['sent']:>7.0f} "
                f"{min(r['offboard'] for r in runs):>11}",
                flush=True,
            )
        return 0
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
