"""The emulator's configuration: YAML or a mapping → validated, frozen :class:`EmulatorConfig`.

Unknown keys are errors; every problem is reported at once in one :class:`ConfigError`
whose lines read ``file:line: key.path: message``. Times are seconds, or a string with a
unit (``"80 ms"``). A per-link override replaces only the keys it gives; the rest of the
link's directions come from ``default``. The format is described in ``docs/linkemu.md``.
"""

from __future__ import annotations

import csv
import difflib
import io
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    model_validator,
)
from pydantic_core import PydanticCustomError

from fcbase.errors import ConfigError, FormationError
from fcbase.units import Dimension, QuantityError, parse_quantity
from fcbase.yamlsource import Document, Index, KeyPath, format_path, parse_yaml, show
from protocol import faults as fm

__all__ = [
    "DirectionSpec",
    "EmulatorConfig",
    "LinkFaults",
    "LinkSpec",
    "config_from_mapping",
    "load_config",
    "parse_config",
    "read_trace_csv",
]

DIRECTIONS = ("downlink", "uplink")


def _fail(message: str) -> PydanticCustomError:
    return PydanticCustomError("linkemu", "{message}", {"message": message})


def _quantity(dimension: Dimension) -> BeforeValidator:
    def parse(value: object) -> object:
        if value is None:
            return None
        try:
            return parse_quantity(value, dimension)
        except QuantityError as exc:
            raise _fail(str(exc)) from None

    return BeforeValidator(parse)


Seconds = Annotated[float, _quantity(Dimension.TIME), Field(ge=0, allow_inf_nan=False)]
PositiveSeconds = Annotated[float, _quantity(Dimension.TIME), Field(gt=0, allow_inf_nan=False)]
Angle = Annotated[float, _quantity(Dimension.ANGLE), Field(allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0, le=1)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Port = Annotated[int, Field(ge=0, le=65535)]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


# -- delay models ------------------------------------------------------------------------
class ConstantSpec(_Spec):
    model: Literal["constant"]
    value: Seconds


class SinusoidSpec(_Spec):
    """bound/2 · (1 + sin(2π·frequency·t + phase))."""

    model: Literal["sinusoid"]
    bound: Seconds
    frequency: NonNegative
    """Hz."""
    phase: Angle = 0.0


class RandomSpec(_Spec):
    model: Literal["random"]
    bound: Seconds
    knot_spacing: PositiveSeconds = 0.1
    seed: Annotated[int, Field(ge=0)] | None = None


class UniformSpec(_Spec):
    model: Literal["uniform"]
    lo: Seconds = 0.0
    hi: Seconds


class TraceSpec(_Spec):
    """A recorded trace: ``file`` (CSV with columns t_s,delay_s) or inline ``points``."""

    model: Literal["trace"]
    file: str | None = None
    """Relative paths are relative to the configuration file."""
    points: tuple[tuple[Annotated[float, Field(allow_inf_nan=False)], Seconds], ...] | None = None
    loop: bool = False

    @model_validator(mode="before")
    @classmethod
    def _read_file(cls, data: Any, info: ValidationInfo) -> Any:
        if not isinstance(data, dict):
            return data
        has_file, has_points = data.get("file") is not None, data.get("points") is not None
        if has_file == has_points:
            raise _fail("a trace needs either 'file' (a CSV of t_s,delay_s) or 'points'")
        if has_file and isinstance(data["file"], str):
            base = (info.context or {}).get("base_dir") or Path.cwd()
            times, delays = read_trace_csv(Path(base) / data["file"])
            data = {**data, "points": tuple(zip(times, delays, strict=True))}
        return data


def _delay_shorthand(value: object) -> object:
    """A bare time is a constant delay: ``delay: 0.01`` or ``delay: 10 ms``."""
    if isinstance(value, int | float | str) and not isinstance(value, bool):
        return {"model": "constant", "value": value}
    return value


DelaySpec = Annotated[
    ConstantSpec | SinusoidSpec | RandomSpec | UniformSpec | TraceSpec,
    Field(discriminator="model"),
    BeforeValidator(_delay_shorthand),
]


# -- the other faults --------------------------------------------------------------------
class UniformJitterSpec(_Spec):
    model: Literal["uniform"]
    bound: Seconds


class NormalJitterSpec(_Spec):
    model: Literal["normal"]
    std: Seconds
    mean: Seconds = 0.0


def _jitter_shorthand(value: object) -> object:
    """``jitter: 0.002`` is U[0, 2 ms]; a mapping without ``model`` is uniform."""
    if isinstance(value, int | float | str) and not isinstance(value, bool):
        return {"model": "uniform", "bound": value}
    if isinstance(value, dict) and "model" not in value:
        return {"model": "uniform", **value}
    return value


JitterSpec = Annotated[
    UniformJitterSpec | NormalJitterSpec,
    Field(discriminator="model"),
    BeforeValidator(_jitter_shorthand),
]


class BurstSpec(_Spec):
    """Gilbert–Elliott burst loss (one transition per packet)."""

    p_good_to_bad: Probability
    p_bad_to_good: Annotated[float, Field(gt=0, le=1)]
    loss_bad: Probability = 1.0


class DirectionSpec(_Spec):
    """The faults of one direction; the defaults make a transparent link."""

    delay: DelaySpec = ConstantSpec(model="constant", value=0.0)
    jitter: JitterSpec | None = None
    loss: Probability = 0.0
    burst: BurstSpec | None = None
    duplicate: Probability = 0.0
    reorder: Probability = 0.0
    reorder_extra: Seconds = 0.0
    fifo: bool = False
    outages: tuple[tuple[Seconds, Seconds], ...] = ()
    """``[start, end)`` windows, sim seconds since the emulator's epoch."""
    scale: NonNegative = 1.0

    def faults(self, delay_scale: float = 1.0) -> fm.DirectionFaults:
        """The pure model's configuration (raises :class:`ConfigError` if inconsistent)."""
        return fm.DirectionFaults(
            delay=_delay_model(self.delay),
            jitter=_jitter_model(self.jitter),
            loss=self.loss,
            burst=(
                fm.GilbertElliott(
                    self.burst.p_good_to_bad, self.burst.p_bad_to_good, self.burst.loss_bad
                )
                if self.burst is not None
                else None
            ),
            duplicate=self.duplicate,
            reorder=self.reorder,
            reorder_extra=self.reorder_extra,
            fifo=self.fifo,
            outages=self.outages,
            scale=self.scale * delay_scale,
        )


def _delay_model(spec: object) -> fm.DelayModel:
    if isinstance(spec, ConstantSpec):
        return fm.constant(spec.value)
    if isinstance(spec, SinusoidSpec):
        return fm.sinusoid(spec.bound, spec.frequency, spec.phase)
    if isinstance(spec, RandomSpec):
        return fm.random(spec.bound, spec.knot_spacing, spec.seed)
    if isinstance(spec, UniformSpec):
        return fm.uniform(spec.lo, spec.hi)
    assert isinstance(spec, TraceSpec) and spec.points is not None
    return fm.trace([p[0] for p in spec.points], [p[1] for p in spec.points], spec.loop)


def _jitter_model(spec: object) -> fm.Jitter | None:
    if isinstance(spec, UniformJitterSpec):
        return fm.Jitter("uniform", bound=spec.bound)
    if isinstance(spec, NormalJitterSpec):
        return fm.Jitter("normal", std=spec.std, mean=spec.mean)
    return None


class LinkSpec(_Spec):
    """Both directions of a link. As an override, only the keys given replace the default."""

    downlink: DirectionSpec = DirectionSpec()
    """Vehicle → ground station."""
    uplink: DirectionSpec = DirectionSpec()
    """Ground station → vehicle."""


class EmulatorConfig(_Spec):
    """The whole emulator: addressing, clock, seed and the faults of every link.

    Vehicle k (1..links) sends to ``vehicle_host:vehicle_port + k − 1`` (``vehicle_port: 0``
    binds a free port per link, for tests); the emulator forwards to
    ``gcs_host:gcs_port + k − 1``.
    """

    links: Annotated[int, Field(ge=1, le=1000)] = 1
    vehicle_host: str = "127.0.0.1"
    vehicle_port: Port = 14540
    gcs_host: str = "127.0.0.1"
    gcs_port: Annotated[int, Field(ge=1, le=65535)] = 14640
    speed: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    """Sim seconds per wall second; delays and outage windows are in sim seconds."""
    seed: Annotated[int, Field(ge=0)] = 0
    delay_scale: NonNegative = 1.0
    """Multiplies every delay of every link (on top of each direction's ``scale``)."""
    queue_limit: Annotated[int, Field(ge=1)] = 4096
    """Most packets held per socket receive queue and per direction in flight."""
    default: LinkSpec = LinkSpec()
    overrides: dict[int, LinkSpec] = {}

    @model_validator(mode="after")
    def _ranges(self) -> EmulatorConfig:
        last = self.links - 1
        if self.vehicle_port and self.vehicle_port + last > 65535:
            raise _fail(f"vehicle_port + links - 1 = {self.vehicle_port + last} is above 65535")
        if self.gcs_port + last > 65535:
            raise _fail(f"gcs_port + links - 1 = {self.gcs_port + last} is above 65535")
        bad = sorted(k for k in self.overrides if not 1 <= k <= self.links)
        if bad:
            raise _fail(f"overrides name links {bad}, but links are numbered 1..{self.links}")
        return self

    def direction(self, link: int, direction: str) -> DirectionSpec:
        """The merged spec of one direction (``"downlink"``/``"uplink"``) of link ``link``."""
        base: DirectionSpec = getattr(self.default, direction)
        ov = self.overrides.get(link)
        if ov is None or direction not in ov.model_fields_set:
            return base
        part: DirectionSpec = getattr(ov, direction)
        return base.model_copy(update={k: getattr(part, k) for k in part.model_fields_set})

    def link_faults(self, link: int) -> LinkFaults:
        """The pure fault configuration of link ``link`` (1..links)."""
        if not 1 <= link <= self.links:
            raise ConfigError(f"link {link} does not exist (links are 1..{self.links})")
        down, up = (self.direction(link, d).faults(self.delay_scale) for d in DIRECTIONS)
        return LinkFaults(link, down, up)


@dataclass(frozen=True, slots=True)
class LinkFaults:
    """Compiled faults of one link: ``downlink`` is vehicle → GCS, ``uplink`` the reverse."""

    link: int
    downlink: fm.DirectionFaults
    uplink: fm.DirectionFaults


# -- loading -----------------------------------------------------------------------------
def read_trace_csv(path: str | os.PathLike[str]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Read a delay trace: a CSV with a header naming columns ``t_s`` and ``delay_s``.

    Blank lines and lines starting with ``#`` are skipped; other columns are ignored.
    Raises ValueError naming the file and line.
    """
    name = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ValueError(f"{name}: cannot read trace: {exc.strerror or exc}") from None
    rows = [
        (n, row)
        for n, row in enumerate(csv.reader(io.StringIO(text)), start=1)
        if row and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise ValueError(f"{name}: empty trace (expected a header t_s,delay_s)")
    header = [h.strip() for h in rows[0][1]]
    try:
        ti, di = header.index("t_s"), header.index("delay_s")
    except ValueError:
        raise ValueError(
            f"{name}:{rows[0][0]}: expected a header with columns t_s,delay_s, got {header}"
        ) from None
    times: list[float] = []
    delays: list[float] = []
    for n, row in rows[1:]:
        try:
            times.append(float(row[ti]))
            delays.append(float(row[di]))
        except (IndexError, ValueError):
            raise ValueError(f"{name}:{n}: expected numbers t_s,delay_s, got {row}") from None
    if not times:
        raise ValueError(f"{name}: the trace has a header but no points")
    try:
        fm.trace(times, delays)
    except ConfigError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return tuple(times), tuple(delays)


def _freeze(value: object) -> object:
    """Lists → tuples, recursively: the schema is strict, and YAML gives tuples too."""
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, Mapping):
        return {k: _freeze(v) for k, v in value.items()}
    return value


_DELAY_MODELS: dict[object, type[BaseModel]] = {
    "constant": ConstantSpec,
    "sinusoid": SinusoidSpec,
    "random": RandomSpec,
    "uniform": UniformSpec,
    "trace": TraceSpec,
}
_BY_KEY: dict[object, type[BaseModel]] = {
    "default": LinkSpec,
    "downlink": DirectionSpec,
    "uplink": DirectionSpec,
    "burst": BurstSpec,
}


def _model_at(path: KeyPath, node: object) -> type[BaseModel] | None:
    """The schema model a mapping at ``path`` is validated against (for error hints)."""
    if not path:
        return EmulatorConfig
    last = path[-1]
    tag = node.get("model") if isinstance(node, dict) else None
    if len(path) == 2 and path[0] == "overrides":
        return LinkSpec
    if last == "delay":
        return _DELAY_MODELS.get(tag)
    if last == "jitter":
        return NormalJitterSpec if tag == "normal" else UniformJitterSpec
    return _BY_KEY.get(last)


def _locate(data: object, loc: tuple[int | str, ...]) -> tuple[KeyPath, object, object]:
    """pydantic's ``loc`` → (key path in the data, the value there, its parent).

    ``loc`` mixes data keys with pydantic's own labels (a union's tag, ``[key]``,
    ``function-before[...]``); only parts present in the data are kept, except a final
    missing key.
    """
    path: list[object] = []
    node, parent = data, None
    for i, label in enumerate(loc):
        if isinstance(node, dict):
            key = label
            if label not in node:
                key = next((k for k in node if str(k) == str(label)), label)
            if key in node:
                path.append(key)
                node, parent = node[key], node
                continue
            if i == len(loc) - 1 and isinstance(label, str) and not label.startswith("["):
                path.append(label)
                node, parent = None, node
        elif isinstance(node, tuple) and isinstance(label, int) and 0 <= label < len(node):
            path.append(Index(label))
            node, parent = node[label], node
    return tuple(path), node, parent


def _message(err: Any, data: object) -> tuple[KeyPath, str]:
    path, value, parent = _locate(data, err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        model = _model_at(path[:-1], parent)
        expected = [k for k in model.model_fields if k != "model"] if model else []
        key = str(path[-1]) if path else ""
        close = difflib.get_close_matches(key, expected, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        listing = f" ({hint}expected one of: {', '.join(expected)})" if expected else ""
        return path, f"unknown key {show(path[-1] if path else key)}{listing}"
    if kind == "missing":
        return path, f"missing required key {show(path[-1]) if path else ''}"
    if "[key]" in err["loc"]:
        return path, f"expected a link number as key, got {show(path[-1] if path else None)}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        models = _DELAY_MODELS if path and path[-1] == "delay" else ("uniform", "normal")
        expected = ", ".join(str(m) for m in models)
        if kind == "union_tag_not_found":
            return path, f"missing key 'model' (one of: {expected})"
        tag = (err.get("ctx") or {}).get("tag")
        return path, f"unknown model {show(tag)} (expected one of: {expected})"
    msg = err["msg"].removeprefix("Value error, ")
    if kind != "linkemu" and value is not None:
        msg = f"{msg[:1].lower()}{msg[1:]}, got {show(value)}"
    return path, msg


def _validate(
    data: object, *, source: str, doc: Document | None, base_dir: str | os.PathLike[str] | None
) -> EmulatorConfig:
    """Validate ``data``, then compile every link so inconsistent faults are reported too."""

    def issue(path: KeyPath, message: str) -> str:
        if doc is not None:
            return doc.issue(path, message)
        return f"{source}: {format_path(path)}: {message}"

    data = _freeze({} if data is None else data)
    if not isinstance(data, dict):
        raise ConfigError(issue((), f"expected a mapping of settings, got {show(data)}"))
    context = {"base_dir": base_dir}
    try:
        config = EmulatorConfig.model_validate(data, context=context)
    except ValidationError as exc:
        issues = dict.fromkeys(issue(*_message(err, data)) for err in exc.errors())
        lines = doc.by_line(issues) if doc is not None else list(issues)
        raise ConfigError("\n".join(lines)) from None
    problems: list[str] = []
    for k in range(1, config.links + 1):
        for d in DIRECTIONS:
            try:
                config.direction(k, d).faults(config.delay_scale)
            except ConfigError as exc:
                where: KeyPath = ("overrides", k, d) if k in config.overrides else ("default", d)
                problems.append(issue(where, f"link {k} {d}: {exc}"))
    if problems:
        raise ConfigError("\n".join(dict.fromkeys(problems)))
    return config


def config_from_mapping(
    data: Mapping[str, object] | None,
    *,
    source: str = "<config>",
    base_dir: str | os.PathLike[str] | None = None,
) -> EmulatorConfig:
    """Validate a configuration given as a mapping (the library entry point)."""
    return _validate(data, source=source, doc=None, base_dir=base_dir)


def parse_document(text: str, source: str = "<string>") -> Document:
    """YAML text → a :class:`Document` (data plus line numbers); raises ConfigError."""
    try:
        return parse_yaml(text, source)
    except FormationError as exc:
        raise ConfigError(str(exc)) from None


def validate_document(
    doc: Document, data: object = None, *, base_dir: str | os.PathLike[str] | None = None
) -> EmulatorConfig:
    """Validate ``data`` (default: the document's own), reporting lines from ``doc``."""
    return _validate(
        doc.data if data is None else data, source=doc.source, doc=doc, base_dir=base_dir
    )


def parse_config(
    text: str, source: str = "<string>", *, base_dir: str | os.PathLike[str] | None = None
) -> EmulatorConfig:
    """Parse and validate YAML ``text``; ``source`` names it in messages."""
    return validate_document(parse_document(text, source), base_dir=base_dir)


def read_document(path: str | os.PathLike[str]) -> Document:
    """Read a YAML configuration file into a :class:`Document`; raises ConfigError."""
    source = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise ConfigError(f"{source}: cannot read: {reason}") from None
    return parse_document(text, source)


def load_config(path: str | os.PathLike[str]) -> EmulatorConfig:
    """Load a YAML configuration file; trace files are relative to its directory."""
    return validate_document(read_document(path), base_dir=Path(path).parent)
