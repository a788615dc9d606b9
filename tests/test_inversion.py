"""Eq. 12–14 inversion: with the references it returns, the Eq. 5 plant has v̇ = u, z̈ = u_z."""

import numpy as np
import pytest

from gcs.core.inversion import Inversion, invert
from gcs.core.model import derivatives


def test_inversion_gives_commanded_acceleration():
    rng = np.random.default_rng(3)
    state = rng.normal(0, 20, (7, 6))
    u = rng.normal(0, 5, (7, 3))
    taus = (10.0, 0.3, 0.25)
    refs = invert(u, state, *taus)
    d = derivatives(state, refs, *taus)
    np.testing.assert_allclose(d[:, 3:6], u, atol=1e-12)


def test_hand_values():
    # v_xc = v_x + τ_v u_x ; z_c = z + (τ_z/τ_ż) ż + τ_z u_z
    state = np.array([[0.0, 0.0, 100.0, 20.0, -5.0, 2.0]])
    u = np.array([[1.0, 2.0, -3.0]])
    refs = invert(u, state, 10.0, 0.3, 0.6)
    assert refs[0].tolist() == pytest.approx([30.0, 15.0, 100.0 + 0.5 * 2.0 - 0.9])


def test_per_vehicle_constants():
    inv = Inversion(np.array([10.0, 1.0]), 0.3, 0.3, 2)
    assert inv.shared is None
    refs = inv(np.array([[1.0, 0, 0], [1.0, 0, 0]]), np.zeros((2, 6)))
    assert refs[:, 0].tolist() == [10.0, 1.0]
