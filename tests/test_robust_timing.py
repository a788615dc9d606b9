"""Timing-robust feasibility (issue 9.2): a setpoint computed with the option keeps every
limit through the Eq. 5 step whether it takes effect one step early, on time or one step
late, or is held for two steps."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fcbase.units import G0
from gcs.core.controller import FormationController
from gcs.core.inversion import Inversion
from gcs.core.model import discretise, step
from gcs.core.robust import project_robust
from gcs.core.scenario import Limits

DT = 0.01
REL = 1e-9


def check_transition(s0, s1, lim, rel=REL):
    """Largest relative exceedance of the five limits over a transition (m, 6) -> (m, 6)."""
    v0 = np.hypot(s0[:, 3], s0[:, 4])
    v1 = np.hypot(s1[:, 3], s1[:, 4])
    worst = 0.0

    def over(x, lo, hi):
        nonlocal worst
        if np.isfinite(hi):
            worst = max(worst, float(np.max((x - hi) / abs(hi))))
        if np.isfinite(lo) and lo != 0:
            worst = max(worst, float(np.max((lo - x) / abs(lo))))
        elif lo == 0:
            worst = max(worst, float(np.max(-x)))

    over(v1, lim.v_min, lim.v_max)
    over((v1 - v0) / DT, lim.a_min, lim.a_max)
    moving = (v0 > 0.1) & (v1 > 0.1)
    th = np.angle((s1[:, 3] + 1j * s1[:, 4]) * np.conj(s0[:, 3] + 1j * s0[:, 4])) / DT
    if moving.any():
        over(th[moving], lim.omega_min, lim.omega_max)
    over(s1[:, 5], lim.zdot_min, lim.zdot_max)
    over((s1[:, 5] - s0[:, 5]) / DT, lim.zddot_min, lim.zddot_max)
    return worst


def timing_cases(past_states, state, prev_refs, refs, disc, slack=1):
    """Every transition under ``refs``: from x_k, from x_{k−1} … x_{k−slack} (early) and
    from x_k held under r_{k−1} for 1 … slack steps (late), each held 1 … slack + 1 steps.
    ``past_states`` newest first (None where the flight had not started)."""
    starts = [state, *past_states[:slack]]
    late = state
    for _ in range(slack):
        late = step(late, prev_refs, disc)
        starts.append(late)
    out = []
    for start in starts:
        if start is None:
            continue
        s = start
        for _ in range(slack + 1):
            s1 = step(s, refs, disc)
            out.append((s, s1))
            s = s1
    return out


def hold_refs(state, tau_z, tau_zdot):
    return np.column_stack([state[:, 3], state[:, 4], state[:, 2] + tau_z / tau_zdot * state[:, 5]])


limits_st = st.builds(
    lambda vmin, vspan, a, w, zd, zdd: Limits(vmin, vmin + vspan, -a, a, -w, w, -zd, zd, -zdd, zdd),
    st.floats(5, 40),
    st.floats(10, 500),
    st.floats(1.0, 5 * G0),
    st.floats(0.2, math.pi / 2),
    st.floats(2, 30),
    st.floats(2.0, 5.0),
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(
    limits_st,
    st.integers(0, 2**31 - 1),
    st.sampled_from([(10.0, 0.3, 0.3), (3.0, 0.5, 0.4), (20.0, 0.3, 0.3)]),
)
def test_robust_setpoints_keep_every_limit_in_every_timing_case(lim, seed, taus):
    fallbacks, steps = fly_robust(lim, seed, taus)
    # a compromise is rare with states inside the limits (tight climb bands need it)
    assert fallbacks <= 0.05 * steps


PAPER = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_with_the_paper_limits_the_robust_set_is_never_empty(seed):
    fallbacks, _ = fly_robust(PAPER, seed, (10.0, 0.3, 0.3), steps=100)
    assert fallbacks == 0


@pytest.mark.parametrize("seed", [4, 5])
def test_two_steps_of_slack_keep_every_limit_in_every_timing_case(seed):
    # what the service uses: up to two steps early or late, held up to three steps
    fallbacks, steps = fly_robust(PAPER, seed, (10.0, 0.3, 0.3), steps=100, slack=2)
    assert fallbacks <= 0.02 * steps


def fly_robust(lim, seed, taus, n=8, steps=60, slack=1):
    """Fly n vehicles under random commands through the robust projection; check all six
    timing cases of every setpoint (except where it reports a fallback)."""
    tau_v, tau_z, tau_zd = taus
    rng = np.random.default_rng(seed)
    disc = discretise(tau_v, tau_z, tau_zd, DT, n)
    inv = Inversion(tau_v, tau_z, tau_zd, n)
    speed = rng.uniform(lim.v_min, lim.v_max, n)
    hdg = rng.uniform(-math.pi, math.pi, n)
    state = np.column_stack(
        [
            rng.uniform(-100, 100, (n, 2)),
            rng.uniform(0, 300, n),
            speed * np.cos(hdg),
            speed * np.sin(hdg),
            rng.uniform(lim.zdot_min, lim.zdot_max, n) * 0.9,
        ]
    )
    prev_refs = hold_refs(state, tau_z, tau_zd)
    past = [None] * slack  # before the flight: the early cases are skipped
    refs_hist = []
    fallbacks = 0
    checked = 0
    for _ in range(steps):
        scale = rng.choice([0.1, 1.0, 10.0])
        u = rng.normal(0, scale * max(lim.a_max, 1.0), (n, 3))
        hist = np.stack(refs_hist[:slack]) if refs_hist else None
        out, _, _, fb = project_robust(state, u, hist, lim, disc, tau_z, tau_zd, DT, slack)
        refs = inv(out, state)
        fallbacks += int(fb.sum())
        good = ~fb
        for s0, s1 in timing_cases(past, state, prev_refs, refs, disc, slack):
            assert check_transition(s0[good], s1[good], lim) <= REL
            checked += int(good.sum())
        past = [state, *past][:slack]
        refs_hist = [refs, *refs_hist][:slack]
        prev_refs = refs
        state = step(state, refs, disc)
    assert checked > 0
    return fallbacks, steps * n


@pytest.mark.parametrize("robust", [False, True])
def test_the_controller_option_and_what_it_costs_offline(robust):
    from scenarios import paper_like

    from gcs.offline import simulate

    sc = paper_like("corrected", duration=30.0)
    ctl = FormationController(sc, timing_robust=robust)
    assert ctl.timing_robust is robust
    r = simulate(sc, timing_robust=robust, record_states=False)
    assert sum(r.violations.counts.values()) == 0
    assert r.extra["timing_robust"] is robust


def test_the_option_needs_the_tangential_projection():
    from scenarios import paper_like

    with pytest.raises(ValueError, match="tangential"):
        FormationController(paper_like("paper"), timing_robust=True)
