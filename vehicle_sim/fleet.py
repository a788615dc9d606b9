"""The fleet: per-vehicle state as arrays and one vectorised physics step.

Frame: the fleet's ENU frame about the fleet origin (x east, y north, z up, metres),
the same frame as the mission's initial states. ``state`` is (n, 6) = x, y, z, v_x, v_y,
v_z. Each :meth:`Fleet.integrate` computes the autopilot references (v_xc, v_yc, z_c) of
every vehicle from its guidance law and targets, applies the limits, and advances the
whole fleet with **one** call of :func:`gcs.core.model.step` (Eq. 5, exact under
zero-order hold). Setpoints written into ``sp_*`` between steps are therefore applied
at the next step and held until replaced.

Mode logic (which guidance, which targets) lives in :mod:`vehicle_sim.autopilot`; this
module only detects the events the autopilot reacts to (returned as index arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.core import model
from vehicle_sim import guidance as gd
from vehicle_sim.modes import Guidance, Mode, SpKind
from vehicle_sim.params import ParamTable

__all__ = ["Fleet", "StepEvents"]

_NG = len(Guidance)
_EMPTY = np.zeros(0, dtype=np.int64)
# Plain ints: enum attribute access is too slow for the per-step hot path.
_GROUND, _HOLD, _CRUISE, _TAKEOFF, _LAND, _GOTO, _OFFBOARD = (int(g) for g in Guidance)
_SP_VEL, _SP_POS, _SP_POSVEL, _SP_VELALT = (
    int(SpKind.VELOCITY),
    int(SpKind.POSITION),
    int(SpKind.POSITION_VELOCITY),
    int(SpKind.VELOCITY_ALTITUDE),
)
_M_OFFBOARD = int(Mode.OFFBOARD)
_LIFTOFF_MARGIN = 0.05  # m: z_c this far above the ground releases a vehicle
_YAW_RATE = np.radians(60.0)  # rad/s, multicopter yaw slew


@dataclass(frozen=True)
class StepEvents:
    """Vehicles (indices) for which something happened during the step just taken."""

    takeoff_done: np.ndarray
    touchdown: np.ndarray
    reached: np.ndarray


def _idx(mask: np.ndarray) -> np.ndarray:
    return np.flatnonzero(mask)


class Fleet:
    """State of n vehicles and their vectorised step (see the module docstring).

    Args:
        params: the fleet's parameter table (limits and time constants are read live).
        dt: physics step, s.
        can_hover: (n,) or scalar; False for fixed-wing.
        home: (n, 3) ENU home positions (on the ground).
        state: (n, 6) initial state.
        on_ground: (n,) initially landed.
        armed: (n,) initially armed.
    """

    def __init__(
        self,
        *,
        params: ParamTable,
        dt: float,
        can_hover: np.ndarray | bool,
        home: np.ndarray,
        state: np.ndarray,
        on_ground: np.ndarray,
        armed: np.ndarray,
    ) -> None:
        n = params.n
        self.n = n
        self.dt = float(dt)
        self.params = params
        self.can_hover = np.broadcast_to(np.asarray(can_hover, dtype=bool), (n,)).copy()
        self.home = np.array(home, dtype=float).reshape(n, 3)
        self.ground_z = self.home[:, 2].copy()
        self.state = np.array(state, dtype=float).reshape(n, 6)
        self.refs = np.zeros((n, 3))
        self.refs[:, 0:2] = self.state[:, 3:5]
        self.refs[:, 2] = self.state[:, 2]
        self.on_ground = np.array(on_ground, dtype=bool).reshape(n)
        self.armed = np.array(armed, dtype=bool).reshape(n)
        self.flown = ~self.on_ground
        self.mode = np.full(n, Mode.HOLD, dtype=np.int8)
        self.guidance = np.full(n, Guidance.GROUND, dtype=np.int8)
        self.target_pos = self.state[:, 0:3].copy()
        self.target_vel = self.state[:, 3:6].copy()
        self.target_speed = params.array("MPC_XY_CRUISE").copy()
        self.accept = params.array("NAV_ACC_RAD").copy()
        self.sp_kind = np.zeros(n, dtype=np.int8)
        self.sp_pos = np.zeros((n, 3))
        self.sp_vel = np.zeros((n, 3))
        self.sp_time = np.full(n, -np.inf)
        self.px4_failsafe = np.ones(n, dtype=bool)
        """PX4's offboard-loss failsafe applies (False: an ArduPilot vehicle, which has its
        own guided timeout, :mod:`vehicle_sim.ardupilot`)."""
        v = self.state[:, 3:5]
        self.yaw = np.where(np.hypot(v[:, 0], v[:, 1]) > 0.1, np.arctan2(v[:, 0], v[:, 1]), 0.0)
        self.yaw_target = self.yaw.copy()
        self.ground_since = np.zeros(n)
        self.hold_until = np.full(n, np.inf)
        self.rediscretise()

    # -- model -----------------------------------------------------------------------
    def rediscretise(self) -> None:
        """Rebuild the exact Eq. 5 step from the SIM_TAU_* parameters (per vehicle)."""
        p = self.params
        self.disc = model.discretise(
            p.array("SIM_TAU_V"), p.array("SIM_TAU_Z"), p.array("SIM_TAU_ZDOT"), self.dt, self.n
        )

    # -- helpers for the autopilot ---------------------------------------------------
    def speed(self) -> np.ndarray:
        """(n,) horizontal speed, m/s."""
        return np.hypot(self.state[:, 3], self.state[:, 4])

    def heading_dir(self, k: int) -> np.ndarray:
        """Unit (2,) ENU direction of vehicle k's velocity, or of its yaw when slow."""
        v = self.state[k, 3:5]
        s = float(np.hypot(v[0], v[1]))
        if s > 0.1:
            return v / s
        return np.array([np.sin(self.yaw[k]), np.cos(self.yaw[k])])

    def loiter_centre(self, k: int) -> np.ndarray:
        """The centre of a clockwise loiter that vehicle k enters tangentially from here."""
        h = self.heading_dir(k)
        p = self.params
        speed = float(np.clip(p.values["MPC_XY_CRUISE"][k], p.values["SIM_V_MIN"][k], None))
        r = gd.loiter_radius(
            p.values["NAV_LOITER_RAD"][k],
            np.array([speed]),
            p.values["SIM_ACC_MAX"][k],
            p.values["SIM_OMEGA_MAX"][k],
        )[0]
        c = self.state[k, 0:3].copy()
        c[0:2] += r * np.array([h[1], -h[0]])
        return c

    # -- events before a step --------------------------------------------------------
    def offboard_lost(self, t: float) -> np.ndarray:
        """Vehicles in OFFBOARD whose last setpoint is older than COM_OF_LOSS_T at time t."""
        off = (self.mode == _M_OFFBOARD) & self.px4_failsafe
        if not off.any():
            return _EMPTY
        late = (t - self.sp_time) > self.params.array("COM_OF_LOSS_T")
        return _idx(off & late)

    def holds_done(self, t: float) -> np.ndarray:
        """Vehicles whose mission hold time has run out at time t."""
        due = self.hold_until <= t + 1e-9
        return _idx(due) if due.any() else _EMPTY

    def auto_disarm_due(self, t: float) -> np.ndarray:
        """Armed vehicles on the ground that PX4 would disarm at time t."""
        p = self.params
        on = self.armed & self.on_ground & (self.speed() < 1.0)
        if not on.any():
            return _EMPTY
        since = t - self.ground_since
        land_t = p.array("COM_DISARM_LAND")
        pre_t = p.array("COM_DISARM_PRFLT")
        after_land = self.flown & (land_t >= 0) & (since >= land_t - 1e-9)
        before_flight = ~self.flown & (pre_t > 0) & (since >= pre_t - 1e-9)
        return _idx(on & (after_land | before_flight))

    # -- the step --------------------------------------------------------------------
    def _refs(self) -> np.ndarray:
        """Autopilot references for every vehicle from its guidance law (n, 3)."""
        P = self.params.values
        s = self.state
        g = self.guidance
        refs = self.refs
        pos, z, vel = s[:, 0:2], s[:, 2], s[:, 3:5]
        tau_v, tau_z, tau_zd = P["SIM_TAU_V"], P["SIM_TAU_Z"], P["SIM_TAU_ZDOT"]
        vmin, vmax = P["SIM_V_MIN"], P["SIM_V_MAX"]
        amin, amax, wmax = P["SIM_ACC_MIN"], P["SIM_ACC_MAX"], P["SIM_OMEGA_MAX"]
        cruise = P["MPC_XY_CRUISE"]
        hover = self.can_hover
        gain = 0.25 / tau_v
        refs[:, 0:2] = vel
        refs[:, 2] = z
        clamp = np.ones(self.n, dtype=bool)
        counts = np.bincount(g, minlength=_NG)

        def fw_track(i: np.ndarray, u: np.ndarray) -> None:
            refs[i, 0:2] = gd.invert_velocity_loop(vel[i], u, tau_v[i])

        def lims(i: np.ndarray) -> dict[str, np.ndarray]:
            return {"a_min": amin[i], "a_max": amax[i], "omega_max": wmax[i]}

        def loiter(i: np.ndarray, centre: np.ndarray) -> None:
            speed = np.clip(cruise[i], vmin[i], vmax[i])
            r = gd.loiter_radius(P["NAV_LOITER_RAD"][i], speed, amax[i], wmax[i])
            fw_track(i, gd.loiter_accel(pos[i], vel[i], centre, r, speed, **lims(i)))

        if counts[_GROUND]:
            i = _idx(g == _GROUND)
            refs[i, 0:2] = 0.0
            refs[i, 2] = self.ground_z[i]
            clamp[i] = False
        if counts[_HOLD]:
            i = _idx(g == _HOLD)
            mc, fw = i[hover[i]], i[~hover[i]]
            if len(mc):
                refs[mc, 0:2] = gd.position_loop(
                    pos[mc], self.target_pos[mc, 0:2], gain[mc], np.minimum(vmax[mc], cruise[mc])
                )
            if len(fw):
                loiter(fw, self.target_pos[fw, 0:2])
            refs[i, 2] = self.target_pos[i, 2]
        if counts[_CRUISE]:
            i = _idx(g == _CRUISE)
            refs[i, 0:2] = self.target_vel[i, 0:2]
            refs[i, 2] = gd.climb_ref(z[i], self.target_vel[i, 2], tau_z[i], tau_zd[i], self.dt)
        if counts[_TAKEOFF]:
            i = _idx(g == _TAKEOFF)
            mc, fw = i[hover[i]], i[~hover[i]]
            if len(mc):
                refs[mc, 0:2] = gd.position_loop(
                    pos[mc], self.target_pos[mc, 0:2], gain[mc], vmax[mc]
                )
            if len(fw):
                speed = np.clip(cruise[fw], vmin[fw], vmax[fw])
                d = gd.unit_or(self.target_vel[fw, 0:2], vel[fw])
                fw_track(fw, gd.goto_accel(pos[fw], vel[fw], pos[fw] + 1e3 * d, speed, **lims(fw)))
            refs[i, 2] = self.target_pos[i, 2]
        if counts[_LAND]:
            i = _idx(g == _LAND)
            mc, fw = i[hover[i]], i[~hover[i]]
            if len(mc):
                refs[mc, 0:2] = gd.position_loop(
                    pos[mc], self.target_pos[mc, 0:2], gain[mc], np.minimum(vmax[mc], cruise[mc])
                )
            if len(fw):
                speed = np.clip(cruise[fw], vmin[fw], vmax[fw])
                d = gd.unit_or(vel[fw], self.target_vel[fw, 0:2])
                fw_track(fw, gd.goto_accel(pos[fw], vel[fw], pos[fw] + 1e3 * d, speed, **lims(fw)))
            refs[i, 2] = gd.climb_ref(z[i], -P["MPC_LAND_SPEED"][i], tau_z[i], tau_zd[i], self.dt)
        if counts[_GOTO]:
            i = _idx(g == _GOTO)
            mc, fw = i[hover[i]], i[~hover[i]]
            if len(mc):
                refs[mc, 0:2] = gd.position_loop(
                    pos[mc], self.target_pos[mc, 0:2], gain[mc], self.target_speed[mc]
                )
            if len(fw):
                speed = np.clip(self.target_speed[fw], vmin[fw], vmax[fw])
                fw_track(
                    fw,
                    gd.goto_accel(pos[fw], vel[fw], self.target_pos[fw, 0:2], speed, **lims(fw)),
                )
            refs[i, 2] = self.target_pos[i, 2]
        if counts[_OFFBOARD]:
            i = _idx(g == _OFFBOARD)
            kind = self.sp_kind[i]
            clamp[i] = P["SIM_CLAMP_SP"][i] != 0
            j = i[kind == _SP_VEL]
            if len(j):
                refs[j, 0:2] = self.sp_vel[j, 0:2]
                refs[j, 2] = gd.climb_ref(z[j], self.sp_vel[j, 2], tau_z[j], tau_zd[j], self.dt)
            j = i[kind == _SP_VELALT]
            if len(j):
                refs[j, 0:2] = self.sp_vel[j, 0:2]
                refs[j, 2] = self.sp_pos[j, 2]
            j = i[kind == _SP_POS]
            if len(j):
                mc, fw = j[hover[j]], j[~hover[j]]
                if len(mc):
                    refs[mc, 0:2] = gd.position_loop(
                        pos[mc], self.sp_pos[mc, 0:2], gain[mc], vmax[mc]
                    )
                if len(fw):
                    loiter(fw, self.sp_pos[fw, 0:2])
                refs[j, 2] = self.sp_pos[j, 2]
            j = i[kind == _SP_POSVEL]
            if len(j):
                refs[j, 0:2] = self.sp_vel[j, 0:2] + gd.position_loop(
                    pos[j], self.sp_pos[j, 0:2], gain[j], vmax[j]
                )
                refs[j, 2] = gd.climb_ref(self.sp_pos[j, 2], self.sp_vel[j, 2], tau_z[j], tau_zd[j])
        c = _idx(clamp)
        if len(c):
            refs[c, 0:2] = gd.clamp_speed(refs[c, 0:2], vmin[c], vmax[c], vel[c])
            refs[c, 2] = gd.clamp_climb(
                refs[c, 2], z[c], P["SIM_VZ_MIN"][c], P["SIM_VZ_MAX"][c], tau_z[c], tau_zd[c]
            )
        return refs

    def integrate(self, t: float) -> StepEvents:
        """Advance every vehicle from t to t + dt (one ``model.step`` call); return events."""
        P = self.params.values
        refs = self._refs()
        s = self.state
        was_ground = self.on_ground
        lift = _EMPTY
        if was_ground.any():
            liftable = was_ground & self.armed & (refs[:, 2] > self.ground_z + _LIFTOFF_MARGIN)
            liftable &= self.can_hover | (self.speed() >= P["SIM_V_MIN"])
            lift = _idx(liftable)
        new = model.step(s, refs, self.disc)
        t1 = t + self.dt
        if was_ground.any():
            pinned = was_ground.copy()
            pinned[lift] = False
            pz = _idx(pinned)
            new[pz, 2] = self.ground_z[pz]
            new[pz, 5] = 0.0
            still = _idx(pinned & (self.can_hover | ~self.armed))
            new[still, 0:2] = s[still, 0:2]
            new[still, 3:5] = 0.0
            self.on_ground[lift] = False
            self.flown[lift] = True
        below = ~was_ground & (new[:, 2] <= self.ground_z)
        td = _idx(below) if below.any() else _EMPTY
        if len(td):
            new[td, 2] = self.ground_z[td]
            new[td, 5] = 0.0
            mc = td[self.can_hover[td]]
            new[mc, 3:5] = 0.0
            self.on_ground[td] = True
            self.ground_since[td] = t1
        self.state = new
        self._update_yaw()
        return StepEvents(self._takeoffs_done(), td, self._reached())

    def _update_yaw(self) -> None:
        v = self.state[:, 3:5]
        fast = ~self.can_hover & (np.hypot(v[:, 0], v[:, 1]) > 0.5)
        if fast.any():
            self.yaw[fast] = np.arctan2(v[fast, 0], v[fast, 1])
        hov = self.can_hover
        if hov.any():
            err = (self.yaw_target[hov] - self.yaw[hov] + np.pi) % (2 * np.pi) - np.pi
            if np.any(err):
                step = np.clip(err, -_YAW_RATE * self.dt, _YAW_RATE * self.dt)
                self.yaw[hov] = (self.yaw[hov] + step + np.pi) % (2 * np.pi) - np.pi

    def _takeoffs_done(self) -> np.ndarray:
        m = (self.guidance == _TAKEOFF) & ~self.on_ground
        if not m.any():
            return _EMPTY
        tol = np.where(self.can_hover, 0.1, 1.0)
        return _idx(m & (self.state[:, 2] >= self.target_pos[:, 2] - tol))

    def _reached(self) -> np.ndarray:
        m = self.guidance == _GOTO
        if not m.any():
            return _EMPTY
        d = self.state[:, 0:2] - self.target_pos[:, 0:2]
        close = np.hypot(d[:, 0], d[:, 1]) <= self.accept
        dz = np.abs(self.state[:, 2] - self.target_pos[:, 2])
        ztol = np.where(self.can_hover, 0.5, 5.0)
        return _idx(m & close & (dz <= ztol))
