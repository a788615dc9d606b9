"""The emulator's configuration: YAML or a mapping → validated, frozen :class:`EmulatorConfig`.

Unknown keys are errors; every problem is reported at once in one :class:`ConfigError`
whose lines read ``file:line: key.path: message``. Times are seconds, or a string with a
unit (``"80 ms"``). A per-link override replaces only the keys it gives; the rest of the
link's directions come from ``default``. The faults of a link are the one description of
:mod:`protocol.faultspec` (a mission's delays use it too); the format is described in
``docs/linkemu.md``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from fcbase.errors import ConfigError, FormationError
from fcbase.specerrors import fail, schema_issues
from fcbase.yamlsource import Document, KeyPath, format_path, parse_yaml, show
from protocol import faults as fm
from protocol.faultspec import DirectionSpec, LinkSpec, NonNegative, read_trace_csv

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
    return fail("linkemu", message)


Port = Annotated[int, Field(ge=0, le=65535)]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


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
def _freeze(value: object) -> object:
    """Lists → tuples, recursively: the schema is strict, and YAML gives tuples too."""
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, Mapping):
        return {k: _freeze(v) for k, v in value.items()}
    return value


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
        issues = schema_issues(exc, data, EmulatorConfig, issue)
        lines = doc.by_line(issues) if doc is not None else issues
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
