"""What the page is sent: service snapshots cut to a bounded size (no I/O, no clock).

:func:`frame` turns one :class:`~gcs.service.status.ServiceStatus` into the JSON-ready
dict of an SSE ``frame`` event. Whatever the fleet's size it carries at most
:data:`MAX_VEHICLES` vehicles (a fleet-order stride), :data:`MAX_EDGES` edges (those
between the vehicles sent first), :data:`MAX_LINK_ROWS` links (the oldest first) and
:data:`MAX_EVENTS` events; counts (modes, stale links, refusals) are of the whole fleet.
Positions rounded to cm, so a 1000-vehicle frame stays under :data:`FRAME_BYTES_BOUND`.

:class:`ErrorHistory` keeps the error series for a page opened mid-flight: at most
``capacity`` points over the whole flight (halved, every other point dropped, when full).
:class:`EventLog` turns consecutive snapshots into the operator's events (topology,
phases (a new switching cycle), mission changes, failsafes, the service's own events, uploads).
"""

from __future__ import annotations

import math
from collections import Counter, deque

import numpy as np

from gcs.service.status import ServiceStatus

MAX_VEHICLES = 400
MAX_EDGES = 800
MAX_LINK_ROWS = 40
MAX_EVENTS = 40
FRAME_BYTES_BOUND = 64 * 1024
"""A frame's JSON is below this at any fleet size (tests/test_web_http.py checks 1000)."""
STALE_AGE_S = 0.5
"""A link whose newest sample is older than this (s), or whose vehicle is out of its
neighbours' sets, is drawn stale."""
CONVERGED_M = 0.5
"""The convergence line of the error plot: the summary's ``convergence_time_s`` is the
first time the formation error stays below it."""


def _r(x: float | None, k: int = 2) -> float | None:
    """Rounded, JSON-safe (NaN and inf become None)."""
    if x is None or not math.isfinite(x):
        return None
    return round(x, k)


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _stride(n: int, cap: int) -> int:
    return max(1, math.ceil(n / cap))


def _mode_counts(modes: tuple) -> dict[str, int]:
    """``dict(Counter(m or "unknown" for m in modes))``, counted in C: None renamed after
    counting (in the order of first appearance, as before) unless another falsy mode or a
    mode named "unknown" would merge with it."""
    c = Counter(modes)
    if not all(k is None or k for k in c) or (None in c and "unknown" in c):
        return dict(Counter(m or "unknown" for m in modes))
    return {("unknown" if k is None else k): v for k, v in c.items()}


def frame(st: ServiceStatus, events: list[dict], counters: dict[str, int]) -> dict:
    """The page's view of ``st`` (see the module docstring). ``events``: the newest
    operator events (:class:`EventLog`); ``counters``: refused input by kind beyond the
    snapshot's own (uploads)."""
    vs = st.vehicles  # columns (FleetHealth): objects only for the link rows below
    n = len(vs)
    step = _stride(n, MAX_VEHICLES)
    shown = np.arange(0, n, step)
    targets = st.targets_m
    tg = np.full((n, 3), math.nan)
    if k := min(len(targets), n):
        tg[:k] = np.asarray(targets[:k], dtype=float)
    rows = np.concatenate(
        [vs.position_m[shown], vs.velocity_mps[shown, :2], tg[shown]], axis=1
    ).round(2)
    cells = rows.astype(object)  # Python floats, None where not finite
    cells[~np.isfinite(rows)] = None
    modes_shown = [vs.mode[i] or "" for i in shown.tolist()]
    vehicles = [
        [sysid, alive, mode, *row]
        for sysid, alive, mode, row in zip(
            vs.sysid[shown].tolist(),
            vs.alive[shown].astype(int).tolist(),
            modes_shown,
            cells.tolist(),
            strict=True,
        )
    ]
    sysids = vs.sysid.tolist()
    ages = vs.link_age_s
    age = dict(zip(sysids, ages.tolist(), strict=True))
    # by system id, as the edges name them: a vehicle is stale if no vehicle of its id is
    # fresh (in its neighbours' sets, with a young enough sample)
    fresh = set(vs.sysid[vs.alive & (ages <= STALE_AGE_S)].tolist())
    stale_v = ~np.isin(vs.sysid, np.fromiter(fresh, dtype=np.int64, count=len(fresh)))

    def stale(sysid: int) -> bool:
        return sysid not in fresh

    es = st.edges  # columns (EdgeDelays): objects only for the edges sent
    sent = vs.sysid[shown]
    inner = np.flatnonzero(np.isin(es.src, sent) & np.isin(es.dst, sent))
    edges = []
    for k in inner[:: _stride(inner.size, MAX_EDGES)][:MAX_EDGES].tolist():
        e = es[k]
        # what the receiver's law sees: the emulated τ_ij, or older telemetry (as MQTT)
        delay = max(e.delay_s, 0.0, age.get(e.src, 0.0))
        edges.append([e.src, e.dst, _r(1e3 * delay, 1), int(stale(e.src))])
    heard = np.flatnonzero(np.isfinite(ages))
    # stale first, then the oldest first (a stable sort, as of the objects before)
    heard = heard[np.lexsort((-ages[heard], ~stale_v[heard]))]
    links = []
    for i in heard[:MAX_LINK_ROWS].tolist():
        v = vs[i]
        links.append(
            [
                v.sysid,
                _r(1e3 * max(0.0, v.link_age_s), 1),
                _r(100 * v.loss_fraction, 2),
                v.rejected,
                v.reboots,
                int(stale_v[i]),
            ]
        )
    m = st.metrics
    refused = dict(st.telemetry_rejected)
    refused["setpoints_guarded"] = st.setpoints_guarded
    refused.update(counters)
    return {
        "now_s": _r(st.now_s, 3),
        "mission": st.mission,
        "flying": st.flying,
        "mission_time_s": _r(st.mission_time_s, 2),
        "phase_index": st.phase_index,
        "topology": st.topology,
        "hold": st.operator_hold,
        "stopped_by": st.stopped_by,
        "n": n,
        "stride": step,
        "vehicles": vehicles,
        "leader": None if st.leader_m is None else [_r(x) for x in st.leader_m],
        "edges": edges,
        "edges_total": len(st.edges),
        "links": links,
        "stale_links": int(stale_v.sum()),
        "online": int(vs.alive.sum()),
        "modes": _mode_counts(vs.mode),
        "metrics": None
        if m is None
        else [_r(m.t_s, 3), _r(m.formation_error_m, 4), _r(m.velocity_error_mps, 4),
              _r(m.altitude_error_m, 4)],
        "refused": refused,
        "control_ticks": st.control_ticks,
        "skipped_ticks": st.skipped_ticks,
        "offboard_losses": st.offboard_losses,
        "events": events[-MAX_EVENTS:],
    }  # fmt: skip


class ErrorHistory:
    """The error series at most ``capacity`` points long, covering the whole flight."""

    def __init__(self, capacity: int = 1200) -> None:
        self.capacity = capacity
        self.points: list[list] = []
        self._keep_every = 1
        self._seen = 0

    def add(self, point: list | None) -> None:
        """A metrics point ``[t, ef, ev, ez]`` of a frame (ignored if None or not newer)."""
        if point is None or point[0] is None:
            return
        if self.points and point[0] <= self.points[-1][0]:
            return
        self._seen += 1
        if self._seen % self._keep_every:
            return
        self.points.append(point)
        if len(self.points) > self.capacity:
            self.points = self.points[::2]
            self._keep_every *= 2


class EventLog:
    """The operator's events from consecutive snapshots, the newest ``keep`` of them."""

    def __init__(self, keep: int = 200) -> None:
        self.items: deque[dict] = deque(maxlen=keep)
        self._prev: ServiceStatus | None = None
        self._seen_total = 0

    def add(self, t: float | None, kind: str, text: str) -> None:
        self.items.append({"t": _r(t, 2), "kind": kind, "text": text})

    def observe(self, st: ServiceStatus) -> None:
        """Note what changed since the previous snapshot."""
        prev, tau = self._prev, st.mission_time_s
        self._prev = st
        if prev is not None:
            if st.mission != prev.mission:
                self.add(tau, "mission", f"now flying mission {st.mission}")
            if st.flying and not prev.flying:
                self.add(tau, "phase", f"took over: flying {st.mission}")
            # a phase brings its own switching cycle; the cycle's own switches (every
            # dwell, often under a second) show in the header, not as events
            if st.phase_index is not None and st.phase_index != prev.phase_index:
                self.add(tau, "topology", f"phase {st.phase_index}: topology {st.topology}")
            lost = st.offboard_losses - prev.offboard_losses
            if lost > 0:
                self.add(tau, "failsafe", f"{lost} vehicle(s) left OFFBOARD (failsafe)")
        first = max(self._seen_total, st.events_total - len(st.events))
        for k in range(first, st.events_total):
            self.add(*_describe(st.events[k - (st.events_total - len(st.events))]))
        self._seen_total = st.events_total


def _describe(e: dict) -> tuple[float | None, str, str]:
    """(t, kind, text) of one of the service's events."""
    kind = str(e.get("event", "event"))
    t = e.get("t")
    t = t if isinstance(t, int | float) else None
    if kind == "link":
        state = "rejoined" if e.get("alive") else "lost"
        return t, "topology", f"vehicle {e.get('vehicle')} {state}: neighbour sets changed"
    if kind == "no-spanning-tree":
        return t, "failsafe", "the live graphs lost their directed spanning tree"
    if kind == "reboot":
        return t, "failsafe", f"vehicle {e.get('vehicle')} rebooted"
    if kind in ("operator-hold", "operator-resume"):
        return t, "operator", "HOLD all" if kind == "operator-hold" else "resume"
    rest = ", ".join(f"{k}={v}" for k, v in e.items() if k not in ("t", "event"))
    return t, kind, f"{kind} {rest}".strip()
