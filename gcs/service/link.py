"""One vehicle's MAVLink link as the formation service sees it.

Owns the UDP endpoint (``udpin``: it binds a port and answers whoever talks to it), the
decoder of that link, the vehicle's reported state (mode, armed, home), its TIMESYNC
offset, and the command protocol (COMMAND_LONG with retries, matched COMMAND_ACK).
It turns LOCAL_POSITION_NED samples into states in the service's common frame and hands
them to a callback; it keeps no control logic.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gcs.core.timesync import OffsetEstimator
from gcs.errors import LinkTimeoutError
from protocol.clock import Clock
from protocol.codec import Decoder, Encoder
from protocol.enums import MavCmd, MavResult
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandAck,
    CommandLong,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Message,
    Statustext,
    Timesync,
)
from protocol.px4 import Px4Mode, decode_custom_mode
from protocol.tlog import TlogWriter
from protocol.udp import Datagram, UdpEndpoint

log = logging.getLogger("gcs.link")

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER
ARMED_FLAG = 128


@dataclass
class VehicleStatus:
    """What the vehicle last told us (times on the service clock, s)."""

    sysid: int | None = None
    last_heartbeat: float = -math.inf
    mode: Px4Mode | None = None
    armed: bool = False
    home_lla: tuple[float, float, float] | None = None
    home_enu: np.ndarray | None = None  # home in the common frame, (3,) ENU metres
    texts: list[str] = field(default_factory=list)


class VehicleLink:
    """The service's side of vehicle ``index``'s link.

    Args:
        index: 0-based position of the vehicle in the scenario.
        expected_sysid: the sysid to accept (others on this port are ignored).
        endpoint: an open UDP endpoint bound to this link's port.
        encoder: the service's shared MAVLink encoder (sysid 255, compid 190).
        frame: the common local frame (its origin fixes the service's ENU axes).
        clock: the service clock.
        on_sample: called with (index, time on the service clock, (6,) ENU state).
        tlog: where every frame in and out is logged (optional).
        decoder: this link's decoder (one with a signature ``Verifier`` when signing is on).
    """

    def __init__(
        self,
        index: int,
        expected_sysid: int,
        endpoint: UdpEndpoint,
        encoder: Encoder,
        frame: LocalFrame,
        clock: Clock,
        on_sample: Callable[[int, float, np.ndarray], None],
        tlog: TlogWriter | None = None,
        unix_time: Callable[[], float] | None = None,
        decoder: Decoder | None = None,
    ) -> None:
        self.index = index
        self.expected_sysid = expected_sysid
        self.endpoint = endpoint
        self.encoder = encoder
        self.frame = frame
        self.clock = clock
        self.on_sample = on_sample
        self.tlog = tlog
        self.unix_time = unix_time
        self.decoder = decoder if decoder is not None else Decoder()
        self.status = VehicleStatus()
        self.timesync = OffsetEstimator()
        self._acks: dict[tuple[int, int, int], asyncio.Future[CommandAck]] = {}
        self._busy: dict[tuple[int, int, int], asyncio.Lock] = {}
        self.unmatched_acks = 0
        """COMMAND_ACKs for no command outstanding under their (command, sysid, compid)."""
        self._ts_pending: dict[int, float] = {}
        self.other_sysid = 0
        self.samples = 0
        # loss estimate from the vehicle's 8-bit sequence numbers, unwrapped; robust to
        # reordering and duplicates (a late frame fills its gap instead of opening one)
        self._seq_max: int | None = None
        self._seq_first = 0
        self._seq_recent: set[int] = set()
        self.unique_frames = 0

    # -- receiving -------------------------------------------------------------------
    def handle(self, dg: Datagram) -> None:
        """Process one received datagram (never raises on its content)."""
        now = self.clock.now()
        if self.tlog is not None and self.unix_time is not None:
            self.tlog.write_datagram(dg.data, self.unix_time())
        for msg in self.decoder.decode(dg.data):
            if msg.src_system != self.expected_sysid:
                self.other_sysid += 1
                continue
            if msg.src_component == 1:
                self._count_seq(msg.packet_seq)
            self._dispatch(msg, now)

    def _count_seq(self, seq: int) -> None:
        if self._seq_max is None:
            self._seq_max = self._seq_first = seq
            self._seq_recent = {seq}
            self.unique_frames = 1
            return
        delta = ((seq - self._seq_max + 128) & 0xFF) - 128  # in [-128, 127]
        ext = self._seq_max + delta
        if ext in self._seq_recent or ext < self._seq_max - 200:
            return  # a duplicate, or too late to tell
        self._seq_recent.add(ext)
        self.unique_frames += 1
        if ext > self._seq_max:
            self._seq_max = ext
            if len(self._seq_recent) > 512:
                floor = ext - 256
                self._seq_recent = {e for e in self._seq_recent if e >= floor}

    @property
    def lost(self) -> int:
        """Frames the vehicle sent on this link that never arrived (estimate)."""
        if self._seq_max is None:
            return 0
        return max(0, self._seq_max - self._seq_first + 1 - self.unique_frames)

    def _dispatch(self, msg: Message, now: float) -> None:
        st = self.status
        if isinstance(msg, Heartbeat):
            if msg.src_component != 1:
                return
            st.sysid = msg.src_system
            st.last_heartbeat = now
            st.mode = decode_custom_mode(msg.custom_mode)
            st.armed = bool(msg.base_mode & ARMED_FLAG)
        elif isinstance(msg, LocalPositionNed):
            self._position(msg, now)
        elif isinstance(msg, HomePosition):
            lla = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            if st.home_lla != lla:
                st.home_lla = lla
                st.home_enu = np.asarray(self.frame.to_enu(*lla), dtype=float)
                log.info(
                    "vehicle %d home %.7f, %.7f, %.3f m -> ENU %s",
                    self.expected_sysid,
                    *lla,
                    np.round(st.home_enu, 3),
                )
        elif isinstance(msg, Timesync):
            if msg.tc1 != 0:
                sent = self._ts_pending.pop(msg.ts1, None)
                if sent is not None:
                    self.timesync.add(sent, msg.tc1 * 1e-9, now)
        elif isinstance(msg, CommandAck):
            # the ACK's source is the command's target: that triple names the command
            fut = self._acks.get((msg.command, msg.src_system, msg.src_component))
            if fut is None or fut.done():
                self.unmatched_acks += 1
            elif msg.result != MavResult.IN_PROGRESS:
                fut.set_result(msg)
        elif isinstance(msg, Statustext):
            text = msg.text if isinstance(msg.text, str) else str(msg.text)
            st.texts.append(text)
            del st.texts[:-20]
            log.info("vehicle %d says: %s", self.expected_sysid, text)

    def _position(self, msg: LocalPositionNed, now: float) -> None:
        st = self.status
        if st.home_enu is None or not self.timesync.ready:
            return  # not yet placeable in the common frame or on the service clock
        t = self.timesync.to_local(msg.time_boot_ms * 1e-3)
        h = st.home_enu
        # NED (north, east, down) about the home -> ENU (east, north, up) common frame
        state = np.array([h[0] + msg.y, h[1] + msg.x, h[2] - msg.z, msg.vy, msg.vx, -msg.vz])
        self.samples += 1
        self.on_sample(self.index, t, state)

    # -- sending ---------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        self.send_frame(self.encoder.encode(msg))

    def send_frame(self, data: bytes) -> None:
        """Send an already encoded frame (and log it)."""
        if self.tlog is not None and self.unix_time is not None:
            self.tlog.write_frame(data, self.unix_time())
        self.endpoint.send(data)

    def send_timesync(self) -> None:
        now = self.clock.now()
        ts1 = int(now * 1e9)
        self._ts_pending[ts1] = now
        if len(self._ts_pending) > 32:
            for k in sorted(self._ts_pending)[:-16]:
                del self._ts_pending[k]
        self.send(Timesync(tc1=0, ts1=ts1))

    async def command(
        self,
        command: int,
        params: tuple[float, ...] = (),
        *,
        timeout: float = 0.5,
        retries: int = 3,
        target_component: int = 1,
    ) -> CommandAck:
        """COMMAND_LONG with the MAVLink command protocol: resend on no ACK.

        A command is keyed by (command, target system, target component): one is
        outstanding per key (a second caller waits for the first to end) and an ACK
        resolves only the command of its key, so e.g. DO_SET_MODE and
        SET_MESSAGE_INTERVAL to one vehicle run side by side, and two DO_SET_MODE calls
        (OFFBOARD, then HOLD) run one after the other instead of taking each other's ACK.
        ``timeout`` is per attempt, in seconds of the service clock (sim seconds under a
        scaled or stepped clock, like the vehicles' own turnaround).

        Raises:
            LinkTimeoutError: no ACK after ``retries + 1`` attempts of ``timeout`` seconds.
        """
        p = (list(params) + [math.nan] * 7)[:7]
        key = (int(command), self.expected_sysid, int(target_component))
        lock = self._busy.setdefault(key, asyncio.Lock())
        async with lock:
            loop = asyncio.get_running_loop()
            fut: asyncio.Future[CommandAck] = loop.create_future()
            self._acks[key] = fut
            try:
                for attempt in range(retries + 1):
                    self.send(
                        CommandLong(
                            target_system=self.expected_sysid,
                            target_component=target_component,
                            command=command,
                            confirmation=attempt,
                            param1=p[0],
                            param2=p[1],
                            param3=p[2],
                            param4=p[3],
                            param5=p[4],
                            param6=p[5],
                            param7=p[6],
                        )
                    )
                    if await self._settled(fut, timeout):
                        return fut.result()
                raise LinkTimeoutError(
                    f"vehicle {self.expected_sysid}: no ACK for command {command} after "
                    f"{retries + 1} attempts of {timeout} s"
                )
            finally:
                if self._acks.get(key) is fut:
                    del self._acks[key]
                fut.cancel()

    async def _settled(self, fut: asyncio.Future, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds of the service clock for ``fut``; True if done."""
        if fut.done():
            return True
        timer = asyncio.ensure_future(self.clock.sleep(timeout))
        try:
            await asyncio.wait((fut, timer), return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        return fut.done()

    async def set_mode(self, mode: Px4Mode, **kw) -> bool:
        """DO_SET_MODE to a PX4 mode; True when the vehicle accepted it."""
        base = 1 | (ARMED_FLAG if self.status.armed else 0)
        ack = await self.command(MavCmd.DO_SET_MODE, (base, mode.main, mode.sub), **kw)
        return ack.result == MavResult.ACCEPTED

    async def set_message_interval(self, msg_id: int, rate_hz: float, **kw) -> bool:
        ack = await self.command(MavCmd.SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate_hz), **kw)
        return ack.result == MavResult.ACCEPTED

    async def request_message(self, msg_id: int, **kw) -> bool:
        ack = await self.command(MavCmd.REQUEST_MESSAGE, (msg_id,), **kw)
        return ack.result == MavResult.ACCEPTED


class LinkHealth:
    """Every vehicle's link health with hysteresis, on the service clock (s).

    A vehicle is *lost* once ``lost_after`` seconds pass with no sample arriving, and
    *rejoins* only after samples have arrived steadily (no gap longer than ``gap``) for
    ``rejoin_after`` seconds; its first join needs no such wait. Health is judged on
    arrival times (the service clock when a sample is received), not on the samples'
    own time stamps, so an error in a vehicle's TIMESYNC offset (a vehicle clock that
    jumps, drifts or restarts) cannot make its link look lost, and a link whose samples
    trickle in around the timeout cannot flap: between a loss and a rejoin lie at least
    ``rejoin_after`` seconds.

    Args:
        n: vehicles.
        lost_after: seconds without a sample before a vehicle is lost (> 0).
        rejoin_after: seconds of steady samples before a lost vehicle rejoins (>= 0).
        gap: the longest pause between arrivals that still counts as steady (default
            ``lost_after / 4``).
    """

    def __init__(
        self, n: int, lost_after: float, rejoin_after: float = 1.0, gap: float | None = None
    ) -> None:
        if not (math.isfinite(lost_after) and lost_after > 0):
            raise ValueError(f"lost_after must be a positive number of seconds, got {lost_after}")
        if not (math.isfinite(rejoin_after) and rejoin_after >= 0):
            raise ValueError(f"rejoin_after must be >= 0 s, got {rejoin_after}")
        self.lost_after = float(lost_after)
        self.rejoin_after = float(rejoin_after)
        self.gap = float(gap) if gap is not None else self.lost_after / 4
        self.last = np.full(n, -np.inf)
        """Arrival time of each vehicle's newest sample (service clock, s)."""
        self._streak = np.full(n, np.nan)
        self._ever = np.zeros(n, dtype=bool)
        self.alive = np.zeros(n, dtype=bool)
        self.switches = 0

    def arrived(self, i: int, now: float) -> None:
        """A sample of vehicle ``i`` arrived at ``now``."""
        if not now - self.last[i] <= self.gap or math.isnan(self._streak[i]):
            self._streak[i] = now  # a new run of steady samples starts here
        self.last[i] = max(self.last[i], now)

    def fresh(self, now: float) -> np.ndarray:
        """(n,) True where a sample arrived within ``lost_after`` of ``now``."""
        return (now - self.last) < self.lost_after

    def update(self, now: float) -> np.ndarray:
        """Apply the hysteresis at ``now``; returns a copy of the (n,) alive mask."""
        since = now - self.last
        self._streak[since > self.gap] = np.nan  # a pause ends the steady run
        stale = since >= self.lost_after
        lost = self.alive & stale
        steady = np.nan_to_num(now - self._streak, nan=-1.0)
        join = ~self.alive & ~stale & ~np.isnan(self._streak)
        join &= (steady >= self.rejoin_after) | ~self._ever
        self.alive[lost] = False
        self.alive[join] = True
        self._ever |= join
        self.switches += int(lost.sum() + join.sum())
        return self.alive.copy()
