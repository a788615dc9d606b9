"""How each autopilot takes the formation's references and its mode changes, on the wire.

The formation law's references are physical: a horizontal velocity (v_xc, v_yc) and an
altitude z_c (``gcs.core.model``). Three autopilots take them three ways:

* **PX4** (OFFBOARD): SET_POSITION_TARGET_LOCAL_NED, velocity + altitude
  (``SetpointKind.VELOCITY_ALTITUDE``, type_mask 0xDE3), or velocity with a climb rate.
* **ArduCopter** (GUIDED 4): SET_POSITION_TARGET_LOCAL_NED *velocity* (type_mask 0xDC7:
  vx, vy, vz, yaw ignored). ArduCopter needs all three axes of a position, velocity or
  acceleration ("Copter Commands in Guided Mode"; ``GCS_MAVLINK_Copter::
  handle_message_set_position_target_local_ned`` treats a mask with any position bit
  set as "position ignored"): PX4's 0xDE3 is "no position, no velocity, no acceleration"
  there and makes the vehicle stop. The altitude reference goes as the climb rate
  v_z = (z_c − z)/c that makes the vehicle's altitude reference z_c again
  (``gcs.core.climbrate``).
* **ArduPlane** (GUIDED 15, 4.5+): three COMMAND_INTs, MAV_CMD_GUIDED_CHANGE_SPEED
  (param1 0 = airspeed, param2 m/s, param3 0 = at once), MAV_CMD_GUIDED_CHANGE_HEADING
  (param1 0 = course over ground, param2 degrees in [0, 360), param3 the centripetal
  acceleration limit m/s²) and MAV_CMD_GUIDED_CHANGE_ALTITUDE (frame
  GLOBAL_RELATIVE_ALT, z m above home, param3 0 = at once): the paper's own autopilot
  references (speed, heading, altitude), one to one. ArduPlane reads these only from
  COMMAND_INT (``handle_command_int_guided_slew_commands``), refuses a speed outside
  [AIRSPEED_MIN, AIRSPEED_MAX] and an altitude of exactly 0 or −1 m (DENIED).

Lockstep (simulation only): the step a reference is for travels in
SET_POSITION_TARGET's ``time_boot_ms``; a COMMAND_INT has no time field, so the
GUIDED_CHANGE_* commands carry it in ``x`` (ms, int32), a field ArduPlane does not read
for these commands. Pure functions, no I/O.
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np

from protocol.ardupilot import CopterMode, PlaneMode
from protocol.enums import MavAutopilot, MavCmd, MavFrame, MavModeFlag, MavType
from protocol.px4 import Px4Mode, decode_custom_mode

__all__ = [
    "COPTER_VELOCITY_MASK",
    "PLANE_COMMANDS",
    "Dialect",
    "dialect_of",
    "heading_deg",
    "plane_reference_fields",
]

COPTER_VELOCITY_MASK = 0xDC7
"""SET_POSITION_TARGET type_mask for ArduCopter: vx, vy, vz used; position, acceleration,
yaw and yaw rate ignored ("Use Velocity" in "Copter Commands in Guided Mode")."""

PLANE_COMMANDS = (
    MavCmd.GUIDED_CHANGE_SPEED,
    MavCmd.GUIDED_CHANGE_HEADING,
    MavCmd.GUIDED_CHANGE_ALTITUDE,
)
"""The three ArduPlane GUIDED reference commands, in the order the service sends them."""

SPEED_TYPE_AIRSPEED = 0
HEADING_TYPE_COURSE_OVER_GROUND = 0

_FIXED_WING_TYPES = {int(MavType.FIXED_WING), 19, 20, 21, 22, 23, 24, 25}
"""MAV_TYPE of fixed-wing and VTOL airframes (1, 19..25): ArduPlane reports these."""


class Dialect(Enum):
    """The way an autopilot takes references and mode changes."""

    PX4 = "px4"
    ARDUCOPTER = "arducopter"
    ARDUPLANE = "arduplane"

    @property
    def ardupilot(self) -> bool:
        return self is not Dialect.PX4

    @property
    def guided_custom_mode(self) -> int:
        """HEARTBEAT custom_mode of the mode that follows the service (OFFBOARD, GUIDED)."""
        if self is Dialect.PX4:
            return Px4Mode.OFFBOARD.custom_mode
        return int(CopterMode.GUIDED if self is Dialect.ARDUCOPTER else PlaneMode.GUIDED)

    @property
    def hold_custom_mode(self) -> int:
        """custom_mode of the mode a stop leaves the vehicle in (PX4 HOLD, ArduPilot LOITER)."""
        if self is Dialect.PX4:
            return Px4Mode.HOLD.custom_mode
        return int(CopterMode.LOITER if self is Dialect.ARDUCOPTER else PlaneMode.LOITER)

    def set_mode_params(self, custom_mode: int, armed: bool) -> tuple[float, ...]:
        """DO_SET_MODE param1..3 for ``custom_mode`` (PX4: main and sub mode in param2 and
        param3; ArduPilot: the mode number in param2)."""
        base = float(
            int(MavModeFlag.CUSTOM_MODE_ENABLED) | (int(MavModeFlag.SAFETY_ARMED) if armed else 0)
        )
        if self is Dialect.PX4:
            return (base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF))
        return (base, float(custom_mode))

    def is_guided(self, custom_mode: int | None) -> bool:
        """True if a HEARTBEAT ``custom_mode`` says the vehicle follows the service."""
        if custom_mode is None:
            return False
        if self is Dialect.PX4:
            return decode_custom_mode(custom_mode) is Px4Mode.OFFBOARD
        return int(custom_mode) == self.guided_custom_mode


def dialect_of(autopilot: int | None, mav_type: int | None) -> Dialect | None:
    """The dialect of a vehicle whose HEARTBEAT says ``autopilot`` and ``type``; None for
    an autopilot neither PX4 nor ArduPilot (or no heartbeat yet)."""
    if autopilot == MavAutopilot.PX4:
        return Dialect.PX4
    if autopilot == MavAutopilot.ARDUPILOTMEGA:
        return Dialect.ARDUPLANE if mav_type in _FIXED_WING_TYPES else Dialect.ARDUCOPTER
    return None


def heading_deg(v_east: np.ndarray, v_north: np.ndarray) -> np.ndarray:
    """Course over ground (degrees clockwise from north) of ENU velocities, in [0, 360)
    also after the float32 rounding of the wire (359.99999 would round to 360: refused)."""
    h = np.degrees(np.arctan2(v_east, v_north)) % 360.0
    return np.where(np.asarray(h, dtype=np.float32) >= np.float32(360.0), 0.0, h)


def float32_band(lo: float, hi: float) -> tuple[float, float]:
    """[lo, hi] shrunk to the float32 values inside it: a value clipped into it stays
    inside after the wire's float32 rounding."""
    lo32, hi32 = np.float32(lo), np.float32(hi)
    if float(lo32) < lo:
        lo32 = np.nextafter(lo32, np.float32(np.inf))
    if float(hi32) > hi:
        hi32 = np.nextafter(hi32, np.float32(-np.inf))
    return float(lo32), float(hi32)


def plane_reference_fields(
    refs: np.ndarray,
    home_up: np.ndarray,
    stamp_ms: int,
    accel_limit: np.ndarray,
    speed_band: tuple[float, float],
) -> dict[MavCmd, dict[str, object]]:
    """COMMAND_INT fields of the three GUIDED_CHANGE_* commands for references (m, 3) ENU
    (v_xc east, v_yc north m/s, z_c m in the common frame), home heights ``home_up`` (m,)
    and centripetal acceleration limits ``accel_limit`` (m,) m/s²; ``stamp_ms`` is the
    lockstep step stamp (goes in ``x``). The speed is sent inside ``speed_band`` (the
    mission's [v_min, v_max]): ArduPlane refuses one outside its airspeed band and keeps
    flying the old one, where PX4 (and the simulated vehicles' SIM_CLAMP_SP) clamp."""
    speed = np.clip(np.hypot(refs[:, 0], refs[:, 1]), *float32_band(*speed_band))
    common = {"x": int(stamp_ms) & 0x7FFFFFFF, "frame": int(MavFrame.GLOBAL_RELATIVE_ALT)}
    return {
        MavCmd.GUIDED_CHANGE_SPEED: {
            **common,
            "param1": float(SPEED_TYPE_AIRSPEED),
            "param2": speed,
            "param3": 0.0,
        },
        MavCmd.GUIDED_CHANGE_HEADING: {
            **common,
            "param1": float(HEADING_TYPE_COURSE_OVER_GROUND),
            "param2": heading_deg(refs[:, 0], refs[:, 1]),
            "param3": accel_limit,
        },
        MavCmd.GUIDED_CHANGE_ALTITUDE: {
            **common,
            "param3": 0.0,
            "z": refs[:, 2] - home_up,
        },
    }


def plane_refs_from(speed: float, heading: float, alt_rel: float, home_z: float) -> tuple:
    """The Eq. 5 references (v_xc east, v_yc north, z_c) of a plane's speed (m/s), course
    (degrees from north, clockwise) and altitude above home (m): the inverse of
    :func:`plane_reference_fields`."""
    h = math.radians(heading)
    return (speed * math.sin(h), speed * math.cos(h), home_z + alt_rel)
