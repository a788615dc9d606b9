"""Flight modes of a simulated vehicle and how they appear as PX4 modes on the wire.

``Mode`` is what the autopilot is asked to do (reported in HEARTBEAT.custom_mode);
``Guidance`` is how the fleet step computes the autopilot references this step. One
mode may use several guidance laws over time (MISSION: take off, go to, land).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from protocol.enums import MavModeFlag
from protocol.px4 import Px4Mode

__all__ = ["BASE_MODE_FLAGS", "CUSTOM_MODE", "PX4_MODE", "Guidance", "Mode", "SpKind", "mode_of"]


class Mode(IntEnum):
    POSCTL = 0
    """Fixed-wing: straight flight at the current velocity vector (the mission spawn mode,
    docs/paper.md S7's initial function); multicopter: hold position."""
    HOLD = 1
    TAKEOFF = 2
    LAND = 3
    MISSION = 4
    OFFBOARD = 5
    RTL = 6


PX4_MODE: dict[Mode, Px4Mode] = {
    Mode.POSCTL: Px4Mode.POSCTL,
    Mode.HOLD: Px4Mode.HOLD,
    Mode.TAKEOFF: Px4Mode.TAKEOFF,
    Mode.LAND: Px4Mode.LAND,
    Mode.MISSION: Px4Mode.MISSION,
    Mode.OFFBOARD: Px4Mode.OFFBOARD,
    Mode.RTL: Px4Mode.RETURN_TO_LAUNCH,
}
_FROM_PX4 = {v: k for k, v in PX4_MODE.items()}

CUSTOM_MODE = np.array([PX4_MODE[m].custom_mode for m in Mode], dtype=np.uint32)
"""HEARTBEAT custom_mode by Mode value (vectorised lookup)."""

_AUTO = MavModeFlag.AUTO_ENABLED | MavModeFlag.GUIDED_ENABLED | MavModeFlag.STABILIZE_ENABLED
_MANUAL = MavModeFlag.MANUAL_INPUT_ENABLED | MavModeFlag.STABILIZE_ENABLED
BASE_MODE_FLAGS = np.array(
    [MavModeFlag.CUSTOM_MODE_ENABLED | (_MANUAL if m == Mode.POSCTL else _AUTO) for m in Mode],
    dtype=np.uint8,
)
"""HEARTBEAT base_mode (without SAFETY_ARMED) by Mode value, as PX4 sets it."""


def mode_of(px4: Px4Mode) -> Mode | None:
    """The simulator mode for a PX4 mode, or None if the simulator does not fly it."""
    return _FROM_PX4.get(px4)


class Guidance(IntEnum):
    GROUND = 0
    HOLD = 1
    CRUISE = 2
    TAKEOFF = 3
    LAND = 4
    GOTO = 5
    OFFBOARD = 6


class SpKind(IntEnum):
    """Offboard setpoint kind stored per vehicle (see :mod:`protocol.setpoint`)."""

    NONE = 0
    VELOCITY = 1
    POSITION = 2
    POSITION_VELOCITY = 3
    VELOCITY_ALTITUDE = 4
