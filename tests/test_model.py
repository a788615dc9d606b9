"""Eq. 5 plant: the exact step against a fine Runge–Kutta integration, and its fixed points."""

import numpy as np
import pytest

from gcs.core.model import derivatives, discretise, expm_2x2, step


def rk4(state, refs, taus, dt, substeps=2000):
    h = dt / substeps
    x = state.copy()
    for _ in range(substeps):
        k1 = derivatives(x, refs, *taus)
        k2 = derivatives(x + h / 2 * k1, refs, *taus)
        k3 = derivatives(x + h / 2 * k2, refs, *taus)
        k4 = derivatives(x + h * k3, refs, *taus)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("taus", [(10.0, 0.3, 0.3), (0.5, 1.0, 0.5), (2.0, 0.3, 0.7)])
def test_exact_step_matches_rk4(taus):
    rng = np.random.default_rng(1)
    state = rng.normal(0, 30, (5, 6))
    refs = rng.normal(0, 30, (5, 3))
    dt = 0.05
    got = step(state, refs, discretise(*taus, dt, 5))
    np.testing.assert_allclose(got, rk4(state, refs, taus, dt), rtol=0, atol=1e-9)


def test_per_vehicle_constants_use_each_vehicles_own():
    taus = (np.array([10.0, 0.5]), np.array([0.3, 1.0]), np.array([0.3, 0.5]))
    d = discretise(*taus, 0.01, 2)
    assert d.shared is None
    state = np.array([[0, 0, 100, 10, 0, 1], [5, 5, 0, 0, 2, 0.0]])
    refs = np.array([[12, 0, 110], [1, 1, 3.0]])
    got = step(state, refs, d)
    for i in range(2):
        one = discretise(taus[0][i], taus[1][i], taus[2][i], 0.01, 1)
        np.testing.assert_allclose(got[i], step(state[i : i + 1], refs[i : i + 1], one)[0])


def test_hand_values_horizontal_channel():
    # v⁺ = v_c + (v − v_c)e, x⁺ = x + v_c dt + (v − v_c) τ_v (1 − e), τ_v = 10, dt = 0.01
    d = discretise(10.0, 0.3, 0.3, 0.01, 1)
    e = np.exp(-0.001)
    out = step(np.array([[0.0, 0, 0, 10, 0, 0]]), np.array([[12.0, 0, 0]]), d)
    assert out[0, 3] == pytest.approx(12 + (10 - 12) * e, abs=1e-12)
    assert out[0, 0] == pytest.approx(0.12 + (10 - 12) * 10 * (1 - e), abs=1e-12)


def test_references_held_are_fixed_points():
    d = discretise(10.0, 0.3, 0.3, 0.01, 1)
    s = np.array([[3.0, 4.0, 300.0, 50.0, 0.0, 0.0]])
    out = s.copy()
    for _ in range(100):
        out = step(out, np.array([[50.0, 0.0, 300.0]]), d)
    np.testing.assert_allclose(out[0, 2:], s[0, 2:], atol=1e-12)
    assert out[0, 0] == pytest.approx(3.0 + 50.0 * 1.0)


def test_expm_2x2_against_series_of_rotation():
    th = 0.7
    got = expm_2x2(np.array([[0.0, -th], [th, 0.0]]))
    np.testing.assert_allclose(
        got, [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], atol=1e-14
    )
