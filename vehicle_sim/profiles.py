"""Vehicle profiles: autopilot time constants, flight limits and the defaults of each kind.

* ``fixed-wing``: the paper's Table 2 (``missions/paper-section4.yaml``): τ_v = 10 s,
  τ_z = τ_ż = 0.3 s; speed 10–600 m/s, tangential acceleration ±5 g, heading rate
  ±90°/s, climb ±30 m/s, climb acceleration ±5 m/s². It cannot hover: HOLD loiters.
* ``multicopter``: τ_v = 0.5 s (a horizontal velocity loop settling in ~2 s),
  τ_z = 1.0 s and τ_ż = 0.5 s (the altitude loop ``s² + 2s + 1``, critically damped with
  a 1 s time constant: no overshoot on takeoff or altitude steps); speed 0–15 m/s,
  climb ±3 m/s. It starts landed and disarmed, takes off and lands.

With ``--mission`` the mission's own autopilot constants and limits replace these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

from fcbase.units import G0
from gcs.core.scenario import Autopilot, Limits, Scenario
from protocol.enums import MavType

__all__ = ["FIXED_WING", "MULTICOPTER", "PROFILES", "Profile", "profile_for_scenario"]

ProfileName = Literal["fixed-wing", "multicopter"]


@dataclass(frozen=True)
class Profile:
    """Everything that differs between vehicle kinds (SI units)."""

    name: ProfileName
    mav_type: int
    autopilot: Autopilot
    limits: Limits
    can_hover: bool
    takeoff_alt: float
    """Default MIS_TAKEOFF_ALT, m above home."""
    cruise_speed: float
    """Default MPC_XY_CRUISE: mission / loiter / return speed, m/s."""
    loiter_radius: float
    """Default NAV_LOITER_RAD, m (fixed-wing HOLD circle; widened when the limits need it)."""
    land_speed: float
    """Default MPC_LAND_SPEED: descent rate when landing, m/s."""
    accept_radius: float
    """Default NAV_ACC_RAD: mission waypoint acceptance radius, m."""


FIXED_WING = Profile(
    name="fixed-wing",
    mav_type=MavType.FIXED_WING,
    autopilot=Autopilot(tau_v=10.0, tau_z=0.3, tau_zdot=0.3),
    limits=Limits(
        v_min=10.0,
        v_max=600.0,
        a_min=-5 * G0,
        a_max=5 * G0,
        omega_min=-math.pi / 2,
        omega_max=math.pi / 2,
        zdot_min=-30.0,
        zdot_max=30.0,
        zddot_min=-5.0,
        zddot_max=5.0,
    ),
    can_hover=False,
    takeoff_alt=30.0,
    cruise_speed=20.0,
    loiter_radius=80.0,
    land_speed=2.0,
    accept_radius=50.0,
)

MULTICOPTER = Profile(
    name="multicopter",
    mav_type=MavType.QUADROTOR,
    autopilot=Autopilot(tau_v=0.5, tau_z=1.0, tau_zdot=0.5),
    limits=Limits(
        v_min=0.0,
        v_max=15.0,
        a_min=-8.0,
        a_max=8.0,
        omega_min=-math.inf,
        omega_max=math.inf,
        zdot_min=-3.0,
        zdot_max=3.0,
        zddot_min=-5.0,
        zddot_max=5.0,
    ),
    can_hover=True,
    takeoff_alt=2.5,
    cruise_speed=5.0,
    loiter_radius=0.0,
    land_speed=0.7,
    accept_radius=1.0,
)

PROFILES: dict[str, Profile] = {p.name: p for p in (FIXED_WING, MULTICOPTER)}


def profile_for_scenario(sc: Scenario) -> Profile:
    """The scenario's profile with its autopilot time constants and limits."""
    return replace(PROFILES[sc.profile], autopilot=sc.autopilot, limits=sc.limits)
