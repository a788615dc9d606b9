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

A mission switch that changes the in-neighbours (:meth:`NeighbourTable.prepare`, then
:meth:`NeighbourTable.regroup` at the switch time) subscribes to the new ones' topics
before the switch and takes their states into tracks of their own, so the new law starts
with their delayed states; at the switch the rows are laid out anew (own vehicle, then
the new in-neighbours: kept ones with their samples, arrivals and health) and the
topics no longer needed are unsubscribed (:meth:`NeighbourTable.keep_subscribed`).

Each accepted state's *measured delay* (arrival − stamp, on the shared time base) is kept
per neighbour (:class:`EdgeDelay`): it is the delay the law sees when it reads the
neighbour's newest state, and the residual clock offset between two agents shows in it
(docs/agents.md).
"""

from __future__ import annotations

import asyncio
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


def carry_rows(
    old_tracks: TrackStore,
    old_health: LinkHealth,
    new_tracks: TrackStore,
    new_health: LinkHealth,
    src: int,
    dst: int,
) -> None:
    """Row ``src`` of the old tracks and link health into row ``dst`` of the new ones
    (the samples with their count, the arrivals and the loss/rejoin hysteresis)."""
    new_tracks.times[dst] = old_tracks.times[src]
    new_tracks.states[dst] = old_tracks.states[src]
    new_tracks.count[dst] = old_tracks.count[src]
    for name in ("last", "_streak", "_ever", "alive"):
        getattr(new_health, name)[dst] = getattr(old_health, name)[src]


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


@dataclass
class _Next:
    """The in-neighbours of a switch acknowledged: ``ids`` in their new order, the new
    ones' states kept in ``tracks``/``health`` (rows ``by_id[v].index``) until the switch."""

    ids: tuple[int, ...]
    by_id: dict[int, Neighbour]
    tracks: TrackStore
    health: LinkHealth
    tag: int | None
    since: float | None = None
    """When every new topic was subscribed (agent clock; None: not yet)."""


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
        self.bounds = GateBounds.from_limits(limits)
        self.by_id = {v: Neighbour(v, k + 1, TelemetryGate(self.bounds)) for k, v in enumerate(ids)}
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._told: set[tuple[str, int]] = set()
        self.next: _Next | None = None
        """The in-neighbours of a switch acknowledged and not yet applied."""
        self.former: set[int] = set()
        """In-neighbours dropped by a switch: their states still in flight are ignored."""
        self.subscribed: set[str] = set()
        """The state topics the broker session holds (SUBACK received)."""
        self._changed = asyncio.Event()
        self.regroups = 0

    def topics(self) -> list[str]:
        """The state topics wanted: the in-neighbours', and those of a switch pending."""
        ids = dict.fromkeys(self.by_id)
        if self.next is not None:
            ids.update(dict.fromkeys(self.next.ids))
        return [state_topic(self.fleet, v) for v in ids]

    # -- a switch that changes the in-neighbours -----------------------------------------
    def prepare(self, ids: tuple[int, ...], tag: int | None = None) -> list[int]:
        """Subscribe (through :meth:`keep_subscribed`) to the in-neighbours ``ids`` of a
        switch acknowledged, taking their states (and, with ``tag``, the new mission's
        tag) from now on; returns the new ones. Replaces any pending set."""
        new = [v for v in ids if v not in self.by_id]
        depth = self.tracks.depth
        by_id = {v: Neighbour(v, k, TelemetryGate(self.bounds)) for k, v in enumerate(new)}
        h = self.health
        self.next = _Next(
            tuple(ids),
            by_id,
            TrackStore(len(new), depth),
            LinkHealth(len(new), h.lost_after, h.rejoin_after, h.gap),
            tag,
        )
        self.former -= set(ids)
        self._changed.set()
        return new

    def drop_next(self) -> None:
        """Forget the pending set (its switch cancelled or refused); unsubscribes."""
        if self.next is not None:
            self.next = None
            self._changed.set()

    def unheard(self) -> list[int]:
        """The pending set's new in-neighbours of which no state was accepted yet."""
        nx = self.next
        if nx is None:
            return []
        return [v for v, nb in nx.by_id.items() if nx.tracks.count[nb.index] == 0]

    async def ready(self, clock, deadline: float, stop=None, poll: float = 0.005) -> str | None:
        """Wait until the pending set's topics are subscribed and every new in-neighbour
        has sent a state, or has been silent for ``lost_after`` since the subscription
        (declared stale: its edges start cut and it joins once heard, as the live-link
        switching does). None when ready; why not once ``clock`` reads ``deadline``, or
        ``stop()`` is true (its switch cancelled), or the pending set was replaced."""
        nx = self.next
        assert nx is not None
        wanted = {state_topic(self.fleet, v) for v in nx.ids}
        while True:
            if self.next is not nx or (stop is not None and stop()):
                return "cancelled while waiting for the new in-neighbours"
            now = clock.now()
            if nx.since is None and wanted <= self.subscribed:
                nx.since = now
            if nx.since is not None:
                silent = self.unheard()
                if not silent:
                    return None
                if now - nx.since >= self.health.lost_after:
                    log.warning(
                        "agent %d: new in-neighbours %s silent for %.1f s: stale, their edges "
                        "start cut (they join once heard)",
                        self.own,
                        silent,
                        now - nx.since,
                    )
                    return None
            if now >= deadline:
                what = (
                    "not subscribed to the new in-neighbours"
                    if nx.since is None
                    else f"no state yet from new in-neighbours {self.unheard()}"
                )
                return f"late: {what} by the ack deadline"
            # polled: an arrival has no event, and the clock may be a scaled one
            await asyncio.sleep(poll)

    def regroup(self) -> tuple[TrackStore, LinkHealth, np.ndarray]:
        """At the switch: the rows of the pending set (own vehicle, then its ``ids``),
        with the samples, arrivals and health of every vehicle kept or new; the old
        in-neighbours not in it are dropped (unsubscribed). Returns the new tracks, link
        health and ``rows`` (the old row of each new row, −1 for a new in-neighbour)."""
        nx = self.next
        assert nx is not None
        m = 1 + len(nx.ids)
        h = self.health
        tracks = TrackStore(m, self.tracks.depth)
        health = LinkHealth(m, h.lost_after, h.rejoin_after, h.gap)
        carry_rows(self.tracks, h, tracks, health, 0, 0)
        rows = np.zeros(m, dtype=np.intp)
        by_id: dict[int, Neighbour] = {}
        for k, v in enumerate(nx.ids, start=1):
            nb = self.by_id.get(v)
            if nb is not None:
                rows[k] = nb.index
                carry_rows(self.tracks, h, tracks, health, nb.index, k)
            else:
                nb = nx.by_id[v]
                rows[k] = -1
                carry_rows(nx.tracks, nx.health, tracks, health, nb.index, k)
            nb.index = k
            by_id[v] = nb
        dropped = [v for v in self.by_id if v not in by_id]
        for v in dropped:  # their gates' refusals stay in the totals
            for kind, c in self.by_id[v].gate.counts.items():
                self.rejected[kind] += c
        self.former |= set(dropped)
        self.by_id, self.tracks, self.health = by_id, tracks, health
        self.next = None
        self.regroups += 1
        self._changed.set()
        log.info("agent %d: in-neighbours now %s (dropped %s)", self.own, list(by_id), dropped)
        return tracks, health, rows

    async def subscribe_all(self, client) -> None:
        """Subscribe a new broker session to every topic wanted."""
        self.subscribed = set()
        for topic in self.topics():
            await client.subscribe(topic, qos=0)
            self.subscribed.add(topic)

    async def keep_subscribed(self, client) -> None:
        """For the life of a broker session: follow :meth:`topics` (subscribe to a switch's
        new in-neighbours, unsubscribe the ones dropped). Its end (the session's) leaves
        nothing subscribed."""
        try:
            while True:
                self._changed.clear()
                want = self.topics()
                for topic in want:
                    if topic not in self.subscribed:
                        await client.subscribe(topic, qos=0)
                        self.subscribed.add(topic)
                for topic in sorted(self.subscribed - set(want)):
                    await client.unsubscribe(topic)
                    self.subscribed.discard(topic)
                await self._changed.wait()
        finally:
            self.subscribed = set()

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
        tracks, health = self.tracks, self.health
        nx = self.next
        if nb is None and nx is not None and vid in nx.by_id:
            nb, tracks, health = nx.by_id[vid], nx.tracks, nx.health
        if (
            len(parts) != 5
            or parts[0] != "formation"
            or parts[1] != self.fleet
            or parts[2] != "agents"
            or parts[4] != "state"
            or nb is None
        ):
            # a dropped in-neighbour's states sent before its unsubscription took: no refusal
            former = vid in self.former and len(parts) == 5 and parts[4] == "state"
            why = f"not an in-neighbour's state topic: {topic!r}"
            return "former" if former else self._refuse("topic", vid, why)
        try:
            msg = decode(bytes(data))
        except PayloadError as err:
            return self._refuse(err.kind, vid, str(err))
        if msg.vehicle != vid:
            return self._refuse("vehicle", vid, f"payload says vehicle {msg.vehicle}")
        if msg.mission not in self.tags and (nx is None or msg.mission != nx.tag):
            return self._refuse("mission", vid, f"mission tag {msg.mission:08x}")
        t = self.to_local(msg.stamp)
        kind = nb.gate.check(t, msg.state, now)
        if kind is not None:
            return self._refuse(kind, vid, f"stamp {msg.stamp:.3f}, state {msg.state}", False)
        if tracks.add(nb.index, t, msg.state):
            nb.delay.add(now_wire - msg.stamp)
        nb.last_seq = msg.seq
        health.arrived(nb.index, now)
        self.accepted += 1
        return None

    def delays(self) -> list[dict]:
        """Per in-neighbour: id and its measured delay figures."""
        return [{"from": v, **nb.delay.as_dict()} for v, nb in self.by_id.items()]

    def rejected_totals(self) -> dict[str, int]:
        out = dict(self.rejected)
        pending = () if self.next is None else self.next.by_id.values()
        for nb in (*self.by_id.values(), *pending):
            for k, c in nb.gate.counts.items():
                out[k] = out.get(k, 0) + c
        return out

    def live(self, alive: np.ndarray) -> list[int]:
        """Ids of the in-neighbours alive in the (local) mask ``alive``."""
        return [v for v, nb in self.by_id.items() if alive[nb.index]]
