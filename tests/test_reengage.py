"""Re-engaging OFFBOARD after an offboard-loss failsafe (issue 9.2): the service stops
sending for longer than the vehicles' COM_OF_LOSS_T (a stalled process), the simulated
PX4 autopilots fail safe to HOLD (a fixed-wing loiters), the service resumes, sees them
out of OFFBOARD and re-engages. Every setpoint must keep every limit when it takes
effect, the first ones after re-engaging included: the limits are counted on the
vehicles' true states after the re-engagement (gcs.core.metrics.ViolationCounter, as
details.json counts them).

No sockets and no load: the vehicles are vehicle_sim's own fleet and autopilot
(:class:`vehicle_sim.engine.SitlEngine`, stepped), the service is its control tick
(:class:`gcs.service.tick.ControlTick` on the wall-clock law) with the service's mode
bookkeeping; the stall is injected (ticks skipped), so the run is the same on any machine.
"""

from __future__ import annotations

import numpy as np
import pytest
from network_helpers import near_formation, section4

from gcs.core.metrics import ViolationCounter
from gcs.core.scenario import with_overrides
from gcs.core.tracks import TrackStore
from gcs.service.failsafe_params import FailsafeTimeouts
from gcs.service.tick import ControlTick
from protocol.dialect import Dialect
from protocol.enums import MavResult
from protocol.messages import ParamRequestRead
from vehicle_sim.autopilot import Setpoint
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Mode, SpKind

pytestmark = [pytest.mark.timeout(120)]

HEARTBEAT_PERIOD = 1.0
"""s: the simulated vehicles' HEARTBEAT rate (vehicle_sim.telemetry): the service sees a
mode change up to a second late."""


def fly_with_stall(
    stall_from: float,
    stall_for: float,
    until: float,
    seed: int | None = 1,
    down: int = 2,
    up: int = 2,
    setup=None,
    watch=None,
):
    """Fly the paper's mission (started near its formation) with vehicle_sim's fleet and
    the service's tick, no ticks (no setpoints) between ``stall_from`` and
    ``stall_from + stall_for`` (s); telemetry reaches the tick ``down`` steps after it
    was taken, setpoints reach the vehicles ``up`` steps after they were sent. Returns
    (violations after the stall, failsafes, the times each vehicle was back in OFFBOARD,
    the tick). ``setup(engine, tick)``: called once both exist (per-vehicle parameters);
    ``watch(k, t, tick, fleet)``: after every tick (at step k, step time t), before the
    fleet steps."""
    base = section4() if seed is None else near_formation(section4(), seed=seed)
    sc = with_overrides(base, duration=until)
    n, dt = sc.n, sc.dt
    eng = SitlEngine(FleetConfig.from_scenario(sc))
    fleet, ap = eng.fleet, eng.autopilot
    tracks = TrackStore(n)
    tick = ControlTick(sc, tracks, [], lockstep=False)
    if setup is not None:
        setup(eng, tick)
    home_up = np.zeros(n)  # the fleet's ENU frame is the mission's (homes at z = 0)
    alive = np.ones(n, dtype=bool)
    seen_mode = fleet.mode.copy()  # the modes of the vehicles' last HEARTBEATs
    hb_phase = (np.arange(n) * 0.137) % HEARTBEAT_PERIOD
    next_hb = hb_phase.copy()
    heard = np.full(n, -np.inf)
    after = ViolationCounter(sc.limits, dt)
    failsafes = 0
    back = np.full(n, np.inf)
    stall_end = stall_from + stall_for
    k0, k1 = round(stall_from / dt), round(stall_end / dt)
    taken = False
    steps = round(until / dt)

    samples: list[np.ndarray] = []  # the downlink, oldest first
    uplink: list[list[tuple[int, Setpoint]]] = [[] for _ in range(up)]

    def send(t: float, refs: np.ndarray) -> None:
        out, ok = tick.guarded(t, refs, home_up, alive)
        _, vert = tick.wire(out, np.arange(n), home_up)
        sps = []
        for i in np.flatnonzero(ok).tolist():
            vel = (float(out[i, 0]), float(out[i, 1]), float(-vert["vz"][i]))
            sps.append((i, Setpoint(SpKind.VELOCITY, vel=vel)))
        uplink.append(sps)
        # as FormationService._send_refs: the HEARTBEATs' modes, then OFFBOARD asked of
        # every vehicle not believed in it (accepted at once: no command latency here)
        tick.note_modes(t, seen_mode == Mode.OFFBOARD, heard)
        for i in np.flatnonzero(~tick.engaged).tolist():
            if ap.set_mode(i, Mode.OFFBOARD) == MavResult.ACCEPTED:
                tick.engage_accepted(i, t)

    for k in range(steps):
        t = k * dt
        samples.append((t, fleet.state.copy()))
        # a stalled process reads nothing; it wakes for its tick before it drains the
        # telemetry that queued meanwhile (the first tick after it predicts from a sample
        # taken before the stall)
        if not k0 <= k <= k1:
            while samples and samples[0][0] <= t - down * dt + 1e-9:
                ts, got = samples.pop(0)
                for i in range(n):
                    tracks.add(i, ts, got[i])
        before = fleet.mode == Mode.OFFBOARD
        hb = t + 1e-9 >= next_hb
        seen_mode[hb] = fleet.mode[hb]
        heard[hb] = t
        next_hb[hb] += HEARTBEAT_PERIOD
        if k0 <= k < k1:
            uplink.append([])  # nothing goes out
        else:
            tick.offboard_timeouts(t)  # as FormationService._tick
            if not taken:
                refs = tick.hold(t)
                send(t, refs)
                if (seen_mode == Mode.OFFBOARD).all() and t >= 1.0:
                    tick.take_over(t, 0.0)
                    taken = True
            else:
                send(t, tick.step(t, alive))
            if watch is not None:
                watch(k, t, tick, fleet)
        for i, sp in uplink.pop(0) if len(uplink) > up else ():
            ap.apply_setpoint(i, sp)
        was_offboard = fleet.mode == Mode.OFFBOARD
        prev = fleet.state.copy()
        eng.step()
        now_offboard = fleet.mode == Mode.OFFBOARD
        failsafes += int((was_offboard & ~now_offboard).sum())
        back = np.where(~before & now_offboard & (k >= k1), np.minimum(back, t), back)
        # the limits on the true states, for steps the vehicles fly in OFFBOARD after the
        # stall (their own HOLD guidance is theirs, not the service's)
        live = was_offboard & now_offboard & (k >= k1)
        if live.any():
            after.update_pairs(prev[live], fleet.state[live], np.full(int(live.sum()), dt))
    return after, failsafes, back, tick


@pytest.mark.parametrize(
    ("stall_from", "stall_for", "down", "up"),
    [(5.0, 0.8, 3, 8), (4.0, 1.5, 4, 4)],
    ids=["0.8s-stall-uplink-8-steps", "1.5s-stall-4-steps-each-way"],
)
def test_after_an_offboard_loss_failsafe_the_re_engagement_keeps_every_limit(
    stall_from, stall_for, down, up
):
    """A stall in the paper's mission (climbs at the limit, 5 g turns) longer than
    COM_OF_LOSS_T (0.5 s): every vehicle fails safe to its loiter and is re-engaged;
    from then on no limit is exceeded on the true states. Before the fix the service
    predicted the loitering vehicles as if they had flown its setpoints (and, until their
    next HEARTBEAT, as still in OFFBOARD): 11 climb-acceleration exceedances (worst
    68 % over) in the first case, one heading-rate exceedance (1.4 % over) in the
    second."""
    after, failsafes, back, tick = fly_with_stall(stall_from, stall_for, 9.0, None, down, up)
    n = section4().n
    assert failsafes == n  # the stall did trip every vehicle's failsafe
    assert tick.offboard_lost == n  # and the service knew at its first tick after it
    assert np.all(np.isfinite(back))  # every one was re-engaged
    assert after.counts == dict.fromkeys(after.counts, 0), after.worst


def test_a_setpoint_gap_fails_safe_only_the_vehicles_with_an_offboard_loss_failsafe():
    """PX4 leaves OFFBOARD when setpoints stop for COM_OF_LOSS_T; ArduPilot stays in GUIDED
    (ArduCopter stops after GUID_TIMEOUT, ArduPlane flies on), so a gap must not make the
    tick predict an ArduPilot vehicle as holding: only the vehicles ``applies`` names are
    found failed safe (the service passes FleetLinks.offboard_loss_applies())."""
    _, _, _, tick = fly_with_stall(stall_from=10.0, stall_for=0.0, until=6.0)
    assert tick.engaged.all()
    t = float(np.nanmax(tick.last_sent)) + 2 * tick.offboard_loss  # a long gap, all sent to
    applies = np.arange(tick.n) % 2 == 0  # PX4 on even rows, ArduPilot on odd ones
    assert tick.offboard_timeouts(t, applies) == int(applies.sum())
    np.testing.assert_array_equal(tick.engaged, ~applies)


def told_timeouts(loss_t: np.ndarray, tell: bool = True):
    """A ``setup`` for :func:`fly_with_stall`: vehicle k's COM_OF_LOSS_T is ``loss_t[k]``
    (s) in its autopilot, and (``tell``) the tick knows it as the service learns it: the
    vehicle's own PARAM_VALUE answer to a PARAM_REQUEST_READ, through
    :class:`gcs.service.failsafe_params.FailsafeTimeouts`."""

    def setup(eng: SitlEngine, tick: ControlTick) -> None:
        ft = FailsafeTimeouts(
            tick.n,
            lambda i: Dialect.PX4,
            lambda f: tick.set_failsafe_timeouts(f.offboard_loss, f.guided_timeout),
        )
        s = eng.surface
        for k, v in enumerate(loss_t.tolist()):
            assert eng.fleet.params.set(k, "COM_OF_LOSS_T", v) is None
            ask = ParamRequestRead(
                target_system=int(s.sysids[k]),
                target_component=1,
                param_id="COM_OF_LOSS_T",
                param_index=-1,
            )
            (answer,) = s.handle(k, ask)
            if tell:
                assert ft.accept(k, answer)

    return setup


def fly_mixed_loss_t(tell: bool):
    """The paper's mission with COM_OF_LOSS_T 0.5 s on even rows and 1.5 s on odd ones
    (a common PX4 setting is 1 s), a 1 s stall from 4 s; the tick told the values or not.
    Returns (fly_with_stall's four, the 0.5 s rows, what the tick believed and how far its
    prediction was off per vehicle at its first tick with fresh telemetry after the
    stall)."""
    n = section4().n
    loss_t = np.where(np.arange(n) % 2 == 0, 0.5, 1.5)
    stall_from, stall_for, dt = 4.0, 1.0, section4().dt
    k_after = round((stall_from + stall_for) / dt) + 1  # the backlog drained: fresh samples
    seen: dict = {}

    def watch(k, t, tick, fleet):
        if k == k_after:
            seen["following"] = tick.follow.now.copy()
            pred = tick.predict(t)
            seen["pos_err"] = np.abs(pred[:, :3] - fleet.state[:, :3]).max(axis=1)
            seen["vel_err"] = np.abs(pred[:, 3:] - fleet.state[:, 3:]).max(axis=1)

    got = fly_with_stall(
        stall_from, stall_for, 7.0 if tell else 5.2, None, 3, 3, told_timeouts(loss_t, tell), watch
    )
    return (*got, loss_t < 1.0, seen)


def test_each_vehicle_fails_safe_after_its_own_com_of_loss_t():
    """Vehicles with COM_OF_LOSS_T 0.5 s and 1.5 s in one fleet, a 1 s stall: only the
    0.5 s ones fail safe; the tick, told every vehicle's value, predicts exactly those in
    HOLD and the others flying their last setpoint on (to rounding), re-engages the ones
    that left OFFBOARD, and no limit is exceeded after the stall. Not told (one 0.5 s
    for the fleet, as before), it takes every vehicle for failed safe and predicts the
    1.5 s ones in a HOLD they are not in: 0.7 to 1.2 m/s off at its first tick with fresh
    telemetry (where the told tick is off by rounding)."""
    after, failsafes, back, tick, short, seen = fly_mixed_loss_t(tell=True)
    n = tick.n
    np.testing.assert_array_equal(tick.offboard_loss, np.where(short, 0.5, 1.5))
    assert failsafes == int(short.sum())
    assert tick.offboard_lost == int(short.sum())
    lost = [e for e in tick.events if e["event"] == "offboard-timeout"]
    ids = np.array(tick.scenario.vehicle_ids)
    assert [sorted(e["vehicles"]) for e in lost] == [sorted(ids[short].tolist())]
    np.testing.assert_array_equal(seen["following"], ~short)
    # flying on: the replay of the setpoints sent; in HOLD: the HOLD model (a loiter
    # entered from the state the failsafe began at), within a metre per second
    assert seen["pos_err"][~short].max() < 1e-6 and seen["vel_err"][~short].max() < 1e-6, seen
    assert seen["pos_err"][short].max() < 0.05 and seen["vel_err"][short].max() < 1.0, seen
    assert np.all(np.isfinite(back[short])) and np.all(np.isinf(back[~short]))
    assert tick.engaged.all()
    assert after.counts == dict.fromkeys(after.counts, 0), after.worst
    _, failsafes0, _, tick0, _, seen0 = fly_mixed_loss_t(tell=False)
    assert failsafes0 == int(short.sum()) and tick0.offboard_lost == n
    (lost0,) = [e for e in tick0.events if e["event"] == "offboard-timeout"]
    assert sorted(lost0["vehicles"]) == sorted(ids.tolist())
    assert seen0["vel_err"][~short].min() > 0.5, seen0
