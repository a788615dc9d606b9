"""ArduPilot's flight modes as MAVLink ``custom_mode`` values, Copter and Plane.

ArduPilot puts its mode number itself in HEARTBEAT ``custom_mode`` (no main/sub packing
as in PX4) and takes it back as DO_SET_MODE param2 (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
or SET_MODE ``custom_mode``. The numbers differ between vehicle kinds: GUIDED is 4 on
Copter and 15 on Plane. Tables from the ArduPilot documentation ("Flight modes" of Copter
and Plane, the ``FLTMODE1`` / ``FLTMODE_CH`` parameter pages; docs/sitl.md cites them).

Used by the simulated ArduPilot vehicles (to report and accept modes) and by the service
(to decode a HEARTBEAT and to build DO_SET_MODE).
"""

from __future__ import annotations

import math
from enum import IntEnum

__all__ = [
    "CopterMode",
    "PlaneMode",
    "ardupilot_mode",
    "mode_table",
]


class CopterMode(IntEnum):
    """ArduCopter mode numbers (``Mode::Number``)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21


class PlaneMode(IntEnum):
    """ArduPlane mode numbers (``Mode::Number``)."""

    MANUAL = 0
    CIRCLE = 1
    STABILIZE = 2
    TRAINING = 3
    ACRO = 4
    FLY_BY_WIRE_A = 5
    FLY_BY_WIRE_B = 6
    CRUISE = 7
    AUTOTUNE = 8
    AUTO = 10
    RTL = 11
    LOITER = 12
    TAKEOFF = 13
    AVOID_ADSB = 14
    GUIDED = 15


def mode_table(can_hover: bool) -> type[CopterMode] | type[PlaneMode]:
    """The mode numbers of a multicopter (Copter) or a fixed-wing (Plane)."""
    return CopterMode if can_hover else PlaneMode


def ardupilot_mode(value: float, can_hover: bool) -> CopterMode | PlaneMode | None:
    """The mode a ``custom_mode`` (or DO_SET_MODE param2) names; None if none such.

    NaN-safe: a NaN, infinite or non-integral value gives None, not a wrong mode.
    """
    if not (math.isfinite(value) and float(value).is_integer()):
        return None
    table = mode_table(can_hover)
    try:
        return table(int(value))
    except ValueError:
        return None
