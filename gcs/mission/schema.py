"""Pydantic models of a mission file as written: one model per mapping, nothing coerced.

Every model forbids unknown keys, is frozen and strict (``"5"`` is not a number, ``1`` is
not ``true``). Physical values go through :mod:`fcbase.units`, so after validation
every float is SI. Checks that need more than one value (vehicle ids in edges, names that
must exist, limits that must be ordered) are in :mod:`gcs.mission.validate`.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from types import UnionType
from typing import Annotated, Literal, Union, get_args, get_origin

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)
from pydantic_core import ErrorDetails, PydanticCustomError

from fcbase.errors import MissionError
from fcbase.units import Dimension, QuantityError, parse_quantity
from fcbase.yamlsource import Document, Index, KeyPath, show
from gcs.core.scenario import DelayClass


def _fail(kind: str, message: str) -> PydanticCustomError:
    """An error whose ``message`` is kept verbatim (pydantic would format braces in it)."""
    return PydanticCustomError(kind, "{message}", {"message": message})


def _quantity(dimension: Dimension, *, allow_inf: bool = False) -> BeforeValidator:
    """A validator reading ``dimension`` in SI or with a unit; ``None`` passes (optional keys)."""

    def parse(value: object) -> object:
        if value is None:
            return None
        try:
            return parse_quantity(value, dimension, allow_inf=allow_inf)
        except QuantityError as exc:
            raise _fail("quantity", str(exc)) from None

    return BeforeValidator(parse)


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

    id: int = Field(ge=1, le=255)
    position: Vec3
    speed: NonNegativeSpeed
    heading_deg: Finite
    """Degrees, counter-clockwise from +x."""
    climb_rate: Speed = 0.0


MAX_VEHICLES = 255
"""One MAVLink system id (1..255) per vehicle."""


class FleetSpec(_Model):
    profile: Literal["fixed-wing", "multicopter"]
    vehicles: tuple[VehicleSpec, ...] = Field(min_length=1, max_length=MAX_VEHICLES)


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


class ConstantDelay(_Model):
    model: Literal["constant"]
    value: NonNegativeTime

    def compile(self, name: str, default_seed: int) -> DelayClass:
        """The process as a :class:`DelayClass`; ``value`` is stored as its bound."""
        return DelayClass(name, "constant", self.value)


class SinusoidDelay(_Model):
    model: Literal["sinusoid"]
    bound: NonNegativeTime
    frequency: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    """Hz."""
    phase: Angle = 0.0

    def compile(self, name: str, default_seed: int) -> DelayClass:
        return DelayClass(name, "sinusoid", self.bound, self.frequency, self.phase)


class RandomDelay(_Model):
    model: Literal["random"]
    bound: NonNegativeTime
    knot_spacing: PositiveTime = 0.1
    seed: int | None = Field(default=None, ge=0)
    """None: the mission's seed."""

    def compile(self, name: str, default_seed: int) -> DelayClass:
        seed = default_seed if self.seed is None else self.seed
        return DelayClass(name, "random", self.bound, knot_spacing=self.knot_spacing, seed=seed)


DelayProcess = Annotated[ConstantDelay | SinusoidDelay | RandomDelay, Field(discriminator="model")]
DELAY_MODELS = ("constant", "sinusoid", "random")


class DelaysSpec(_Model):
    self: DelayProcess
    """τ_ii, the self (measurement/computation) latency."""
    links: dict[str, DelayProcess]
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


# --- pydantic errors -> "file:line: key.path: message" ------------------------------------

_MISSING = object()
_DISCRIMINATOR = "model"
_NOUNS = {
    "float_type": "a number",
    "int_type": "an integer",
    "int_from_float": "an integer",
    "string_type": "a string",
    "bool_type": "true or false",
    "tuple_type": "a list",
    "list_type": "a list",
    "dict_type": "a mapping",
    "model_type": "a mapping",
    "model_attributes_type": "a mapping",
}
_COMPARISONS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}


@dataclass
class _Where:
    """Where a pydantic ``loc`` lands in the document, and what the schema expected there."""

    path: KeyPath
    value: object
    parent_type: object
    parent_value: object
    key_error: bool


def _unwrap(tp: object) -> object:
    """Strip ``Annotated`` and ``X | None`` down to the type that validates a present value."""
    while True:
        if get_origin(tp) is Annotated:
            tp = get_args(tp)[0]
        elif get_origin(tp) in (Union, UnionType) and type(None) in get_args(tp):
            rest = [a for a in get_args(tp) if a is not type(None)]
            tp = rest[0] if len(rest) == 1 else Union[tuple(rest)]  # noqa: UP007
        else:
            return tp


def _union_member(tp: object, tag: object) -> object | None:
    """The member of a discriminated union of models selected by ``tag``, if ``tp`` is one."""
    if get_origin(tp) not in (Union, UnionType):
        return None
    for member in get_args(tp):
        field = getattr(member, "model_fields", {}).get(_DISCRIMINATOR)
        if field is not None and tag in get_args(field.annotation):
            return member
    return None


def _child_type(tp: object, part: object) -> object:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        field = tp.model_fields.get(part) if isinstance(part, str) else None
        return field.annotation if field is not None else None
    if get_origin(tp) is dict:
        return get_args(tp)[1]
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0]
        return args[part] if isinstance(part, int) and part < len(args) else None
    return None


def _original_key(data: dict[object, object], part: int | str) -> object:
    """The data key pydantic stringified into ``part`` (a ``null`` or date key), else ``part``."""
    if part in data:
        return part
    for key in data:
        if not isinstance(key, str) and part in (str(key), repr(key)):
            return key
    return part


def _locate(data: object, loc: tuple[int | str, ...]) -> _Where:
    """Walk ``loc`` through the data and the schema together.

    pydantic's ``loc`` mixes data keys with its own labels (a union's tag, ``[key]``); only
    the parts present in the data become the key path. A final part that is absent is a
    missing key (or list item).
    """
    path: list[object] = []
    tp: object = MissionSpec
    parent_type: object = None
    parent_value: object = _MISSING
    key_error = False
    for i, label in enumerate(loc):
        tp = _unwrap(tp)
        member = _union_member(tp, label)
        if member is not None:
            tp = member
            continue
        if label == "[key]":
            key_error = True
            continue
        part = _original_key(data, label) if isinstance(data, dict) else label
        present = (isinstance(data, dict) and part in data) or (
            isinstance(data, tuple) and isinstance(part, int) and 0 <= part < len(data)
        )
        if not present and i < len(loc) - 1:
            continue
        parent_type, parent_value = tp, data
        path.append(Index(part) if isinstance(data, tuple) else part)
        data = data[part] if present else _MISSING  # type: ignore[index]
        tp = _child_type(tp, part)
    return _Where(tuple(path), data, _unwrap(parent_type), parent_value, key_error)


def _expected_keys(model: object) -> list[str]:
    if isinstance(model, type) and issubclass(model, BaseModel):
        return list(model.model_fields)
    return []


def _unknown_key(key: object, model: object) -> str:
    expected = _expected_keys(model)
    hint = ""
    if isinstance(key, str):
        close = difflib.get_close_matches(key, expected, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
    return f"unknown key {show(key)} ({hint}expected one of: {', '.join(expected)})"


def _message(err: ErrorDetails, where: _Where) -> tuple[KeyPath, str]:  # noqa: PLR0911
    """A plain-language message for one pydantic error, and the key path it belongs to."""
    kind, ctx = err["type"], err.get("ctx") or {}
    value = err["input"] if where.value is _MISSING else where.value
    path, key = where.path, where.path[-1] if where.path else None
    if kind in ("extra_forbidden", "invalid_key"):
        return path, _unknown_key(key, where.parent_type)
    if where.key_error:
        noun = _NOUNS.get(kind)
        detail = f"expected {noun} as key" if noun else err["msg"]
        return path, f"invalid key {show(key)}: {detail}"
    if kind == "missing" and isinstance(where.parent_value, tuple):
        want = len(get_args(where.parent_type)) or "more"
        return path[:-1], f"expected {want} items, got {len(where.parent_value)}"
    if kind == "missing":
        return path, f"missing required key '{key}'"
    if kind == "union_tag_not_found":
        return (*path, _DISCRIMINATOR), (
            f"missing required key '{_DISCRIMINATOR}' (one of: {', '.join(DELAY_MODELS)})"
        )
    if kind == "union_tag_invalid":
        return (*path, _DISCRIMINATOR), (
            f"unknown {_DISCRIMINATOR} {show(ctx.get('tag'))} (expected one of: "
            f"{', '.join(DELAY_MODELS)})"
        )
    if kind in _NOUNS:
        return path, f"expected {_NOUNS[kind]}, got {show(value)}"
    if kind == "literal_error":
        return path, f"expected {ctx.get('expected')}, got {show(value)}"
    if kind in _COMPARISONS:
        name, symbol = _COMPARISONS[kind]
        limit = ctx.get(name)
        limit_text = f"{limit:g}" if isinstance(limit, int | float) else show(limit)
        return path, f"must be {symbol} {limit_text}, got {show(value)}"
    if kind == "too_long" and ctx.get("field_type") == "Tuple":
        return path, f"expected {ctx.get('max_length')} items, got {ctx.get('actual_length')}"
    if kind in ("too_short", "too_long"):
        bound = "at least" if kind == "too_short" else "at most"
        limit = ctx.get("min_length", ctx.get("max_length"))
        return path, f"must have {bound} {limit} item(s), got {ctx.get('actual_length')}"
    if kind == "string_too_short":
        return path, "must not be empty"
    if kind == "finite_number":
        return path, f"must be a finite number, got {show(value)}"
    return path, err["msg"].removeprefix("Value error, ")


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
        issues: dict[str, None] = {}
        for err in exc.errors():
            path, message = _message(err, _locate(doc.data, err["loc"]))
            issues[doc.issue(path, message)] = None
        raise MissionError(doc.by_line(issues)) from None
