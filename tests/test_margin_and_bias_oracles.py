"""Oracle tests against closed forms: the delay bias of the printed protocol (docs/paper.md S3b)
and the uniform-delay margin of the characteristic equation (S3, S12)."""

import math

import numpy as np
import pytest
from scenarios import UNION_EDGES, paper_like

from gcs.core.graph import laplacian
from gcs.core.margin import eigen_margin, uniform_delay_margin
from gcs.core.scenario import with_overrides
from gcs.offline import simulate

K1, K2, K3 = 0.6, 1.1, 0.66
C = 2 / K2


def closed_form_bias(sc):
    """Steady state of Eq. 11 on a fixed graph with constant delays (docs/paper.md S3b)."""
    n = sc.n
    L = laplacian(n, UNION_EDGES)
    h = [c.bound for c in sc.delay_classes]
    b = np.zeros(n)
    for (_, dst), cls in sc.links.items():
        b[dst] += h[cls] - h[sc.self_delay]
    ev, vec = np.linalg.eig(L.T)
    w = np.real(vec[:, np.argmin(np.abs(ev))])
    w /= w.sum()
    zeta = 50.0
    c = zeta / (1 + w @ b / K2)
    p = np.linalg.lstsq(L, -c * b - (K3 / K1) * (c - zeta) * np.ones(n), rcond=None)[0]
    return c, p.max() - p.min()


@pytest.fixture(scope="module")
def const_union():
    return with_overrides(paper_like("paper"), constant_delays=True, no_switch=True)


def test_closed_form_gives_the_documented_numbers(const_union):
    c, distortion = closed_form_bias(const_union)
    assert c == pytest.approx(45.8333, abs=1e-4)
    assert distortion == pytest.approx(1.375, abs=1e-9)


def test_paper_mode_reproduces_the_closed_form_bias(const_union):
    c, distortion = closed_form_bias(const_union)
    r = simulate(const_union, "paper")
    np.testing.assert_allclose(r.final_state[:, 3], c, atol=1e-6)
    assert r.formation_error[-1] == pytest.approx(distortion, abs=1e-6)


def test_corrected_mode_removes_the_bias(const_union):
    r = simulate(const_union, "corrected")
    np.testing.assert_allclose(r.final_state[:, 3], 50.0, atol=1e-6)
    assert r.formation_error[-1] < 1e-6


def test_eigen_margin_solves_the_characteristic_equation():
    for mu in (0.586, 1.0, 3.414, 4.414, 1.5 + 0.8j):
        T, w = eigen_margin(mu, K1, C, K3)
        s = 1j * w
        residual = s * s + K3 * s + mu * (K1 + C * s) * np.exp(-s * T)
        assert abs(residual) < 1e-9
        assert T > 0


def test_union_graph_margins():
    L = laplacian(6, UNION_EDGES)
    t_xy, mu_xy = uniform_delay_margin(np.linalg.eigvals(L), K1, C, K3)
    t_z, mu_z = uniform_delay_margin(np.linalg.eigvals(L + np.eye(6)), K1, C, K3)
    assert mu_xy.real == pytest.approx(2 + math.sqrt(2))
    assert mu_z.real == pytest.approx(3 + math.sqrt(2))
    assert t_xy == pytest.approx(0.26270, abs=1e-4)
    assert t_z == pytest.approx(0.20134, abs=1e-4)


@pytest.mark.parametrize(("factor", "stable"), [(0.9, True), (1.1, False)])
def test_simulation_converges_below_and_diverges_above_the_margin(factor, stable):
    L = laplacian(6, UNION_EDGES)
    t_z, _ = uniform_delay_margin(np.linalg.eigvals(L + np.eye(6)), K1, C, K3)
    sc = with_overrides(
        paper_like("corrected", duration=60.0),
        uniform_delay=factor * t_z,
        no_switch=True,
        projection="off",
    )
    r = simulate(sc, record_states=False)
    e = r.altitude_error
    late, mid = e[-1], e[len(e) // 2]
    if stable:
        assert late < 1e-2 and late < mid
    else:
        assert late > 100 and late > 5 * mid
    assert r.diverged is not stable
    assert r.summary()["diverged"] is not stable
