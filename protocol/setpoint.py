"""SET_POSITION_TARGET_* type masks: the four setpoint kinds the project speaks, both ends.

A type_mask bit set means "ignore this field". The position/velocity/acceleration bits
and FORCE_SET decide the kind; the yaw and yaw-rate bits are independent of it (MAVSDK
always uses yaw, the formation service never does).

| kind | canonical mask | fields used |
|---|---|---|
| VELOCITY | 0x9C7 | vx, vy, vz (+ yaw); the service sends 0xDC7 (yaw ignored) |
| POSITION | 0x9F8 | x, y, z (+ yaw) |
| POSITION_VELOCITY | 0x9C0 | x, y, z, vx, vy, vz (+ yaw) |
| VELOCITY_ALTITUDE | 0xDE3 | vx, vy, z: the formation service's setpoint |
"""

from __future__ import annotations

from enum import Enum

from protocol.enums import MavFrame, PositionTargetTypemask
from protocol.messages import SetPositionTargetLocalNed

__all__ = [
    "SetpointKind",
    "classify_type_mask",
    "velocity_altitude_setpoint",
    "yaw_used",
]


class SetpointKind(Enum):
    """A supported setpoint; the value is its canonical type_mask."""

    VELOCITY = 0x9C7
    POSITION = 0x9F8
    POSITION_VELOCITY = 0x9C0
    VELOCITY_ALTITUDE = 0xDE3

    @property
    def mask(self) -> int:
        return int(self.value)

    @property
    def heading_free_mask(self) -> int:
        """The mask with yaw and yaw rate ignored, as the formation service sends it: it
        never commands a heading (with the yaw bit clear and yaw 0, PX4 would turn a
        multicopter to face north)."""
        return int(self.value) | _YAW_BITS


_YAW_BITS = int(PositionTargetTypemask.YAW_IGNORE | PositionTargetTypemask.YAW_RATE_IGNORE)
"""Yaw and yaw rate ignored, as a plain int (flag arithmetic costs microseconds a call)."""
_KIND_BITS = 0x3FF  # x..az ignore bits and FORCE_SET; yaw (0x400) and yaw rate (0x800) aside
_BY_CORE = {k.value & _KIND_BITS: k for k in SetpointKind}


def classify_type_mask(type_mask: int) -> SetpointKind | None:
    """The setpoint kind of ``type_mask``, or None if it is not one this project supports."""
    return _BY_CORE.get(int(type_mask) & _KIND_BITS)


_YAW_IGNORE = int(PositionTargetTypemask.YAW_IGNORE)  # a plain int: no flag built per call


def yaw_used(type_mask: int) -> bool:
    """True if the yaw field of the setpoint is to be used."""
    return not int(type_mask) & _YAW_IGNORE


def velocity_altitude_setpoint(
    target_system: int,
    vx: float,
    vy: float,
    z: float,
    *,
    time_boot_ms: int = 0,
    target_component: int = 1,
) -> SetPositionTargetLocalNed:
    """The formation service's setpoint: horizontal velocity (m/s, NED) and z (m, NED, down).

    ``z`` is in the receiving vehicle's LOCAL_NED frame (relative to its home, positive
    down), so an altitude h above home is ``z = −h``.
    """
    return SetPositionTargetLocalNed(
        time_boot_ms=time_boot_ms,
        target_system=target_system,
        target_component=target_component,
        coordinate_frame=MavFrame.LOCAL_NED,
        type_mask=SetpointKind.VELOCITY_ALTITUDE.mask,
        z=z,
        vx=vx,
        vy=vy,
    )
