"""An agent's control tick: the service's :class:`gcs.service.tick.ControlTick` over the
neighbourhood scenario (:mod:`gcs.agent.local`), reading its neighbours at the delays it
measures.

Everything is the service's: the prediction of the own vehicle over the references it was
sent, the uplink-lag estimate, the controller with its projection and wall-clock
feasibility, the last setpoint guard. Three things differ:

* **the reads** (:meth:`AgentTick.row_reads`): a neighbour's row is its newest accepted
  state, read at its stamp, so the row's delay is the one measured, t_cmd − stamp
  (corrected mode: the moving frame P0(s) is taken at that stamp, which removes the
  delay's bias whatever the delay; paper mode: the state as it is, as printed). With
  ``inject_delays`` the row is read at t_cmd − τ_ij (the mission's delay) when that is
  older than the newest state, so a fast network still flies the mission's delays; the
  delay is then max(τ_ij, measured). The agent's own row is read as the service reads
  it: at t_cmd − τ_ii with injection, else at t_cmd (its own state is not delayed);
* **the uplink lag** is the own vehicle's, not a fleet median (:meth:`observe_lag`);
* **the neighbour log** names lost and rejoined neighbours; whether the fleet's graph has
  a spanning tree is not the agent's to know.
"""

from __future__ import annotations

import logging

import numpy as np

from gcs.core.reference import ReferenceTrajectory
from gcs.core.scenario import Scenario
from gcs.core.tracks import TrackStore
from gcs.service.tick import ControlTick

log = logging.getLogger("gcs.agent")


class NeighbourLog:
    """Logs neighbours lost or rejoined (the :class:`gcs.service.tick.NeighbourWatch`
    of an agent); appended to ``events`` with their mission time."""

    def __init__(self, events: list) -> None:
        self.events = events
        self._prev: np.ndarray | None = None

    def update(self, sc: Scenario, tau: float, alive: np.ndarray) -> None:
        prev, self._prev = self._prev, alive.copy()
        if prev is None:
            return
        for i in np.nonzero(prev != alive)[0]:
            if i == 0:
                continue
            vid = sc.vehicle_ids[i]
            log.warning(
                "agent %d: neighbour %d %s at mission time %.2f s",
                sc.vehicle_ids[0],
                vid,
                "rejoined" if alive[i] else "lost",
                tau,
            )
            self.events.append({"t": tau, "event": "link", "vehicle": vid, "alive": bool(alive[i])})


class AgentTick(ControlTick):
    """The control tick of one agent (local row 0) over its neighbourhood ``scenario``;
    ``reference`` is the fleet's virtual leader (:func:`gcs.agent.local.fleet_reference`).
    Other arguments as :class:`ControlTick`'s."""

    def __init__(
        self,
        scenario: Scenario,
        tracks: TrackStore,
        events: list,
        reference: ReferenceTrajectory,
        *,
        inject_delays: bool = False,
        slip_steps: int | None = None,
        **kw,
    ) -> None:
        super().__init__(scenario, tracks, events, inject_delays=inject_delays, **kw)
        self.slip_steps = slip_steps
        """Timing slack (steps) of the robust projection, when less than the service's."""
        self.reference = reference
        self.watch = NeighbourLog(events)  # type: ignore[assignment]
        self.ages = np.zeros(0)
        """The delay (s) of every row in the last command (E,)."""

    def _adapt(self) -> None:
        ctl = self.ctl
        assert ctl is not None
        ctl.use_reference(self.reference)
        if self.slip_steps is not None and ctl.timing_robust:
            ctl.timing_slack = max(1, min(ctl.timing_slack, int(self.slip_steps)))

    def take_over(self, t0: float, tau0: float) -> np.ndarray:
        state = super().take_over(t0, tau0)
        self._adapt()
        return state

    def retarget(
        self,
        sc: Scenario,
        t: float,
        reference: ReferenceTrajectory | None = None,
        tau0: float = 0.0,
    ):
        """The service's mission switch at step time ``t``; ``reference``: the fleet's
        new leader; ``tau0``: the new mission's time at ``t`` (an agent's tick falls up to
        a Δt after the switch time every agent shares)."""
        if reference is not None:
            self.reference = reference
        super().retarget(sc, t)
        if self.ctl is not None:
            self.tau0 = float(tau0)
            self._adapt()

    def observe_lag(self) -> None:
        """The own vehicle's step scored as the service scores its fleet's; every row then
        carries the own vehicle's lag, so the lead (the rows' median) and the lag starts
        are the own vehicle's. The neighbours' rows are never replayed (they are read from
        their own states), so what their lag would be means nothing here. (The lag is a
        property computed from the scores: the scores are what is copied.)"""
        super().observe_lag()
        lag = self.lag
        lag.score[1:] = lag.score[0]
        lag.seen[1:] = lag.seen[0]

    def row_reads(self, t_cmd: float, tau_cmd: float) -> tuple[np.ndarray, np.ndarray]:
        ctl = self.ctl
        assert ctl is not None
        e = ctl.edges
        ages = ctl.row_ages(tau_cmd) if self.inject_delays else np.zeros(e.rows)
        s = t_cmd - ages
        others = e.src != 0
        newest = self.tracks.latest_time[e.src]
        s = np.where(others, np.minimum(s, newest), s)
        reads = np.empty((e.rows, 6))
        own = ~others
        reads[own] = self.read_tracks(e.src[own], s[own], t_cmd)
        if others.any():
            reads[others] = self.tracks.read(e.src[others], s[others])[0]
        s = np.where(np.isfinite(s), s, t_cmd)
        self.ages = t_cmd - s
        return np.nan_to_num(reads), s
