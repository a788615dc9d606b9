"""Eq. 11–14 and Eq. 8 on hand-computed examples."""

import numpy as np
import pytest

from gcs.core.consensus import consensus_command, coupling, reference_bias, row_values
from gcs.core.graph import EdgeSet


def three_vehicle_chain():
    # 0 hears 1 (class 1), 1 hears 0 (class 2), 2 hears 1 (class 1)
    return EdgeSet.build(3, {(1, 0): 1, (0, 1): 2, (1, 2): 1}, self_class=0)


def test_edge_rows_start_with_self_reads():
    es = three_vehicle_chain()
    assert es.src.tolist() == [0, 1, 1, 0, 2, 1]
    assert es.dst.tolist() == [0, 0, 1, 1, 2, 2]
    assert es.is_self.tolist() == [True, False, True, False, True, False]
    assert es.starts.tolist() == [0, 2, 4]
    assert es.delay_class.tolist() == [0, 1, 0, 2, 0, 1]


def test_eq11_hand_computed():
    es = three_vehicle_chain()
    k1, c, k3 = 0.6, 2 / 1.1, 0.66
    # reads per row: (ξ, ζ) as seen by the receiver
    xi = {0: np.array([0.0, 0, 100]), 1: np.array([10.0, 5, 110]), 2: np.array([-20.0, 0, 90])}
    ze = {0: np.array([50.0, 0, 0]), 1: np.array([52.0, 1, 0]), 2: np.array([48.0, 0, 1])}
    reads = np.array([np.r_[xi[s], ze[s]] for s in es.src.tolist()])
    r = np.array([[0.0, 0, 0], [-40, 40, 0], [-80, 80, 0]])
    w = np.array([0, 1, 0, 1, 0, 1.0])[:, None]
    deg = es.degree(w[:, 0])[:, None]
    vnow = np.array([[50.0, 0, 0], [51, 1, 0], [49, 0, 0]])
    zeta = np.array([50.0, 0, 0])
    y = row_values(reads, r[es.src], k1, c)
    u = consensus_command(es, y, w, coupling(deg[:, 0], None, None), vnow, k3, k3 * zeta)
    # by hand, vehicle 0 hears 1: k1[(ξ1 − ξ0) − (r1 − r0)] + c(ζ1 − ζ0) − k3(ζ0(t) − ζ*)
    exp0 = k1 * ((xi[1] - xi[0]) - (r[1] - r[0])) + c * (ze[1] - ze[0]) - k3 * (vnow[0] - zeta)
    exp1 = k1 * ((xi[0] - xi[1]) - (r[0] - r[1])) + c * (ze[0] - ze[1]) - k3 * (vnow[1] - zeta)
    exp2 = k1 * ((xi[1] - xi[2]) - (r[1] - r[2])) + c * (ze[1] - ze[2]) - k3 * (vnow[2] - zeta)
    np.testing.assert_allclose(u, [exp0, exp1, exp2], atol=1e-12)
    # first component of vehicle 0, fully by hand
    assert u[0, 0] == pytest.approx(0.6 * (10 + 40) + (2 / 1.1) * 2 - 0)


def test_inactive_link_contributes_nothing_and_pinning_adds_leader_term():
    es = three_vehicle_chain()
    reads = np.arange(36, dtype=float).reshape(6, 6)
    r = np.zeros((3, 3))
    w = np.zeros((6, 1))
    deg = np.zeros((3, 1))
    vnow = np.zeros((3, 3))
    zeta = np.zeros(3)
    leader = np.full((3, 3), 5.0)
    mask = np.array([0.0, 0.0, 1.0])
    b = np.ones(3)
    y = row_values(reads, r[es.src], 0.6, 2.0)
    bias = reference_bias(zeta, 0.6, 2.0, 0.66, b, mask, leader)
    u = consensus_command(es, y, w, coupling(deg[:, 0], b, mask), vnow, 0.66, bias)
    self_reads = reads[es.starts]
    exp_z = -(0.6 * (self_reads[:, 2] - 5.0) + 2.0 * (self_reads[:, 5] - 0.0))
    np.testing.assert_allclose(u[:, 2], exp_z)
    np.testing.assert_allclose(u[:, :2], 0.0)


def test_eq8_is_the_special_case_k1_1_c_alpha_no_k3():
    es = EdgeSet.build(2, {(1, 0): 0, (0, 1): 0}, self_class=0)
    x = np.array([[0.0, 0, 0, 1, 0, 0], [3.0, 0, 0, 2, 0, 0]])
    reads = x[es.src]
    w = np.array([0, 1, 0, 1.0])[:, None]
    deg = np.ones((2, 1))
    alpha = 1.5
    y = row_values(reads, np.zeros((4, 3)), 1.0, alpha)
    u = consensus_command(es, y, w, coupling(deg[:, 0], None, None), x[:, 3:], 0.0, np.zeros(3))
    # Eq. 8: u_i = −Σ a_ij [(ξ_i − ξ_j) + α(ζ_i − ζ_j)]
    assert u[0, 0] == pytest.approx(-((0 - 3) + alpha * (1 - 2)))
    assert u[1, 0] == pytest.approx(-((3 - 0) + alpha * (2 - 1)))


def test_speed_references_are_clamped_into_the_speed_range():
    from gcs.core.controller import saturate_reference
    from gcs.core.scenario import Limits

    lim = Limits(10, 600, -49, 49, -1.5, 1.5, -30, 30, -5, 5)
    state = np.array([[0, 0, 0, 50.0, 0, 0]] * 4)
    refs = np.array([[900.0, 1200, 300], [3.0, 4, 300], [0.0, 0, 300], [100.0, 0, 300]])
    out, sat = saturate_reference(refs, state, lim)
    assert sat.tolist() == [True, True, True, False]
    np.testing.assert_allclose(out[0, :2], [360.0, 480.0])  # 600 along the same direction
    np.testing.assert_allclose(out[1, :2], [6.0, 8.0])  # raised to 10
    np.testing.assert_allclose(out[2, :2], [10.0, 0.0])  # along the current velocity
    np.testing.assert_allclose(out[3], refs[3])
    np.testing.assert_allclose(out[:, 2], 300.0)  # altitude references untouched


@pytest.mark.parametrize("n", [7, 3000])  # the reduceat and the bincount sums
def test_component_major_law_equals_the_row_major_one(n):
    from gcs.core.consensus import consensus_command_t, row_values_t

    rng = np.random.default_rng(n)
    links = {}
    for dst in range(n):
        for src in rng.choice(n, size=2, replace=False):
            if src != dst:
                links[(int(src), dst)] = int(rng.integers(1, 3))
    es = EdgeSet.build(n, links, self_class=0)
    reads = rng.normal(scale=100.0, size=(es.rows, 6))
    offsets = rng.normal(scale=50.0, size=(es.rows, 3))
    weights = (rng.random(es.rows) < 0.7).astype(float) * ~es.is_self
    d = coupling(es.degree(weights), np.ones(n), np.array([0.0, 0.0, 1.0]))
    vel = rng.normal(scale=40.0, size=(n, 3))
    bias = rng.normal(size=(n, 3))
    k1, c, k3 = 0.6, 2 / 1.1, 0.66
    want = consensus_command(
        es, row_values(reads, offsets, k1, c), weights[:, None], d, vel, k3, bias
    )
    y_t = row_values_t(np.ascontiguousarray(reads.T), offsets.T.copy(), k1, c)
    got = consensus_command_t(es, y_t, weights[:, None], d, vel, k3, bias)
    # k1 ξ + c ζ by two products instead of a matmul: equal up to rounding
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-10)
    got3 = consensus_command_t(es, y_t, weights, d, vel, k3, bias[0])
    want3 = consensus_command(
        es, row_values(reads, offsets, k1, c), weights[:, None], d, vel, k3, bias[0]
    )
    np.testing.assert_allclose(got3, want3, rtol=1e-13, atol=1e-10)
