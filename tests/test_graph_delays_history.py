"""Graphs (Eq. 9, docs/paper.md S10), delay processes (Assumption 1, S7) and the history reads."""

import math

import numpy as np
from scenarios import UNION_EDGES, paper_like

from gcs.core.delays import DelayBank
from gcs.core.graph import has_spanning_tree, laplacian, laplacian_eigenvalues
from gcs.core.history import History
from gcs.core.scenario import DelayClass


def test_union_of_the_paper_graphs_has_the_documented_spectrum():
    ev = laplacian_eigenvalues(6, UNION_EDGES)
    np.testing.assert_allclose(
        np.real(ev), [0, 2 - math.sqrt(2), 1, 2, 3, 2 + math.sqrt(2)], atol=1e-9
    )


def test_no_single_graph_and_not_g1_g2_has_a_spanning_tree():
    sc = paper_like()
    t = sc.topologies
    for name in ("G1", "G2", "G3"):
        assert not has_spanning_tree(6, t[name].edges)
    assert not has_spanning_tree(6, t["G1"].edges + t["G2"].edges)
    assert has_spanning_tree(6, UNION_EDGES)


def test_laplacian_rows_sum_to_zero_and_follow_eq9():
    L = laplacian(3, [(1, 0), (2, 0)])
    assert L.tolist() == [[2, -1, -1], [0, 0, 0], [0, 0, 0]]


def test_sinusoid_delays_match_notes_s7():
    bank = DelayBank(paper_like().delay_classes)
    for t in (0.0, 0.37, 12.5):
        exp = [
            0.005 * (1 + math.sin(2 * math.pi * 1.0 * t + 0)),
            0.035 * (1 + math.sin(2 * math.pi * 0.7 * t + 1)),
            0.040 * (1 + math.sin(2 * math.pi * 0.5 * t + 2)),
        ]
        np.testing.assert_allclose(bank.at(t), exp, atol=1e-15)
    d = [c.derivative_bound for c in paper_like().delay_classes]
    np.testing.assert_allclose(d, [0.0314159, 0.1539380, 0.1256637], rtol=1e-5)


def test_random_delays_are_seeded_bounded_continuous_and_lipschitz():
    c = DelayClass("r", "random", 0.08, knot_spacing=0.1, seed=4)
    a, b = DelayBank([c]), DelayBank([c])
    ts = np.arange(0, 300, 0.01)  # crosses several knot blocks
    va = np.array([a.at(t)[0] for t in ts])
    vb = np.array([b.at(t)[0] for t in ts])
    assert va.tolist() == vb.tolist()
    assert va.min() >= 0 and va.max() <= 0.08
    slope = np.abs(np.diff(va)) / 0.01
    assert slope.max() <= c.derivative_bound + 1e-9
    assert va.std() > 0.01  # it does vary
    other = DelayBank([DelayClass("r", "random", 0.08, knot_spacing=0.1, seed=5)])
    assert other.at(1.234)[0] != a.at(1.234)[0]


def test_hermite_reads_reproduce_a_cubic_trajectory_exactly():
    dt = 0.01

    def traj(t):
        p = np.array([t**3 - t, 2 * t**2, 5.0 - t])
        v = np.array([3 * t**2 - 1, 4 * t, -1.0])
        return np.r_[p, v]

    h = History(np.array([traj(0.0)] * 2), dt, 0.1)
    for k in range(1, 40):
        h.push(np.array([traj(k * dt)] * 2))
    ages = np.array([0.0, 0.0123, 0.05, 0.0899, 0.01])
    who = np.array([0, 1, 0, 1, 1])
    got = h.read(ages, who)
    exp = np.array([traj(39 * dt - a) for a in ages])
    np.testing.assert_allclose(got[:, :3], exp[:, :3], atol=1e-12)  # cubic: exact
    np.testing.assert_allclose(got[:, 3:], exp[:, 3:], atol=3 * dt * dt)  # linear velocity


def test_history_initial_function_is_straight_line_flight():
    x0 = np.array([[10.0, 20.0, 300.0, 50.0, -5.0, 1.0]])
    h = History(x0, 0.01, 0.1)
    got = h.read(np.array([0.0, 0.035, 0.08]), np.array([0, 0, 0]))
    for row, age in zip(got, (0.0, 0.035, 0.08), strict=True):
        np.testing.assert_allclose(row[:3], x0[0, :3] - age * x0[0, 3:], atol=1e-12)
        np.testing.assert_allclose(row[3:], x0[0, 3:])


def test_history_clips_ages_beyond_its_horizon():
    h = History(np.array([[0.0, 0, 0, 1.0, 0, 0]]), 0.01, 0.05)
    far = h.read(np.array([10.0]), np.array([0]))
    oldest = h.read(np.array([h.max_age]), np.array([0]))
    assert far.tolist() == oldest.tolist()
    assert h.max_age >= 0.05


def test_per_class_reads_equal_per_row_reads_bit_for_bit():
    rng = np.random.default_rng(3)
    h = History(rng.normal(size=(40, 6)), 0.01, 0.2)
    for _ in range(57):
        h.push(rng.normal(size=(40, 6)))
    row_class = rng.integers(0, 3, 400)
    who = rng.integers(0, 40, 400)
    for per_class in ([0.0, 0.0337, 0.08], [0.01, 0.02, 5.0], [1e-9, 0.07, 0.2]):
        ages = np.array(per_class)
        want = h.read(ages[row_class], who)
        got = h.read_classes(ages, row_class, who)
        assert np.array_equal(got, want)
