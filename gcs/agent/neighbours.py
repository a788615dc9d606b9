"""The in-neighbour table of one agent: what it accepts from the broker, and the delays.

Every received payload goes through, in order: the topic (``formation/<fleet>/agents/
<id>/state`` of this fleet, an id that is one of this agent's in-neighbours), the format
(:func:`gcs.agent.payload.decode`), the payload's id against the topic's, the mission tag
against the mission flown, and the service's plausibility gate
(:class:`gcs.service.plausibility.TelemetryGate`, one per neighbour: finite, in range,
not from the future or the far past of the agent's clock, within the speed limits,
reachable from the neighbour's last accepted state). A refusal is counted by kind
(``rejected``) and logged once per kind and neighbour; an accepted state goes into the
shared :class:`gcs.core.tracks.TrackStore` at its stamp mapped onto the agent's clock, and
its arrival into the :class:`gcs.service.link.LinkHealth` that decides who is alive.

Each accepted state's *measured delay* (arrival − stamp, on the shared time base) is kept
per neighbour (:class:`EdgeDelay`): it is the delay the law sees when it reads the
neighbour's newest state, and the residual clock offset between two agents shows in it
(docs/agents.md).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from gcs.agent.payload import PayloadError, decode
from gcs.core.tracks import TrackStore
from gcs.service.link import LinkHealth
from gcs.service.plausibility import GateBounds, TelemetryGate

log = logging.getLogger("gcs.agent")

NEIGHBOUR_KINDS = ("topic", "size", "version", "flags", "vehicle", "non_finite", "mission")
"""Refusal kinds before the plausibility gate (which adds its own, REJECT_KINDS)."""


def state_topic(fleet: str, vehicle: int) -> str:
    return f"formation/{fleet}/agents/{vehicle}/state"


def status_topic(fleet: str, vehicle: int) -> str:
    return f"formation/{fleet}/agents/{vehicle}/status"


@dataclass
class EdgeDelay:
    """Measured delays (s) of one in-link: arrival − stamp of every accepted state."""

    count: int = 0
    total: float = 0.0
    low: float = math.inf
    high: float = -math.inf
    last: float = math.nan

    def add(self, d: float) -> None:
        self.count += 1
        self.total += d
        self.low = min(self.low, d)
        self.high = max(self.high, d)
        self.last = d

    def as_dict(self) -> dict:
        if not self.count:
            return {"count": 0}
        return {
            "count": self.count,
            "mean_s": self.total / self.count,
            "min_s": self.low,
            "max_s": self.high,
            "last_s": self.last,
        }


@dataclass
class Neighbour:
    vehicle: int
    index: int
    """Row of the agent's local tracks."""
    gate: TelemetryGate
    delay: EdgeDelay = field(default_factory=EdgeDelay)
    last_seq: int | None = None


class NeighbourTable:
    """The in-neighbours ``ids`` (vehicle ids; local track rows 1, 2, …; row 0 is the
    agent's own vehicle) of agent ``own`` in ``fleet``, flying mission ``tags`` (the
    tag in force first; a switch keeps the previous one accepted for a while).

    ``to_local(stamp)`` maps a wire stamp (UNIX s) onto the agent's clock.
    """

    def __init__(
        self,
        fleet: str,
        own: int,
        ids: tuple[int, ...],
        tracks: TrackStore,
        health: LinkHealth,
        limits,
        tags: tuple[int, ...],
        to_local,
    ) -> None:
        self.fleet = fleet
        self.own = own
        self.tracks = tracks
        self.health = health
        self.tags = tuple(tags)
        self.to_local = to_local
        bounds = GateBounds.from_limits(limits)
        self.by_id = {v: Neighbour(v, k + 1, TelemetryGate(bounds)) for k, v in enumerate(ids)}
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._told: set[tuple[str, int]] = set()

    def topics(self) -> list[str]:
        return [state_topic(self.fleet, v) for v in self.by_id]

    def _refuse(self, kind: str, who: int, detail: str, count: bool = True) -> str:
        if count:  # the gate counts its own kinds
            self.rejected[kind] += 1
        if (kind, who) not in self._told:
            self._told.add((kind, who))
            log.warning("agent %d: refused a state from %s (%s): %s", self.own, who, kind, detail)
        return kind

    def receive(self, topic: str, data: bytes, now: float, now_wire: float) -> str | None:
        """One message on ``topic`` at ``now`` (agent clock; ``now_wire`` the same instant
        on the shared time base). None when accepted, else the refusal kind."""
        parts = topic.split("/")
        vid = int(parts[3]) if len(parts) == 5 and parts[3].isdigit() else -1
        nb = self.by_id.get(vid)
        if (
            len(parts) != 5
            or parts[0] != "formation"
            or parts[1] != self.fleet
            or parts[2] != "agents"
            or parts[4] != "state"
            or nb is None
        ):
            return self._refuse("topic", vid, f"not an in-neighbour's state topic: {topic!r}")
        try:
            msg = decode(bytes(data))
        except PayloadError as err:
            return self._refuse(err.kind, vid, str(err))
        if msg.vehicle != vid:
            return self._refuse("vehicle", vid, f"payload says vehicle {msg.vehicle}")
        if msg.mission not in self.tags:
            return self._refuse("mission", vid, f"mission tag {msg.mission:08x}")
        t = self.to_local(msg.stamp)
        kind = nb.gate.check(t, msg.state, now)
        if kind is not None:
            return self._refuse(kind, vid, f"stamp {msg.stamp:.3f}, state {msg.state}", False)
        if self.tracks.add(nb.index, t, msg.state):
            nb.delay.add(now_wire - msg.stamp)
        nb.last_seq = msg.seq
        self.health.arrived(nb.index, now)
        self.accepted += 1
        return None

    def delays(self) -> list[dict]:
        """Per in-neighbour: id and its measured delay figures."""
        return [{"from": v, **nb.delay.as_dict()} for v, nb in self.by_id.items()]

    def rejected_totals(self) -> dict[str, int]:
        out = dict(self.rejected)
        for nb in self.by_id.values():
            for k, c in nb.gate.counts.items():
                out[k] = out.get(k, 0) + c
        return out

    def live(self, alive: np.ndarray) -> list[int]:
        """Ids of the in-neighbours alive in the (local) mask ``alive``."""
        return [v for v, nb in self.by_id.items() if alive[nb.index]]
