"""Shared pieces of the UDP integration tests of the formation service."""

from __future__ import annotations

import asyncio
import copy
import functools
import math
from dataclasses import replace

import numpy as np
import ports

from gcs.core.scenario import Scenario
from gcs.demo import DemoOptions, fly
from gcs.mission import load_mission

MISSIONS = __import__("pathlib").Path(__file__).resolve().parents[1] / "missions"


def free_port_block(count: int) -> int:
    """A base port with ``count`` consecutive free UDP ports (tests/ports.py: from this
    worker's own range, below the kernel's ephemeral ports)."""
    return ports.free_port_block(count)


@functools.cache
def _section4_loaded() -> Scenario:
    return load_mission(MISSIONS / "paper-section4.yaml")


def section4() -> Scenario:
    """The paper's mission, loaded once per test process and handed out as a deep copy.

    Loading runs the mission's safety checks, whose stability verdict (the switching
    cycle's monodromy eigenvalues) costs about a second on a quiet machine and several on a
    loaded one; some 40 tests per run fly this one file and none of them tests the loader
    (tests/test_mission_loader.py and tests/test_mission_safety.py load the file
    themselves). The copy keeps a test that changes an array in place from changing the
    next test's mission."""
    return copy.deepcopy(_section4_loaded())


def near_formation(sc: Scenario, spread: float = 15.0, seed: int = 1) -> Scenario:
    """The mission started near its first formation: offsets ± ``spread`` m, altitude
    ± spread around z*, speeds within ±10 % of ζ*, headings within ±10°. Converges in
    tens of seconds instead of the paper's 60 s, which keeps the UDP tests short."""
    rng = np.random.default_rng(seed)
    ph = sc.phases[0]
    r = sc.formations[ph.formation]
    n = sc.n
    zeta = np.array(ph.reference.velocity)
    speed = np.hypot(*zeta[:2]) * rng.uniform(0.9, 1.1, n)
    head = np.arctan2(zeta[1], zeta[0]) + np.radians(rng.uniform(-10, 10, n))
    init = np.zeros((n, 6))
    init[:, :2] = r[:, :2] + rng.uniform(-spread, spread, (n, 2))
    init[:, 2] = ph.reference.altitude + r[:, 2] + rng.uniform(-spread, spread, n)
    init[:, 3] = speed * np.cos(head)
    init[:, 4] = speed * np.sin(head)
    return replace(sc, initial_state=init)


def run(sc: Scenario, probe=None, **kw):
    """Fly ``sc`` through SITL + emulator + service on fresh ports; (result, emu stats)."""
    base = free_port_block(2 * sc.n)
    opt = DemoOptions(vehicle_port=base, gcs_port=base + sc.n, progress=False, **kw)
    return asyncio.run(fly(sc, opt, probe))


def subset_formation_error(pos: np.ndarray, offsets: np.ndarray, keep) -> float:
    """Max pairwise formation error (m) among the vehicles ``keep`` (indices)."""
    d = pos[list(keep)] - offsets[list(keep)]
    diff = d[:, None, :] - d[None, :, :]
    return float(np.sqrt((diff**2).sum(axis=2)).max())


async def stop_once_converged(svc, clock, formation_m: float, velocity_mps: float = math.inf):
    """End ``svc``'s flight (``request_stop``) once its latest formation and velocity errors
    are both below the given values; returns the sim time it did.

    For a test that asserts the error at the end of its flight: with the values below the
    asserted bounds, the flight stops when what it asserts has happened instead of flying
    on to its duration, which stays the ceiling (a flight that never gets there lasts it
    all and fails as before). In lockstep the stop comes at the same sim time on every
    machine."""
    while (m := svc.rec.latest()) is None or not (
        m.formation_error_m < formation_m and m.velocity_error_mps < velocity_mps
    ):
        await clock.sleep(0.5)
    svc.request_stop("the test's convergence is reached")
    return clock.now()
