"""What a simulated vehicle answers to each MAVLink message (PX4-compatible), I/O-free.

``MavlinkSurface.handle(k, msg)`` takes one decoded message for vehicle k and returns
its replies (typed messages, or already-encoded frames for telemetry on request). It
implements:

* the command protocol (COMMAND_LONG and COMMAND_INT → COMMAND_ACK from compid 1 to the
  sender; NaN parameters never turned into values; unknown commands UNSUPPORTED);
* offboard setpoints (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT) by type_mask, refused
  whole (with a STATUSTEXT, rate-limited) when the mask, frame or a used field is bad;
* the parameter protocol, TIMESYNC, PING, legacy SET_MODE; missions go to
  :class:`vehicle_sim.missions.MissionProtocol`.

Messages addressed to another system or component are counted and dropped.

Refusals are MAVLink's own (common.xml): COMMAND_ACK DENIED for a command whose
parameters are invalid or whose preconditions do not hold, UNSUPPORTED for a command
the vehicle does not know, FAILED when executing or answering it failed (see
:meth:`MavlinkSurface.refusal`); a refused PARAM_SET is answered with PARAM_ERROR
(the common dialect has it; ArduPilot sends it) followed by the unchanged PARAM_VALUE
(what PX4 sends, and what MAVSDK waits for), an unknown PARAM_REQUEST_READ with
PARAM_ERROR DOES_NOT_EXIST. Setpoints and command arguments are checked for
finiteness and plausible magnitude (:data:`MAX_POSITION`, :data:`MAX_ALTITUDE`,
:data:`MAX_SPEED`) before they reach the autopilot. Every refusal is counted by kind
(:class:`vehicle_sim.budget.Rejections`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from protocol.enums import (
    MavCmd,
    MavFrame,
    MavMissionResult,
    MavModeFlag,
    MavProtocolCapability,
    MavResult,
    MavSeverity,
)
from protocol.geo import LocalFrame, ned_to_enu
from protocol.messages import (
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    GenericMessage,
    Message,
    MessageInterval,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionItem,
    MissionItemInt,
    MissionRequest,
    MissionRequestInt,
    MissionRequestList,
    MissionSetCurrent,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    Ping,
    SetMode,
    SetPositionTargetGlobalInt,
    SetPositionTargetLocalNed,
    Timesync,
)
from protocol.px4 import decode_custom_mode, mode_from_main_sub
from protocol.setpoint import SetpointKind, classify_type_mask, yaw_used
from vehicle_sim.autopilot import FORCE_MAGIC, Autopilot, Setpoint
from vehicle_sim.budget import Rejections
from vehicle_sim.missions import MissionProtocol
from vehicle_sim.modes import Mode, SpKind, mode_of
from vehicle_sim.params import MavParamError, ParamTable, wire_to_value
from vehicle_sim.telemetry import Telemetry

__all__ = [
    "CAPABILITIES",
    "MAX_ALTITUDE",
    "MAX_POSITION",
    "MAX_SPEED",
    "Counter",
    "MavlinkSurface",
    "Reply",
    "param_error",
]

Reply = Message | bytes

CAPABILITIES = int(
    MavProtocolCapability.MISSION_INT
    | MavProtocolCapability.COMMAND_INT
    | MavProtocolCapability.PARAM_ENCODE_BYTEWISE
    | MavProtocolCapability.SET_POSITION_TARGET_LOCAL_NED
    | MavProtocolCapability.SET_POSITION_TARGET_GLOBAL_INT
    | MavProtocolCapability.MAVLINK2
)
"""AUTOPILOT_VERSION.capabilities: MISSION_INT is what MAVSDK needs for missions."""

MAX_POSITION = 1e6
"""Largest horizontal distance from the fleet origin a setpoint may ask for, m."""
MAX_ALTITUDE = 1e4
"""Largest |altitude| relative to the fleet origin a setpoint or takeoff may ask for, m."""
MAX_SPEED = 1e4
"""Largest velocity component a setpoint may ask for, m/s: a bound on garbage, not on
physics (SIM_V_MAX, at most 1000 m/s, caps what the plant flies; with SIM_CLAMP_SP 0 the
plant takes the reference raw, and the paper's law asks for ~1300 m/s in its first
seconds from Table 1's start, which a 1000 m/s bound refused)."""
_UINT16_MAX = 65535
PARAM_ERROR_ID = 345

FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 official", PX4 style

_KIND = {
    SetpointKind.VELOCITY: SpKind.VELOCITY,
    SetpointKind.POSITION: SpKind.POSITION,
    SetpointKind.POSITION_VELOCITY: SpKind.POSITION_VELOCITY,
    SetpointKind.VELOCITY_ALTITUDE: SpKind.VELOCITY_ALTITUDE,
}
_USES_POS = {SpKind.POSITION, SpKind.POSITION_VELOCITY}
# plain ints for the batched check (an enum member costs a lookup per use)
_VELOCITY, _POSITION = int(SpKind.VELOCITY), int(SpKind.POSITION)
_POSITION_VELOCITY, _VELOCITY_ALTITUDE = (
    int(SpKind.POSITION_VELOCITY),
    int(SpKind.VELOCITY_ALTITUDE),
)
_LOCAL_NED = int(MavFrame.LOCAL_NED)
_USES_VEL = {SpKind.VELOCITY, SpKind.POSITION_VELOCITY, SpKind.VELOCITY_ALTITUDE}
_GLOBAL_FRAMES = {
    MavFrame.GLOBAL,
    MavFrame.GLOBAL_INT,
    MavFrame.GLOBAL_RELATIVE_ALT,
    MavFrame.GLOBAL_RELATIVE_ALT_INT,
}
_RELATIVE = {MavFrame.GLOBAL_RELATIVE_ALT, MavFrame.GLOBAL_RELATIVE_ALT_INT}
_LOCAL_FRAMES = {
    MavFrame.LOCAL_NED,
    MavFrame.LOCAL_OFFSET_NED,
    MavFrame.BODY_NED,
    MavFrame.BODY_OFFSET_NED,
}


class Counter:
    """Column indices of the engine's (n, 9) receive-counter array.

    The last three count frames refused by MAVLink 2 signing (zero when it is off).
    """

    BAD_CRC = 0
    MALFORMED = 1
    OTHER_SYS = 2
    UNKNOWN = 3
    DROPPED = 4
    REFUSED = 5
    BAD_SIG = 6
    UNSIGNED = 7
    REPLAYED = 8
    NAMES = (
        "bad_crc",
        "malformed",
        "other_sys",
        "unknown_msgid",
        "dropped",
        "refused",
        "bad_signature",
        "unsigned",
        "replayed",
    )


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


_FLOAT_MAX = float(np.finfo(float).max)


def _nan_to_num(v: float) -> float:
    """``np.nan_to_num`` of one float: NaN -> 0, +-inf -> +-the largest float."""
    if math.isnan(v):
        return 0.0
    if v == math.inf:
        return _FLOAT_MAX
    if v == -math.inf:
        return -_FLOAT_MAX
    return float(v)


def param_error(
    target: tuple[int, int], param_id: str, param_index: int, error: int
) -> GenericMessage:
    """PARAM_ERROR (#345, common.xml) to ``target`` (system, component)."""
    return GenericMessage(
        "PARAM_ERROR",
        PARAM_ERROR_ID,
        {
            "target_system": target[0],
            "target_component": target[1],
            "param_id": param_id[:16],
            "param_index": param_index if -1 <= param_index <= 32767 else -1,
            "error": int(error),
        },
    )


def _int_param(v: float) -> int | None:
    """An integral command parameter as int, or None (NaN, inf, fractional)."""
    if math.isfinite(v) and float(v).is_integer():
        return int(v)
    return None


class MavlinkSurface:
    """Message handling for every vehicle of a fleet (see the module docstring).

    Args:
        sysids: (n,) system ids.
        autopilot, telemetry, params, missions: the vehicle's subsystems.
        frame: the fleet's ENU frame (for global coordinates).
        now: sim-time source, s.
        clock_reading: what the vehicles' clock reads between steps, s (TIMESYNC
            answers; ``now`` if None).
        seq: (n,) next sequence numbers (advanced when a telemetry frame is built here).
        counts: (n, 9) receive counters (see :class:`Counter`), updated in place.
        notify: ``notify(k, severity, text)`` queues a STATUSTEXT.
        rejections: refusal counters by kind (a private one if None).
    """

    def __init__(
        self,
        *,
        sysids: np.ndarray,
        autopilot: Autopilot,
        telemetry: Telemetry,
        params: ParamTable,
        missions: MissionProtocol,
        frame: LocalFrame,
        now: Callable[[], float],
        seq: np.ndarray,
        counts: np.ndarray,
        notify: Callable[[int, int, str], None],
        rejections: Rejections | None = None,
        clock_reading: Callable[[], float] | None = None,
    ) -> None:
        self.sysids = sysids
        self.clock_reading = clock_reading if clock_reading is not None else now
        self.rejections = rejections if rejections is not None else Rejections(len(sysids))
        self.ap = autopilot
        self.fleet = autopilot.fleet
        self.telemetry = telemetry
        self.params = params
        self.missions = missions
        self.frame = frame
        self.now = now
        self.seq = seq
        self.counts = counts
        self.notify = notify
        self._refused_at = np.full(len(sysids), -np.inf)
        self.personality = None
        """An :class:`vehicle_sim.ardupilot.ArduPilotPersonality` when some vehicles are
        ArduPilot: it answers first for them (None from it: the handling below)."""
        self._param_refused_at = np.full(len(sysids), -np.inf)
        self._handlers: dict[type, Callable[[int, Message], list[Reply]]] = {
            CommandLong: self._command,
            CommandInt: self._command,
            SetPositionTargetLocalNed: self._setpoint_local,
            SetPositionTargetGlobalInt: self._setpoint_global,
            ParamRequestList: self._param_list,
            ParamRequestRead: self._param_read,
            ParamSet: self._param_set,
            Timesync: self._timesync,
            Ping: self._ping,
            SetMode: self._set_mode,
        }
        for cls in (
            MissionCount,
            MissionItemInt,
            MissionItem,
            MissionRequestList,
            MissionRequestInt,
            MissionRequest,
            MissionClearAll,
            MissionSetCurrent,
            MissionAck,
        ):
            self._handlers[cls] = self._mission

    # -- dispatch ------------------------------------------------------------------------
    def addressed_to_us(self, k: int, msg: Message) -> bool:
        """False for a message whose target system/component is someone else."""
        if isinstance(msg, GenericMessage):
            ts = msg.values.get("target_system", 0)
            tc = msg.values.get("target_component", 0)
        else:
            ts = getattr(msg, "target_system", 0)
            tc = getattr(msg, "target_component", 0)
        return ts in (0, int(self.sysids[k])) and tc in (0, 1)

    def handle(self, k: int, msg: Message) -> list[Reply]:
        """Replies of vehicle k to ``msg`` (ACKs, values, requested messages)."""
        if not self.addressed_to_us(k, msg):
            self.counts[k, Counter.OTHER_SYS] += 1
            return []
        p = self.personality
        if p is not None and p.on[k]:
            replies = p.handle(k, msg)
            if replies is not None:
                return replies
        h = self._handlers.get(type(msg))
        return h(k, msg) if h is not None else []

    def refusal(self, k: int, msg: Message) -> list[Reply]:
        """What to answer ``msg`` with when handling it or encoding its reply failed:
        COMMAND_ACK FAILED for a command, MISSION_ACK ERROR for a mission upload item or
        count, PARAM_ERROR for a parameter set or read, nothing otherwise."""
        to = (msg.src_system, msg.src_component)
        if isinstance(msg, CommandLong | CommandInt):
            return [
                CommandAck(
                    command=msg.command if 0 <= msg.command <= _UINT16_MAX else 0,
                    result=int(MavResult.FAILED),
                    target_system=to[0],
                    target_component=to[1],
                )
            ]
        if isinstance(msg, MissionCount | MissionItemInt):
            return [MissionAck(to[0], to[1], int(MavMissionResult.ERROR), 0)]
        if isinstance(msg, ParamSet | ParamRequestRead):
            return [param_error(to, msg.param_id, -1, MavParamError.VALUE_OUT_OF_RANGE)]
        return []

    # -- commands ------------------------------------------------------------------------
    def _command(self, k: int, msg: Message) -> list[Reply]:
        if isinstance(msg, CommandInt):
            xy_scale = 1e-7 if msg.frame in _GLOBAL_FRAMES else 1.0
            p = (
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                msg.x * xy_scale,
                msg.y * xy_scale,
                msg.z,
            )
            command = msg.command
        else:
            assert isinstance(msg, CommandLong)
            p = (
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                msg.param5,
                msg.param6,
                msg.param7,
            )
            command = msg.command
        result, extra = self.command(k, command, p)
        if result == MavResult.UNSUPPORTED:
            self.rejections.add(k, "command_unsupported")
        elif result != MavResult.ACCEPTED:
            self.rejections.add(k, "command_refused")
        ack = CommandAck(
            command=command,
            result=int(result),
            target_system=msg.src_system,
            target_component=msg.src_component,
        )
        return [ack, *extra]

    def command(  # noqa: PLR0911
        self, k: int, command: int, p: tuple[float, ...]
    ) -> tuple[MavResult, list[Reply]]:
        """Execute one command; (result, messages to send after the ACK)."""
        ap = self.ap
        if command == MavCmd.COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            if p[0] == 1.0:
                return ap.arm(k, force), []
            if p[0] == 0.0:
                return ap.disarm(k, force), []
            return MavResult.DENIED, []
        if command == MavCmd.NAV_TAKEOFF:
            z = p[6] - self.frame.alt0 if math.isfinite(p[6]) else None
            if z is not None and not abs(z) <= MAX_ALTITUDE:
                return MavResult.DENIED, []
            return ap.takeoff(k, z), []
        if command == MavCmd.NAV_LAND:
            return ap.land(k), []
        if command == MavCmd.NAV_RETURN_TO_LAUNCH:
            return ap.set_mode(k, Mode.RTL), []
        if command == MavCmd.DO_SET_MODE:
            base = _int_param(p[0])
            if base is None or not base & MavModeFlag.CUSTOM_MODE_ENABLED:
                return MavResult.DENIED, []
            px4 = mode_from_main_sub(p[1], p[2])
            mode = mode_of(px4) if px4 is not None else None
            if mode is None:
                self.notify(k, MavSeverity.WARNING, "Mode not supported by the simulator")
                return MavResult.DENIED, []
            return ap.set_mode(k, mode), []
        if command == MavCmd.MISSION_START:
            first = _int_param(p[0])
            if first is not None and first > 0 and not self.missions.set_current(k, first):
                return MavResult.DENIED, []
            return ap.set_mode(k, Mode.MISSION), []
        if command == MavCmd.DO_SET_MISSION_CURRENT:
            seq = _int_param(p[0])
            ok = seq is not None and self.missions.set_current(k, seq)
            return (MavResult.ACCEPTED if ok else MavResult.DENIED), []
        if command == MavCmd.DO_CHANGE_SPEED:
            return ap.change_speed(k, p[1]), []
        if command == MavCmd.SET_MESSAGE_INTERVAL:
            mid = _int_param(p[0])
            if mid is None or not 0 <= mid <= _UINT16_MAX:
                return MavResult.DENIED, []
            return self.telemetry.set_interval(k, mid, p[1]), []
        if command == MavCmd.GET_MESSAGE_INTERVAL:
            mid = _int_param(p[0])
            if mid is None or not 0 <= mid <= _UINT16_MAX:  # MESSAGE_INTERVAL.message_id
                return MavResult.DENIED, []
            iv = self.telemetry.get_interval_us(k, mid)
            return MavResult.ACCEPTED, [MessageInterval(message_id=mid, interval_us=iv)]
        if command == MavCmd.REQUEST_MESSAGE:
            mid = _int_param(p[0])
            msg = self.requested(k, mid) if mid is not None else None
            if msg is None:
                return MavResult.DENIED, []
            return MavResult.ACCEPTED, [msg]
        if command == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] != 1.0:
                return MavResult.DENIED, []
            return MavResult.ACCEPTED, [self.autopilot_version(k)]
        return MavResult.UNSUPPORTED, []

    def requested(self, k: int, msgid: int) -> Reply | None:
        """The message MAV_CMD_REQUEST_MESSAGE asks for, or None if not available."""
        if msgid == AutopilotVersion.msg_id:
            return self.autopilot_version(k)
        return self.telemetry.one(k, msgid, self.seq)

    def autopilot_version(self, k: int) -> AutopilotVersion:
        sysid = int(self.sysids[k])
        return AutopilotVersion(
            capabilities=CAPABILITIES,
            flight_sw_version=FLIGHT_SW_VERSION,
            middleware_sw_version=FLIGHT_SW_VERSION,
            uid=0x5349_4D00_0000_0000 | sysid,  # "SIM" + sysid: unique per vehicle
        )

    # -- setpoints -----------------------------------------------------------------------
    def _refuse(self, k: int, why: str) -> list[Reply]:
        self.counts[k, Counter.REFUSED] += 1
        self.rejections.add(k, "setpoint_refused")
        t = self.now()
        if t - self._refused_at[k] >= 1.0:
            self._refused_at[k] = t
            self.notify(k, MavSeverity.WARNING, f"Setpoint refused: {why}"[:50])
        return []

    @staticmethod
    def _implausible(
        kind: SpKind, pos: np.ndarray | list[float], vel: np.ndarray | list[float]
    ) -> str | None:
        """Why the used fields of an ENU setpoint are out of any plausible range, or None."""
        if kind in _USES_POS and not (abs(pos[0]) <= MAX_POSITION and abs(pos[1]) <= MAX_POSITION):
            return "position out of range"
        if (kind in _USES_POS or kind == SpKind.VELOCITY_ALTITUDE) and not abs(
            pos[2]
        ) <= MAX_ALTITUDE:
            return "altitude out of range"
        if kind in _USES_VEL and not (abs(vel[0]) <= MAX_SPEED and abs(vel[1]) <= MAX_SPEED):
            return "velocity out of range"
        if kind in (SpKind.VELOCITY, SpKind.POSITION_VELOCITY) and not abs(vel[2]) <= MAX_SPEED:
            return "velocity out of range"
        return None

    def _kind(self, type_mask: int) -> SpKind | None:
        sk = classify_type_mask(type_mask)
        return _KIND[sk] if sk is not None else None

    def _setpoint_local(self, k: int, msg: Message) -> list[Reply]:  # noqa: PLR0911
        assert isinstance(msg, SetPositionTargetLocalNed)
        kind = self._kind(msg.type_mask)
        if kind is None:
            return self._refuse(k, f"type_mask 0x{msg.type_mask:X}")
        frame = msg.coordinate_frame
        if frame not in _LOCAL_FRAMES:
            return self._refuse(k, f"frame {frame}")
        pos_ned = (msg.x, msg.y, msg.z)
        vel_ned = (msg.vx, msg.vy, msg.vz)
        if kind in _USES_POS and not _finite(*pos_ned):
            return self._refuse(k, "position not finite")
        if kind in _USES_VEL and not _finite(msg.vx, msg.vy):
            return self._refuse(k, "velocity not finite")
        if kind in (SpKind.VELOCITY, SpKind.POSITION_VELOCITY) and not _finite(msg.vz):
            return self._refuse(k, "velocity not finite")
        if kind == SpKind.VELOCITY_ALTITUDE and not _finite(msg.z):
            return self._refuse(k, "altitude not finite")
        f = self.fleet
        if frame in (MavFrame.BODY_NED, MavFrame.BODY_OFFSET_NED):
            c, s = math.cos(float(f.yaw[k])), math.sin(float(f.yaw[k]))
            pos_ned = (c * msg.x - s * msg.y, s * msg.x + c * msg.y, msg.z)
            vel_ned = (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz)
        # NED -> ENU on plain floats (np.nan_to_num and protocol.geo.ned_to_enu, element by
        # element: the same numbers at a tenth of the cost, once per setpoint)
        ox, oy, oz = (f.home[k] if frame == MavFrame.LOCAL_NED else f.state[k, 0:3]).tolist()
        n, e, d = map(_nan_to_num, pos_ned)
        pos = [ox + e, oy + n, oz - d]
        if kind == SpKind.VELOCITY_ALTITUDE:
            # z is an altitude in the vehicle's local frame (relative to home), even in
            # the offset/body frames where x and y would be relative.
            pos[2] = float(f.home[k, 2] if frame == MavFrame.LOCAL_NED else f.state[k, 2]) - msg.z
        vn, ve, vd = map(_nan_to_num, vel_ned)
        vel = [ve, vn, -vd]
        why = self._implausible(kind, pos, vel)
        if why is not None:
            return self._refuse(k, why)
        yaw = msg.yaw if yaw_used(msg.type_mask) and _finite(msg.yaw) else math.nan
        self.ap.apply_setpoint(k, Setpoint(kind, tuple(pos), tuple(vel), yaw))
        return []

    def setpoints_local_ned(
        self, idx: np.ndarray, rec: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The SET_POSITION_TARGET_LOCAL_NED payloads ``rec`` (m,) (a structured array in
        the wire layout, :func:`protocol.framebatch.payload_rows`) for the distinct
        vehicles ``idx``, checked at once as :meth:`_setpoint_local` checks one: returns
        ``(plain, kind, pos, vel, yaw)``, ``plain`` (m,) True where the setpoint is in
        LOCAL_NED, addressed to component 0 or 1 and would be accepted, its kind, ENU
        position (m, 3) and velocity (m, 3) and yaw (NED rad or NaN) as
        :meth:`_setpoint_local` would store them. Anything else (another frame, a
        refusal, component) is not ``plain``: it takes :meth:`handle` one by one."""
        m = rec.shape[0]
        masks, inv = np.unique(rec["type_mask"], return_inverse=True)
        kinds = [self._kind(int(q)) for q in masks.tolist()]
        yaws = [yaw_used(int(q)) for q in masks.tolist()]
        # x, y, z, vx, vy, vz are six float32 in a row on the wire (offsets 4..27)
        raw = rec.view(np.uint8).reshape(m, rec.dtype.itemsize)[:, 4:28]
        v6 = np.ascontiguousarray(raw).view("<f4").astype(np.float64)
        ok = (rec["coordinate_frame"] == _LOCAL_NED) & (rec["target_component"] <= 1)
        if masks.size == 1:  # one type_mask (a service's batch): the kind's checks only
            q = kinds[0]
            kind = np.full(m, 0 if q is None else int(q), dtype=np.int64)
            yaw_on: np.ndarray | bool = yaws[0]
            if q is None:
                ok[:] = False
            uses_pos = q in _USES_POS
            vel_alt = q == SpKind.VELOCITY_ALTITUDE
            uses_vz = q in (SpKind.VELOCITY, SpKind.POSITION_VELOCITY)
            if not np.isfinite(v6).all():
                fin = np.isfinite(v6)
                if uses_pos:
                    ok &= fin[:, 0] & fin[:, 1] & fin[:, 2]
                if uses_vz or vel_alt:
                    ok &= fin[:, 3] & fin[:, 4]
                if uses_vz:
                    ok &= fin[:, 5]
                if vel_alt:
                    ok &= fin[:, 2]
                v6 = np.nan_to_num(v6)
            pos, vel = self._enu(idx, v6)
            if uses_pos:
                ok &= (np.abs(pos[:, 0]) <= MAX_POSITION) & (np.abs(pos[:, 1]) <= MAX_POSITION)
            if uses_pos or vel_alt:
                ok &= np.abs(pos[:, 2]) <= MAX_ALTITUDE
            if uses_vz or vel_alt:
                ok &= (np.abs(vel[:, 0]) <= MAX_SPEED) & (np.abs(vel[:, 1]) <= MAX_SPEED)
            if uses_vz:
                ok &= np.abs(vel[:, 2]) <= MAX_SPEED
        else:
            kind = np.array([0 if q is None else int(q) for q in kinds], dtype=np.int64)[inv]
            yaw_on = np.array(yaws, dtype=bool)[inv]
            ok &= kind != 0
            a_pos_ = (kind == _POSITION) | (kind == _POSITION_VELOCITY)
            a_alt = kind == _VELOCITY_ALTITUDE
            a_vz = (kind == _VELOCITY) | (kind == _POSITION_VELOCITY)
            a_vel = a_vz | a_alt
            fin = np.isfinite(v6)
            ok &= ~a_pos_ | (fin[:, 0] & fin[:, 1] & fin[:, 2])
            ok &= ~a_vel | (fin[:, 3] & fin[:, 4])
            ok &= ~a_vz | fin[:, 5]
            ok &= ~a_alt | fin[:, 2]
            pos, vel = self._enu(idx, np.nan_to_num(v6))
            ap, av = np.abs(pos), np.abs(vel)
            ok &= ~a_pos_ | ((ap[:, 0] <= MAX_POSITION) & (ap[:, 1] <= MAX_POSITION))
            ok &= ~(a_pos_ | a_alt) | (ap[:, 2] <= MAX_ALTITUDE)
            ok &= ~a_vel | ((av[:, 0] <= MAX_SPEED) & (av[:, 1] <= MAX_SPEED))
            ok &= ~a_vz | (av[:, 2] <= MAX_SPEED)
        yaw_in = rec["yaw"].astype(np.float64)
        if yaw_on is False:
            yaw = np.full(m, np.nan)
        else:
            yaw = np.where(yaw_on & np.isfinite(yaw_in), yaw_in, np.nan)
        return ok, kind, pos, vel, yaw

    def _enu(self, idx: np.ndarray, v6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ENU position and velocity (m, 3) of LOCAL_NED setpoints ``v6`` (m, 6: x, y, z,
        vx, vy, vz, NaN/inf already mapped as :func:`_nan_to_num` maps them) about the
        vehicles' homes. z is ``home - z`` for every kind: a VELOCITY_ALTITUDE's z is an
        altitude relative to home in LOCAL_NED (and finite whenever it is accepted)."""
        home = self.fleet.home[idx]
        pos = np.empty((v6.shape[0], 3))
        pos[:, 0] = home[:, 0] + v6[:, 1]
        pos[:, 1] = home[:, 1] + v6[:, 0]
        pos[:, 2] = home[:, 2] - v6[:, 2]
        vel = np.empty((v6.shape[0], 3))
        vel[:, 0] = v6[:, 4]
        vel[:, 1] = v6[:, 3]
        vel[:, 2] = -v6[:, 5]
        return pos, vel

    def _setpoint_global(self, k: int, msg: Message) -> list[Reply]:  # noqa: PLR0911
        assert isinstance(msg, SetPositionTargetGlobalInt)
        kind = self._kind(msg.type_mask)
        if kind is None:
            return self._refuse(k, f"type_mask 0x{msg.type_mask:X}")
        frame = msg.coordinate_frame
        if frame not in _GLOBAL_FRAMES:
            return self._refuse(k, f"frame {frame}")
        if kind in _USES_POS and not (_finite(msg.alt) and abs(msg.lat_int) <= 900_000_000):
            return self._refuse(k, "position invalid")
        if kind in _USES_VEL and not _finite(msg.vx, msg.vy):
            return self._refuse(k, "velocity not finite")
        if kind in (SpKind.VELOCITY, SpKind.POSITION_VELOCITY) and not _finite(msg.vz):
            return self._refuse(k, "velocity not finite")
        if kind == SpKind.VELOCITY_ALTITUDE and not _finite(msg.alt):
            return self._refuse(k, "altitude not finite")
        f = self.fleet
        pos = f.state[k, 0:3].copy()
        if kind in _USES_POS:
            pos[0:2] = self.frame.to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, self.frame.alt0)[
                0:2
            ]
        if kind in _USES_POS or kind == SpKind.VELOCITY_ALTITUDE:
            pos[2] = f.home[k, 2] + msg.alt if frame in _RELATIVE else msg.alt - self.frame.alt0
        vel = ned_to_enu(np.nan_to_num(np.array((msg.vx, msg.vy, msg.vz))))
        why = self._implausible(kind, pos, vel)
        if why is not None:
            return self._refuse(k, why)
        yaw = msg.yaw if yaw_used(msg.type_mask) and _finite(msg.yaw) else math.nan
        self.ap.apply_setpoint(k, Setpoint(kind, tuple(pos), tuple(vel), yaw))
        return []

    # -- parameters ----------------------------------------------------------------------
    def param_value(self, k: int, name: str) -> ParamValue:
        pt = self.params
        return ParamValue(
            param_id=name,
            param_value=pt.wire_value(k, name),
            param_type=int(pt.by_name[name].type),
            param_count=len(pt),
            param_index=pt.index[name],
        )

    def _param_list(self, k: int, msg: Message) -> list[Reply]:
        return [self.param_value(k, s.name) for s in self.params.specs]

    def _param_read(self, k: int, msg: Message) -> list[Reply]:
        assert isinstance(msg, ParamRequestRead)
        pt = self.params
        to = (msg.src_system, msg.src_component)
        if msg.param_index >= 0:
            if msg.param_index >= len(pt):
                self.rejections.add(k, "param_refused")
                return [param_error(to, "", msg.param_index, MavParamError.DOES_NOT_EXIST)]
            return [self.param_value(k, pt.specs[msg.param_index].name)]
        if msg.param_id not in pt.by_name:
            self.rejections.add(k, "param_refused")
            return [param_error(to, msg.param_id, -1, MavParamError.DOES_NOT_EXIST)]
        return [self.param_value(k, msg.param_id)]

    def _param_set(self, k: int, msg: Message) -> list[Reply]:
        """PARAM_SET: the new PARAM_VALUE, or PARAM_ERROR and the unchanged PARAM_VALUE."""
        assert isinstance(msg, ParamSet)
        pt = self.params
        to = (msg.src_system, msg.src_component)
        spec = pt.by_name.get(msg.param_id)
        if spec is None:
            self.rejections.add(k, "param_refused")
            return [param_error(to, msg.param_id, -1, MavParamError.DOES_NOT_EXIST)]
        value = wire_to_value(spec.type, msg.param_value)
        refusal = pt.check(k, msg.param_id, value)
        if refusal is None:
            why = pt.set(k, msg.param_id, value)
            assert why is None, why
            return [self.param_value(k, msg.param_id)]
        self.rejections.add(k, "param_refused")
        t = self.now()
        if t - self._param_refused_at[k] >= 1.0:  # a flood of refusals is not a log flood
            self._param_refused_at[k] = t
            self.notify(k, MavSeverity.WARNING, f"Param refused: {refusal.why}"[:50])
        return [
            param_error(to, msg.param_id, pt.index[msg.param_id], refusal.error),
            self.param_value(k, msg.param_id),
        ]

    # -- misc ----------------------------------------------------------------------------
    def _timesync(self, k: int, msg: Message) -> list[Reply]:
        assert isinstance(msg, Timesync)
        if msg.tc1 != 0:
            return []  # an answer to a request we did not send
        return [Timesync(tc1=round(self.clock_reading() * 1e9), ts1=msg.ts1)]

    def _ping(self, k: int, msg: Message) -> list[Reply]:
        assert isinstance(msg, Ping)
        if msg.target_system != 0 or msg.target_component != 0:
            return []  # a ping reply
        return [Ping(msg.time_usec, msg.seq, msg.src_system, msg.src_component)]

    def _set_mode(self, k: int, msg: Message) -> list[Reply]:
        assert isinstance(msg, SetMode)
        if msg.target_system != int(self.sysids[k]):
            return []
        if not msg.base_mode & MavModeFlag.CUSTOM_MODE_ENABLED:
            return []
        px4 = decode_custom_mode(msg.custom_mode)
        mode = mode_of(px4) if px4 is not None else None
        if mode is not None:
            self.ap.set_mode(k, mode)
        return []

    def _mission(self, k: int, msg: Message) -> list[Reply]:
        return list(self.missions.handle(k, msg))
