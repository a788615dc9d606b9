"""Minimum-adjustment projection (Eq. 15–25): limits hold, feasible input is untouched,
and the adjustment is minimal against a brute-force search."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fcbase.units import G0
from gcs.core.projection import project_paper, project_tangential, project_vertical, wrap
from gcs.core.scenario import Limits

PAPER = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)
# a limits set where the bands bind often at moderate numbers
TIGHT = Limits(5, 30, -3, 2, -0.5, 0.8, -3, 2, -2, 1)
DT = 0.01
G = 0.00999500166  # τ_v (1 − e^{−Δt/τ_v}) for τ_v = 10

comp = st.floats(-120, 120, allow_nan=False)
acc = st.floats(-400, 400, allow_nan=False)
limits = st.sampled_from([PAPER, TIGHT])


def predicted(v, u, g):
    w = v + g * u
    speed = np.hypot(*v)
    rho = np.hypot(*w)
    dtheta = wrap(np.arctan2(w[1], w[0]) - np.arctan2(v[1], v[0]))
    return speed, rho, dtheta


def band(speed, lim):
    hi = min(lim.v_max, speed + lim.a_max * DT)
    lo = min(max(lim.v_min, speed + lim.a_min * DT), hi)
    return lo, hi


def admissible(v, u, lim, g, tol=1e-9):
    speed, rho, dth = predicted(v, u, g)
    lo, hi = band(speed, lim)
    return (lo - tol <= rho <= hi + tol) and (
        lim.omega_min * DT - tol <= dth <= lim.omega_max * DT + tol
    )


@settings(max_examples=400, deadline=None)
@given(comp, comp, acc, acc, limits, st.sampled_from([DT, G]))
def test_tangential_output_satisfies_every_limit(vx, vy, ux, uy, lim, g):
    v = np.array([vx, vy])
    assume(np.hypot(vx, vy) > 1e-3)
    speed = np.hypot(vx, vy)
    _, hi = band(speed, lim)
    assume(max(lim.v_min, speed + lim.a_min * DT) <= hi)  # a feasible command exists
    out, _ = project_tangential(v[None], np.array([[ux, uy]]), lim, g, DT)
    assert admissible(v, out[0], lim, g, tol=1e-7)


frac = st.floats(0.001, 0.999)


@settings(max_examples=300, deadline=None)
@given(frac, st.floats(-math.pi, math.pi), frac, frac, limits, comp, comp, acc, acc)
def test_tangential_feasible_input_is_returned_unchanged(
    f_speed, heading, f_rho, f_turn, lim, vx, vy, ux, uy
):
    # half the examples drawn inside the admissible set by construction (a speed inside
    # the band, a turn inside the heading-rate bounds): drawn at random, commands of
    # ±400 m/s² are inside it so rarely that Hypothesis's filter health check failed
    if f_rho < 0.5:
        speed = lim.v_min + f_speed * (lim.v_max - lim.v_min)
        v = speed * np.array([math.cos(heading), math.sin(heading)])
        lo, hi = band(speed, lim)
        assume(hi - lo > 1e-6)
        rho = lo + (2.0 * f_rho) * (hi - lo)
        turn = heading + (lim.omega_min + f_turn * (lim.omega_max - lim.omega_min)) * DT
        u = (rho * np.array([math.cos(turn), math.sin(turn)]) - v) / DT
    else:  # and the other half at random, as before
        v, u = np.array([vx, vy]), np.array([ux, uy])
        assume(np.hypot(vx, vy) > 1e-3)
    assume(admissible(v, u, lim, DT, tol=-1e-9))  # strictly inside
    out, changed = project_tangential(v[None], u[None], lim, DT, DT)
    assert out[0].tolist() == u.tolist()
    assert not changed[0]


@settings(max_examples=150, deadline=None)
@given(comp, comp, acc, acc, limits)
def test_tangential_adjustment_is_minimal(vx, vy, ux, uy, lim):
    v = np.array([vx, vy])
    u = np.array([ux, uy])
    speed = np.hypot(vx, vy)
    assume(speed > 1e-2)
    lo, hi = band(speed, lim)
    assume(max(lim.v_min, speed + lim.a_min * DT) <= hi)
    out, _ = project_tangential(v[None], u[None], lim, DT, DT)
    # brute force: a dense polar grid of admissible predicted velocities
    th = math.atan2(vy, vx)
    rs = np.linspace(lo, hi, 401)
    angs = th + np.linspace(lim.omega_min * DT, lim.omega_max * DT, 401)
    R, A = np.meshgrid(rs, angs)
    cand_u = (np.stack([R * np.cos(A), R * np.sin(A)], -1) - v) / DT
    best = np.min(np.hypot(*(cand_u - u).transpose(2, 0, 1)))
    got = np.hypot(*(out[0] - u))
    # grid spacing in u-space bounds how much better the grid can look
    step = max((hi - lo) / 400, hi * (lim.omega_max - lim.omega_min) * DT / 400) / DT
    assert got <= best + 1e-6
    assert got >= best - step - 1e-6  # and the grid finds nothing clearly better


def test_tangential_hand_case_speed_limit():
    # at 600 m/s heading +x, asking to accelerate: the speed stays at v_max
    v = np.array([[600.0, 0.0]])
    out, changed = project_tangential(v, np.array([[30.0, 0.0]]), PAPER, DT, DT)
    assert changed[0]
    assert out[0].tolist() == pytest.approx([0.0, 0.0], abs=1e-9)


def test_tangential_hand_case_heading_rate():
    # at 50 m/s, a pure sideways 100 m/s² demand turns at exactly ω_max
    v = np.array([[50.0, 0.0]])
    out, _ = project_tangential(v, np.array([[0.0, 100.0]]), PAPER, DT, DT)
    w = v[0] + DT * out[0]
    assert math.atan2(w[1], w[0]) == pytest.approx(math.pi / 2 * DT, abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(comp, comp, acc, acc, limits)
def test_paper_projection_limits_and_identity(vx, vy, ux, uy, lim):
    v = np.array([vx, vy])
    u = np.array([ux, uy])
    assume(np.hypot(vx, vy) > 1e-2)
    out, changed, fb = project_paper(v[None], u[None], lim, DT)
    o = out[0]
    assert np.hypot(*o) <= max(lim.a_max, 0) + 1e-9 or np.hypot(*o) <= np.hypot(*u) + 1e-9
    _, _, dth = predicted(v, o, DT)
    assert lim.omega_min * DT - 1e-9 <= dth <= lim.omega_max * DT + 1e-9
    assert fb == 0
    speed = np.hypot(vx, vy)
    lo = max(lim.a_min, (lim.v_min - speed) / DT)
    hi = min(lim.a_max, (lim.v_max - speed) / DT)
    alpha = np.hypot(ux, uy)
    _, _, d0 = predicted(v, u, DT)
    feasible = max(lo, 0) < alpha < max(hi, 0) and (lim.omega_min * DT < d0 < lim.omega_max * DT)
    if feasible:
        assert o.tolist() == u.tolist() and not changed[0]


@settings(max_examples=200, deadline=None)
@given(
    st.floats(10.5, 60),
    st.floats(-math.pi, math.pi),
    st.floats(0.01, 0.99),
    st.floats(-math.pi, math.pi),
    limits,
)
def test_paper_heading_step_keeps_magnitude_and_turns_least(speed, hv, frac, hu, lim):
    v = speed * np.array([math.cos(hv), math.sin(hv)])
    # isolate the heading step: an input whose magnitude already fits the band
    hi = min(lim.a_max, (lim.v_max - speed) / DT)
    lo = max(lim.a_min, (lim.v_min - speed) / DT)
    assume(max(hi, 0) - max(lo, 0) > 1e-3)
    alpha = max(lo, 0) + frac * (max(hi, 0) - max(lo, 0))
    u = alpha * np.array([math.cos(hu), math.sin(hu)])
    out, _, _ = project_paper(v[None], u[None], lim, DT)
    o = out[0]
    assert np.hypot(*o) == pytest.approx(alpha, rel=1e-9)
    # brute force over directions of the same magnitude that satisfy the heading limit
    ang = np.linspace(-math.pi, math.pi, 20001)
    cand = alpha * np.stack([np.cos(ang), np.sin(ang)], 1)
    w = v + DT * cand
    dth = wrap(np.arctan2(w[:, 1], w[:, 0]) - hv)
    ok = (dth >= lim.omega_min * DT) & (dth <= lim.omega_max * DT)
    assert ok.any()
    gaps = np.abs(wrap(ang[ok] - hu))
    got = abs(wrap(math.atan2(o[1], o[0]) - hu))
    assert got <= gaps.min() + 2 * math.pi / 20000 + 1e-9


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-40, 40), st.floats(-500, 500), limits, st.sampled_from([(1.0, DT), (0.99, 0.0095)])
)
def test_vertical_projection_is_the_minimal_clip(zdot, uz, lim, ab):
    A, B = ab
    out, changed = project_vertical(np.array([zdot]), np.array([uz]), lim, A, B, DT)
    # the band meets what one step can reach, or (outside it) the reachable end nearest it
    hi = max(min(lim.zdot_max, zdot + lim.zddot_max * DT), zdot + lim.zddot_min * DT)
    lo = min(max(lim.zdot_min, zdot + lim.zddot_min * DT), zdot + lim.zddot_max * DT)
    assert lim.zddot_min * DT - 1e-9 <= A * zdot + B * out[0] - zdot <= lim.zddot_max * DT + 1e-9
    pred = A * zdot + B * out[0]
    assert lo - 1e-9 <= pred <= hi + 1e-9
    grid = np.linspace(-600, 600, 240001)
    ok = (A * zdot + B * grid >= lo) & (A * zdot + B * grid <= hi)
    if ok.any():
        best = np.min(np.abs(grid[ok] - uz))
        assert abs(out[0] - uz) <= best + 1e-9
    if lo < A * zdot + B * uz < hi:
        assert out[0] == uz and not changed[0]


@pytest.mark.parametrize("start", [0.0, 3.0, 9.5, 40.0, 700.0, 1000.0])
def test_a_speed_outside_the_band_returns_at_the_largest_admissible_rate(start):
    # started below v_min or above v_max: every step changes the speed by exactly the
    # acceleration limit towards the band, never more; once inside it stays inside
    v = np.array([[start, 0.0]])
    speeds = [start]
    for _ in range(3000):
        u, _ = project_tangential(v, np.array([[0.0, 0.0]]), PAPER, G, DT)
        v = v + G * u
        speeds.append(float(np.hypot(*v[0])))
    rate = np.diff(speeds) / DT
    assert np.all(rate >= PAPER.a_min * (1 + 1e-9)) and np.all(rate <= PAPER.a_max * (1 + 1e-9))
    inside = [PAPER.v_min * (1 - 1e-12) <= s <= PAPER.v_max * (1 + 1e-12) for s in speeds]
    first = inside.index(True)
    assert all(inside[first:])
    if start < PAPER.v_min:
        assert rate[: first - 1] == pytest.approx(PAPER.a_max, rel=1e-9)
    elif start > PAPER.v_max:
        assert rate[: first - 1] == pytest.approx(PAPER.a_min, rel=1e-9)


@pytest.mark.parametrize("start", [-45.0, -31.0, 35.0, 60.0])
def test_a_climb_rate_outside_the_band_returns_at_the_largest_admissible_rate(start):
    zd = np.array([start])
    seq = [start]
    for _ in range(2000):
        uz, _ = project_vertical(zd, np.array([0.0]), PAPER, 1.0, DT, DT)
        zd = zd + DT * uz
        seq.append(float(zd[0]))
    rate = np.diff(seq) / DT
    assert np.all(rate >= PAPER.zddot_min - 1e-9) and np.all(rate <= PAPER.zddot_max + 1e-9)
    inside = [PAPER.zdot_min - 1e-9 <= s <= PAPER.zdot_max + 1e-9 for s in seq]
    first = inside.index(True)
    assert all(inside[first:])
    lim_rate = PAPER.zddot_max if start < 0 else PAPER.zddot_min
    assert rate[: first - 1] == pytest.approx(lim_rate, rel=1e-9)


def test_vectorised_over_fleet_equals_one_by_one():
    rng = np.random.default_rng(7)
    v = rng.uniform(-80, 80, (50, 2))
    u = rng.uniform(-300, 300, (50, 2))
    all_at_once, _ = project_tangential(v, u, PAPER, G, DT)
    for i in range(50):
        one, _ = project_tangential(v[i : i + 1], u[i : i + 1], PAPER, G, DT)
        np.testing.assert_allclose(all_at_once[i], one[0])


def test_wedge_projection_is_the_angle_projection_up_to_rounding():
    """The trig-free path of project_polar (scalar sector around 0) against the general one."""
    from gcs.core.projection import _project_angles, _project_wedge

    rng = np.random.default_rng(1)
    n = 2000
    for _ in range(30):
        scale = rng.choice([1e-12, 1.0, 50.0], size=n)
        vz = (rng.normal(size=n) + 1j * rng.normal(size=n)) * scale
        kick = rng.choice([0.0, 0.01, 1.0, 100.0], size=n)
        wz = vz + (rng.normal(size=n) + 1j * rng.normal(size=n)) * kick
        speed = np.abs(vz)
        lo = np.maximum(10.0, speed - 0.5)
        hi = np.maximum(np.minimum(600.0, speed + 0.5), lo)
        a_hi = rng.uniform(0.0, 1.5)
        a_lo = -rng.uniform(0.0, min(1.5, math.pi - a_hi - 1e-3))
        w_fast, ok_fast = _project_wedge(vz, wz, lo, hi, a_lo, a_hi, 1e-9)
        w_ref, ok_ref = _project_angles(vz, wz, lo, hi, a_lo, a_hi, 1e-9)
        assert np.array_equal(ok_fast, ok_ref)
        np.testing.assert_allclose(w_fast, w_ref, rtol=1e-13, atol=1e-12)


def _angles_whole(vz, wz, lo, hi, ang_lo, ang_hi, eps=1e-9):
    """The by-angles projection as it was, every point computed (the oracle of the
    subset path: the same bits)."""
    two_pi = 2.0 * math.pi
    speed = np.abs(vz)
    rho = np.abs(wz)
    free_heading = np.asarray(ang_hi - ang_lo) >= two_pi
    delta = np.angle(wz * vz.conj())
    ok = (rho <= hi) & (rho >= lo)
    ok &= free_heading | ((delta <= ang_hi) & (delta >= ang_lo))
    if ok.all():
        return wz, ok
    d_hi = np.mod(delta - ang_hi, two_pi)
    d_lo = np.mod(ang_lo - delta, two_pi)
    inside = free_heading | ((delta >= ang_lo) & (delta <= ang_hi))
    beta = np.where(inside, delta, np.where(d_hi <= d_lo, ang_hi, ang_lo))
    undefined = speed < eps
    beta = np.where(undefined, 0.0, beta)
    base = np.where(undefined, np.where(rho > 0, wz, 1.0), vz)
    base = base / np.abs(base)
    radial = rho * np.cos(delta - beta)
    radial = np.where(undefined, rho, radial)
    r_new = np.minimum(np.maximum(radial, lo), hi)
    return np.where(ok, wz, r_new * base * np.exp(1j * beta)), ok


@pytest.mark.parametrize("n", [1, 2, 7, 64, 1000, 20000])
def test_the_angle_projection_computes_the_points_outside_alone_with_the_same_bits(n, monkeypatch):
    """_project_angles moves only the points outside the rectangle, computed alone (below
    SUBSET_BYTES; the whole arrays above it): every value is the whole-array one, to the
    bit, with array and scalar bounds, free headings, speeds at rest and at the heading
    threshold, w = 0, w = v, non-finite values, few and most points outside."""
    from gcs.core import projection
    from gcs.core.projection import SUBSET_BYTES, _project_angles

    sizes = []
    real = projection._outside

    def spy(vz, wz, *a):
        sizes.append((wz.size, vz.size))
        return real(vz, wz, *a)

    monkeypatch.setattr(projection, "_outside", spy)
    rng = np.random.default_rng(n)
    for trial in range(12):
        speed = rng.uniform(0, 80, n)
        pick = rng.integers(0, 8, n)
        speed = np.select([pick == 0, pick == 1], [0.0, 1e-9 * (1 + rng.normal(0, 1e-3, n))], speed)
        vz = speed * np.exp(1j * rng.uniform(-4, 4, n))
        spread = [0.01, 0.3, 30.0][trial % 3]
        wz = vz + spread * rng.normal(0, 1, n) * np.exp(1j * rng.uniform(-4, 4, n))
        pick = rng.integers(0, 12, n)
        wz = np.select([pick == 0, pick == 1, pick == 2], [0.0 * vz, vz, -vz], wz)
        if trial % 4 == 3:
            wz[rng.integers(0, n)] = complex(np.nan, 1.0)
            vz[rng.integers(0, n)] = complex(np.inf, 0.0)
        lo = np.maximum(speed - rng.uniform(0, 5, n), 0.0)
        hi = speed + rng.uniform(0, 5, n)
        if trial % 2:
            a_lo, a_hi = -rng.uniform(0, 0.5, n), rng.uniform(0, 0.5, n)
            a_hi[pick == 3] = a_lo[pick == 3] + 7.0  # free heading
        else:
            a_lo, a_hi = -0.2, 0.3
            lo, hi = float(lo[0]), float(hi[0])
        with np.errstate(all="ignore"):
            want = _angles_whole(vz, wz, lo, hi, a_lo, a_hi)
            got = _project_angles(vz, wz, lo, hi, a_lo, a_hi)
        for a, b in zip(want, got, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert a.tobytes() == b.tobytes()
        outside = int((~got[1]).sum())
        if outside:  # computed for the points outside alone, or (large) for all
            size = n if 16 * n >= SUBSET_BYTES else outside
            assert sizes.pop() == (size, size)
        assert outside > 0 or n < 8
    assert not sizes
