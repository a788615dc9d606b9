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
from gcs.service.tick import ControlTick
from protocol.enums import MavResult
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
):
    """Fly the paper's mission (started near its formation) with vehicle_sim's fleet and
    the service's tick, no ticks (no setpoints) between ``stall_from`` and
    ``stall_from + stall_for`` (s); telemetry reaches the tick ``down`` steps after it
    was taken, setpoints reach the vehicles ``up`` steps after they were sent. Returns
    (violations after the stall, failsafes, the times each vehicle was back in OFFBOARD,
    the tick)."""
    base = section4() if seed is None else near_formation(section4(), seed=seed)
    sc = with_overrides(base, duration=until)
    n, dt = sc.n, sc.dt
    eng = SitlEngine(FleetConfig.from_scenario(sc))
    fleet, ap = eng.fleet, eng.autopilot
    tracks = TrackStore(n)
    tick = ControlTick(sc, tracks, [], lockstep=False)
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
