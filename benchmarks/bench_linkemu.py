"""Throughput of the link emulator: packets per second it forwards on one core, delay on.

The emulator runs as a daemon (``python -m protocol.linkemu``, its own process and core);
this process offers a constant packet rate on the vehicle side of every link, drains the
ground-station side, and reads the emulator's CPU time from /proc. For each offered rate
it prints what came out, the one-way delay added on top of the configured one, and the
emulator's CPU use; ``pkt/CPU-s`` (delivered packets per CPU second of the emulator) is
the rate one core sustains.

    .venv/bin/python benchmarks/bench_linkemu.py [--links 6] [--delay-ms 20] [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAMP = struct.Struct("!d")
PAYLOAD = 64  # bytes, a typical MAVLink 2 frame


def consecutive_ports(n: int) -> list[socket.socket]:
    """``n`` bound loopback UDP sockets on consecutive ports (the fake ground station)."""
    for _ in range(100):
        first = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        first.bind(("127.0.0.1", 0))
        socks = [first]
        try:
            for i in range(1, n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", first.getsockname()[1] + i))
        except OSError:
            for s in socks:
                s.close()
            continue
        for s in socks:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.setblocking(False)
        return socks
    raise RuntimeError("no free consecutive ports")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_emulator(links: int, gcs_port: int, delay_ms: float, jitter_ms: float):
    cmd = [
        sys.executable,
        "-m",
        "protocol.linkemu",
        "--links",
        str(links),
        "--vehicle-port",
        "0",
        "--gcs-port",
        str(gcs_port),
        "--delay-ms",
        str(delay_ms),
        "--jitter-ms",
        str(jitter_ms),
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )
    ports: list[int] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        if "vehicles send to" in line:
            ports = [int(p) for p in re.findall(r"127\.0\.0\.1:(\d+)", line.split(";")[0])]
            if ".." in line.split(";")[0]:
                ports = list(range(ports[0], ports[0] + links))
        if "linkemu ready" in line:
            break
    if len(ports) != links:
        proc.kill()
        raise RuntimeError(f"could not read the emulator's ports: {ports}")
    return proc, [("127.0.0.1", p) for p in ports]


def measure(rate: float, seconds: float, links: int, delay_ms: float, jitter_ms: float) -> dict:
    gcs = consecutive_ports(links)
    proc, targets = start_emulator(links, gcs[0].getsockname()[1], delay_ms, jitter_ms)
    vehicles = []
    for _ in range(links):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.setblocking(False)
        vehicles.append(s)
    pad = b"\0" * (PAYLOAD - STAMP.size)
    delays: list[float] = []
    received = sent = send_errors = 0

    def drain() -> None:
        nonlocal received
        now = time.monotonic()
        for s in gcs:
            while True:
                try:
                    data = s.recv(2048)
                except BlockingIOError:
                    break
                received += 1
                if received % 16 == 0:
                    delays.append(now - STAMP.unpack_from(data)[0])

    time.sleep(0.2)
    cpu0, t0, own0 = cpu_seconds(proc.pid), time.monotonic(), time.process_time()
    end = t0 + seconds
    while (now := time.monotonic()) < end:
        due = int((now - t0) * rate)
        while sent < due:
            k = sent % links
            try:
                vehicles[k].sendto(STAMP.pack(time.monotonic()) + pad, targets[k])
            except BlockingIOError:
                send_errors += 1
            sent += 1
        drain()
        if time.monotonic() < t0 + (sent + 1) / rate:
            time.sleep(0.0002)  # leave the cores to the emulator when ahead of schedule
    settle = time.monotonic() + 0.3 + 2 * delay_ms / 1e3
    while time.monotonic() < settle:
        drain()
        time.sleep(0.0005)
    cpu = cpu_seconds(proc.pid) - cpu0
    wall = time.monotonic() - t0
    own = time.process_time() - own0
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=10)
    for s in gcs + vehicles:
        s.close()
    drops = 0
    for line in out.splitlines()[1:]:
        cells = line.split()
        if cells and cells[0].isdigit():
            drops += int(cells[4]) + int(cells[5]) + int(cells[6]) + int(cells[7])
    delays.sort()
    extra = [1e3 * d - delay_ms for d in delays]

    def q(x: float) -> float:
        return extra[min(len(extra) - 1, int(x * len(extra)))] if extra else float("nan")

    return {
        "offered": rate,
        "delivered": received / seconds,
        "lost_pct": 100.0 * (sent - received) / max(sent, 1),
        "emu_drops": drops,
        "send_errors": send_errors,
        "p50_ms": q(0.5),
        "p99_ms": q(0.99),
        "cpu_pct": 100.0 * cpu / wall,
        "gen_cpu_pct": 100.0 * own / wall,
        "per_cpu_s": received / cpu if cpu > 0 else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--links", type=int, default=6)
    p.add_argument("--delay-ms", type=float, default=20.0)
    p.add_argument("--jitter-ms", type=float, default=2.0)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument(
        "--rates", type=float, nargs="+", default=[1_000, 5_000, 10_000, 20_000, 40_000, 80_000]
    )
    args = p.parse_args(argv)
    print(
        f"link emulator: {args.links} links, downlink+uplink delay {args.delay_ms:g} ms + "
        f"U[0, {args.jitter_ms:g}] ms jitter, {PAYLOAD}-byte datagrams, {args.seconds:g} s per rate"
    )
    head = (
        f"{'offered/s':>10} {'delivered/s':>12} {'lost %':>7} {'emu drops':>9} "
        f"{'+p50 ms':>8} {'+p99 ms':>8} {'emu CPU %':>9} {'pkt/CPU-s':>10} {'gen CPU %':>9}"
    )
    print(head)
    for rate in args.rates:
        r = measure(rate, args.seconds, args.links, args.delay_ms, args.jitter_ms)
        print(
            f"{r['offered']:>10.0f} {r['delivered']:>12.0f} {r['lost_pct']:>7.2f} "
            f"{r['emu_drops']:>9d} {r['p50_ms']:>8.2f} {r['p99_ms']:>8.2f} "
            f"{r['cpu_pct']:>9.0f} {r['per_cpu_s']:>10.0f} {r['gen_cpu_pct']:>9.0f}",
            flush=True,
        )
    print("+p50/+p99: one-way delay beyond the configured delay (jitter included, mean +1 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
