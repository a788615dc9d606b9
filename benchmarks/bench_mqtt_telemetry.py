"""The formation service's CPU for one MQTT telemetry round at N vehicles, per layout, to
the real broker on 127.0.0.1:1883 (``gcs.service.mqtt``, docs/mqtt.md):

    .venv/bin/python benchmarks/bench_mqtt_telemetry.py --sizes 100 1000 --rounds 10

* ``vehicle``: a message per vehicle on ``formation/F/telemetry/<sysid>``, the bridge's
  publishes in flight :data:`gcs.service.mqtt.TELEMETRY_IN_FLIGHT` at a time;
* ``vehicle, all in flight``: the same messages with every publish in flight at once
  (how the bridge published before session 15);
* ``fleet``: one message ``{"vehicles": [...]}`` on ``formation/F/telemetry``.

Each round includes building the messages from the service's status
(:meth:`MqttBridge.telemetry`, a flying service whose links are in a hostile state,
``tests/test_service_loops.py``'s ``_linked_service``). CPU time of this process
(``time.process_time``) per round, median and worst of ``--rounds``, and what that is as
a share of one core at the default 5 Hz; the load average printed beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_service_loops import _linked_service  # noqa: E402

from gcs.service.mqtt import MqttBridge, MqttSettings  # noqa: E402

HZ = 5.0


async def _all_in_flight(bridge: MqttBridge, client) -> None:
    async with asyncio.TaskGroup() as tg:
        for sysid, msg in bridge.telemetry():
            topic = f"{bridge.s.prefix}/telemetry/{sysid}"
            tg.create_task(bridge._pub(client, topic, msg))


async def _measure(n: int, layout: str, rounds: int) -> list[float]:
    svc = _linked_service(n, 0)
    fleet = "bench" + uuid.uuid4().hex[:8]
    tele = "vehicle" if layout.startswith("vehicle") else layout
    bridge = MqttBridge(MqttSettings("127.0.0.1", 1883, fleet, telemetry=tele), svc)
    out = []
    async with bridge._client() as client:
        client.pending_calls_threshold = 1 << 30  # (the old path would warn per publish)
        for _ in range(rounds + 1):
            c0 = time.process_time()
            if layout == "vehicle, all in flight":
                await _all_in_flight(bridge, client)
            else:
                await bridge.publish_telemetry(client)
            out.append(time.process_time() - c0)
            await asyncio.sleep(0.05)
    return out[1:]  # the first round warms the client


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'n':>6} {'layout':<24} {'CPU ms p50':>10} {'worst':>8} {'core at 5 Hz':>13}")
    for n in args.sizes:
        for layout in ("vehicle", "vehicle, all in flight", "fleet"):
            got = asyncio.run(_measure(n, layout, args.rounds))
            p50 = statistics.median(got) * 1e3
            print(
                f"{n:>6} {layout:<24} {p50:>10.1f} {max(got) * 1e3:>8.1f} {p50 * HZ / 10:>12.1f}%"
            )
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
