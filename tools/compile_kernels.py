"""Compile every numba kernel of the project into numba's on-disk cache, in parallel.

``make test`` and ``make test-slow`` run this before pytest. The kernels are compiled with
``cache=True`` (their machine code is saved in ``__pycache__`` next to each module), but
on a fresh clone that cache is empty, and each pytest worker and each daemon a test
starts compiled what it first called: about 175 CPU seconds for the whole set on this
project's 2-core machine, paid inside the tests' time bounds (an agent test that compiled
the control kernels in-process ran into its 120 s bound under load), and more than once
where two workers compiled the same kernel before either had saved it. Here each job
below compiles one independent group of kernels, one process per core, so the workers
and the daemons load them from the cache in milliseconds. With the cache already warm
the whole run is the jobs' imports (a few seconds).

Each job runs the code path that calls its kernels with the arrays that path builds, so
the signatures compiled are the ones the flights use: a few steps of the paper's mission
offline with numba in each control law the tests fly, the formation service's and an
agent's own kernel warm-up (what their daemons run before they engage), and each wire
module's ``warm()`` (what the fleet, the service and the MQTT bridge call at start).
Nothing is kept, nothing is asserted: a kernel that a test calls with other argument types
(the equivalence tests' own arrays) is compiled in that test, as before. Without numba (no
``fast`` extra) there is nothing to compile and this exits 0.

Usage: ``python tools/compile_kernels.py [--jobs N]`` (default: one per CPU).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "missions" / "paper-section4.yaml"


def _mission():
    import dataclasses

    from gcs.mission.compile import load_mission

    sc = load_mission(MISSION)
    return dataclasses.replace(sc, duration=10 * sc.dt)


def job_offline() -> None:
    """The control law's kernels (gcs.core.kernels.jit, held, fused) in the laws the tests
    fly offline: corrected and paper mode, the paper's projection, the service's law
    (timing-robust, hold-safe) and the wire model."""
    import numpy as np

    from gcs.core.wire import MavlinkWire
    from gcs.offline.simulator import simulate
    from gcs.service.service import CONTROLLER_OPTIONS

    sc = _mission()
    simulate(sc, kernels="numba", record_states=False)
    simulate(sc, "paper", kernels="numba", record_states=False)
    simulate(sc, projection="paper", kernels="numba", record_states=False)
    simulate(sc, kernels="numba", record_states=False, **CONTROLLER_OPTIONS)
    simulate(sc, kernels="numba", record_states=False, wire=MavlinkWire(np.zeros((sc.n, 3))))


def job_service() -> None:
    """The formation service's warm-up with numba (its tick: replays, guard, control law)."""
    from gcs.core import kernels
    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import SimClock

    sc = _mission()
    daemon = FormationService(sc, ServiceOptions(), SimClock(sc.dt))
    daemon.kernels = kernels.select("numba", sc.n)
    daemon.warm_kernels()


def job_agent() -> None:
    """A formation agent's warm-up (agents always fly with numba)."""
    from gcs.agent.agent import AgentOptions, FormationAgent
    from gcs.service.mqtt import MqttSettings

    opt = AgentOptions(vehicle=2, mqtt=MqttSettings.from_url("mqtt://127.0.0.1:1", "warm"))
    FormationAgent(_mission(), opt).warm_kernels()


def job_encode() -> None:
    """The fleet's and the service's frame encoding and CRC kernels."""
    from protocol import encodejit

    encodejit.warm()


def job_rx() -> None:
    """The service's batched receive path."""
    from gcs.service import rxjit

    rxjit.warm()


def job_sim_rx() -> None:
    """The fleet's receive budget."""
    from vehicle_sim import rxjit

    rxjit.warm()


def job_text() -> None:
    """The MQTT bridge's telemetry text."""
    from gcs.service import textjit

    textjit.warm()


def job_wire() -> None:
    """Every wire module's kernels, one module after another."""
    for job in (job_rx, job_encode, job_text, job_sim_rx):
        job()


def job_daemons() -> None:
    """The service's warm-up, then an agent's: the service compiles what the control law
    has not (the replays, the guard: ~30 CPU s cold), after which the agent finds all of
    its kernels in the cache (~3 s). Side by side the two compiled the same replays twice."""
    job_service()
    job_agent()


JOBS = {
    "offline": job_offline,
    "wire": job_wire,
    "daemons": job_daemons,
    "service": job_service,
    "agent": job_agent,
    "encode": job_encode,
    "rx": job_rx,
    "sim_rx": job_sim_rx,
    "text": job_text,
}
ORDER = (("offline", "wire"), ("daemons",))
"""Two rounds of processes (each job's imports cost seconds, which is most of a run with
the cache warm). First the control law's kernels and the wire's, which share none; then
the daemons' warm-ups, which load the control law's from the cache the first round wrote
and compile the rest."""


def _run(name: str) -> tuple[str, float, int, str]:
    t0 = time.monotonic()
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, __file__, "--job", name],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    return name, time.monotonic() - t0, done.returncode, done.stderr


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--job", choices=sorted(JOBS), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.job:
        JOBS[args.job]()
        return 0
    try:
        import numba  # noqa: F401
    except ImportError:
        print("compile_kernels: numba is not installed; nothing to compile")
        return 0
    t0 = time.monotonic()
    failed = 0
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for names in ORDER:
            for name, took, rc, err in pool.map(_run, names):
                print(f"compile_kernels: {name} {'done' if rc == 0 else 'FAILED'} in {took:.1f} s")
                if rc != 0:
                    failed += 1
                    print(err[-3000:], file=sys.stderr)
    print(f"compile_kernels: {time.monotonic() - t0:.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
