"""The MAVLink mission protocol (vehicle side) and the MISSION-mode executor.

Protocol (``MISSION_*``, INT items only, mission type 0):

* upload: MISSION_COUNT → the vehicle requests every item with MISSION_REQUEST_INT →
  MISSION_ITEM_INT → after the last item the whole mission is validated and either
  replaces the stored one (MISSION_ACK ACCEPTED) or is rejected entirely with an error
  code; a partial mission is never kept. Duplicate or out-of-order items are answered by
  re-requesting the expected one; a repeated COUNT restarts the upload; a repeated last
  item after completion is acknowledged again. While an upload is in progress (an item
  within :data:`UPLOAD_TIMEOUT` s) a MISSION_COUNT from another partner is refused with
  MISSION_ACK DENIED, as PX4 ignores it while busy, so a third party cannot keep
  restarting someone else's upload; items from anyone but the partner are ignored.
  Legacy MISSION_ITEM / MISSION_REQUEST are refused with MISSION_ACK UNSUPPORTED.
* download: MISSION_REQUEST_LIST → MISSION_COUNT, MISSION_REQUEST_INT → MISSION_ITEM_INT.
* MISSION_CLEAR_ALL, MISSION_SET_CURRENT (and MAV_CMD_DO_SET_MISSION_CURRENT).

Items: NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND and
NAV_RETURN_TO_LAUNCH are flown; DO_CHANGE_SPEED is applied; every other non-NAV item
(id ≥ 100, e.g. camera or gimbal actions MAVSDK adds) is accepted and skipped, except
DO_JUMP, which is refused. Any other NAV command, or a position frame other than
GLOBAL(_INT) / GLOBAL_RELATIVE_ALT(_INT), rejects the upload, and so does an item whose
altitude is infinite or more than :data:`MAX_ITEM_ALTITUDE` m from the origin's
(INVALID_PARAM7; NaN still means "the current altitude") or whose hold time, acceptance
radius or speed is infinite (INVALID_PARAM1/2). Every refusal (an ACK other than
ACCEPTED) is counted (``mission_refused``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from protocol.enums import (
    MavCmd,
    MavFrame,
    MavMissionResult,
    MavMissionType,
    MavResult,
    MavSeverity,
    MissionState,
)
from protocol.geo import LocalFrame
from protocol.messages import (
    Message,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionCurrent,
    MissionItem,
    MissionItemInt,
    MissionItemReached,
    MissionRequest,
    MissionRequestInt,
    MissionRequestList,
    MissionSetCurrent,
)
from vehicle_sim.budget import Rejections
from vehicle_sim.fleet import Fleet
from vehicle_sim.modes import Guidance, Mode

__all__ = [
    "MAX_ITEMS",
    "MAX_ITEM_ALTITUDE",
    "UPLOAD_TIMEOUT",
    "MissionExecutor",
    "MissionProtocol",
    "MissionStore",
    "Steering",
]

MAX_ITEMS = 2000
"""Largest mission accepted (MISSION_ACK NO_SPACE above)."""
UPLOAD_TIMEOUT = 5.0
"""s of silence after which an upload in progress may be taken over (PX4's 5 s)."""
MAX_ITEM_ALTITUDE = 1e4
"""Largest |altitude| of a flown item, m (relative to home or to the origin's AMSL)."""

_FLOWN = {
    MavCmd.NAV_WAYPOINT,
    MavCmd.NAV_LOITER_UNLIM,
    MavCmd.NAV_LOITER_TIME,
    MavCmd.NAV_TAKEOFF,
    MavCmd.NAV_LAND,
    MavCmd.NAV_RETURN_TO_LAUNCH,
}
_NEEDS_POSITION = _FLOWN - {MavCmd.NAV_RETURN_TO_LAUNCH}
_GLOBAL_FRAMES = {
    MavFrame.GLOBAL,
    MavFrame.GLOBAL_INT,
    MavFrame.GLOBAL_RELATIVE_ALT,
    MavFrame.GLOBAL_RELATIVE_ALT_INT,
}
_RELATIVE = {MavFrame.GLOBAL_RELATIVE_ALT, MavFrame.GLOBAL_RELATIVE_ALT_INT}


class MissionStore:
    """The stored mission of each of n vehicles and its current item."""

    def __init__(self, n: int) -> None:
        self.items: list[tuple[MissionItemInt, ...]] = [() for _ in range(n)]
        self.total = np.zeros(n, dtype=np.int64)
        """(n,) ``len(items[k])``, for the vectorised MISSION_CURRENT."""
        self.current = np.zeros(n, dtype=np.int64)
        self.complete = np.zeros(n, dtype=bool)

    def set(self, k: int, items: tuple[MissionItemInt, ...]) -> None:
        self.items[k] = items
        self.total[k] = len(items)
        self.current[k] = next((i for i, it in enumerate(items) if it.current), 0)
        self.complete[k] = False

    def clear(self, k: int) -> None:
        self.set(k, ())


def validate(  # noqa: PLR0911 - one refusal per check
    items: tuple[MissionItemInt, ...], alt0: float = 0.0
) -> tuple[MavMissionResult, str]:
    """Whether a complete upload can be flown: (result, reason).

    ``alt0`` is the fleet origin's altitude AMSL (m), to bound absolute altitudes.
    """
    for it in items:
        cmd = it.command
        if cmd == MavCmd.DO_JUMP:
            return MavMissionResult.UNSUPPORTED, f"item {it.seq}: DO_JUMP not supported"
        if cmd >= 100:
            continue
        if cmd not in _FLOWN:
            return MavMissionResult.UNSUPPORTED, f"item {it.seq}: command {cmd} not supported"
        if cmd in _NEEDS_POSITION:
            if it.frame not in _GLOBAL_FRAMES:
                return MavMissionResult.UNSUPPORTED_FRAME, f"item {it.seq}: frame {it.frame}"
            if abs(it.x) > 900_000_000 or abs(it.y) > 1_800_000_000:
                return MavMissionResult.INVALID, f"item {it.seq}: lat/lon out of range"
            z = it.z if it.frame in _RELATIVE else it.z - alt0
            if not math.isnan(z) and not abs(z) <= MAX_ITEM_ALTITUDE:
                return MavMissionResult.INVALID_PARAM7, f"item {it.seq}: altitude {it.z:g}"
        if math.isinf(it.param1):
            return MavMissionResult.INVALID_PARAM1, f"item {it.seq}: param1 infinite"
        if math.isinf(it.param2):
            return MavMissionResult.INVALID_PARAM2, f"item {it.seq}: param2 infinite"
    return MavMissionResult.ACCEPTED, ""


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list[MissionItemInt]
    active_at: float = 0.0


class MissionProtocol:
    """Vehicle side of the mission protocol for every vehicle of a fleet.

    ``handle(k, msg)`` returns the replies (addressed to the sender). ``on_change(k)``
    is called when vehicle k's stored mission is replaced or cleared. ``alt0`` is the
    fleet origin's altitude AMSL (m); ``rejections`` counts refusals (kind
    ``mission_refused``); ``now`` is the sim-time source (s) that times uploads out.
    """

    def __init__(
        self,
        store: MissionStore,
        on_change: Callable[[int], None],
        notify: Callable[[int, int, str], None],
        *,
        alt0: float = 0.0,
        rejections: Rejections | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        self.alt0 = alt0
        self.now = now if now is not None else (lambda: 0.0)
        self.rejections = rejections
        self.store = store
        self.on_change = on_change
        self.notify = notify
        self._uploads: dict[int, _Upload] = {}
        self._done: dict[int, tuple[tuple[int, int], int]] = {}

    @staticmethod
    def _ack(msg: Message, result: int, mission_type: int = 0) -> MissionAck:
        return MissionAck(msg.src_system, msg.src_component, int(result), mission_type)

    def handle(self, k: int, msg: Message) -> list[Message]:
        """Vehicle k's replies to one mission-protocol message."""
        out = self._handle(k, msg)
        rej = self.rejections
        if rej is not None:
            for r in out:
                if isinstance(r, MissionAck) and r.type != MavMissionResult.ACCEPTED:
                    rej.add(k, "mission_refused")
        return out

    def _handle(self, k: int, msg: Message) -> list[Message]:  # noqa: PLR0911
        st = self.store
        partner = (msg.src_system, msg.src_component)
        if isinstance(msg, MissionCount):
            if msg.mission_type != MavMissionType.MISSION:
                return [self._ack(msg, MavMissionResult.UNSUPPORTED, msg.mission_type)]
            up = self._uploads.get(k)
            if (
                up is not None
                and up.partner != partner
                and self.now() - up.active_at < UPLOAD_TIMEOUT
            ):
                return [self._ack(msg, MavMissionResult.DENIED)]  # busy with someone else
            self._done.pop(k, None)
            if msg.count == 0:
                self._uploads.pop(k, None)
                st.clear(k)
                self.on_change(k)
                return [self._ack(msg, MavMissionResult.ACCEPTED)]
            if msg.count > MAX_ITEMS:
                return [self._ack(msg, MavMissionResult.NO_SPACE)]
            self._uploads[k] = _Upload(partner, msg.count, [], self.now())
            return [MissionRequestInt(msg.src_system, msg.src_component, 0, 0)]
        if isinstance(msg, MissionItemInt):
            return self._item(k, msg, partner)
        if isinstance(msg, MissionItem):
            self._uploads.pop(k, None)
            return [self._ack(msg, MavMissionResult.UNSUPPORTED, msg.mission_type)]
        if isinstance(msg, MissionRequestList):
            if msg.mission_type != MavMissionType.MISSION:
                return [MissionCount(msg.src_system, msg.src_component, 0, msg.mission_type)]
            return [MissionCount(msg.src_system, msg.src_component, len(st.items[k]), 0)]
        if isinstance(msg, MissionRequestInt):
            items = st.items[k]
            if msg.mission_type != MavMissionType.MISSION or not 0 <= msg.seq < len(items):
                return [self._ack(msg, MavMissionResult.INVALID_SEQUENCE, msg.mission_type)]
            it = items[msg.seq]
            return [
                replace(
                    it,
                    target_system=msg.src_system,
                    target_component=msg.src_component,
                    current=int(msg.seq == st.current[k]),
                    mission_type=0,
                )
            ]
        if isinstance(msg, MissionRequest):
            return [self._ack(msg, MavMissionResult.UNSUPPORTED, msg.mission_type)]
        if isinstance(msg, MissionClearAll):
            if msg.mission_type not in (MavMissionType.MISSION, MavMissionType.ALL):
                return [self._ack(msg, MavMissionResult.UNSUPPORTED, msg.mission_type)]
            self._uploads.pop(k, None)
            st.clear(k)
            self.on_change(k)
            return [self._ack(msg, MavMissionResult.ACCEPTED, msg.mission_type)]
        if isinstance(msg, MissionSetCurrent):
            self.set_current(k, msg.seq)
            return []
        return []  # MISSION_ACK after a download: nothing to do

    def set_current(self, k: int, seq: int) -> bool:
        """Make item ``seq`` current; False (and a STATUSTEXT) if there is no such item."""
        st = self.store
        if not 0 <= seq < len(st.items[k]):
            self.notify(k, MavSeverity.WARNING, f"Mission: no item {seq}")
            return False
        st.current[k] = seq
        st.complete[k] = False
        self.on_change(k)
        return True

    def _item(  # noqa: PLR0911
        self, k: int, msg: MissionItemInt, partner: tuple[int, int]
    ) -> list[Message]:
        up = self._uploads.get(k)
        if up is None or up.partner != partner:
            done = self._done.get(k)
            if done is not None and done[0] == partner and msg.seq == done[1] - 1:
                return [self._ack(msg, MavMissionResult.ACCEPTED)]  # our ACK was lost
            return []
        if msg.mission_type != MavMissionType.MISSION:
            self._uploads.pop(k, None)
            return [self._ack(msg, MavMissionResult.UNSUPPORTED, msg.mission_type)]
        up.active_at = self.now()
        expected = len(up.items)
        if msg.seq != expected:
            return [MissionRequestInt(partner[0], partner[1], expected, 0)]
        up.items.append(msg)
        if len(up.items) < up.count:
            return [MissionRequestInt(partner[0], partner[1], len(up.items), 0)]
        del self._uploads[k]
        items = tuple(up.items)
        result, why = validate(items, self.alt0)
        if result != MavMissionResult.ACCEPTED:
            self.notify(k, MavSeverity.WARNING, f"Mission rejected: {why}"[:50])
            return [self._ack(msg, result)]
        self.store.set(k, items)
        self._done[k] = (partner, up.count)
        self.on_change(k)
        return [self._ack(msg, MavMissionResult.ACCEPTED)]


class Steering(Protocol):
    """What the executor asks of the autopilot, per vehicle k (ENU points in m, speeds in m/s).

    :class:`vehicle_sim.autopilot.Autopilot` provides it and binds itself with
    :meth:`MissionExecutor.bind`; typing against this protocol keeps the import one-way
    (autopilot imports missions, not back).
    """

    def hold_here(self, k: int) -> None: ...

    def hold_at(self, k: int, point: np.ndarray) -> None: ...

    def goto(self, k: int, point: np.ndarray, speed: float, accept: float) -> None: ...

    def start_takeoff(self, k: int, z_target: float) -> None: ...

    def start_landing(self, k: int, xy: np.ndarray | None = None) -> None: ...

    def set_mode(self, k: int, mode: Mode) -> MavResult: ...

    def change_speed(self, k: int, speed: float) -> MavResult: ...


class MissionExecutor:
    """Flies the stored mission of vehicles in MISSION mode (see the module docstring).

    Args:
        store: the missions.
        fleet: the fleet.
        frame: the fleet's ENU frame (to place global items).
        emit: ``emit(k, msg)`` sends vehicle k's MISSION_CURRENT / MISSION_ITEM_REACHED.
        now: sim-time source, s.
    """

    def __init__(
        self,
        store: MissionStore,
        fleet: Fleet,
        frame: LocalFrame,
        emit: Callable[[int, Message], None],
        now: Callable[[], float],
    ) -> None:
        self.store = store
        self.fleet = fleet
        self.frame = frame
        self.emit = emit
        self.now = now
        self.ap: Steering | None = None
        self.land_pending = np.zeros(fleet.n, dtype=bool)

    def bind(self, autopilot: Steering) -> None:
        self.ap = autopilot

    def has_mission(self, k: int) -> bool:
        return bool(self.store.items[k])

    def state(self, k: int) -> MissionState:
        st = self.store
        if not st.items[k]:
            return MissionState.NO_MISSION
        if st.complete[k]:
            return MissionState.COMPLETE
        if self.fleet.mode[k] == Mode.MISSION:
            return MissionState.ACTIVE
        return MissionState.NOT_STARTED

    def current_message(self, k: int) -> MissionCurrent:
        st = self.store
        return MissionCurrent(
            int(st.current[k]),
            len(st.items[k]),
            int(self.state(k)),
            1 if self.fleet.mode[k] == Mode.MISSION else 0,
        )

    def current_arrays(self, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        """(seq, total, mission_state, mission_mode) (m,) of vehicles ``idx``: the fields of
        :meth:`current_message` for each, in arrays (the MISSION_CURRENT stream)."""
        st = self.store
        total = st.total[idx]
        flying = self.fleet.mode[idx] == Mode.MISSION
        state = np.where(
            total == 0,
            int(MissionState.NO_MISSION),
            np.where(
                st.complete[idx],
                int(MissionState.COMPLETE),
                np.where(flying, int(MissionState.ACTIVE), int(MissionState.NOT_STARTED)),
            ),
        )
        return st.current[idx], total, state, flying.astype(np.int64)

    def position(self, k: int, it: MissionItemInt) -> np.ndarray:
        """ENU target of a global item; 0/0 lat/lon or NaN altitude mean "where I am"."""
        f = self.fleet
        p = f.state[k, 0:3].copy()
        if it.x != 0 or it.y != 0:
            enu = self.frame.to_enu(it.x * 1e-7, it.y * 1e-7, self.frame.alt0)
            p[0:2] = enu[0:2]
        if math.isfinite(it.z):
            p[2] = f.ground_z[k] + it.z if it.frame in _RELATIVE else it.z - self.frame.alt0
        return p

    # -- execution ---------------------------------------------------------------------
    def start(self, k: int) -> None:
        if self.store.complete[k]:
            self.store.current[k] = 0
            self.store.complete[k] = False
        self.activate(k, int(self.store.current[k]))

    def advance(self, k: int) -> None:
        self.activate(k, int(self.store.current[k]) + 1)

    def activate(self, k: int, seq: int) -> None:
        ap = self.ap
        assert ap is not None
        f, st = self.fleet, self.store
        items = st.items[k]
        self.land_pending[k] = False
        while seq < len(items) and items[seq].command >= 100:
            it = items[seq]
            if it.command == MavCmd.DO_CHANGE_SPEED and it.param2 > 0:
                ap.change_speed(k, it.param2)
            seq += 1
        st.current[k] = min(seq, max(len(items) - 1, 0))
        if seq >= len(items):
            st.complete[k] = True
            ap.hold_here(k)
            self.emit(k, self.current_message(k))
            return
        it = items[seq]
        self.emit(k, self.current_message(k))
        p = f.params.values
        cruise = float(p["MPC_XY_CRUISE"][k])
        accept = it.param2 if it.param2 > 0 else float(p["NAV_ACC_RAD"][k])
        if it.command == MavCmd.NAV_RETURN_TO_LAUNCH:
            ap.set_mode(k, Mode.RTL)
            return
        target = self.position(k, it)
        if it.command == MavCmd.NAV_TAKEOFF:
            if f.on_ground[k]:
                ap.start_takeoff(k, float(target[2]))
            else:
                here = f.state[k, 0:3].copy()
                here[2] = target[2]
                ap.goto(k, here, cruise, float(p["NAV_ACC_RAD"][k]))
            return
        if it.command == MavCmd.NAV_LAND:
            self.land_pending[k] = True
            here = target.copy()
            here[2] = f.state[k, 2]
            ap.goto(k, here, cruise, max(accept, 1.0))
            return
        ap.goto(k, target, cruise, accept)

    def reached(self, k: int) -> None:
        """Vehicle k reached its current item (go-to done or takeoff done)."""
        ap = self.ap
        assert ap is not None
        f, st = self.fleet, self.store
        items = st.items[k]
        seq = int(st.current[k])
        if not items or st.complete[k]:
            return
        it = items[seq]
        if self.land_pending[k]:
            self.land_pending[k] = False
            ap.start_landing(k, f.target_pos[k, 0:2].copy())
            return
        self.emit(k, MissionItemReached(seq))
        hold = 0.0
        if it.command == MavCmd.NAV_LOITER_UNLIM:
            hold = math.inf
        elif it.command in (MavCmd.NAV_WAYPOINT, MavCmd.NAV_LOITER_TIME):
            hold = max(0.0, it.param1) if math.isfinite(it.param1) else 0.0
        if hold > 0:
            ap.hold_at(k, f.target_pos[k].copy())
            if math.isfinite(hold):
                f.hold_until[k] = self.now() + hold
            return
        self.advance(k)

    def landed(self, k: int) -> None:
        """Vehicle k touched down in MISSION mode."""
        st = self.store
        if st.items[k] and not st.complete[k]:
            self.emit(k, MissionItemReached(int(st.current[k])))
            st.complete[k] = True
            self.emit(k, self.current_message(k))
        self.fleet.guidance[k] = Guidance.GROUND

    def changed(self, k: int) -> None:
        """The stored mission or its current item changed (upload, clear, set current)."""
        f = self.fleet
        self.emit(k, self.current_message(k))
        if f.mode[k] != Mode.MISSION:
            return
        assert self.ap is not None
        if not self.store.items[k]:
            f.mode[k] = Mode.HOLD
            self.ap.hold_here(k)
        elif f.armed[k]:
            self.activate(k, int(self.store.current[k]))
