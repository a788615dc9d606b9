"""The ArduPilot personality of a simulated vehicle: Copter or Plane, by the fleet's profile.

A vehicle started with ``autopilot: ardupilot`` flies the same Eq. 5 plant as a PX4 one
and speaks ArduPilot where ArduPilot differs from PX4 (docs/sitl.md, "ArduPilot
vehicles", cites the ArduPilot pages each rule follows):

* HEARTBEAT ``autopilot`` MAV_AUTOPILOT_ARDUPILOTMEGA, ``custom_mode`` ArduPilot's mode
  number (:mod:`protocol.ardupilot`); DO_SET_MODE and SET_MODE take that number, an
  unknown one is FAILED ("Mode change failed") as ArduPilot answers it.
* GUIDED is entered at any time (PX4's OFFBOARD needs a setpoint stream first). Entering
  it, a Copter stops (velocity target zero) and a Plane loiters about where it is.
* Copter GUIDED takes SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as ArduCopter does:
  only in GUIDED (otherwise ignored), position, velocity and acceleration each all three
  axes or none (a mask with one position bit set means "no position"); the supported
  combinations are position, velocity, position + velocity; any other (PX4's
  velocity + altitude 0xDE3 among them) stops the vehicle. GUID_TIMEOUT s without a new
  setpoint also stops it (it stays in GUIDED): ArduCopter's guided timeout.
* Plane GUIDED takes MAV_CMD_GUIDED_CHANGE_SPEED / _HEADING / _ALTITUDE (ArduPlane 4.5+,
  COMMAND_INT, or COMMAND_LONG with the altitude in param7): FAILED outside GUIDED,
  DENIED for a speed outside [AIRSPEED_MIN, AIRSPEED_MAX], a heading outside [0, 360),
  an altitude of 0 or −1 m or an unknown frame. They set the Eq. 5 references directly
  (speed and course → v_c, altitude → z_c): slews (param3) are not modelled, the plant's
  own time constants and limits are the dynamics. ArduPlane has no timeout on them: the
  last speed, heading and altitude are flown until changed or the mode changes.
* PX4's offboard-loss failsafe (COM_OF_LOSS_T) does not apply.
* Parameters under ArduPilot's names and units (:data:`COPTER_PARAMS`,
  :data:`PLANE_PARAMS`), integers C-cast into the float (ArduPilot's encoding, not PX4's
  byte-wise one); the simulator's own SIM_* parameters keep their names.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from protocol.ardupilot import CopterMode, PlaneMode, ardupilot_mode
from protocol.dialect import PLANE_COMMANDS
from protocol.enums import (
    MavAutopilot,
    MavCmd,
    MavFrame,
    MavModeFlag,
    MavParamType,
    MavProtocolCapability,
    MavResult,
    MavSeverity,
)
from protocol.messages import (
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    Message,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetMode,
    SetPositionTargetGlobalInt,
    SetPositionTargetLocalNed,
)
from protocol.setpoint import SetpointKind
from vehicle_sim.mavlink_surface import Counter, MavlinkSurface, param_error
from vehicle_sim.modes import Guidance, Mode, SpKind
from vehicle_sim.params import MavParamError, ParamTable

__all__ = [
    "COPTER_PARAMS",
    "PLANE_PARAMS",
    "ArduParam",
    "ArduPilotPersonality",
    "parse_autopilots",
]

AUTOPILOTS = ("px4", "ardupilot")

FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255
"""AUTOPILOT_VERSION.flight_sw_version: "4.5.7 official" (major, minor, patch, type)."""

CAPABILITIES = int(
    MavProtocolCapability.MISSION_FLOAT
    | MavProtocolCapability.PARAM_FLOAT
    | MavProtocolCapability.MISSION_INT
    | MavProtocolCapability.COMMAND_INT
    | MavProtocolCapability.SET_POSITION_TARGET_LOCAL_NED
    | MavProtocolCapability.SET_POSITION_TARGET_GLOBAL_INT
    | MavProtocolCapability.MAVLINK2
)
"""ArduPilot's AUTOPILOT_VERSION capabilities (no PARAM_ENCODE_BYTEWISE: it C-casts)."""

_COPTER_MODE = {
    Mode.POSCTL: CopterMode.POSHOLD,
    Mode.HOLD: CopterMode.LOITER,
    Mode.TAKEOFF: CopterMode.GUIDED,  # ArduCopter takes off in GUIDED (NAV_TAKEOFF)
    Mode.LAND: CopterMode.LAND,
    Mode.MISSION: CopterMode.AUTO,
    Mode.OFFBOARD: CopterMode.GUIDED,
    Mode.RTL: CopterMode.RTL,
}
_PLANE_MODE = {
    Mode.POSCTL: PlaneMode.CRUISE,
    Mode.HOLD: PlaneMode.LOITER,
    Mode.TAKEOFF: PlaneMode.TAKEOFF,
    Mode.LAND: PlaneMode.AUTO,  # ArduPlane lands in AUTO (a NAV_LAND item)
    Mode.MISSION: PlaneMode.AUTO,
    Mode.OFFBOARD: PlaneMode.GUIDED,
    Mode.RTL: PlaneMode.RTL,
}
_FROM_COPTER = {
    CopterMode.POSHOLD: Mode.POSCTL,
    CopterMode.LOITER: Mode.HOLD,
    CopterMode.LAND: Mode.LAND,
    CopterMode.AUTO: Mode.MISSION,
    CopterMode.GUIDED: Mode.OFFBOARD,
    CopterMode.RTL: Mode.RTL,
}
_FROM_PLANE = {
    PlaneMode.CRUISE: Mode.POSCTL,
    PlaneMode.LOITER: Mode.HOLD,
    PlaneMode.TAKEOFF: Mode.TAKEOFF,
    PlaneMode.AUTO: Mode.MISSION,
    PlaneMode.GUIDED: Mode.OFFBOARD,
    PlaneMode.RTL: Mode.RTL,
}

_POS_IGNORE, _VEL_IGNORE, _ACC_IGNORE = 0x007, 0x038, 0x1C0


@dataclass(frozen=True)
class ArduParam:
    """An ArduPilot parameter: its name, MAVLink type, and either the simulator parameters
    it is (``targets``, wire value = value × ``scale``) or a value of its own
    (``default``, bounds ``min``..``max``)."""

    name: str
    type: MavParamType
    description: str
    targets: tuple[str, ...] = ()
    scale: float = 1.0
    default: float = math.nan
    min: float = -math.inf
    max: float = math.inf
    read_only: bool = False


_R, _I8, _I16 = MavParamType.REAL32, MavParamType.INT8, MavParamType.INT16

COPTER_PARAMS = (
    ArduParam("WPNAV_SPEED", _R, "waypoint horizontal speed, cm/s", ("MPC_XY_CRUISE",), 100.0),
    ArduParam("WPNAV_SPEED_UP", _R, "climb speed, cm/s", ("SIM_VZ_MAX",), 100.0),
    ArduParam("WPNAV_SPEED_DN", _R, "descent speed, cm/s", ("SIM_VZ_MIN",), -100.0),
    ArduParam("WPNAV_ACCEL", _R, "horizontal acceleration, cm/s/s", ("SIM_ACC_MAX",), 100.0),
    ArduParam("WPNAV_RADIUS", _R, "waypoint radius, cm", ("NAV_ACC_RAD",), 100.0),
    ArduParam("LAND_SPEED", _R, "final landing descent rate, cm/s", ("MPC_LAND_SPEED",), 100.0),
    ArduParam("RTL_ALT", _R, "RTL altitude, cm", ("RTL_RETURN_ALT",), 100.0),
    ArduParam("PILOT_TKOFF_ALT", _R, "takeoff altitude, cm", ("MIS_TAKEOFF_ALT",), 100.0),
    ArduParam(
        "DISARM_DELAY",
        _I8,
        "auto-disarm after landing or arming without takeoff, s",
        ("COM_DISARM_LAND", "COM_DISARM_PRFLT"),
    ),
    ArduParam(
        "GUID_TIMEOUT",
        _R,
        "guided mode timeout: no new setpoint for this long stops the vehicle, s",
        default=3.0,
        min=0.1,
        max=5.0,
    ),
    ArduParam("SYSID_THISMAV", _I16, "this vehicle's MAVLink system id", ("MAV_SYS_ID",), 1.0),
)
"""ArduCopter parameters the simulated Copter exposes (Copter 4.5 names and units)."""

PLANE_PARAMS = (
    ArduParam("AIRSPEED_CRUISE", _R, "cruise airspeed, m/s", ("MPC_XY_CRUISE",)),
    ArduParam("AIRSPEED_MIN", _R, "minimum airspeed, m/s", ("SIM_V_MIN",)),
    ArduParam("AIRSPEED_MAX", _R, "maximum airspeed, m/s", ("SIM_V_MAX",)),
    ArduParam("TECS_CLMB_MAX", _R, "maximum climb rate, m/s", ("SIM_VZ_MAX",)),
    ArduParam("TECS_SINK_MAX", _R, "maximum sink rate, m/s", ("SIM_VZ_MIN",), -1.0),
    ArduParam("WP_LOITER_RAD", _R, "loiter radius, m", ("NAV_LOITER_RAD",)),
    ArduParam("WP_RADIUS", _R, "waypoint radius, m", ("NAV_ACC_RAD",)),
    ArduParam("RTL_ALTITUDE", _R, "RTL altitude, m", ("RTL_RETURN_ALT",)),
    ArduParam("TKOFF_ALT", _R, "takeoff altitude, m", ("MIS_TAKEOFF_ALT",)),
    ArduParam("LAND_DISARMDELAY", _I8, "auto-disarm after landing, s", ("COM_DISARM_LAND",)),
    ArduParam("SYSID_THISMAV", _I16, "this vehicle's MAVLink system id", ("MAV_SYS_ID",), 1.0),
)
"""ArduPlane parameters the simulated Plane exposes (Plane 4.5 names and units)."""


def parse_autopilots(spec: str | tuple[str, ...] | None, n: int) -> tuple[str, ...]:
    """Per-vehicle autopilots from ``px4``, ``ardupilot``, ``mixed`` (alternating, PX4
    first) or a comma-separated list of n names; ValueError for anything else."""
    if spec is None or spec == ():
        return ("px4",) * n
    if isinstance(spec, tuple):
        names = spec
    elif spec == "mixed":
        names = tuple(AUTOPILOTS[k % 2] for k in range(n))
    elif "," in spec:
        names = tuple(s.strip() for s in spec.split(","))
    else:
        names = (spec,) * n
    if len(names) != n or any(a not in AUTOPILOTS for a in names):
        raise ValueError(f"autopilots must be px4, ardupilot, mixed or {n} of them, got {spec!r}")
    return names


def _finite(*v: float) -> bool:
    return all(math.isfinite(x) for x in v)


class ArduPilotPersonality:
    """ArduPilot behaviour for the vehicles ``mask`` of a fleet (see the module docstring).

    Args:
        mask: (n,) True for the ArduPilot vehicles.
        can_hover: the fleet's kind (Copter if True, Plane otherwise).
        surface: the fleet's :class:`vehicle_sim.mavlink_surface.MavlinkSurface`, whose
            PX4-compatible handlers serve what ArduPilot does the same way.
    """

    def __init__(self, mask: np.ndarray, can_hover: bool, surface: MavlinkSurface) -> None:
        self.on = np.asarray(mask, dtype=bool).copy()
        self.copter = bool(can_hover)
        self.surface = surface
        self.ap = surface.ap
        self.fleet = surface.fleet
        self.params: ParamTable = surface.params
        self.now: Callable[[], float] = surface.now
        n = len(self.on)
        self.specs = COPTER_PARAMS if self.copter else PLANE_PARAMS
        self.by_name = {p.name: p for p in self.specs}
        self.own = {p.name: np.full(n, p.default) for p in self.specs if not p.targets}
        self.wire_names = [p.name for p in self.specs] + [
            s.name for s in self.params.specs if s.name.startswith("SIM_")
        ]
        self.index = {name: i for i, name in enumerate(self.wire_names)}
        self.mode_numbers = np.array(
            [int((_COPTER_MODE if self.copter else _PLANE_MODE)[m]) for m in Mode], dtype=np.uint32
        )
        self.timed_out = np.zeros(n, dtype=bool)
        self.plane_speed = np.full(n, math.nan)
        self.plane_heading = np.full(n, math.nan)
        self.plane_alt = np.full(n, math.nan)
        self.fleet.px4_failsafe[self.on] = False
        self._handlers: dict[type, Callable[[int, Message], list | None]] = {
            CommandLong: self._command,
            CommandInt: self._command,
            SetMode: self._set_mode_msg,
            SetPositionTargetLocalNed: self._setpoint,
            SetPositionTargetGlobalInt: self._setpoint,
            ParamRequestList: self._param_list,
            ParamRequestRead: self._param_read,
            ParamSet: self._param_set,
        }

    # -- HEARTBEAT ---------------------------------------------------------------------
    def heartbeat(
        self, idx: np.ndarray, mode: np.ndarray, custom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(autopilot, custom_mode) arrays of vehicles ``idx`` in internal modes ``mode``,
        PX4's ``custom`` for the PX4 vehicles."""
        on = self.on[idx]
        autopilot = np.where(on, int(MavAutopilot.ARDUPILOTMEGA), int(MavAutopilot.PX4))
        return autopilot, np.where(on, self.mode_numbers[mode], custom)

    def autopilot_version(self, sysid: int) -> AutopilotVersion:
        return AutopilotVersion(
            capabilities=CAPABILITIES,
            flight_sw_version=FLIGHT_SW_VERSION,
            middleware_sw_version=FLIGHT_SW_VERSION,
            uid=0x5349_4D00_0000_0000 | sysid,
        )

    # -- dispatch ----------------------------------------------------------------------
    def handle(self, k: int, msg: Message) -> list | None:
        """Vehicle k's replies to ``msg`` where ArduPilot differs from PX4; None: the
        PX4-compatible handling applies."""
        h = self._handlers.get(type(msg))
        return h(k, msg) if h is not None else None

    # -- modes -------------------------------------------------------------------------
    def mode_of(self, number: float) -> Mode | None:
        m = ardupilot_mode(number, self.copter)
        if m is None:
            return None
        return (_FROM_COPTER if self.copter else _FROM_PLANE).get(m)  # type: ignore[call-overload]

    def set_mode(self, k: int, number: float) -> MavResult:
        """Switch vehicle k to ArduPilot mode ``number`` (FAILED if it has none such)."""
        mode = self.mode_of(number)
        if mode is None:
            self.surface.notify(k, MavSeverity.WARNING, "Mode change failed")
            return MavResult.FAILED
        f = self.fleet
        if mode != Mode.OFFBOARD:
            return self.ap.set_mode(k, mode)
        if int(f.mode[k]) == Mode.OFFBOARD:
            return MavResult.ACCEPTED
        f.mode[k] = Mode.OFFBOARD
        if self.copter:
            self._stop(k)  # ArduCopter's GUIDED init: velocity target zero
        else:
            self.plane_speed[k] = self.plane_heading[k] = math.nan
            self.plane_alt[k] = float(f.state[k, 2] - f.home[k, 2])
            self.ap.hold_here(k)  # ArduPlane: the guided waypoint is where it is
            f.mode[k] = Mode.OFFBOARD
        return MavResult.ACCEPTED

    def _set_mode_msg(self, k: int, msg: Message) -> list:
        assert isinstance(msg, SetMode)
        if msg.target_system == int(self.surface.sysids[k]) and (
            msg.base_mode & MavModeFlag.CUSTOM_MODE_ENABLED
        ):
            self.set_mode(k, float(msg.custom_mode))
        return []

    # -- commands ----------------------------------------------------------------------
    def _command(self, k: int, msg: Message) -> list | None:
        assert isinstance(msg, CommandInt | CommandLong)
        c = msg.command
        if c == MavCmd.DO_SET_MODE:
            base = msg.param1
            if not (_finite(base) and float(base).is_integer()) or not (
                int(base) & MavModeFlag.CUSTOM_MODE_ENABLED
            ):
                result = MavResult.DENIED
            else:
                result = self.set_mode(k, msg.param2)
        elif c in PLANE_COMMANDS:
            result = MavResult.UNSUPPORTED if self.copter else self._guided_change(k, msg)
        elif c in (MavCmd.REQUEST_AUTOPILOT_CAPABILITIES, MavCmd.REQUEST_MESSAGE) and (
            c == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES or msg.param1 == AutopilotVersion.msg_id
        ):
            ack = self._ack(msg, MavResult.ACCEPTED)
            return [ack, self.autopilot_version(int(self.surface.sysids[k]))]
        else:
            return None
        if result == MavResult.UNSUPPORTED:
            self.surface.rejections.add(k, "command_unsupported")
        elif result != MavResult.ACCEPTED:
            self.surface.rejections.add(k, "command_refused")
        return [self._ack(msg, result)]

    @staticmethod
    def _ack(msg: CommandInt | CommandLong, result: MavResult) -> CommandAck:
        return CommandAck(
            command=msg.command,
            result=int(result),
            target_system=msg.src_system,
            target_component=msg.src_component,
        )

    def _guided_change(self, k: int, msg: CommandInt | CommandLong) -> MavResult:  # noqa: PLR0911
        """ArduPlane's GUIDED_CHANGE_SPEED / _HEADING / _ALTITUDE for vehicle k."""
        f = self.fleet
        if int(f.mode[k]) != Mode.OFFBOARD:
            return MavResult.FAILED
        P = self.params.values
        c = msg.command
        if c == MavCmd.GUIDED_CHANGE_SPEED:
            speed = msg.param2
            if msg.param1 != 0.0 or not _finite(speed):  # airspeed only
                return MavResult.DENIED
            if not P["SIM_V_MIN"][k] <= speed <= P["SIM_V_MAX"][k]:
                return MavResult.DENIED
            self.plane_speed[k] = speed
        elif c == MavCmd.GUIDED_CHANGE_HEADING:
            h = msg.param2
            if msg.param1 not in (0.0, 1.0) or not (_finite(h) and 0.0 <= h < 360.0):
                return MavResult.DENIED
            if not _finite(msg.param3):
                return MavResult.DENIED
            self.plane_heading[k] = h
        else:
            if isinstance(msg, CommandInt):
                alt, frame = msg.z, msg.frame
            else:
                alt, frame = msg.param7, int(MavFrame.GLOBAL_RELATIVE_ALT)
            if not _finite(alt) or alt in (0.0, -1.0) or abs(alt) > 1e4:
                return MavResult.DENIED
            if frame in (MavFrame.GLOBAL, MavFrame.GLOBAL_INT):
                rel = alt - self.surface.frame.alt0 - f.home[k, 2]
            elif frame in (
                MavFrame.GLOBAL_RELATIVE_ALT,
                MavFrame.GLOBAL_RELATIVE_ALT_INT,
                MavFrame.GLOBAL_TERRAIN_ALT,  # flat ground: terrain is home's height
                MavFrame.GLOBAL_TERRAIN_ALT_INT,
            ):
                rel = alt
            else:
                return MavResult.DENIED
            self.plane_alt[k] = rel
        self._plane_refs(k)
        return MavResult.ACCEPTED

    def _plane_refs(self, k: int) -> None:
        """The Eq. 5 references of vehicle k from its guided speed, heading and altitude:
        a course flown at the target (else AIRSPEED_CRUISE) speed once a heading is set;
        till then it keeps loitering, at the target altitude."""
        f = self.fleet
        if math.isnan(self.plane_heading[k]):
            f.target_pos[k, 2] = f.home[k, 2] + self.plane_alt[k]
            return
        speed = self.plane_speed[k]
        if math.isnan(speed):
            speed = float(self.params.values["MPC_XY_CRUISE"][k])
        h = math.radians(float(self.plane_heading[k]))
        f.sp_kind[k] = SpKind.VELOCITY_ALTITUDE
        f.sp_vel[k] = (speed * math.sin(h), speed * math.cos(h), 0.0)
        f.sp_pos[k, 2] = f.home[k, 2] + self.plane_alt[k]
        f.sp_time[k] = self.now()
        f.guidance[k] = Guidance.OFFBOARD

    # -- Copter setpoints ----------------------------------------------------------------
    def _stop(self, k: int) -> None:
        """ArduCopter's ``init(true)`` in GUIDED: velocity target zero (it brakes and
        hovers); the altitude is held where it is."""
        f = self.fleet
        f.sp_kind[k] = SpKind.VELOCITY
        f.sp_vel[k] = 0.0
        f.sp_time[k] = self.now()
        if not f.on_ground[k]:
            f.guidance[k] = Guidance.OFFBOARD

    def _setpoint(self, k: int, msg: Message) -> list:
        assert isinstance(msg, SetPositionTargetLocalNed | SetPositionTargetGlobalInt)
        if int(self.fleet.mode[k]) != Mode.OFFBOARD or not self.copter:
            return []  # ArduCopter: "exit if vehicle is not in Guided mode"; Plane: unmodelled
        m = int(msg.type_mask)
        pos_ign, vel_ign = bool(m & _POS_IGNORE), bool(m & _VEL_IGNORE)
        # acceleration targets are not modelled: refused like the invalid combinations
        if not m & _ACC_IGNORE or (pos_ign and vel_ign):
            self._refused(k)
            self._stop(k)
            return []
        # ArduCopter's reading of the mask: one ignored axis ignores all three
        kind = (
            SetpointKind.VELOCITY
            if pos_ign
            else SetpointKind.POSITION
            if vel_ign
            else SetpointKind.POSITION_VELOCITY
        )
        msg = replace(msg, type_mask=(kind.mask & 0x3FF) | (m & 0xC00))
        before = self.surface.counts[k, Counter.REFUSED]
        if isinstance(msg, SetPositionTargetLocalNed):
            self.surface._setpoint_local(k, msg)
        else:
            self.surface._setpoint_global(k, msg)
        if self.surface.counts[k, Counter.REFUSED] != before:  # not finite, out of range: stop
            self._stop(k)
        else:
            self.timed_out[k] = False
        return []

    def _refused(self, k: int) -> None:
        self.surface.counts[k, Counter.REFUSED] += 1
        self.surface.rejections.add(k, "setpoint_refused")

    # -- step hook ---------------------------------------------------------------------
    def before_step(self, t: float) -> None:
        """Copter: GUID_TIMEOUT s after the last setpoint, stop (and stay in GUIDED)."""
        if not self.copter:
            return
        f = self.fleet
        late = (
            self.on
            & (f.mode == Mode.OFFBOARD)
            & ~self.timed_out
            & (t - f.sp_time > self.own["GUID_TIMEOUT"])
        )
        for k in np.flatnonzero(late).tolist():
            self._stop(k)
            self.timed_out[k] = True

    # -- parameters --------------------------------------------------------------------
    def value(self, k: int, name: str) -> float:
        p = self.by_name.get(name)
        if p is None:
            return self.params.get(k, name)
        if not p.targets:
            return float(self.own[name][k])
        return self.params.get(k, p.targets[0]) * p.scale

    def _ptype(self, name: str) -> int:
        p = self.by_name.get(name)
        return int(p.type if p is not None else self.params.by_name[name].type)

    def param_value(self, k: int, name: str) -> ParamValue:
        return ParamValue(
            param_id=name,
            param_value=float(self.value(k, name)),  # C-cast, ArduPilot's encoding
            param_type=self._ptype(name),
            param_count=len(self.wire_names),
            param_index=self.index[name],
        )

    def _param_list(self, k: int, msg: Message) -> list:
        return [self.param_value(k, name) for name in self.wire_names]

    def _param_read(self, k: int, msg: Message) -> list:
        assert isinstance(msg, ParamRequestRead)
        to = (msg.src_system, msg.src_component)
        if msg.param_index >= 0:
            if msg.param_index >= len(self.wire_names):
                self.surface.rejections.add(k, "param_refused")
                return [param_error(to, "", msg.param_index, MavParamError.DOES_NOT_EXIST)]
            return [self.param_value(k, self.wire_names[msg.param_index])]
        if msg.param_id not in self.index:
            self.surface.rejections.add(k, "param_refused")
            return [param_error(to, msg.param_id, -1, MavParamError.DOES_NOT_EXIST)]
        return [self.param_value(k, msg.param_id)]

    def _param_set(self, k: int, msg: Message) -> list:
        """PARAM_SET: the new PARAM_VALUE, or (refused) PARAM_ERROR and the old value."""
        assert isinstance(msg, ParamSet)
        to = (msg.src_system, msg.src_component)
        name = msg.param_id
        if name not in self.index:
            self.surface.rejections.add(k, "param_refused")
            return [param_error(to, name, -1, MavParamError.DOES_NOT_EXIST)]
        why = self._set(k, name, float(msg.param_value))
        if why is None:
            return [self.param_value(k, name)]
        self.surface.rejections.add(k, "param_refused")
        return [param_error(to, name, self.index[name], why), self.param_value(k, name)]

    def _set(self, k: int, name: str, wire: float) -> MavParamError | None:  # noqa: PLR0911
        p = self.by_name.get(name)
        if not math.isfinite(wire):
            return MavParamError.VALUE_OUT_OF_RANGE
        if p is None:  # a SIM_* parameter
            r = self.params.check(k, name, wire)
            if r is None:
                self.params.set(k, name, wire)
                return None
            return r.error
        if p.read_only or (p.targets and self.params.by_name[p.targets[0]].read_only):
            return MavParamError.READ_ONLY
        if p.type != MavParamType.REAL32 and not float(wire).is_integer():
            return MavParamError.VALUE_OUT_OF_RANGE
        if not p.targets:
            if not p.min <= wire <= p.max:
                return MavParamError.VALUE_OUT_OF_RANGE
            self.own[name][k] = wire
            return None
        value = wire / p.scale
        for t in p.targets:
            r = self.params.check(k, t, value)
            if r is not None:
                return r.error
        for t in p.targets:
            self.params.set(k, t, value)
        return None
