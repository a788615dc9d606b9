"""The formation service's CPU for one MQTT telemetry round at N vehicles, per layout, to
the real broker on 127.0.0.1:1883 (``gcs.service.mqtt``, docs/mqtt.md):

    .venv/bin/python benchmarks/bench_mqtt_telemetry.py --sizes 100 1000 --rounds 10

* ``vehicle``: a message per vehicle on ``formation/F/telemetry/<sysid>``, the bridge's
  publishes in flight :data:`gcs.service.mqtt.TELEMETRY_IN_FLIGHT` at a time;
* ``vehicle, all in flight``: the same messages with every publish in flight at once
  (how the bridge published before session 15);
* ``fleet``: one message of columns on ``formation/F/telemetry``, built in numpy
  (:mod:`gcs.service.telemetry_json`, session 16), its numbers written by the compiled
  :mod:`gcs.service.textjit` as ``MqttBridge.run`` loads it (where numba imports);
* ``fleet, numpy text``: the same message with its numbers written by numpy (without
  numba);
* ``fleet, objects (s15)``: the fleet message as session 15 built it, ``{"vehicles":
  [an object per vehicle]}`` from Python floats (``tests/test_telemetry_json.py``'s
  ``old_telemetry``, ``t_s`` unrounded as then) and one ``json.dumps``.

Each round includes building the messages from the service's status
(:meth:`MqttBridge.telemetry`, a flying service whose links are in a hostile state,
``tests/test_service_loops.py``'s ``_linked_service``). CPU time of this process
(``time.process_time``) per round, median and worst of ``--rounds``, and what that is as
a share of one core at the default 5 Hz; the load average printed beside it.

A second table takes the publish loop's other work on the same service apart, without
the broker: ``status()`` and the lighter reads of the bridge (``kinematics()``,
``link_report()``, ``flight_state()``), the state (1 Hz) and metrics (2 Hz) messages and
their text as the bridge builds them (session 16: metrics as columns,
:mod:`gcs.service.metrics_json`) and as they were built before (``s15``, the objects of
the whole ``status()`` and ``json.dumps``, ``tests/test_metrics_json.py``'s oracles;
metrics given a metric sample and a ring's edges, as in flight), the telemetry columns
and their text, and the session-15 objects and their JSON (CPU ms a call, median and
worst of ``--rounds``).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import statistics
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import numpy as np  # noqa: E402
from test_metrics_json import old_metrics, old_state  # noqa: E402
from test_service_loops import _linked_service  # noqa: E402
from test_telemetry_json import old_telemetry  # noqa: E402

from gcs.service.mqtt import (  # noqa: E402
    MqttBridge,
    MqttSettings,
    compiled_objects_writer,
    compiled_text_writer,
)
from gcs.service.recorder import MetricSample  # noqa: E402
from gcs.service.status import EdgeDelays  # noqa: E402

HZ = 5.0
LAYOUTS = (
    "vehicle",
    "vehicle, all in flight",
    "fleet",
    "fleet, numpy text",
    "fleet, objects (s15)",
)


def _old_doc(bridge: MqttBridge) -> dict:
    vs = bridge.svc.status().vehicles
    rows = old_telemetry(
        vs.sysid, vs.sample_time_s, vs.position_m, vs.velocity_mps, vs.link_age_s, None
    )
    return {"vehicles": [msg for _, msg in rows]}


async def _all_in_flight(bridge: MqttBridge, client) -> None:
    async with asyncio.TaskGroup() as tg:
        for sysid, msg in bridge.telemetry():
            topic = f"{bridge.s.prefix}/telemetry/{sysid}"
            tg.create_task(bridge._pub(client, topic, msg))


async def _measure(n: int, layout: str, rounds: int) -> list[float]:
    svc = _linked_service(n, 0)
    fleet = "bench" + uuid.uuid4().hex[:8]
    tele = "vehicle" if layout.startswith("vehicle") else "fleet"
    bridge = MqttBridge(MqttSettings("127.0.0.1", 1883, fleet, telemetry=tele), svc)
    if layout == "fleet":
        bridge.text_writer = compiled_text_writer()
    out = []
    async with bridge._client() as client:
        client.pending_calls_threshold = 1 << 30  # (the old path would warn per publish)
        for _ in range(rounds + 1):
            c0 = time.process_time()
            if layout == "vehicle, all in flight":
                await _all_in_flight(bridge, client)
            elif layout == "fleet, objects (s15)":
                await bridge._pub(client, f"{bridge.s.prefix}/telemetry", _old_doc(bridge))
            else:
                await bridge.publish_telemetry(client)
            out.append(time.process_time() - c0)
            await asyncio.sleep(0.05)
    return out[1:]  # the first round warms the client


class _Flying:
    """The service, its status given a metric sample and an edge per link of a ring
    (what a flying service's has; ``_linked_service`` has not taken off), so that
    ``metrics()`` builds its per-link and per-edge objects."""

    def __init__(self, svc) -> None:
        self._svc = svc
        self.scenario = svc.scenario
        self.clock = svc.clock

    def kinematics(self):
        return self._svc.kinematics()

    def _flying(self, report):
        ids = np.asarray(self.scenario.vehicle_ids)
        edges = EdgeDelays(ids, np.roll(ids, 1), np.full(ids.size, 0.1))
        return dataclasses.replace(report, metrics=MetricSample(1.0, 0.5, 0.1, 0.2), edges=edges)

    def status(self):
        return self._flying(self._svc.status())

    def link_report(self):
        return self._flying(self._svc.link_report())

    def flight_state(self):
        return self._svc.flight_state()


def _parts(n: int, rounds: int) -> list[tuple[str, list[float]]]:
    svc = _Flying(_linked_service(n, 0))
    bridge = MqttBridge(MqttSettings("127.0.0.1", 1883, "bench"), svc)
    cols = bridge.telemetry_columns()
    writer = compiled_text_writer()
    old = _old_doc(bridge)
    state, metrics = old_state(svc.status()), old_metrics(svc.status())
    objects = compiled_objects_writer()
    msg = bridge.metrics_message()
    assert msg.json(writer, objects) == json.dumps(metrics, allow_nan=False)
    parts = [
        ("status()", svc._svc.status),
        ("kinematics()", svc.kinematics),
        ("link_report() (s16)", svc._svc.link_report),
        ("flight_state() (s16)", svc._svc.flight_state),
        ("state() + JSON (1 Hz)", lambda: json.dumps(bridge.state())),
        ("state, s15 + JSON", lambda: json.dumps(old_state(svc.status()))),
        ("  of it JSON", lambda: json.dumps(state)),
        ("metrics + text (2 Hz)", lambda: bridge.metrics_message().json(writer, objects)),
        ("  its text, compiled", lambda: msg.json(writer, objects)),
        ("  its text, numbers only", lambda: msg.json(writer)),
        ("  its text, numpy", msg.json),
        ("metrics, s15 + JSON", lambda: json.dumps(old_metrics(svc.status()), allow_nan=False)),
        ("  of it JSON", lambda: json.dumps(metrics, allow_nan=False)),
        ("telemetry columns (s16)", bridge.telemetry_columns),
        ("  their text, compiled", lambda: cols.fleet_json(writer)),
        ("  their text, numpy", cols.fleet_json),
        ("telemetry objects (s15)", lambda: _old_doc(bridge)),
        ("  their JSON", lambda: json.dumps(old, allow_nan=False)),
    ]
    out = []
    for name, f in parts:
        f()
        got = []
        for _ in range(rounds):
            c0 = time.process_time()
            f()
            got.append(time.process_time() - c0)
        out.append((name, got))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'n':>6} {'layout':<24} {'CPU ms p50':>10} {'worst':>8} {'core at 5 Hz':>13}")
    for n in args.sizes:
        for layout in LAYOUTS:
            got = asyncio.run(_measure(n, layout, args.rounds))
            p50 = statistics.median(got) * 1e3
            print(
                f"{n:>6} {layout:<24} {p50:>10.2f} {max(got) * 1e3:>8.2f} {p50 * HZ / 10:>12.2f}%"
            )
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'n':>6} {'part of the publish loop':<26} {'CPU ms p50':>10} {'worst':>8}")
    for n in args.sizes:
        for name, got in _parts(n, max(args.rounds, 20)):
            p50 = statistics.median(got) * 1e3
            print(f"{n:>6} {name:<26} {p50:>10.3f} {max(got) * 1e3:>8.3f}")
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
