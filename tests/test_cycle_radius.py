"""The switching-cycle radius (gcs.core.margin.cycle_radius, sparse gather + ring buffer)
against the dense reference it replaced, on random small cycles and the paper mission."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core.analysis import _channels, _cycle
from gcs.core.margin import _channel_plant, cycle_radius, feedback_row
from gcs.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]


def dense_cycle_radius(n, cycle, self_age, gains, pinned, plant, dt) -> float:
    """The previous implementation: dense K @ X and a full shift-register copy each step,
    QR for the complement of the floating mode (kept verbatim as the reference)."""
    ages = [self_age] + [a for edges, _ in cycle for *_, a in edges]
    slots = max(2, math.ceil(max(ages) / dt - 1e-12) + 1)
    D = 2 * n * slots
    A, b = plant
    X = np.eye(D)
    m = 2 * n
    for edges, steps in cycle:
        K = feedback_row(n, edges, self_age, gains, pinned, dt, slots)
        for _ in range(steps):
            u = K @ X
            new = np.empty((m, D))
            cur = X[:m].reshape(n, 2, D)
            new3 = new.reshape(n, 2, D)
            new3[:, 0] = A[0, 0] * cur[:, 0] + A[0, 1] * cur[:, 1] + b[0] * u
            new3[:, 1] = A[1, 0] * cur[:, 0] + A[1, 1] * cur[:, 1] + b[1] * u
            X[m:] = X[:-m].copy()
            X[:m] = new
        norm = np.abs(X).max()
        if not np.isfinite(norm) or norm > 1e100:
            return math.inf
    if not pinned:
        common = np.zeros(D)
        common[0::2] = 1.0
        q, _ = np.linalg.qr(np.column_stack([common, np.eye(D)[:, 1:]]))
        Q = q[:, 1:]
        X = Q.T @ X @ Q
    return float(np.max(np.abs(np.linalg.eigvals(X))))


def random_cycle(rng: np.random.Generator, n: int, dt: float):
    """2-3 topologies of random directed edges with random ages up to 8 steps."""
    cycle = []
    for _ in range(int(rng.integers(2, 4))):
        edges = []
        for dst in range(n):
            for src in rng.choice(n, size=int(rng.integers(1, 3)), replace=False):
                if int(src) != dst:
                    edges.append((int(src), dst, float(rng.uniform(0.0, 8 * dt))))
        cycle.append((edges, int(rng.integers(1, 30))))
    return cycle


@pytest.mark.parametrize("seed", range(12))
def test_matches_dense_reference_on_random_cycles(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 6))
    dt = 0.01
    cycle = random_cycle(rng, n, dt)
    self_age = float(rng.uniform(0.0, 3 * dt))
    gains = (float(rng.uniform(0.2, 1.5)), float(rng.uniform(0.2, 1.5)), float(rng.uniform(0.2, 1)))
    for channel in ("xy", "z"):
        plant = _channel_plant(channel, dt, 10.0, 0.3, 0.3)
        for pinned in (False, True):
            ref = dense_cycle_radius(n, cycle, self_age, gains, pinned, plant, dt)
            got = cycle_radius(n, cycle, self_age, gains, pinned, plant, dt)
            assert math.isfinite(got) == math.isfinite(ref)
            if math.isfinite(ref):
                assert got == pytest.approx(ref, rel=1e-11, abs=1e-12), (channel, pinned)


def test_unbounded_growth_is_infinite_in_both() -> None:
    """Gains far too high for the delays: the state overflows 1e100, the radius is inf."""
    dt = 0.01
    cycle = [([(0, 1, 0.05), (1, 0, 0.05)], 4000)]
    plant = _channel_plant("xy", dt, 10.0, 0.3, 0.3)
    args = (2, cycle, 0.05, (200.0, 50.0, 0.1), False, plant, dt)
    with np.errstate(over="ignore", invalid="ignore"):  # the reference overflows on its way
        assert dense_cycle_radius(*args) == math.inf
    assert cycle_radius(*args) == math.inf


@pytest.mark.parametrize("scale", [1.0, 1.25, 2.0])
def test_paper_mission_radii_match_dense_reference(scale: float) -> None:
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    ph = sc.phases[0]
    cyc, self_age = _cycle(sc, ph.switching.sequence, ph.switching.dwell, scale)
    g, ap = sc.gains, sc.autopilot
    for name, pinned in _channels(sc):
        plant = _channel_plant(
            "xy" if name == "horizontal" else "z", sc.dt, ap.tau_v, ap.tau_z, ap.tau_zdot
        )
        args = (sc.n, cyc, self_age, (g.k1, g.c, g.k3), pinned, plant, sc.dt)
        ref = dense_cycle_radius(*args)
        got = cycle_radius(*args)
        assert 0.0 < ref < 1.0
        assert got == pytest.approx(ref, rel=1e-11, abs=1e-12), name
