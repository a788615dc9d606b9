"""Pydantic models of a mission file as written: one model per mapping, nothing coerced.

Every model forbids unknown keys, is frozen and strict (``"5"`` is not a number, ``1`` is
not ``true``). Physical values go through :mod:`fcbase.units`, so after validation
every float is SI. Checks that need more than one value (vehicle ids in edges, names that
must exist, limits that must be ordered) are in :mod:`gcs.mission.validate`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from fcbase.delays import derive_seed
from fcbase.errors import MissionError
from fcbase.specerrors import fail as _fail
from fcbase.specerrors import quantity as _quantity
from fcbase.specerrors import schema_issues
from fcbase.units import Dimension
from fcbase.yamlsource import Document, show
from gcs.core.scenario import DelayClass
from protocol.faultspec import ConstantSpec, SinusoidSpec, TimeVaryingDelay

Length = Annotated[float, _quantity(Dimension.LENGTH)]
Speed = Annotated[float, _quantity(Dimension.SPEED)]
Angle = Annotated[float, _quantity(Dimension.ANGLE)]
Time = Annotated[float, _quantity(Dimension.TIME)]
PositiveTime = Annotated[Time, Field(gt=0)]
NonNegativeTime = Annotated[Time, Field(ge=0)]
NonNegativeSpeed = Annotated[Speed, Field(ge=0)]
PositiveNumber = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Length, Length, Length]
"""(x, y, z) in metres, ground frame of :mod:`gcs.core.scenario` (x east, y north, z up)."""


SpeedLimit = Annotated[float, _quantity(Dimension.SPEED, allow_inf=True)]
AccelLimit = Annotated[float, _quantity(Dimension.ACCELERATION, allow_inf=True)]
RateLimit = Annotated[float, _quantity(Dimension.ANGULAR_RATE, allow_inf=True)]
SpeedBound = tuple[SpeedLimit, SpeedLimit]
"""A ``[min, max]`` limit pair; ``inf`` is allowed and means "no limit"."""
AccelBound = tuple[AccelLimit, AccelLimit]
RateBound = tuple[RateLimit, RateLimit]

EDGE_FORM = "[from_id, to_id] or [from_id, to_id, delay_class]"


def _edge(value: object) -> tuple[int, int, str | None]:
    """``[from, to]`` or ``[from, to, class]``: ``to`` receives ``from``'s state."""
    if isinstance(value, tuple) and len(value) in (2, 3):
        src, dst = value[0], value[1]
        cls = value[2] if len(value) == 3 else None
        if len(value) == 3 and not isinstance(cls, str):
            raise _fail("edge", f"the delay class (third item) must be a name, got {show(cls)}")
        if all(isinstance(i, int) and not isinstance(i, bool) for i in (src, dst)):
            return (src, dst, cls)
    raise _fail("edge", f"expected an edge {EDGE_FORM} with integer vehicle ids, got {show(value)}")


Edge = Annotated[tuple[int, int, str | None], BeforeValidator(_edge)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class VehicleSpec(_Model):
    """One row of Table 1: the initial state of a vehicle."""

    id: int = Field(ge=1, le=65535)
    """The vehicle's name in the mission; also its MAVLink system id (then 1..255) unless
    the fleet is mapped onto links (``fleet.links``) and ``sysid`` says otherwise."""
    position: Vec3
    speed: NonNegativeSpeed
    heading_deg: Finite
    """Degrees, counter-clockwise from +x."""
    climb_rate: Speed = 0.0
    autopilot: Literal["px4", "ardupilot"] = "px4"
    """The firmware the simulated vehicle behaves as (vehicle_sim); the service detects it
    from the HEARTBEAT, whatever the mission says."""
    link: str | None = None
    """The name of the vehicle's MAVLink link in ``fleet.links``."""
    sysid: int | None = Field(default=None, ge=1, le=254)
    """The vehicle's MAVLink system id on its link (default: its id)."""


MAX_VEHICLES = 10_000
"""Vehicles in one mission: up to 255 on one MAVLink link (one system id each), more over
several links (``fleet.links``)."""
MAX_SYSID = 255
"""System ids of a fleet on one link without ``fleet.links`` (the mission's ids)."""


class FleetSpec(_Model):
    profile: Literal["fixed-wing", "multicopter"]
    vehicles: tuple[VehicleSpec, ...] = Field(min_length=1, max_length=MAX_VEHICLES)
    links: dict[str, str] | None = None
    """Named MAVLink links, ``udpin://HOST:PORT`` or ``udpout://HOST:PORT`` each (several
    ports, or MAVLink routers); each vehicle names its own (``link``), and system ids
    (1..254) are unique per link. Without it the fleet is one link of up to 255 ids."""


class ReferenceSpec(_Model):
    """ζ* as a horizontal speed and heading, and the altitude z* (docs/paper.md S4)."""

    speed: NonNegativeSpeed
    heading_deg: Finite = 0.0
    altitude: Length


class ReferenceChange(_Model):
    """A partial :class:`ReferenceSpec` in an event; missing fields keep their value."""

    speed: NonNegativeSpeed | None = None
    heading_deg: Finite | None = None
    altitude: Length | None = None


GAIN_MIN = 1e-3
GAIN_MAX = 100.0
"""Sane bounds of every consensus gain (the paper's are 0.6, 1.1, 0.66): a gain of 1e300
turns the first tick's command into an overflow, one of 1e-9 into a fleet that never forms."""
Gain = Annotated[float, Field(ge=GAIN_MIN, le=GAIN_MAX, allow_inf_nan=False)]
TAU_MAX = 1000.0
"""Bound (s) of the autopilot time constants (Table 2 has 10, 0.3, 0.3)."""
TimeConstant = Annotated[Time, Field(gt=0, le=TAU_MAX)]


class GainsSpec(_Model):
    k1: Gain
    k2: Gain
    k3: Gain
    velocity_gain: Literal["2/k2", "k2"] = "2/k2"
    alpha: Gain = 1.0


class AutopilotSpec(_Model):
    tau_v: TimeConstant
    tau_z: TimeConstant
    tau_zdot: TimeConstant


class LimitsSpec(_Model):
    """Eq. 6 limits as ``[min, max]``; an absent key takes the fleet profile's default."""

    speed: SpeedBound | None = None
    accel: AccelBound | None = None
    heading_rate: RateBound | None = None
    climb_rate: SpeedBound | None = None
    climb_accel: AccelBound | None = None


class TopologySpec(_Model):
    edges: tuple[Edge, ...]


class SwitchingSpec(_Model):
    sequence: tuple[str, ...] = Field(min_length=1)
    dwell: PositiveTime = 0.5
    union: bool = False


class SwitchingChange(_Model):
    """A partial :class:`SwitchingSpec` in an event."""

    sequence: tuple[str, ...] | None = Field(default=None, min_length=1)
    dwell: PositiveTime | None = None
    union: bool | None = None


def delay_class(name: str, process: TimeVaryingDelay, default_seed: int, index: int) -> DelayClass:
    """A ``delays`` process compiled as the :class:`DelayClass` at position ``index``.

    A constant's ``value`` is stored as its bound. A random process without a seed gets
    one derived from the mission's seed and ``index``, so such classes stay independent;
    as a plain seed it drives an emulated link the same way (:mod:`fcbase.delays`).
    """
    if isinstance(process, ConstantSpec):
        return DelayClass(name, "constant", process.value)
    if isinstance(process, SinusoidSpec):
        return DelayClass(name, "sinusoid", process.bound, process.frequency, process.phase)
    seed = derive_seed(default_seed, index) if process.seed is None else process.seed
    return DelayClass(name, "random", process.bound, knot_spacing=process.knot_spacing, seed=seed)


class DelaysSpec(_Model):
    """The delay processes of :mod:`protocol.faultspec` (the emulator's too)."""

    self: TimeVaryingDelay
    """τ_ii, the self (measurement/computation) latency."""
    links: dict[str, TimeVaryingDelay]
    default: str | None = None
    """The class of edges that name none."""


class EventSpec(_Model):
    """A change at time ``at`` (s); what it does not name carries over."""

    at: PositiveTime
    formation: str | None = None
    reference: ReferenceChange | None = None
    switching: SwitchingChange | None = None

    @model_validator(mode="after")
    def _changes_something(self) -> EventSpec:
        if self.formation is None and self.reference is None and self.switching is None:
            raise _fail("event", "an event must change formation, reference or switching")
        return self


DEFAULT_MIN_ALTITUDE = 20.0
"""m above the origin's ground: no commanded altitude (z* + r_i.z) may be lower."""
DEFAULT_GEOFENCE_RADIUS = 20_000.0
"""m about the origin, horizontally (the paper's mission flies 7.6 km)."""


class GeofenceSpec(_Model):
    """Where the fleet may fly, horizontally, about the origin: a radius or a polygon."""

    radius: Annotated[Length, Field(gt=0)] | None = None
    polygon: tuple[tuple[Length, Length], ...] | None = Field(default=None, min_length=3)
    """Vertices [x, y] (m, x east, y north) in order; the origin need not be inside."""

    @model_validator(mode="after")
    def _one_shape(self) -> GeofenceSpec:
        if (self.radius is None) == (self.polygon is None):
            raise _fail("geofence", "give exactly one of 'radius' or 'polygon'")
        return self


class SafetySpec(_Model):
    """Semantic limits checked at load and at upload (missions/README.md, ``safety``)."""

    min_altitude: Length = DEFAULT_MIN_ALTITUDE
    geofence: GeofenceSpec = GeofenceSpec(radius=DEFAULT_GEOFENCE_RADIUS)
    max_speed: Annotated[Speed, Field(gt=0)] | None = None
    """None: no bound beyond ``limits.speed`` (the profile default: fixed-wing 600 m/s)."""
    allow_beyond_margin: bool = False
    """Fly delays beyond the uniform-delay margin (an experiment, not a flight)."""


class SimulationSpec(_Model):
    duration: PositiveTime
    dt: PositiveTime = 0.01


class MissionSpec(_Model):
    """A whole mission file; the top-level mapping."""

    name: str = Field(min_length=1)
    description: str = ""
    fleet: FleetSpec
    formations: dict[str, dict[int, Vec3]] = Field(min_length=1)
    initial_formation: str | None = None
    reference: ReferenceSpec
    gains: GainsSpec
    autopilot: AutopilotSpec
    limits: LimitsSpec | None = None
    pinning: Literal["altitude", "all", "none"] = "altitude"
    topologies: dict[str, TopologySpec] = Field(min_length=1)
    switching: SwitchingSpec
    delays: DelaysSpec
    events: tuple[EventSpec, ...] = ()
    simulation: SimulationSpec
    mode: Literal["corrected", "paper", "basic"] = "corrected"
    projection: Literal["tangential", "paper", "off"] | None = None
    seed: int = Field(default=0, ge=0)
    safety: SafetySpec = SafetySpec()


def check_schema(doc: Document) -> MissionSpec:
    """Validate a parsed document against :class:`MissionSpec`.

    Every schema error of the file is collected into one :class:`MissionError`.
    """
    if doc.data is None:
        keys = ", ".join(k for k, f in MissionSpec.model_fields.items() if f.is_required())
        raise MissionError([doc.issue((), f"the mission is empty; expected a mapping of {keys}")])
    try:
        return MissionSpec.model_validate(doc.data)
    except ValidationError as exc:
        issues = schema_issues(exc, doc.data, MissionSpec, doc.issue)
        raise MissionError(doc.by_line(issues)) from None
