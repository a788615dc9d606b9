"""The one description of delays and link faults, as written in YAML (pydantic, strict).

A mission's ``delays`` (the τ_m(t) of docs/paper.md S7), the service's emulated links and
the link emulator's configuration (docs/linkemu.md) are all written with these models:

* a **delay process**: ``constant``, ``sinusoid``, ``random`` (smooth, bounded, seeded),
  and, on an emulated link only, ``uniform`` (i.i.d. per packet) and ``trace`` (recorded);
  a bare time (``10 ms``) is a constant delay;
* the **faults of one direction** of a link (:class:`DirectionSpec`): delay, jitter, loss,
  Gilbert–Elliott burst loss, duplication, reordering, FIFO, outage windows, a delay scale;
* a **link** (:class:`LinkSpec`): a downlink (vehicle → ground station) and an uplink.

A mission accepts the time-varying processes of Assumption 1 (:data:`TimeVaryingDelay`);
an emulated link every process (:data:`DelaySpec`). Every model forbids unknown keys, is
frozen and strict; times are seconds or a string with a unit. The models compile to the
pure fault models of :mod:`protocol.faults` (:meth:`DirectionSpec.faults`,
:func:`delay_model`); a random process with a ``seed`` gives the same τ(t) in a mission's
delay bank and on an emulated link (:mod:`fcbase.delays`). The field table is in
``docs/delays.md``; errors are reported by :func:`fcbase.specerrors.schema_issues`.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, model_validator

from fcbase.errors import ConfigError
from fcbase.specerrors import fail, quantity
from fcbase.units import Dimension
from protocol import faults as fm

__all__ = [
    "DELAY_MODELS",
    "TIME_VARYING_MODELS",
    "BurstSpec",
    "ConstantSpec",
    "DelaySpec",
    "DirectionSpec",
    "JitterSpec",
    "LinkSpec",
    "NonNegative",
    "NormalJitterSpec",
    "RandomSpec",
    "SinusoidSpec",
    "TimeVaryingDelay",
    "TraceSpec",
    "UniformJitterSpec",
    "UniformSpec",
    "delay_model",
    "read_trace_csv",
]

Seconds = Annotated[float, quantity(Dimension.TIME), Field(ge=0, allow_inf_nan=False)]
PositiveSeconds = Annotated[float, quantity(Dimension.TIME), Field(gt=0, allow_inf_nan=False)]
Angle = Annotated[float, quantity(Dimension.ANGLE), Field(allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0, le=1)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


def _fail(message: str) -> Any:
    return fail("faults", message)


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


# -- delay processes ---------------------------------------------------------------------
class ConstantSpec(_Spec):
    """τ = value."""

    model: Literal["constant"]
    value: Seconds


class SinusoidSpec(_Spec):
    """τ = bound/2 · (1 + sin(2π·frequency·t + phase)), in [0, bound]."""

    model: Literal["sinusoid"]
    bound: Seconds
    frequency: NonNegative
    """Hz."""
    phase: Angle = 0.0


class RandomSpec(_Spec):
    """Piecewise linear between knots ``knot_spacing`` apart, each drawn from U[0, bound]."""

    model: Literal["random"]
    bound: Seconds
    knot_spacing: PositiveSeconds = 0.1
    seed: Annotated[int, Field(ge=0)] | None = None
    """The knots' seed. None: derived from the mission's seed (one stream per delay class)
    or, on an emulated link, from the emulator's seed, the link and the direction."""


class UniformSpec(_Spec):
    """τ ~ U[lo, hi] per packet (emulated links only: there is no τ(t) to evaluate)."""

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


TimeVaryingDelay = Annotated[ConstantSpec | SinusoidSpec | RandomSpec, Field(discriminator="model")]
"""The processes τ_m(t) a mission's delay model evaluates (Assumption 1)."""
TIME_VARYING_MODELS = ("constant", "sinusoid", "random")

DelaySpec = Annotated[
    ConstantSpec | SinusoidSpec | RandomSpec | UniformSpec | TraceSpec,
    Field(discriminator="model"),
    BeforeValidator(_delay_shorthand),
]
"""Every process an emulated link accepts, and the bare-time shorthand."""
DELAY_MODELS = (*TIME_VARYING_MODELS, "uniform", "trace")


def delay_model(spec: object) -> fm.DelayModel:
    """The pure model of a delay spec (raises :class:`ConfigError` if inconsistent)."""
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


# -- the other faults of one direction ---------------------------------------------------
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
            delay=delay_model(self.delay),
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


# -- traces ------------------------------------------------------------------------------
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
