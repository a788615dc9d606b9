"""Offline simulation of a scenario: controller + exact plant + delayed history.

One step (Δt = scenario.dt) is: evaluate the delays, read every row's delayed state
from the history, compute the command, advance the plant, push the new state. No
Python loop over vehicles or edges. Metrics are computed per block of steps.
Sim time comes from the integer step count; the wall clock only measures run time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from gcs.core.controller import FormationController
from gcs.core.history import History
from gcs.core.metrics import (
    ViolationCounter,
    altitude_error,
    formation_error,
    max_hypot,
    velocity_error,
)
from gcs.core.model import discretise, step
from gcs.core.result import RunResult
from gcs.core.scenario import Autopilot, Mode, Projection, Scenario
from gcs.core.wire import MavlinkWire


def simulate(
    scenario: Scenario,
    mode: Mode | None = None,
    projection: Projection | None = None,
    *,
    plant_autopilot: Autopilot | None = None,
    record_every: float = 0.1,
    record_states: bool = True,
    block: int | None = None,
    progress: Callable[[int], None] | None = None,
    timing_robust: bool | str = False,
    timing_slack: int = 1,
    climb_rate: bool = False,
    wire: MavlinkWire | None = None,
    past: np.ndarray | None = None,
    kernels: str | None = None,
    hold_safe: bool = False,
) -> RunResult:
    """Fly ``scenario`` offline and return its series and metrics.

    Args:
        mode, projection: override the scenario's (see FormationController).
        plant_autopilot: time constants of the simulated plant when they differ from
            the ones the controller assumes (a model-mismatch study, docs/paper.md S2).
        record_every: period (s) of the stored per-vehicle states (plots, CSV).
        record_states: keep per-vehicle states at all (off for large benchmarks).
        block: steps per metrics block (default: :func:`metrics_block` for the fleet's
            size; the results do not depend on it).
        progress: called with the number of steps just completed, once per block.
        timing_robust: the controller's timing-robust option (off by default: offline
            every setpoint takes effect exactly on time, so the default results are the
            plain corrected law's; on, to measure what the service's robustness costs, or
            to fly offline exactly the law the service flies: ``simulate(sc,
            **gcs.service.service.CONTROLLER_OPTIONS)``).
        timing_slack: steps of slip the timing-robust option covers (1 or 2; up to
            ``MAX_CLIMB_RATE_SLACK`` with ``climb_rate``).
        climb_rate: the controller's climb-rate form (:mod:`gcs.core.climbrate`); offline
            every setpoint acts on time, so only its feasibility margins show.
        wire: model the MAVLink path (:mod:`gcs.core.wire`): the controller sees the
            float32 telemetry (its own state and the delayed reads, before t = 0 too)
            and the plant flies the float32 setpoints, exactly where a networked
            lockstep run rounds them. The series, metrics, recorded and final states are
            then those of the telemetry, as the service computes its own; the plant's
            true final state is ``extra["plant_final_state"]`` (a list). Not with
            ``climb_rate``.
        past: (m, n, 6) the fleet's states at the m steps before t = 0, oldest first (a
            flight taken over in the air, e.g. a service run's ``takeover_past``): the
            delayed reads of the first steps see them instead of the straight-line
            initial function (docs/paper.md S7).
        kernels: ``numpy`` | ``numba`` | ``auto`` (:mod:`gcs.core.kernels`; default the
            ``GCS_KERNELS`` environment variable, else numba when it imports and the fleet
            is large enough to repay its start-up): the same results, at different
            speeds. The backend is in ``extra["kernels"]`` (details.json).
        hold_safe: the controller's hold-safe horizontal references (with
            ``timing_robust``; :mod:`gcs.core.holdsafe`).
    """
    if wire is not None and climb_rate:
        raise ValueError("the wire model covers altitude setpoints only (not climb_rate)")
    if wire is not None and wire.n != scenario.n:
        raise ValueError(f"wire has {wire.n} homes for {scenario.n} vehicles")
    ctl = FormationController(
        scenario,
        mode,
        projection,
        timing_robust=timing_robust,
        timing_slack=timing_slack,
        climb_rate=climb_rate,
        kernels=kernels,
        hold_safe=hold_safe,
    )
    sc = scenario
    n, dt = sc.n, sc.dt
    steps = round(sc.duration / dt)
    ap = plant_autopilot or sc.autopilot
    plant = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, dt, n)
    horizon = ctl.delays.max_delay + 2 * dt
    hist = History(sc.initial_state, dt, horizon, past)
    state = np.array(sc.initial_state, dtype=float)
    seen = state
    if wire is not None:
        # the initial function as the telemetry shows it, sample by sample
        buf = hist.buf
        for row in range(buf.shape[1]):
            buf[:, row] = wire.observe(buf[:, row].T).T
        seen = wire.observe(state)
    rec_stride = max(1, round(record_every / dt))
    if block is None:
        block = metrics_block(n)
    elif block < 1:
        raise ValueError(f"block must be at least 1 step, got {block}")
    times = np.arange(steps + 1) * dt
    # per-step formation (index into offsets_stack) and references, for the metrics: the
    # lookups of sc.phase_at and ctl.reference, for every step at once
    formations = list(sc.formations)
    offsets_stack = np.stack([sc.formations[f] for f in formations])
    step_form = phase_formation_index(sc, formations, times)
    zeta_all, alt_all = reference_series(ctl.reference, times)
    viol = ViolationCounter(sc.limits, dt)
    # (T, n, 6) views of component-major buffers: the metrics then run along the fleet
    # axis instead of over T·n inner loops of length 3 or 6. Written as blk_c[:, k] = x.T,
    # which numpy copies row by row (assigning to blk[k] would scatter every element)
    blk_c = np.empty((6, block + 1, n))
    blk = blk_c.transpose(1, 2, 0)
    blk_c[:, 0] = seen.T
    refs_c = np.empty((3, block, n))
    blk_pxy = np.empty((block, n), dtype=bool)
    blk_pz = np.empty((block, n), dtype=bool)
    blk_sat = np.empty((block, n), dtype=bool)
    e_f = np.empty(steps + 1)
    e_v = np.empty(steps + 1)
    e_z = np.empty(steps + 1)
    rec_t: list[float] = []
    rec_s: list[np.ndarray] = []
    jit = ctl.kernels.jit
    stats = {"act_xy": 0, "act_z": 0, "backward": 0, "max_ref": 0.0, "sat": 0}
    fallbacks = 0
    fill = 0
    wall0 = time.perf_counter()

    def flush(k_end: int, m: int) -> None:
        """Metrics for the states blk[0..m] covering steps k_end−m .. k_end."""
        seg = blk[: m + 1]
        ks = slice(k_end - m, k_end + 1)
        ph_idx = step_form[ks]
        # one formation over the block (the usual case): (n, 3), broadcast by the metrics
        offs = offsets_stack[ph_idx[0]] if (ph_idx == ph_idx[0]).all() else offsets_stack[ph_idx]
        zeta = zeta_all[ks]
        alt = alt_all[ks]
        e_f[ks] = formation_error(seg[:, :, :3], offs, jit)
        e_v[ks] = velocity_error(seg[:, :, 3:], None if ctl.mode == "basic" else zeta)
        e_z[ks] = altitude_error(seg[:, :, 2], alt, offs[..., 2])
        viol.update(seg)
        if m:
            # component-major (m, n) planes: ref · v as the sum over the two axes adds it
            # (only the sign of a zero could differ, and < 0 does not see it)
            rx, ry = refs_c[0, :m], refs_c[1, :m]
            stats["max_ref"] = max(stats["max_ref"], max_hypot(rx, ry))
            dot = np.multiply(rx, blk_c[3, :m])
            dot += np.multiply(ry, blk_c[4, :m])
            stats["backward"] += int(np.count_nonzero(dot < 0))
            stats["act_xy"] += int(np.count_nonzero(blk_pxy[:m]))
            stats["act_z"] += int(np.count_nonzero(blk_pz[:m]))
            stats["sat"] += int(np.count_nonzero(blk_sat[:m]))

    if record_states:
        rec_t.append(0.0)
        rec_s.append(seen.copy())
    for k in range(steps):
        t = k * dt
        cmd = ctl.command_from_history(t, seen, hist, ctl.delays.at(t), ctl.links(t))
        if wire is None:
            state = seen = step(state, cmd.refs, plant)
        else:
            state = step(state, wire.command(cmd.refs), plant)
            seen = wire.observe(state)
        hist.push(seen)
        refs_c[:, fill] = cmd.refs.T
        blk_pxy[fill] = cmd.projected_xy
        blk_pz[fill] = cmd.projected_z
        blk_sat[fill] = cmd.saturated
        fill += 1
        blk_c[:, fill] = seen.T
        fallbacks += cmd.fallbacks
        if fill == block or k == steps - 1:
            flush(k + 1, fill)
            blk_c[:, 0] = seen.T
            fill = 0
            if progress is not None:
                progress(block if k < steps - 1 else (steps % block or block))
        if record_states and (k + 1) % rec_stride == 0:
            rec_t.append((k + 1) * dt)
            rec_s.append(seen.copy())
    if steps == 0:
        flush(0, 0)
    wall = time.perf_counter() - wall0
    return RunResult(
        scenario=sc,
        mode=ctl.mode,
        projection=ctl.projection,
        times=times,
        formation_error=e_f,
        velocity_error=e_v,
        altitude_error=e_z,
        record_times=np.array(rec_t),
        record_states=np.stack(rec_s) if record_states else None,
        violations=viol,
        final_state=seen,
        wall_time_s=wall,
        projection_active_xy=stats["act_xy"],
        projection_active_z=stats["act_z"],
        head_fallback=fallbacks,
        max_ref_speed=stats["max_ref"],
        backward_refs=stats["backward"],
        extra={
            "reference_speed_outside_band": stats["sat"],
            "timing_robust": ctl.timing_robust,
            "timing_robust_fallbacks": ctl.robust_fallbacks,
            "kernels": ctl.kernels.describe(),
            **(
                {}
                if wire is None
                else {"wire": "mavlink-float32", "plant_final_state": state.tolist()}
            ),
        },
    )


METRICS_BLOCK_SAMPLES = 200_000
"""Vehicle-steps per metrics block (:func:`metrics_block`)."""


def metrics_block(n: int) -> int:
    """Steps per metrics block for a fleet of n: at most 100, and about
    :data:`METRICS_BLOCK_SAMPLES` vehicle-steps (a block of 10 000 vehicles' states is then
    ~10 MB, which stays in cache between the steps that write it and the metrics that read
    it; 100 steps of them, 48 MB, did not: measured in docs/benchmarks.md)."""
    return max(1, min(100, METRICS_BLOCK_SAMPLES // max(n, 1)))


def phase_formation_index(sc: Scenario, formations: list[str], times: np.ndarray) -> np.ndarray:
    """Index into ``formations`` of the formation of ``sc.phase_at(t)`` for every t (T,):
    the phase in force is the last of the leading run of phases[1:] with start <= t."""
    idx = np.zeros(len(times), dtype=np.intp)
    live = np.ones(len(times), dtype=bool)
    for j, ph in enumerate(sc.phases[1:], start=1):
        live &= ph.start <= times
        idx[live] = j
    per_phase = np.array([formations.index(ph.formation) for ph in sc.phases], dtype=np.intp)
    return per_phase[idx]


def reference_series(ref, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ζ*(t) (T, 3) and z*(t) (T,) of a :class:`~gcs.core.reference.ReferenceTrajectory`
    at every t: the values of its ``velocity`` and ``altitude``, looked up at once."""
    if ref.single_segment:
        seg = np.zeros(len(times), dtype=np.intp)
    else:
        seg = np.maximum(np.searchsorted(ref.starts, times, side="right") - 1, 0)
    return ref.velocities[seg], ref.altitudes[seg].astype(float)
