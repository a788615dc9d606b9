"""Per-vehicle autopilot logic: modes, commands, offboard and its failsafe, PX4-style.

The fleet holds the state as arrays; this module decides, vehicle by vehicle and only
when something happens (a command, a setpoint, an event of the step), which guidance law
and targets each vehicle flies. All times are sim time (s); positions are the fleet's
ENU frame (m).

PX4 behaviours reproduced (see ``docs/sitl.md``):

* OFFBOARD can be entered only while setpoints are fresh (one received within
  COM_OF_LOSS_T); when they stop for longer than COM_OF_LOSS_T the vehicle fails safe
  to HOLD (a multicopter holds position, a fixed-wing loiters) and says so in a
  STATUSTEXT.
* takeoff climbs to MIS_TAKEOFF_ALT above home (or the AMSL altitude in param 7) and
  then reports HOLD; land descends at MPC_LAND_SPEED, and the vehicle disarms
  COM_DISARM_LAND s after touchdown (and COM_DISARM_PRFLT s after arming if it never
  took off).
* disarming in the air is refused unless forced (param 2 = 21196).
* every command is idempotent: asking for the state the vehicle is already in succeeds
  without side effects (a repeated HOLD does not move the hold point).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protocol.enums import MavResult, MavSeverity
from vehicle_sim.fleet import Fleet, StepEvents
from vehicle_sim.missions import MissionExecutor
from vehicle_sim.modes import Guidance, Mode, SpKind

__all__ = ["FORCE_MAGIC", "Autopilot", "Setpoint"]

FORCE_MAGIC = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming."""

Notify = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Setpoint:
    """A validated offboard setpoint in the fleet's ENU frame (m, m/s).

    Fields the kind does not use are ignored; ``yaw`` is NED radians or NaN (unused).
    """

    kind: SpKind
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = math.nan


class Autopilot:
    """Mode logic for every vehicle of a :class:`Fleet`.

    Args:
        fleet: the fleet.
        missions: the mission executor (MISSION mode).
        now: sim-time source, s.
        notify: ``notify(k, severity, text)`` sends vehicle k's STATUSTEXT.
    """

    def __init__(
        self,
        fleet: Fleet,
        missions: MissionExecutor,
        now: Callable[[], float],
        notify: Notify,
    ) -> None:
        self.fleet = fleet
        self.missions = missions
        self.now = now
        self.notify = notify
        self.phase = np.zeros(fleet.n, dtype=np.int8)
        """Sub-phase of multi-phase modes (RTL: 0 return, 1 land/loiter)."""
        missions.bind(self)

    # -- guidance setters (used by the mission executor too) -------------------------
    def hold_here(self, k: int) -> None:
        """Hold at the current position (multicopter) or loiter about it (fixed-wing)."""
        f = self.fleet
        if f.on_ground[k]:
            f.guidance[k] = Guidance.GROUND
            return
        f.guidance[k] = Guidance.HOLD
        if f.can_hover[k]:
            f.target_pos[k] = f.state[k, 0:3]
        else:
            f.target_pos[k] = f.loiter_centre(k)

    def hold_at(self, k: int, point: np.ndarray) -> None:
        """Hold at (multicopter) or loiter about (fixed-wing) an ENU point."""
        f = self.fleet
        f.guidance[k] = Guidance.HOLD if not f.on_ground[k] else Guidance.GROUND
        f.target_pos[k] = point

    def goto(self, k: int, point: np.ndarray, speed: float, accept: float) -> None:
        f = self.fleet
        f.guidance[k] = Guidance.GOTO
        f.target_pos[k] = point
        f.target_speed[k] = speed
        f.accept[k] = accept

    def start_takeoff(self, k: int, z_target: float) -> None:
        f = self.fleet
        f.guidance[k] = Guidance.TAKEOFF
        f.target_pos[k, 0:2] = f.state[k, 0:2]
        f.target_pos[k, 2] = z_target
        f.target_vel[k, 0:2] = f.heading_dir(k)

    def start_landing(self, k: int, xy: np.ndarray | None = None) -> None:
        f = self.fleet
        if f.on_ground[k]:
            f.guidance[k] = Guidance.GROUND
            return
        f.guidance[k] = Guidance.LAND
        f.target_pos[k, 0:2] = f.state[k, 0:2] if xy is None else xy
        f.target_vel[k, 0:2] = f.heading_dir(k)

    # -- modes -------------------------------------------------------------------------
    def mode(self, k: int) -> Mode:
        return Mode(int(self.fleet.mode[k]))

    def set_mode(self, k: int, mode: Mode) -> MavResult:  # noqa: PLR0911 - one branch per mode
        """Switch vehicle k to ``mode`` if its preconditions hold (PX4 semantics)."""
        f = self.fleet
        if int(f.mode[k]) == mode:
            return MavResult.ACCEPTED
        if mode == Mode.OFFBOARD:
            if not self.setpoint_fresh(k):
                self.notify(k, MavSeverity.WARNING, "Offboard denied: no setpoint stream")
                return MavResult.DENIED
            f.mode[k] = Mode.OFFBOARD
            f.guidance[k] = Guidance.OFFBOARD
            return MavResult.ACCEPTED
        if mode == Mode.HOLD:
            f.mode[k] = Mode.HOLD
            self.hold_here(k)
            return MavResult.ACCEPTED
        if mode == Mode.POSCTL:
            f.mode[k] = Mode.POSCTL
            if f.can_hover[k] or f.on_ground[k]:
                self.hold_here(k)
            else:
                f.guidance[k] = Guidance.CRUISE
                f.target_vel[k] = (*f.state[k, 3:5], 0.0)
            return MavResult.ACCEPTED
        if mode == Mode.TAKEOFF:
            return self.takeoff(k, None)
        if mode == Mode.LAND:
            return self.land(k)
        if mode == Mode.MISSION:
            if not self.missions.has_mission(k):
                self.notify(k, MavSeverity.WARNING, "Mission denied: no mission")
                return MavResult.DENIED
            f.mode[k] = Mode.MISSION
            if f.armed[k]:
                self.missions.start(k)
            else:
                f.guidance[k] = Guidance.GROUND if f.on_ground[k] else f.guidance[k]
            return MavResult.ACCEPTED
        if mode == Mode.RTL:
            if f.on_ground[k]:
                return MavResult.DENIED
            f.mode[k] = Mode.RTL
            self.phase[k] = 0
            p = f.params.values
            z = max(float(f.state[k, 2]), float(f.ground_z[k] + p["RTL_RETURN_ALT"][k]))
            home = np.array([f.home[k, 0], f.home[k, 1], z])
            self.goto(k, home, float(p["MPC_XY_CRUISE"][k]), float(p["NAV_ACC_RAD"][k]))
            return MavResult.ACCEPTED
        return MavResult.DENIED  # pragma: no cover - every Mode is handled above

    # -- commands ----------------------------------------------------------------------
    def arm(self, k: int, force: bool = False) -> MavResult:
        f = self.fleet
        if f.armed[k]:
            return MavResult.ACCEPTED
        f.armed[k] = True
        f.flown[k] = not f.on_ground[k]
        f.ground_since[k] = self.now()
        if f.mode[k] == Mode.MISSION and self.missions.has_mission(k):
            self.missions.start(k)
        elif f.mode[k] == Mode.OFFBOARD:
            f.guidance[k] = Guidance.OFFBOARD  # lifts off once the setpoint asks for it
        return MavResult.ACCEPTED

    def disarm(self, k: int, force: bool = False) -> MavResult:
        f = self.fleet
        if not f.armed[k]:
            return MavResult.ACCEPTED
        if not f.on_ground[k] and not force:
            self.notify(k, MavSeverity.CRITICAL, "Disarm denied: not landed")
            return MavResult.DENIED
        f.armed[k] = False
        f.guidance[k] = Guidance.GROUND
        return MavResult.ACCEPTED

    def takeoff(self, k: int, alt_amsl_z: float | None) -> MavResult:
        """Take off to ``alt_amsl_z`` (fleet-frame z) or MIS_TAKEOFF_ALT above home."""
        f = self.fleet
        if not f.armed[k]:
            self.notify(k, MavSeverity.CRITICAL, "Takeoff denied: disarmed")
            return MavResult.DENIED
        if f.mode[k] == Mode.TAKEOFF:
            return MavResult.ACCEPTED
        z = (
            float(f.ground_z[k] + f.params.values["MIS_TAKEOFF_ALT"][k])
            if alt_amsl_z is None
            else alt_amsl_z
        )
        f.mode[k] = Mode.TAKEOFF
        self.start_takeoff(k, z)
        return MavResult.ACCEPTED

    def land(self, k: int) -> MavResult:
        f = self.fleet
        if f.mode[k] == Mode.LAND:
            return MavResult.ACCEPTED
        f.mode[k] = Mode.LAND
        self.start_landing(k)
        return MavResult.ACCEPTED

    def change_speed(self, k: int, speed: float) -> MavResult:
        """DO_CHANGE_SPEED: the cruise speed of missions, returns and loiters (m/s).

        Capped at SIM_V_MAX; DENIED (nothing changed) if not finite or outside
        MPC_XY_CRUISE's range.
        """
        if not (math.isfinite(speed) and speed > 0):
            return MavResult.DENIED
        f = self.fleet
        p = f.params
        speed = min(speed, float(p.values["SIM_V_MAX"][k]))
        if p.set(k, "MPC_XY_CRUISE", speed) is not None:
            return MavResult.DENIED
        if f.guidance[k] == Guidance.GOTO:
            f.target_speed[k] = speed
        return MavResult.ACCEPTED

    # -- offboard ------------------------------------------------------------------------
    def setpoint_fresh(self, k: int) -> bool:
        f = self.fleet
        age = self.now() - f.sp_time[k]
        return bool(f.sp_kind[k] != SpKind.NONE and age <= f.params.values["COM_OF_LOSS_T"][k])

    def apply_setpoint(self, k: int, sp: Setpoint) -> None:
        """Store a setpoint: used from the next physics step on (zero-order hold)."""
        f = self.fleet
        f.sp_kind[k] = sp.kind
        f.sp_pos[k] = sp.pos
        f.sp_vel[k] = sp.vel
        f.sp_time[k] = self.now()
        if math.isfinite(sp.yaw) and f.mode[k] == Mode.OFFBOARD:
            f.yaw_target[k] = sp.yaw

    def apply_setpoints(
        self, idx: np.ndarray, kind: np.ndarray, pos: np.ndarray, vel: np.ndarray, yaw: np.ndarray
    ) -> None:
        """:meth:`apply_setpoint` for the distinct vehicles ``idx`` at once: ``kind`` (m,)
        SpKind values, ``pos`` / ``vel`` (m, 3) ENU m and m/s, ``yaw`` (m,) NED rad or NaN."""
        f = self.fleet
        f.sp_kind[idx] = kind
        f.sp_pos[idx] = pos
        f.sp_vel[idx] = vel
        f.sp_time[idx] = self.now()
        turn = np.isfinite(yaw) & (f.mode[idx] == Mode.OFFBOARD)
        f.yaw_target[idx[turn]] = yaw[turn]

    # -- step hooks ----------------------------------------------------------------------
    def before_step(self, t: float) -> None:
        """Failsafes and timers due at time t, applied before the step integrates."""
        f = self.fleet
        for k in f.offboard_lost(t).tolist():
            f.mode[k] = Mode.HOLD
            self.hold_here(k)
            what = "holding position" if f.can_hover[k] else "loitering"
            self.notify(k, MavSeverity.WARNING, f"Failsafe: offboard signal lost, {what}")
        for k in f.holds_done(t).tolist():
            f.hold_until[k] = np.inf
            if f.mode[k] == Mode.MISSION:
                self.missions.advance(k)
        for k in f.auto_disarm_due(t).tolist():
            f.armed[k] = False
            f.guidance[k] = Guidance.GROUND
            self.notify(k, MavSeverity.INFO, "Disarmed by auto-disarm")

    def after_step(self, t: float, ev: StepEvents) -> None:
        """React to what the step at time t (now t + dt) produced."""
        f = self.fleet
        for k in ev.touchdown.tolist():
            self.notify(k, MavSeverity.INFO, "Landing detected")
            if f.mode[k] == Mode.MISSION:
                self.missions.landed(k)
            elif f.mode[k] != Mode.OFFBOARD:  # offboard may ask to climb again at once
                f.guidance[k] = Guidance.GROUND
        for k in ev.takeoff_done.tolist():
            if f.mode[k] == Mode.TAKEOFF:
                f.mode[k] = Mode.HOLD
                if f.can_hover[k]:
                    self.hold_at(k, f.target_pos[k].copy())
                else:
                    self.hold_here(k)
                self.notify(k, MavSeverity.INFO, "Takeoff complete")
            elif f.mode[k] == Mode.MISSION:
                self.missions.reached(k)
        for k in ev.reached.tolist():
            if f.mode[k] == Mode.MISSION:
                self.missions.reached(k)
            elif f.mode[k] == Mode.RTL and self.phase[k] == 0:
                self.phase[k] = 1
                if f.can_hover[k]:
                    self.start_landing(k, f.home[k, 0:2].copy())
                else:
                    self.hold_at(k, f.target_pos[k].copy())
