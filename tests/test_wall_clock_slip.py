"""Wall-clock flight on a loaded machine (issue 9.2): climb-rate setpoints stay feasible
however long they are held, their robust set covers a start slipped by up to the slack,
the replay models what the vehicle does with them, and a closed loop whose setpoints take
effect up to 20 steps late or early keeps every limit (gcs.core.climbrate, gcs.core.robust).
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fcbase.units import G0
from gcs.core.climbrate import (
    WALL_CLOCK_SLIP,
    SetpointForm,
    climb_gain,
    robust_climb,
    steady_offsets,
    wall_clock_slip,
)
from gcs.core.controller import MAX_CLIMB_RATE_SLACK, FormationController
from gcs.core.history import History
from gcs.core.metrics import ViolationCounter
from gcs.core.model import discretise, step
from gcs.core.predict import Predictor, RefsHistory, replay
from gcs.core.scenario import Limits
from vehicle_sim.guidance import climb_ref

DT = 0.01
REL = 1e-9
PAPER = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)


def vehicle_climb_step(state, vz, disc, tau_z, tau_zdot):
    """What the simulated autopilot does with a climb-rate setpoint (vehicle_sim.fleet:
    z_c = climb_ref(z, v_z)); horizontal references hold the velocity."""
    refs = np.column_stack(
        [state[:, 3], state[:, 4], climb_ref(state[:, 2], vz, tau_z, tau_zdot, DT)]
    )
    return step(state, refs, disc)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(
    st.floats(2, 30),
    st.floats(2.0, 8.0),
    st.sampled_from([(0.3, 0.3), (0.5, 0.4), (0.2, 0.6)]),
    st.integers(1, 25),
    st.integers(0, 2**31 - 1),
)
def test_a_robust_climb_rate_setpoint_keeps_the_limits_from_any_slipped_start_however_long_held(
    zd_lim, zdd_lim, taus, slip, seed
):
    tau_z, tau_zd = taus
    lim = Limits(10, 600, -50, 50, -1.5, 1.5, -zd_lim, zd_lim, -zdd_lim, zdd_lim)
    n = 16
    rng = np.random.default_rng(seed)
    disc = discretise(10.0, tau_z, tau_zd, DT, n)
    zdot = rng.uniform(-zd_lim, zd_lim, n)
    d_des = rng.normal(0, 3 * zd_lim * tau_z / tau_zd, n)
    d, _, fb = robust_climb(zdot, d_des, lim, disc, DT, slip, tau_z / tau_zd)
    assert fb.mean() <= 0.25  # empty only with a tight z̈ band and a long slip
    good = ~fb
    c = climb_gain(tau_z, tau_zd, DT)
    # where the vehicle can be when it first applies it: ż moved by ≤ slip·|z̈|max·Δt
    reach = slip * zdd_lim * DT
    for frac in (-1.0, -0.5, -0.1, 0.0, 0.3, 1.0):
        zs = np.clip(zdot + frac * reach, -zd_lim, zd_lim)
        state = np.zeros((n, 6))
        state[:, 2] = 100.0
        state[:, 3] = 20.0
        state[:, 5] = zs
        for _ in range(400):  # 4 s held: the contraction keeps every step inside
            nxt = vehicle_climb_step(state, d / c, disc, tau_z, tau_zd)
            zdd = (nxt[:, 5] - state[:, 5]) / DT
            assert np.all(zdd[good] <= zdd_lim * (1 + REL) + 1e-12)
            assert np.all(zdd[good] >= -zdd_lim * (1 + REL) - 1e-12)
            assert np.all(np.abs(nxt[good, 5]) <= zd_lim * (1 + REL) + 1e-12)
            state = nxt


def test_with_the_paper_limits_and_the_services_slip_the_robust_climb_set_is_never_empty():
    n = 2000
    rng = np.random.default_rng(7)
    disc = discretise(10.0, 0.3, 0.3, DT, n)
    zdot = rng.uniform(-30, 30, n)
    d_des = rng.normal(0, 100, n)
    _, _, fb = robust_climb(zdot, d_des, PAPER, disc, DT, WALL_CLOCK_SLIP, 1.0)
    assert not fb.any()


@pytest.mark.parametrize("dt", [0.005, 0.01, 0.02, 0.05])
def test_the_services_slip_is_a_time_and_its_climb_set_is_never_empty_at_any_rate(dt):
    """The service covers 0.2 s of slip at any mission rate (not 20 steps: at 50 Hz
    that was 0.4 s, beyond the 15.2 steps the climb-rate form covers there, and nearly
    every vertical channel fell back to the on-time projection), and the robust climb set of
    that slip is never empty with the paper's limits."""
    from gcs.service.tick import controller_options, other_lags

    slip = wall_clock_slip(dt, MAX_CLIMB_RATE_SLACK)
    assert slip == min(round(0.2 / dt), MAX_CLIMB_RATE_SLACK)
    assert controller_options(False, None, dt)["timing_slack"] == slip
    assert controller_options(True, None, dt) == {}
    lags = other_lags(slip)
    assert lags[0] == 0 and lags[-1] == slip and list(lags) == sorted(set(lags))
    n = 2000
    rng = np.random.default_rng(11)
    disc = discretise(10.0, 0.3, 0.3, dt, n)
    zdot = rng.uniform(-30, 30, n)
    d_des = rng.normal(0, 100, n)
    _, _, fb = robust_climb(zdot, d_des, PAPER, disc, dt, slip, 1.0)
    assert not fb.any()
    if dt == 0.02:  # the old 20 steps at 50 Hz: empty but near the climb-rate limits
        _, _, fb20 = robust_climb(zdot, d_des, PAPER, disc, dt, 20, 1.0)
        assert fb20.mean() > 0.9
        assert other_lags(slip) == (0, 2, 4, 6, 8, 10)


def test_the_climb_rate_replay_is_what_the_vehicle_flies():
    """Predictor(climb_rate=True) under offsets d = c·v_z steps exactly like the simulated
    autopilot under VELOCITY setpoints v_z (z_c re-derived from its altitude every step)."""
    n, steps = 5, 40
    rng = np.random.default_rng(3)
    tau_v, tau_z, tau_zd = 10.0, 0.3, 0.3
    disc = discretise(tau_v, tau_z, tau_zd, DT, n)
    form = SetpointForm(True, tau_z, tau_zd, DT, n)
    pred = Predictor(tau_v, tau_z, tau_zd, DT, n, max_steps=steps, climb_rate=True)
    x0 = np.column_stack([rng.normal(0, 50, (n, 3)), rng.normal(0, 20, (n, 3))])
    hist = RefsHistory(n, depth=64)
    state = x0.copy()
    for k in range(steps):
        vxy = rng.normal(0, 40, (n, 2))
        vz = rng.uniform(-20, 20, n)
        refs = np.column_stack([vxy, state[:, 2] + form.c * vz])  # on-time z_c equivalent
        hist.push(k * DT, form.history(refs, state))
        assert form.wire(refs, state, np.zeros(n))["vz"] == pytest.approx(-vz)
        state = step(
            state, np.column_stack([vxy, climb_ref(state[:, 2], vz, tau_z, tau_zd, DT)]), disc
        )
    got = replay(pred, x0, np.zeros(n), steps * DT, hist, form.steady(x0), np.ones(n, bool))
    np.testing.assert_allclose(got, state, rtol=1e-9, atol=1e-7)


def test_steady_offsets_hold_the_climb_rate():
    n = 4
    disc = discretise(10.0, 0.3, 0.3, DT, n)
    state = np.zeros((n, 6))
    state[:, 3] = 30.0
    state[:, 5] = [-20.0, -1.0, 4.0, 29.0]
    d = steady_offsets(state[:, 5], disc)
    c = climb_gain(0.3, 0.3, DT)
    x = state
    for _ in range(300):
        x = vehicle_climb_step(x, d / c, disc, 0.3, 0.3)
    np.testing.assert_allclose(x[:, 5], state[:, 5], rtol=1e-9)


def fly_with_slip(sc, lags, duration, **options):
    """Offline closed loop whose plant applies, at each step, the newest setpoint that has
    arrived: the one computed at step j arrives at step j + lags[j] (on time: 0). The law
    commands from the true state (perfect prediction of the on-time start); a climb-rate
    setpoint acts from the vehicle's own altitude. Returns the violation counter."""
    ctl = FormationController(sc, **options)
    n, dt = sc.n, sc.dt
    ap = sc.autopilot
    plant = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, dt, n)
    hist = History(sc.initial_state, dt, ctl.delays.max_delay + 2 * dt)
    state = np.array(sc.initial_state, dtype=float)
    states = [state.copy()]
    sent: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    newest = -1
    r = ap.tau_z / ap.tau_zdot
    for k in range(round(duration / dt)):
        t = k * dt
        ages = ctl.row_ages(t)
        reads = hist.read(ages, ctl.edges.src)
        cmd = ctl.command(t, state, reads, t - ages, ctl.links(t))
        sent[k] = (cmd.refs.copy(), cmd.refs[:, 2] - state[:, 2])
        newest = max([newest, *(j for j in range(max(0, k - 40), k + 1) if j + lags[j] <= k)])
        if newest < 0:  # nothing arrived yet: the vehicle keeps its course
            refs = np.column_stack([state[:, 3], state[:, 4], state[:, 2] + r * state[:, 5]])
        else:
            refs = sent[newest][0].copy()
            if options.get("climb_rate"):
                refs[:, 2] = state[:, 2] + sent[newest][1]
        state = step(state, refs, plant)
        hist.push(state)
        states.append(state.copy())
    viol = ViolationCounter(sc.limits, dt)
    viol.update(np.array(states))
    return viol


SLIPS = {
    # a vehicle process catching up in bursts: setpoints in force 1..17 steps late
    "bursts": np.array([1 if (k // 40) % 2 == 0 else 1 + k % 17 for k in range(1000)]),
    # anything from on time to 20 steps late (so also "early" relative to the previous one)
    "random 0-20": np.random.default_rng(1).integers(0, 21, 1000),
}


@pytest.mark.parametrize("slip", list(SLIPS))
def test_the_services_wall_clock_law_keeps_every_limit_when_setpoints_slip_20_steps(slip):
    from network_helpers import section4

    from gcs.service.service import CONTROLLER_OPTIONS

    sc = section4()  # its first seconds: climbs at 30 m/s, 5 g decelerating turns
    viol = fly_with_slip(sc, SLIPS[slip], 4.0, **CONTROLLER_OPTIONS)
    assert viol.counts == dict.fromkeys(viol.counts, 0), viol.worst
    # the same slips break the altitude-setpoint law with one step of slack: the test has teeth
    old = fly_with_slip(sc, SLIPS[slip], 4.0, timing_robust=True, timing_slack=1)
    assert sum(old.counts.values()) > 0, old.counts


class _StuckLag:
    """An uplink-lag estimate that is wrong and stays so (under load the estimate flips
    by up to its range: 11 steps estimated against 3 seen, in the demo at 0.16x)."""

    def __init__(self, n: int, lag: int) -> None:
        self.lag = np.full(n, lag, dtype=np.intp)

    def update(self, *args) -> None:
        pass


def fly_the_tick_with_a_wrong_lag(believed: int, actual: int, steps: int):
    """The service's ControlTick (wall-clock law, last guard, climb-rate wire form) in a
    closed loop with a plant that applies each setpoint ``actual`` steps after its tick
    and whose telemetry arrives 4 steps late, while the tick believes ``believed``.
    Returns the violation counter of the plant's true states."""
    from dataclasses import replace

    from network_helpers import section4

    from gcs.core.tracks import TrackStore
    from gcs.service.tick import ControlTick

    sc = replace(section4(), min_altitude=0.0)  # its first seconds: 5 g turns at 17 m/s
    n, dt, ap = sc.n, sc.dt, sc.autopilot
    plant = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, dt, n)
    x = np.array(sc.initial_state, dtype=float)
    tracks = TrackStore(n)
    for b in range(30, -1, -1):  # straight-line flight before takeover
        for i in range(n):
            tracks.add(i, -b * dt, np.r_[x[i, :3] - b * dt * x[i, 3:], x[i, 3:]])
    tick = ControlTick(sc, tracks, [], lockstep=False)
    tick.engaged[:] = True
    tick.lag = _StuckLag(n, believed)
    tick.take_over(0.0, 0.0)
    every, home = np.ones(n, dtype=bool), np.zeros(n)
    sent, inbox, truth = {}, [], [x.copy()]
    for k in range(steps):
        refs, _ = tick.guarded(k * dt, tick.step(k * dt, every), home, every)
        _, vertical = tick.wire(refs, np.arange(n), home)
        sent[k] = (refs[:, :2].copy(), -vertical["vz"])
        vc, vz = sent[k - actual] if k >= actual else (x[:, 3:5].copy(), x[:, 5].copy())
        zc = climb_ref(x[:, 2], vz, ap.tau_z, ap.tau_zdot, dt)
        x = step(x, np.column_stack([vc, zc]), plant)
        truth.append(x.copy())
        inbox.append((k + 5, (k + 1) * dt, x.copy()))
        while inbox and inbox[0][0] <= k + 1:
            _, ts, s = inbox.pop(0)
            for i in range(n):
                tracks.add(i, ts, s[i])
    viol = ViolationCounter(sc.limits, dt)
    viol.update(np.array(truth))
    return viol


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.filterwarnings("error::RuntimeWarning:gcs")
@pytest.mark.parametrize(("believed", "actual"), [(3, 11), (11, 3)])
def test_every_setpoint_keeps_the_heading_rate_when_the_lag_estimate_is_wrong(believed, actual):
    """With a lag estimate 8 steps off, every earlier setpoint also took effect at another
    time and the vehicle is off the predicted path, not on it earlier or later: the
    robust set then also holds from where it is under the other lags (OTHER_LAGS).
    Before, (3, 11) flew 3 heading-rate steps over the limit (worst 7 %)."""
    viol = fly_the_tick_with_a_wrong_lag(believed, actual, 300)
    assert viol.counts == dict.fromkeys(viol.counts, 0), viol.worst
