"""PX4's flight modes as MAVLink ``custom_mode`` values (``sub_mode << 24 | main_mode << 16``).

Used both by the simulated vehicles (to report and accept modes) and by clients (to
decode a HEARTBEAT and to build DO_SET_MODE). The table is PX4's ``px4_custom_mode.h``
as MAVSDK decodes it (see ``MAVSDK_REQUIREMENTS.md`` §4).
"""

from __future__ import annotations

import math
from enum import Enum

__all__ = ["Px4Mode", "custom_mode", "decode_custom_mode", "mode_from_main_sub"]


class Px4Mode(Enum):
    """A PX4 flight mode; the value is its ``(main_mode, sub_mode)``."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    READY = (4, 1)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)
    MISSION = (4, 4)
    RETURN_TO_LAUNCH = (4, 5)
    LAND = (4, 6)
    FOLLOW_ME = (4, 8)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return custom_mode(self)


_BY_MAIN_SUB = {m.value: m for m in Px4Mode}


def custom_mode(mode: Px4Mode) -> int:
    """The HEARTBEAT ``custom_mode`` for ``mode``."""
    main, sub = mode.value
    return (sub << 24) | (main << 16)


def mode_from_main_sub(main: float, sub: float) -> Px4Mode | None:
    """The mode for DO_SET_MODE's param2 (main) and param3 (sub); None if unknown.

    NaN-safe: a NaN or non-integral parameter gives None rather than a wrong mode.
    Main modes other than AUTO (4) have no sub mode, so any sub value is ignored for them.
    """
    if not (math.isfinite(main) and float(main).is_integer()):
        return None
    m = int(main)
    if m != 4:
        return _BY_MAIN_SUB.get((m, 0))
    if not (math.isfinite(sub) and float(sub).is_integer()):
        return None
    return _BY_MAIN_SUB.get((m, int(sub)))


def decode_custom_mode(value: int) -> Px4Mode | None:
    """The mode encoded in a HEARTBEAT ``custom_mode``; None if PX4 has no such mode."""
    return mode_from_main_sub((value >> 16) & 0xFF, (value >> 24) & 0xFF)
