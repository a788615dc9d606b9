"""The formation service over real UDP on loopback, with delays injected by the link
emulator: the issue's integration tests. Each flies SITL vehicles in the same process
through the emulator to the service and back.

The tests that compare numbers run in lockstep (the demo's default): the fleet steps only
when the service's setpoints for the step are in, so the result does not depend on the
machine's load, only the wall time does. The tests that fly against the wall clock
(``lockstep=False``, the service restart) assert only what holds on a loaded machine."""

from dataclasses import replace

import numpy as np
import pytest
from network_helpers import near_formation, run, section4

from gcs.core.scenario import with_overrides
from gcs.core.wire import MavlinkWire
from gcs.offline import simulate
from gcs.service.service import controller_options

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

SPEED = 3.0


def test_paper_delays_corrected_mode_converges(tmp_path):
    sc = with_overrides(near_formation(section4()), duration=60.0)
    res, emu = run(sc, run_dir=tmp_path)
    s = res.summary()
    assert s["formation_error_m"] < 0.05, s
    assert s["velocity_error_mps"] < 0.05, s
    assert s["violations"]["speed"] == 0
    # the telemetry really was delayed by the emulator: median age of tens of ms
    ages = [lk["age_p50_s"] for lk in res.extra["links"]]
    assert min(ages) > 0.01, ages
    assert all(lk["position_samples"] > 1000 for lk in res.extra["links"])
    down = [d for d in emu["directions"] if d["direction"] == "downlink"]
    assert len(down) == 6 and all(d["forwarded"] > 1000 for d in down)
    assert all(d["dropped_loss"] == 0 for d in down)
    # every frame in and out went to a .tlog that pymavlink reads
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    kinds: dict[str, int] = {}
    while (m := log.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    assert kinds["LOCAL_POSITION_NED"] > 6 * 1000
    assert kinds["SET_POSITION_TARGET_LOCAL_NED"] > 6 * 1000
    assert kinds["HEARTBEAT"] > 6 * 50


def _recording_fleet(states: dict, box: dict):
    """A probe that records the simulated fleet's true state after every step (keyed by
    the step) and keeps the engine and the service in ``box``."""
    import asyncio

    async def probe(engine, svc, clock):
        step = engine.step

        def recorded():
            out = step()
            states[engine.clock.step] = engine.fleet.state.copy()
            return out

        engine.step = recorded
        states[engine.clock.step] = engine.fleet.state.copy()
        box.update(engine=engine, service=svc)
        await asyncio.Event().wait()

    return probe


NO_RUNTIME_WARNINGS = pytest.mark.filterwarnings("error::RuntimeWarning:gcs")
"""NaN arithmetic in the service (e.g. on the tracks' -inf times before the first samples)
fails the lockstep comparisons."""


@NO_RUNTIME_WARNINGS
def test_zero_injected_delay_equals_the_offline_simulator_with_the_wire_modelled():
    """Lockstep, no emulator: the networked flight is the offline one to 1e-6 m once the
    offline run models the MAVLink path (float32 LOCAL_POSITION_NED and setpoints,
    gcs.core.wire) and starts where the fleet really was: its true state at takeover and
    its true past (the steps before it, which the first delayed reads see). The SITL's
    setpoint clamp (SIM_CLAMP_SP) and the service's altitude floor are off: the offline
    plant and law have neither. Measured: the series are equal bit for bit. 10 s of
    flight (1,000 lockstep steps, every delayed read and setpoint of the section-4
    start's hardest turns): the 20 s it flew before proved no more."""
    sc = replace(with_overrides(section4(), duration=10.0), min_altitude=0.0)
    states: dict[int, np.ndarray] = {}
    box: dict = {}
    res, _ = run(sc, _recording_fleet(states, box), emulate=False, fleet_params={"SIM_CLAMP_SP": 0})
    assert res.extra["lockstep"] and res.extra["lockstep_waits_expired"] == 0
    assert res.extra["fleet_lockstep_timeouts"] == 0
    assert res.extra["setpoint_guard"]["total"] == dict.fromkeys(
        ("non_finite", "speed", "climb", "altitude"), 0
    )
    assert res.summary()["skipped_ticks"] == 0
    dt = sc.dt
    k0 = round(res.extra["takeover_time_s"] / dt)
    homes = np.array(res.extra["homes_enu"])
    # the service's frame is the fleet's shifted by the homes as HOME_POSITION gives them
    shift = homes - box["engine"].fleet.home

    def true_state(k: int) -> np.ndarray:
        s = states[k].copy()
        s[:, :3] += shift
        return s

    past = np.stack([true_state(k0 - b) for b in range(12, 0, -1)])
    opts = controller_options(lockstep=True)
    wire = MavlinkWire(homes)
    off = simulate(replace(sc, initial_state=true_state(k0)), wire=wire, past=past, **opts)
    step = np.rint(res.times / dt).astype(int)
    keep = (step >= 0) & (step < off.times.size)
    assert res.times[keep][-1] > 9.0
    gap = np.abs(res.formation_error[keep] - off.formation_error[step[keep]])
    assert gap.max() < 1e-6, (gap.max(), res.times[keep][gap.argmax()])
    # every recorded telemetry state, and the fleet's true state at the end
    rec_step = np.rint(res.record_times / dt).astype(int)
    off_step = np.rint(off.record_times / dt).astype(int)
    both = np.intersect1d(rec_step, off_step)
    print(f"{both.size} recorded states compared")
    assert both.size > 75
    a = res.record_states[np.searchsorted(rec_step, both)]
    b = off.record_states[np.searchsorted(off_step, both)]
    assert np.abs(a - b).max() < 1e-6
    end = k0 + round(sc.duration / dt)
    plant = np.array(off.extra["plant_final_state"])
    assert np.abs(true_state(end) - plant).max() < 1e-6
    # what the run directory gives (takeover_state, takeover_past, homes_enu: telemetry,
    # not the truth) differs only by the float32 rounding of the takeover state itself
    told = simulate(
        replace(sc, initial_state=np.array(res.extra["takeover_state"])),
        wire=wire,
        past=np.array(res.extra["takeover_past"]),
        **opts,
    )
    told_gap = np.abs(res.formation_error[keep] - told.formation_error[step[keep]]).max()
    reach = float(np.abs(res.record_states[:, :, :3]).max()) + 200.0  # + the homes' spread
    resolution = float(np.finfo(np.float32).eps) * reach
    assert told_gap < 4 * resolution, (told_gap, resolution)
    # and the plain offline run (float64, straight-line past) is not within 1e-6 m: the
    # wire model is what makes the comparison exact
    plain = simulate(replace(sc, initial_state=np.array(res.extra["takeover_state"])), **opts)
    plain_gap = np.abs(res.formation_error[keep] - plain.formation_error[step[keep]]).max()
    assert 1e-6 < plain_gap < 4 * resolution, (plain_gap, resolution)


@NO_RUNTIME_WARNINGS
def test_two_lockstep_runs_with_emulated_delays_give_the_same_summary(tmp_path):
    """Delays (the mission's, in sim time) and all: summary.json is a function of the
    mission, not of the machine (wall-time fields aside), and so is every series."""
    import json

    from gcs.offline.outputs import write_run

    sc = with_overrides(near_formation(section4()), duration=15.0)
    runs = []
    for name in ("a", "b"):
        res, emu = run(sc, run_dir=tmp_path / name)
        write_run(res, tmp_path / name)  # what `gcs demo --out` writes
        s = json.loads((tmp_path / name / "summary.json").read_text())
        assert s["lockstep"] is True and s["achieved_speed"] > 0
        s.pop("wall_time_s"), s.pop("achieved_speed")
        runs.append((s, res, emu))
    (s1, r1, emu1), (s2, r2, _) = runs
    assert s1 == s2
    np.testing.assert_array_equal(r1.formation_error, r2.formation_error)
    np.testing.assert_array_equal(r1.record_states, r2.record_states)
    assert r1.extra["takeover_past"] == r2.extra["takeover_past"]
    down = [d for d in emu1["directions"] if d["direction"] == "downlink"]
    assert all(d["forwarded"] > 1000 for d in down)  # it really went through the emulator


def test_ten_times_the_delays_and_twenty_percent_loss_still_converge():
    sc = with_overrides(near_formation(section4()), duration=60.0)
    # lockstep, but samples used as they arrive: held to the 0.7 s delay bound, every
    # neighbour read would be 0.7 s old and the formation would not hold
    from network_helpers import stop_once_converged

    # ended once both errors are below half the asserted bounds, 60 s the ceiling
    async def probe(engine, svc, clock):
        await stop_once_converged(svc, clock, 0.25, 0.25)

    res, emu = run(sc, probe, delay_scale=10.0, loss=0.2, lockstep_hold=False)
    print(f"stopped at flight time {res.times[-1]:.1f} s")
    s = res.summary()
    assert s["formation_error_m"] < 0.5, s
    assert s["velocity_error_mps"] < 0.5, s
    loss = [lk["loss_fraction"] for lk in res.extra["links"]]
    assert 0.1 < np.mean(loss) < 0.3, loss
    dropped = sum(d["dropped_loss"] for d in emu["directions"])
    received = sum(d["received"] for d in emu["directions"])
    assert dropped / received == pytest.approx(0.2, abs=0.02)


def test_paper_mode_over_the_network_shows_the_offline_bias():
    sc = with_overrides(near_formation(section4()), duration=60.0, mode="paper")
    res, _ = run(sc, emulate=False)
    takeover = np.array(res.extra["takeover_state"])
    off = simulate(replace(sc, initial_state=takeover), "paper")
    net_final, off_final = res.formation_error[-1], off.formation_error[-1]
    assert off_final > 0.5  # the printed protocol's bias
    assert net_final == pytest.approx(off_final, rel=0.2)
    assert res.velocity_error[-1] == pytest.approx(off.velocity_error[-1], rel=0.2)


def test_a_cut_link_fails_safe_the_others_keep_formation_and_it_rejoins():
    from network_helpers import stop_once_converged, subset_formation_error

    from vehicle_sim.modes import Mode

    sc = with_overrides(near_formation(section4()), duration=90.0)
    r = sc.formations["arrowhead"]
    cut = 3  # vehicle id; its link is cut both ways for 10 s of sim time
    k = sc.vehicle_ids.index(cut)
    others = [i for i in range(sc.n) if i != k]
    seen = {}

    async def probe(engine, svc, clock):
        await clock.sleep_until(19.5)  # just before the outage [20, 30)
        seen["others_before"] = subset_formation_error(engine.fleet.state[:, :3], r, others)
        await clock.sleep_until(25.0)  # 5 s into it
        seen["mode_in_outage"] = Mode(int(engine.fleet.mode[k]))
        seen["others_in_outage"] = subset_formation_error(engine.fleet.state[:, :3], r, others)
        seen["cut_in_outage"] = subset_formation_error(engine.fleet.state[:, :3], r, range(6))
        await clock.sleep_until(45.0)
        seen["mode_after"] = Mode(int(engine.fleet.mode[k]))
        # the flight ends once the formation has recovered below the bound asserted at
        # the end (lockstep: at the same sim time, 71.5 s, on every machine) instead of
        # flying on to 90 s, the ceiling
        bound = 0.1 * seen["cut_in_outage"]
        seen["recovered_at"] = await stop_once_converged(svc, clock, 0.8 * bound)

    res, emu = run(sc, probe=probe, outages={cut: ((20.0, 30.0),)})
    print(f"recovered at sim time {seen.get('recovered_at')} s")
    assert seen["mode_in_outage"] == Mode.HOLD  # offboard loss: the fixed-wing loiters
    # the other five keep their formation on the remaining graph (still converging)
    assert seen["others_in_outage"] < min(2.0, seen["others_before"] + 0.2), seen
    assert seen["cut_in_outage"] > 20.0, seen  # it really left the formation
    assert seen["mode_after"] == Mode.OFFBOARD  # re-engaged once its link came back
    events = [e for e in res.extra["events"] if e.get("vehicle") == cut]
    assert [e["alive"] for e in events][:2] == [False, True]
    assert res.formation_error[-1] < 0.1 * seen["cut_in_outage"]
    dropped = [d["dropped_outage"] for d in emu["directions"] if d["link"] == k + 1]
    assert min(dropped) > 0


def test_the_service_restarted_mid_mission_reacquires_the_fleet_and_converges():
    import asyncio

    from network_helpers import free_port_block, stop_once_converged

    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock
    from vehicle_sim.engine import FleetConfig, SitlEngine
    from vehicle_sim.modes import Mode
    from vehicle_sim.server import SitlServer

    sc = with_overrides(near_formation(section4()), duration=60.0)
    base = free_port_block(sc.n)
    out = {}

    async def main():
        clock = SimClock(sc.dt, speed=SPEED)
        engine = SitlEngine(FleetConfig.from_scenario(sc), clock)
        server = SitlServer(engine, target=("127.0.0.1", base))
        opts = ServiceOptions(base_port=base, hold_on_exit=False)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run(), name="sitl")
            first = FormationService(sc, opts, clock)
            task = tg.create_task(first.run(), name="service-1")
            await clock.sleep_until(15.0)
            task.cancel()  # a crash: no HOLD is sent
            with __import__("contextlib").suppress(asyncio.CancelledError):
                await task
            out["error_at_crash"] = first.rec.latest().formation_error_m
            await clock.sleep(2.0)  # the fleet fails safe on its own
            out["modes_after_crash"] = {Mode(int(m)) for m in engine.fleet.mode}
            second = FormationService(sc, opts, clock)
            # ended once converged below half the asserted 0.5 m, 60 s the ceiling
            watch = tg.create_task(stop_once_converged(second, clock, 0.25), name="watch")
            out["result"] = await second.run()
            watch.cancel()
            server.stop()

    asyncio.run(main())
    assert out["modes_after_crash"] == {Mode.HOLD}
    res = out["result"]
    assert res.extra["takeover_time_s"] > 17.0  # the second service took over afresh
    print(f"converged at flight time {res.times[-1]:.1f} s")
    assert res.summary()["formation_error_m"] < 0.5
    assert res.formation_error.max() > res.formation_error[-1] * 5  # it had work to do


def test_signed_links_fly_and_unsigned_vehicles_are_refused(tmp_path):
    import os

    key = tmp_path / "fleet.key"
    key.write_bytes(os.urandom(32))
    key.chmod(0o600)
    sc = with_overrides(near_formation(section4()), duration=15.0)
    res, _ = run(sc, signing_key=key)
    assert res.summary()["formation_error_m"] < res.formation_error.max()
    for lk in res.extra["links"]:
        assert lk["decode"]["signed"] > 1000, lk["decode"]
        assert lk["decode"]["bad_signature"] == 0 and lk["decode"]["unsigned_rejected"] == 0

    # a service that requires signing does not take unsigned vehicles
    import asyncio

    from network_helpers import free_port_block

    from fcbase.errors import LinkTimeoutError
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock
    from vehicle_sim.engine import FleetConfig, SitlEngine
    from vehicle_sim.server import SitlServer

    base = free_port_block(sc.n)

    async def unsigned_fleet():
        clock = SimClock(sc.dt, speed=SPEED)
        server = SitlServer(
            SitlEngine(FleetConfig.from_scenario(sc), clock), target=("127.0.0.1", base)
        )
        svc = FormationService(
            sc, ServiceOptions(base_port=base, signing_key=key, connect_timeout=3.0), clock
        )
        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run(), name="sitl")
            try:
                await svc.run()
            finally:
                server.stop()
        return svc

    with pytest.raises(ExceptionGroup) as info:
        asyncio.run(unsigned_fleet())
    assert info.group_contains(LinkTimeoutError, match="not ready")


def test_cross_process_lockstep_matches_the_offline_simulator(tmp_path):
    """vehicle_sim --lockstep and gcs serve --lockstep as two processes: the service runs
    on the fleet's sim time (followed from its telemetry), so the result is the offline
    one whatever the load (float32 telemetry resolution aside)."""
    import json
    import os
    import subprocess
    import sys

    from network_helpers import free_port_block
    from process_helpers import unchecked_mission

    mission = unchecked_mission()  # the paper's mission; both start without its stability check
    base = free_port_block(6)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    fleet_cmd = [sys.executable, "-m", "vehicle_sim", "--mission", str(mission), "--lockstep"]
    fleet_cmd += ["--speed", "inf", "--target", f"127.0.0.1:{base}", "--param", "SIM_CLAMP_SP=0"]
    serve_cmd = [sys.executable, "-m", "gcs", "serve", "--mission", str(mission), "--lockstep"]
    serve_cmd += ["--base-port", str(base), "--duration", "10", "--run-dir", str(tmp_path)]
    serve_cmd += ["--no-speed-guard"]  # the plant has no setpoint clamp: the offline one
    fleet = subprocess.Popen(
        fleet_cmd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        serve = subprocess.run(
            serve_cmd,
            check=False,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        fleet.terminate()
        try:
            fleet.wait(timeout=10)
        except subprocess.TimeoutExpired:
            fleet.kill()
            fleet.wait()
    assert serve.returncode == 0, serve.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["lockstep"] is True and summary["skipped_ticks"] == 0
    assert summary["lockstep_waits_expired"] == 0
    assert "achieved speed" in serve.stdout
    details = json.loads((tmp_path / "details.json").read_text())
    sc = with_overrides(section4(), duration=10.0)
    off = simulate(replace(sc, initial_state=np.array(details["takeover_state"])))
    # float32 telemetry: its resolution at the distances flown in 10 s
    assert summary["formation_error_m"] == pytest.approx(off.formation_error[-1], abs=1e-4)
    assert summary["velocity_error_mps"] == pytest.approx(off.velocity_error[-1], abs=1e-4)


def test_a_wall_clock_demo_that_cannot_keep_up_says_so(caplog):
    """Without lockstep, at a speed no machine reaches in one Python process (1,500 ticks
    and fleet steps per wall second), the shortfall is reported, not hidden."""
    import logging

    sc = with_overrides(near_formation(section4()), duration=8.0)
    with caplog.at_level(logging.WARNING, logger="gcs.service"):
        res, _ = run(sc, lockstep=False, emulate=False, speed=15.0, connect_timeout=300.0)
    s = res.summary()
    assert s["lockstep"] is False and s["requested_speed"] == 15.0
    assert 0 < s["achieved_speed"] < 0.9 * 15.0
    # (the in-process demo's ticks run on the fleet's clock, which slows down instead of
    # skipping steps: the shortfall shows in achieved_speed, not in overruns)
    assert any("cannot keep up" in r.getMessage() for r in caplog.records)
