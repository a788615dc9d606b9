"""The formation service's receive path alone, per-frame against batched, in one process.

    .venv/bin/python benchmarks/bench_rx.py --sizes 250 1000 --steps 100 --json rx.json

No sockets and no fleet processes (so the figure does not depend on the fleet keeping
real time on a loaded machine): for N vehicles on ceil(N / 250) shared ports the script
encodes what a ``vehicle_sim`` vehicle sends per 50 Hz step (LOCAL_POSITION_NED and
GLOBAL_POSITION_INT every step, ATTITUDE at 20 Hz, HEARTBEAT and SYS_STATUS at 1 Hz, one
datagram per vehicle and step) and feeds the same datagrams, in batches of ``--batch``,
through

* **per_frame**: :meth:`gcs.service.fleet_links.SharedPort.dispatch` per datagram (the
  per-frame decoder, :meth:`gcs.service.link.VehicleLink.handle`, the gate per sample),
  each accepted sample into a :class:`gcs.core.tracks.TrackStore` and the link health;
* **batched**: :class:`gcs.service.rxbatch.BatchReceiver` per batch, the accepted samples
  into the same stores with ``add_many`` / ``arrived_many``.

The two runs alternate ``--repeats`` times; the best of each is reported as µs per
datagram and as the share of one core that N vehicles at 50 Hz cost
(``core_share_at_50hz``). Both runs must accept the same number of samples. Times are
this process's CPU time (``time.process_time``: another process's load does not inflate
it the way it does wall time).

``--pack BYTES``: each step's datagrams of a port packed into datagrams of at most BYTES
(what ``vehicle_sim --pack`` sends: each vehicle's datagram whole, several vehicles a
datagram); the figures are then also given per vehicle and step
(``us_per_vehicle_step``, the same as ``us_per_datagram`` unpacked), which compares the
two.

``compiled`` (where numba imports): the batched path with its byte loops compiled
(:mod:`gcs.service.rxjit`), as the service runs it from 64 vehicles on.

``--per-step K``: each step's datagrams arrive in K batches (the service drains its
inbox as datagrams come in, so a step's traffic from several fleet processes comes in
several batches; the batched path's cost per batch then shows).

``socket`` (also reported): the step before either, the same datagrams sent over loopback
to a :class:`protocol.udp.UdpEndpoint` (one per 250 vehicles, as the service's shared
ports) and taken from its :class:`protocol.udp.Inbox` in the service's batches
(``Inbox.get_nowait(2048, 512)``): the CPU time of the reads and the queue only (the
sending is timed apart and left out).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.core.tracks import TrackStore  # noqa: E402
from gcs.service.fleet_links import SharedPort  # noqa: E402
from gcs.service.link import LinkHealth, VehicleLink  # noqa: E402
from gcs.service.plausibility import GateBounds  # noqa: E402
from gcs.service.rxbatch import BatchReceiver, compiled_kernels  # noqa: E402
from gcs.service.rxtable import LinkTable  # noqa: E402
from protocol.codec import Encoder  # noqa: E402
from protocol.geo import LocalFrame  # noqa: E402
from protocol.messages import (  # noqa: E402
    Attitude,
    GlobalPositionInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    SysStatus,
)
from protocol.udp import Datagram  # noqa: E402

CHUNK = 250
ADDR = ("127.0.0.1", 40000)
BOUNDS = GateBounds(v_max=30.0, vz_max=5.0)


class _Endpoint:
    target = None

    def send(self, data) -> None:
        pass

    def send_to(self, data, addr) -> None:
        pass


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


class Fleet:
    """N links on shared ports, placed (home, clock offset 7 s), with their stores."""

    def __init__(self, n: int, clock: _Clock, jit=None) -> None:
        self.table = LinkTable([BOUNDS] * n)
        self.tracks = TrackStore(n)
        self.health = LinkHealth(n, lost_after=2.0)
        self.links = [
            VehicleLink(
                k,
                k % CHUNK + 1,
                _Endpoint(),
                Encoder(255, 190),
                LocalFrame(47.39, 8.54, 488.0),
                clock,
                self._one,
                table=self.table,
                row=k,
            )
            for k in range(n)
        ]
        chunks = [self.links[s : s + CHUNK] for s in range(0, n, CHUNK)]
        self.ports = [
            SharedPort(("udpin", "0.0.0.0", c), _Endpoint(), ls) for c, ls in enumerate(chunks)
        ]
        handlers = [p.dispatch for p in self.ports]
        self.rx = BatchReceiver(
            self.links,
            self.table,
            handlers,
            self.ports,
            [None] * len(self.ports),
            clock,
            self._many,
            jit,
        )
        self.clock = clock
        for lk in self.links:
            lk.timesync.add(99.0, 106.005, 99.01)
            lk.publish_placement()
            home = HomePosition(latitude=473900000 + lk.index, longitude=85400000)
            data = Encoder(lk.expected_sysid, 1).encode(home)
            self.ports[lk.index // CHUNK].dispatch(Datagram(lk.index // CHUNK, data, ADDR))

    def _one(self, i: int, t: float, s: np.ndarray) -> None:
        self.health.arrived(i, self.clock.now())
        self.tracks.add(i, t, s)

    def _many(self, rows, t, states, now) -> None:
        self.health.arrived_many(rows, now)
        self.tracks.add_many(rows, t, states)


def datagrams(n: int, steps: int) -> list[list[Datagram]]:
    """Per step, one datagram per vehicle, as vehicle_sim sends them (module docstring)."""
    enc = [Encoder(k % CHUNK + 1, 1) for k in range(n)]
    rng = np.random.default_rng(1)
    pos = rng.normal(0, 100, (n, 3))
    out = []
    for step in range(steps):
        ms = 107_000 + 20 * (step + 1)
        row = []
        for k in range(n):
            pos[k, 0] += 0.2
            x, y, z = (float(v) for v in pos[k])
            frames = [
                enc[k].encode(LocalPositionNed(ms, x, y, z, 10.0, 0.1, 0.0)),
                enc[k].encode(GlobalPositionInt(ms, 473900000, 85400000, 500000, 12000)),
            ]
            if step % 5 in (0, 2):
                frames.append(enc[k].encode(Attitude(ms, 0.01, 0.02, 1.5)))
            if (step + k) % 50 == 0:
                frames.append(enc[k].encode(Heartbeat(type=2, autopilot=12, base_mode=129)))
            if (step + k) % 50 == 25:
                frames.append(enc[k].encode(SysStatus()))
            row.append(Datagram(k // CHUNK, b"".join(frames), ADDR))
        out.append(row)
    return out


def packed(steps: list[list[Datagram]], limit: int) -> list[list[Datagram]]:
    """``steps`` with each step's datagrams of a port packed as vehicle_sim --pack packs
    them (:func:`vehicle_sim.server.pack_spans`)."""
    from vehicle_sim.server import pack_spans

    out = []
    for row in steps:
        new = []
        for src in sorted({dg.source for dg in row}):
            mine = [dg.data for dg in row if dg.source == src]
            data = b"".join(mine)
            off = np.r_[0, np.cumsum([len(d) for d in mine])]
            new += [Datagram(src, data[a:b], ADDR) for a, b in pack_spans(off, limit)]
        out.append(new)
    return out


def run(
    n: int,
    steps: list[list[Datagram]],
    batch: int,
    batched: bool,
    jit=None,
    per_step: int | None = None,
) -> tuple[float, int]:
    """CPU s per datagram of ``steps`` through one path, and the samples accepted.
    ``per_step``: each step's datagrams in that many batches (else batches of
    ``batch``); ``jit``: the batched path's compiled loops (:mod:`gcs.service.rxjit`)."""
    clock = _Clock()
    fleet = Fleet(n, clock, jit)
    if per_step:
        chunks = []
        for k, row in enumerate(steps):
            m = -(-len(row) // per_step)
            chunks += [(k, row[i : i + m]) for i in range(0, len(row), m)]
    else:
        flat = [dg for step in steps for dg in step]
        chunks = [(s // len(steps[0]), flat[s : s + batch]) for s in range(0, len(flat), batch)]
    t0 = time.process_time()
    for k, chunk in chunks:
        clock.t = 100.0 + 0.02 * (k + 1)
        if batched:
            fleet.rx.receive(chunk)
        else:
            for dg in chunk:
                fleet.ports[dg.source].dispatch(dg)
    took = time.process_time() - t0
    return took / sum(map(len, steps)), int(fleet.table.samples.sum())


def socket_run(n: int, steps: list[list[Datagram]]) -> tuple[float, int]:
    """CPU s per datagram of reading ``steps`` from loopback sockets into an inbox and
    draining it (module docstring, ``socket``), and how many datagrams came through."""
    import asyncio
    import socket

    from protocol.udp import Inbox, UdpEndpoint

    async def go() -> tuple[float, int]:
        inbox = Inbox(4096)
        ports = (n + CHUNK - 1) // CHUNK
        eps = [
            await UdpEndpoint.open(
                bind=("127.0.0.1", 0),
                inbox=inbox,
                source=c,
                buffer_bytes=8 << 20,
                read_budget=1024,
            )
            for c in range(ports)
        ]
        for c in range(ports):
            inbox.set_limit(c, 64 * CHUNK)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8 << 20)
        dest = [ep.local_address for ep in eps]
        spent = 0.0
        got = 0
        try:
            for row in steps:
                for dg in row:
                    tx.sendto(dg.data, dest[dg.source])
                t0 = time.process_time()
                for ep in eps:
                    ep._readable()
                while True:
                    b = inbox.get_nowait(2048, 512)
                    if not b:
                        break
                    got += len(b)
                spent += time.process_time() - t0
        finally:
            tx.close()
            for ep in eps:
                ep.close()
        return spent, got

    spent, got = asyncio.run(go())
    return spent / max(got, 1), got


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--pack", type=int, metavar="BYTES", help="pack each step (module doc)")
    ap.add_argument(
        "--per-step", type=int, metavar="K", help="each step's datagrams in K batches (doc)"
    )
    args = ap.parse_args()
    jit = compiled_kernels()
    logging.basicConfig(level=logging.ERROR)
    out = []
    print(
        f"{'N':>5} {'path':>9} {'us/datagram':>11} {'core share at 50 Hz':>19} {'samples':>8}"
        f" {'ms per step':>12}"
    )
    for n in args.sizes:
        steps = datagrams(n, args.steps)
        if args.pack:
            steps = packed(steps, args.pack)
        per_vs = sum(map(len, steps)) / (len(steps) * n)  # datagrams per vehicle-step
        # a batch of the same vehicle-steps as unpacked (the clock moves per batch)
        batch = max(1, round(args.batch * per_vs))
        names = ("per_frame", "batched") + (("compiled",) if jit is not None else ())
        best = dict.fromkeys(names, np.inf)
        got = {}
        for _ in range(args.repeats):
            for name in names:
                us, samples = run(
                    n,
                    steps,
                    batch,
                    name != "per_frame",
                    jit if name == "compiled" else None,
                    args.per_step,
                )
                best[name] = min(best[name], us)
                got[name] = samples
        if len(set(got.values())) != 1:
            raise SystemExit(f"the paths accepted different samples: {got}")
        r = {
            "n": n,
            "batch": batch,
            "per_step": args.per_step,
            "pack": args.pack,
            "samples": got["batched"],
            "load": os.getloadavg(),
        }
        for name, us in best.items():
            vs = us * per_vs  # per vehicle and step
            r[name] = {
                "us_per_datagram": 1e6 * us,
                "us_per_vehicle_step": 1e6 * vs,
                "core_share_at_50hz": vs * n * 50,
                "cpu_ms_per_step": 1e3 * vs * n,
            }
            print(
                f"{n:>5} {name:>9} {1e6 * us:>11.1f} {100 * vs * n * 50:>18.0f}% {got[name]:>8}"
                f" {1e3 * vs * n:>12.2f}"
            )
        sock = min(socket_run(n, steps)[0] for _ in range(args.repeats)) * per_vs
        r["socket"] = {"us_per_vehicle_step": 1e6 * sock, "core_share_at_50hz": sock * n * 50}
        print(f"{n:>5} {'socket':>9} {1e6 * sock / per_vs:>11.1f} {100 * sock * n * 50:>18.0f}%")
        r["speedup"] = best["per_frame"] / best["batched"]
        print(f"{n:>5} speed-up {r['speedup']:.1f}x (1-minute load {r['load'][0]:.1f})")
        out.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
