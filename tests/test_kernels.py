"""The numba kernels (gcs.core.kernels.jit) give the numpy code's results, bit for bit.

Bitwise, not within a tolerance: both backends perform the same IEEE operations in the same
order (the kernels' module doc says how), so any difference is a bug. ``np.array_equal``
treats 0.0 and −0.0 as equal, the one thing the two may differ in.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from gcs.core import controller
from gcs.core import kernels as kern
from gcs.core.controller import FormationController
from gcs.core.history import History
from gcs.core.projection import project_tangential, project_vertical
from gcs.mission import load_mission
from gcs.mission.synthetic import synthetic
from gcs.offline import simulate

ROOT = Path(__file__).resolve().parents[1]
NUMPY = kern.select("numpy")
NUMBA = kern.select("numba")


def test_selection_by_name_and_environment(monkeypatch):
    assert NUMPY.name == "numpy" and NUMPY.jit is None
    assert NUMBA.name == "numba" and NUMBA.jit is not None
    monkeypatch.setattr(kern, "_resolved", {})
    monkeypatch.setenv(kern.ENV, "numpy")
    assert kern.select().name == "numpy"
    assert kern.select().why == "GCS_KERNELS=numpy"
    monkeypatch.setattr(kern, "_resolved", {})
    monkeypatch.delenv(kern.ENV)
    assert kern.select().name == "numba"  # auto: numba imports here
    big = kern.AUTO_MIN_VEHICLES
    assert FormationController(synthetic(big, duration=0.1)).kernels.name == "numba"
    # a small fleet would not win back numba's start-up: numpy, and numba not even imported
    small = FormationController(synthetic(6, duration=0.1))
    assert small.kernels.name == "numpy" and small.kernels.why == f"auto: 6 < {big} vehicles"
    assert kern.select("numba", 6).name == "numba"  # asked for: always
    monkeypatch.setenv(kern.ENV, "fortran")
    with pytest.raises(ValueError, match="GCS_KERNELS: kernels must be one of auto, numpy"):
        kern.select()


def test_a_small_fleet_process_never_imports_numba():
    """numba's start-up (about a second) is not paid by processes flying small fleets."""
    code = (
        "import sys; from dataclasses import replace; from gcs.mission import load_mission;"
        "from gcs.offline import simulate;"
        "sc = load_mission('missions/paper-section4.yaml');"
        "r = simulate(replace(sc, duration=0.05));"
        "print(r.extra['kernels']['backend'], 'numba' in sys.modules)"
    )
    env = {k: v for k, v in os.environ.items() if k != kern.ENV}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=60, check=True,
    )  # fmt: skip
    assert out.stdout.split() == ["numpy", "False"]


def test_without_numba_auto_falls_back_and_an_explicit_request_fails(monkeypatch):
    monkeypatch.setattr(kern, "_resolved", {})
    monkeypatch.setitem(sys.modules, "gcs.core.kernels.jit", None)  # import → ImportError
    monkeypatch.delattr(kern, "jit", raising=False)  # (the package's attribute would answer)
    got = kern.select("auto")
    assert got.name == "numpy" and got.jit is None and "not importable" in got.why
    with pytest.raises(ValueError, match="numba does not import"):
        kern.select("numba")


def _limits():
    return synthetic(4, duration=0.1).limits


@pytest.mark.parametrize("g_scalar", [True, False])
def test_tangential_kernel_is_the_numpy_projection(g_scalar):
    """Random fleets with every branch: inside, outside the band, outside the sector on
    either side, at rest (no heading), a zero predicted velocity, speeds far outside the
    band, and exact boundary points."""
    lim = _limits()
    dt = 0.01
    rng = np.random.default_rng(3)
    ctl = FormationController(synthetic(4, duration=0.1), kernels=NUMBA)
    for _ in range(40):
        n = 500
        scale = rng.choice([0.0, 1e-12, 1.0, 30.0, 60.0, 300.0], size=n)
        ang = rng.uniform(-np.pi, np.pi, n)
        v = np.stack([np.cos(ang), np.sin(ang)], axis=1) * scale[:, None]
        kick = rng.choice([0.0, 0.01, 1.0, 50.0, 500.0], size=n)
        u = rng.normal(size=(n, 2)) * kick[:, None]
        g = 0.01 if g_scalar else rng.uniform(0.005, 0.01, n)
        u[:20] = -v[:20] / g if g_scalar else -v[:20] / g[:20, None]  # w = 0
        want, want_changed = project_tangential(v, u, lim, g, dt)
        out = np.empty((n, 2))
        changed = np.empty(n, dtype=bool)
        ga = np.atleast_1d(np.asarray(g, dtype=float))
        NUMBA.jit.tangential_step(
            v, u, ga, g_scalar, lim.v_min, lim.v_max, lim.a_min, lim.a_max,
            *ctl._wedge, 1e-9, dt, out, changed,
        )  # fmt: skip
        assert np.array_equal(out, want)
        assert np.array_equal(changed, want_changed)
        assert changed.any() and not changed.all()


def test_tangential_kernel_at_the_band_edges_is_the_numpy_projection():
    """|w| within 1e-16 … 1e-2 (relative) of either end of its acceleration and speed
    band, inside the sector: where the kernel keeps u without hypot, and where not."""
    lim = _limits()
    dt = 0.01
    g = 0.01
    rng = np.random.default_rng(11)
    ctl = FormationController(synthetic(4, duration=0.1), kernels=NUMBA)
    n = 4000
    speed = np.concatenate([
        rng.uniform(lim.v_min, lim.v_max, n // 2),
        rng.choice([lim.v_min, lim.v_max], n // 4) * (1 + rng.choice([-1, 1], n // 4) * 1e-3),
        rng.uniform(0.0, 2 * lim.v_max, n // 4),
    ])  # fmt: skip
    lo = np.minimum(np.maximum(lim.v_min, speed + lim.a_min * dt), speed + lim.a_max * dt)
    hi = np.maximum(np.minimum(lim.v_max, speed + lim.a_max * dt), speed + lim.a_min * dt)
    rel = rng.choice([0.0, 1e-16, -1e-16, 3e-15, -3e-15, 1e-12, -1e-12, 1e-9, -1e-9, 1e-2], n)
    target = np.where(rng.random(n) < 0.5, lo, hi) * (1 + rel)
    ang = rng.uniform(-np.pi, np.pi, n)
    turn = rng.uniform(-0.5, 0.5, n) * lim.omega_max * dt  # inside the sector
    v = np.stack([np.cos(ang), np.sin(ang)], axis=1) * speed[:, None]
    w = np.stack([np.cos(ang + turn), np.sin(ang + turn)], axis=1) * target[:, None]
    u = (w - v) / g
    want, want_changed = project_tangential(v, u, lim, g, dt)
    out = np.empty((n, 2))
    changed = np.empty(n, dtype=bool)
    NUMBA.jit.tangential_step(
        v, u, np.array([g]), True, lim.v_min, lim.v_max, lim.a_min, lim.a_max,
        *ctl._wedge, 1e-9, dt, out, changed,
    )  # fmt: skip
    assert np.array_equal(out, want) and np.array_equal(changed, want_changed)
    assert 0.2 < changed.mean() < 0.8


def test_vertical_kernel_is_the_numpy_projection():
    lim = _limits()
    rng = np.random.default_rng(4)
    n = 3000
    zdot = rng.normal(scale=20.0, size=n)
    uz = rng.normal(scale=5.0, size=n) * rng.choice([0.0, 0.1, 1.0, 100.0], size=n)
    A = rng.uniform(0.9, 1.0, n)
    B = rng.uniform(0.001, 0.01, n)
    want, want_changed = project_vertical(zdot, uz, lim, A, B, 0.01)
    out = np.empty(n)
    changed = np.empty(n, dtype=bool)
    NUMBA.jit.vertical_step(
        zdot, uz, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, A, B, 0.01, out,
        changed,
    )  # fmt: skip
    assert np.array_equal(out, want) and np.array_equal(changed, want_changed)
    assert changed.any() and not changed.all()


@pytest.mark.parametrize(
    ("name", "mode", "table"),
    [
        ("random", None, True),  # the moving frame, one reference segment
        ("ring", "paper", True),  # no frame
        ("random", "basic", True),
        ("reconfigure", None, True),  # two reference segments: the frame per class
        ("random", None, False),  # more (class, vehicle) pairs than rows allow: per row
    ],
)
def test_reads_from_the_history_are_the_same(name, mode, table, monkeypatch):
    """command_from_history (numba: row values per delay class and vehicle, summed per
    receiver) gives numpy's command on the rows read from the history, bit for bit,
    at delays inside and beyond the history's horizon."""
    if name == "reconfigure":
        sc = load_mission(ROOT / "missions" / "paper-reconfigure.yaml")
        sc = replace(sc, phases=(sc.phases[0], replace(sc.phases[1], start=4.0)))
    else:
        sc = synthetic(300, name, duration=1.0)
    if not table:
        monkeypatch.setattr(controller, "CLASS_TABLE_ROWS", 0)
    a, b = (FormationController(sc, mode, kernels=k) for k in (NUMPY, NUMBA))
    assert b._class_rows is table
    h = History(sc.initial_state, sc.dt, a.delays.max_delay + 2 * sc.dt)
    rng = np.random.default_rng(5)
    e = a.edges
    nan_steps = 0
    for k in range(70):
        t = 4.0 + (k - 30) * 0.013  # both sides of the reference switch at 4 s
        state = sc.initial_state + rng.normal(scale=[30, 30, 5, 15, 15, 3], size=(sc.n, 6))
        if k == 60:  # a non-finite state: every row summed (inf·0 is NaN), then read back
            state[1, 0], state[2, 4] = np.inf, np.nan
        h.push(state)
        tau = a.delays.at(t) * (rng.uniform(0.0, 1.5) if k % 3 else 1.0)  # beyond too
        with np.errstate(invalid="ignore"):  # the non-finite steps
            reads = h.read_classes(tau, e.delay_class, e.src)
            want = a.command(t, state, reads, t - tau.take(e.delay_class), a.links(t))
        for c in (a, b):
            with np.errstate(invalid="ignore"):
                got = c.command_from_history(t, state, h, tau, c.links(t))
            assert np.array_equal(got.u_raw, want.u_raw, equal_nan=True)
            if k < 60:
                for f in ("refs", "u", "projected_xy", "projected_z", "saturated"):
                    assert np.array_equal(getattr(got, f), getattr(want, f)), f
                assert not np.isnan(want.u_raw).any()
        nan_steps += bool(np.isnan(want.u_raw).any())
    assert want.projected_xy.any() and nan_steps > 0


def test_the_inversion_kernel_flags_the_speed_band_as_numpy():
    """The speed-band flag skips hypot away from the band's edges: |v_c| at, next to and
    near v_min and v_max, zero, NaN, ±inf and huge values, for several bands."""
    rng = np.random.default_rng(8)
    edge = np.array([1.0, 1 + 1e-16, 1 - 1e-16, 1 + 1e-12, 1 - 1e-12, 1 + 1e-9, 1 - 1e-9,
                     1 + 2e-9, 1 - 2e-9, 1.01, 0.99])  # fmt: skip
    for v_min, v_max in [(10.0, 600.0), (0.0, 30.0), (1e-200, 1e200), (5.0, 5.0)]:
        speeds = np.concatenate([
            edge * v_min, edge * v_max, [0.0, 1e-300, 1e300, np.inf, -np.inf, np.nan],
            rng.uniform(0.0, 2.0 * max(v_max, 1.0), 200),
        ])  # fmt: skip
        ang = rng.uniform(-np.pi, np.pi, speeds.shape[0])
        ang[:6] = [0.0, np.pi / 2, np.pi, 0.3, -2.0, np.pi / 4]  # axis-aligned: exact |v|
        n = speeds.shape[0]
        state = np.zeros((n, 6))
        with np.errstate(invalid="ignore"):
            state[:, 3] = speeds * np.cos(ang)
            state[:, 4] = speeds * np.sin(ang)
        u = np.zeros((n, 3))
        u[n // 2 :] = rng.normal(size=(n - n // 2, 3)) * 1e-3  # a + τ·u as well
        tv, ratio, tz = np.full(n, 10.0), np.full(n, 1.0), np.full(n, 0.3)
        refs = np.empty((n, 3))
        outside = np.empty(n, dtype=bool)
        NUMBA.jit.invert(u, state, tv, ratio, tz, v_min, v_max, refs, outside)
        vc = np.hypot(refs[:, 0], refs[:, 1])
        assert np.array_equal(outside, (vc < v_min) | (vc > v_max)), (v_min, v_max)
        assert outside.any() and not outside.all()


@pytest.mark.parametrize(
    ("mode", "projection", "robust"),
    [
        ("corrected", None, False),
        ("paper", None, False),
        ("basic", None, False),
        ("corrected", "off", False),
        ("corrected", None, True),  # the service's law: timing-robust projection (numpy)
    ],
)
def test_controller_steps_are_the_same_for_random_states(mode, projection, robust):
    """Steps of each backend from random states and reads, most vehicles projected."""
    sc = synthetic(200, "random", duration=1.0)
    rng = np.random.default_rng(6)
    a, b = (
        FormationController(sc, mode, projection, timing_robust=robust, kernels=k)
        for k in (NUMPY, NUMBA)
    )
    for k in range(20):
        t = k * 0.37
        state = sc.initial_state + rng.normal(scale=[30, 30, 5, 15, 15, 3], size=(sc.n, 6))
        reads = state[a.edges.src] + rng.normal(size=(a.edges.rows, 6))
        times = t - a.row_ages(t)
        ca, cb = (c.command(t, state, reads, times, c.links(t)) for c in (a, b))
        for f in ("refs", "u_raw", "u", "projected_xy", "projected_z", "saturated"):
            assert np.array_equal(getattr(ca, f), getattr(cb, f)), f
        assert ca.fallbacks == cb.fallbacks
        if projection is None:
            assert ca.projected_xy.any() and ca.projected_z.any()


def _same_run(sc, **kw):
    ra, rb = (simulate(sc, kernels=k, **kw) for k in ("numpy", "numba"))
    assert ra.extra["kernels"]["backend"] == "numpy"
    assert rb.extra["kernels"]["backend"] == "numba"
    assert np.array_equal(ra.final_state, rb.final_state)
    assert np.array_equal(ra.record_states, rb.record_states)
    for f in ("formation_error", "velocity_error", "altitude_error"):
        assert np.array_equal(getattr(ra, f), getattr(rb, f)), f
    assert ra.violations.counts == rb.violations.counts
    for f in ("projection_active_xy", "projection_active_z", "head_fallback", "backward_refs"):
        assert getattr(ra, f) == getattr(rb, f), f
    return ra


@pytest.mark.parametrize("mode", ["corrected", "paper", "basic"])
def test_the_paper_mission_flies_the_same(mode):
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    r = _same_run(replace(sc, duration=8.0), mode=mode)
    assert r.projection_active_xy > 0 and r.projection_active_z > 0


@pytest.mark.parametrize("name", ["tight-limits", "paper-reconfigure"])
def test_the_other_missions_fly_the_same(name):
    sc = load_mission(ROOT / "missions" / f"{name}.yaml")
    if len(sc.phases) > 1:  # the switch at 4 s instead of 75 s: reads across it, frame_t
        sc = replace(sc, phases=(sc.phases[0], replace(sc.phases[1], start=4.0)))
    r = _same_run(replace(sc, duration=min(sc.duration, 8.0)))
    assert r.projection_active_xy > 0


def test_timing_robust_and_random_fleets_fly_the_same():
    """The timing-robust projection stays numpy; the kernels around it must not change it."""
    sc = load_mission(ROOT / "missions" / "paper-section4.yaml")
    _same_run(replace(sc, duration=5.0), timing_robust=True)
    _same_run(synthetic(150, "random", duration=2.0), record_states=True)
