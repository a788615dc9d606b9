"""Hostile MAVLink traffic for the simulated vehicles, and the invariants it must not break.

Used by ``tests/test_vehicle_fuzz.py`` and ``benchmarks/bench_vehicle_fuzz.py``.

:class:`HostileTraffic` draws datagrams from a seeded :class:`random.Random`: random
bytes, oversize datagrams, frames of any message of the common dialect with random
payload bytes (valid CRC, so every field can hold any bit pattern: NaN, inf,
denormals, huge integers), and typed COMMAND_LONG/COMMAND_INT, PARAM_SET, parameter
and mission protocol messages, setpoints and odd messages whose fields come from a pool
of hostile values; some datagrams concatenate many frames. Each datagram carries its
kind so a soak can report per kind. :func:`check_invariants` asserts what no input may
break: finite state inside the vehicles' own limits and parameters inside their ranges.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol.codec import encode
from protocol.crc import mcrf4xx
from protocol.enums import MavCmd
from protocol.messages import (
    CommandInt,
    CommandLong,
    Heartbeat,
    Message,
    MissionClearAll,
    MissionCount,
    MissionItem,
    MissionItemInt,
    MissionRequestInt,
    MissionRequestList,
    MissionSetCurrent,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    Ping,
    SetMode,
    SetPositionTargetGlobalInt,
    SetPositionTargetLocalNed,
    Timesync,
)
from vehicle_sim.engine import SitlEngine
from vehicle_sim.mavlink_surface import MAX_SPEED
from vehicle_sim.params import LIMIT_PAIRS

__all__ = ["KINDS", "Datagram", "Envelope", "HostileTraffic", "check_invariants", "x25"]

KINDS = (
    "garbage",
    "oversize",
    "raw_frame",
    "command",
    "param_set",
    "param_request",
    "mission",
    "setpoint",
    "misc",
    "multi",
)

_WEIGHTS = (10, 0.3, 20, 20, 15, 4, 14, 10, 4, 3)

_COMMANDS = [int(c) for c in MavCmd] + [0, 1, 65535, 511, 510, 512, 520, 176, 178, 300, 400]
_MASKS = (0x0DF8, 0x0DC7, 0x0DC0, 0x0FF8, 0x0DE3, 0x09F8, 0x0000, 0xFFFF, 0x0C00, 0x01C7)
_PLAIN_FLOATS = (0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 10.0, 100.0, 70000.0, 65536.0, 21196.0)
_HOSTILE_FLOATS = (
    math.nan,
    math.inf,
    -math.inf,
    3.4e38,
    -3.4e38,
    1e30,
    -1e30,
    2.0**31,
    -(2.0**31),
    1e-45,
    1e7,
    -1e7,
)


x25 = mcrf4xx
"""MAVLink's CRC-16/MCRF4XX (X.25): ``x25(data, crc=0xFFFF)`` (:func:`protocol.crc.mcrf4xx`)."""


_MSGIDS = sorted(mavlink.mavlink_map)
_SIZES = {i: mavlink.mavlink_map[i].unpacker.size for i in _MSGIDS}
_EXTRA = {i: mavlink.mavlink_map[i].crc_extra for i in _MSGIDS}
_HANDLED_IDS = [0, 4, 11, 20, 21, 23, 39, 40, 41, 43, 44, 45, 47, 51, 73, 75, 76, 84, 86, 111]


@dataclass(frozen=True, slots=True)
class Datagram:
    kind: str
    data: bytes
    peer: int


@dataclass
class HostileTraffic:
    """Seeded hostile datagrams for a fleet of system ids ``sysids`` (see the module doc)."""

    seed: int
    sysids: tuple[int, ...]
    param_names: tuple[str, ...]
    peers: int = 4
    rng: random.Random = field(init=False)
    _seq: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    # -- values ------------------------------------------------------------------------
    def f(self) -> float:
        """A float parameter: plain, hostile or random (NaN and inf included)."""
        r = self.rng
        u = r.random()
        if u < 0.35:
            return r.choice(_PLAIN_FLOATS)
        if u < 0.7:
            return r.choice(_HOSTILE_FLOATS)
        if u < 0.85:
            return r.uniform(-200.0, 200.0)
        return r.uniform(-1e6, 1e6)

    def u8(self) -> int:
        return self.rng.choice((0, 1, 255, self.rng.randrange(256)))

    def target(self) -> int:
        r = self.rng
        u = r.random()
        if u < 0.75:
            return r.choice(self.sysids)
        return 0 if u < 0.9 else r.randrange(256)

    def i32(self) -> int:
        r = self.rng
        return r.choice((0, 1, -1, 2**31 - 1, -(2**31), r.randrange(-(2**31), 2**31)))

    def lat(self) -> int:
        r = self.rng
        return r.choice(
            (473977420, 0, 900_000_001, -(2**31), 2**31 - 1, r.randrange(-(2**31), 2**31))
        )

    # -- frames ------------------------------------------------------------------------
    def _encode(self, msg: Message) -> bytes:
        self._seq = (self._seq + 1) & 0xFF
        r = self.rng
        system = 245 if r.random() < 0.9 else r.randrange(1, 256)
        return encode(msg, system=system, component=190, seq=self._seq)

    def raw_frame(self) -> bytes:
        """A MAVLink 2 frame of a random message with random payload bytes and a valid CRC."""
        r = self.rng
        msgid = r.choice(_HANDLED_IDS) if r.random() < 0.6 else r.choice(_MSGIDS)
        size = _SIZES[msgid]
        plen = size if r.random() < 0.7 else r.randrange(0, min(255, size + 10) + 1)
        payload = bytearray(r.randbytes(plen))
        if plen >= 2 and r.random() < 0.7:  # often address it to a vehicle of ours
            # target_system/component sit after the wider fields: unknown offset, so
            # sprinkle sysids over the payload instead
            for _ in range(2):
                payload[r.randrange(plen)] = r.choice(self.sysids)
        self._seq = (self._seq + 1) & 0xFF
        hdr = bytes(
            (
                plen,
                0,
                0,
                self._seq,
                r.choice((245, r.randrange(256))),
                190,
                msgid & 0xFF,
                (msgid >> 8) & 0xFF,
                msgid >> 16,
            )
        )
        crc = x25(bytes((_EXTRA[msgid],)), x25(hdr + payload))
        return b"\xfd" + hdr + payload + struct.pack("<H", crc)

    def command(self) -> bytes:
        r = self.rng
        cmd = r.choice(_COMMANDS) if r.random() < 0.9 else r.randrange(65536)
        if r.random() < 0.7:
            msg: Message = CommandLong(
                self.target(), r.choice((0, 1, 1, 1)), cmd, self.u8(), *(self.f() for _ in range(7))
            )
        else:
            msg = CommandInt(
                self.target(),
                r.choice((0, 1, 1)),
                r.choice((0, 1, 3, 5, 6, r.randrange(256))),
                cmd,
                self.u8(),
                self.u8(),
                *(self.f() for _ in range(4)),
                self.lat(),
                self.lat(),
                self.f(),
            )
        return self._encode(msg)

    def param_set(self) -> bytes:
        r = self.rng
        name = r.choice(self.param_names) if r.random() < 0.9 else r.choice(("", "X" * 16, "SIM_"))
        return self._encode(
            ParamSet(self.target(), r.choice((0, 1)), name, self.f(), r.choice((9, 6, 9, 0)))
        )

    def param_request(self) -> bytes:
        r = self.rng
        if r.random() < 0.5:
            return self._encode(ParamRequestList(self.target(), r.choice((0, 1))))
        name = r.choice(self.param_names) if r.random() < 0.5 else "NO_SUCH"
        index = r.choice((-1, -1, 0, 5, 29, 30, 1000, 32767, -32768))
        return self._encode(ParamRequestRead(self.target(), 1, name, index))

    def mission(self) -> bytes:
        r = self.rng
        t = self.target()
        mt = r.choice((0, 0, 0, 1, 2, 255))
        u = r.random()
        if u < 0.2:
            msg: Message = MissionCount(t, 1, r.choice((0, 1, 2, 3, 5, 2000, 2001, 65535)), mt)
        elif u < 0.65:
            msg = MissionItemInt(
                t,
                1,
                r.choice((0, 1, 2, 3, 4, r.randrange(65536))),
                r.choice((0, 3, 6, 5, 1, r.randrange(256))),
                r.choice((16, 17, 19, 21, 22, 20, 178, 177, 200, r.randrange(65536))),
                r.choice((0, 1)),
                1,
                *(self.f() for _ in range(4)),
                self.lat(),
                self.lat(),
                self.f(),
                mt,
            )
        elif u < 0.75:
            msg = MissionRequestList(t, 1, mt)
        elif u < 0.85:
            msg = MissionRequestInt(t, 1, r.choice((0, 1, 5, 65535)), mt)
        elif u < 0.9:
            msg = MissionClearAll(t, 1, mt)
        elif u < 0.95:
            msg = MissionSetCurrent(t, 1, r.choice((0, 1, 65535)))
        else:
            msg = MissionItem(t, 1, 0, 0, 16, 0, 1, *(self.f() for _ in range(7)), mt)
        return self._encode(msg)

    def setpoint(self) -> bytes:
        r = self.rng
        mask = r.choice(_MASKS) if r.random() < 0.85 else r.randrange(65536)
        if r.random() < 0.6:
            msg: Message = SetPositionTargetLocalNed(
                r.randrange(2**32),
                self.target(),
                1,
                r.choice((1, 7, 8, 9, 0, 5, r.randrange(256))),
                mask,
                *(self.f() for _ in range(11)),
            )
        else:
            msg = SetPositionTargetGlobalInt(
                r.randrange(2**32),
                self.target(),
                1,
                r.choice((5, 6, 11, 0, 3, 1, r.randrange(256))),
                mask,
                self.lat(),
                self.lat(),
                *(self.f() for _ in range(9)),
            )
        return self._encode(msg)

    def misc(self) -> bytes:
        r = self.rng
        u = r.random()
        if u < 0.3:
            msg: Message = Timesync(r.choice((0, 0, 5, -1)), r.randrange(-(2**63), 2**63))
        elif u < 0.5:
            msg = Ping(r.randrange(2**64), r.randrange(2**32), r.choice((0, 1)), r.choice((0, 1)))
        elif u < 0.8:
            msg = SetMode(self.target(), r.choice((0, 1, 129, 255)), r.randrange(2**32))
        else:
            msg = Heartbeat(6, 8, 0, 0, 4, 3)
        return self._encode(msg)

    # -- datagrams ---------------------------------------------------------------------
    def one(self, kind: str) -> bytes:
        r = self.rng
        if kind == "garbage":
            n = r.choice((0, 1, 2, 10, 12, 50, r.randrange(300)))
            data = bytearray(r.randbytes(n))
            if n and r.random() < 0.5:
                data[0] = r.choice((0xFD, 0xFE))
            return bytes(data)
        if kind == "oversize":
            return r.randbytes(r.randrange(9000, 65508))
        if kind == "multi":
            parts = [
                self.one(r.choice(("raw_frame", "command", "param_set", "mission", "setpoint")))
                for _ in range(r.randrange(2, 20))
            ]
            return b"".join(parts)
        return getattr(self, kind)()

    def next(self) -> Datagram:
        r = self.rng
        kind = r.choices(KINDS, _WEIGHTS)[0]
        return Datagram(kind, self.one(kind), r.randrange(self.peers))


@dataclass
class Envelope:
    """The largest limits each vehicle has had (a lowered limit binds only from then on)."""

    vmax: np.ndarray
    vz_min: np.ndarray
    vz_max: np.ndarray
    speed0: np.ndarray
    climb0: np.ndarray

    @classmethod
    def of(cls, eng: SitlEngine) -> Envelope:
        p = eng.params
        s = eng.fleet.state
        return cls(
            p.array("SIM_V_MAX").copy(),
            p.array("SIM_VZ_MIN").copy(),
            p.array("SIM_VZ_MAX").copy(),
            np.hypot(s[:, 3], s[:, 4]),
            np.abs(s[:, 5]),
        )

    def widen(self, eng: SitlEngine) -> None:
        p = eng.params
        np.maximum(self.vmax, p.array("SIM_V_MAX"), out=self.vmax)
        np.minimum(self.vz_min, p.array("SIM_VZ_MIN"), out=self.vz_min)
        np.maximum(self.vz_max, p.array("SIM_VZ_MAX"), out=self.vz_max)


def check_invariants(eng: SitlEngine, env: Envelope | None = None) -> None:
    """Assert what no input may break (see the module docstring)."""
    f = eng.fleet
    for name in ("state", "refs", "target_pos", "target_vel", "target_speed", "yaw"):
        arr = getattr(f, name)
        assert np.isfinite(arr).all(), f"non-finite fleet.{name}: {arr}"
    sp_used = f.sp_kind != 0
    assert np.isfinite(f.sp_pos[sp_used]).all() and np.isfinite(f.sp_vel[sp_used]).all()
    s = f.state
    assert (np.abs(s[:, 0:2]) < 2e6).all(), s
    assert (np.abs(s[:, 2]) < 1e5).all(), s
    p = eng.params
    for spec in p.specs:
        if spec.read_only:
            continue
        v = p.array(spec.name)
        ok = (np.isfinite(v) & (v >= spec.min) & (v <= spec.max)) | (v == spec.default)
        assert ok.all(), f"{spec.name} = {v}"
    for lo, hi in LIMIT_PAIRS:
        assert (p.array(lo) < p.array(hi)).all(), (lo, p.array(lo), hi, p.array(hi))
    speed = np.hypot(s[:, 3], s[:, 4])
    raw = p.array("SIM_CLAMP_SP") == 0
    # setpoints passed raw are still bounded by MAX_SPEED (plus a position loop at v_max)
    assert (speed[raw] <= 2 * math.sqrt(2) * MAX_SPEED + 1.0).all(), speed
    if env is not None:
        env.widen(eng)
        # a vehicle that flew raw setpoints keeps that speed until its limits slow it
        np.maximum(env.speed0, np.where(raw, speed, 0.0), out=env.speed0)
        lim = np.maximum(env.vmax, env.speed0) * 1.0001 + 1e-6
        clamped = ~raw
        assert (speed[clamped] <= lim[clamped]).all(), (speed, lim)
        # vertical: the climb clamp bounds the steady climb rate; the second-order
        # altitude loop may overshoot it, by less than the limit itself
        climb = np.abs(s[:, 5])
        np.maximum(env.climb0, np.where(raw, climb, 0.0), out=env.climb0)
        zlim = 2.0 * np.maximum(np.maximum(-env.vz_min, env.vz_max), env.climb0) + 1.0
        assert (climb[clamped] <= zlim[clamped]).all(), (climb, zlim)
