"""Every vehicle's own setpoint-loss timeout (gcs.service.failsafe_params): read before
takeover over real UDP from vehicle_sim, and again when a user changes it in flight; a
hostile PARAM_VALUE refused and counted; ArduCopter's GUID_TIMEOUT stop predicted.

The stop test is stepped (no sockets, no load): vehicle_sim's ArduCopter personality
takes the service's setpoints as encoded SET_POSITION_TARGET_LOCAL_NED frames, the
service is its control tick; a copter the service does not send to for longer than its
GUID_TIMEOUT stops in GUIDED (ArduPilot's ModeGuided zeroes its velocity target), and
the tick's prediction must follow it there.
"""

from __future__ import annotations

import asyncio
import math
import socket
from dataclasses import replace

import numpy as np
import pytest
from network_helpers import near_formation, run, section4

from gcs.core.metrics import ViolationCounter
from gcs.core.scenario import with_overrides
from gcs.core.tracks import TrackStore
from gcs.service.dialect import copter_fields
from gcs.service.failsafe_params import TIMEOUT_PARAMS, FailsafeTimeouts
from gcs.service.link import GCS_COMPID, GCS_SYSID, VehicleLink
from gcs.service.tick import ControlTick
from protocol.clock import SimClock
from protocol.codec import Decoder, Encoder
from protocol.dialect import COPTER_VELOCITY_MASK, Dialect
from protocol.enums import MavParamType
from protocol.geo import LocalFrame
from protocol.messages import (
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetPositionTargetLocalNed,
)
from protocol.udp import Datagram
from vehicle_sim.engine import FleetConfig, SitlEngine

USER = (254, 190)
"""A second ground station's system and component id (a user at QGroundControl)."""


# -- hostile values ------------------------------------------------------------------
class _NullEndpoint:
    def send(self, data: bytes) -> int:
        return 1


def _link_with_timeouts(dialect: Dialect):
    clock = SimClock(0.01)
    link = VehicleLink(
        0,
        7,
        _NullEndpoint(),  # type: ignore[arg-type]
        Encoder(GCS_SYSID, GCS_COMPID),
        LocalFrame(47.0, 8.0, 400.0),
        clock,
        lambda *a: None,
    )
    changed: list[np.ndarray] = []
    ft = FailsafeTimeouts(1, lambda i: dialect, lambda f: changed.append(f.offboard_loss.copy()))
    link.on_param = ft.accept
    return link, ft, changed


def _param_value(name: str, value: float, ptype: int = MavParamType.REAL32, compid: int = 1):
    msg = ParamValue(
        param_id=name, param_value=value, param_type=ptype, param_count=1, param_index=0
    )
    return Datagram(0, Encoder(7, compid).encode(msg), ("127.0.0.1", 5760))


def test_a_hostile_param_value_is_refused_counted_and_the_value_in_use_stays():
    """PARAM_VALUEs of COM_OF_LOSS_T through the link's receive path (encoded frames): NaN,
    infinity, 1e9 s, −1 s and an INT32 one are refused and counted by kind, the value in
    use stays (the default, then the last good one); a good one is taken, another
    parameter's or another component's PARAM_VALUE is not a timeout at all."""
    link, ft, changed = _link_with_timeouts(Dialect.PX4)
    p = TIMEOUT_PARAMS[Dialect.PX4]
    for v in (math.nan, math.inf, 1e9, -1.0):
        link.handle(_param_value(p.name, v))
    link.handle(_param_value(p.name, 1.0, MavParamType.INT32))
    assert ft.refused == {"type": 1, "not-finite": 2, "range": 2}
    assert ft.offboard_loss[0] == p.default and not ft.known[0] and not changed
    link.handle(_param_value(p.name, 1.25))
    assert ft.offboard_loss[0] == 1.25 and ft.known[0] and ft.updates == 1
    link.handle(_param_value(p.name, 61.0))  # PX4's @max is 60 s
    link.handle(_param_value("COM_RC_LOSS_T", 9.0))  # another parameter: not ours
    link.handle(_param_value(p.name, 3.0, compid=191))  # not the autopilot's
    assert ft.offboard_loss[0] == 1.25 and ft.updates == 1
    assert ft.refused == {"type": 1, "not-finite": 2, "range": 3}
    assert [c.tolist() for c in changed] == [[1.25]]


def test_a_timeout_shorter_than_the_setpoint_interval_is_taken_and_explained(caplog):
    """COM_OF_LOSS_T 0.01 s against a 0.02 s setpoint interval: in PX4's range, so it is
    the value in use (the tick predicts the failsafe between setpoints), and the log says
    why the vehicle will fail safe and what to raise: once per vehicle and value, not for
    a value at or above the interval."""
    p = TIMEOUT_PARAMS[Dialect.PX4]
    ft = FailsafeTimeouts(2, lambda i: Dialect.PX4, ids=[7, 8], interval=0.02)

    def told(i: int, v: float) -> bool:
        msg = ParamValue(
            param_id=p.name,
            param_value=v,
            param_type=MavParamType.REAL32,
            param_count=1,
            param_index=0,
        )
        return ft.accept(i, msg)

    with caplog.at_level("WARNING", logger="gcs.service"):
        assert told(0, 0.01) and told(0, 0.01) and told(1, 0.02) and told(1, 0.5)
    warned = [r.getMessage() for r in caplog.records if "setpoint interval" in r.getMessage()]
    assert len(warned) == 1, warned
    assert "vehicle 7: COM_OF_LOSS_T = 0.01 s" in warned[0] and "0.02 s" in warned[0]
    assert ft.offboard_loss.tolist() == [0.01, 0.5] and ft.known.all()
    with caplog.at_level("WARNING", logger="gcs.service"):
        assert told(0, 0.005)  # another short value: said again
    assert sum("setpoint interval" in r.getMessage() for r in caplog.records) == 2


def test_guid_timeout_is_checked_against_arducopters_range():
    """GUID_TIMEOUT: ArduCopter's @Range 0.1 5 s; PX4's name means nothing to a Copter."""
    link, ft, _ = _link_with_timeouts(Dialect.ARDUCOPTER)
    for v in (0.05, 5.5, math.nan):
        link.handle(_param_value("GUID_TIMEOUT", v))
    link.handle(_param_value("COM_OF_LOSS_T", 1.0))
    assert ft.refused == {"type": 0, "not-finite": 1, "range": 2} and not ft.known[0]
    link.handle(_param_value("GUID_TIMEOUT", 0.1))
    assert ft.guided_timeout[0] == float(np.float32(0.1)) and ft.known[0]  # as sent


# -- ArduCopter's guided-timeout stop --------------------------------------------------
def fly_copters_with_gap(guid: float, gap_from: float, gap_for: float, until: float, model: bool):
    """ArduCopters (vehicle_sim's personality, the multicopter plant) fly the paper's
    mission started near its formation; vehicle 1's GUID_TIMEOUT is ``guid`` s, set and
    read back by parameter messages; the tick sends it nothing from ``gap_from`` for
    ``gap_for`` s (the others fly on). Telemetry reaches the tick 2 steps late, setpoints
    the vehicles 2 steps late. ``model``: the tick predicts guided-timeout stops.
    Returns (vehicle 1's largest prediction error over the gap (position m, velocity
    m/s), its speeds at the gap's start and end, whether the vehicle timed out, the violations after
    the gap, the tick)."""
    sc = replace(with_overrides(near_formation(section4()), duration=until), profile="multicopter")
    n, dt = sc.n, sc.dt
    # no setpoint clamp: the mission's 10 m/s speed floor is no Copter's (its stop is v_c 0)
    cfg = FleetConfig.from_scenario(sc, autopilots=("ardupilot",) * n, params={"SIM_CLAMP_SP": 0})
    eng = SitlEngine(cfg)
    fleet, pers = eng.fleet, eng.personality
    assert pers is not None
    sysid = [int(s) for s in eng.surface.sysids]
    user = Encoder(*USER)
    tracks = TrackStore(n)
    tick = ControlTick(sc, tracks, [], lockstep=False)
    ft = FailsafeTimeouts(
        n,
        lambda i: Dialect.ARDUCOPTER,
        lambda f: tick.set_failsafe_timeouts(f.offboard_loss, f.guided_timeout),
    )
    dec = Decoder()
    eng.receive_from(1, user.encode(ParamSet(target_system=sysid[1], target_component=1,
                     param_id="GUID_TIMEOUT", param_value=guid, param_type=9)), "user")  # fmt: skip
    for k in range(n):
        ask = ParamRequestRead(
            target_system=sysid[k], target_component=1, param_id="GUID_TIMEOUT", param_index=-1
        )
        for data in eng.receive_from(k, user.encode(ask), "user").replies:
            for m in dec.decode(data):
                assert ft.accept(k, m)
    assert ft.known.all() and ft.guided_timeout[1] == float(np.float32(guid))  # as sent
    home_up = np.zeros(n)
    copters = np.ones(n, dtype=bool)
    for k in range(n):
        pers.set_mode(k, 4.0)  # GUIDED
        tick.engage_accepted(k, 0.0)
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    k0, k1 = round(gap_from / dt), round((gap_from + gap_for) / dt)
    samples: list = []
    uplink: list[list[tuple[int, bytes]]] = [[], []]
    err = np.zeros(2)
    speed: list[float] = []
    timed_out = False
    after = ViolationCounter(sc.limits, dt)
    taken = False
    for k in range(round(until / dt)):
        t = k * dt
        samples.append((t, fleet.state.copy()))
        while samples and samples[0][0] <= t - 2 * dt + 1e-9:
            ts, got = samples.pop(0)
            for i in range(n):
                tracks.add(i, ts, got[i])
        if model:
            tick.guided_timeouts(t, copters)
        if not taken:
            refs = tick.hold(t)
            if t >= 1.0:
                tick.take_over(t, 0.0)
                taken = True
        else:
            refs = tick.step(t, np.ones(n, dtype=bool))
        send = np.ones(n, dtype=bool)
        send[1] = not k0 <= k < k1
        out, ok = tick.guarded(t, refs, home_up, send)
        f = copter_fields(out, tick.form.climb_rates(out, tick.at))
        frames = []
        for i in np.flatnonzero(ok & send).tolist():
            msg = SetPositionTargetLocalNed(
                target_system=sysid[i], target_component=1, coordinate_frame=f["coordinate_frame"],
                type_mask=COPTER_VELOCITY_MASK, vx=float(f["vx"][i]), vy=float(f["vy"][i]),
                vz=float(f["vz"][i]),
            )  # fmt: skip
            frames.append((i, gcs.encode(msg)))
        uplink.append(frames)
        if k0 <= k < k1 + 2:
            x = tick.predict(t)
            err = np.maximum(err, [np.abs(x[1, :3] - fleet.state[1, :3]).max(),
                                   np.abs(x[1, 3:] - fleet.state[1, 3:]).max()])  # fmt: skip
        for i, data in uplink.pop(0):
            eng.receive_from(i, data, "gcs")
        prev = fleet.state.copy()
        eng.step()
        timed_out |= bool(pers.timed_out[1])
        if k in (k0, k1):
            speed.append(float(np.hypot(*fleet.state[1, 3:5])))
        if k > k1 + 2:
            after.update_pairs(prev[1:2], fleet.state[1:2], np.full(1, dt))
    return err, speed, timed_out, after, tick


@pytest.mark.timeout(120)
def test_an_arducopter_that_got_no_setpoint_for_its_guid_timeout_is_predicted_stopped():
    """Vehicle 1 (GUID_TIMEOUT 1.255 s, read from it) gets no setpoint for 2.5 s: it stops
    in GUIDED (its velocity target zero) and the tick predicts it there, to rounding, from
    the step it stopped at on; it follows again once setpoints resume, within every limit.
    Without the stop in the prediction the tick had it fly its last setpoint on from
    every sample: 0.4 m/s off (the plant's τ_v is 10 s; a real Copter's is shorter)."""
    err, speed, timed_out, after, tick = fly_copters_with_gap(1.255, 3.0, 2.5, 7.5, True)
    assert timed_out
    # it really stopped: the plant's τ_v is 10 s, so 1.2 s after the stop it is ~12 %
    # slower (flying its last setpoint on it would have kept its speed)
    assert speed[1] < 0.92 * speed[0], speed
    assert tick.guided_stops == 1
    (ev,) = [e for e in tick.events if e["event"] == "guided-timeout"]
    assert ev["vehicles"] == [tick.scenario.vehicle_ids[1]]
    assert err[0] < 1e-6 and err[1] < 1e-6, err
    assert tick.engaged.all()
    assert after.counts == dict.fromkeys(after.counts, 0), after.worst
    err0, _, _, _, tick0 = fly_copters_with_gap(1.255, 3.0, 2.5, 5.6, False)
    assert tick0.guided_stops == 0
    assert err0[1] > 0.2, err0


# -- over UDP with vehicle_sim ---------------------------------------------------------
async def _user_param_set(addr, sysid: int, name: str, value: float) -> None:
    """A second ground station sets ``name`` on the vehicle at ``addr`` (UDP)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        msg = ParamSet(
            target_system=sysid, target_component=1, param_id=name, param_value=value,
            param_type=MavParamType.REAL32,
        )  # fmt: skip
        sock.sendto(Encoder(*USER).encode(msg), addr)
    finally:
        sock.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_service_reads_every_vehicles_timeout_before_takeover_and_when_it_changes():
    """A mixed PX4 + ArduCopter fleet over UDP on loopback (lockstep): vehicle 0
    (PX4) has COM_OF_LOSS_T 1.5 s, vehicle 1 (ArduCopter) GUID_TIMEOUT 1.255 s, the
    others their defaults; the service has them all before takeover, the tick flies with
    them, and when a user sets vehicle 2's COM_OF_LOSS_T to 1.0 s in flight (from another
    ground station) the vehicle's PARAM_VALUE brings it to the tick too."""
    sc = replace(with_overrides(near_formation(section4()), duration=4.0), profile="multicopter")
    seen: dict = {}

    async def probe(engine, svc, clock):
        assert engine.fleet.params.set(0, "COM_OF_LOSS_T", 1.5) is None
        ok = engine.receive_from(1, Encoder(*USER).encode(ParamSet(
            target_system=int(engine.surface.sysids[1]), target_component=1,
            param_id="GUID_TIMEOUT", param_value=1.255, param_type=9)), "user")  # fmt: skip
        assert ok.messages == 1
        while svc.t0 is None:
            await clock.sleep(0.05)
        seen["at_takeover"] = svc.tick.offboard_loss.copy(), svc.tick.guided_timeout.copy()
        seen["known"] = svc.timeouts.known.copy()
        lk = svc.fleet.links[2]
        await _user_param_set(lk.peer, lk.expected_sysid, "COM_OF_LOSS_T", 1.0)
        for _ in range(100):
            if svc.tick.offboard_loss[2] == 1.0:
                break
            await clock.sleep(0.05)
        seen["later"] = svc.tick.offboard_loss.copy()

    res, _ = run(sc, probe, emulate=False, autopilot="mixed")
    loss, guid = seen["at_takeover"]
    n = sc.n
    assert seen["known"].all()
    px4 = np.arange(n) % 2 == 0
    np.testing.assert_array_equal(loss[px4], [1.5] + [0.5] * (int(px4.sum()) - 1))
    g = float(np.float32(1.255))  # as it crossed the wire
    np.testing.assert_array_equal(guid[~px4], [g] + [3.0] * (int((~px4).sum()) - 1))
    assert seen["later"][2] == 1.0 and seen["later"][0] == 1.5
    ft = res.extra["failsafe_timeouts"]
    assert ft["refused"] == {"type": 0, "not-finite": 0, "range": 0}
    assert ft["updates"] >= n + 1
    assert res.extra["offboard_losses"] == 0 and res.extra["guided_timeout_stops"] == 0


def test_a_vehicle_that_does_not_answer_keeps_the_default_and_takeover_is_not_held_up():
    """fetch() asks retries + 1 times and waits at most ``timeout`` after each: a vehicle
    that never answers costs that bound once, and keeps the default."""

    class Silent:
        expected_sysid = 9

        def __init__(self) -> None:
            self.sent: list = []

        def send(self, msg) -> None:
            self.sent.append(msg)

    async def go():
        clock = SimClock(0.01, speed=math.inf)

        async def stepper():  # the simulation's owner: one step per turn of the loop
            while True:
                clock.advance()
                await asyncio.sleep(0)

        ft = FailsafeTimeouts(1, lambda i: Dialect.PX4)
        t0 = clock.now()
        steps = asyncio.create_task(stepper())
        try:
            missing = await asyncio.wait_for(ft.fetch([silent], clock, 0.25, 3), 10.0)
        finally:
            steps.cancel()
        return missing, clock.now() - t0, ft

    silent = Silent()
    missing, took, ft = asyncio.run(go())
    assert missing.tolist() == [0] and ft.offboard_loss[0] == 0.5 and not ft.known[0]
    assert len(silent.sent) == 4 and all(m.param_id == "COM_OF_LOSS_T" for m in silent.sent)
    assert 1.0 - 1e-9 <= took < 1.25  # 4 waits of 0.25 s (and the loop's turns to wake)
