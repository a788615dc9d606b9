"""The formation controller: consensus → projection → autopilot inversion, for one fleet.

Pure: it is given the delayed reads (from the offline history or from received
telemetry) and returns autopilot references. The offline simulator and the
formation service use this same object, so both fly the same law.

Modes (NOTES S3, S3b, S5, S6):

* ``corrected`` (default): Eq. 11–14 with 2/k2, exchanged states expressed in the
  moving frame ξ − P0(s) (removes the delay bias of S3b), the ``tangential``
  projection with the exact discretised prediction in x/y and z.
* ``paper``: Eq. 11–14 as printed (repaired), the ``paper`` projection with the
  one-step Euler prediction of Eq. 15–25.
* ``basic``: Eq. 8 (k1 = 1, c = α, no reference velocity, no pinning) under the same
  delays and constraints, as a baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.core.consensus import consensus_command
from gcs.core.delays import DelayBank
from gcs.core.graph import EdgeSet
from gcs.core.inversion import Inversion
from gcs.core.projection import project_paper, project_tangential, project_vertical
from gcs.core.reference import ReferenceTrajectory
from gcs.scenario import Mode, Projection, Scenario
from vehicle_sim.model import discretise

PIN_MASKS = {"altitude": (0.0, 0.0, 1.0), "all": (1.0, 1.0, 1.0), "none": None}


def default_projection(mode: Mode) -> Projection:
    return "paper" if mode == "paper" else "tangential"


@dataclass(frozen=True)
class Command:
    """One control step's output. ``refs`` (n, 3): v_xc, v_yc (m/s), z_c (m)."""

    refs: np.ndarray
    u_raw: np.ndarray
    u: np.ndarray
    projected_xy: np.ndarray
    projected_z: np.ndarray
    fallbacks: int


class FormationController:
    """The control law of one scenario in one mode.

    Args:
        scenario: the compiled mission.
        mode: ``corrected`` | ``paper`` | ``basic``; default ``scenario.mode``.
        projection: ``tangential`` | ``paper`` | ``off``; default per mode.
    """

    def __init__(
        self, scenario: Scenario, mode: Mode | None = None, projection: Projection | None = None
    ) -> None:
        self.scenario = sc = scenario
        self.mode: Mode = mode or sc.mode
        self.projection: Projection = projection or sc.projection or default_projection(self.mode)
        self.n = n = sc.n
        self.dt = sc.dt
        self.edges = EdgeSet.build(n, dict(sc.links), sc.self_delay)
        self.delays = DelayBank(sc.delay_classes)
        self.limits = sc.limits
        ap = sc.autopilot
        self.invert = Inversion(ap.tau_v, ap.tau_z, ap.tau_zdot, n)
        disc = discretise(ap.tau_v, ap.tau_z, ap.tau_zdot, sc.dt, n)
        if self.mode == "corrected":
            self.g_xy = disc.g  # exact: v⁺ = v + τ_v(1 − e^{−Δt/τ_v}) u
            phi = disc.phi
            r = ap.tau_z / ap.tau_zdot
            self.z_A = phi[:, 1, 1] - phi[:, 1, 0] * r
            self.z_B = -phi[:, 1, 0] * ap.tau_z
        else:
            self.g_xy = np.full(n, sc.dt)
            self.z_A = np.ones(n)
            self.z_B = np.full(n, sc.dt)
        g = sc.gains
        if self.mode == "basic":
            self.k1, self.c, self.k3 = 1.0, g.alpha, 0.0
            self.pin_mask = None
        else:
            self.k1, self.c, self.k3 = g.k1, g.c, g.k3
            pm = PIN_MASKS[sc.pinning]
            self.pin_mask = None if pm is None else np.asarray(pm)
        self.use_frame = self.mode == "corrected"
        # topology weights (E,) and in-degrees (n,) per topology name, plus unions
        self._weights: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, topo in sc.topologies.items():
            w = self.edges.weights(topo.edges)
            self._weights[name] = (w[:, None], self.edges.degree(w)[:, None])
        # formation offsets of each row's sender, per formation
        self._row_offsets = {k: v[self.edges.src] for k, v in sc.formations.items()}
        self.reference = self._reference()

    # --- scenario-derived schedules -------------------------------------------------
    def _reference(self) -> ReferenceTrajectory:
        sc = self.scenario
        r0 = sc.formations[sc.phases[0].formation]
        c0 = (sc.initial_state[:, :2] - r0[:, :2]).mean(axis=0)
        return ReferenceTrajectory(
            [p.start for p in sc.phases],
            np.array([p.reference.velocity for p in sc.phases]),
            [p.reference.altitude for p in sc.phases],
            c0,
        )

    def topology_at(self, t: float) -> str:
        """Name of the topology in force at t (``A+B+C`` for a union schedule)."""
        sw = self.scenario.phase_at(t).switching
        if sw.union or len(sw.sequence) == 1:
            return "+".join(sw.sequence)
        return sw.sequence[int(np.floor(t / sw.dwell + 1e-9)) % len(sw.sequence)]

    def weights(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Row weights a_ij(t) (E, 1) and in-degrees (n, 1) of the topology in force at t."""
        name = self.topology_at(t)
        got = self._weights.get(name)
        if got is None:  # a union: build once
            w = np.zeros((self.edges.rows, 1))
            for part in name.split("+"):
                w = np.maximum(w, self._weights[part][0])
            got = self._weights[name] = (w, self.edges.degree(w[:, 0])[:, None])
        return got

    def row_ages(self, t: float) -> np.ndarray:
        """Delay τ (s) of every read row at t (E,): τ_ii on self rows, τ_ij on links."""
        return self.delays.at(t)[self.edges.delay_class]

    # --- the law ----------------------------------------------------------------------
    def command(
        self,
        t: float,
        state: np.ndarray,
        reads: np.ndarray,
        sample_times: np.ndarray,
        weights: np.ndarray,
        degree: np.ndarray,
    ) -> Command:
        """Autopilot references for the fleet at time t (s).

        Args:
            state: (n, 6) current states (ξ, ζ), used for the k3 term, the projection
                and the inversion.
            reads: (E, 6) delayed states per row of ``self.edges``, in the common frame.
            sample_times: (E,) the time (s) each read describes (t − its age).
            weights, degree: (E, 1) and (n, 1) from :meth:`weights` (possibly masked by
                link health).
        """
        phase = self.scenario.phase_at(t)
        zeta = self.reference.velocity(t)
        offsets = self._row_offsets[phase.formation]
        pin_leader = None
        if self.use_frame:
            offsets = offsets + self.reference.frame(sample_times)
        if self.pin_mask is not None:
            self_s = sample_times[self.edges.starts]
            if self.use_frame:
                pin_leader = self.reference.leader_in_frame(self_s)
            else:
                pin_leader = self.reference.leader(self_s)
        u_raw = consensus_command(
            self.edges,
            reads,
            offsets,
            weights,
            degree,
            state[:, 3:],
            zeta,
            self.k1,
            self.c,
            self.k3,
            self.pin_mask,
            pin_leader,
        )
        u, pxy, pz, fb = self.project(state, u_raw)
        return Command(self.invert(u, state), u_raw, u, pxy, pz, fb)

    def project(self, state: np.ndarray, u: np.ndarray):
        """Apply the configured projection; returns (u', changed_xy, changed_z, fallbacks)."""
        if self.projection == "off":
            none = np.zeros(self.n, dtype=bool)
            return u, none, none, 0
        out = np.empty_like(u)
        lim = self.limits
        fb = 0
        if self.projection == "tangential":
            out[:, :2], pxy = project_tangential(state[:, 3:5], u[:, :2], lim, self.g_xy, self.dt)
        else:
            out[:, :2], pxy, fb = project_paper(state[:, 3:5], u[:, :2], lim, self.dt)
        out[:, 2], pz = project_vertical(state[:, 5], u[:, 2], lim, self.z_A, self.z_B, self.dt)
        return out, pxy, pz, fb
