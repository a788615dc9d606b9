"""The SITL engine: a whole simulated fleet with no I/O (bytes in, bytes out).

:class:`SitlEngine` composes the fleet physics, autopilot, telemetry, parameters,
missions and the MAVLink surface. It is driven from outside:

* ``receive(k, datagram) -> list[bytes]``: a datagram arrived at vehicle k's socket;
  returns vehicle k's replies (each a datagram of one or more frames);
* ``step() -> StepOutput``: advance the fleet by one physics step (the step's sim time
  comes from the :class:`protocol.clock.SimClock`, which the engine advances) and return
  every datagram due (telemetry and event messages).

Tests drive it directly (no sockets, exact sim time); :mod:`vehicle_sim.server` drives
it from UDP and the wall clock.

With ``FleetConfig.signing_key`` every vehicle signs all it sends (MAVLink 2 signing,
:mod:`protocol.signing`) and requires signatures on all it receives: unsigned, badly
signed and replayed frames are dropped before any handler sees them, and counted
(SIM_RX_UNSIGNED, SIM_RX_BAD_SIG, SIM_RX_REPLAY, SYS_STATUS errors_comm, a log line and
a STATUSTEXT). Signing timestamps come from the wall clock's UNIX time, not sim time:
they must be comparable with the peer's.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
from collections.abc import Callable, Hashable, Iterator, Mapping
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from fcbase.errors import ConfigError
from gcs.core.kernels import select
from gcs.core.scenario import Scenario
from protocol import framebatch as fb
from protocol.clock import SimClock
from protocol.codec import BatchEncoder, Decoder, Encoder
from protocol.crc import crc_rows
from protocol.enums import MavCmd, MavSeverity
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandAck,
    CommandInt,
    CommandLong,
    Heartbeat,
    Message,
    ParamRequestRead,
    ParamValue,
    SetPositionTargetLocalNed,
    Statustext,
    Timesync,
)
from protocol.signing import Signer, SigningKey, SigningState, Verifier
from vehicle_sim.ardupilot import ArduPilotPersonality, parse_autopilots
from vehicle_sim.autopilot import Autopilot
from vehicle_sim.budget import Rejections, RxBudget, WorkBudget
from vehicle_sim.fleet import Fleet
from vehicle_sim.mavlink_surface import Counter, MavlinkSurface, Reply
from vehicle_sim.missions import MissionExecutor, MissionProtocol, MissionStore
from vehicle_sim.modes import Guidance, Mode
from vehicle_sim.params import COUNTER_PARAMS, ParamTable, default_specs
from vehicle_sim.profiles import Profile, profile_for_scenario
from vehicle_sim.telemetry import Telemetry

__all__ = [
    "JIT_MIN_VEHICLES",
    "PX4_DEFAULT_HOME",
    "FleetConfig",
    "Lockstep",
    "RxResult",
    "SitlEngine",
    "StepOutput",
]

log = logging.getLogger("vehicle_sim")

MAX_HOLD_STEPS = 1000
"""Lockstep: a setpoint for at most this many steps ahead is held until its step (the
service leads by its uplink lag, a few steps); one further ahead is a clock error or an
attack and is applied at once, counted, so it can neither pile up nor uncouple a vehicle."""

MAX_HELD_PER_VEHICLE = 64
"""Lockstep: bound on the held setpoints, per vehicle of the fleet (memory under floods)."""

PX4_DEFAULT_HOME = (47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich), lat°, lon°, m AMSL: the default fleet origin."""

_PLANE_REFERENCE_COMMANDS = (
    MavCmd.GUIDED_CHANGE_SPEED,
    MavCmd.GUIDED_CHANGE_HEADING,
    MavCmd.GUIDED_CHANGE_ALTITUDE,
)
_MAX_DATAGRAM = 1200
_HDR_BYTES = 12  # a MAVLink 2 frame's header and CRC
_SETPOINT_LOCAL = BatchEncoder(SetPositionTargetLocalNed)
"""The SET_POSITION_TARGET_LOCAL_NED wire layout (``dtype``) and CRC_EXTRA, for
:meth:`SitlEngine.receive_setpoints`."""
BATCHED_MSGIDS = np.array(
    sorted(m.msg_id for m in (Heartbeat, ParamRequestRead, CommandLong, Timesync)), dtype=np.int64
)
"""Message ids :meth:`SitlEngine.receive_frames` takes for many vehicles at once: what a
service sends every vehicle when it connects and engages (COMMAND_LONG: stream rates,
requested messages, DO_SET_MODE OFFBOARD; PARAM_REQUEST_READ: its failsafe timeouts) and
what it broadcasts to a whole link (HEARTBEAT, TIMESYNC)."""
_REPLY_ENCODERS = {m: BatchEncoder(m) for m in (CommandAck, ParamValue, Timesync)}
"""The replies :meth:`SitlEngine.receive_frames` encodes for many vehicles at once (each
vehicle's frame the bytes :class:`protocol.codec.Encoder` makes of it)."""
_F32_MAX = float(np.finfo(np.float32).max)
_REPORT_EVERY = 2.0  # s of sim time between two receive-counter reports of one vehicle


JIT_MIN_VEHICLES = 64
"""Smallest fleet whose telemetry ``auto`` encodes with numba (:mod:`protocol.encodejit`):
numba's start-up (~0.6 s of CPU with its cache, 4 s the first time, which compiles) pays
off within a minute from here (a 1000-vehicle step gains 1.5-3.5 ms, docs/benchmarks.md,
"Fleet step at 1000 vehicles (session 14)"), and the small fleets of the tests and demos
start as fast as before."""


def _encode_jit(name: str | None, n: int) -> ModuleType | None:
    """:mod:`protocol.encodejit`, warmed, when the kernels chosen are numba; else None."""
    if select(name, n, auto_min=JIT_MIN_VEHICLES).name != "numba":
        return None
    from protocol import encodejit

    encodejit.warm()
    return encodejit


def _crc_ok(buf: np.ndarray, start: np.ndarray, plen: np.ndarray) -> np.ndarray:
    """(m,) the SET_POSITION_TARGET_LOCAL_NED frames at ``start`` carry the right CRC:
    :func:`protocol.framebatch.crc_ok`, with one gather when they share one length."""
    p = int(plen[0])
    if not (plen == p).all():
        return fb.crc_ok(buf, start, plen, np.full(start.size, _SETPOINT_LOCAL.crc_extra))
    length = 9 + p + 1  # header after the marker, payload, CRC_EXTRA
    width = length + (length & 1)
    rows = np.zeros((start.size, width), dtype=np.uint8)
    rows[:, width - length : width - 1] = buf[start[:, None] + np.arange(1, 10 + p)]
    rows[:, width - 1] = _SETPOINT_LOCAL.crc_extra
    crc = crc_rows(rows, np.full(start.size, length))
    end = start + 10 + p
    return crc == (buf[end].astype(np.uint16) | (buf[end + 1].astype(np.uint16) << 8))


@dataclass(frozen=True)
class FleetConfig:
    """What to simulate. Positions are ENU metres about ``origin`` (lat°, lon°, m AMSL).

    Without ``initial_state`` the vehicles start landed and disarmed at their homes,
    which are spread ``home_spacing`` m apart along east. With it (a mission), they
    start armed and airborne, flying straight at their initial velocities (POSCTL), and
    vehicle k's home is the ground point below its initial position.

    ``signing_key`` switches MAVLink 2 signing on for every vehicle (see the module
    docstring); ``signing_link_id`` is the link id the vehicles sign with;
    ``signing_state`` is a file where the fleet's signing timestamps persist across
    restarts (:class:`protocol.signing.SigningState`; None: not persisted).
    ``rx_budget`` bounds the work each sender can cause (:mod:`vehicle_sim.budget`;
    None: unbounded).
    """

    count: int
    profile: Profile
    origin: tuple[float, float, float] = PX4_DEFAULT_HOME
    dt: float = 0.01
    sysids: tuple[int, ...] | None = None
    initial_state: np.ndarray | None = None
    home_spacing: float = 5.0
    rates_hz: Mapping[str, float] = field(default_factory=dict)
    params: Mapping[str, float] = field(default_factory=dict)
    signing_key: SigningKey | None = None
    signing_link_id: int = 0
    signing_state: str | os.PathLike[str] | None = None
    rx_budget: RxBudget | None = field(default_factory=RxBudget)
    autopilots: tuple[str, ...] = ()
    """Per vehicle ``px4`` or ``ardupilot`` (:mod:`vehicle_sim.ardupilot`); empty: all PX4."""
    links: tuple[int, ...] = ()
    """Per vehicle the MAVLink link it is on (0, 1, ...; each link's vehicles in one block,
    in order): each link has its own system-id space (ids distinct within a link, 1..M by
    default on a link of M) and its own port (:class:`vehicle_sim.server.SitlServer`);
    empty: one link."""

    def __post_init__(self) -> None:
        if not 1 <= self.count <= 10_000:
            raise ConfigError(f"count must be 1..10000, got {self.count}")
        ids = self.ids
        if len(ids) != self.count:
            raise ConfigError("sysids must give one id per vehicle")
        if self.links:
            lk = np.asarray(self.links)
            if lk.shape != (self.count,) or lk[0] != 0 or not np.isin(np.diff(lk), (0, 1)).all():
                raise ConfigError(
                    "links must give one link per vehicle, 0, 1, ... in blocks in order"
                )
            if any(len(set(ids[a:b])) != b - a for a, b in self.link_spans):
                raise ConfigError("sysids must be distinct within each link")
        elif self.sysids is not None and len(set(ids)) != self.count:
            raise ConfigError("sysids must be distinct")
        if not all(1 <= i <= 255 for i in ids):
            raise ConfigError("sysids must be 1..255 (MAVLink system ids)")
        if self.initial_state is not None and np.shape(self.initial_state) != (self.count, 6):
            raise ConfigError(f"initial_state must be ({self.count}, 6)")
        if not self.dt > 0:
            raise ConfigError("dt must be > 0")
        if self.signing_key is not None and not isinstance(self.signing_key, SigningKey):
            raise ConfigError("signing_key must be a protocol.signing.SigningKey (load_key)")
        if not 0 <= self.signing_link_id <= 255:
            raise ConfigError("signing_link_id must be 0..255")
        if self.autopilots:
            try:
                parse_autopilots(self.autopilots, self.count)
            except ValueError as err:
                raise ConfigError(str(err)) from None

    @classmethod
    def from_scenario(
        cls, sc: Scenario, *, origin: tuple[float, float, float] = PX4_DEFAULT_HOME, **kw: object
    ) -> FleetConfig:
        """The fleet of a compiled mission: its ids, initial states, limits and dt."""
        return cls(
            count=sc.n,
            profile=profile_for_scenario(sc),
            origin=origin,
            dt=sc.dt,
            sysids=tuple(sc.sysids),
            initial_state=np.array(sc.initial_state),
            **({"autopilots": sc.autopilots} if sc.autopilots and "autopilots" not in kw else {}),
            **kw,  # type: ignore[arg-type]
        )

    @property
    def ids(self) -> tuple[int, ...]:
        """MAVLink system ids: ``sysids``, or 1..M on each link of M vehicles (``links``),
        or 1..N (repeating 1..255 beyond 255 vehicles, where MAVLink runs out of ids;
        each vehicle still has its own port)."""
        if self.sysids:
            return self.sysids
        if self.links:
            return tuple(k - a + 1 for a, b in self.link_spans for k in range(a, b))
        return tuple(i % 255 + 1 for i in range(self.count))

    @property
    def link_spans(self) -> tuple[tuple[int, int], ...]:
        """(start, stop) vehicle indices of each link, in link order (one span without
        ``links``)."""
        if not self.links:
            return ((0, self.count),)
        cuts = np.flatnonzero(np.diff(np.asarray(self.links))) + 1
        bounds = [0, *cuts.tolist(), self.count]
        return tuple(itertools.pairwise(bounds))


@dataclass(frozen=True)
class StepOutput:
    """Datagrams of one step: telemetry (``vehicles``/``data``/``offsets``) and events."""

    vehicles: np.ndarray
    data: bytes
    offsets: np.ndarray
    events: tuple[tuple[int, bytes], ...] = ()

    def datagrams(self) -> Iterator[tuple[int, memoryview | bytes]]:
        """(vehicle index, datagram) pairs, telemetry first."""
        mv = memoryview(self.data)
        off = self.offsets.tolist()
        for j, k in enumerate(self.vehicles.tolist()):
            yield k, mv[off[j] : off[j + 1]]
        yield from self.events


@dataclass(frozen=True)
class RxResult:
    """What one received datagram produced: reply datagrams and valid messages decoded."""

    replies: tuple[bytes, ...]
    messages: int


class Lockstep:
    """Which vehicles wait for the service's setpoints before their next step (pure state).

    The coupling is carried by SET_POSITION_TARGET_LOCAL_NED alone: its ``time_boot_ms``
    names the step the setpoint is *for* (sim time, ms). A vehicle is coupled from the
    first such setpoint on; before integrating step j → j+1 a coupled vehicle needs a
    setpoint for step ≥ j (:meth:`missing`). A setpoint for a later step is held and
    applied when its step comes (so an emulated uplink delay below the service's lead
    costs nothing). If the wait for one expires, the vehicle decouples (:meth:`expire`,
    counted) and runs on its own until the next setpoint arrives: a service that stops
    sending never stalls the fleet for longer than one bounded wait.
    """

    def __init__(self, n: int) -> None:
        self.coupled = np.zeros(n, dtype=bool)
        self.newest = np.full(n, -1, dtype=np.int64)
        """Newest step a setpoint was received for, per vehicle (-1: none)."""
        self.timeouts = 0
        """Waits that expired (vehicle-steps taken without the service's setpoint)."""
        self.late = 0
        """Setpoints that arrived after the step they were for (applied at once)."""

    def received(self, k: int, step_for: int, now_step: int) -> None:
        self.coupled[k] = True
        self.newest[k] = max(self.newest[k], step_for)
        if step_for < now_step:
            self.late += 1

    def missing(self, step: int) -> np.ndarray:
        """Indices of coupled vehicles without a setpoint for ``step`` yet."""
        return np.flatnonzero(self.coupled & (self.newest < step))

    def expire(self, idx: np.ndarray) -> None:
        """The wait for ``idx`` expired: count it and let them run uncoupled."""
        self.timeouts += len(idx)
        self.coupled[idx] = False


class SitlEngine:
    """A simulated fleet, I/O-free (see the module docstring).

    Args:
        config: the fleet.
        clock: sim clock with ``dt == config.dt`` (a new one if None).
        unix_time: UNIX time source for signing timestamps, s (the sim clock's wall
            clock by default); only used when signing is on.
        lockstep: couple the steps to the service's setpoints (see :class:`Lockstep`);
            whoever drives :meth:`step` waits while :meth:`lockstep_missing` is non-empty.
        kernels: ``numpy``, ``numba`` or ``auto`` (None: ``GCS_KERNELS``, as
            :func:`gcs.core.kernels.select`; ``auto`` picks numba from
            :data:`JIT_MIN_VEHICLES`): with numba the telemetry's frames are built and joined
            by :mod:`protocol.encodejit`, the same bytes for less CPU.
    """

    def __init__(
        self,
        config: FleetConfig,
        clock: SimClock | None = None,
        *,
        unix_time: Callable[[], float] | None = None,
        lockstep: bool = False,
        kernels: str | None = None,
    ) -> None:
        self.config = config
        n = config.count
        self.n = n
        self.clock = clock if clock is not None else SimClock(config.dt)
        if abs(self.clock.dt - config.dt) > 1e-12:
            raise ConfigError(f"clock dt {self.clock.dt} != fleet dt {config.dt}")
        prof = config.profile
        self.profile = prof
        self.sysids = np.array(config.ids, dtype=np.int64)
        if n > 255 and config.sysids is None and not config.links:
            log.warning("%d vehicles: MAVLink system ids repeat (1..255); use one port each", n)
        self.frame = LocalFrame(*config.origin)
        self.params = ParamTable(n, default_specs(prof), config.params)
        self.seq = np.zeros(n, dtype=np.uint8)
        self.counts = np.zeros((n, len(Counter.NAMES)), dtype=np.int64)
        key = config.signing_key
        self.signer: Signer | None = None
        self.verifiers: list[Verifier] = []
        self.signing_state: SigningState | None = None
        self._explained: set[tuple[int, str]] = set()
        if key is not None:
            st = None
            if config.signing_state is not None:
                st = self.signing_state = SigningState(config.signing_state, key)
            self.signer = Signer(
                key,
                config.signing_link_id,
                unix_time if unix_time else self.clock.wall.unix,
                state=st,
            )
            # One verifier per vehicle (its own replay state and counters); all follow
            # the fleet's signing time, as the spec asks of an accepted timestamp.
            self.verifiers = [Verifier(key, signer=self.signer, state=st) for _ in range(n)]
            self._decoders = [Decoder(signing=v) for v in self.verifiers]
            log.info(
                "MAVLink 2 signing on: key %s, link id %d, state %s; unsigned and replayed "
                "frames are rejected",
                key.fingerprint,
                config.signing_link_id,
                st.path if st is not None else "not persisted",
            )
        else:
            self._decoders = [Decoder() for _ in range(n)]
        self._rx_taken = np.zeros((n, 2), dtype=np.int64)
        """Per vehicle the frames (each a datagram of one message) and bytes the batched
        path took (:meth:`receive_setpoints`) that its decoder's counters do not hold yet
        (:attr:`decoders` adds them in when read)."""
        # re-addressed per vehicle; sequence numbers in self.seq
        self._encoder = Encoder(1, 1, signer=self.signer)
        self._scratch = Decoder()  # receive_frames' decode (its counters unused)
        self._handler_errors = np.zeros(n, dtype=np.int64)
        self.rejections = Rejections(n)
        self.budget = WorkBudget(n, config.rx_budget) if config.rx_budget is not None else None
        self._outbox: dict[int, list[Reply]] = {}
        self.lockstep: Lockstep | None = Lockstep(n) if lockstep else None
        self._held: list[tuple[int, int, int, Message]] = []  # (step, order, k, setpoint)
        self._held_order = 0

        if config.initial_state is None:
            home = np.zeros((n, 3))
            home[:, 0] = config.home_spacing * np.arange(n)
            state = np.zeros((n, 6))
            state[:, 0:3] = home
            airborne = np.zeros(n, dtype=bool)
        else:
            state = np.array(config.initial_state, dtype=float)
            home = state[:, 0:3].copy()
            home[:, 2] = 0.0
            airborne = state[:, 2] > 0.0
        self.fleet = Fleet(
            params=self.params,
            dt=config.dt,
            can_hover=prof.can_hover,
            home=home,
            state=state,
            on_ground=~airborne,
            armed=airborne,
        )
        store = MissionStore(n)
        self.executor = MissionExecutor(store, self.fleet, self.frame, self._emit, self.now)
        self.missions = MissionProtocol(
            store,
            self.executor.changed,
            self.notify,
            alt0=self.frame.alt0,
            rejections=self.rejections,
            now=self.now,
        )
        self.autopilot = Autopilot(self.fleet, self.executor, self.now, self.notify)
        for k in np.flatnonzero(airborne).tolist():
            self.fleet.mode[k] = Mode.POSCTL
            self.fleet.guidance[k] = Guidance.CRUISE
            self.fleet.target_vel[k] = state[k, 3:6]
        self._jit = _encode_jit(kernels, n) if self.signer is None else None
        if self._jit is not None and self.budget is not None:
            from vehicle_sim import rxjit

            rxjit.warm()
            self.budget.jit = rxjit
        rates = dict(config.rates_hz)
        if "HEARTBEAT" not in rates and self.clock.speed < 1.0:
            # Slow motion: keep heartbeats at >= 1 Hz of wall time, or MAVSDK (3 s
            # heartbeat timeout) would drop the link below speed ~0.35.
            rates["HEARTBEAT"] = 1.0 / self.clock.speed
        self.telemetry = Telemetry(
            fleet=self.fleet,
            frame=self.frame,
            sysids=self.sysids,
            mav_type=prof.mav_type,
            now=self.now,
            mission_state=self._mission_state,
            rx_counts=self.counts,
            rates_hz=rates,
            signer=self.signer,
            spans=config.link_spans,
            encode_jit=self._jit,
        )
        self.surface = MavlinkSurface(
            sysids=self.sysids,
            autopilot=self.autopilot,
            telemetry=self.telemetry,
            params=self.params,
            missions=self.missions,
            frame=self.frame,
            now=self.now,
            clock_reading=self.clock_reading,
            seq=self.seq,
            counts=self.counts,
            notify=self.notify,
            rejections=self.rejections,
        )
        self.personality: ArduPilotPersonality | None = None
        ardupilot = np.array([a == "ardupilot" for a in config.autopilots or ("px4",) * n])
        if ardupilot.any():
            self.personality = ArduPilotPersonality(ardupilot, prof.can_hover, self.surface)
            self.surface.personality = self.telemetry.personality = self.personality
        self.params.getters["MAV_SYS_ID"] = lambda k: float(self.sysids[k])
        for name, key in COUNTER_PARAMS.items():
            col = Counter.NAMES.index(key)
            self.params.getters[name] = lambda k, c=col: float(self.counts[k, c])
        self.params.listeners.append(self._param_changed)
        self._reported = self.counts.copy()
        self._reported_at = np.full(n, -np.inf)
        self._next_report = 0.0

    # -- time ----------------------------------------------------------------------------
    def now(self) -> float:
        """Sim time, s."""
        return self.clock.now()

    def clock_reading(self) -> float:
        """What the vehicles' clock reads now (TIMESYNC answers), s: sim time between
        steps on a paced clock (:meth:`protocol.clock.SimClock.reading`); in lockstep the
        step's own time, as a lockstep SITL autopilot's clock stands still between steps."""
        return self.clock.now() if self.lockstep is not None else self.clock.reading()

    # -- outgoing messages ---------------------------------------------------------------
    def notify(self, k: int, severity: int, text: str) -> None:
        """Queue a STATUSTEXT from vehicle k (sent with its next replies or step)."""
        log.log(
            logging.WARNING if severity <= MavSeverity.WARNING else logging.INFO,
            "vehicle %d: %s",
            int(self.sysids[k]),
            text,
        )
        self._emit(k, Statustext(severity=int(severity), text=text[:50]))

    def _emit(self, k: int, msg: Reply) -> None:
        self._outbox.setdefault(k, []).append(msg)

    def _encode(self, k: int, replies: list[Reply]) -> list[bytes]:
        """Vehicle k's replies as frames (raises ProtocolError if one does not encode)."""
        frames = []
        enc = self._encoder
        enc.system = int(self.sysids[k])
        for r in replies:
            if isinstance(r, bytes):
                frames.append(r)
            else:
                enc.seq = int(self.seq[k])
                frames.append(enc.encode(r))
                self.seq[k] = enc.seq
        return frames

    @staticmethod
    def _group(frames: list[bytes]) -> list[bytes]:
        """Frames packed into as few datagrams as fit ~1200 bytes."""
        out: list[bytes] = []
        cur = b""
        for fr in frames:
            if cur and len(cur) + len(fr) > _MAX_DATAGRAM:
                out.append(cur)
                cur = b""
            cur += fr
        if cur:
            out.append(cur)
        return out

    def _pack(self, k: int, replies: list[Reply]) -> list[bytes]:
        """Encode vehicle k's replies into as few datagrams as fit ~1200 bytes; a reply
        that does not encode is dropped, logged and counted (``encode_error``)."""
        frames: list[bytes] = []
        for r in replies:
            frames.extend(self._encode_or_refuse(k, [r], None))
        return self._group(frames)

    def _log_error(self, k: int, what: str, m: object) -> None:
        n = int(self.rejections.counts[k].sum())
        if n <= 10 or n & (n - 1) == 0:  # the first ten, then ever more rarely
            log.exception("vehicle %d: %s %s", int(self.sysids[k]), what, m)

    def _encode_or_refuse(self, k: int, replies: list[Reply], msg: Message | None) -> list[bytes]:
        """Encode the replies to ``msg`` all or none: if one fails, the surface's refusal
        of ``msg`` (e.g. COMMAND_ACK FAILED) is sent instead, and counted."""
        seq = int(self.seq[k])
        try:
            return self._encode(k, replies)
        except Exception:  # an unforeseen field value: refuse, never raise
            self.seq[k] = seq
            self.rejections.add(k, "encode_error")
            self._log_error(k, "cannot encode the reply to", msg)
        if msg is None:
            return []
        try:
            return self._encode(k, self.surface.refusal(k, msg))
        except Exception:  # pragma: no cover - the refusals are fixed-format messages
            self.seq[k] = seq
            return []

    def _replies(self, k: int, m: Message) -> list[Reply]:
        """The replies of vehicle k to one message (its refusal if handling raised); never
        raises."""
        try:
            return self.surface.handle(k, m)
        except Exception:  # a bad message must never take the vehicle down
            self._handler_errors[k] += 1
            self.rejections.add(k, "handler_error")
            self._log_error(k, "error handling", m)
            return self.surface.refusal(k, m)

    def _answer(self, k: int, m: Message) -> list[bytes]:
        """The encoded replies of vehicle k to one message; never raises."""
        return self._encode_or_refuse(k, self._replies(k, m), m)

    # -- receive -------------------------------------------------------------------------
    def receive(self, k: int, datagram: bytes, peer: Hashable = None) -> list[bytes]:
        """Vehicle k received ``datagram`` (from ``peer``); returns its reply datagrams."""
        return list(self.receive_from(k, datagram, peer).replies)

    def receive_from(self, k: int, datagram: bytes, peer: Hashable = None) -> RxResult:
        """Vehicle k received ``datagram`` from ``peer`` (any hashable, e.g. the source
        address): its replies and how many valid messages it held. Never raises.

        With a work budget (``FleetConfig.rx_budget``) an oversize datagram, or one that
        the peer's byte budget cannot pay for, is dropped undecoded; messages beyond the
        message budget are dropped unhandled; replies are charged to the byte budget.
        Every drop is counted by kind (:attr:`rejections`).
        """
        try:
            return self._receive(k, datagram, peer)
        except Exception:  # pragma: no cover - the last guard: one datagram, not the fleet
            self.rejections.add(k, "handler_error")
            self._log_error(k, "error receiving a datagram", type(datagram).__name__)
            return RxResult((), 0)

    def _receive(self, k: int, datagram: bytes, peer: Hashable) -> RxResult:
        rej = self.rejections
        budget = self.budget
        now = self.now()
        size = len(datagram)
        if budget is not None:
            if size > budget.config.max_datagram:
                rej.add(k, "oversize")
                return RxResult((), 0)
            if not budget.admit_bytes(k, peer, size, now):
                rej.add(k, "budget_bytes")
                return RxResult((), 0)
        dec = self._decoders[k]
        c = dec.counters
        try:
            msgs = dec.decode(datagram)
        except Exception:  # pragma: no cover - decode never raises on bad input
            rej.add(k, "handler_error")
            msgs = []
        frames: list[bytes] = []
        ls = self.lockstep
        for i, m in enumerate(msgs):
            if budget is not None and not budget.admit_message(k, peer, now):
                rej.add(k, "budget_messages", len(msgs) - i)
                break
            stamp = self._lockstep_stamp(k, m) if ls is not None else None
            if ls is not None and stamp is not None:
                step_for = self._step_of_ms(stamp)
                ahead = step_for - self.clock.step
                if 0 < ahead <= MAX_HOLD_STEPS and len(self._held) < MAX_HELD_PER_VEHICLE * self.n:
                    ls.received(k, step_for, self.clock.step)
                    self._held_order += 1  # for a later step: hold it till then
                    heapq.heappush(self._held, (step_for, self._held_order, k, m))
                    continue
                if ahead <= 0:
                    ls.received(k, step_for, self.clock.step)
                else:  # implausibly far ahead (or too many held): applied now, not waited on
                    rej.add(k, "lockstep_ahead")
            frames.extend(self._answer(k, m))
        cnt = self.counts[k]
        cnt[Counter.BAD_CRC] = c.bad_crc
        cnt[Counter.MALFORMED] = c.malformed + self._handler_errors[k]
        cnt[Counter.UNKNOWN] = c.unknown_msgid
        cnt[Counter.BAD_SIG] = c.bad_signature
        cnt[Counter.UNSIGNED] = c.unsigned_rejected
        cnt[Counter.REPLAYED] = c.replayed + c.future  # not fresh: replayed, stale, too new
        pending = self._outbox.pop(k, None)
        if pending:
            for r in pending:
                frames.extend(self._encode_or_refuse(k, [r], None))
        out = self._group(frames) if frames else []
        if budget is not None and frames:
            budget.charge_reply(k, peer, sum(len(f) for f in frames), now)
        return RxResult(tuple(out), len(msgs))

    def _plain_way(self, idx: np.ndarray, size: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """``cand`` (m,), narrowed to the vehicles ``idx`` whose datagram of ``size`` bytes
        :meth:`receive_from` would take its plain way on (the batched paths' common
        conditions): no personality on, nothing queued to send, within the work budget's
        datagram size. Whether the sender is a known peer is the caller's (one or several)."""
        m = idx.shape[0]
        if self.personality is not None:
            cand &= ~self.personality.on[idx]
        if self._outbox:
            box = self._outbox
            cand &= np.fromiter((k not in box for k in idx.tolist()), dtype=bool, count=m)
        if self.budget is not None:
            cand &= size <= self.budget.config.max_datagram
        return cand

    def receive_setpoints(
        self,
        idx: np.ndarray,
        buf: np.ndarray,
        start: np.ndarray,
        plen: np.ndarray,
        peer: Hashable,
        group: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The distinct vehicles ``idx`` (m,) each received, from ``peer``, a datagram of
        one whole unsigned MAVLink 2 frame with the SET_POSITION_TARGET_LOCAL_NED message id,
        at ``buf[start[i]:]`` with payload length ``plen[i]`` (``buf`` padded as
        :func:`protocol.framebatch.pack` pads). Takes in one numpy pass those that
        :meth:`receive_from` would accept or drop without a word: a good CRC, a plain
        setpoint (:meth:`MavlinkSurface.setpoints_local_ned`), a peer already in the
        vehicle's work budget, nothing queued to send, no personality, no lockstep or
        signing; with the same counters, budget charges and stored setpoints as
        :meth:`receive_from` frame by frame.

        Returns ``(taken, messages)`` (m,) bool: ``taken`` frames are done; the others
        must go to :meth:`receive_from` (which refuses, answers or counts them as it
        always does). ``messages``: a taken frame's message was decoded (what
        :attr:`RxResult.messages` would count).

        With ``group`` (m,), the frames came from several senders: frame i from
        ``peer[group[i]]`` (``peer`` a sequence); the same as one call per sender in the
        order of ``peer``, each with that sender's frames."""
        m = idx.shape[0]
        no = np.zeros(m, dtype=bool)
        if not m or self.lockstep is not None or self.signer is not None:
            return no, no
        size = _HDR_BYTES + plen
        cand = self._plain_way(idx, size, np.ones(m, dtype=bool))
        budget = self.budget
        slot = None
        if budget is not None:
            if group is None:
                slot = budget.known(idx, peer)
            else:
                slot = np.empty(m, dtype=np.int64)
                for g, p in enumerate(peer):  # type: ignore[arg-type]
                    at = group == g
                    if at.any():
                        slot[at] = budget.known(idx[at], p)
            cand &= slot >= 0
        jit = self._jit
        if jit is not None:
            cand &= jit.crc_ok(buf, start, plen, _SETPOINT_LOCAL.crc_extra)
            rec = jit.payload_rows(buf, start, plen, _SETPOINT_LOCAL.dtype)
        else:
            cand &= _crc_ok(buf, start, plen)
            rec = fb.payload_rows(buf, start, plen, _SETPOINT_LOCAL.dtype)
        plain, kind, pos, vel, yaw = self.surface.setpoints_local_ned(idx, rec)
        cand &= plain
        take = np.flatnonzero(cand)
        if not take.size:
            return no, no
        ks = idx[take]
        if budget is not None:
            assert slot is not None
            order = None if group is None else group[take]
            ok_b, ok_m = budget.admit_frames(ks, slot[take], size[take], self.now(), order)
        else:
            ok_b = ok_m = np.ones(take.size, dtype=bool)
        if not ok_b.all():
            self.rejections.add_each(ks[~ok_b], "budget_bytes")
        got = ks[ok_b]  # distinct vehicles: one datagram, one message each
        self._rx_taken[got, 0] += 1
        self._rx_taken[got, 1] += size[take][ok_b]
        if not ok_m.all():
            self.rejections.add_each(ks[ok_b & ~ok_m], "budget_messages")
        on = take[ok_m]
        self.autopilot.apply_setpoints(idx[on], kind[on], pos[on], vel[on], yaw[on])
        taken = no.copy()
        taken[take] = True
        messages = no.copy()
        messages[take[ok_b]] = True
        return taken, messages

    @property
    def encode_jit(self) -> ModuleType | None:
        """:mod:`protocol.encodejit` when this fleet's kernels are numba (``kernels``), else
        None: for the server's packing of what :meth:`step` sends."""
        return self._jit

    @property
    def decoders(self) -> list[Decoder]:
        """Each vehicle's MAVLink decoder; its counters count what the batched path took
        as well (added in here, so that path needs no Python per vehicle)."""
        taken = self._rx_taken
        ks = np.flatnonzero(taken[:, 0])
        if ks.size:
            decs = self._decoders
            for k, frames, nb in zip(ks.tolist(), *taken[ks].T.tolist(), strict=True):
                c = decs[k].counters
                c.datagrams += frames
                c.bytes += nb
                c.messages += frames
            taken[ks] = 0
        return self._decoders

    def receive_frames(
        self, idx: np.ndarray, buf: np.ndarray, start: np.ndarray, plen: np.ndarray, peer: Hashable
    ) -> tuple[np.ndarray, list[RxResult]]:
        """The distinct vehicles ``idx`` (m,) each received, from ``peer``, a datagram of
        one whole unsigned MAVLink 2 frame, at ``buf[start[i]:]`` with payload length
        ``plen[i]`` (frames may be shared: a broadcast is one frame for a whole link).
        Takes those of :data:`BATCHED_MSGIDS` that :meth:`receive_from` would take in its
        plain way (a good CRC, a peer already in the vehicle's work budget, nothing queued
        to send, no personality, no signing) with the work of many vehicles done once: the
        CRCs and the budget in one numpy pass, each distinct frame decoded once, the
        single COMMAND_ACK / PARAM_VALUE / TIMESYNC replies encoded in one pass per type.
        Each vehicle's handling (:meth:`MavlinkSurface.handle`), counters, refusals, budget
        charges, sequence numbers and reply bytes are those :meth:`receive_from` gives it
        for the same frame.

        Returns ``(taken, results)``: ``taken`` (m,) bool, the frames done; ``results``
        the :class:`RxResult` of each taken frame, in order (the others must go to
        :meth:`receive_from`)."""
        m = idx.shape[0]
        no = np.zeros(m, dtype=bool)
        if not m or self.signer is not None:
            return no, []
        size = _HDR_BYTES + plen
        msgid = (
            buf[start + 7].astype(np.int64)
            | (buf[start + 8].astype(np.int64) << 8)
            | (buf[start + 9].astype(np.int64) << 16)
        )
        cand = self._plain_way(idx, size, np.isin(msgid, BATCHED_MSGIDS) & (buf[start + 2] == 0))
        budget = self.budget
        slot = None
        if budget is not None:
            slot = budget.known(idx, peer)
            cand &= slot >= 0
        if not cand.any():
            return no, []
        sel = np.flatnonzero(cand)
        cand[sel] = fb.crc_ok(buf, start[sel], plen[sel], fb.crc_extras(msgid[sel]))
        # each distinct frame decoded once (what the vehicle's own decoder would make of it)
        msgs: dict[int, Message | None] = {}
        take = np.flatnonzero(cand)
        starts = start[take].tolist()
        for s0, nb in zip(starts, size[take].tolist(), strict=True):
            if s0 not in msgs:
                got = self._scratch.decode(buf[s0 : s0 + nb].tobytes())
                msgs[s0] = got[0] if len(got) == 1 else None
        good = np.fromiter((msgs[s0] is not None for s0 in starts), dtype=bool, count=take.size)
        take, starts = take[good], [s0 for s0, g in zip(starts, good.tolist(), strict=True) if g]
        if not take.size:
            return no, []
        ks = idx[take]
        now = self.now()
        if budget is not None:
            assert slot is not None
            ok_b, ok_m = budget.admit_frames(ks, slot[take], size[take], now)
        else:
            ok_b = ok_m = np.ones(take.size, dtype=bool)
        rej = self.rejections
        if not ok_b.all():
            rej.add_each(ks[~ok_b], "budget_bytes")
        if not ok_m.all():
            rej.add_each(ks[ok_b & ~ok_m], "budget_messages")
        decs = self.decoders
        counts = self.counts
        errors = self._handler_errors
        box = self._outbox
        ks_l = ks.tolist()
        # per vehicle: (replies, the message, queued messages); None: nothing handled
        answers: list[tuple[list[Reply], Message, list[Reply]] | None] = [None] * take.size
        for j, (k, nb, b, a) in enumerate(
            zip(ks_l, size[take].tolist(), ok_b.tolist(), ok_m.tolist(), strict=True)
        ):
            if not b:
                continue
            c = decs[k].counters
            c.datagrams += 1
            c.bytes += nb
            c.messages += 1
            if not a:
                continue
            msg = msgs[starts[j]]
            assert msg is not None
            rs = self._replies(k, msg)
            counts[k, Counter.MALFORMED] = c.malformed + errors[k]
            answers[j] = (rs, msg, box.pop(k, None) or [])
        frames = self._encode_many(ks_l, answers)
        results = []
        for j, k in enumerate(ks_l):
            fr = frames[j]
            if fr and budget is not None:
                budget.charge_reply(k, peer, sum(len(f) for f in fr), now)
            results.append(RxResult(tuple(self._group(fr)) if fr else (), 1 if ok_b[j] else 0))
        taken = no.copy()
        taken[take] = True
        return taken, results

    def _encode_many(
        self, ks: list[int], answers: list[tuple[list[Reply], Message, list[Reply]] | None]
    ) -> list[list[bytes]]:
        """Frames of each vehicle ``ks[j]``'s ``answers[j]`` (its replies to a message,
        the message, what it queued meanwhile), as :meth:`_receive` encodes them: a COMMAND_ACK,
        PARAM_VALUE or TIMESYNC (then frames already encoded, such as the message a
        REQUEST_MESSAGE asked for) in one numpy pass per type (:data:`_REPLY_ENCODERS`),
        anything else as :meth:`_encode_or_refuse` does."""
        out: list[list[bytes]] = [[] for _ in ks]
        alone: dict[type, list[int]] = {}
        for j, ans in enumerate(answers):
            if ans is None:
                continue
            rs, msg, pending = ans
            if (
                rs
                and not pending
                and type(rs[0]) in _REPLY_ENCODERS
                and all(isinstance(r, bytes) for r in rs[1:])
            ):
                alone.setdefault(type(rs[0]), []).append(j)
                continue
            out[j] = self._encode_or_refuse(ks[j], rs, msg)
            for r in pending:
                out[j].extend(self._encode_or_refuse(ks[j], [r], None))
        for cls, js in alone.items():
            enc = _REPLY_ENCODERS[cls]
            rows = np.array([ks[j] for j in js], dtype=np.int64)
            msgs = [answers[j][0][0] for j in js]  # type: ignore[index]
            values = {f: [getattr(r, f) for r in msgs] for f in enc.field_names}
            seq = self.seq[rows]
            try:
                for f in enc.field_names:  # numpy makes inf of what struct refuses to pack
                    if enc.dtype[f].kind == "f":
                        v = np.asarray(values[f], dtype=np.float64)
                        if (np.abs(v[np.isfinite(v)]) > _F32_MAX).any():
                            raise OverflowError(f)
                batch = enc.encode(values, system=self.sysids[rows], component=1, seq=seq)
            except Exception:  # a value one frame cannot carry: each on its own
                for j in js:
                    rs, msg, _ = answers[j]  # type: ignore[misc]
                    out[j] = self._encode_or_refuse(ks[j], rs, msg)
                continue
            self.seq[rows] = seq + 1
            data, length = batch.data, batch.length.tolist()
            for i, j in enumerate(js):
                out[j] = [data[i, : length[i]].tobytes(), *answers[j][0][1:]]  # type: ignore[index,list-item]
        return out

    def rx_stats(self) -> dict[str, int]:
        """Fleet totals of refused and dropped input by kind: the receive counters
        (:class:`vehicle_sim.mavlink_surface.Counter`) and the refusals
        (:data:`vehicle_sim.budget.KINDS`)."""
        tot = self.counts.sum(axis=0)
        out = {name: int(v) for name, v in zip(Counter.NAMES, tot, strict=True)}
        out.update(self.rejections.totals())
        return out

    def set_dropped(self, k: int, dropped: int) -> None:
        """Record the transport's count of datagrams dropped for vehicle k (floods)."""
        self.counts[k, Counter.DROPPED] = dropped

    # -- lockstep ------------------------------------------------------------------------
    def _step_of_ms(self, time_boot_ms: int) -> int:
        """The step a ``time_boot_ms`` stamp names (nearest step; the field wraps at 2^32 ms,
        ~49.7 days, which is unwrapped against the current step)."""
        now_ms = round(self.clock.now() * 1000)
        ms = int(time_boot_ms) & 0xFFFFFFFF
        ms += (now_ms - ms + 0x80000000) // 0x100000000 * 0x100000000
        return round(ms * 1e-3 / self.clock.dt)

    def _lockstep_stamp(self, k: int, m: Message) -> int | None:
        """The step stamp (ms) of a reference to vehicle k that lockstep waits for, or None:
        SET_POSITION_TARGET_LOCAL_NED's ``time_boot_ms``; for an ArduPilot Plane also an
        ArduPlane GUIDED_CHANGE_* COMMAND_INT's ``x`` (:mod:`protocol.dialect`)."""
        ours = (0, int(self.sysids[k]))
        if isinstance(m, SetPositionTargetLocalNed):
            return m.time_boot_ms if m.target_system in ours else None
        p = self.personality
        if (
            isinstance(m, CommandInt)
            and p is not None
            and p.on[k]
            and not p.copter
            and m.command in _PLANE_REFERENCE_COMMANDS
            and m.target_system in ours
        ):
            return m.x
        return None

    def lockstep_missing(self) -> np.ndarray:
        """Vehicles whose setpoint for the coming step has not arrived (empty: step now)."""
        if self.lockstep is None:
            return np.zeros(0, dtype=np.int64)
        return self.lockstep.missing(self.clock.step)

    def _release_held(self) -> None:
        """Apply the held setpoints whose step has come (in arrival order per step)."""
        held = self._held
        step = self.clock.step
        while held and held[0][0] <= step:
            _, _, k, m = heapq.heappop(held)
            try:
                replies = self.surface.handle(k, m)
            except Exception:  # a bad message must never take the vehicle down
                self._handler_errors[k] += 1
                self.rejections.add(k, "handler_error")
                self._log_error(k, "error handling", m)
                continue
            for r in replies:
                self._emit(k, r)

    # -- step ----------------------------------------------------------------------------
    def step(self) -> StepOutput:
        """Advance the fleet by one dt; return every datagram due at the new time."""
        clock = self.clock
        if self._held:
            self._release_held()
        t = clock.now()
        if self.personality is not None:
            self.personality.before_step(t)
        self.autopilot.before_step(t)
        ev = self.fleet.integrate(t)
        clock.advance()
        self.autopilot.after_step(t, ev)
        if clock.now() >= self._next_report:
            self._next_report = clock.now() + 1.0
            self._report_counters()
        vehicles, data, offsets = self.telemetry.collect(clock.step, self.seq)
        events: tuple[tuple[int, bytes], ...] = ()
        if self._outbox:
            box, self._outbox = self._outbox, {}
            events = tuple((k, d) for k, msgs in box.items() for d in self._pack(k, msgs))
        return StepOutput(vehicles, data, offsets, events)

    def _report_counters(self) -> None:
        """A STATUSTEXT and a log line when a vehicle's receive error counters changed."""
        t = self.now()
        changed = np.flatnonzero(
            (self.counts != self._reported).any(axis=1) & (t - self._reported_at >= _REPORT_EVERY)
        )
        for k in changed.tolist():
            c = self.counts[k]
            self._reported[k] = c
            self._reported_at[k] = t
            sysid = int(self.sysids[k])
            if c[: Counter.REFUSED].any():
                text = f"RX drop: crc {c[0]} bad {c[1]} sys {c[2]} unk {c[3]} flood {c[4]}"
                log.warning("vehicle %d: %s (refused setpoints %d)", sysid, text, c[5])
                self._emit(k, Statustext(severity=int(MavSeverity.NOTICE), text=text[:50]))
            if c[Counter.BAD_SIG :].any():
                text = (
                    f"RX signing: bad {c[Counter.BAD_SIG]} unsigned {c[Counter.UNSIGNED]}"
                    f" replay {c[Counter.REPLAYED]}"
                )
                log.warning("vehicle %d: %s (frames rejected, not acted on)", sysid, text)
                for why in self.verifiers[k].explanations() if self.verifiers else ():
                    if (k, why) not in self._explained and len(self._explained) < 1024:
                        self._explained.add((k, why))  # each explanation once per vehicle
                        log.warning("vehicle %d: %s", sysid, why)
                self._emit(k, Statustext(severity=int(MavSeverity.WARNING), text=text[:50]))

    # -- helpers -------------------------------------------------------------------------
    def _mission_state(self, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        return self.executor.current_arrays(idx)

    def _param_changed(self, name: str, k: int, value: float) -> None:
        if name.startswith("SIM_TAU"):
            self.fleet.rediscretise()

    def index_of(self, sysid: int) -> int:
        """Vehicle index of MAVLink system id ``sysid``."""
        hits = np.flatnonzero(self.sysids == sysid)
        if not len(hits):
            raise KeyError(sysid)
        return int(hits[0])

    def send_now(self, k: int, msg: Message) -> list[bytes]:
        """Encode ``msg`` from vehicle k now (for tools and tests)."""
        return self._pack(k, [msg])
