"""Hold-safe horizontal setpoints (issue 9.2): on the wall clock a tick that cannot keep
up leaves the last setpoint in force for as long as it takes (12 Hz of 100 Hz on a
starved machine: ~8 steps, stalls of 0.1-0.3 s), so every horizontal setpoint the service
computes must keep the speed, acceleration and heading-rate limits however long it is
held, from every start the robust set covers, after the autopilot's clamp of |v_c| to
the speed band."""

import math

import numpy as np
import pytest

from fcbase.units import G0
from gcs.core.holdsafe import held_extremes
from gcs.core.inversion import Inversion
from gcs.core.model import discretise, step
from gcs.core.robust import project_robust, timing_starts
from gcs.core.scenario import Limits
from gcs.service.tick import CONTROLLER_OPTIONS, WALL_CLOCK_SLIP
from vehicle_sim.guidance import clamp_speed

DT = 0.01
PAPER = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)
TAUS = (10.0, 0.3, 0.3)  # the paper's autopilot


@pytest.mark.parametrize("seed", range(4))
def test_the_closed_form_extremes_bound_and_reach_the_flown_rates(seed):
    """held_extremes against the Eq. 5 model stepped finely for 12 τ_v: every sampled
    rate inside the closed-form extremes, and the extremes reached (to the step's
    resolution), so they are the path's supremum, not a loose bound."""
    rng = np.random.default_rng(seed)
    n, h = 64, 1e-3
    tau = rng.choice([0.5, 3.0, 10.0], n)
    q = rng.normal(0, 40, n) + 1j * rng.normal(0, 40, n)
    vc = rng.normal(0, 300, n) + 1j * rng.normal(0, 300, n)
    disc = discretise(tau, 1.0, 1.0, h, n)
    s = np.zeros((n, 6))
    s[:, 3], s[:, 4] = q.real, q.imag
    refs = np.column_stack([vc.real, vc.imag, np.zeros(n)])
    v = [q]
    for _ in range(int(12 * tau.max() / h)):
        s = step(s, refs, disc)
        v.append(s[:, 3] + 1j * s[:, 4])
    v = np.array(v)
    speed = np.abs(v)
    acc = np.diff(speed, axis=0) / h
    om = np.angle(v[1:] * v[:-1].conj()) / h
    x = held_extremes(q, vc, tau)
    tol = 1e-9 * (1 + np.abs(vc))
    assert np.all(speed.max(axis=0) <= x["speed_max"] + tol)
    assert np.all(speed.min(axis=0) >= x["speed_min"] - tol)
    assert np.all(acc.max(axis=0) <= x["acc_max"] + tol)
    assert np.all(acc.min(axis=0) >= x["acc_min"] - tol)
    assert np.all(om.max(axis=0) <= x["omega_max"] + tol)
    assert np.all(om.min(axis=0) >= x["omega_min"] - tol)
    # reached, where the rate peaks no sharper than the fine step resolves (a path passing
    # within a few m/s of 0 turns at tens of rad/s for a few ms; with τ_v = 0.5 s the first
    # 1 ms step averages a rate falling fast from its peak at s = 0: up to 3 % below it)
    smooth = speed.min(axis=0) > 5.0
    for got, want in (
        (np.maximum(om.max(axis=0), 0), x["omega_max"]),
        (np.minimum(om.min(axis=0), 0), x["omega_min"]),
        (np.maximum(acc.max(axis=0), 0), x["acc_max"]),
    ):
        assert np.allclose(got[smooth], want[smooth], rtol=5e-2, atol=1e-6)
    assert smooth.sum() > n // 2


def worst_held(starts, refs, lim, disc, steps):
    """Largest relative exceedance of speed, acceleration and heading rate over ``steps``
    steps of ``refs`` held from every start (S, n, 6), the vehicle clamping |v_c| to the
    speed band first (vehicle_sim's SIM_CLAMP_SP, PX4 alike)."""
    worst = {"speed": 0.0, "accel": 0.0, "heading_rate": 0.0}
    for start in starts:
        flown = refs.copy()
        flown[:, :2] = clamp_speed(refs[:, :2], lim.v_min, lim.v_max, start[:, 3:5])
        s = start
        for _ in range(steps):
            s1 = step(s, flown, disc)
            v0, v1 = np.hypot(s[:, 3], s[:, 4]), np.hypot(s1[:, 3], s1[:, 4])
            a = (v1 - v0) / DT
            om = np.angle((s1[:, 3] + 1j * s1[:, 4]) * np.conj(s[:, 3] + 1j * s[:, 4])) / DT
            rel = {
                "speed": np.maximum((v1 - lim.v_max) / lim.v_max, (lim.v_min - v1) / lim.v_min),
                "accel": np.maximum((a - lim.a_max) / lim.a_max, (lim.a_min - a) / -lim.a_min),
                "heading_rate": np.abs(om) / lim.omega_max - 1.0,
            }
            for k, r in rel.items():
                worst[k] = max(worst[k], float(r.max()))
            s = s1
    return worst


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(3))
def test_every_wall_clock_setpoint_keeps_the_limits_however_long_it_is_held(seed):
    """The service's projection (CONTROLLER_OPTIONS: slack WALL_CLOCK_SLIP, climb-rate
    and hold-safe setpoints) on random 5 g-scale commands from random states inside the
    paper's band: each horizontal reference held 400 steps (4 s, far beyond slack + 1 =
    21) from every fourth of the starts it was made for, through the vehicle's speed
    clamp, keeps every limit (the old projection: up to 170x the heading-rate limit,
    speeds down to 0.3 m/s, 1 % over the acceleration limit)."""
    assert CONTROLLER_OPTIONS.get("hold_safe") is True
    rng = np.random.default_rng(seed)
    n = 12
    lim = PAPER
    disc = discretise(*TAUS, DT, n)
    inv = Inversion(*TAUS, n)
    speed = rng.uniform(40, 150, n)  # 20 steps of 5 g either way stay above v_min
    hdg = rng.uniform(-math.pi, math.pi, n)
    state = np.column_stack(
        [
            rng.uniform(-100, 100, (n, 2)),
            rng.uniform(50, 300, n),
            speed * np.cos(hdg),
            speed * np.sin(hdg),
            rng.uniform(-20, 20, n),
        ]
    )
    prev = np.column_stack([state[:, 3], state[:, 4], state[:, 2] + state[:, 5]])
    worst = {"speed": 0.0, "accel": 0.0, "heading_rate": 0.0}
    fallbacks = 0
    for _ in range(8):
        # mild to 3x the 5 g scale, inside the on-time set and far outside it; with
        # τ_v = 10 s a turn at 150 m/s asks |v_c| ≈ 215 m/s at 1.5 g, 520 at 5 g, 800 at 8 g
        u = rng.normal(0, rng.choice([0.5, 1.5, 3.0]) * lim.a_max, (n, 3))
        u[:, 2] = 0.0  # the climb-rate channel has its own hold-safe tests (test_wall_clock_slip)
        out, _, _, fb = project_robust(
            state,
            u,
            prev,
            lim,
            disc,
            TAUS[1],
            TAUS[2],
            DT,
            WALL_CLOCK_SLIP,
            climb_rate=True,
            hold_safe=True,
        )
        refs = inv(out, state)
        fallbacks += int(fb.sum())
        # inside the speed band: the autopilot's clamp leaves the reference as computed
        speed_ref = np.hypot(refs[:, 0], refs[:, 1])
        assert np.all(speed_ref <= lim.v_max * (1 + 1e-9)), speed_ref.max()
        assert np.all(speed_ref >= lim.v_min * (1 - 1e-9)), speed_ref.min()
        starts = timing_starts(state, prev, disc, WALL_CLOCK_SLIP)[:, ~fb]
        got = worst_held(starts[::4], refs[~fb], lim, disc, 400)
        worst = {k: max(worst[k], got[k]) for k in worst}
        prev = refs
        state = step(state, refs, disc)
    assert fallbacks == 0
    assert worst["speed"] <= 1e-9 and worst["accel"] <= 1e-9, worst
    assert worst["heading_rate"] <= 1e-9, worst
