"""CPU time of the formation service's work outside the control tick that grows with the
fleet (issue 12, session 14), in process at N vehicles (no sockets):

    .venv/bin/python benchmarks/bench_service_readers.py --n 1000 --reps 100
    .venv/bin/python benchmarks/bench_service_readers.py --root OTHER_CHECKOUT  # before

* **status()**: :meth:`FormationService.status` of a flying service whose links are in a
  hostile state (``tests/test_service_loops.py``'s ``_linked_service``: never-heard
  vehicles, NaN states, losses, refusals, reboots, modes).
* **live view frame**: ``status()`` and the page's frame of it (``gcs.web.frames.frame``,
  4 a second by default).
* **MQTT telemetry / metrics / state**: the bridge's three readers of ``status()``
  (telemetry 5 Hz, metrics 2 Hz by default), each with its own ``status()``.
* **TIMESYNC round**: one answer from every vehicle through the batched receive path
  (links of 250 vehicles on a shared port, answers packed 50 a datagram, as the packed
  fleet sends them): every 2 s in flight.
* **FleetLinks.ready()**: asked every 50 ms while the service connects (not in flight).

``--root`` imports the service and the test helpers from another checkout of the
repository (the same script measures the code before a change). CPU time
(``time.process_time``) per call, median of ``--reps`` calls, with the load average
printed: on a shared machine wall time means little.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import types
from pathlib import Path


def cpu_median(fn, reps: int) -> float:
    """Median CPU seconds of one call of ``fn``."""
    import numpy as np

    fn()
    out = []
    for _ in range(reps):
        c0 = time.process_time()
        fn()
        out.append(time.process_time() - c0)
    return float(np.median(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000])
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    args = ap.parse_args()
    root = args.root.resolve()
    sys.path[:0] = [str(root), str(root / "tests")]

    import numpy as np
    from test_rxbatch import ADDR, _Clock, _Fleet
    from test_service_loops import _linked_service

    from gcs.service.mqtt import MqttBridge
    from gcs.web.frames import frame
    from protocol.codec import Encoder
    from protocol.messages import Timesync
    from protocol.udp import Datagram

    def service(n: int):
        svc = _linked_service(n, 0)
        svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
        svc.rec.metrics(svc.tracks, svc.scenario, svc.ctl, 0.0, 0.0, 0.0)
        return svc

    def timesync_round(n: int, reps: int) -> float:
        clock = _Clock()
        fleets = [_Fleet(250, clock, batched=True) for _ in range(max(1, n // 250))]
        enc = [Encoder(k + 1, 1) for k in range(250)]
        out = []
        for r in range(reps + 3):
            clock.t += 2.0
            ts1 = int(clock.t * 1e9)
            for f in fleets:
                for lk in f.links:
                    lk.expect_timesync(ts1, clock.t)
            clock.t += 0.01
            tc1 = int((clock.t - 0.005 + 7.005) * 1e9)
            frames = [enc[k].encode(Timesync(tc1=tc1, ts1=ts1)) for k in range(250)]
            batch = [Datagram(0, b"".join(frames[i : i + 50]), ADDR) for i in range(0, 250, 50)]
            c0 = time.process_time()
            for f in fleets:
                f.receive(batch)
            if r >= 3:
                out.append(time.process_time() - c0)
        return float(np.median(out))

    print(f"code from: {root.name}; load average before: {os.getloadavg()}")
    print("| part | N | CPU ms per call |")
    print("|---|---:|---:|")
    for n in args.n:
        svc = service(n)
        bridge = types.SimpleNamespace(svc=svc)
        fresh = np.ones(n, dtype=bool)
        rows = [
            ("status()", lambda svc=svc: svc.status()),
            ("live view frame (status + frame)", lambda svc=svc: frame(svc.status(), [], {})),
            ("MQTT telemetry", lambda b=bridge: MqttBridge.telemetry(b)),
            ("MQTT metrics", lambda b=bridge: MqttBridge.metrics(b)),
            ("MQTT state", lambda b=bridge: MqttBridge.state(b)),
            ("FleetLinks.ready()", lambda svc=svc, fresh=fresh: svc.fleet.ready(fresh)),
        ]
        for name, fn in rows:
            print(f"| {name} | {n} | {1e3 * cpu_median(fn, args.reps):.3f} |", flush=True)
        ms = 1e3 * timesync_round(n, max(5, args.reps // 5))
        print(f"| TIMESYNC round (every vehicle answers) | {n} | {ms:.3f} |", flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
