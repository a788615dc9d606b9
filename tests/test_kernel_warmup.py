"""A daemon's kernel warm-up (``FormationService.warm_kernels``,
``FormationAgent.warm_kernels``) loads every compiled kernel its flight can call, also
those a step reaches only on some ticks: after it, a projection that backs off (the
shrinking rounds fail for some vehicles, :func:`gcs.core.robust._back_off`) loads no new
machine code, nor does the exact evaluation of flagged starts (``jit.excess_max``). Before
the warm-up called ``FormationController.warm_kernels`` the first back-off of a flight
loaded ``step_scan`` (~5.5 ms at 1000 vehicles, docs/benchmarks.md).

Checked in a fresh process (numba loads a kernel's signature once per process, so another
test's calls would hide a missing one), by the signatures each dispatcher holds: no
timing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest


def _loaded() -> dict[str, list[str]]:
    import numba

    from gcs.core.kernels import fused, held, jit, replay

    return {
        f"{mod.__name__}.{name}": sorted(map(str, f.signatures))
        for mod in (jit, held, replay, fused)
        for name, f in vars(mod).items()
        if isinstance(f, numba.core.registry.CPUDispatcher)
    }


def _warmed_up(who: str):
    """The controller options and kernels of a ``who`` (service | agent) on the paper's
    mission, after its warm-up."""
    from network_helpers import section4

    from gcs.core import kernels

    sc = section4()
    if who == "service":
        from gcs.service.service import FormationService, ServiceOptions
        from protocol.clock import SimClock

        daemon = FormationService(sc, ServiceOptions(), SimClock(sc.dt))
        daemon.kernels = kernels.select("numba", sc.n)
    else:
        from gcs.agent.agent import AgentOptions, FormationAgent
        from gcs.service.mqtt import MqttSettings

        opt = AgentOptions(vehicle=2, mqtt=MqttSettings.from_url("mqtt://127.0.0.1:1", "t"))
        daemon = FormationAgent(sc, opt)
    built = []
    import gcs.core.controller as controller_mod

    real = controller_mod.FormationController.warm_kernels

    def spy(ctl):
        built.append(ctl)
        return real(ctl)

    controller_mod.FormationController.warm_kernels = spy
    try:
        daemon.warm_kernels()
    finally:
        controller_mod.FormationController.warm_kernels = real
    assert len(built) == 1, built
    return built[0], daemon.kernels


def _back_offs_load(who: str) -> None:
    """Run in a fresh process: ``who``'s warm-up, then hold-safe (or plain robust, as the
    daemon's law says) projections of hostile fleets until some vehicles back off; print
    what that loaded that the warm-up had not."""
    from test_robust_equivalence import PAPER, fleet_case

    from gcs.core import robust

    ctl, kern = _warmed_up(who)
    warm = _loaded()
    calls = {"n": 0}
    real = robust._back_off

    def spy(*a, **kw):
        calls["n"] += 1
        return real(*a, **kw)

    robust._back_off = spy
    rng = np.random.default_rng(7)
    for _ in range(12):
        slack = ctl.timing_slack
        starts, w_des, disc, hold = fleet_case(rng, 30, PAPER, slack, 5, hostile=True)
        if ctl.hold_safe:
            robust.robust_horizontal_held(starts, w_des, PAPER, disc, ctl.dt, kern)
        else:
            robust.robust_horizontal(starts, w_des, PAPER, disc, ctl.dt, hold, kern)
    after = _loaded()
    new = sorted(k for k, v in after.items() if v != warm.get(k))
    print(
        json.dumps(
            {
                "backend": kern.name,
                "hold_safe": ctl.hold_safe,
                "back_offs": calls["n"],
                "step_scan": bool(warm["gcs.core.kernels.held.step_scan"]),
                "new": new,
            }
        )
    )


def _rare_paths_load() -> None:
    """Run in a fresh process: what gcs.core.robust.warm_rare_paths alone loads."""
    from test_robust_equivalence import PAPER

    from gcs.core import kernels, robust

    robust.warm_rare_paths(PAPER, 0.02, 1, kernels.select("numba"))
    print(json.dumps(sorted(k for k, v in _loaded().items() if v)))


def _fresh(code: str) -> str:
    from agent_helpers import env

    e = env()
    e.pop("GCS_KERNELS", None)
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=e,
        capture_output=True,
        text=True,
        timeout=220,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.strip().splitlines()[-1]


@pytest.mark.timeout(240)
def test_the_rare_paths_warm_up_loads_the_back_off_and_the_exact_maxima():
    """Whatever the warm-up flight reaches, warm_rare_paths itself loads the back-off's
    scan and the exact evaluation of flagged starts (one vehicle, v_c beyond the band),
    and the hold-safe search's kernels (two vehicles commanded beyond their first step)."""
    try:
        from gcs.core import kernels

        kernels.select("numba")
    except ValueError:
        pytest.skip("numba does not import")
    got = json.loads(_fresh("import test_kernel_warmup as t; t._rare_paths_load()"))
    for name in (
        "held.step_scan",
        "jit.robust_scan",
        "jit.excess_max",
        "jit.tighten",
        "held.held_search_pruned",
        "held.held_search_top",
    ):
        assert f"gcs.core.kernels.{name}" in got, got


@pytest.mark.timeout(240)  # numba compiles its kernels once per checkout (cache=True)
@pytest.mark.parametrize("who", ["service", "agent"])
def test_after_the_warm_up_a_back_off_loads_no_kernel(who):
    try:
        from gcs.core import kernels

        kernels.select("numba")
    except ValueError:
        pytest.skip("numba does not import")
    got = json.loads(_fresh(f"import test_kernel_warmup as t; t._back_offs_load({who!r})"))
    assert got["backend"] == "numba"
    assert got["hold_safe"]  # the daemons fly the hold-safe law: step_scan's back-off
    assert got["back_offs"] > 0  # the cases do reach the back-off
    assert got["step_scan"]  # loaded by the warm-up, not by the first back-off
    assert got["new"] == [], got["new"]
