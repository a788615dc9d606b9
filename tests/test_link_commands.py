"""The service's command protocol, link health and clocks, without sockets.

A fake endpoint records what the link sends; ACKs are encoded as the vehicle would and
fed to ``VehicleLink.handle``. Time is a stepped :class:`SimClock` advanced by the test,
so every timeout here is on the injected clock and none depends on the machine's load.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from fcbase.errors import LinkTimeoutError
from gcs.core.timesync import OffsetEstimator
from gcs.service.link import GCS_COMPID, GCS_SYSID, LinkHealth, VehicleLink
from protocol.clock import SimClock
from protocol.codec import Decoder, Encoder
from protocol.enums import MavCmd, MavResult
from protocol.geo import LocalFrame
from protocol.messages import CommandAck, CommandLong
from protocol.px4 import Px4Mode
from protocol.udp import Datagram

SYSID = 3


class FakeEndpoint:
    def __init__(self) -> None:
        self.sent: list[CommandLong] = []
        self._dec = Decoder()

    def send(self, data: bytes) -> int:
        self.sent.extend(m for m in self._dec.decode(bytes(data)) if isinstance(m, CommandLong))
        return 1


def make_link(clock: SimClock) -> tuple[VehicleLink, FakeEndpoint]:
    ep = FakeEndpoint()
    link = VehicleLink(
        0,
        SYSID,
        ep,  # type: ignore[arg-type]
        Encoder(GCS_SYSID, GCS_COMPID),
        LocalFrame(47.0, 8.0, 400.0),
        clock,
        lambda *a: None,
    )
    return link, ep


def ack(link: VehicleLink, command: int, result=MavResult.ACCEPTED, *, compid: int = 1) -> None:
    data = Encoder(SYSID, compid).encode(
        CommandAck(
            command=command, result=result, target_system=GCS_SYSID, target_component=GCS_COMPID
        )
    )
    link.handle(Datagram(0, data, ("127.0.0.1", 1)))


async def settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


def run(coro, timeout: float = 10.0):
    async def bounded():
        async with asyncio.timeout(timeout):
            return await coro

    return asyncio.run(bounded())


def test_two_mode_changes_on_one_vehicle_run_one_after_the_other():
    # engaging OFFBOARD and commanding HOLD are both DO_SET_MODE to (vehicle, 1): one key
    async def main():
        clock = SimClock(0.01)
        link, ep = make_link(clock)
        offboard = asyncio.create_task(link.set_mode(Px4Mode.OFFBOARD))
        hold = asyncio.create_task(link.set_mode(Px4Mode.HOLD))
        await settle()
        assert [m.param2 for m in ep.sent] == [Px4Mode.OFFBOARD.main]  # HOLD waits its turn
        ack(link, MavCmd.DO_SET_MODE, MavResult.DENIED)  # the vehicle refuses OFFBOARD
        await settle()
        assert offboard.done() and offboard.result() is False
        assert not hold.done()  # the refusal was OFFBOARD's, not HOLD's
        assert [m.param2 for m in ep.sent] == [Px4Mode.OFFBOARD.main, Px4Mode.HOLD.main]
        ack(link, MavCmd.DO_SET_MODE, MavResult.ACCEPTED)
        assert await hold is True
        assert link.unmatched_acks == 0

    run(main())


def test_different_commands_to_one_vehicle_are_outstanding_together():
    async def main():
        clock = SimClock(0.01)
        link, ep = make_link(clock)
        mode = asyncio.create_task(link.set_mode(Px4Mode.OFFBOARD))
        rate = asyncio.create_task(link.set_message_interval(32, 100.0))
        await settle()
        assert {m.command for m in ep.sent} == {MavCmd.DO_SET_MODE, MavCmd.SET_MESSAGE_INTERVAL}
        ack(link, MavCmd.SET_MESSAGE_INTERVAL)
        await settle()
        assert rate.done() and rate.result() is True
        assert not mode.done()
        ack(link, MavCmd.DO_SET_MODE)
        assert await mode is True

    run(main())


def test_an_ack_from_another_component_or_for_nothing_is_counted_not_taken():
    async def main():
        clock = SimClock(0.01)
        link, _ = make_link(clock)
        mode = asyncio.create_task(link.set_mode(Px4Mode.HOLD))
        await settle()
        ack(link, MavCmd.DO_SET_MODE, compid=2)  # a camera, say: not the autopilot's answer
        ack(link, MavCmd.REQUEST_MESSAGE)  # nothing outstanding under this key
        await settle()
        assert not mode.done()
        assert link.unmatched_acks == 2
        ack(link, MavCmd.DO_SET_MODE)
        assert await mode is True

    run(main())


def test_command_timeouts_run_on_the_injected_clock():
    async def main():
        clock = SimClock(0.01)
        link, ep = make_link(clock)
        cmd = asyncio.create_task(link.set_mode(Px4Mode.HOLD, timeout=0.5, retries=1))
        await asyncio.sleep(0.3)  # wall time passes, sim time does not: no resend
        assert len(ep.sent) == 1 and not cmd.done()
        clock.advance(49)
        await settle()
        assert len(ep.sent) == 1
        clock.advance(1)  # 0.5 s of the service clock: the second attempt
        await settle()
        assert len(ep.sent) == 2 and [m.confirmation for m in ep.sent] == [0, 1]
        clock.advance(50)
        with pytest.raises(LinkTimeoutError, match="no ACK for command 176 after 2 attempts"):
            await cmd
        # the key is free again: a new command goes out at once
        again = asyncio.create_task(link.set_mode(Px4Mode.HOLD))
        await settle()
        assert len(ep.sent) == 3
        ack(link, MavCmd.DO_SET_MODE)
        assert await again is True

    run(main())


def test_a_cancelled_command_frees_its_key():
    async def main():
        clock = SimClock(0.01)
        link, ep = make_link(clock)
        first = asyncio.create_task(link.set_mode(Px4Mode.OFFBOARD))
        await settle()
        first.cancel()
        with pytest.raises(asyncio.CancelledError):
            await first
        second = asyncio.create_task(link.set_mode(Px4Mode.HOLD))
        await settle()
        assert [m.param2 for m in ep.sent] == [Px4Mode.OFFBOARD.main, Px4Mode.HOLD.main]
        ack(link, MavCmd.DO_SET_MODE)
        assert await second is True

    run(main())


# -- link health -------------------------------------------------------------------------
def feed(h: LinkHealth, t0: float, t1: float, every: float = 0.01) -> None:
    for t in np.arange(t0, t1, every):
        h.arrived(0, float(t))


def test_health_joins_at_once_is_lost_after_the_timeout_and_rejoins_only_when_steady():
    h = LinkHealth(1, lost_after=2.0, rejoin_after=1.0)
    assert not h.update(0.0)[0]
    feed(h, 0.0, 5.0)
    assert h.update(5.0)[0]  # the first join needs no steady period
    assert h.update(6.9)[0]  # 1.9 s without a sample: still alive
    assert not h.update(7.0)[0]  # 2 s: lost
    feed(h, 7.0, 7.5)
    assert not h.update(7.5)[0]  # samples again, but not yet for 1 s
    feed(h, 7.5, 8.0)
    assert h.update(8.0)[0]
    assert h.switches == 3


def test_health_does_not_flap_when_samples_trickle_around_the_timeout():
    # a sample every 1.9-2.1 s (the age that made the service flap every 30 ms)
    h = LinkHealth(1, lost_after=2.0, rejoin_after=1.0)
    rng = np.random.default_rng(1)
    t, changes, prev = 0.0, 0, None
    h.arrived(0, 0.0)
    while t < 120.0:
        nxt = t + rng.uniform(1.9, 2.1)
        for now in np.arange(t, nxt, 0.01):
            alive = bool(h.update(float(now))[0])
            changes += prev is not None and alive != prev
            prev = alive
        t = nxt
        h.arrived(0, t)
    # lost once and never back: trickling samples are not steady telemetry
    assert changes == 1 and prev is False


def test_health_judges_arrivals_not_the_samples_own_clock():
    h = LinkHealth(2, lost_after=2.0)
    feed(h, 0.0, 3.0)
    h.arrived(1, 2.99)
    alive = h.update(3.0)
    assert alive[0] and alive[1]


def test_health_rejects_nonsense_parameters():
    with pytest.raises(ValueError):
        LinkHealth(1, lost_after=0.0)
    with pytest.raises(ValueError):
        LinkHealth(1, lost_after=2.0, rejoin_after=float("nan"))


# -- clock offsets -----------------------------------------------------------------------
def test_offset_estimator_follows_a_vehicle_clock_that_jumps():
    # vehicle_sim under load loses sim time in 0.5 s steps; the minimum-round-trip sample
    # of the old clock must not hold the estimate for the next 16 exchanges
    est = OffsetEstimator()
    for k in range(10):
        sent = 2.0 * k
        est.add(sent, sent + 0.001 + 5.0, sent + 0.002)  # offset 5 s, 2 ms round trips
    assert est.offset == pytest.approx(5.0, abs=1e-3)
    sent = 20.0
    est.add(sent, sent + 0.02 + 4.3, sent + 0.04)  # clock lost 0.7 s; a slower exchange
    assert est.offset == pytest.approx(4.3, abs=0.02)
    assert est.jumps == 1


# -- the MQTT publish loop ---------------------------------------------------------------
class SwallowingClient:
    """Publishes the way aiomqtt does on Python 3.11 at worst: a cancellation that lands
    as the broker's confirmation completes is swallowed by ``asyncio.wait_for``
    (CPython gh-86296) and publish returns normally."""

    def __init__(self) -> None:
        self.inside = asyncio.Event()
        self.swallowed = 0

    async def publish(self, topic, payload, qos=0, retain=False):
        self.inside.set()
        try:
            await asyncio.Event().wait()  # the broker's confirmation, still to come
        except asyncio.CancelledError:
            if self.swallowed:
                raise  # only the first one is lost (so a failing test still ends)
            self.swallowed += 1  # as if the confirmation had won the race


def test_a_swallowed_cancellation_still_ends_the_publish_loop():
    from gcs.mission import load_mission
    from gcs.service.mqtt import MqttBridge, MqttSettings
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import WallClock

    sc = load_mission("missions/paper-section4.yaml")
    svc = FormationService(sc, ServiceOptions(), WallClock())
    bridge = MqttBridge(MqttSettings("127.0.0.1"), svc)
    client = SwallowingClient()

    async def main():
        task = asyncio.create_task(bridge._publish_loop(client))
        await client.inside.wait()
        task.cancel()  # once, as a TaskGroup does
        done, _ = await asyncio.wait({task}, timeout=2.0)
        assert client.swallowed == 1
        assert done, "the publish loop kept running after its cancellation was swallowed"
        assert task.cancelled()

    run(main())


def test_the_service_takes_unix_time_from_its_injected_clock():
    from gcs.mission import load_mission
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import ScaledClock

    class Wall:
        def now(self) -> float:
            return 100.0

        def unix(self) -> float:
            return 1.7e9

        async def sleep_until(self, t: float) -> None:
            await asyncio.sleep(0)

        async def sleep(self, d: float) -> None:
            await asyncio.sleep(0)

    sc = load_mission("missions/paper-section4.yaml")
    svc = FormationService(sc, ServiceOptions(), ScaledClock(3.0, wall=Wall()))
    assert svc.unix_time() == 1.7e9
    svc = FormationService(sc, ServiceOptions(), SimClock(0.01, wall=Wall()))  # type: ignore[arg-type]
    assert svc.unix_time() == 1.7e9


class RecordingClient:
    def __init__(self, clock) -> None:
        self.clock = clock
        self.times: list[float] = []

    async def publish(self, topic, payload, qos=0, retain=False):
        self.times.append(self.clock.now())


class SpinGuardClock(SimClock):
    """A SimClock that refuses a wait for a time already reached (a poll: in a loop that
    does not yield otherwise, a busy loop that never lets the clock advance)."""

    async def sleep_until(self, t: float) -> None:
        if self.step_at(t) <= self.step:
            raise RuntimeError(f"polled for t={t!r} at step {self.step}")
        await super().sleep_until(t)


def test_the_publish_loop_paces_on_a_stepped_clock_without_spinning():
    import math

    from gcs.mission import load_mission
    from gcs.service.mqtt import MqttBridge, MqttSettings
    from gcs.service.service import FormationService, ServiceOptions

    # a start step where t + 1 s falls a rounding error after the step it wakes at
    k0 = next(
        k for k in range(100_000) if math.ceil((k * 0.01 + 1.0) / 0.01 - 1e-9) * 0.01 < k * 0.01 + 1
    )
    clock = SpinGuardClock(0.01, step=k0)
    sc = load_mission("missions/paper-section4.yaml")
    svc = FormationService(sc, ServiceOptions(), clock)
    client = RecordingClient(clock)
    bridge = MqttBridge(MqttSettings("127.0.0.1"), svc)

    async def main():
        task = asyncio.create_task(bridge._publish_loop(client))
        for _ in range(2000):  # 20 s of sim time
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            clock.advance()
            if task.done():
                break
        task.cancel()
        await asyncio.wait({task})
        if not task.cancelled():
            raise task.exception()

    run(main())
    # the retained state once per second of the service clock (no telemetry yet)
    assert 19 <= len(client.times) <= 21
    assert np.all(np.diff(client.times) > 0.99 - 1e-9)


def test_log_lines_carry_mission_time():
    import logging

    from gcs.mission import load_mission
    from gcs.service.service import FormationService, MissionTimeFilter, ServiceOptions

    clock = SimClock(0.01, step=832_974)  # a clock reading far from any mission time
    svc = FormationService(load_mission("missions/paper-section4.yaml"), ServiceOptions(), clock)
    flt = MissionTimeFilter(svc)
    rec = logging.LogRecord("gcs", logging.INFO, __file__, 1, "x", None, None)
    flt.filter(rec)
    assert rec.mission_time == "T-"  # before takeover
    svc.tick.t0, svc.tick.tau0 = clock.now(), 5.0  # taken over now, resuming at mission time 5 s
    clock.advance(1234)
    flt.filter(rec)
    assert rec.mission_time == "T+17.34"
