"""Typed, frozen MAVLink messages: what the project sees past the codec.

One small frozen dataclass per message the project handles (field names and order are
MAVLink's, so a message reads like its XML definition; a test checks them against
pymavlink), and :class:`GenericMessage` for every other message. Integers are ints,
floats floats, ``char[]`` fields ``str``, arrays tuples. Units are MAVLink's (given in
the comments); conversions to SI and to the ENU frame happen in the code that uses them.

Every message carries the header of the frame it came in (``src_system``,
``src_component``, ``packet_seq``, ``signed``) as keyword-only fields; when sending,
these are ignored (the encoder stamps its own). ``msg_id`` and ``msg_name`` are class
attributes of the typed messages and fields of :class:`GenericMessage`.

This module has no pymavlink import: it is pure data.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, ClassVar

__all__ = [
    "MESSAGE_TYPES",
    "Attitude",
    "AttitudeQuaternion",
    "AutopilotVersion",
    "BatteryStatus",
    "CommandAck",
    "CommandInt",
    "CommandLong",
    "ExtendedSysState",
    "GenericMessage",
    "GlobalPositionInt",
    "GpsRawInt",
    "Heartbeat",
    "HomePosition",
    "LocalPositionNed",
    "Message",
    "MessageInterval",
    "MissionAck",
    "MissionClearAll",
    "MissionCount",
    "MissionCurrent",
    "MissionItem",
    "MissionItemInt",
    "MissionItemReached",
    "MissionRequest",
    "MissionRequestInt",
    "MissionRequestList",
    "MissionSetCurrent",
    "ParamRequestList",
    "ParamRequestRead",
    "ParamSet",
    "ParamValue",
    "Ping",
    "PositionTargetGlobalInt",
    "PositionTargetLocalNed",
    "SetMode",
    "SetPositionTargetGlobalInt",
    "SetPositionTargetLocalNed",
    "Statustext",
    "SysStatus",
    "SystemTime",
    "Timesync",
    "VfrHud",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class Message:
    """Base of every decoded or to-be-encoded message: the frame header fields."""

    src_system: int = 0
    src_component: int = 0
    packet_seq: int = 0
    signed: bool = False

    def fields_dict(self) -> dict[str, Any]:
        """The MAVLink fields (header fields excluded), in definition order."""
        return {f.name: getattr(self, f.name) for f in fields(self) if not f.kw_only}


@dataclass(frozen=True, slots=True)
class GenericMessage(Message):
    """Any message without a typed class: its name, id and a read-only field mapping."""

    msg_name: str = ""
    msg_id: int = -1
    values: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        if not isinstance(self.values, MappingProxyType):
            object.__setattr__(self, "values", MappingProxyType(dict(self.values)))

    def fields_dict(self) -> dict[str, Any]:
        return dict(self.values)


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """HEARTBEAT (#0).

    The heartbeat message shows that a system or component is present and responding.
    """

    msg_id: ClassVar[int] = 0
    msg_name: ClassVar[str] = "HEARTBEAT"
    type: int = 0  # MAV_TYPE, uint8_t
    autopilot: int = 0  # MAV_AUTOPILOT, uint8_t
    base_mode: int = 0  # MAV_MODE_FLAG, uint8_t
    custom_mode: int = 0  # uint32_t
    system_status: int = 0  # MAV_STATE, uint8_t
    mavlink_version: int = 0  # uint8_t


@dataclass(frozen=True, slots=True)
class SysStatus(Message):
    """SYS_STATUS (#1): Sensor and subsystem status information."""

    msg_id: ClassVar[int] = 1
    msg_name: ClassVar[str] = "SYS_STATUS"
    onboard_control_sensors_present: int = 0  # MAV_SYS_STATUS_SENSOR, uint32_t
    onboard_control_sensors_enabled: int = 0  # MAV_SYS_STATUS_SENSOR, uint32_t
    onboard_control_sensors_health: int = 0  # MAV_SYS_STATUS_SENSOR, uint32_t
    load: int = 0  # d%, uint16_t
    voltage_battery: int = 0  # mV, uint16_t
    current_battery: int = 0  # cA, int16_t
    battery_remaining: int = 0  # %, int8_t
    drop_rate_comm: int = 0  # c%, uint16_t
    errors_comm: int = 0  # uint16_t
    errors_count1: int = 0  # uint16_t
    errors_count2: int = 0  # uint16_t
    errors_count3: int = 0  # uint16_t
    errors_count4: int = 0  # uint16_t
    onboard_control_sensors_present_extended: int = 0  # MAV_SYS_STATUS_SENSOR_EXTENDED, uint32_t
    onboard_control_sensors_enabled_extended: int = 0  # MAV_SYS_STATUS_SENSOR_EXTENDED, uint32_t
    onboard_control_sensors_health_extended: int = 0  # MAV_SYS_STATUS_SENSOR_EXTENDED, uint32_t


@dataclass(frozen=True, slots=True)
class SystemTime(Message):
    """SYSTEM_TIME (#2): The system time is the time of the sender's master clock."""

    msg_id: ClassVar[int] = 2
    msg_name: ClassVar[str] = "SYSTEM_TIME"
    time_unix_usec: int = 0  # us, uint64_t
    time_boot_ms: int = 0  # ms, uint32_t


@dataclass(frozen=True, slots=True)
class Ping(Message):
    """PING (#4): A ping message either requesting or responding to a ping."""

    msg_id: ClassVar[int] = 4
    msg_name: ClassVar[str] = "PING"
    time_usec: int = 0  # us, uint64_t
    seq: int = 0  # uint32_t
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t


@dataclass(frozen=True, slots=True)
class SetMode(Message):
    """SET_MODE (#11): Set the system mode, as defined by enum MAV_MODE."""

    msg_id: ClassVar[int] = 11
    msg_name: ClassVar[str] = "SET_MODE"
    target_system: int = 0  # uint8_t
    base_mode: int = 0  # MAV_MODE, uint8_t
    custom_mode: int = 0  # uint32_t


@dataclass(frozen=True, slots=True)
class ParamRequestRead(Message):
    """PARAM_REQUEST_READ (#20).

    Request to read the onboard parameter with the param_id string id.
    """

    msg_id: ClassVar[int] = 20
    msg_name: ClassVar[str] = "PARAM_REQUEST_READ"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    param_id: str = ""  # char
    param_index: int = 0  # int16_t


@dataclass(frozen=True, slots=True)
class ParamRequestList(Message):
    """PARAM_REQUEST_LIST (#21): Request all parameters of this component."""

    msg_id: ClassVar[int] = 21
    msg_name: ClassVar[str] = "PARAM_REQUEST_LIST"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t


@dataclass(frozen=True, slots=True)
class ParamValue(Message):
    """PARAM_VALUE (#22): Emit the value of a onboard parameter."""

    msg_id: ClassVar[int] = 22
    msg_name: ClassVar[str] = "PARAM_VALUE"
    param_id: str = ""  # char
    param_value: float = 0.0  # float
    param_type: int = 0  # MAV_PARAM_TYPE, uint8_t
    param_count: int = 0  # uint16_t
    param_index: int = 0  # uint16_t


@dataclass(frozen=True, slots=True)
class ParamSet(Message):
    """PARAM_SET (#23): Set a parameter value (write new value to permanent storage)."""

    msg_id: ClassVar[int] = 23
    msg_name: ClassVar[str] = "PARAM_SET"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    param_id: str = ""  # char
    param_value: float = 0.0  # float
    param_type: int = 0  # MAV_PARAM_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class GpsRawInt(Message):
    """GPS_RAW_INT (#24).

    The global position, as returned by the Global Positioning System (GPS).
    """

    msg_id: ClassVar[int] = 24
    msg_name: ClassVar[str] = "GPS_RAW_INT"
    time_usec: int = 0  # us, uint64_t
    fix_type: int = 0  # GPS_FIX_TYPE, uint8_t
    lat: int = 0  # degE7, int32_t
    lon: int = 0  # degE7, int32_t
    alt: int = 0  # mm, int32_t
    eph: int = 0  # uint16_t
    epv: int = 0  # uint16_t
    vel: int = 0  # cm/s, uint16_t
    cog: int = 0  # cdeg, uint16_t
    satellites_visible: int = 0  # uint8_t
    alt_ellipsoid: int = 0  # mm, int32_t
    h_acc: int = 0  # mm, uint32_t
    v_acc: int = 0  # mm, uint32_t
    vel_acc: int = 0  # mm/s, uint32_t
    hdg_acc: int = 0  # degE5, uint32_t
    yaw: int = 0  # cdeg, uint16_t


@dataclass(frozen=True, slots=True)
class Attitude(Message):
    """ATTITUDE (#30).

    The attitude in the aeronautical frame (right-handed, Z-down, Y-right, X-front, ZYX,
    intrinsic).
    """

    msg_id: ClassVar[int] = 30
    msg_name: ClassVar[str] = "ATTITUDE"
    time_boot_ms: int = 0  # ms, uint32_t
    roll: float = 0.0  # rad, float
    pitch: float = 0.0  # rad, float
    yaw: float = 0.0  # rad, float
    rollspeed: float = 0.0  # rad/s, float
    pitchspeed: float = 0.0  # rad/s, float
    yawspeed: float = 0.0  # rad/s, float


@dataclass(frozen=True, slots=True)
class AttitudeQuaternion(Message):
    """ATTITUDE_QUATERNION (#31).

    The attitude in the aeronautical frame (right-handed, Z-down, X-front, Y-right),
    expressed as quaternion.
    """

    msg_id: ClassVar[int] = 31
    msg_name: ClassVar[str] = "ATTITUDE_QUATERNION"
    time_boot_ms: int = 0  # ms, uint32_t
    q1: float = 0.0  # float
    q2: float = 0.0  # float
    q3: float = 0.0  # float
    q4: float = 0.0  # float
    rollspeed: float = 0.0  # rad/s, float
    pitchspeed: float = 0.0  # rad/s, float
    yawspeed: float = 0.0  # rad/s, float
    repr_offset_q: tuple[float, ...] = (
        0.0,
        0.0,
        0.0,
        0.0,
    )  # [4], float


@dataclass(frozen=True, slots=True)
class LocalPositionNed(Message):
    """LOCAL_POSITION_NED (#32): The filtered local position (e.g."""

    msg_id: ClassVar[int] = 32
    msg_name: ClassVar[str] = "LOCAL_POSITION_NED"
    time_boot_ms: int = 0  # ms, uint32_t
    x: float = 0.0  # m, float
    y: float = 0.0  # m, float
    z: float = 0.0  # m, float
    vx: float = 0.0  # m/s, float
    vy: float = 0.0  # m/s, float
    vz: float = 0.0  # m/s, float


@dataclass(frozen=True, slots=True)
class GlobalPositionInt(Message):
    """GLOBAL_POSITION_INT (#33): The filtered global position (e.g."""

    msg_id: ClassVar[int] = 33
    msg_name: ClassVar[str] = "GLOBAL_POSITION_INT"
    time_boot_ms: int = 0  # ms, uint32_t
    lat: int = 0  # degE7, int32_t
    lon: int = 0  # degE7, int32_t
    alt: int = 0  # mm, int32_t
    relative_alt: int = 0  # mm, int32_t
    vx: int = 0  # cm/s, int16_t
    vy: int = 0  # cm/s, int16_t
    vz: int = 0  # cm/s, int16_t
    hdg: int = 0  # cdeg, uint16_t


@dataclass(frozen=True, slots=True)
class MissionItem(Message):
    """MISSION_ITEM (#39): Message encoding a mission item."""

    msg_id: ClassVar[int] = 39
    msg_name: ClassVar[str] = "MISSION_ITEM"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    seq: int = 0  # uint16_t
    frame: int = 0  # MAV_FRAME, uint8_t
    command: int = 0  # MAV_CMD, uint16_t
    current: int = 0  # uint8_t
    autocontinue: int = 0  # uint8_t
    param1: float = 0.0  # float
    param2: float = 0.0  # float
    param3: float = 0.0  # float
    param4: float = 0.0  # float
    x: float = 0.0  # float
    y: float = 0.0  # float
    z: float = 0.0  # float
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionRequest(Message):
    """MISSION_REQUEST (#40).

    Request the information of the mission item with the sequence number seq.
    """

    msg_id: ClassVar[int] = 40
    msg_name: ClassVar[str] = "MISSION_REQUEST"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    seq: int = 0  # uint16_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionSetCurrent(Message):
    """MISSION_SET_CURRENT (#41).

    Set the mission item with sequence number seq as the current item and emit
    MISSION_CURRENT (whether or not the mission number changed).
    """

    msg_id: ClassVar[int] = 41
    msg_name: ClassVar[str] = "MISSION_SET_CURRENT"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    seq: int = 0  # uint16_t


@dataclass(frozen=True, slots=True)
class MissionCurrent(Message):
    """MISSION_CURRENT (#42).

    Message that announces the sequence number of the current target mission item (that
    the system will fly towards/execute when the mission is running).
    """

    msg_id: ClassVar[int] = 42
    msg_name: ClassVar[str] = "MISSION_CURRENT"
    seq: int = 0  # uint16_t
    total: int = 0  # uint16_t
    mission_state: int = 0  # MISSION_STATE, uint8_t
    mission_mode: int = 0  # uint8_t


@dataclass(frozen=True, slots=True)
class MissionRequestList(Message):
    """MISSION_REQUEST_LIST (#43).

    Request the overall list of mission items from the system/component.
    """

    msg_id: ClassVar[int] = 43
    msg_name: ClassVar[str] = "MISSION_REQUEST_LIST"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionCount(Message):
    """MISSION_COUNT (#44).

    This message is emitted as response to MISSION_REQUEST_LIST by the MAV and to
    initiate a write transaction.
    """

    msg_id: ClassVar[int] = 44
    msg_name: ClassVar[str] = "MISSION_COUNT"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    count: int = 0  # uint16_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionClearAll(Message):
    """MISSION_CLEAR_ALL (#45): Delete all mission items at once."""

    msg_id: ClassVar[int] = 45
    msg_name: ClassVar[str] = "MISSION_CLEAR_ALL"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionItemReached(Message):
    """MISSION_ITEM_REACHED (#46): A certain mission item has been reached."""

    msg_id: ClassVar[int] = 46
    msg_name: ClassVar[str] = "MISSION_ITEM_REACHED"
    seq: int = 0  # uint16_t


@dataclass(frozen=True, slots=True)
class MissionAck(Message):
    """MISSION_ACK (#47): Acknowledgment message during waypoint handling."""

    msg_id: ClassVar[int] = 47
    msg_name: ClassVar[str] = "MISSION_ACK"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    type: int = 0  # MAV_MISSION_RESULT, uint8_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionRequestInt(Message):
    """MISSION_REQUEST_INT (#51).

    Request the information of the mission item with the sequence number seq.
    """

    msg_id: ClassVar[int] = 51
    msg_name: ClassVar[str] = "MISSION_REQUEST_INT"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    seq: int = 0  # uint16_t
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class MissionItemInt(Message):
    """MISSION_ITEM_INT (#73): Message encoding a mission item."""

    msg_id: ClassVar[int] = 73
    msg_name: ClassVar[str] = "MISSION_ITEM_INT"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    seq: int = 0  # uint16_t
    frame: int = 0  # MAV_FRAME, uint8_t
    command: int = 0  # MAV_CMD, uint16_t
    current: int = 0  # uint8_t
    autocontinue: int = 0  # uint8_t
    param1: float = 0.0  # float
    param2: float = 0.0  # float
    param3: float = 0.0  # float
    param4: float = 0.0  # float
    x: int = 0  # int32_t
    y: int = 0  # int32_t
    z: float = 0.0  # float
    mission_type: int = 0  # MAV_MISSION_TYPE, uint8_t


@dataclass(frozen=True, slots=True)
class VfrHud(Message):
    """VFR_HUD (#74): Metrics typically displayed on a HUD for fixed wing aircraft."""

    msg_id: ClassVar[int] = 74
    msg_name: ClassVar[str] = "VFR_HUD"
    airspeed: float = 0.0  # m/s, float
    groundspeed: float = 0.0  # m/s, float
    heading: int = 0  # deg, int16_t
    throttle: int = 0  # %, uint16_t
    alt: float = 0.0  # m, float
    climb: float = 0.0  # m/s, float


@dataclass(frozen=True, slots=True)
class CommandInt(Message):
    """COMMAND_INT (#75): Message encoding a command with parameters as scaled integers."""

    msg_id: ClassVar[int] = 75
    msg_name: ClassVar[str] = "COMMAND_INT"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    frame: int = 0  # MAV_FRAME, uint8_t
    command: int = 0  # MAV_CMD, uint16_t
    current: int = 0  # uint8_t
    autocontinue: int = 0  # uint8_t
    param1: float = 0.0  # float
    param2: float = 0.0  # float
    param3: float = 0.0  # float
    param4: float = 0.0  # float
    x: int = 0  # int32_t
    y: int = 0  # int32_t
    z: float = 0.0  # float


@dataclass(frozen=True, slots=True)
class CommandLong(Message):
    """COMMAND_LONG (#76): Send a command with up to seven parameters to the MAV."""

    msg_id: ClassVar[int] = 76
    msg_name: ClassVar[str] = "COMMAND_LONG"
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    command: int = 0  # MAV_CMD, uint16_t
    confirmation: int = 0  # uint8_t
    param1: float = 0.0  # float
    param2: float = 0.0  # float
    param3: float = 0.0  # float
    param4: float = 0.0  # float
    param5: float = 0.0  # float
    param6: float = 0.0  # float
    param7: float = 0.0  # float


@dataclass(frozen=True, slots=True)
class CommandAck(Message):
    """COMMAND_ACK (#77): Report status of a command."""

    msg_id: ClassVar[int] = 77
    msg_name: ClassVar[str] = "COMMAND_ACK"
    command: int = 0  # MAV_CMD, uint16_t
    result: int = 0  # MAV_RESULT, uint8_t
    progress: int = 0  # uint8_t
    result_param2: int = 0  # int32_t
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t


@dataclass(frozen=True, slots=True)
class SetPositionTargetLocalNed(Message):
    """SET_POSITION_TARGET_LOCAL_NED (#84).

    Sets a desired vehicle position in a local north-east-down coordinate frame.
    """

    msg_id: ClassVar[int] = 84
    msg_name: ClassVar[str] = "SET_POSITION_TARGET_LOCAL_NED"
    time_boot_ms: int = 0  # ms, uint32_t
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    coordinate_frame: int = 0  # MAV_FRAME, uint8_t
    type_mask: int = 0  # POSITION_TARGET_TYPEMASK, uint16_t
    x: float = 0.0  # m, float
    y: float = 0.0  # m, float
    z: float = 0.0  # m, float
    vx: float = 0.0  # m/s, float
    vy: float = 0.0  # m/s, float
    vz: float = 0.0  # m/s, float
    afx: float = 0.0  # m/s/s, float
    afy: float = 0.0  # m/s/s, float
    afz: float = 0.0  # m/s/s, float
    yaw: float = 0.0  # rad, float
    yaw_rate: float = 0.0  # rad/s, float


@dataclass(frozen=True, slots=True)
class PositionTargetLocalNed(Message):
    """POSITION_TARGET_LOCAL_NED (#85).

    Reports the current commanded vehicle position, velocity, and acceleration as
    specified by the autopilot.
    """

    msg_id: ClassVar[int] = 85
    msg_name: ClassVar[str] = "POSITION_TARGET_LOCAL_NED"
    time_boot_ms: int = 0  # ms, uint32_t
    coordinate_frame: int = 0  # MAV_FRAME, uint8_t
    type_mask: int = 0  # POSITION_TARGET_TYPEMASK, uint16_t
    x: float = 0.0  # m, float
    y: float = 0.0  # m, float
    z: float = 0.0  # m, float
    vx: float = 0.0  # m/s, float
    vy: float = 0.0  # m/s, float
    vz: float = 0.0  # m/s, float
    afx: float = 0.0  # m/s/s, float
    afy: float = 0.0  # m/s/s, float
    afz: float = 0.0  # m/s/s, float
    yaw: float = 0.0  # rad, float
    yaw_rate: float = 0.0  # rad/s, float


@dataclass(frozen=True, slots=True)
class SetPositionTargetGlobalInt(Message):
    """SET_POSITION_TARGET_GLOBAL_INT (#86).

    Sets a desired vehicle position, velocity, and/or acceleration in a global
    coordinate system (WGS84).
    """

    msg_id: ClassVar[int] = 86
    msg_name: ClassVar[str] = "SET_POSITION_TARGET_GLOBAL_INT"
    time_boot_ms: int = 0  # ms, uint32_t
    target_system: int = 0  # uint8_t
    target_component: int = 0  # uint8_t
    coordinate_frame: int = 0  # MAV_FRAME, uint8_t
    type_mask: int = 0  # POSITION_TARGET_TYPEMASK, uint16_t
    lat_int: int = 0  # degE7, int32_t
    lon_int: int = 0  # degE7, int32_t
    alt: float = 0.0  # m, float
    vx: float = 0.0  # m/s, float
    vy: float = 0.0  # m/s, float
    vz: float = 0.0  # m/s, float
    afx: float = 0.0  # m/s/s, float
    afy: float = 0.0  # m/s/s, float
    afz: float = 0.0  # m/s/s, float
    yaw: float = 0.0  # rad, float
    yaw_rate: float = 0.0  # rad/s, float


@dataclass(frozen=True, slots=True)
class PositionTargetGlobalInt(Message):
    """POSITION_TARGET_GLOBAL_INT (#87).

    Reports the current commanded vehicle position, velocity, and acceleration as
    specified by the autopilot.
    """

    msg_id: ClassVar[int] = 87
    msg_name: ClassVar[str] = "POSITION_TARGET_GLOBAL_INT"
    time_boot_ms: int = 0  # ms, uint32_t
    coordinate_frame: int = 0  # MAV_FRAME, uint8_t
    type_mask: int = 0  # POSITION_TARGET_TYPEMASK, uint16_t
    lat_int: int = 0  # degE7, int32_t
    lon_int: int = 0  # degE7, int32_t
    alt: float = 0.0  # m, float
    vx: float = 0.0  # m/s, float
    vy: float = 0.0  # m/s, float
    vz: float = 0.0  # m/s, float
    afx: float = 0.0  # m/s/s, float
    afy: float = 0.0  # m/s/s, float
    afz: float = 0.0  # m/s/s, float
    yaw: float = 0.0  # rad, float
    yaw_rate: float = 0.0  # rad/s, float


@dataclass(frozen=True, slots=True)
class Timesync(Message):
    """TIMESYNC (#111): Time synchronization message."""

    msg_id: ClassVar[int] = 111
    msg_name: ClassVar[str] = "TIMESYNC"
    tc1: int = 0  # ns, int64_t
    ts1: int = 0  # ns, int64_t


@dataclass(frozen=True, slots=True)
class BatteryStatus(Message):
    """BATTERY_STATUS (#147): Battery information"""

    msg_id: ClassVar[int] = 147
    msg_name: ClassVar[str] = "BATTERY_STATUS"
    id: int = 0  # uint8_t
    battery_function: int = 0  # MAV_BATTERY_FUNCTION, uint8_t
    type: int = 0  # MAV_BATTERY_TYPE, uint8_t
    temperature: int = 0  # cdegC, int16_t
    voltages: tuple[int, ...] = (0,) * 10  # mV, [10], uint16_t
    current_battery: int = 0  # cA, int16_t
    current_consumed: int = 0  # mAh, int32_t
    energy_consumed: int = 0  # hJ, int32_t
    battery_remaining: int = 0  # %, int8_t
    time_remaining: int = 0  # s, int32_t
    charge_state: int = 0  # MAV_BATTERY_CHARGE_STATE, uint8_t
    voltages_ext: tuple[int, ...] = (
        0,
        0,
        0,
        0,
    )  # mV, [4], uint16_t
    mode: int = 0  # MAV_BATTERY_MODE, uint8_t
    fault_bitmask: int = 0  # MAV_BATTERY_FAULT, uint32_t


@dataclass(frozen=True, slots=True)
class AutopilotVersion(Message):
    """AUTOPILOT_VERSION (#148): Version and capability of autopilot software."""

    msg_id: ClassVar[int] = 148
    msg_name: ClassVar[str] = "AUTOPILOT_VERSION"
    capabilities: int = 0  # MAV_PROTOCOL_CAPABILITY, uint64_t
    flight_sw_version: int = 0  # uint32_t
    middleware_sw_version: int = 0  # uint32_t
    os_sw_version: int = 0  # uint32_t
    board_version: int = 0  # uint32_t
    flight_custom_version: tuple[int, ...] = (
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )  # [8], uint8_t
    middleware_custom_version: tuple[int, ...] = (
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )  # [8], uint8_t
    os_custom_version: tuple[int, ...] = (
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )  # [8], uint8_t
    vendor_id: int = 0  # uint16_t
    product_id: int = 0  # uint16_t
    uid: int = 0  # uint64_t
    uid2: tuple[int, ...] = (0,) * 18  # [18], uint8_t


@dataclass(frozen=True, slots=True)
class MessageInterval(Message):
    """MESSAGE_INTERVAL (#244).

    The interval between messages for a particular MAVLink message ID.
    """

    msg_id: ClassVar[int] = 244
    msg_name: ClassVar[str] = "MESSAGE_INTERVAL"
    message_id: int = 0  # uint16_t
    interval_us: int = 0  # us, int32_t


@dataclass(frozen=True, slots=True)
class ExtendedSysState(Message):
    """EXTENDED_SYS_STATE (#245): Provides state for additional features"""

    msg_id: ClassVar[int] = 245
    msg_name: ClassVar[str] = "EXTENDED_SYS_STATE"
    vtol_state: int = 0  # MAV_VTOL_STATE, uint8_t
    landed_state: int = 0  # MAV_LANDED_STATE, uint8_t


@dataclass(frozen=True, slots=True)
class HomePosition(Message):
    """HOME_POSITION (#242).

    This message can be requested by sending the MAV_CMD_GET_HOME_POSITION command.
    """

    msg_id: ClassVar[int] = 242
    msg_name: ClassVar[str] = "HOME_POSITION"
    latitude: int = 0  # degE7, int32_t
    longitude: int = 0  # degE7, int32_t
    altitude: int = 0  # mm, int32_t
    x: float = 0.0  # m, float
    y: float = 0.0  # m, float
    z: float = 0.0  # m, float
    q: tuple[float, ...] = (
        0.0,
        0.0,
        0.0,
        0.0,
    )  # [4], float
    approach_x: float = 0.0  # m, float
    approach_y: float = 0.0  # m, float
    approach_z: float = 0.0  # m, float
    time_usec: int = 0  # us, uint64_t


@dataclass(frozen=True, slots=True)
class Statustext(Message):
    """STATUSTEXT (#253): Status text message."""

    msg_id: ClassVar[int] = 253
    msg_name: ClassVar[str] = "STATUSTEXT"
    severity: int = 0  # MAV_SEVERITY, uint8_t
    text: str = ""  # char
    id: int = 0  # uint16_t
    chunk_seq: int = 0  # uint8_t


MESSAGE_TYPES: Mapping[int, type[Message]] = MappingProxyType(
    {
        c.msg_id: c
        for c in (
            Heartbeat,
            SysStatus,
            SystemTime,
            Ping,
            SetMode,
            ParamRequestRead,
            ParamRequestList,
            ParamValue,
            ParamSet,
            GpsRawInt,
            Attitude,
            AttitudeQuaternion,
            LocalPositionNed,
            GlobalPositionInt,
            MissionItem,
            MissionRequest,
            MissionSetCurrent,
            MissionCurrent,
            MissionRequestList,
            MissionCount,
            MissionClearAll,
            MissionItemReached,
            MissionAck,
            MissionRequestInt,
            MissionItemInt,
            VfrHud,
            CommandInt,
            CommandLong,
            CommandAck,
            SetPositionTargetLocalNed,
            PositionTargetLocalNed,
            SetPositionTargetGlobalInt,
            PositionTargetGlobalInt,
            Timesync,
            BatteryStatus,
            AutopilotVersion,
            MessageInterval,
            ExtendedSysState,
            HomePosition,
            Statustext,
        )
    }
)
"""Typed message class by MAVLink message id."""
