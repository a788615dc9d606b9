"""An agent's view of a mission: itself and its in-neighbours, as a small scenario.

The formation law of vehicle i depends only on its own state, the states of the vehicles
it hears (its in-neighbours in the topologies of the mission) and the mission's
references, gains and limits (gcs.core.consensus, Eq. 11–14). :func:`neighbourhood`
cuts a mission down to those vehicles: local index 0 is the agent's own vehicle, 1 … m−1
its in-neighbours over every topology of the mission (the union, so that a scheduled
switch never needs a new subscription; a mission switch in flight that changes them lays
the rows out anew, gcs.agent.regroup), and only the links into vehicle 0 are kept. The
same :class:`gcs.core.controller.FormationController` then computes, in its row 0, exactly
the row the central service computes for vehicle i from the same reads; the other rows
(neighbours with no links) are computed and thrown away. The virtual leader is the whole
fleet's (:func:`fleet_reference`), not one centred on the neighbourhood.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gcs.core.controller import FormationController
from gcs.core.reference import ReferenceTrajectory
from gcs.core.scenario import Scenario, Topology


@dataclass(frozen=True)
class Neighbourhood:
    scenario: Scenario
    """The local scenario (vehicle 0 = the agent's own)."""
    fleet_index: tuple[int, ...]
    """Fleet index of every local vehicle."""

    @property
    def vehicle(self) -> int:
        return self.scenario.vehicle_ids[0]

    @property
    def in_neighbours(self) -> tuple[int, ...]:
        """Vehicle ids of the in-neighbours (local rows 1 …)."""
        return self.scenario.vehicle_ids[1:]


def neighbourhood(sc: Scenario, vehicle: int) -> Neighbourhood:
    """The local scenario of ``vehicle`` (a vehicle id of ``sc``)."""
    if vehicle not in sc.vehicle_ids:
        raise KeyError(f"vehicle {vehicle} is not in mission {sc.name!r} {list(sc.vehicle_ids)}")
    own = sc.vehicle_ids.index(vehicle)
    senders = sorted({s for (s, d) in sc.links if d == own})
    glob = (own, *senders)
    local = {g: k for k, g in enumerate(glob)}
    topologies = {
        name: Topology(name, tuple((local[s], 0) for (s, d) in topo.edges if d == own))
        for name, topo in sc.topologies.items()
    }
    links = {(local[s], 0): c for (s, d), c in sc.links.items() if d == own}
    small = replace(
        sc,
        vehicle_ids=tuple(sc.vehicle_ids[g] for g in glob),
        initial_state=sc.initial_state[list(glob)],
        formations={k: v[list(glob)] for k, v in sc.formations.items()},
        topologies=topologies,
        links=links,
    )
    return Neighbourhood(small, glob)


def fleet_reference(sc: Scenario) -> ReferenceTrajectory:
    """The fleet's virtual leader: centred on the mission's own initial fleet at mission
    time 0 (every agent computes the same one from the same file, with no exchange)."""
    return FormationController(sc).reference


def switched_reference(
    old: ReferenceTrajectory, apply_at: float, new: Scenario
) -> ReferenceTrajectory:
    """The fleet's virtual leader of ``new`` switched to at mission time ``apply_at`` of
    the leader ``old``: it starts (its mission time 0) where the old leader is then,
    horizontally, so the reference does not jump. The central service centres the new
    leader on the fleet's predicted state at the switch (gcs.service.tick.ControlTick.
    retarget); an agent does not know the whole fleet's state, but every agent knows the
    old leader exactly: the two agree when the fleet flies its formation."""
    centre = old.leader(np.array([float(apply_at)]))[0, :2]
    zero = ReferenceTrajectory(
        [p.start for p in new.phases],
        np.array([p.reference.velocity for p in new.phases]),
        [p.reference.altitude for p in new.phases],
        np.zeros(2),
    )
    p_start = zero.frame(np.array([0.0]))[0, :2]
    return ReferenceTrajectory(
        [p.start for p in new.phases],
        np.array([p.reference.velocity for p in new.phases]),
        [p.reference.altitude for p in new.phases],
        centre - p_start,
    )
