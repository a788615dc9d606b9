"""Spoofed telemetry against the formation service, on real loopback UDP with the
in-process SITL fleet (one sim clock): the attacks of issue 8 while the honest fleet flies.

* a third-party UDP sender floods every service port with the vehicles' sysids (far-future
  times, NaN, a 1e6 m jump, a moved home): refused as ``peer``;
* the same frames injected *through* a vehicle's link (as if on its address): refused by
  kind (``future``, ``non_finite``, ``range``/``teleport``, ``home_change``);
* a third party sends a vehicle SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED, −1): its stream
  stops, the service re-requests it;
* a vehicle's boot clock restarts mid-flight (a reboot): re-synchronised within 3 s.

Each flight is compared with the same flight without the attack (same mission, same
ports scheme, same speed); every setpoint the vehicles received is checked."""

import asyncio
import json
import socket
from dataclasses import replace

import numpy as np
import pytest
from network_helpers import free_port_block, near_formation, section4
from spoof_helpers import RebootProxy

from gcs.core.scenario import with_overrides
from gcs.demo import DemoOptions, fly
from gcs.offline import simulate
from protocol.codec import Decoder, Encoder
from protocol.enums import MavCmd
from protocol.messages import (
    CommandLong,
    HomePosition,
    LocalPositionNed,
    SetPositionTargetLocalNed,
)
from protocol.udp import Datagram

# long wall-clock flights: bounded above the 120 s default for a loaded machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

SPEED = 3.0
DURATION = 22.0
ATTACK_AT = 4.0  # s of mission time
TARGET_LINK = 1  # index of the vehicle attacked through its link
STREAM_VICTIM = 2  # index of the vehicle whose stream a third party turns off


def mission():
    return with_overrides(near_formation(section4()), duration=DURATION)


class SetpointAudit:
    """Every SET_POSITION_TARGET_LOCAL_NED the simulated vehicles received."""

    def __init__(self, engine):
        self.sp: list[SetPositionTargetLocalNed] = []
        self._dec = Decoder()
        # the server's entry point into the engine (receive_from with per-peer budgets
        # where the engine has it): every datagram a vehicle got passes here
        name = "receive_from" if hasattr(engine, "receive_from") else "receive"
        inner = getattr(engine, name)

        def receive(k, datagram, *args, **kw):
            for m in self._dec.decode(datagram):
                if isinstance(m, SetPositionTargetLocalNed):
                    self.sp.append(m)
            return inner(k, datagram, *args, **kw)

        setattr(engine, name, receive)

    def check(self, sc) -> int:
        lim = sc.limits
        a = np.array([(m.vx, m.vy, m.z) for m in self.sp])
        assert a.shape[0] > 100
        assert np.isfinite(a).all(), "a non-finite setpoint reached a vehicle"
        speed = np.hypot(a[:, 0], a[:, 1])
        assert (speed >= lim.v_min * (1 - 1e-6)).all(), speed.min()
        assert (speed <= lim.v_max * (1 + 1e-6)).all(), speed.max()
        agl = -a[:, 2]  # NED down about the vehicle's home
        assert (agl >= 0).all() and (agl <= 10_000).all(), (agl.min(), agl.max())
        return a.shape[0]


def _frames(sysid: int, boot_ms: int, home_enu_lat: float) -> list[bytes]:
    """The hostile frames of one vehicle: 3 far-future samples, NaN/inf, a 1e6 m jump, a
    2 km jump at the current time, a moved home."""
    enc = Encoder(sysid, 1)
    pos = dict(x=0.0, y=0.0, z=-300.0, vx=20.0, vy=0.0, vz=0.0)
    out = [
        enc.encode(LocalPositionNed(time_boot_ms=0xFFFFFF00, **pos)),
        enc.encode(LocalPositionNed(time_boot_ms=0xFFFFFF00, **pos)),
        enc.encode(LocalPositionNed(time_boot_ms=0xFFFFFF00, **pos)),
        enc.encode(LocalPositionNed(time_boot_ms=boot_ms, **{**pos, "x": float("nan")})),
        enc.encode(LocalPositionNed(time_boot_ms=boot_ms, **{**pos, "vz": float("inf")})),
        enc.encode(LocalPositionNed(time_boot_ms=boot_ms, **{**pos, "x": 1e6})),
        enc.encode(LocalPositionNed(time_boot_ms=boot_ms, **{**pos, "x": 2000.0})),
        enc.encode(HomePosition(latitude=round((home_enu_lat + 0.01) * 1e7), longitude=85455940)),
    ]
    return out


async def _attack(engine, svc, clock, seen):
    while svc.t0 is None:
        await clock.sleep(0.1)
    t0 = svc.t0
    sc = svc.scenario
    await clock.sleep_until(t0 + ATTACK_AT)
    third = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    third.bind(("127.0.0.1", 0))
    try:
        for _ in range(3):  # a third-party sender on every service port
            for k, link in enumerate(svc.links):
                boot = round((clock.now() + link.timesync.offset) * 1e3)
                for f in _frames(sc.vehicle_ids[k], boot, link.status.home_lla[0]):
                    third.sendto(f, ("127.0.0.1", svc.urls[k][2]))
            await clock.sleep(0.5)
        # the same frames through one vehicle's link (its own address)
        link = svc.links[TARGET_LINK]
        for _ in range(3):
            boot = round((clock.now() + link.timesync.offset) * 1e3)
            for f in _frames(sc.vehicle_ids[TARGET_LINK], boot, link.status.home_lla[0]):
                link.handle(Datagram(TARGET_LINK, f, link.peer))
            await clock.sleep(0.5)
        # a third party turns a vehicle's position stream off
        victim = svc.links[STREAM_VICTIM]
        cmd = CommandLong(
            target_system=sc.vehicle_ids[STREAM_VICTIM],
            target_component=1,
            command=MavCmd.SET_MESSAGE_INTERVAL,
            param1=float(LocalPositionNed.msg_id),
            param2=-1.0,
        )
        seen["victim_samples_before"] = victim.samples
        seen["off_at"] = clock.now()
        third.sendto(Encoder(254, 190).encode(cmd), victim.peer)
        await clock.sleep(3.0)
        seen["victim_samples_after"] = victim.samples
        seen["victim_rx_age"] = clock.now() - victim.last_position_rx
        # what the MQTT bridge would publish on P/metrics now (no broker needed)
        from uuid import uuid4

        from gcs.service.mqtt import (
            MqttBridge,
            MqttSettings,
            compiled_objects_writer,
            compiled_text_writer,
        )

        url = "mqtt://127.0.0.1:1883"
        bridge = MqttBridge(MqttSettings.from_url(url, fleet=f"spoof-{uuid4().hex}"), svc)
        seen["metrics"] = bridge.metrics()
        # in flight (edges, link ages, refusals): the texts the bridge publishes are the
        # old ones of the whole status, at one instant (the wall clock held for it)
        from test_metrics_json import old_metrics, old_state

        t = svc.clock.now()
        svc.clock.now = lambda: t
        try:
            st = svc.status()
            fixed, objects = compiled_text_writer(), compiled_objects_writer()
            seen["texts"] = [
                (bridge.metrics_message().json(*w), json.dumps(old_metrics(st), allow_nan=False))
                for w in ((None, None), (fixed, None), (fixed, objects))
            ] + [(json.dumps(bridge.state()), json.dumps(old_state(st)))]
            seen["edges"] = len(st.edges)
        finally:
            del svc.clock.now
    finally:
        third.close()


def _flight(probe=None):
    sc = mission()
    base = free_port_block(2 * sc.n)
    seen: dict = {}

    async def both(engine, svc, clock):
        seen["audit"] = SetpointAudit(engine)
        if probe is not None:
            await probe(engine, svc, clock, seen)

    opt = DemoOptions(
        vehicle_port=base, gcs_port=base + sc.n, progress=False, speed=SPEED, emulate=False
    )
    res, _ = asyncio.run(fly(sc, opt, both))
    return sc, res, seen


def twin_gap(sc, res, after: float) -> float:
    """Largest gap (m) between a flight's formation error and that of the offline
    simulator flown from the flight's own takeover state, from flight time ``after`` on.

    Two network flights of one mission take over at slightly different states (the
    handshake's timing varies with load), so the flight *without the attack* is compared
    through its exact offline twin: an attack may add at most 0.5 m to the baseline's gap.
    """
    takeover = np.array(res.extra["takeover_state"])
    off = simulate(replace(sc, initial_state=takeover))
    keep = res.times >= after
    e_off = np.interp(res.times[keep], off.times, off.formation_error)
    return float(np.abs(res.formation_error[keep] - e_off).max())


@pytest.fixture(scope="module")
def baseline():
    return _flight()


def test_spoofed_telemetry_is_refused_and_the_honest_fleet_keeps_its_formation(baseline):
    sc, base, seen_b = baseline
    _, res, seen = _flight(_attack)
    # the service survived and flew the whole mission
    assert res.times[-1] > DURATION - 1.0
    # nothing non-finite or out of the mission's limits reached any vehicle
    seen["audit"].check(sc)
    seen_b["audit"].check(sc)
    # refused, and counted by kind
    rej = res.extra["telemetry_rejected"]
    links = res.extra["links"]
    assert rej["peer"] >= 3 * 8 * sc.n - 8, rej  # every third-party frame
    mine = links[TARGET_LINK]["rejected"]
    assert mine["future"] >= 9 and mine["non_finite"] >= 6, mine
    assert mine["range"] + mine["teleport"] >= 6 and mine["home_change"] >= 3, mine
    assert res.summary()["telemetry_rejected"] == rej
    # the attack made the guard change no setpoint: only the speed band fires, as in the
    # flight without the attack (the law's hard turns right after the lockstep takeover ask
    # for a few speed references beyond v_max, which the guard scales into the band)
    guard, guard_b = res.extra["setpoint_guard"]["total"], base.extra["setpoint_guard"]["total"]
    assert all(v == 0 for k, v in guard.items() if k != "speed"), guard
    assert all(v == 0 for k, v in guard_b.items() if k != "speed"), guard_b
    assert guard["speed"] <= guard_b["speed"] + sc.n, (guard, guard_b)
    assert seen["edges"] > 0
    for new, old in seen["texts"]:
        assert new == old
    m = seen["metrics"]
    assert m["telemetry_rejected"]["peer"] > 0
    assert m["setpoints_guarded"] <= res.summary()["setpoints_guarded"]
    assert m["links"][TARGET_LINK]["rejected"] >= 24, m["links"]
    # the stream that was turned off came back: re-requested while heartbeats flowed
    victim = links[STREAM_VICTIM]
    assert victim["stream_rerequests"] >= 1
    assert seen["victim_samples_after"] > seen["victim_samples_before"] + 50
    assert seen["victim_rx_age"] < 1.0
    # the honest formation is that of the same flight without the attack
    gap_base = twin_gap(sc, base, after=ATTACK_AT)
    gap = twin_gap(sc, res, after=ATTACK_AT)
    print(f"formation gap to the offline twin: attacked {gap:.3f} m, baseline {gap_base:.3f} m")
    assert gap < gap_base + 0.5, (gap, gap_base)


REBOOT_AT = 12.0  # s of mission time; the sample times then lie 12 s + takeover back


def _proxied_flight(sc, reboot: int | None) -> dict:
    """Fly ``sc`` with the fleet behind a :class:`RebootProxy`; vehicle index ``reboot``
    (None: none) restarts its boot clock REBOOT_AT s into the mission."""
    n = sc.n
    ports = free_port_block(2 * n)
    veh, svc_base = ports, ports + n
    out: dict = {}

    async def main():
        from gcs.service.service import FormationService, ServiceOptions
        from protocol.clock import SimClock
        from vehicle_sim.engine import FleetConfig, SitlEngine
        from vehicle_sim.server import SitlServer

        clock = SimClock(sc.dt, speed=SPEED)
        engine = SitlEngine(FleetConfig.from_scenario(sc), clock)
        server = SitlServer(engine, target=("127.0.0.1", veh))
        svc = FormationService(sc, ServiceOptions(base_port=svc_base, hold_on_exit=False), clock)
        audit = SetpointAudit(engine)
        who = 0 if reboot is None else reboot
        async with (
            RebootProxy(n, veh, svc_base, clock, who=who, at=1e9) as proxy,
            asyncio.TaskGroup() as tg,
        ):
            tg.create_task(server.run(), name="sitl")

            async def reboot_later():
                while svc.t0 is None:
                    await clock.sleep(0.1)
                if reboot is None:
                    return
                proxy.at = svc.t0 + REBOOT_AT  # its boot clock restarts at 0 then
                await clock.sleep_until(proxy.at + 5.0)
                out["reboot_times"] = list(svc.links[who].reboot_times)
                out["at"] = proxy.at
                out["rx_age"] = clock.now() - svc.links[who].last_position_rx

            probe = tg.create_task(reboot_later(), name="reboot")
            out["result"] = await svc.run()
            await probe
            server.stop()
        out["audit"] = audit
        out["rewritten"] = proxy.rewritten

    asyncio.run(main())
    return out


def test_a_vehicle_rebooted_mid_flight_is_resynchronised_within_3_s():
    sc = mission()
    who = 3
    base = _proxied_flight(sc, None)
    out = _proxied_flight(sc, who)
    res = out["result"]
    assert base["rewritten"] == 0 and out["rewritten"] > 100
    assert len(out["reboot_times"]) == 1, out
    took = out["reboot_times"][0] - out["at"]
    assert 0 < took < 3.0, took
    assert out["rx_age"] < 0.5  # its samples flow again on the new clock
    link = res.extra["links"][who]
    assert link["reboots"] == 1 and link["rejected"].get("past", 0) > 0
    assert [e["vehicle"] for e in res.extra["events"] if e["event"] == "reboot"] == [who + 1]
    out["audit"].check(sc)
    assert res.times[-1] > DURATION - 1.0
    # once re-synchronised (< 3 s, asserted above) and settled, the fleet flies as the
    # same flight (same proxy) without the reboot; the transient while the vehicle's
    # samples are refused as stale is load-dependent on the wall clock (0.4-3 m measured)
    settled = REBOOT_AT + 5.0
    gap_base = twin_gap(sc, base["result"], after=settled)
    gap = twin_gap(sc, res, after=settled)
    print(
        f"re-synchronised {took:.2f} s after the reboot; formation gap to the offline "
        f"twin: rebooted {gap:.3f} m, baseline {gap_base:.3f} m"
    )
    assert gap < gap_base + 0.5, (gap, gap_base)
