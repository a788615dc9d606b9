"""The simulator's parameters: one value per vehicle, stored as numpy arrays.

The arrays *are* what the fleet step reads (``table.array("SIM_V_MAX")``), so a
PARAM_SET takes effect at the next step with no copying. Read-only parameters (the
receive counters, MAV_SYS_ID) are computed on read.

On the wire (PARAM_VALUE / PARAM_SET) REAL32 values are plain floats and INT32 values
use PX4's byte-wise encoding (the int's four bytes in the float field), which MAVSDK
expects from a PX4 autopilot.

Every writable parameter has a documented plausible range (finite bounds, see
``docs/sitl.md``); a set must be finite, inside it and keep every limit pair of
:data:`LIMIT_PAIRS` strictly ordered (min < max). A refused set changes nothing and
says why (a :class:`Refusal` with its MAV_PARAM_ERROR code).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from protocol.enums import MavParamType
from vehicle_sim.profiles import Profile

__all__ = [
    "COUNTER_PARAMS",
    "LIMIT_PAIRS",
    "MavParamError",
    "ParamSpec",
    "ParamTable",
    "Refusal",
    "default_specs",
    "wire_to_value",
]


class MavParamError(IntEnum):
    """MAV_PARAM_ERROR (common.xml, PARAM_ERROR.error)."""

    NO_ERROR = 0
    DOES_NOT_EXIST = 1
    VALUE_OUT_OF_RANGE = 2
    PERMISSION_DENIED = 3
    COMPONENT_NOT_FOUND = 4
    READ_ONLY = 5


@dataclass(frozen=True)
class Refusal:
    """Why a parameter set was refused: the PARAM_ERROR code and a sentence."""

    error: MavParamError
    why: str


LIMIT_PAIRS = (
    ("SIM_V_MIN", "SIM_V_MAX"),
    ("SIM_ACC_MIN", "SIM_ACC_MAX"),
    ("SIM_VZ_MIN", "SIM_VZ_MAX"),
)
"""(min, max) parameter pairs that must stay strictly ordered."""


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
        ParamSpec(
            "MIS_TAKEOFF_ALT", R, profile.takeoff_alt, "takeoff altitude above home, m", 0.5, 1e4
        ),
        ParamSpec("COM_OF_LOSS_T", R, 0.5, "offboard setpoint loss timeout, s", 0.05, 60.0),
        ParamSpec(
            "COM_DISARM_LAND", R, 2.0, "auto-disarm after landing, s (<0: off)", -1.0, 3600.0
        ),
        ParamSpec(
            "COM_DISARM_PRFLT",
            R,
            10.0,
            "auto-disarm if no takeoff after arming, s (<0: off)",
            -1.0,
            3600.0,
        ),
        ParamSpec("MPC_LAND_SPEED", R, profile.land_speed, "landing descent rate, m/s", 0.1, 10.0),
        ParamSpec(
            "MPC_XY_CRUISE", R, profile.cruise_speed, "mission/loiter speed, m/s", 0.1, 1000.0
        ),
        ParamSpec(
            "NAV_LOITER_RAD", R, profile.loiter_radius, "fixed-wing loiter radius, m", 0.0, 1e5
        ),
        ParamSpec(
            "NAV_ACC_RAD", R, profile.accept_radius, "waypoint acceptance radius, m", 0.1, 1e4
        ),
        ParamSpec(
            "RTL_RETURN_ALT", R, max(profile.takeoff_alt, 10.0), "return altitude, m", 0.0, 1e4
        ),
        ParamSpec("SIM_TAU_V", R, ap.tau_v, "Eq. 5 horizontal time constant, s", 1e-3, 1e3),
        ParamSpec("SIM_TAU_Z", R, ap.tau_z, "Eq. 5 altitude time constant, s", 1e-3, 1e3),
        ParamSpec("SIM_TAU_ZDOT", R, ap.tau_zdot, "Eq. 5 climb damping constant, s", 1e-3, 1e3),
        ParamSpec("SIM_V_MIN", R, lim.v_min, "minimum horizontal speed, m/s", 0.0, 1000.0),
        ParamSpec("SIM_V_MAX", R, lim.v_max, "maximum horizontal speed, m/s", 0.0, 1000.0),
        ParamSpec(
            "SIM_ACC_MIN", R, lim.a_min, "minimum tangential acceleration, m/s^2", -1000.0, 0.0
        ),
        ParamSpec(
            "SIM_ACC_MAX", R, lim.a_max, "maximum tangential acceleration, m/s^2", 0.1, 1000.0
        ),
        ParamSpec("SIM_OMEGA_MAX", R, lim.omega_max, "maximum heading rate, rad/s", 0.01, 100.0),
        ParamSpec("SIM_VZ_MIN", R, lim.zdot_min, "minimum climb rate (descent), m/s", -500.0, 0.0),
        ParamSpec("SIM_VZ_MAX", R, lim.zdot_max, "maximum climb rate, m/s", 0.0, 500.0),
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
        overrides: initial values, scalar or (n,), replacing defaults; each must be
            finite and inside its parameter's range (ValueError otherwise). Defaults are
            the profile's or the mission's, validated where they are defined.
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
            spec = self.by_name[name]
            arr = np.asarray(v, dtype=float)
            if not (np.all(np.isfinite(arr)) and np.all((arr >= spec.min) & (arr <= spec.max))):
                raise ValueError(f"{name}: {v} must be finite and in [{spec.min:g}, {spec.max:g}]")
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

    def check(self, k: int, name: str, value: float) -> Refusal | None:  # noqa: PLR0911
        """Why vehicle k may not take ``value`` for ``name``, or None if it may."""
        spec = self.by_name.get(name)
        if spec is None:
            return Refusal(MavParamError.DOES_NOT_EXIST, f"unknown parameter {name}")
        if spec.read_only:
            return Refusal(MavParamError.READ_ONLY, f"{name} is read-only")
        bad = MavParamError.VALUE_OUT_OF_RANGE
        if not math.isfinite(value):
            return Refusal(bad, f"{name}: {value} is not a finite value")
        if spec.type == MavParamType.INT32 and not float(value).is_integer():
            return Refusal(bad, f"{name}: needs an integer")
        if not spec.min <= value <= spec.max:
            return Refusal(bad, f"{name}: {value:g} outside [{spec.min:g}, {spec.max:g}]")
        for lo, hi in LIMIT_PAIRS:
            if name == lo and hi in self.values and not value < self.values[hi][k]:
                return Refusal(bad, f"{name}: {value:g} not below {hi} {self.values[hi][k]:g}")
            if name == hi and lo in self.values and not self.values[lo][k] < value:
                return Refusal(bad, f"{name}: {value:g} not above {lo} {self.values[lo][k]:g}")
        return None

    def set(self, k: int, name: str, value: float) -> str | None:
        """Set vehicle k's ``name``; returns None on success or why it was refused
        (then nothing changed)."""
        r = self.check(k, name, value)
        if r is not None:
            return r.why
        self.values[name][k] = value
        for cb in self.listeners:
            cb(name, k, value)
        return None

    def wire_value(self, k: int, name: str) -> float:
        """Vehicle k's value of ``name`` as the PARAM_VALUE float."""
        return value_to_wire(self.by_name[name].type, self.get(k, name))
