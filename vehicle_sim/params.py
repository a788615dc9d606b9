"""The simulator's parameters: one value per vehicle, stored as numpy arrays.

The arrays *are* what the fleet step reads (``table.array("SIM_V_MAX")``), so a
PARAM_SET takes effect at the next step with no copying. Read-only parameters (the
receive counters, MAV_SYS_ID) are computed on read.

On the wire (PARAM_VALUE / PARAM_SET) REAL32 values are plain floats and INT32 values
use PX4's byte-wise encoding (the int's four bytes in the float field), which MAVSDK
expects from a PX4 autopilot.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from protocol.enums import MavParamType
from vehicle_sim.profiles import Profile

__all__ = ["COUNTER_PARAMS", "ParamSpec", "ParamTable", "default_specs", "wire_to_value"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (≤ 16 chars), MAVLink type, default, bounds, description."""

    name: str
    type: MavParamType
    default: float
    description: str
    min: float = -math.inf
    max: float = math.inf
    read_only: bool = False

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name too long for MAVLink: {self.name}")
        if self.type not in (MavParamType.REAL32, MavParamType.INT32):
            raise ValueError(f"{self.name}: only REAL32 and INT32 parameters are supported")


COUNTER_PARAMS = {
    "SIM_RX_BAD_CRC": "bad_crc",
    "SIM_RX_MALFORMED": "malformed",
    "SIM_RX_UNKNOWN": "unknown_msgid",
    "SIM_RX_OTHER_SYS": "other_sys",
    "SIM_RX_DROPPED": "dropped",
    "SIM_RX_REFUSED": "refused",
    "SIM_RX_BAD_SIG": "bad_signature",
    "SIM_RX_UNSIGNED": "unsigned",
    "SIM_RX_REPLAY": "replayed",
}
"""Read-only receive counters exposed as parameters: name → counter key."""


def default_specs(profile: Profile) -> list[ParamSpec]:
    """The parameter set for a fleet of ``profile`` (its defaults), sorted by name."""
    R, INT = MavParamType.REAL32, MavParamType.INT32
    ap, lim = profile.autopilot, profile.limits
    specs = [
        ParamSpec("MIS_TAKEOFF_ALT", R, profile.takeoff_alt, "takeoff altitude above home, m", 0.5),
        ParamSpec("COM_OF_LOSS_T", R, 0.5, "offboard setpoint loss timeout, s", 0.05, 60.0),
        ParamSpec("COM_DISARM_LAND", R, 2.0, "auto-disarm after landing, s (<0: off)"),
        ParamSpec(
            "COM_DISARM_PRFLT", R, 10.0, "auto-disarm if no takeoff after arming, s (<0: off)"
        ),
        ParamSpec("MPC_LAND_SPEED", R, profile.land_speed, "landing descent rate, m/s", 0.1, 10.0),
        ParamSpec("MPC_XY_CRUISE", R, profile.cruise_speed, "mission/loiter speed, m/s", 0.1),
        ParamSpec("NAV_LOITER_RAD", R, profile.loiter_radius, "fixed-wing loiter radius, m", 0.0),
        ParamSpec("NAV_ACC_RAD", R, profile.accept_radius, "waypoint acceptance radius, m", 0.1),
        ParamSpec("RTL_RETURN_ALT", R, max(profile.takeoff_alt, 10.0), "return altitude, m", 0.0),
        ParamSpec("SIM_TAU_V", R, ap.tau_v, "Eq. 5 horizontal time constant, s", 1e-3, 1e3),
        ParamSpec("SIM_TAU_Z", R, ap.tau_z, "Eq. 5 altitude time constant, s", 1e-3, 1e3),
        ParamSpec("SIM_TAU_ZDOT", R, ap.tau_zdot, "Eq. 5 climb damping constant, s", 1e-3, 1e3),
        ParamSpec("SIM_V_MIN", R, lim.v_min, "minimum horizontal speed, m/s", 0.0),
        ParamSpec("SIM_V_MAX", R, lim.v_max, "maximum horizontal speed, m/s", 0.0),
        ParamSpec("SIM_ACC_MIN", R, lim.a_min, "minimum tangential acceleration, m/s^2"),
        ParamSpec("SIM_ACC_MAX", R, lim.a_max, "maximum tangential acceleration, m/s^2"),
        ParamSpec("SIM_OMEGA_MAX", R, lim.omega_max, "maximum heading rate, rad/s", 0.0),
        ParamSpec("SIM_VZ_MIN", R, lim.zdot_min, "minimum climb rate (descent), m/s"),
        ParamSpec("SIM_VZ_MAX", R, lim.zdot_max, "maximum climb rate, m/s", 0.0),
        ParamSpec(
            "SIM_CLAMP_SP", INT, 1, "clamp offboard setpoints to the limits (0: pass raw)", 0, 1
        ),
        ParamSpec("MAV_SYS_ID", INT, 0, "this vehicle's MAVLink system id", read_only=True),
    ]
    specs += [
        ParamSpec(name, INT, 0, f"receive counter: {key}", read_only=True)
        for name, key in COUNTER_PARAMS.items()
    ]
    return sorted(specs, key=lambda s: s.name)


def value_to_wire(ptype: MavParamType, value: float) -> float:
    """The PARAM_VALUE float for ``value`` (byte-wise for INT32)."""
    if ptype == MavParamType.INT32:
        i = int(max(-(2**31), min(2**31 - 1, value)))
        return float(struct.unpack("<f", struct.pack("<i", i))[0])
    return float(value)


def wire_to_value(ptype: int, wire: float) -> float:
    """Decode a PARAM_SET float for a parameter of type ``ptype``."""
    if ptype == MavParamType.INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class ParamTable:
    """Parameters of n vehicles: ``values[name]`` is an (n,) float64 array.

    Args:
        n: number of vehicles.
        specs: the parameter definitions (their order is the MAVLink param_index).
        overrides: initial values, scalar or (n,), replacing defaults.
    """

    def __init__(
        self,
        n: int,
        specs: Iterable[ParamSpec],
        overrides: Mapping[str, float | np.ndarray] | None = None,
    ) -> None:
        self.n = n
        self.specs = tuple(specs)
        self.by_name = {s.name: s for s in self.specs}
        self.index = {s.name: i for i, s in enumerate(self.specs)}
        self.values: dict[str, np.ndarray] = {
            s.name: np.full(n, s.default, dtype=float) for s in self.specs
        }
        for name, v in (overrides or {}).items():
            if name not in self.values:
                raise KeyError(f"unknown parameter {name}")
            self.values[name][:] = v
        self.getters: dict[str, Callable[[int], float]] = {}
        self.listeners: list[Callable[[str, int, float], None]] = []

    def __len__(self) -> int:
        return len(self.specs)

    def array(self, name: str) -> np.ndarray:
        """The live (n,) array of ``name`` (writes through)."""
        return self.values[name]

    def get(self, k: int, name: str) -> float:
        """Vehicle k's value of ``name``."""
        g = self.getters.get(name)
        return float(g(k)) if g is not None else float(self.values[name][k])

    def set(self, k: int, name: str, value: float) -> str | None:
        """Set vehicle k's ``name``; returns None on success or why it was refused."""
        spec = self.by_name.get(name)
        if spec is None:
            return f"unknown parameter {name}"
        if spec.read_only:
            return f"{name} is read-only"
        if math.isnan(value):
            return f"{name}: NaN is not a value"
        if spec.type == MavParamType.INT32 and not float(value).is_integer():
            return f"{name}: needs an integer"
        if not spec.min <= value <= spec.max:
            return f"{name}: {value:g} outside [{spec.min:g}, {spec.max:g}]"
        self.values[name][k] = value
        for cb in self.listeners:
            cb(name, k, value)
        return None

    def wire_value(self, k: int, name: str) -> float:
        """Vehicle k's value of ``name`` as the PARAM_VALUE float."""
        return value_to_wire(self.by_name[name].type, self.get(k, name))
