"""Property tests of the constraint layer (issue 10): random fleets, graphs, delays within
the margin, limits from wide to very tight, initial states inside the limits. Corrected
mode's realised states never exceed any of the five limits (1e-9 relative), and the
formation error falls below 1e-2 m whenever the unconstrained law converges (the limits
always allow the formation at the reference speed here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from gcs.core.analysis import check_scenario
from gcs.core.scenario import (
    Autopilot,
    DelayClass,
    Gains,
    Limits,
    Phase,
    Reference,
    Scenario,
    Switching,
    Topology,
)
from gcs.offline import simulate

LIMIT_NAMES = ("speed", "accel", "heading_rate", "climb_rate", "climb_accel")
REL = 1e-9
DT = 0.05


def random_scenario(seed: int, tightness: float, delay_frac: float, switching: bool) -> Scenario:
    """A random fleet (3–6 vehicles) on a random digraph with a spanning tree.

    ``tightness`` ∈ [0, 1] moves every limit from wide (0) to very tight (1);
    ``delay_frac`` is the largest delay as a fraction of the union's uniform-delay margin.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    v_ref = float(rng.uniform(15, 60))
    heading = float(rng.uniform(-math.pi, math.pi))
    t = tightness
    # limits, geometric between a wide and a very tight value
    lerp = lambda wide, tight: wide * (tight / wide) ** t  # noqa: E731
    band = lerp(0.9, 0.08) * v_ref
    v_min = max(0.0, v_ref - band * rng.uniform(0.3, 1.0))
    v_max = v_ref + band * rng.uniform(0.3, 1.0)
    a = lerp(40.0, 0.6)
    w = lerp(1.5, 0.12)
    zd = lerp(25.0, 2.0)
    zdd = lerp(5.0, 0.6)
    lim = Limits(v_min, v_max, -a, a, -w, w, -zd, zd, -zdd, zdd)
    # a random spanning tree rooted at 0 plus a few extra edges
    order = rng.permutation(n)
    edges = set()
    for k in range(1, n):
        parent = order[int(rng.integers(0, k))]
        edges.add((int(parent), int(order[k])))
    for _ in range(int(rng.integers(0, n))):
        a_, b_ = (int(x) for x in rng.choice(n, 2, replace=False))
        edges.add((a_, b_))
    edges = sorted(edges)
    links = {e: int(rng.integers(1, 3)) for e in edges}
    if switching and len(edges) >= 2:
        k = int(rng.integers(2, 4))
        parts = [[] for _ in range(k)]
        for i, e in enumerate(rng.permutation(len(edges))):
            parts[i % k].append(edges[e])
        topo = {f"G{i + 1}": Topology(f"G{i + 1}", tuple(p)) for i, p in enumerate(parts)}
        sw = Switching(tuple(topo), float(rng.choice([0.1, 0.25, 0.5])))
    else:
        topo = {"G": Topology("G", tuple(edges))}
        sw = Switching(("G",), 0.5)
    formation = rng.uniform(-60, 60, (n, 3)) * np.array([1.0, 1.0, 0.2])
    pos = formation + rng.uniform(-80, 80, (n, 3)) * np.array([1.0, 1.0, 0.3])
    pos[:, 2] += 300.0
    speed = rng.uniform(max(v_min, 0.5), v_max, n)
    hdg = heading + rng.uniform(-1.5, 1.5, n)
    zdot = rng.uniform(-zd, zd, n) * 0.9
    init = np.column_stack([pos, speed * np.cos(hdg), speed * np.sin(hdg), zdot])
    # long enough for the slowest catch-up the speed band allows: a gap of e_f(0) closes
    # at no more than min(v_max − v*, v* − v_min)
    d = pos - formation
    gap = float(np.max(np.linalg.norm(d[:, None] - d[None], axis=2)))
    slack = min(v_max - v_ref, v_ref - v_min)
    duration = float(min(600.0, 80.0 + 2.5 * gap / slack))

    def build(h: float) -> Scenario:
        classes = (
            DelayClass("self", "constant", 0.2 * h),
            DelayClass("a", "sinusoid", h, float(rng.uniform(0.1, 1.0)), 0.3),
            DelayClass("b", "constant", 0.7 * h),
        )
        return Scenario(
            f"random-{seed}",
            "<hypothesis>",
            tuple(range(1, n + 1)),
            "fixed-wing",
            init,
            {"f": formation},
            topo,
            links,
            classes,
            0,
            Gains(0.6, 1.1, 0.66),
            Autopilot(10.0, 0.3, 0.3),
            lim,
            "altitude",
            (Phase(0.0, "f", Reference.from_speed_heading(v_ref, heading, 300.0), sw),),
            duration,
            DT,
        )

    margin = check_scenario(build(0.01)).margin
    return build(delay_frac * margin)


# 15 random fleets flown to convergence: ~50 s of CPU, in `make test-slow` (CI runs both)
@pytest.mark.slow
@pytest.mark.timeout(600)
@settings(
    max_examples=15,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 2**31 - 1),
    tightness=st.floats(0.0, 1.0),
    delay_frac=st.floats(0.0, 0.4),
    switching=st.booleans(),
)
def test_corrected_mode_keeps_every_limit_and_reaches_the_formation(
    seed, tightness, delay_frac, switching
):
    sc = random_scenario(seed, tightness, delay_frac, switching)
    note(f"n={sc.n} limits={sc.limits} delays={[c.bound for c in sc.delay_classes]}")
    r = simulate(sc, "corrected", record_states=False)
    for name in LIMIT_NAMES:
        assert r.violations.worst[name] <= REL, (name, r.violations.worst)
    assert not r.diverged
    free = simulate(sc, "corrected", "off", record_states=False)
    note(f"unconstrained {free.formation_error[-1]:.3g} m, constrained {r.formation_error[-1]:.3g}")
    if free.formation_error[-1] < 1e-3 and not free.diverged:
        assert r.formation_error[-1] < 1e-2
