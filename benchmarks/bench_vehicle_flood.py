"""The issue-8 flood against the ``vehicle_sim`` CLI: position stream and pacing under attack.

Starts ``python -m vehicle_sim --count 6 --listen PORT`` as a subprocess; an honest
ground station (one socket, a heartbeat per second to each vehicle) records every
LOCAL_POSITION_NED; an attacker socket sends 100 PARAM_REQUEST_LIST per second to each
vehicle for 10 s (``--no-attack``: the baseline). Prints the position rate per vehicle
(wall Hz), the worst gap in the stream's time_boot_ms (sim s), the fleet's real-time
factor, the bytes the attacker sent and got back, and the CLI's exit summary of refused
input. Not a timed test.

    .venv/bin/python benchmarks/bench_vehicle_flood.py
    .venv/bin/python benchmarks/bench_vehicle_flood.py --no-attack
"""

from __future__ import annotations

import argparse
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
from sitl_helpers import free_port_block  # noqa: E402

from protocol.codec import Decoder, encode  # noqa: E402
from protocol.messages import Heartbeat, ParamRequestList  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=100.0, help="requests/s per vehicle")
    ap.add_argument("--no-attack", action="store_true")
    args = ap.parse_args(argv)
    n = args.count
    base = free_port_block(n)
    cmd = [sys.executable, "-m", "vehicle_sim", "--count", str(n), "--listen", str(base)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)
        honest = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        honest.setblocking(False)
        honest.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        attacker.setblocking(False)
        hb = encode(Heartbeat(6, 8, 0, 0, 4, 3), system=245, component=190)
        plist = encode(ParamRequestList(0, 0), system=66, component=1)
        ports = [("127.0.0.1", base + k) for k in range(n)]
        for a in ports:
            honest.sendto(hb, a)
        dec = Decoder()
        pos: dict[int, list[float]] = {k: [] for k in range(1, n + 1)}
        sent = got = 0
        t0 = time.monotonic()
        last_hb = next_flood = t0
        while time.monotonic() - t0 < args.seconds:
            now = time.monotonic()
            if not args.no_attack and now >= next_flood:
                for a in ports:
                    try:
                        attacker.sendto(plist, a)
                        sent += len(plist)
                    except BlockingIOError:
                        pass
                next_flood += 1.0 / args.rate
            if now - last_hb > 1.0:
                for a in ports:
                    honest.sendto(hb, a)
                last_hb = now
            ready, _, _ = select.select([honest, attacker], [], [], 0.002)
            for s in ready:
                while True:
                    try:
                        d = s.recv(65536)
                    except BlockingIOError:
                        break
                    if s is attacker:
                        got += len(d)
                        continue
                    for m in dec.decode(d):
                        if m.msg_name == "LOCAL_POSITION_NED":
                            pos[m.src_system].append(m.time_boot_ms / 1000.0)
        wall = time.monotonic() - t0
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    rates = [len(v) / wall for v in pos.values()]
    gaps = [float(np.diff(v).max()) if len(v) > 1 else float("inf") for v in pos.values()]
    rtf = float(np.mean([v[-1] - v[0] for v in pos.values() if v])) / wall
    attack = "no attack" if args.no_attack else f"{args.rate:g} PARAM_REQUEST_LIST/s per vehicle"
    print(f"{n} vehicles, {attack}, {wall:.1f} s")
    print(f"LOCAL_POSITION_NED per vehicle: {min(rates):.1f}-{max(rates):.1f} Hz (wall)")
    print(f"worst gap in time_boot_ms: {max(gaps):.3f} s; real-time factor {rtf:.2f}")
    print(f"attacker sent {sent:,} B, got back {got:,} B")
    for line in err.splitlines():
        if "refused/dropped" in line or "stopped at" in line:
            print(line.split(" INFO ")[-1])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
