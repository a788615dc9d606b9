"""Telemetry streams: which messages each vehicle sends when, built and encoded per batch.

Scheduling is per rate, not per vehicle: a stream's interval is an integer number of
physics steps (rates are quantised to multiples of dt, at most one message per step),
and vehicle k sends it at the steps where ``(step + phase_k) % interval == 0``. Phases
spread a large fleet over the interval in groups of about :data:`BATCH` vehicles (a
50 Hz stream at dt = 0.01 s goes out from half of a 500-vehicle fleet each step), while
a small fleet sends together (one batch per interval: the per-call cost dominates
there). The due vehicles of every stream are looked up in precomputed buckets; their
fields are computed as arrays from the fleet state and packed by one
:class:`protocol.codec.BatchEncoder` call per stream; all frames a vehicle sends in a
step are joined into one datagram (as PX4 does).

Frames: LOCAL_POSITION_NED is NED relative to the vehicle's own home; GLOBAL_POSITION_INT
is the same point through :class:`protocol.geo.LocalFrame` about the fleet origin
(home + local). Timestamps are sim time (``time_boot_ms``, ``time_usec``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from protocol.codec import BatchEncoder, PacketBatch, concat_rows, message_id
from protocol.enums import (
    MavAutopilot,
    MavLandedState,
    MavModeFlag,
    MavResult,
    MavState,
    MavSysStatusSensor,
)
from protocol.geo import LocalFrame
from protocol.signing import Signer
from vehicle_sim.fleet import Fleet
from vehicle_sim.modes import BASE_MODE_FLAGS, CUSTOM_MODE, Mode

__all__ = ["DEFAULT_RATES_HZ", "SENSORS", "Telemetry"]

DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE": 20.0,
    "BATTERY_STATUS": 1.0,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 1.0,
    "MISSION_CURRENT": 1.0,
    "ATTITUDE_QUATERNION": 0.0,
    "VFR_HUD": 0.0,
}
"""Stream rates in sim Hz (0: off until requested with SET_MESSAGE_INTERVAL)."""

SENSORS = int(
    MavSysStatusSensor.GYRO_3D
    | MavSysStatusSensor.ACCEL_3D
    | MavSysStatusSensor.MAG_3D
    | MavSysStatusSensor.ABSOLUTE_PRESSURE
    | MavSysStatusSensor.GPS
    | MavSysStatusSensor.AHRS
    | MavSysStatusSensor.PREARM_CHECK
)
"""SYS_STATUS present = enabled = healthy bits (all that MAVSDK's health needs)."""

_G = 9.81
_UINT16_MAX = 65535
_INT32_MAX = 2**31 - 1
MAX_INTERVAL_US = 1_800_000_000
"""Longest stream interval accepted, µs (30 min: below MESSAGE_INTERVAL's int32 limit)."""
_TWO_PI = 2.0 * np.pi
BATCH = 64
"""Target number of vehicles per stream batch when a fleet is spread over an interval."""


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−π, π)."""
    return (a + np.pi) % _TWO_PI - np.pi


def stream_phases(n: int, interval: int, spans: Sequence[tuple[int, int]] = ()) -> np.ndarray:
    """Per-vehicle phase for a stream: ~BATCH vehicles per group, groups evenly spaced;
    with ``spans`` ((start, stop) blocks covering 0..n, a fleet's links), each block
    phased as a fleet of its own (as one process per link would)."""
    if interval <= 1:
        return np.zeros(n, dtype=np.int64)
    if len(spans) > 1:
        return np.concatenate([stream_phases(b - a, interval) for a, b in spans])
    groups = max(1, min(interval, -(-n // BATCH)))
    k = np.arange(n)
    return (k * groups // n) * (interval // groups)


@dataclass
class _Stream:
    msgid: int
    name: str
    encoder: BatchEncoder
    build: Callable[[np.ndarray], dict[str, object]]
    default_interval: int
    interval: np.ndarray
    buckets: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    valid: bool = False
    spans: Sequence[tuple[int, int]] = ()

    def due(self, step: int) -> np.ndarray | None:
        if not self.valid:
            self.buckets = {}
            for iv in np.unique(self.interval).tolist():
                if iv <= 0:
                    continue
                rows = np.flatnonzero(self.interval == iv)
                res = stream_phases(len(self.interval), iv, self.spans)[rows] % iv
                self.buckets[iv] = {int(r): rows[res == r] for r in np.unique(res).tolist()}
            self.valid = True
        if len(self.buckets) == 1:  # the usual case: one interval for the whole fleet
            ((iv, b),) = self.buckets.items()
            return b.get((-step) % iv)
        parts = [b.get((-step) % iv) for iv, b in self.buckets.items()]
        parts = [p for p in parts if p is not None]
        if not parts:
            return None
        return parts[0] if len(parts) == 1 else np.sort(np.concatenate(parts))


def _cdeg(rad: np.ndarray) -> np.ndarray:
    """Heading in centidegrees 0..35999 from NED radians."""
    return np.round(np.degrees(rad) * 100.0).astype(np.int64) % 36000


class Telemetry:
    """The streams of a fleet, their schedule and their field builders.

    Args:
        fleet: the fleet (state, modes).
        frame: the fleet's ENU frame about the fleet origin.
        sysids: (n,) MAVLink system ids.
        mav_type: HEARTBEAT type (MAV_TYPE).
        now: sim-time source, s.
        mission_state: ``f(idx) -> (seq, total, state, mode)`` arrays for MISSION_CURRENT.
        rx_counts: (n, m) receive counters (:class:`vehicle_sim.mavlink_surface.Counter`):
            bad CRC, malformed, other system and unknown are SYS_STATUS
            errors_count1..4, and errors_comm is the sum of all m.
        rates_hz: stream rates overriding :data:`DEFAULT_RATES_HZ`.
        signer: sign every frame (MAVLink 2 signing); None: unsigned.
        spans: (start, stop) vehicle blocks of the fleet's links: each phased as a fleet of
            its own (:func:`stream_phases`).
        encode_jit: :mod:`protocol.encodejit` to frame and join a step's streams in one
            compiled loop (the same bytes); None: numpy (:class:`BatchEncoder` per stream,
            then :func:`concat_rows`). Ignored when signing.
    """

    def __init__(
        self,
        *,
        fleet: Fleet,
        frame: LocalFrame,
        sysids: np.ndarray,
        mav_type: int,
        now: Callable[[], float],
        mission_state: Callable[[np.ndarray], tuple[np.ndarray, ...]],
        rx_counts: np.ndarray,
        rates_hz: dict[str, float] | None = None,
        signer: Signer | None = None,
        spans: Sequence[tuple[int, int]] = (),
        encode_jit: ModuleType | None = None,
    ) -> None:
        self.fleet = fleet
        self.encode_jit = encode_jit if signer is None else None
        self.frame = frame
        self.sysids = np.asarray(sysids, dtype=np.int64)
        self.mav_type = mav_type
        self.personality = None
        """Set to a :class:`vehicle_sim.ardupilot.ArduPilotPersonality` when some vehicles
        are ArduPilot: their HEARTBEAT says so."""
        self.now = now
        self.mission_state = mission_state
        self.rx_counts = rx_counts
        n = fleet.n
        self.n = n
        lat, lon, alt = frame.to_geodetic(fleet.home)
        self.home_lat = np.round(lat * 1e7).astype(np.int64)
        self.home_lon = np.round(lon * 1e7).astype(np.int64)
        self.home_alt_mm = np.round(alt * 1000).astype(np.int64)
        rates = dict(DEFAULT_RATES_HZ)
        for name, hz in (rates_hz or {}).items():
            if name not in rates:
                raise ValueError(f"no stream named {name}")
            rates[name] = hz
        builders = {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "BATTERY_STATUS": self._battery_status,
            "GPS_RAW_INT": self._gps_raw_int,
            "HOME_POSITION": self._home_position,
            "MISSION_CURRENT": self._mission_current,
            "VFR_HUD": self._vfr_hud,
        }
        self.streams: dict[int, _Stream] = {}
        for name, build in builders.items():
            iv = self.interval_for(rates[name])
            mid = message_id(name)
            self.streams[mid] = _Stream(
                mid,
                name,
                BatchEncoder(name, signer=signer),
                build,
                iv,
                np.full(n, iv, dtype=np.int64),
                spans=spans,
            )

    def interval_for(self, hz: float) -> int:
        """Steps between messages for a rate in sim Hz (0 = off)."""
        if hz <= 0:
            return 0
        return max(1, round(1.0 / (hz * self.fleet.dt)))

    # -- control -------------------------------------------------------------------------
    def set_interval(self, k: int, msgid: int, interval_us: float) -> MavResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL for vehicle k: < 0 off (−1 in the spec, any negative
        in PX4), 0 default, > 0 µs up to :data:`MAX_INTERVAL_US`.

        DENIED (nothing changed) for a stream this vehicle does not have, a non-finite
        interval or one above MAX_INTERVAL_US (it would not fit MESSAGE_INTERVAL's int32).
        """
        s = self.streams.get(msgid)
        if s is None or not math.isfinite(interval_us) or interval_us > MAX_INTERVAL_US:
            return MavResult.DENIED
        if interval_us < 0:
            iv = 0
        elif interval_us == 0:
            iv = s.default_interval
        else:
            iv = max(1, round(interval_us * 1e-6 / self.fleet.dt))
        if s.interval[k] != iv:
            s.interval[k] = iv
            s.valid = False
        return MavResult.ACCEPTED

    def get_interval_us(self, k: int, msgid: int) -> int:
        """MESSAGE_INTERVAL.interval_us: −1 off, 0 not available, else µs (≤ int32)."""
        s = self.streams.get(msgid)
        if s is None:
            return 0
        iv = int(s.interval[k])
        return -1 if iv == 0 else min(round(iv * self.fleet.dt * 1e6), _INT32_MAX)

    # -- output --------------------------------------------------------------------------
    def collect(self, step: int, seq: np.ndarray) -> tuple[np.ndarray, bytes, np.ndarray]:
        """Everything due at ``step``: ``(vehicles, data, offsets)`` as :func:`concat_rows`.

        ``seq`` (n,) uint8 is each vehicle's next MAVLink sequence number; it is advanced.
        """
        jit = self.encode_jit
        if jit is not None:
            batches = []
            for s in self.streams.values():
                idx = s.due(step)
                if idx is not None:
                    enc = s.encoder
                    pay = enc.payloads(s.build(idx), len(idx))
                    batches.append((idx, pay, s.msgid, enc.crc_extra))
            return jit.frames_by_sender(self.n, batches, seq, self.sysids, 1)
        parts: list[tuple[np.ndarray, PacketBatch]] = []
        for s in self.streams.values():
            idx = s.due(step)
            if idx is None:
                continue
            parts.append((idx, self._encode(s, idx, seq)))
        return concat_rows(parts, self.n)

    def one(self, k: int, msgid: int, seq: np.ndarray) -> bytes | None:
        """Vehicle k's current ``msgid`` message as one frame (MAV_CMD_REQUEST_MESSAGE)."""
        s = self.streams.get(msgid)
        if s is None:
            return None
        return self._encode(s, np.array([k]), seq).frame(0)

    def _encode(self, s: _Stream, idx: np.ndarray, seq: np.ndarray) -> PacketBatch:
        sq = seq[idx]
        seq[idx] = sq + 1
        return s.encoder.encode(s.build(idx), system=self.sysids[idx], component=1, seq=sq)

    # -- builders (idx: vehicle indices; MAVLink units) ----------------------------------
    def _t_ms(self) -> int:
        return round(self.now() * 1000) & 0xFFFFFFFF

    def _t_us(self) -> int:
        return round(self.now() * 1e6)

    def _heartbeat(self, idx: np.ndarray) -> dict[str, object]:
        f = self.fleet
        mode = f.mode[idx].astype(np.int64)
        armed = f.armed[idx]
        base = BASE_MODE_FLAGS[mode].astype(np.int64) | np.where(
            armed, int(MavModeFlag.SAFETY_ARMED), 0
        )
        autopilot: object = int(MavAutopilot.PX4)
        custom = CUSTOM_MODE[mode]
        if self.personality is not None:
            autopilot, custom = self.personality.heartbeat(idx, mode, custom)
        return {
            "type": self.mav_type,
            "autopilot": autopilot,
            "base_mode": base,
            "custom_mode": custom,
            "system_status": np.where(armed, int(MavState.ACTIVE), int(MavState.STANDBY)),
            "mavlink_version": 3,
        }

    def _sys_status(self, idx: np.ndarray) -> dict[str, object]:
        c = np.minimum(self.rx_counts[idx], _UINT16_MAX)
        return {
            "onboard_control_sensors_present": SENSORS,
            "onboard_control_sensors_enabled": SENSORS,
            "onboard_control_sensors_health": SENSORS,
            "load": 200,
            "voltage_battery": 16200,
            "current_battery": -1,
            "battery_remaining": 100,
            "errors_comm": np.minimum(c.sum(axis=1), _UINT16_MAX),
            "errors_count1": c[:, 0],
            "errors_count2": c[:, 1],
            "errors_count3": c[:, 2],
            "errors_count4": c[:, 3],
        }

    def landed_state(self, idx: np.ndarray) -> np.ndarray:
        f = self.fleet
        mode = f.mode[idx]
        st = np.where(mode == Mode.TAKEOFF, MavLandedState.TAKEOFF, MavLandedState.IN_AIR)
        st = np.where(mode == Mode.LAND, MavLandedState.LANDING, st)
        return np.where(f.on_ground[idx], MavLandedState.ON_GROUND, st).astype(np.int64)

    def _extended_sys_state(self, idx: np.ndarray) -> dict[str, object]:
        return {"vtol_state": 0, "landed_state": self.landed_state(idx)}

    def _global(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lat, lon, alt = self.frame.to_geodetic(self.fleet.state[idx, 0:3])
        return (
            np.round(lat * 1e7).astype(np.int64),
            np.round(lon * 1e7).astype(np.int64),
            np.round(alt * 1000).astype(np.int64),
        )

    def _global_position_int(self, idx: np.ndarray) -> dict[str, object]:
        f = self.fleet
        s = f.state[idx]
        lat, lon, alt = self._global(idx)
        cm = np.clip(np.round(s[:, 3:6] * 100), -32768, 32767).astype(np.int64)
        return {
            "time_boot_ms": self._t_ms(),
            "lat": lat,
            "lon": lon,
            "alt": alt,
            "relative_alt": np.round((s[:, 2] - f.home[idx, 2]) * 1000).astype(np.int64),
            "vx": cm[:, 1],
            "vy": cm[:, 0],
            "vz": -cm[:, 2],
            "hdg": _cdeg(f.yaw[idx]),
        }

    def _local_position_ned(self, idx: np.ndarray) -> dict[str, object]:
        f = self.fleet
        s = f.state[idx]
        d = s[:, 0:3] - f.home[idx]
        return {
            "time_boot_ms": self._t_ms(),
            "x": d[:, 1],
            "y": d[:, 0],
            "z": -d[:, 2],
            "vx": s[:, 4],
            "vy": s[:, 3],
            "vz": -s[:, 5],
        }

    def euler(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(roll, pitch, yaw, yaw rate) in NED radians, from the model's acceleration."""
        f = self.fleet
        s = f.state[idx]
        tau_v = f.params.values["SIM_TAU_V"][idx]
        a = (f.refs[idx, 0:2] - s[:, 3:5]) / tau_v[:, None]  # ENU, Eq. 5
        v = s[:, 3:5]
        sp2 = np.maximum(v[:, 0] ** 2 + v[:, 1] ** 2, 1e-6)
        omega = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / sp2  # ENU heading rate, ccw
        yaw = f.yaw[idx]
        hover = f.can_hover[idx]
        sp = np.sqrt(sp2)
        roll_fw = np.arctan(sp * -omega / _G)
        pitch_fw = np.arctan2(s[:, 5], sp)
        a_n, a_e = a[:, 1], a[:, 0]
        fwd = a_n * np.cos(yaw) + a_e * np.sin(yaw)
        right = -a_n * np.sin(yaw) + a_e * np.cos(yaw)
        roll = np.where(hover, np.arctan(right / _G), roll_fw)
        pitch = np.where(hover, -np.arctan(fwd / _G), pitch_fw)
        yawrate = np.where(hover | (sp < 0.5), 0.0, -omega)
        return roll, pitch, _wrap(yaw), yawrate

    def _attitude(self, idx: np.ndarray) -> dict[str, object]:
        roll, pitch, yaw, r = self.euler(idx)
        return {
            "time_boot_ms": self._t_ms(),
            "roll": roll,
            "pitch": pitch,
            "yaw": yaw,
            "yawspeed": r,
        }

    def _attitude_quaternion(self, idx: np.ndarray) -> dict[str, object]:
        roll, pitch, yaw, r = self.euler(idx)
        cr, sr = np.cos(roll / 2), np.sin(roll / 2)
        cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
        cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
        return {
            "time_boot_ms": self._t_ms(),
            "q1": cr * cp * cy + sr * sp * sy,
            "q2": sr * cp * cy - cr * sp * sy,
            "q3": cr * sp * cy + sr * cp * sy,
            "q4": cr * cp * sy - sr * sp * cy,
            "yawspeed": r,
        }

    def _battery_status(self, idx: np.ndarray) -> dict[str, object]:
        volts = np.full((len(idx), 10), _UINT16_MAX, dtype=np.int64)
        volts[:, 0:4] = 4050
        return {
            "id": 0,
            "battery_function": 1,
            "type": 3,
            "temperature": 32767,
            "voltages": volts,
            "current_battery": -1,
            "current_consumed": -1,
            "energy_consumed": -1,
            "battery_remaining": 100,
            "charge_state": 1,
        }

    def _gps_raw_int(self, idx: np.ndarray) -> dict[str, object]:
        f = self.fleet
        s = f.state[idx]
        lat, lon, alt = self._global(idx)
        sp = np.hypot(s[:, 3], s[:, 4])
        cog = np.where(sp > 0.5, _cdeg(np.arctan2(s[:, 3], s[:, 4])), _UINT16_MAX)
        return {
            "time_usec": self._t_us(),
            "fix_type": 3,
            "lat": lat,
            "lon": lon,
            "alt": alt,
            "eph": 70,
            "epv": 100,
            "vel": np.minimum(np.round(sp * 100), _UINT16_MAX - 1).astype(np.int64),
            "cog": cog,
            "satellites_visible": 14,
            "alt_ellipsoid": alt,
            "h_acc": 300,
            "v_acc": 500,
            "vel_acc": 100,
        }

    def _home_position(self, idx: np.ndarray) -> dict[str, object]:
        q = np.zeros((len(idx), 4))
        q[:, 0] = 1.0
        return {
            "latitude": self.home_lat[idx],
            "longitude": self.home_lon[idx],
            "altitude": self.home_alt_mm[idx],
            "q": q,
            "time_usec": self._t_us(),
        }

    def _mission_current(self, idx: np.ndarray) -> dict[str, object]:
        seq, total, state, mode = self.mission_state(idx)
        return {"seq": seq, "total": total, "mission_state": state, "mission_mode": mode}

    def _vfr_hud(self, idx: np.ndarray) -> dict[str, object]:
        f = self.fleet
        s = f.state[idx]
        sp = np.hypot(s[:, 3], s[:, 4])
        _, _, alt = self.frame.to_geodetic(s[:, 0:3])
        return {
            "airspeed": sp,
            "groundspeed": sp,
            "heading": _cdeg(f.yaw[idx]) // 100,
            "throttle": np.where(f.armed[idx], 50, 0),
            "alt": alt,
            "climb": s[:, 5],
        }
