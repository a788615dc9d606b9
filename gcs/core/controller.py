"""The formation controller: consensus → projection → autopilot inversion, for one fleet.

Pure: it is given the delayed reads (from the offline history or from received
telemetry) and returns autopilot references. The offline simulator and the
formation service use this same object, so both fly the same law.

Modes (docs/paper.md S3, S3b, S5, S6):

* ``corrected`` (default): Eq. 11–14 with 2/k2, exchanged states expressed in the
  moving frame ξ − P0(s) (removes the delay bias of S3b), the ``tangential``
  projection with the exact discretised prediction in x/y and z.
* ``paper``: Eq. 11–14 as printed (repaired), the ``paper`` projection with the
  one-step Euler prediction of Eq. 15–25.
* ``basic``: Eq. 8 (k1 = 1, c = α, no reference velocity, no pinning) under the same
  delays, plus the chosen projection, as a baseline.

The prediction follows the projection, not the mode: ``tangential`` always predicts with
the discretised autopilot itself (so its admissible set is the set of realised next
states), ``paper`` with the printed Euler step. ``off`` is the unconstrained law.

Nothing is changed after the projection: the references sent are exactly the inversion
of the projected command, so (with the plant the controller assumes) the realised next
state is the projected one. In particular the speed band [v_min, v_max] is enforced
inside the projection, on the next state, and never by clamping the speed reference
|v_c| = |v + τ_v u|, which with τ_v = 10 s lies far outside [v_min, v_max] whenever the
vehicle turns or accelerates hard (a clamp there shortens u and breaks every limit the
projection enforced). :func:`saturate_reference` is kept only as a tool for a last
guard in front of real autopilots; the controller never calls it.

``timing_robust`` (a controller parameter, off by default, on in the formation service):
the setpoint must keep every limit whether it takes effect on time, up to
``timing_slack`` steps early or late, or is held up to ``timing_slack + 1`` steps
(:mod:`gcs.core.robust`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from gcs.core.consensus import consensus_command_t, coupling, reference_bias, row_values_t
from gcs.core.delays import DelayBank
from gcs.core.graph import EdgeSet
from gcs.core.history import History
from gcs.core.inversion import Inversion
from gcs.core.kernels import Kernels, select
from gcs.core.model import discretise
from gcs.core.projection import (
    project_paper,
    project_tangential,
    project_vertical,
    wedge_applies,
    wedge_rays,
)
from gcs.core.reference import ReferenceTrajectory
from gcs.core.robust import project_robust, warm_rare_paths
from gcs.core.scenario import Mode, Projection, Scenario

_NO_VEL = np.zeros(3)
_NO_FRAME = np.zeros((0, 3))
PIN_MASKS = {"altitude": (0.0, 0.0, 1.0), "all": (1.0, 1.0, 1.0), "none": None}


def default_projection(mode: Mode) -> Projection:
    return "paper" if mode == "paper" else "tangential"


@dataclass(frozen=True)
class Links:
    """The active links at one instant: row weights a_ij (E, 1), in-degrees (n, 1) and the
    coupling D (n, 3) of :func:`gcs.core.consensus.coupling`."""

    weights: np.ndarray
    degree: np.ndarray
    coupling: np.ndarray


@dataclass(frozen=True)
class Command:
    """One control step's output. ``refs`` (n, 3): v_xc, v_yc (m/s), z_c (m)."""

    refs: np.ndarray
    u_raw: np.ndarray
    u: np.ndarray
    projected_xy: np.ndarray
    projected_z: np.ndarray
    fallbacks: int
    saturated: np.ndarray
    """(n,) vehicles whose speed reference |v_c| lies outside [v_min, v_max]. Nothing is
    clamped (see the module doc); a real autopilot that clamps its references would
    change these steps."""


def saturate_reference(refs: np.ndarray, state: np.ndarray, lim) -> tuple[np.ndarray, np.ndarray]:
    """Clamp the speed references |v_c| (n,) into [v_min, v_max], keeping their direction.

    Not part of any control law (the controller never calls it): the inversion asks the
    slow Eq. 5 autopilot (τ_v = 10 s) for references far beyond the vehicle's speed range
    while it manoeuvres (v_c = v + τ_v u), and clamping those changes the realised step.
    It is a tool for a last, counted guard in front of an autopilot that would refuse
    such references. A zero reference with v_min > 0 is pushed along the current
    velocity. Returns (refs, clamped mask).
    """
    vc = refs[:, :2]
    speed = np.hypot(vc[:, 0], vc[:, 1])
    low = speed < lim.v_min
    high = speed > lim.v_max
    sat = low | high
    if not sat.any():
        return refs, sat
    out = refs.copy()
    target = np.where(high, lim.v_max, lim.v_min)
    zero = speed <= 1e-12
    along = np.where(zero[:, None], state[:, 3:5], vc)
    norm = np.hypot(along[:, 0], along[:, 1])
    norm = np.where(norm > 0, norm, 1.0)
    scaled = along * (target / norm)[:, None]
    scaled[zero & (np.hypot(state[:, 3], state[:, 4]) == 0)] = (lim.v_min, 0.0)
    out[:, :2] = np.where(sat[:, None], scaled, vc)
    return out, sat


CLASS_TABLE_ROWS = 4
""":meth:`FormationController.command_from_history` computes the row values per (delay
class, vehicle) when there are at most this many such pairs per read row (a table entry
costs about a quarter of a row's gather and interpolation: it is a vectorised loop)."""

MAX_CLIMB_RATE_SLACK = 25
"""Steps of timing slip the climb-rate form may be asked to cover (a quarter second; the
horizontal robust set then checks 51 starts held 26 steps each)."""


class FormationController:
    """The control law of one scenario in one mode.

    Args:
        scenario: the compiled mission.
        mode: ``corrected`` | ``paper`` | ``basic``; default ``scenario.mode``.
        projection: ``tangential`` | ``paper`` | ``off``; default per mode.
        start_time: mission time (s) of ``scenario.initial_state``.
        timing_robust: make every setpoint feasible whether it takes effect one step
            early, on time or one step late, or is held two steps (``tangential``
            projection only; see :mod:`gcs.core.robust`). The controller then keeps the
            previous step's reference between calls. ``"auto"``: on with the
            tangential projection, off with ``paper`` (the printed one) and ``off``.
        timing_slack: with ``timing_robust``, how many steps early or late a setpoint
            may take effect (it is then held up to ``timing_slack + 1`` steps).
        climb_rate: the vertical reference goes out as a climb-rate setpoint, feasible
            however long it is held (:mod:`gcs.core.climbrate`); with ``timing_robust``
            its start may slip ``timing_slack`` ≤ :data:`MAX_CLIMB_RATE_SLACK` steps.
            Without ``timing_robust`` it changes nothing here. The returned references
            are (v_xc, v_yc, z_c) either way, z_c the on-time equivalent.
        hold_safe: with ``timing_robust``, the horizontal reference also keeps every
            limit however long it is held, from every start, and its speed |v_c| stays
            inside [v_min, v_max], so an autopilot's clamp of the speed setpoint never
            changes it (:mod:`gcs.core.holdsafe`): a tick that cannot keep up leaves a
            setpoint in force that is still feasible.
        kernels: ``numpy`` | ``numba`` | ``auto`` or a resolved
            :class:`gcs.core.kernels.Kernels`; default :func:`gcs.core.kernels.select`
            (the ``GCS_KERNELS`` environment variable, else numba when it imports and the
            fleet has at least ``AUTO_MIN_VEHICLES``). The
            same results either way; numba runs the consensus sums, the tangential and
            vertical projection and the inversion as compiled loops (the paper and the
            timing-robust projections stay numpy).
    """

    def __init__(
        self,
        scenario: Scenario,
        mode: Mode | None = None,
        projection: Projection | None = None,
        start_time: float = 0.0,
        timing_robust: bool | Literal["auto"] = False,
        timing_slack: int = 1,
        climb_rate: bool = False,
        kernels: str | Kernels | None = None,
        hold_safe: bool = False,
    ) -> None:
        self.kernels = kernels if isinstance(kernels, Kernels) else select(kernels, scenario.n)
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
        self.disc = disc
        if self.projection != "paper":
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
        if timing_robust == "auto":
            timing_robust = self.projection == "tangential"
        self.timing_robust = bool(timing_robust)
        if self.timing_robust and self.projection != "tangential":
            raise ValueError(
                f"timing_robust needs the tangential projection, not {self.projection!r}"
            )
        self.climb_rate = bool(climb_rate)
        top = MAX_CLIMB_RATE_SLACK if self.climb_rate else 2
        if not 1 <= int(timing_slack) <= top:  # z_c held: 3 steps is too much for τ_z = 0.3 s
            raise ValueError(f"timing_slack must be 1 … {top}, got {timing_slack}")
        self.timing_slack = int(timing_slack)
        self.hold_safe = bool(hold_safe) and self.timing_robust
        self._last_refs: np.ndarray | None = None
        """(m, n, 3) the references of the last m ≤ timing_slack steps, newest first (a
        view of :attr:`_refs_ring`, rewritten by the next steps: read, not kept)."""
        self._refs_ring: np.ndarray | None = None
        self._refs_at = 0
        self.robust_fallbacks = 0
        """Vehicle-steps where the timing-robust set was empty (on-time limits still kept)."""
        self._robust_work: dict = {}
        """project_robust's work arrays, kept between steps (``work``: no page faults)."""
        self.pin_b = np.ones(n)
        # active links per topology name (unions are added on first use)
        self._links: dict[str, Links] = {}
        for name, topo in sc.topologies.items():
            self._links[name] = self.links_from_weights(self.edges.weights(topo.edges))
        # formation offsets of each row's sender, per formation
        self._row_offsets = {k: v[self.edges.src] for k, v in sc.formations.items()}
        self._row_offsets_t = {k: np.ascontiguousarray(v.T) for k, v in self._row_offsets.items()}
        # command_from_history with numba: row values per (delay class, vehicle)
        self._offsets_t = {k: np.ascontiguousarray(v.T) for k, v in sc.formations.items()}
        self._classes_used = np.zeros(len(sc.delay_classes), dtype=bool)
        self._classes_used[self.edges.delay_class] = True
        self._self_class = self.edges.delay_class[self.edges.starts]
        self._class_table: np.ndarray | None = None
        e = self.edges
        self._row_index = e.delay_class * n + e.src
        self._row_bounds = np.append(e.starts, e.rows).astype(np.intp)
        self._self_index = self._row_index[e.starts]
        self._live: dict[int, tuple] = {}
        self._class_rows = int(self._classes_used.sum()) * n <= CLASS_TABLE_ROWS * self.edges.rows
        self.start_time = float(start_time)
        self.reference = self._reference()
        self._bias_cache: dict[int, np.ndarray] = {}
        lim = self.limits
        ang = (lim.omega_min * self.dt, lim.omega_max * self.dt)
        self._wedge = None
        """(cos, sin) of the tangential projection's rays e^{iβ_lo}, e^{iβ_hi} and of
        e^{−iμ}, when the compiled kernel applies (kernels.jit.tangential_step)."""
        if wedge_applies(*ang):
            rays = wedge_rays(float(ang[0]), float(ang[1]))
            self._wedge = tuple(x for e in rays for x in (e.real, e.imag))
        self._g_xy = np.atleast_1d(np.asarray(self.g_xy, dtype=float))

    # --- scenario-derived schedules -------------------------------------------------
    def _reference(self) -> ReferenceTrajectory:
        """The virtual leader, centred on the fleet as it is at ``start_time`` (the state
        in ``scenario.initial_state``): c0 = mean(ξ − r) − P0(start_time) horizontally."""
        sc = self.scenario
        r0 = sc.formations[sc.phase_at(self.start_time).formation]
        centre = (sc.initial_state[:, :2] - r0[:, :2]).mean(axis=0)
        ref = ReferenceTrajectory(
            [p.start for p in sc.phases],
            np.array([p.reference.velocity for p in sc.phases]),
            [p.reference.altitude for p in sc.phases],
            np.zeros(2),
        )
        p_start = ref.frame(np.array([self.start_time]))[0, :2]
        return ReferenceTrajectory(
            [p.start for p in sc.phases],
            np.array([p.reference.velocity for p in sc.phases]),
            [p.reference.altitude for p in sc.phases],
            centre - p_start,
        )

    def use_reference(self, reference: ReferenceTrajectory) -> None:
        """Fly ``reference`` as the virtual leader instead of the one centred on this
        controller's own fleet (a formation agent flies one row of a larger fleet with
        the fleet's leader, not one centred on its neighbourhood: gcs.agent)."""
        self.reference = reference
        self._bias_cache.clear()

    def topology_at(self, t: float) -> str:
        """Name of the topology in force at t (``A+B+C`` for a union schedule)."""
        sw = self.scenario.phase_at(t).switching
        if sw.union or len(sw.sequence) == 1:
            return "+".join(sw.sequence)
        return sw.sequence[int(np.floor(t / sw.dwell + 1e-9)) % len(sw.sequence)]

    def links_from_weights(self, w: np.ndarray) -> Links:
        """Links for row weights ``w`` (E,) — e.g. a topology masked by link health."""
        w = np.asarray(w, dtype=float).reshape(-1)
        deg = self.edges.degree(w)
        return Links(w[:, None], deg[:, None], coupling(deg, self.pin_b, self.pin_mask))

    def links(self, t: float) -> Links:
        """The links of the topology in force at t."""
        name = self.topology_at(t)
        got = self._links.get(name)
        if got is None:  # a union of the cycle: build once
            w = np.zeros(self.edges.rows)
            for part in name.split("+"):
                w = np.maximum(w, self._links[part].weights[:, 0])
            got = self._links[name] = self.links_from_weights(w)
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
        links: Links,
        starts: np.ndarray | None = None,
    ) -> Command:
        """Autopilot references for the fleet at time t (s).

        Args:
            state: (n, 6) current states (ξ, ζ), used for the k3 term, the projection
                and the inversion.
            reads: (E, 6) delayed states per row of ``self.edges``, in the common frame.
            sample_times: (E,) the time (s) each read describes (t − its age).
            links: from :meth:`links` (or :meth:`links_from_weights` for masked links).
            starts: with ``timing_robust``, further (m, n, 6) states the references
                may take effect from (:func:`gcs.core.robust.project_robust`
                ``extra_starts``).
        """
        phase = self.scenario.phase_at(t)
        ref = self.reference
        jit = self.kernels.jit
        if jit is not None:
            u_raw = self._consensus_jit(jit, t, state, reads, sample_times, links, phase)
            return self._finish_jit(jit, state, u_raw, starts)
        # component-major (3, E) rows: numpy runs along the row axis (consensus.py)
        offsets = self._row_offsets_t[phase.formation]
        offsets = offsets + ref.frame_t(sample_times) if self.use_frame else offsets.copy()
        y = row_values_t(reads.T, offsets, self.k1, self.c)
        u_raw = consensus_command_t(
            self.edges,
            y,
            links.weights,
            links.coupling,
            state[:, 3:],
            self.k3,
            self._bias(t, sample_times[self.edges.starts]),
        )
        u, pxy, pz, fb = self.project(state, u_raw, starts)
        refs = self.invert(u, state)
        self._keep_refs(refs)
        vc = np.hypot(refs[:, 0], refs[:, 1])
        outside = (vc < self.limits.v_min) | (vc > self.limits.v_max)
        return Command(refs, u_raw, u, pxy, pz, fb, outside)

    def command_from_history(
        self, t: float, state: np.ndarray, hist: History, tau: np.ndarray, links: Links
    ) -> Command:
        """:meth:`command` with the delayed reads taken from ``hist`` at the delays ``tau``
        (M,) s of the delay classes (``self.delays.at(t)``), as the offline simulator
        makes them: row r reads vehicle ``edges.src[r]`` as of ``tau[edges.delay_class[r]]``
        s before t. The same Command as ``command(t, state, hist.read_classes(tau,
        delay_class, src), t - tau[delay_class], links)``, bit for bit.

        With numba the row values are computed once per (delay class, vehicle) instead of
        once per row, and summed per receiver from that table
        (:mod:`gcs.core.kernels.fused`): no (E, 6) reads, ages or sample times.
        """
        jit = self.kernels.jit
        e = self.edges
        if jit is None or not self._class_rows:
            reads = hist.read_classes(tau, e.delay_class, e.src)
            return self.command(t, state, reads, t - tau.take(e.delay_class), links)
        phase = self.scenario.phase_at(t)
        tau = np.asarray(tau, dtype=float)
        ring, wcls = hist.class_grid(tau)
        times = t - tau  # each class's sample time, as t - ages gives it per row
        frame_mode = 1 if self.use_frame else 0
        fshift = self.reference.frame(times) if self.use_frame else np.zeros((tau.shape[0], 3))
        C = tau.shape[0]
        used = self._classes_used
        if used.shape[0] != C:
            raise ValueError(f"{C} delays for {used.shape[0]} delay classes")
        Y = self._class_table
        if Y is None:
            Y = self._class_table = np.zeros((3, C, self.n))
        finite = jit.class_values(
            hist.buf, ring, wcls, used, self._offsets_t[phase.formation], frame_mode, fshift,
            float(self.k1), float(self.c), Y,
        )  # fmt: skip
        bias = self._bias(t, times.take(self._self_class))
        bias = np.asarray(bias, dtype=float).reshape(-1, 3)
        # every row, or (all values finite: y·0 adds nothing) the links in force only
        index, weights, bounds = self._live_rows(links) if finite else self._all_rows(links)
        u = np.empty((self.n, 3))
        jit.class_consensus(
            Y.reshape(3, -1), index, weights, bounds, self._self_index, links.coupling,
            state[:, 3:], float(self.k3), bias, u,
        )  # fmt: skip
        return self._finish_jit(jit, state, u, None)

    def _all_rows(self, links: Links) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every row's table entry (delay class · n + sender), weight and the receivers'
        row bounds (n + 1,), for :func:`gcs.core.kernels.fused.class_consensus`."""
        return self._row_index, links.weights.reshape(-1), self._row_bounds

    def _live_rows(self, links: Links) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_all_rows` of the rows with a nonzero weight (a topology of a switching
        cycle holds a third of the links), kept per Links object."""
        got = self._live.get(id(links))
        if got is None or got[0] is not links:
            if len(self._live) >= 16:
                self._live.clear()
            w = links.weights.reshape(-1)
            live = np.flatnonzero(w)
            bounds = np.searchsorted(live, self._row_bounds).astype(np.intp)
            got = (links, self._row_index.take(live), w.take(live), bounds)
            self._live[id(links)] = got
        return got[1], got[2], got[3]

    def _finish_jit(self, jit, state, u_raw, starts) -> Command:
        """Projection and inversion of the consensus command u_raw (n, 3), numba backend."""
        u, pxy, pz, fb = self.project(state, u_raw, starts)
        refs = np.empty((self.n, 3))
        outside = np.empty(self.n, dtype=bool)
        inv, lim = self.invert, self.limits
        jit.invert(u, state, inv.tau_v, inv.ratio, inv.tau_z, lim.v_min, lim.v_max, refs, outside)
        self._keep_refs(refs)
        return Command(refs, u_raw, u, pxy, pz, fb, outside)

    def _keep_refs(self, refs: np.ndarray) -> None:
        """With ``timing_robust``, remember the references of the last steps: the newest
        before the kept ones, at most ``timing_slack`` (what ``np.stack`` of them gives),
        as a view of a buffer twice as deep that the newest is written in front of (the
        kept ones move to its back once every ``timing_slack`` steps, not all of them every
        step: 20 steps of (n, 3) at Δt 0.01 s)."""
        if not self.timing_robust:
            return
        k = self.timing_slack
        old = self._last_refs
        ring = self._refs_ring
        if old is None or old.shape[1:] != refs.shape or ring is None:
            ring = self._refs_ring = np.empty((2 * k, *refs.shape))
            at, m = 2 * k - 1, 1
        else:
            at, m = self._refs_at - 1, min(old.shape[0] + 1, k)
            if at < 0:  # the front is reached: the kept ones to the back
                ring[2 * k - m + 1 :] = ring[: m - 1]
                at = 2 * k - m
        ring[at] = refs
        self._refs_at = at
        self._last_refs = ring[at : at + m]

    def _consensus_jit(self, jit, t, state, reads, sample_times, links, phase) -> np.ndarray:
        """u (n, 3) of :func:`row_values_t` + :func:`consensus_command_t` in one compiled
        pass (kernels.jit.consensus): the same operations in the same order."""
        ref = self.reference
        times = np.ascontiguousarray(sample_times, dtype=float)
        frame_mode, fvel, frame = 0, _NO_VEL, _NO_FRAME
        if self.use_frame:
            if ref.single_segment:
                frame_mode, fvel = 1, ref.velocities[0]
            else:  # frame() and frame_t() compute the same values
                frame_mode, frame = 2, ref.frame(times)
        bias = self._bias(t, times[self.edges.starts])
        bias = np.asarray(bias, dtype=float).reshape(-1, 3)
        u = np.empty((self.n, 3))
        jit.consensus(
            np.asarray(reads, dtype=float),
            self._row_offsets[phase.formation],
            frame_mode,
            fvel,
            times,
            frame,
            float(self.k1),
            float(self.c),
            self.edges.starts,
            links.weights.reshape(-1),
            links.coupling,
            state[:, 3:],
            float(self.k3),
            bias,
            u,
        )
        return u

    def _bias(self, t: float, self_s: np.ndarray) -> np.ndarray:
        """β of the reference and the pinning at t (docs/paper.md S4): ξ_0 at the self
        reads' sample times ``self_s`` (n,)."""
        ref = self.reference
        zeta = ref.velocity(t)
        if self.pin_mask is None:
            return self.k3 * zeta
        if self.use_frame:
            # ξ_0 − P0 is constant within a reference segment: cache it per segment
            seg = ref.segment(t)
            if ref.segment(float(self_s.min())) == seg:
                got = self._bias_cache.get(seg)
                if got is None:
                    got = self._bias_cache[seg] = reference_bias(
                        zeta,
                        self.k1,
                        self.c,
                        self.k3,
                        self.pin_b,
                        self.pin_mask,
                        ref.leader_in_frame(self_s),
                    )
                return got
            leader = ref.leader_in_frame(self_s)
        else:
            leader = ref.leader(self_s)
        return reference_bias(zeta, self.k1, self.c, self.k3, self.pin_b, self.pin_mask, leader)

    def project(self, state: np.ndarray, u: np.ndarray, starts: np.ndarray | None = None):
        """Apply the configured projection; returns (u', changed_xy, changed_z, fallbacks).
        ``starts``: see :meth:`command` (timing-robust only)."""
        if self.projection == "off":
            none = np.zeros(self.n, dtype=bool)
            return u, none, none, 0
        out = np.empty_like(u)
        lim = self.limits
        fb = 0
        if self.timing_robust:
            return self._project_robust(state, u, starts)
        jit = self.kernels.jit
        if self.projection == "tangential" and jit is not None and self._wedge is not None:
            pxy = np.empty(self.n, dtype=bool)
            g = self._g_xy
            jit.tangential_step(
                state[:, 3:5], u[:, :2], g, g.shape[0] == 1, lim.v_min, lim.v_max,
                lim.a_min, lim.a_max, *self._wedge, 1e-9, self.dt, out[:, :2], pxy,
            )  # fmt: skip
        elif self.projection == "tangential":
            out[:, :2], pxy = project_tangential(state[:, 3:5], u[:, :2], lim, self.g_xy, self.dt)
        else:
            out[:, :2], pxy, fb = project_paper(state[:, 3:5], u[:, :2], lim, self.dt)
        if jit is not None:
            pz = np.empty(self.n, dtype=bool)
            jit.vertical_step(
                state[:, 5], u[:, 2], lim.zdot_min, lim.zdot_max, lim.zddot_min,
                lim.zddot_max, self.z_A, self.z_B, self.dt, out[:, 2], pz,
            )  # fmt: skip
        else:
            out[:, 2], pz = project_vertical(state[:, 5], u[:, 2], lim, self.z_A, self.z_B, self.dt)
        return out, pxy, pz, fb

    def warm_kernels(self) -> None:
        """Load the compiled kernels that this law calls only on some steps, which a
        warm-up step need not reach: with ``timing_robust``, the back-off bisection and
        the exact evaluation of flagged starts (:func:`gcs.core.robust.warm_rare_paths`).
        A daemon's kernel warm-up calls it after its throwaway steps; nothing of this
        controller changes."""
        if self.timing_robust:
            hold = 1 if self.hold_safe else self.timing_slack + 1
            warm_rare_paths(self.limits, self.dt, hold, self.kernels)

    def _project_robust(self, state: np.ndarray, u: np.ndarray, starts=None):
        """The timing-robust tangential projection (:mod:`gcs.core.robust`)."""
        ap = self.scenario.autopilot
        out, pxy, pz, fb = project_robust(
            state,
            u,
            self._last_refs,
            self.limits,
            self.disc,
            ap.tau_z,
            ap.tau_zdot,
            self.dt,
            self.timing_slack,
            self.climb_rate,
            starts,
            kernels=self.kernels,
            hold_safe=self.hold_safe,
            work=self._robust_work,
        )
        self.robust_fallbacks += int(np.count_nonzero(fb))
        return out, pxy, pz, 0
