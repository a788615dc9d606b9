"""Small hand-built scenarios for core tests (independent of the YAML loader)."""

from __future__ import annotations

import math

import numpy as np

from gcs.core.scenario import (
    Autopilot,
    Gains,
    Phase,
    Reference,
    Scenario,
    Switching,
    Topology,
)
from gcs.mission.synthetic import PAPER_DELAYS, PAPER_LIMITS

ARROWHEAD = np.array(
    [(0, 0, 0), (-40, 40, 0), (-80, 80, 0), (-80, 0, 0), (-80, -80, 0), (-40, -40, 0)], float
)


def paper_like(mode="corrected", duration=150.0, pinning="altitude") -> Scenario:
    """Section 4 of the paper built directly as a Scenario (mirrors paper-section4.yaml)."""
    pos = [(20, 66, 50), (60, 56, 10), (10, 96, 40), (90, 56, 330), (43, 86, 350), (60, 86, 240)]
    spd = [15, 35, 55, 75, 65, 90]
    hdg = [36, -36, 45, -45, -20, 45]
    zd = [4, 3, 2, 1, 5, 3]
    init = np.array(
        [
            [*p, s * math.cos(math.radians(h)), s * math.sin(math.radians(h)), z]
            for p, s, h, z in zip(pos, spd, hdg, zd, strict=True)
        ]
    )
    links: dict[tuple[int, int], int] = {}
    for a, b in ((0, 1), (3, 4), (1, 2), (4, 5)):  # a = i, b = i + 1 (0-based)
        links[(b, a)] = 1  # i hears i+1: tau2
        links[(a, b)] = 2  # i+1 hears i: tau3
    links[(2, 3)] = 2
    links[(5, 0)] = 2
    topo = {
        "G1": Topology("G1", ((1, 0), (0, 1), (4, 3), (3, 4))),
        "G2": Topology("G2", ((2, 1), (1, 2), (5, 4), (4, 5))),
        "G3": Topology("G3", ((2, 3), (5, 0))),
    }
    phases = (
        Phase(
            0.0,
            "arrowhead",
            Reference.from_speed_heading(50, 0, 300),
            Switching(("G1", "G2", "G3"), 0.5),
        ),
    )
    return Scenario(
        "paper-like",
        "<tests>",
        (1, 2, 3, 4, 5, 6),
        "fixed-wing",
        init,
        {"arrowhead": ARROWHEAD},
        topo,
        links,
        PAPER_DELAYS,
        0,
        Gains(0.6, 1.1, 0.66),
        Autopilot(10, 0.3, 0.3),
        PAPER_LIMITS,
        pinning,
        phases,
        duration,
        0.01,
        mode,
    )


UNION_EDGES = sorted({e for t in paper_like().topologies.values() for e in t.edges})
