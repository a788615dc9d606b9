"""Cross-reference checks on a schema-valid mission: what one key says about another.

Run only after :func:`gcs.mission.schema.check_schema` passed, so every value here has its
type and SI unit. Each check reports the key path of the value that is wrong (the edge, not
the topology; the second duplicate, not the first) so the line points where to edit.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

from fcbase.yamlsource import Document, Index, KeyPath, format_path
from gcs.mission.schema import (
    MAX_SYSID,
    EventSpec,
    LimitsSpec,
    MissionSpec,
    SwitchingChange,
    SwitchingSpec,
    delay_class,
)
from protocol.faultspec import ConstantSpec, TimeVaryingDelay

_URL = re.compile(r"^(udpin|udpout)://([^\s:]+):(\d{1,5})$")
"""A vehicle link URL, as ``gcs serve --vehicles`` takes them."""

UNBOUNDED_LIMITS = frozenset({"heading_rate"})
"""Limits that may be infinite (a multicopter yaws freely); every other one must be finite."""

SELF_CLASS = "self"
"""The compiled name of the ``delays.self`` process; not available to ``delays.links``."""

_LIMIT_UNITS = {
    "speed": "m/s",
    "accel": "m/s^2",
    "heading_rate": "rad/s",
    "climb_rate": "m/s",
    "climb_accel": "m/s^2",
}


def _names(names: Iterable[object]) -> str:
    listed = ", ".join(str(n) for n in names)
    return f"(defined: {listed})" if listed else "(none are defined)"


@dataclass
class _Checker:
    spec: MissionSpec
    doc: Document
    issues: list[str] = field(default_factory=list)

    def add(self, path: KeyPath, message: str) -> None:
        self.issues.append(self.doc.issue(path, message))

    def fleet(self) -> None:
        first: dict[int, int] = {}
        for i, vehicle in enumerate(self.spec.fleet.vehicles):
            if vehicle.id in first:
                where = format_path(("fleet", "vehicles", Index(first[vehicle.id])))
                path = ("fleet", "vehicles", Index(i), "id")
                self.add(path, f"duplicate vehicle id {vehicle.id} (also {where})")
            else:
                first[vehicle.id] = i
        self.fleet_links()

    def fleet_links(self) -> None:
        """Which vehicle flies on which MAVLink link, and its system id there."""
        fleet = self.spec.fleet
        links = fleet.links
        if links is None:
            for i, vehicle in enumerate(fleet.vehicles):
                path = ("fleet", "vehicles", Index(i))
                if vehicle.id > MAX_SYSID:
                    message = (
                        f"must be <= {MAX_SYSID}, got {vehicle.id} (the id is the vehicle's "
                        "MAVLink system id; a larger fleet maps its vehicles onto several "
                        "links: fleet.links and each vehicle's link and sysid)"
                    )
                    self.add((*path, "id"), message)
                for key in ("link", "sysid"):
                    if getattr(vehicle, key) is not None:
                        self.add((*path, key), f"{key} needs fleet.links (the named links)")
            return
        urls: dict[str, str] = {}
        for name, url in links.items():
            path = ("fleet", "links", name)
            m = _URL.match(url)
            if m is None or not 0 < int(m.group(3)) < 65536:
                self.add(path, f"expected udpin://HOST:PORT or udpout://HOST:PORT, got {url!r}")
            elif url in urls:
                self.add(path, f"{url} is also link '{urls[url]}'; name each link once")
            else:
                urls[url] = name
        used: dict[tuple[str, int], int] = {}
        for i, vehicle in enumerate(fleet.vehicles):
            path = ("fleet", "vehicles", Index(i))
            if vehicle.link is None:
                self.add(path, f"no link: name one of fleet.links {_names(links)}")
                continue
            if vehicle.link not in links:
                self.add((*path, "link"), f"unknown link '{vehicle.link}' {_names(links)}")
                continue
            sysid = vehicle.sysid if vehicle.sysid is not None else vehicle.id
            if vehicle.sysid is None and sysid > MAX_SYSID - 1:
                message = (
                    f"vehicle {vehicle.id} needs a sysid (1..{MAX_SYSID - 1}) on link "
                    f"'{vehicle.link}': its id is no MAVLink system id"
                )
                self.add((*path, "id"), message)
                continue
            other = used.setdefault((vehicle.link, sysid), i)
            if other != i:
                where = format_path(("fleet", "vehicles", Index(other)))
                key = "sysid" if vehicle.sysid is not None else "id"
                message = f"system id {sysid} is already used on link '{vehicle.link}' by {where}"
                self.add((*path, key), message)

    def formations(self, ids: set[int]) -> None:
        for name, offsets in self.spec.formations.items():
            missing = [str(i) for i in sorted(ids) if i not in offsets]
            if missing:
                self.add(("formations", name), f"no offset for vehicle(s) {', '.join(missing)}")
            for vid in offsets:
                if vid not in ids:
                    self.add(("formations", name, vid), f"vehicle {vid} is not in the fleet")
        initial = self.spec.initial_formation
        if initial is not None and initial not in self.spec.formations:
            known = _names(self.spec.formations)
            self.add(("initial_formation",), f"unknown formation '{initial}' {known}")

    def limits(self, limits: LimitsSpec) -> None:
        for name, unit in _LIMIT_UNITS.items():
            bound = getattr(limits, name)
            if bound is None:
                continue
            lo, hi = bound
            path = ("limits", name)
            if name not in UNBOUNDED_LIMITS and not (math.isfinite(lo) and math.isfinite(hi)):
                message = (
                    f"must be finite, got [{lo:g}, {hi:g}] {unit} (only heading_rate may be "
                    "unlimited)"
                )
                self.add(path, message)
            elif not lo < hi:
                message = f"inconsistent limits: min {lo:g} {unit} is not below max {hi:g} {unit}"
                self.add(path, message)
            elif name == "speed" and lo < 0:
                self.add(path, f"the minimum speed must be >= 0, got {lo:g} m/s")
            elif name != "speed" and not lo < 0 < hi:
                self.add(path, f"must contain 0 (min < 0 < max), got [{lo:g}, {hi:g}] {unit}")

    def delays(self) -> set[str]:
        """Check the delay processes; returns the usable link class names."""
        delays, duration = self.spec.delays, self.spec.simulation.duration
        processes: list[tuple[KeyPath, str, TimeVaryingDelay]] = [
            (("delays", "self"), SELF_CLASS, delays.self)
        ]
        for name, process in delays.links.items():
            path = ("delays", "links", name)
            if name == SELF_CLASS:
                self.add(path, f"the class name '{SELF_CLASS}' is reserved for delays.self")
            processes.append((path, name, process))
        for path, name, process in processes:
            d = delay_class(name, process, self.spec.seed, 0).derivative_bound
            if d >= 1:
                message = (
                    f"derivative bound d = {d:.2f} >= 1 breaks Assumption 1 (tau-dot <= d < 1)"
                )
                self.add(path, message)
            if isinstance(process, ConstantSpec):
                key, bound = "value", process.value
            else:
                key, bound = "bound", process.bound
            if bound > duration:
                message = f"delay bound {bound:g} s exceeds the simulation duration {duration:g} s"
                self.add((*path, key), message)
        if delays.default is not None and delays.default not in delays.links:
            message = f"unknown delay class '{delays.default}' {_names(delays.links)}"
            self.add(("delays", "default"), message)
        return set(delays.links) - {SELF_CLASS}

    def topologies(self, ids: set[int], classes: set[str]) -> None:
        default = self.spec.delays.default
        link_class: dict[tuple[int, int], tuple[str, KeyPath]] = {}
        for name, topology in self.spec.topologies.items():
            seen: dict[tuple[int, int], int] = {}
            for i, (src, dst, given) in enumerate(topology.edges):
                path = ("topologies", name, "edges", Index(i))
                unknown = [v for v in dict.fromkeys((src, dst)) if v not in ids]
                for vid in unknown:
                    self.add(path, f"vehicle {vid} is not in the fleet")
                if src == dst:
                    message = f"self-loop {src} -> {dst} (a vehicle's own delay is delays.self)"
                    self.add(path, message)
                    continue
                if (src, dst) in seen:
                    self.add(path, f"duplicate edge {src} -> {dst} (also edges[{seen[src, dst]}])")
                    continue
                seen[src, dst] = i
                cls = given if given is not None else default
                if cls is None:
                    message = (
                        f"edge {src} -> {dst} names no delay class and delays.default is unset"
                    )
                    self.add(path, message)
                elif cls not in classes:
                    self.add(path, f"unknown delay class '{cls}' {_names(sorted(classes))}")
                elif not unknown:
                    other = link_class.setdefault((src, dst), (cls, path))
                    if other[0] != cls:
                        message = (
                            f"link {src} -> {dst} has delay class '{cls}' here but '{other[0]}' "
                            f"in {format_path(other[1])}; a link has one delay process"
                        )
                        self.add(path, message)

    def switching(self, switching: SwitchingSpec | SwitchingChange, path: KeyPath) -> None:
        for k, name in enumerate(switching.sequence or ()):
            if name not in self.spec.topologies:
                message = f"unknown topology '{name}' {_names(self.spec.topologies)}"
                self.add((*path, "sequence", Index(k)), message)
        dt = self.spec.simulation.dt
        if switching.dwell is not None and switching.dwell < dt:
            message = (
                f"dwell {switching.dwell:g} s is shorter than the controller period "
                f"simulation.dt = {dt:g} s"
            )
            self.add((*path, "dwell"), message)

    def events(self, events: tuple[EventSpec, ...]) -> None:
        duration = self.spec.simulation.duration
        for i, event in enumerate(events):
            path = ("events", Index(i))
            if event.at >= duration:
                message = (
                    f"at {event.at:g} s is not before the end of the simulation "
                    f"(simulation.duration = {duration:g} s)"
                )
                self.add((*path, "at"), message)
            if i > 0 and event.at <= events[i - 1].at:
                message = (
                    f"events must be in increasing time order: {event.at:g} s is not after "
                    f"{events[i - 1].at:g} s (events[{i - 1}].at)"
                )
                self.add((*path, "at"), message)
            if event.formation is not None and event.formation not in self.spec.formations:
                message = f"unknown formation '{event.formation}' {_names(self.spec.formations)}"
                self.add((*path, "formation"), message)
            if event.switching is not None:
                self.switching(event.switching, (*path, "switching"))

    def simulation(self) -> None:
        sim = self.spec.simulation
        if sim.dt > sim.duration:
            self.add(("simulation", "dt"), f"dt {sim.dt:g} s exceeds duration {sim.duration:g} s")


def cross_check(spec: MissionSpec, doc: Document) -> list[str]:
    """Every cross-reference problem of a schema-valid mission, as issues in line order."""
    checker = _Checker(spec, doc)
    ids = {v.id for v in spec.fleet.vehicles}
    checker.fleet()
    checker.formations(ids)
    if spec.limits is not None:
        checker.limits(spec.limits)
    classes = checker.delays()
    checker.topologies(ids, classes)
    checker.switching(spec.switching, ("switching",))
    checker.events(spec.events)
    checker.simulation()
    return doc.by_line(checker.issues)
