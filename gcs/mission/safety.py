"""Semantic safety checks of a compiled mission, and what an in-flight upload may not change.

Run on a mission that passed the schema and the cross-checks, with its compiled
:class:`gcs.core.scenario.Scenario` (the same numbers the controller will fly). Every refusal
names ``file:line: key.path`` of the value to edit, like the other mission errors:

* commanded altitudes (z* + r_i.z of every phase) at or above ``safety.min_altitude``;
* the virtual leader's path, shifted by every vehicle's offset, and the initial positions
  inside ``safety.geofence`` (a disc or a polygon about the origin; the path is piecewise
  linear, so checking its vertices and edge crossings is exact);
* reference speeds, initial speeds and the speed limit at or below ``safety.max_speed``;
* a directed spanning tree in the union of every switching cycle (unless
  ``allow_disconnected``), and delays whose stability verdict (:func:`gcs.core.analysis.
  check_scenario`, the one ``gcs check`` prints: the periodic-switching view where it
  applies, else the union graph's uniform-delay margin) is not *unstable* (unless
  ``safety.allow_beyond_margin``).

That verdict is the costly part (O(n³) per channel, ~5 s of CPU at 100 vehicles), and
every agent of a fleet validates the same text, several in one process
(``benchmarks/bench_agents.py`` runs 25 per process). :data:`verdicts` keeps it per
process by the SHA-256 of the exact text compiled (computed here from the text, never
taken from a message that claims one), so the check still runs on whatever text arrives,
signed or not: only the same bytes again reuse the verdict of the same bytes.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fcbase.yamlsource import Document, Index, KeyPath
from gcs.core.analysis import check_scenario
from gcs.core.graph import has_spanning_tree
from gcs.core.scenario import Autopilot, Limits, Scenario
from gcs.mission.schema import GeofenceSpec, MissionSpec
from protocol.faultspec import ConstantSpec

_EPS = 1e-9


@dataclass(frozen=True)
class FlightConstraints:
    """What a mission uploaded in flight must keep: the vehicles in the air and their setup."""

    vehicle_ids: tuple[int, ...]
    dt: float
    profile: str
    autopilot: Autopilot
    limits: Limits

    @staticmethod
    def of(sc: Scenario) -> FlightConstraints:
        return FlightConstraints(tuple(sc.vehicle_ids), sc.dt, sc.profile, sc.autopilot, sc.limits)


@dataclass(frozen=True)
class MarginVerdict:
    """What :meth:`_Safety.margin` reads of :func:`check_scenario` (``critical_scale=False``)."""

    unstable: bool
    max_delay: float
    ratio: float
    margin: float


class VerdictCache:
    """The margin verdict per mission text SHA-256, the newest ``size`` of them, shared by
    the threads of one process: a verdict being computed is waited for, not computed
    again (25 agents of a process validating one switch at once do it once)."""

    def __init__(self, size: int = 16) -> None:
        self.size = size
        self._lock = threading.Lock()
        self._done: OrderedDict[str, MarginVerdict] = OrderedDict()
        self._busy: dict[str, threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def get(self, key: str, compute: Callable[[], MarginVerdict]) -> MarginVerdict:
        with self._lock:
            if key in self._done:
                self._done.move_to_end(key)
                self.hits += 1
                return self._done[key]
            busy = self._busy.setdefault(key, threading.Lock())
        with busy:
            with self._lock:
                if key in self._done:  # computed by another thread meanwhile
                    self.hits += 1
                    return self._done[key]
                self.misses += 1
            try:
                value = compute()
            finally:
                with self._lock:
                    self._busy.pop(key, None)
            with self._lock:
                self._done[key] = value
                while len(self._done) > self.size:
                    self._done.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._done.clear()
            self.hits = self.misses = 0


verdicts = VerdictCache()
"""This process's margin verdicts by mission text SHA-256 (:func:`safety_issues`)."""


def _margin_verdict(sc: Scenario) -> MarginVerdict:
    rep = check_scenario(sc, critical_scale=False)  # the verdict, not the margin
    # the verdict `gcs check` prints (switching view first); a cycle with no spanning
    # tree is unstable too, but that has its own error (spanning_trees)
    unstable = any(p.verdict == "unstable" and p.union_has_tree for p in rep.phases)
    return MarginVerdict(unstable, rep.max_delay, rep.ratio, rep.margin)


def _phase_paths(spec: MissionSpec) -> list[KeyPath]:
    """The key path that starts each phase: the top level for phase 0, then each event."""
    return [(), *(("events", Index(k)) for k in range(len(spec.events)))]


def _altitude_path(spec: MissionSpec, phase: int) -> KeyPath:
    """Where phase ``phase``'s z* was last set."""
    for k in range(phase, 0, -1):
        ref = spec.events[k - 1].reference
        if ref is not None and ref.altitude is not None:
            return ("events", Index(k - 1), "reference", "altitude")
    return ("reference", "altitude")


def _speed_path(spec: MissionSpec, phase: int) -> KeyPath:
    if phase > 0:
        ref = spec.events[phase - 1].reference
        if ref is not None and ref.speed is not None:
            return ("events", Index(phase - 1), "reference", "speed")
        return ("events", Index(phase - 1))
    return ("reference", "speed")


def _inside(fence: GeofenceSpec, xy: np.ndarray) -> np.ndarray:
    """Whether each point (P, 2) is inside the fence (boundary counts as inside)."""
    if fence.radius is not None:
        return np.hypot(xy[:, 0], xy[:, 1]) <= fence.radius + _EPS
    poly = np.asarray(fence.polygon, dtype=float)
    x, y = xy[:, 0:1], xy[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = ((y0 > y) != (y1 > y)) & (
        x < (x1 - x0) * (y - y0) / np.where(y1 == y0, 1.0, y1 - y0) + x0
    )
    return (crosses.sum(axis=1) % 2) == 1


def _crosses_polygon(poly: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether segment a-b properly crosses an edge of the polygon (both ends inside)."""

    def orient(p, q, r) -> np.ndarray:
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    c, d = poly, np.roll(poly, -1, axis=0)
    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a[None]), orient(c, d, b[None])
    return bool(np.any((o1 * o2 < 0) & (o3 * o4 < 0)))


@dataclass
class _Safety:
    spec: MissionSpec
    doc: Document
    sc: Scenario
    issues: list[str]

    def add(self, path: KeyPath, message: str) -> None:
        self.issues.append(self.doc.issue(path, message))

    def altitudes(self) -> None:
        floor = self.spec.safety.min_altitude
        for k, ph in enumerate(self.sc.phases):
            z_star = ph.reference.altitude
            offsets = self.sc.formations[ph.formation]
            z = z_star + offsets[:, 2]
            if z_star < floor:
                self.add(
                    _altitude_path(self.spec, k),
                    f"reference altitude {z_star:g} m is below the floor "
                    f"safety.min_altitude = {floor:g} m",
                )
            elif (z < floor - _EPS).any():
                i = int(np.argmin(z))
                vid = self.sc.vehicle_ids[i]
                self.add(
                    ("formations", ph.formation, vid),
                    f"vehicle {vid} would fly at {z[i]:g} m (z* {z_star:g} m + offset "
                    f"{offsets[i, 2]:g} m), below safety.min_altitude = {floor:g} m",
                )

    def speeds(self) -> None:
        vmax = self.spec.safety.max_speed
        if vmax is None:
            return
        for k, ph in enumerate(self.sc.phases):
            speed = math.hypot(*ph.reference.velocity[:2])
            if speed > vmax + _EPS:
                self.add(
                    _speed_path(self.spec, k),
                    f"reference speed {speed:g} m/s exceeds safety.max_speed = {vmax:g} m/s",
                )
        for i, v in enumerate(self.spec.fleet.vehicles):
            if v.speed > vmax + _EPS:
                self.add(
                    ("fleet", "vehicles", Index(i), "speed"),
                    f"initial speed {v.speed:g} m/s exceeds safety.max_speed = {vmax:g} m/s",
                )
        v_limit = self.sc.limits.v_max
        if v_limit > vmax + _EPS:
            given = self.spec.limits is not None and self.spec.limits.speed is not None
            path = ("limits", "speed") if given else ("safety", "max_speed")
            what = "" if given else f" (the {self.sc.profile} default; give limits.speed)"
            self.add(
                path,
                f"speed limit max {v_limit:g} m/s{what} exceeds safety.max_speed = {vmax:g} m/s",
            )

    def geofence(self) -> None:
        fence = self.spec.safety.geofence
        shape = (
            f"radius {fence.radius:g} m" if fence.radius is not None else "polygon"
        ) + " about the origin"
        x0 = self.sc.initial_state[:, :2]
        inside = _inside(fence, x0)
        for i in np.nonzero(~inside)[0]:
            self.add(
                ("fleet", "vehicles", Index(int(i)), "position"),
                f"initial position ({x0[i, 0]:g}, {x0[i, 1]:g}) m is outside the geofence "
                f"({shape})",
            )
        if not inside.all():
            return
        # the leader's path: c0 + ∫ζ*, piecewise linear between phase starts and the end
        phases = self.sc.phases
        r0 = self.sc.formations[phases[0].formation][:, :2]
        c0 = (x0 - r0).mean(axis=0)
        times = [ph.start for ph in phases] + [self.sc.duration]
        leader = [c0]
        for k, ph in enumerate(phases):
            leader.append(
                leader[-1] + np.asarray(ph.reference.velocity[:2]) * (times[k + 1] - times[k])
            )
        poly = None if fence.polygon is None else np.asarray(fence.polygon, dtype=float)
        for k, ph in enumerate(phases):
            r = self.sc.formations[ph.formation][:, :2]
            a, b = leader[k] + r, leader[k + 1] + r  # (n, 2) each
            ends = np.vstack([a, b])
            ok = _inside(fence, ends)
            bad = None
            if not ok.all():
                j = int(np.nonzero(~ok)[0][0])
                bad = (j % len(a), times[k] if j < len(a) else times[k + 1], ends[j])
            elif poly is not None:
                for i in range(len(a)):
                    if _crosses_polygon(poly, a[i], b[i]):
                        bad = (i, times[k], a[i])
                        break
            if bad is not None:
                i, t, p = bad
                where = _phase_paths(self.spec)[k] or ("reference",)
                self.add(
                    where,
                    f"vehicle {self.sc.vehicle_ids[i]} leaves the geofence ({shape}) in the "
                    f"phase from t = {ph.start:g} s: it is at ({p[0]:.0f}, {p[1]:.0f}) m at "
                    f"t = {t:g} s",
                )
                return

    def graphs(self, allow_disconnected: bool) -> None:
        if allow_disconnected or self.sc.pinning == "all":
            return  # every vehicle pinned to the leader needs no tree among them
        index = {vid: i for i, vid in enumerate(self.sc.vehicle_ids)}
        n = self.sc.n
        places: list[tuple[KeyPath, tuple[str, ...]]] = [
            (("switching", "sequence"), tuple(self.spec.switching.sequence))
        ]
        for k, event in enumerate(self.spec.events):
            if event.switching is not None and event.switching.sequence is not None:
                path = ("events", Index(k), "switching", "sequence")
                places.append((path, tuple(event.switching.sequence)))
        for path, names in places:
            edges = {
                (index[s], index[d]) for nm in names for s, d, _ in self.spec.topologies[nm].edges
            }
            if not has_spanning_tree(n, sorted(edges)):
                self.add(
                    path,
                    f"the union of the switching cycle {' -> '.join(names)} has no directed "
                    "spanning tree: the fleet cannot agree on a formation (Assumption 2); "
                    "--allow-disconnected flies it anyway, for experiments",
                )

    def margin(self, text_sha256: str | None = None) -> None:
        """``text_sha256``: of the text ``sc`` was compiled from (:data:`verdicts` keeps
        its verdict; None: computed, not kept)."""
        if self.spec.safety.allow_beyond_margin:
            return
        if text_sha256 is None:
            rep = _margin_verdict(self.sc)
        else:
            rep = verdicts.get(text_sha256, lambda: _margin_verdict(self.sc))
        if not rep.unstable:
            return
        delays = self.spec.delays
        processes = [(("delays", "self"), delays.self)] + [
            (("delays", "links", name), p) for name, p in delays.links.items()
        ]
        path, process = max(
            processes,
            key=lambda item: item[1].value if isinstance(item[1], ConstantSpec) else item[1].bound,
        )
        key = "value" if isinstance(process, ConstantSpec) else "bound"
        self.add(
            (*path, key),
            f"the delays make the formation unstable: the largest, {rep.max_delay:g} s, is "
            f"{100 * rep.ratio:.0f} % of the uniform-delay margin {rep.margin:.4f} s "
            "and the switching cycle does not save it; set safety.allow_beyond_margin: true to "
            "fly it anyway (then `gcs check` prints the verdict of each channel)",
        )


def safety_issues(
    spec: MissionSpec,
    doc: Document,
    sc: Scenario,
    *,
    allow_disconnected: bool = False,
    text_sha256: str | None = None,
) -> list[str]:
    """Every semantic safety problem of a compiled mission, in line order;
    ``text_sha256``: the SHA-256 (hex) of the text ``spec`` and ``sc`` come from, computed
    by the caller from that text, so the margin verdict of the same text is reused."""
    checker = _Safety(spec, doc, sc, [])
    checker.altitudes()
    checker.speeds()
    checker.geofence()
    checker.graphs(allow_disconnected)
    checker.margin(text_sha256)
    return doc.by_line(checker.issues)


_LIMIT_FIELDS = {
    "speed": ("v_min", "v_max"),
    "accel": ("a_min", "a_max"),
    "heading_rate": ("omega_min", "omega_max"),
    "climb_rate": ("zdot_min", "zdot_max"),
    "climb_accel": ("zddot_min", "zddot_max"),
}


def in_flight_issues(
    spec: MissionSpec, doc: Document, sc: Scenario, flying: FlightConstraints
) -> list[str]:
    """What a mission uploaded in flight changes that it may not: the fleet (ids, order),
    Δt, the profile, the autopilot time constants and the limits of the vehicles in the air."""
    issues: list[str] = []
    if tuple(sc.vehicle_ids) != tuple(flying.vehicle_ids):
        issues.append(
            doc.issue(
                ("fleet", "vehicles"),
                f"the fleet {list(sc.vehicle_ids)} is not the fleet in flight "
                f"{list(flying.vehicle_ids)} (ids in the same order)",
            )
        )
    if abs(sc.dt - flying.dt) > 1e-12:
        issues.append(
            doc.issue(
                ("simulation", "dt"), f"dt {sc.dt:g} s differs from the {flying.dt:g} s in flight"
            )
        )
    if sc.profile != flying.profile:
        issues.append(
            doc.issue(
                ("fleet", "profile"),
                f"profile {sc.profile} differs from the {flying.profile} fleet in flight",
            )
        )
    for name in ("tau_v", "tau_z", "tau_zdot"):
        new, old = getattr(sc.autopilot, name), getattr(flying.autopilot, name)
        if abs(new - old) > 1e-12:
            issues.append(
                doc.issue(
                    ("autopilot", name),
                    f"{name} {new:g} s differs from the {old:g} s of the vehicles in flight",
                )
            )
    for name, (lo_f, hi_f) in _LIMIT_FIELDS.items():
        new = (getattr(sc.limits, lo_f), getattr(sc.limits, hi_f))
        old = (getattr(flying.limits, lo_f), getattr(flying.limits, hi_f))
        if new != old:
            given = spec.limits is not None and getattr(spec.limits, name) is not None
            path = ("limits", name) if given else ("limits",)
            issues.append(
                doc.issue(
                    path,
                    f"limits.{name} [{new[0]:g}, {new[1]:g}] differs from the "
                    f"[{old[0]:g}, {old[1]:g}] of the vehicles in flight",
                )
            )
    return doc.by_line(issues)
