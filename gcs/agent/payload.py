"""The agents' state payload: one vehicle's time-stamped state, 68 bytes, little-endian.

=======  ====  ======  ==========================================================
offset   size  type    field
=======  ====  ======  ==========================================================
0        1     u8      version (1)
1        1     u8      flags: bit 0 ``flying`` (the agent flies the law), bit 1
                       ``holding`` (it lost its neighbours or the broker); others 0
2        2     u16     vehicle id (the MAVLink sysid, 1..255)
4        4     u32     mission tag: the first 4 bytes of the SHA-256 of the mission
                       source, big-endian (who flies another mission is no neighbour)
8        4     u32     sequence number (wraps)
12       8     f64     stamp: the time the state describes, UNIX seconds on the shared
                       time base (docs/agents.md, clocks)
20       48    6×f64   x, y, z (m), v_x, v_y, v_z (m/s): ENU in the common frame
=======  ====  ======  ==========================================================

:func:`decode` checks the format (length, version, flags, id range, every number finite)
and raises :class:`PayloadError` with a ``kind``; whether the state is plausible (range,
speed, time, reachable) is the neighbour table's business (:mod:`gcs.agent.neighbours`).
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass

import numpy as np

VERSION = 1
FLYING = 1
HOLDING = 2
_FLAGS = FLYING | HOLDING
_FORMAT = struct.Struct("<BBHIId6d")
SIZE = _FORMAT.size
"""Bytes of one payload (68)."""


class PayloadError(ValueError):
    """A payload that is not a state of this format; ``kind`` names why."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


@dataclass(frozen=True)
class AgentState:
    """One published state. ``state`` (6,) ENU ξ, ζ; ``stamp`` UNIX s."""

    vehicle: int
    mission: int
    seq: int
    stamp: float
    state: np.ndarray
    flying: bool = False
    holding: bool = False


def mission_tag(source: str) -> int:
    """The 32-bit tag of a mission source text (first 4 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(source.encode()).digest()[:4], "big")


def encode(s: AgentState) -> bytes:
    flags = (FLYING if s.flying else 0) | (HOLDING if s.holding else 0)
    x = np.asarray(s.state, dtype=float).reshape(6)
    return _FORMAT.pack(
        VERSION,
        flags,
        s.vehicle,
        s.mission & 0xFFFFFFFF,
        s.seq & 0xFFFFFFFF,
        s.stamp,
        *(float(v) for v in x),
    )


def decode(data: bytes) -> AgentState:
    """The state in ``data``; :class:`PayloadError` if it is not a valid payload."""
    if len(data) != SIZE:
        raise PayloadError("size", f"{len(data)} bytes, expected {SIZE}")
    version, flags, vid, mission, seq, stamp, *x = _FORMAT.unpack(data)
    if version != VERSION:
        raise PayloadError("version", f"version {version}, expected {VERSION}")
    if flags & ~_FLAGS:
        raise PayloadError("flags", f"unknown flag bits 0x{flags:02x}")
    if not 1 <= vid <= 255:
        raise PayloadError("vehicle", f"vehicle id {vid} outside 1..255")
    if not (math.isfinite(stamp) and all(math.isfinite(v) for v in x)):
        raise PayloadError("non_finite", "a NaN or infinite stamp or state")
    return AgentState(
        vid, mission, seq, stamp, np.array(x), bool(flags & FLYING), bool(flags & HOLDING)
    )
