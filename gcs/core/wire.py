"""What the MAVLink path does to the numbers: float32 telemetry and setpoints (pure numpy).

The formation service sees each vehicle through LOCAL_POSITION_NED and commands it through
SET_POSITION_TARGET_LOCAL_NED; both carry float32 fields. :class:`MavlinkWire` applies the
same roundings at the same points, so that the offline simulator can fly exactly what a
networked lockstep run flies (``simulate(..., wire=MavlinkWire(homes))``):

* **telemetry** (:meth:`MavlinkWire.observe`): the vehicle sends its position relative to
  its own home as float32 (``x, y, z``) and its velocity as float32 (``vx, vy, vz``); the
  service adds the home it knows (float64) back: ``home + f32(p − home)``, ``f32(v)``.
  float32 rounds to nearest even, symmetric in sign, so the NED/ENU axis swap and the sign
  of ``z`` change nothing.
* **setpoints** (:meth:`MavlinkWire.command`): velocity + altitude setpoints go out as
  float32 ``vx, vy`` and ``z = f32(home_up − z_c)`` (NED down from home), and the vehicle
  flies ``z_c = home_up − z``.

``home`` is the homes as the ground station knows them (ENU, common frame, m): in a
networked run the service's ``home_enu`` from HOME_POSITION, which may differ from the
vehicle's own by the centimetre of HOME_POSITION's 1e-7° resolution. That difference is a
constant offset per vehicle that the law cannot see (it only enters through p − home), so a
run in the service's frame is the fleet's run shifted by it.

The climb-rate setpoints of the wall clock (``climb_rate``) are not modelled: lockstep, the
only mode where a networked run is a function of the mission, sends altitudes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def f32(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to float32 and back to float64 (what a float32 field carries)."""
    return np.asarray(x, dtype=np.float64).astype(np.float32).astype(np.float64)


@dataclass(frozen=True)
class MavlinkWire:
    """The float32 roundings of a MAVLink link between the fleet and the ground station,
    for vehicles whose homes (as the ground station knows them) are ``home`` (n, 3) ENU m."""

    home: np.ndarray

    def __post_init__(self) -> None:
        home = np.array(self.home, dtype=float)
        if home.ndim != 2 or home.shape[1] != 3 or not np.isfinite(home).all():
            raise ValueError(f"home must be finite (n, 3), got shape {home.shape}")
        object.__setattr__(self, "home", home)

    @property
    def n(self) -> int:
        return self.home.shape[0]

    def observe(self, state: np.ndarray) -> np.ndarray:
        """The states (n, 6) ENU as LOCAL_POSITION_NED shows them to the ground station."""
        out = np.empty_like(state, dtype=float)
        h = self.home
        out[:, :3] = h + f32(state[:, :3] - h)
        out[:, 3:] = f32(state[:, 3:])
        return out

    def command(self, refs: np.ndarray) -> np.ndarray:
        """The references (n, 3) ENU (vx, vy, altitude z_c) the vehicles fly when sent
        ``refs`` as float32 velocity + altitude setpoints."""
        out = np.empty_like(refs, dtype=float)
        hz = self.home[:, 2]
        out[:, :2] = f32(refs[:, :2])
        out[:, 2] = hz - f32(hz - refs[:, 2])
        return out


__all__ = ["MavlinkWire", "f32"]
