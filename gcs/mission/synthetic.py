"""Synthetic scenarios of any size (docs/paper.md S10 ``ring``, ``random``), for benchmarks, tests.

Both keep the paper's gains, limits, autopilot and delay classes (τ1 self, τ2 = i hears
i+1, τ3 = i+1 hears i). Offsets form a 50 m grid; initial states are random but seeded.
"""

from __future__ import annotations

import math

import numpy as np

from fcbase.units import G0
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

PAPER_DELAYS = (
    DelayClass("self", "sinusoid", 0.01, 1.0, 0.0),
    DelayClass("tau2", "sinusoid", 0.07, 0.7, 1.0),
    DelayClass("tau3", "sinusoid", 0.08, 0.5, 2.0),
)
PAPER_LIMITS = Limits(10, 600, -5 * G0, 5 * G0, -math.pi / 2, math.pi / 2, -30, 30, -5, 5)


def grid_offsets(n: int, spacing: float = 50.0) -> np.ndarray:
    """(n, 3) offsets on a square grid in the horizontal plane, behind and left of 0."""
    side = math.ceil(math.sqrt(n))
    k = np.arange(n)
    return np.stack([-(k // side) * spacing, (k % side) * spacing, np.zeros(n)], axis=1)


def synthetic(
    n: int,
    kind: str = "ring",
    rand_deg: int = 2,
    seed: int = 0,
    duration: float = 10.0,
    dt: float = 0.01,
) -> Scenario:
    """A ring (``kind='ring'``) or ring-plus-random (``'random'``) fleet of n vehicles.

    Ring: link (l, l+1 mod n) belongs to G_{(l mod 3)+1}; G1 and G2 links are
    bidirectional, G3 links directed l → l+1 (as in the paper for n = 6). Random: each
    vehicle also gets ``rand_deg`` random in-links, each in a random graph and class.
    """
    rng = np.random.default_rng(seed)
    offsets = grid_offsets(n)
    speed = rng.uniform(30, 70, n)
    heading = rng.uniform(-0.6, 0.6, n)
    init = np.zeros((n, 6))
    init[:, :2] = offsets[:, :2] + rng.uniform(-100, 100, (n, 2))
    init[:, 2] = rng.uniform(100, 400, n)
    init[:, 3] = speed * np.cos(heading)
    init[:, 4] = speed * np.sin(heading)
    init[:, 5] = rng.uniform(-3, 3, n)
    graphs: dict[str, set[tuple[int, int]]] = {"G1": set(), "G2": set(), "G3": set()}
    links: dict[tuple[int, int], int] = {}
    for lnk in range(n):
        a, b = lnk, (lnk + 1) % n
        g = f"G{lnk % 3 + 1}"
        graphs[g].add((a, b))
        links[(a, b)] = 2  # b = a+1 hears a: tau3
        if g != "G3":
            graphs[g].add((b, a))
            links[(b, a)] = 1  # a hears a+1: tau2
    if kind == "random":
        for dst in range(n):
            for pick in rng.choice(n, size=rand_deg, replace=False):
                src = int(pick)
                if src == dst or (src, dst) in links:
                    continue
                g = f"G{int(rng.integers(1, 4))}"
                graphs[g].add((src, dst))
                links[(src, dst)] = int(rng.integers(1, 3))
    elif kind != "ring":
        raise ValueError(f"unknown synthetic scenario kind {kind!r}")
    topologies = {k: Topology(k, tuple(sorted(v))) for k, v in graphs.items()}
    phases = (
        Phase(
            0.0,
            "grid",
            Reference.from_speed_heading(50, 0, 300),
            Switching(("G1", "G2", "G3"), 0.5),
        ),
    )
    return Scenario(
        f"{kind}-{n}",
        "<synthetic>",
        tuple(range(1, n + 1)),
        "fixed-wing",
        init,
        {"grid": offsets},
        topologies,
        links,
        PAPER_DELAYS,
        0,
        Gains(0.6, 1.1, 0.66),
        Autopilot(10, 0.3, 0.3),
        PAPER_LIMITS,
        "altitude",
        phases,
        duration,
        dt,
        "corrected",
    )


def to_mission_yaml(sc: Scenario, rows: range | None = None, ids: list[int] | None = None) -> str:
    """A mission file for (a slice of) a scenario, e.g. to spawn it with ``vehicle_sim``.

    ``rows`` selects vehicles (default all) and ``ids`` renumbers them (MAVLink sysids
    must be 1..255 per link, so large fleets are split over several files). Topologies
    keep only the links inside the slice.
    """
    import math as _m

    import yaml

    rows = rows if rows is not None else range(sc.n)
    ids = ids if ids is not None else [sc.vehicle_ids[i] for i in rows]
    index = {r: vid for r, vid in zip(rows, ids, strict=True)}
    st = sc.initial_state
    ph = sc.phases[0]
    vel = ph.reference.velocity
    lim = sc.limits
    cls = {k: c.name for k, c in enumerate(sc.delay_classes)}

    doc = {
        "name": f"{sc.name}-{rows.start}-{rows.stop}",
        "fleet": {
            "profile": sc.profile,
            "vehicles": [
                {
                    "id": index[r],
                    "position": [float(x) for x in st[r, :3]],
                    "speed": float(_m.hypot(st[r, 3], st[r, 4])),
                    "heading_deg": float(_m.degrees(_m.atan2(st[r, 4], st[r, 3]))),
                    "climb_rate": float(st[r, 5]),
                }
                for r in rows
            ],
        },
        "formations": {
            name: {index[r]: [float(x) for x in off[r]] for r in rows}
            for name, off in sc.formations.items()
        },
        "reference": {
            "speed": float(_m.hypot(vel[0], vel[1])),
            "heading_deg": float(_m.degrees(_m.atan2(vel[1], vel[0]))),
            "altitude": ph.reference.altitude,
        },
        "gains": {"k1": sc.gains.k1, "k2": sc.gains.k2, "k3": sc.gains.k3},
        "autopilot": {
            "tau_v": sc.autopilot.tau_v,
            "tau_z": sc.autopilot.tau_z,
            "tau_zdot": sc.autopilot.tau_zdot,
        },
        "limits": {
            "speed": [lim.v_min, lim.v_max],
            "accel": [lim.a_min, lim.a_max],
            "heading_rate": [lim.omega_min, lim.omega_max],
            "climb_rate": [lim.zdot_min, lim.zdot_max],
            "climb_accel": [lim.zddot_min, lim.zddot_max],
        },
        "pinning": sc.pinning,
        "topologies": {
            name: {
                "edges": [
                    [index[a], index[b], cls[sc.links[(a, b)]]]
                    for a, b in topo.edges
                    if a in index and b in index
                ]
                or [[ids[0], ids[1], cls[1]]]
                if len(ids) > 1
                else []
            }
            for name, topo in sc.topologies.items()
        },
        "switching": {"sequence": list(ph.switching.sequence), "dwell": ph.switching.dwell},
        "delays": {
            "self": sc.delay_classes[sc.self_delay].as_spec(),
            "links": {
                c.name: c.as_spec() for k, c in enumerate(sc.delay_classes) if k != sc.self_delay
            },
        },
        "simulation": {"duration": sc.duration, "dt": sc.dt},
    }
    return yaml.safe_dump(doc, sort_keys=False)
