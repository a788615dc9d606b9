"""A validated mission -> :class:`gcs.core.scenario.Scenario`, and the loader pipeline.

``load_mission`` = read -> parse with lines (:mod:`.yamlsource`) -> schema
(:mod:`.schema`) -> cross-references (:mod:`.validate`) -> compile (here). Each stage
reports every problem it finds as one :class:`MissionError`; a later stage runs only on
what the earlier one accepted, so compiling cannot fail on a file that got this far.
"""

from __future__ import annotations

import hashlib
import math
import os

import numpy as np

from fcbase.errors import MissionError
from fcbase.units import G0
from fcbase.yamlsource import parse_yaml, read_source
from gcs.core.scenario import (
    Autopilot,
    Gains,
    Limits,
    Phase,
    Reference,
    Scenario,
    Switching,
    Topology,
)
from gcs.mission.safety import FlightConstraints, in_flight_issues, safety_issues
from gcs.mission.schema import (
    LimitsSpec,
    MissionSpec,
    ReferenceChange,
    ReferenceSpec,
    SwitchingChange,
    SwitchingSpec,
    VehicleSpec,
    check_schema,
    delay_class,
)
from gcs.mission.validate import SELF_CLASS, cross_check

Bound = tuple[float, float]

PROFILE_LIMITS: dict[str, dict[str, Bound]] = {
    "fixed-wing": {  # Table 2
        "speed": (10.0, 600.0),
        "accel": (-5 * G0, 5 * G0),
        "heading_rate": (-math.pi / 2, math.pi / 2),
        "climb_rate": (-30.0, 30.0),
        "climb_accel": (-5.0, 5.0),
    },
    "multicopter": {
        "speed": (0.0, 15.0),
        "accel": (-5.0, 5.0),
        "heading_rate": (-math.inf, math.inf),
        "climb_rate": (-3.0, 3.0),
        "climb_accel": (-3.0, 3.0),
    },
}
"""Eq. 6 limits (SI) a profile implies for every key ``limits`` leaves out."""


def _limits(profile: str, given: LimitsSpec | None) -> Limits:
    bounds = dict(PROFILE_LIMITS[profile])
    if given is not None:
        bounds.update({k: v for k, v in given.model_dump().items() if v is not None})
    return Limits(
        *bounds["speed"],
        *bounds["accel"],
        *bounds["heading_rate"],
        *bounds["climb_rate"],
        *bounds["climb_accel"],
    )


def _state_row(v: VehicleSpec) -> tuple[float, ...]:
    """Table 1 row -> x, y, z, v_x, v_y, v_z (m, m/s); heading counter-clockwise from +x."""
    heading = math.radians(v.heading_deg)
    return (*v.position, v.speed * math.cos(heading), v.speed * math.sin(heading), v.climb_rate)


def _reference(ref: ReferenceSpec) -> Reference:
    return Reference.from_speed_heading(ref.speed, math.radians(ref.heading_deg), ref.altitude)


def _apply_reference(ref: ReferenceSpec, change: ReferenceChange | None) -> ReferenceSpec:
    if change is None:
        return ref
    return ref.model_copy(update=change.model_dump(exclude_none=True))


def _apply_switching(sw: Switching, change: SwitchingChange | None) -> Switching:
    if change is None:
        return sw
    return Switching(
        sw.sequence if change.sequence is None else tuple(change.sequence),
        sw.dwell if change.dwell is None else change.dwell,
        sw.union if change.union is None else change.union,
    )


def _switching(spec: SwitchingSpec) -> Switching:
    return Switching(tuple(spec.sequence), spec.dwell, spec.union)


def _phases(spec: MissionSpec) -> tuple[Phase, ...]:
    """Phase 0 from the top-level keys, then one phase per event carrying the rest forward."""
    formation = spec.initial_formation
    if formation is None:
        formation = next(iter(spec.formations))
    ref, sw = spec.reference, _switching(spec.switching)
    phases = [Phase(0.0, formation, _reference(ref), sw)]
    for event in spec.events:
        formation = formation if event.formation is None else event.formation
        ref = _apply_reference(ref, event.reference)
        sw = _apply_switching(sw, event.switching)
        phases.append(Phase(event.at, formation, _reference(ref), sw))
    return tuple(phases)


def compile_mission(spec: MissionSpec, source: str) -> Scenario:
    """Build the :class:`Scenario` of a mission that passed schema and cross-checks.

    Vehicle ids become 0-based indices in ``fleet.vehicles`` order. Delay class 0 is
    ``delays.self``; link classes follow in file order.
    """
    ids = tuple(v.id for v in spec.fleet.vehicles)
    links = spec.fleet.links
    sysids: tuple[int, ...] = ()
    vehicle_links: tuple[str, ...] = ()
    if links is not None:
        sysids = tuple(v.sysid if v.sysid is not None else v.id for v in spec.fleet.vehicles)
        vehicle_links = tuple(links[v.link] for v in spec.fleet.vehicles)  # type: ignore[index]
    index = {vid: i for i, vid in enumerate(ids)}
    initial_state = np.array([_state_row(v) for v in spec.fleet.vehicles])
    formations = {
        name: np.array([offsets[vid] for vid in ids]) for name, offsets in spec.formations.items()
    }
    delays = spec.delays
    link_classes = [
        delay_class(name, process, spec.seed, k + 1)
        for k, (name, process) in enumerate(delays.links.items())
    ]
    classes = (delay_class(SELF_CLASS, delays.self, spec.seed, 0), *link_classes)
    class_index = {name: k + 1 for k, name in enumerate(delays.links)}
    topologies: dict[str, Topology] = {}
    links: dict[tuple[int, int], int] = {}
    for name, topology in spec.topologies.items():
        edges = []
        for src, dst, cls in topology.edges:
            edge = (index[src], index[dst])
            edges.append(edge)
            links[edge] = class_index[cls if cls is not None else delays.default]  # type: ignore[index]
        topologies[name] = Topology(name, tuple(edges))
    g = spec.gains
    ap = spec.autopilot
    return Scenario(
        name=spec.name,
        source=source,
        vehicle_ids=ids,
        autopilots=tuple(v.autopilot for v in spec.fleet.vehicles),
        profile=spec.fleet.profile,
        initial_state=initial_state,
        formations=formations,
        topologies=topologies,
        links=links,
        delay_classes=classes,
        self_delay=0,
        gains=Gains(g.k1, g.k2, g.k3, g.velocity_gain, g.alpha),
        autopilot=Autopilot(ap.tau_v, ap.tau_z, ap.tau_zdot),
        limits=_limits(spec.fleet.profile, spec.limits),
        pinning=spec.pinning,
        phases=_phases(spec),
        duration=spec.simulation.duration,
        dt=spec.simulation.dt,
        mode=spec.mode,
        projection=spec.projection,
        seed=spec.seed,
        description=spec.description,
        min_altitude=float(spec.safety.min_altitude),
        vehicle_sysids=sysids,
        vehicle_links=vehicle_links,
        vehicle_link_names=tuple(v.link for v in spec.fleet.vehicles) if links else (),  # type: ignore[misc]
    )


def load_mission_text(
    text: str,
    source: str = "<string>",
    *,
    allow_disconnected: bool = False,
    flying: FlightConstraints | None = None,
) -> Scenario:
    """Parse, validate and compile mission YAML ``text``; ``source`` names it in messages.

    After the schema and the cross-checks, the safety checks of :mod:`.safety` run on the
    compiled mission (``allow_disconnected`` lets a switching cycle without a directed
    spanning tree through, for experiments). ``flying``: the mission is an upload to a
    fleet in the air, which it may not change (fleet, Δt, profile, autopilot, limits).

    Raises :class:`MissionError` (and nothing else) for bad content, listing every issue.
    """
    doc = parse_yaml(text, source)
    spec = check_schema(doc)
    issues = cross_check(spec, doc)
    if issues:
        raise MissionError(issues)
    sc = compile_mission(spec, source)
    digest = hashlib.sha256(text.encode()).hexdigest()  # of what was compiled: never a claim
    issues = safety_issues(spec, doc, sc, allow_disconnected=allow_disconnected, text_sha256=digest)
    if flying is not None:
        issues = doc.by_line([*issues, *in_flight_issues(spec, doc, sc, flying)])
    if issues:
        raise MissionError(issues)
    return sc


def load_mission(path: str | os.PathLike[str], *, allow_disconnected: bool = False) -> Scenario:
    """Load the mission file at ``path``; ``Scenario.source`` is the path as given."""
    source = os.fspath(path)
    return load_mission_text(read_source(source), source, allow_disconnected=allow_disconnected)
