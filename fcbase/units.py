"""Physical quantities in mission files: a bare number is SI, a string names its unit.

``"5 g"``, ``"90 deg/s"``, ``"97 kn"`` are converted here, once, so that everything
after the loader sees SI only (m, s, rad). Each key expects one dimension; a unit of
another dimension (``speed: 5 g``) is an error rather than a silent reinterpretation.
"""

from __future__ import annotations

import math
import re
from enum import StrEnum

G0 = 9.81
"""Standard gravity used to convert limits written in g (docs/paper.md: g = 9.81 m/s²)."""


class Dimension(StrEnum):
    """What a quantity measures; the value names the SI unit a bare number is read in."""

    LENGTH = "m"
    SPEED = "m/s"
    ACCELERATION = "m/s^2"
    ANGLE = "rad"
    ANGULAR_RATE = "rad/s"
    TIME = "s"


_NOUN = {
    Dimension.LENGTH: "a length",
    Dimension.SPEED: "a speed",
    Dimension.ACCELERATION: "an acceleration",
    Dimension.ANGLE: "an angle",
    Dimension.ANGULAR_RATE: "an angular rate",
    Dimension.TIME: "a time",
}

UNITS: dict[str, tuple[Dimension, float]] = {
    "m": (Dimension.LENGTH, 1.0),
    "ft": (Dimension.LENGTH, 0.3048),
    "km": (Dimension.LENGTH, 1000.0),
    "m/s": (Dimension.SPEED, 1.0),
    "km/h": (Dimension.SPEED, 1.0 / 3.6),
    "kn": (Dimension.SPEED, 1852.0 / 3600.0),
    "m/s^2": (Dimension.ACCELERATION, 1.0),
    "m/s2": (Dimension.ACCELERATION, 1.0),
    "g": (Dimension.ACCELERATION, G0),
    "rad": (Dimension.ANGLE, 1.0),
    "deg": (Dimension.ANGLE, math.pi / 180.0),
    "rad/s": (Dimension.ANGULAR_RATE, 1.0),
    "deg/s": (Dimension.ANGULAR_RATE, math.pi / 180.0),
    "s": (Dimension.TIME, 1.0),
    "ms": (Dimension.TIME, 1e-3),
}
"""Unit symbol -> (dimension, factor to SI)."""

_INFINITIES = {"inf": math.inf, "+inf": math.inf, "-inf": -math.inf}
_QUANTITY = re.compile(r"([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?)\s*([A-Za-z]\S*)")


class QuantityError(ValueError):
    """A value could not be read as a quantity; the message says what was expected."""


def units_for(dimension: Dimension) -> list[str]:
    """The unit symbols accepted for ``dimension``, in table order."""
    return [unit for unit, (dim, _) in UNITS.items() if dim is dimension]


def _expected(dimension: Dimension) -> str:
    return (
        f"expected {_NOUN[dimension]}: a number in {dimension.value} "
        f"or '<number> <unit>' with unit one of {', '.join(units_for(dimension))}"
    )


def parse_quantity(value: object, dimension: Dimension, *, allow_inf: bool = False) -> float:
    """Convert a mission value to SI.

    ``value`` is an int or float (already SI), a string ``"<number> <unit>"``, or, when
    ``allow_inf`` is set (limits, where it means "no limit"), ``inf``/``-inf`` as a string or
    a YAML ``.inf``. NaN is never accepted. Raises :class:`QuantityError`.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise QuantityError(f"{_expected(dimension)} (got {value!r})")
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in _INFINITIES:
            number = _INFINITIES[text.lower()]
        else:
            match = _QUANTITY.fullmatch(text)
            if match is None:
                raise QuantityError(f"{_expected(dimension)} (got {value!r})")
            number_text, unit = match.groups()
            if unit not in UNITS:
                raise QuantityError(
                    f"unknown unit {unit!r} in {value!r}; for {_NOUN[dimension]} "
                    f"use one of {', '.join(units_for(dimension))}"
                )
            unit_dim, factor = UNITS[unit]
            if unit_dim is not dimension:
                raise QuantityError(
                    f"{value!r} is {_NOUN[unit_dim]}, but this key expects {_NOUN[dimension]} "
                    f"(units: {', '.join(units_for(dimension))})"
                )
            number = float(number_text) * factor
    else:
        try:
            number = float(value)
        except OverflowError:
            raise QuantityError(f"number too large (got {value!r})") from None
    if math.isnan(number):
        raise QuantityError(f"{_expected(dimension)} (got NaN)")
    if math.isinf(number) and not allow_inf:
        raise QuantityError(f"must be finite here (got {value!r})")
    return number
