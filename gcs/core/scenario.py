"""The compiled, validated scenario: what a mission file means, as frozen dataclasses.

A mission YAML is parsed and validated once (``gcs.mission``) and compiled into a
:class:`Scenario`. Everything downstream (offline simulator, formation service,
vehicle simulator) reads only this. Indices are 0-based positions in
``Scenario.vehicle_ids``; ``vehicle_ids`` holds the user-facing ids (the MAVLink sysids).

Frame: the paper's ground frame, said once here. x and y span the horizontal plane
(x = east, y = north when mapped onto the Earth, i.e. ENU), z is height, up.
Heading θ is measured counter-clockwise from +x, ``θ = atan2(v_y, v_x)``. The
MAVLink boundary converts to NED. All values are SI (m, s, rad); g was already
converted by the loader.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

Mode = Literal["corrected", "paper", "basic"]
Projection = Literal["tangential", "paper", "off"]
Pinning = Literal["altitude", "all", "none"]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Gains:
    """Consensus gains (Eq. 11–14). ``k3 = k1·k2`` in the paper; not enforced."""

    k1: float
    k2: float
    k3: float
    velocity_gain: Literal["2/k2", "k2"] = "2/k2"
    alpha: float = 1.0
    """Velocity weight α of the basic consensus, Eq. 8 (``basic`` mode only)."""

    @property
    def c(self) -> float:
        """Relative-velocity weight: 2/k2 (Eq. 12–14, default) or k2 (Eq. 11 as printed)."""
        return 2.0 / self.k2 if self.velocity_gain == "2/k2" else self.k2


@dataclass(frozen=True)
class Autopilot:
    """Time constants of the decoupled autopilot model, Eq. 5 (Table 2), in seconds."""

    tau_v: float
    tau_z: float
    tau_zdot: float


@dataclass(frozen=True)
class Limits:
    """Flight limits of Eq. 6, SI units.

    speed (m/s), tangential acceleration v̇ (m/s²), heading rate θ̇ (rad/s),
    climb rate ż (m/s), climb acceleration z̈ (m/s²). An infinite bound means "no limit".
    """

    v_min: float
    v_max: float
    a_min: float
    a_max: float
    omega_min: float
    omega_max: float
    zdot_min: float
    zdot_max: float
    zddot_min: float
    zddot_max: float


@dataclass(frozen=True)
class DelayClass:
    """One delay process τ_m(t) (docs/paper.md S7), shared by every link of its class.

    * ``constant``: τ = bound.
    * ``sinusoid``: τ = (bound/2)(1 + sin(2π·frequency·t + phase)).
    * ``random``: piecewise-linear between knots ``knot_spacing`` apart, each knot
      drawn i.i.d. from U[0, bound] with ``seed``.
    """

    name: str
    model: Literal["constant", "sinusoid", "random"]
    bound: float
    frequency: float = 0.0
    phase: float = 0.0
    knot_spacing: float = 0.1
    seed: int = 0

    @property
    def derivative_bound(self) -> float:
        """Upper bound d_m on |τ̇_m| (Assumption 1 needs d_m < 1)."""
        if self.model == "constant":
            return 0.0
        if self.model == "sinusoid":
            return math.pi * self.bound * self.frequency
        return self.bound / self.knot_spacing

    def as_spec(self) -> dict:
        """The process as a mission/emulator delay spec (``{model: ..., ...}``)."""
        if self.model == "constant":
            return {"model": "constant", "value": self.bound}
        if self.model == "sinusoid":
            return {
                "model": "sinusoid",
                "bound": self.bound,
                "frequency": self.frequency,
                "phase": self.phase,
            }
        return {
            "model": "random",
            "bound": self.bound,
            "knot_spacing": self.knot_spacing,
            "seed": self.seed,
        }

    def scaled(self, factor: float) -> DelayClass:
        """The same process with every delay multiplied by ``factor``."""
        return DelayClass(
            self.name,
            self.model,
            self.bound * factor,
            self.frequency,
            self.phase,
            self.knot_spacing,
            self.seed,
        )


@dataclass(frozen=True)
class Topology:
    """A communication graph: ``edges`` are (src, dst) index pairs; dst receives from src."""

    name: str
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Switching:
    """A periodic switching schedule: ``sequence`` of topology names, each held ``dwell`` s.

    A one-element sequence is a fixed topology. ``union=True`` flies the union of the
    sequence as one fixed graph (the ``--no-switch`` option of docs/paper.md S10).
    """

    sequence: tuple[str, ...]
    dwell: float
    union: bool = False


@dataclass(frozen=True)
class Reference:
    """The absolute references: velocity ζ* (m/s, (3,)) and altitude z* (m)."""

    velocity: tuple[float, float, float]
    altitude: float

    @staticmethod
    def from_speed_heading(speed: float, heading_rad: float, altitude: float) -> Reference:
        return Reference(
            (speed * math.cos(heading_rad), speed * math.sin(heading_rad), 0.0), altitude
        )


@dataclass(frozen=True)
class Phase:
    """What is in force from ``start`` (s) until the next phase: formation, reference, schedule."""

    start: float
    formation: str
    reference: Reference
    switching: Switching


@dataclass(frozen=True)
class Scenario:
    """A whole validated mission, compiled for the control core.

    Shapes: ``initial_state`` (n, 6) = x, y, z, v_x, v_y, v_z (m, m/s);
    each formation (n, 3) offsets r_i (m); ``links`` maps (src, dst) to a delay-class
    index into ``delay_classes``; ``self_delay`` is the class index of τ_ii.
    """

    name: str
    source: str
    vehicle_ids: tuple[int, ...]
    profile: Literal["fixed-wing", "multicopter"]
    initial_state: np.ndarray
    formations: Mapping[str, np.ndarray]
    topologies: Mapping[str, Topology]
    links: Mapping[tuple[int, int], int]
    delay_classes: tuple[DelayClass, ...]
    self_delay: int
    gains: Gains
    autopilot: Autopilot
    limits: Limits
    pinning: Pinning
    phases: tuple[Phase, ...]
    duration: float
    dt: float
    mode: Mode = "corrected"
    projection: Projection | None = None
    """None means the mode's default (tangential for corrected, paper for paper mode)."""
    seed: int = 0
    description: str = ""
    autopilots: tuple[str, ...] = ()
    """Per vehicle ``px4`` or ``ardupilot``: the firmware the simulated vehicles behave as
    (empty: all PX4). Only the simulator reads it; the service detects each vehicle's."""
    min_altitude: float = 0.0
    """The mission's altitude floor (``safety.min_altitude``, m above the ground of each
    vehicle's home): the service never sends an altitude setpoint below it."""
    vehicle_sysids: tuple[int, ...] = ()
    """Each vehicle's MAVLink system id on its link; empty: ``vehicle_ids`` (one link)."""
    vehicle_links: tuple[str, ...] = ()
    """Each vehicle's link URL (the mission's ``fleet.links``); empty: not mapped."""
    vehicle_link_names: tuple[str, ...] = ()
    """Each vehicle's link by its name in the mission (empty: not mapped)."""

    @property
    def sysids(self) -> tuple[int, ...]:
        """Each vehicle's MAVLink system id."""
        return self.vehicle_sysids or self.vehicle_ids

    def __post_init__(self) -> None:
        object.__setattr__(self, "initial_state", _frozen(self.initial_state))
        object.__setattr__(self, "formations", {k: _frozen(v) for k, v in self.formations.items()})

    @property
    def n(self) -> int:
        return len(self.vehicle_ids)

    def phase_at(self, t: float) -> Phase:
        """The phase in force at time t (s)."""
        current = self.phases[0]
        for ph in self.phases[1:]:
            if ph.start <= t:
                current = ph
            else:
                break
        return current


def with_overrides(
    sc: Scenario,
    *,
    delay_scale: float | None = None,
    uniform_delay: float | None = None,
    constant_delays: bool = False,
    no_switch: bool = False,
    duration: float | None = None,
    mode: Mode | None = None,
    projection: Projection | None = None,
) -> Scenario:
    """A copy of ``sc`` with command-line overrides applied (docs/paper.md S7, S10 options).

    ``uniform_delay`` T sets every class, the self delay included, to the constant T;
    ``constant_delays`` holds every class at its bound, τ_m = h_m (docs/paper.md S7);
    ``delay_scale`` c multiplies every delay by c; ``no_switch`` flies the union of each
    phase's switching sequence as one fixed graph.
    """
    from dataclasses import replace

    classes = sc.delay_classes
    if constant_delays:
        classes = tuple(DelayClass(c.name, "constant", c.bound) for c in classes)
    if uniform_delay is not None:
        classes = tuple(DelayClass(c.name, "constant", float(uniform_delay)) for c in classes)
    if delay_scale is not None:
        classes = tuple(c.scaled(delay_scale) for c in classes)
    phases = sc.phases
    if no_switch:
        phases = tuple(replace(p, switching=replace(p.switching, union=True)) for p in phases)
    return replace(
        sc,
        delay_classes=classes,
        phases=phases,
        duration=sc.duration if duration is None else float(duration),
        mode=mode or sc.mode,
        projection=projection if projection is not None else sc.projection,
    )
