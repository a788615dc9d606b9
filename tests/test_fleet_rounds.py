"""FleetLinks' periodic TIMESYNC and heartbeat rounds from the fleet's arrays (issue 12,
session 15): the requests, their order, bytes and addresses, and every link's awaited
answers as the link-by-link loops before (kept here verbatim as the oracle) had them,
under address changes, links falling out of sync, resync requests and clock jumps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.service.fleet_links import FleetLinks, SharedPort
from gcs.service.link import VehicleLink
from gcs.service.plausibility import GateBounds
from gcs.service.rxtable import LinkTable
from protocol.enums import MavAutopilot, MavState, MavType
from protocol.messages import Heartbeat, Timesync


class _Endpoint:
    def __init__(self, name, log):
        self.name, self.log = name, log
        self.target = None

    def send(self, data):
        self.log.append((self.name, None, bytes(data)))

    def send_to(self, data, addr):
        self.log.append((self.name, addr, bytes(data)))


class _Clock:
    def __init__(self):
        self.t = 50.0

    def now(self):
        return self.t


def _fleet(n_solo: int, port_sizes: list[int]):
    """A FleetLinks with ``n_solo`` links on endpoints of their own, then shared ports of
    ``port_sizes`` vehicles (no sockets: the endpoints log what is sent)."""
    clock = _Clock()
    n = n_solo + sum(port_sizes)
    fleet = FleetLinks(tuple(range(1, n + 1)), (("udpin", "0.0.0.0", 1),), clock, None, (0, 0, 0))
    table = LinkTable([GateBounds(v_max=30.0, vz_max=5.0)] * n)
    fleet.table = table
    log: list = []
    links = []
    for k in range(n_solo):
        ep = _Endpoint(f"solo{k}", log)
        links.append(
            VehicleLink(k, k + 1, ep, fleet.encoder, None, clock, None, table=table, row=k)
        )
    start = n_solo
    for p, size in enumerate(port_sizes):
        ep = _Endpoint(f"port{p}", log)
        mine = [
            VehicleLink(k, k - start + 1, ep, fleet.encoder, None, clock, None, table=table, row=k)
            for k in range(start, start + size)
        ]
        links += mine
        fleet.ports.append(SharedPort(("udpin", "0.0.0.0", 10 + p), ep, mine))
        start += size
    fleet.links = links
    return fleet, clock, log


def old_timesync_round(fleet: FleetLinks, due: list[float], now: float) -> None:
    """The body of FleetLinks.timesync before session 15 (link by link), verbatim."""

    def wanted(link: VehicleLink, now: float) -> bool:
        k = link.index
        return now >= due[k] or (link.resync_wanted and now >= due[k] - 1.8)

    def schedule(link: VehicleLink, now: float) -> None:
        fast = not link.timesync.ready or link.resync_wanted
        due[link.index] = now + (0.2 if fast else 2.0)

    for link in fleet.links:
        if not link.shared and wanted(link, now):
            link.send_timesync()
            schedule(link, now)
    for port in fleet.ports:
        # one request per vehicle address; every vehicle behind it answers
        for addr, behind in port.addresses().items():
            if any(wanted(lk, now) for lk in behind):
                ts1 = int(now * 1e9)
                for lk in behind:
                    lk.expect_timesync(ts1, now)
                    schedule(lk, now)
                frame = fleet.encoder.encode(Timesync(tc1=0, ts1=ts1))
                port.send_to(frame, addr, fleet.tlog, fleet.unix_time)


HB = Heartbeat(
    type=MavType.GCS,
    autopilot=MavAutopilot.INVALID,
    base_mode=0,
    custom_mode=0,
    system_status=MavState.ACTIVE,
    mavlink_version=3,
)


def old_heartbeat_round(fleet: FleetLinks) -> None:
    """The body of FleetLinks.heartbeats before session 15, verbatim."""
    for link in fleet.links:
        if not link.shared:
            link.send(HB)
    for port in fleet.ports:  # once per vehicle address, not once per vehicle
        frame = fleet.encoder.encode(HB)
        for addr in port.addresses():
            port.send_to(frame, addr, fleet.tlog, fleet.unix_time)


def new_heartbeat_round(fleet: FleetLinks) -> None:
    """One pass of the new FleetLinks.heartbeats loop (its body, run without the sleep)."""
    import asyncio

    class _StopError(Exception):
        pass

    async def sleep(_):
        raise _StopError

    clock_sleep = getattr(fleet.clock, "sleep", None)
    fleet.clock.sleep = sleep
    try:
        asyncio.run(fleet.heartbeats())
    except _StopError:
        pass
    finally:
        if clock_sleep is None:
            del fleet.clock.sleep
        else:
            fleet.clock.sleep = clock_sleep


def _links_state(fleet: FleetLinks) -> list:
    return [(lk.peer, sorted(lk._ts_pending.items()), lk.resync_wanted) for lk in fleet.links]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("seed", "solo", "ports"), [(0, 0, [6]), (1, 3, [4, 5]), (2, 2, []), (3, 0, [1, 7, 3])]
)
def test_the_rounds_from_arrays_send_what_the_link_by_link_loops_sent(seed, solo, ports):
    rng = np.random.default_rng(seed)
    (a, ca, la), (b, cb, lb) = _fleet(solo, ports), _fleet(solo, ports)
    due = [-math.inf] * len(a.links)
    addrs = [("10.0.0.1", 5000), ("10.0.0.2", 5000), ("10.0.0.3", 6000)]
    for step in range(300):
        # the same changes to both: addresses (first heard, moved, several behind one),
        # clocks in and out of sync, resync requests
        for x, y in zip(a.links, b.links, strict=True):
            u = rng.random()
            if u < 0.04:
                x.peer = y.peer = addrs[int(rng.integers(len(addrs)))]
            elif u < 0.06:
                for lk in (x, y):
                    lk.timesync.add(ca.t - 0.01, ca.t + 7.0, ca.t)
            elif u < 0.07:
                x.timesync.reset()
                y.timesync.reset()
            elif u < 0.12:
                x.resync_wanted = y.resync_wanted = bool(rng.integers(2))
        dt = float(rng.choice([0.2, 0.2, 0.2, 0.19, 0.21, 1.7, 0.0, 2.5]))
        ca.t += dt
        cb.t = ca.t
        old_timesync_round(a, due, ca.t)
        b.timesync_round(cb.t)
        if step % 5 == 0:
            old_heartbeat_round(a)
            new_heartbeat_round(b)
        assert lb == la
        assert _links_state(b) == _links_state(a)
        assert b.encoder.seq == a.encoder.seq
    assert bool(ports) == any(addr is not None for _, addr, _ in la)  # shared addresses
    assert len(la) > 50


def test_an_address_change_regroups_the_next_round():
    """Two vehicles behind one address get one request; after one moves, two."""
    fleet, clock, log = _fleet(0, [2])
    x, y = fleet.links
    x.peer = y.peer = ("10.0.0.1", 1)
    fleet.timesync_round(clock.t)
    assert [addr for _, addr, _ in log] == [("10.0.0.1", 1)]
    y.peer = ("10.0.0.9", 1)
    clock.t += 0.2  # neither in sync: both due again at the fast rate
    fleet.timesync_round(clock.t)
    assert [addr for _, addr, _ in log[1:]] == [("10.0.0.1", 1), ("10.0.0.9", 1)]


def test_the_telemetry_round_does_not_log_a_warning_per_vehicle(caplog):
    """Per-vehicle telemetry is in flight TELEMETRY_IN_FLIGHT at a time: the MQTT client's
    "pending publish calls" warning threshold is above that (it logged once per publish
    past 10: a line per vehicle each telemetry period). tests/test_mqtt_telemetry.py
    publishes real rounds."""
    import asyncio
    import logging

    from gcs.mission.synthetic import synthetic
    from gcs.service.mqtt import MqttBridge, MqttSettings
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock

    n = 40
    svc = FormationService(synthetic(n, seed=0), ServiceOptions(), SimClock(0.02))

    async def check() -> None:
        client = MqttBridge(MqttSettings("127.0.0.1", 1883, "rounds"), svc)._client()
        assert client.pending_calls_threshold >= n + 16
        # what aiomqtt checks per publish: no warning with a whole fleet's publishes pending
        client._pending_publishes.update(dict.fromkeys(range(n)))
        with (
            caplog.at_level(logging.WARNING),
            client._pending_call(n + 1, None, client._pending_publishes),
        ):
            pass

    asyncio.run(check())
    assert not [r for r in caplog.records if "pending publish" in r.getMessage()]
