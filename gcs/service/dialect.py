"""Each vehicle's autopilot dialect, as its HEARTBEAT tells it: engage, hold, references.

The service flies PX4 and ArduPilot vehicles side by side. A vehicle's dialect
(:class:`protocol.dialect.Dialect`) is what its last autopilot HEARTBEAT says
(``autopilot`` and ``type``); before one arrives, and for an autopilot that is neither, it
is PX4's (the service's original and only dialect). What differs:

* **engage**: PX4 OFFBOARD (DO_SET_MODE main 6), ArduPilot GUIDED (DO_SET_MODE param2
  4 on Copter, 15 on Plane); "engaged" is read back from the HEARTBEAT's custom_mode;
* **hold** (stop, end of flight): PX4 HOLD (AUTO.LOITER), ArduPilot LOITER (5 / 12);
* **references**: PX4 velocity + altitude (or climb rate) setpoints, ArduCopter velocity
  setpoints with the climb rate that reproduces the altitude reference, ArduPlane the
  three GUIDED_CHANGE_* commands (speed, course, altitude). The same physical
  references (v_xc, v_yc, z_c) in every dialect, after the same setpoint guard.

ArduPlane answers every GUIDED_CHANGE_* with a COMMAND_ACK; the service does not wait for
them (a reference is superseded a tick later) but counts them: :class:`ReferenceAcks`.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field

import numpy as np

from fcbase.errors import LinkTimeoutError
from protocol.dialect import COPTER_VELOCITY_MASK, PLANE_COMMANDS, Dialect, dialect_of
from protocol.enums import MavCmd, MavFrame, MavResult

log = logging.getLogger("gcs.service")

__all__ = [
    "ReferenceAcks",
    "dialect",
    "engage",
    "engaged",
    "hold",
    "split",
]


@dataclass
class ReferenceAcks:
    """COMMAND_ACKs of the fire-and-forget reference commands (ArduPlane GUIDED_CHANGE_*)."""

    accepted: int = 0
    refused: dict[int, int] = field(default_factory=dict)
    """Refusals by MAV_RESULT."""

    def add(self, result: int) -> None:
        if result == MavResult.ACCEPTED:
            self.accepted += 1
        elif result != MavResult.IN_PROGRESS:
            self.refused[int(result)] = self.refused.get(int(result), 0) + 1


def dialect(status) -> Dialect:
    """The dialect of a vehicle whose last autopilot HEARTBEAT is in ``status``
    (:class:`gcs.service.link.VehicleStatus`)."""
    return dialect_of(status.autopilot, status.mav_type) or Dialect.PX4


def engaged(status) -> bool:
    """The vehicle reports the mode in which it follows the service (OFFBOARD, GUIDED)."""
    return dialect(status).is_guided(status.custom_mode)


async def _set_mode(link, custom_mode: int, **kw) -> bool:
    d = dialect(link.status)
    params = d.set_mode_params(custom_mode, link.status.armed)
    ack = await link.command(MavCmd.DO_SET_MODE, params, **kw)
    return ack.result == MavResult.ACCEPTED


async def engage(link, **kw) -> bool:
    """Ask the vehicle of ``link`` (:class:`gcs.service.link.VehicleLink`) for OFFBOARD or
    GUIDED; True if it accepted. Raises LinkTimeoutError when no ACK comes."""
    d = dialect(link.status)
    ok = await _set_mode(link, d.guided_custom_mode, **kw)
    if not ok:
        log.warning(
            "vehicle %d refused %s",
            link.expected_sysid,
            "OFFBOARD" if d is Dialect.PX4 else "GUIDED",
        )
    return ok


async def hold(link, **kw) -> None:
    """Command PX4 HOLD or ArduPilot LOITER (a refusal is logged, a timeout ignored)."""
    d = dialect(link.status)
    with contextlib.suppress(LinkTimeoutError):
        if not await _set_mode(link, d.hold_custom_mode, **kw):
            log.warning(
                "vehicle %d refused %s",
                link.expected_sysid,
                "HOLD" if d is Dialect.PX4 else "LOITER",
            )


def split(links, idx: np.ndarray) -> dict[Dialect, np.ndarray]:
    """The vehicle indices ``idx`` grouped by dialect (groups in Dialect order, none empty)."""
    by = np.array([list(Dialect).index(dialect(links[i].status)) for i in idx.tolist()], dtype=int)
    out = {}
    for j, d in enumerate(Dialect):
        sel = idx[by == j]
        if sel.size:
            out[d] = sel
    return out


def copter_fields(refs: np.ndarray, climb_up: np.ndarray) -> dict[str, object]:
    """SET_POSITION_TARGET_LOCAL_NED fields (besides the addressing) of ArduCopter velocity
    setpoints: rows of ``refs`` (m, 3) ENU and climb rates ``climb_up`` (m,) m/s up."""
    return {
        "coordinate_frame": MavFrame.LOCAL_NED,
        "type_mask": COPTER_VELOCITY_MASK,
        "vx": refs[:, 1],
        "vy": refs[:, 0],
        "vz": -climb_up,
    }


PLANE_ORDER = PLANE_COMMANDS
