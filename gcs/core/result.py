"""What a run produced, and the rules of its ``summary.json``: one record for both runs.

The offline simulator (:mod:`gcs.offline.simulator`) and the formation service
(:mod:`gcs.service`) each return a :class:`RunResult`, so both write the same files
and are judged by the same divergence and convergence rules. Pure data and numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.core.metrics import ViolationCounter, convergence_time
from gcs.core.projection import CANNOT_ENFORCE
from gcs.core.scenario import Mode, Projection, Scenario

CONVERGENCE_THRESHOLD_M = 0.5
DIVERGENCE_GROWTH = 10.0


def diverged(times: np.ndarray, errors: list[np.ndarray], final_state, phase_start: float) -> bool:
    """The documented divergence rule of ``summary.json``.

    A run has diverged when any error series or the final state holds a non-finite
    value, or when an error (formation, velocity or altitude) grows over the last third of
    the last phase — from the mission time ``phase_start`` of its last event (0 without
    events) to the end — by more than ``DIVERGENCE_GROWTH`` (10×) and ends above where
    that phase started. A converging run shrinks over that window, a bounded oscillation
    does not grow tenfold, an unstable loop grows exponentially.
    """
    if not np.all(np.isfinite(final_state)):
        return True
    t = np.asarray(times)
    if t.size == 0:
        return False
    t_a = max(float(t[0]), min(float(phase_start), float(t[-1])))
    k_a = int(np.searchsorted(t, t_a - 1e-9))
    k_w = int(np.searchsorted(t, t_a + (2.0 / 3.0) * (float(t[-1]) - t_a) - 1e-9))
    for series in errors:
        e = np.asarray(series, dtype=float)
        if e.size == 0:
            continue
        if not np.all(np.isfinite(e)):
            return True
        k_w_ = min(k_w, e.size - 1)
        end, mid, start = e[-1], e[k_w_], e[min(k_a, e.size - 1)]
        if end > DIVERGENCE_GROWTH * max(mid, 1e-12) and end > start:
            return True
    return False


@dataclass
class RunResult:
    """Everything a run produced. Series are at the full control rate (steps + 1 samples)."""

    scenario: Scenario
    mode: Mode
    projection: Projection
    times: np.ndarray
    formation_error: np.ndarray
    velocity_error: np.ndarray
    altitude_error: np.ndarray
    record_times: np.ndarray
    record_states: np.ndarray | None
    violations: ViolationCounter
    final_state: np.ndarray
    wall_time_s: float
    projection_active_xy: int = 0
    projection_active_z: int = 0
    head_fallback: int = 0
    max_ref_speed: float = 0.0
    backward_refs: int = 0
    extra: dict = field(default_factory=dict)
    control_steps: int | None = None
    """Control steps flown, when the series is sampled more coarsely (the service)."""

    @property
    def diverged(self) -> bool:
        """See :func:`diverged` (the rule documented in the README)."""
        t_end = float(self.times[-1]) if len(self.times) else 0.0
        starts = [p.start for p in self.scenario.phases if p.start <= t_end]
        return diverged(
            self.times,
            [self.formation_error, self.velocity_error, self.altitude_error],
            self.final_state,
            max(starts, default=0.0),
        )

    @property
    def steps(self) -> int:
        return self.control_steps if self.control_steps is not None else len(self.times) - 1

    def summary(self) -> dict:
        """The ``summary.json`` record (exactly the documented keys, SI units; a service
        run adds its counts of refused telemetry and guarded setpoints and its pacing
        figures, :data:`NETWORK_SUMMARY_KEYS`)."""
        service = {}
        if "telemetry_rejected" in self.extra:
            service = {
                "telemetry_rejected": self.extra["telemetry_rejected"],
                "setpoints_guarded": sum(self.extra["setpoint_guard"]["total"].values()),
            }
        return {
            "formation_error_m": float(self.formation_error[-1]),
            "velocity_error_mps": float(self.velocity_error[-1]),
            "altitude_error_m": float(self.altitude_error[-1]),
            "convergence_time_s": convergence_time(
                self.times, self.formation_error, CONVERGENCE_THRESHOLD_M
            ),
            "violations": dict(self.violations.counts),
            "diverged": bool(self.diverged),
            "sim_time_s": float(self.times[-1]),
            "wall_time_s": float(self.wall_time_s),
            "steps": int(self.steps),
            "vehicles": int(self.scenario.n),
            "mode": self.mode,
            "projection": self.projection,
            **service,
            # a networked run (serve, demo) adds its pacing figures
            **{k: self.extra[k] for k in NETWORK_SUMMARY_KEYS if k in self.extra},
        }

    def details(self) -> dict:
        """Diagnostics beyond the summary (docs/paper.md S11 "also reported")."""
        n_steps = max(self.steps, 1)
        return {
            "worst_relative_exceedance": dict(self.violations.worst),
            "total_accel_over_limit": self.violations.total_accel_over,
            "projection_active_fraction_xy": self.projection_active_xy
            / (n_steps * self.scenario.n),
            "projection_active_fraction_z": self.projection_active_z / (n_steps * self.scenario.n),
            "head_fallback": self.head_fallback,
            "projection_cannot_enforce": list(CANNOT_ENFORCE.get(self.projection, ())),
            "max_reference_speed_mps": self.max_ref_speed,
            "backward_speed_references": self.backward_refs,
            "wall_time_per_sim_second": self.wall_time_s / max(float(self.times[-1]), 1e-12),
            "convergence_time_1pct_s": convergence_time(
                self.times, self.formation_error, 0.01 * float(self.formation_error[0])
            ),
            "velocity_convergence_time_s": convergence_time(self.times, self.velocity_error, 0.5),
            **self.extra,
        }


NETWORK_SUMMARY_KEYS = (
    "control_ticks",
    "skipped_ticks",
    "lockstep_waits_expired",
    "achieved_speed",
    "requested_speed",
    "lockstep",
)
"""Extra summary.json keys of a networked run: control ticks run and step slots skipped
(the service woke too late for them; the vehicles held the previous setpoint one step
more), lockstep waits that expired, sim seconds per wall second achieved and requested,
and whether it ran in lockstep (docs/service.md, "Pacing figures")."""
