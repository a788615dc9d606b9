"""One vehicle's MAVLink link as the formation service sees it.

Owns the UDP endpoint (``udpin``: it binds a port and answers whoever talks to it), the
decoder of that link, the vehicle's reported state (mode, armed, home), its TIMESYNC
offset, and the command protocol (COMMAND_LONG with retries, matched COMMAND_ACK).
It turns LOCAL_POSITION_NED samples into states in the service's common frame and hands
them to a callback; it keeps no control logic.

Nothing that arrives is trusted (see :mod:`gcs.service.plausibility` and docs/service.md):
the link locks onto the UDP address its vehicle first spoke from, takes positions and home
only from the expected system id's autopilot component, passes every position sample
through a :class:`~gcs.service.plausibility.TelemetryGate`, accepts a changed home only
after a detected reboot, and re-synchronises (TIMESYNC offset, track) when the vehicle's
boot clock restarts. Refusals are counted per kind in ``rejected``.

The receive state of the position intake (sequence loss, the gate, the clock-evidence run,
the last accepted sample's times, home and clock offset) lives in the link's row of the
fleet's :class:`gcs.service.rxtable.LinkTable`, which the batched path
(:mod:`gcs.service.rxbatch`) works on for many links at once; :meth:`VehicleLink.handle` is
the per-frame path, and the one every odd datagram takes.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fcbase.errors import LinkTimeoutError
from gcs.core.timesync import BankRow, OffsetEstimator
from gcs.service import dialect as dialects
from gcs.service.dialect import ReferenceAcks
from gcs.service.gatebatch import GateRow
from gcs.service.plausibility import (
    REJECT_KINDS,
    GateBounds,
    RebootDetector,
    StreamWatchdog,
    home_plausible,
)
from gcs.service.rxtable import (
    ARMED_FLAG,
    DIALECTS,
    FAST_COUNTERS,
    LinkTable,
    RowRebootDetector,
)
from gcs.service.vehicle_texts import VehicleTexts
from protocol.clock import Clock
from protocol.codec import Decoder, Encoder
from protocol.dialect import PLANE_COMMANDS
from protocol.enums import MavCmd, MavResult
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandAck,
    CommandLong,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Message,
    ParamValue,
    Statustext,
    Timesync,
)
from protocol.px4 import Px4Mode, decode_custom_mode
from protocol.tlog import TlogWriter
from protocol.udp import Datagram, UdpEndpoint

log = logging.getLogger("gcs.link")
_KIND_COLUMN = {k: j for j, k in enumerate(REJECT_KINDS)}

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER
AUTOPILOT_COMPID = 1
PEER_RELOCK_S = 3.0
"""A link locked onto its vehicle's address moves to a new one only after the old one was
silent this long (s) and the new one sent the vehicle's autopilot heartbeat."""


@dataclass
class VehicleStatus:
    """What the vehicle last told us (times on the service clock, s)."""

    sysid: int | None = None
    last_heartbeat: float = -math.inf
    mode: Px4Mode | None = None
    autopilot: int | None = None
    """HEARTBEAT ``autopilot`` and ``type`` and ``custom_mode``: the vehicle's dialect
    (:mod:`gcs.service.dialect`) and its mode in that dialect."""
    mav_type: int | None = None
    custom_mode: int | None = None
    armed: bool = False
    home_lla: tuple[float, float, float] | None = None
    home_enu: np.ndarray | None = None  # home in the common frame, (3,) ENU metres
    texts: list[str] = field(default_factory=list)


def _get(name: str, kind: Callable = float) -> property:
    """A link attribute kept in its table row: ``table.<name>[row]``."""

    def get(self):
        return kind(getattr(self.table, name)[self.row])

    def put(self, value) -> None:
        getattr(self.table, name)[self.row] = value

    return property(get, put)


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
        bounds: the plausibility bounds of this vehicle (default: no speed limit known,
            the fallback bounds of :mod:`gcs.service.plausibility`).
        on_reset: called with ``index`` and a time t (s, service clock) when the vehicle's
            clock was re-synchronised (e.g. it rebooted): its samples later than t, if any,
            were stamped through the stale offset and must go.
        table, row: the fleet's :class:`gcs.service.rxtable.LinkTable` and this link's
            row in it (default: a table of its own); the batched receive path
            (:mod:`gcs.service.rxbatch`) works on the same rows.
        texts: the fleet's :class:`gcs.service.vehicle_texts.VehicleTexts` (default: one
            of its own), which logs the vehicles' STATUSTEXTs.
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
        bounds: GateBounds | None = None,
        on_reset: Callable[[int, float], None] | None = None,
        on_stamp: Callable[[float], None] | None = None,
        table: LinkTable | None = None,
        row: int | None = None,
        texts: VehicleTexts | None = None,
    ) -> None:
        b = bounds if bounds is not None else GateBounds(v_max=150.0, vz_max=50.0)
        if table is None:
            table, row = LinkTable([b]), 0
        self.table = table
        self.row = int(index if row is None else row)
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
        self.texts = texts if texts is not None else VehicleTexts()
        """Where the vehicle's STATUSTEXTs go (the fleet's, shared by its links)."""
        self._estimator: OffsetEstimator | BankRow = table.timesync.row(self.row)
        self._acks: dict[tuple[int, int, int], asyncio.Future[CommandAck]] = {}
        self._busy: dict[tuple[int, int, int], asyncio.Lock] = {}
        self.unmatched_acks = 0
        self.reference_acks = ReferenceAcks()
        """ACKs of the ArduPlane reference commands (sent without waiting for them)."""
        """COMMAND_ACKs for no command outstanding under their (command, sysid, compid)."""
        self.other_sysid = 0
        # loss estimate from the vehicle's 8-bit sequence numbers: table.seq
        self.gate = GateRow(table.gate, self.row)
        self.reboot = RowRebootDetector(b, table, self.row)
        self.watchdog = StreamWatchdog()
        self.on_reset = on_reset
        # lockstep across processes: every position stamp (service clock) before it is
        # judged, so the service clock that follows the fleet's sim time catches up first
        self.on_stamp = on_stamp
        # the vehicle's UDP address: a udpout link's target, else whoever first sends the
        # vehicle's frames
        self._peer: tuple | None = getattr(endpoint, "target", None)
        table.note_peer(self.row, self._peer)
        self.shared = False
        """The endpoint carries other vehicles too (one UDP port for the fleet,
        :class:`gcs.service.fleet_links.SharedPort`): send to :attr:`peer` only."""
        self.home_open = False
        self.home_wanted = False
        self.reboot_times: list[float] = []
        self.resyncs = 0
        self._told: set[str] = set()
        self.on_param: Callable[[int, ParamValue], None] | None = None
        """Called with (index, message) for every PARAM_VALUE from the vehicle's
        autopilot (the service reads its failsafe timeouts: gcs.service.failsafe_params)."""

    @property
    def timesync(self) -> OffsetEstimator | BankRow:
        """The clock offset estimator: the table's row (:attr:`LinkTable.timesync`)
        unless replaced (a lockstep fleet's fixed offset)."""
        return self._estimator

    @timesync.setter
    def timesync(self, est: OffsetEstimator | BankRow) -> None:
        self._estimator = est
        self._note_banked()

    @property
    def reboot(self) -> RebootDetector:
        """The reboot detector: the table's row (:class:`RowRebootDetector`) unless
        replaced."""
        return self._reboot

    @reboot.setter
    def reboot(self, det: RebootDetector) -> None:
        self._reboot = det
        self._note_banked()

    def _note_banked(self) -> None:
        """Whether this link's TIMESYNC answers can be taken in arrays: its estimator
        and detector are its rows of the table (:attr:`LinkTable.ts_banked`)."""
        ts, rb, tab = self._estimator, getattr(self, "_reboot", None), self.table
        self.table.ts_banked[self.row] = (
            isinstance(ts, BankRow)
            and ts.bank is tab.timesync
            and ts.k == self.row
            and isinstance(rb, RowRebootDetector)
            and rb.table is tab
            and rb.row == self.row
        )

    @property
    def _ts_pending(self) -> dict[int, float]:
        """The TIMESYNC requests awaited, {ts1: sent} (a copy of the table's row)."""
        return self.table.pending_timesync(self.row)

    @property
    def peer(self) -> tuple | None:
        """The vehicle's UDP address: a udpout link's target, else whoever first sent the
        vehicle's frames (moved only as :meth:`_from_peer` says)."""
        return self._peer

    @peer.setter
    def peer(self, addr: tuple | None) -> None:
        if addr != self._peer:
            self._peer = addr
            self.table.peer_changes += 1
            self.table.note_peer(self.row, addr)

    # -- the state kept in the fleet's table (row ``self.row``) -----------------------
    samples = _get("samples", int)
    """Position samples accepted."""
    last_position_rx = _get("last_position_rx")
    """Service time the last sample was accepted (s)."""
    _last_good_t = _get("last_good_t")
    """Its sample time (s)."""
    _peer_seen = _get("peer_seen")
    home_wanted = _get("home_wanted", bool)
    """HOME_POSITION to be requested again (after a reboot)."""
    home_open = _get("home_open", bool)
    """A new home is accepted (after a reboot)."""
    resync_wanted = _get("resync_wanted", bool)
    """TIMESYNC at the fast rate until the clock agrees."""
    _clock_run = _get("clock_run", int)
    """Position samples refused for their time since the last accepted one: the evidence
    a re-synchronisation needs (with ``_clock_last``, the newest (boot time s, arrival))."""

    @property
    def _clock_last(self) -> tuple[float, float] | None:
        boot = float(self.table.clock_last_boot[self.row])
        return None if math.isnan(boot) else (boot, float(self.table.clock_last_at[self.row]))

    @_clock_last.setter
    def _clock_last(self, value: tuple[float, float] | None) -> None:
        self.table.clock_last_boot[self.row] = math.nan if value is None else value[0]
        self.table.clock_last_at[self.row] = math.nan if value is None else value[1]

    @property
    def unique_frames(self) -> int:
        """Distinct autopilot frames received (by sequence number)."""
        return int(self.table.seq.unique[self.row])

    def decode_counts(self) -> dict[str, int]:
        """This link's decoder counters, with what the batched path decoded for it."""
        out = self.decoder.counters.as_dict()
        fast = self.table.counters[self.row]
        for k, name in enumerate(FAST_COUNTERS):
            out[name] += int(fast[k])
        return out

    def publish_placement(self) -> None:
        """Write this link's home and clock offset into its table row (after either
        changed), where the batched path reads them."""
        h = self.status.home_enu
        self.table.home_enu[self.row] = math.nan if h is None else h
        ts = self.timesync
        self.table.offset[self.row] = ts.offset if ts.ready else math.nan

    @property
    def rejected(self) -> dict[str, int]:
        """Refused input of this link by kind (see ``plausibility.REJECT_KINDS``)."""
        return dict(self.gate.counts)

    def _tell(self, kind: str) -> None:
        """A refusal of ``kind`` is being logged, once for the link (mirrored in the
        table's ``told`` for the batched path)."""
        self._told.add(kind)
        j = _KIND_COLUMN.get(kind)
        if j is not None:
            self.table.told[self.row, j] = True

    def _refuse(self, kind: str, detail: str = "") -> None:
        self.gate.refuse(kind)
        if kind not in self._told:  # once per link and kind; the counter says the rest
            self._tell(kind)
            log.warning(
                "vehicle %d: refused %s input%s (counted; further ones silently)",
                self.expected_sysid,
                kind,
                f": {detail}" if detail else "",
            )

    # -- receiving -------------------------------------------------------------------
    def handle(self, dg: Datagram) -> None:
        """Process one received datagram (never raises on its content)."""
        now = self.clock.now()
        if self.tlog is not None and self.unix_time is not None:
            self.tlog.write_datagram(dg.data, self.unix_time())
        msgs = self.decoder.decode(dg.data)
        if not self._from_peer(dg, msgs, now):
            return
        for msg in msgs:
            if msg.src_system != self.expected_sysid:
                self.other_sysid += 1
                self._refuse("sysid", f"system id {msg.src_system}")
                continue
            if msg.src_component == AUTOPILOT_COMPID:
                self._count_seq(msg.packet_seq)
            self.take(msg, now)

    def take(self, msg: Message, now: float) -> None:
        """Act on ``msg``, a message of the vehicle's system from its address, counted
        and sequence-checked (:meth:`handle` per frame; the batched receive path,
        :mod:`gcs.service.rxbatch`, for the HEARTBEATs it decodes). Never raises on its
        content."""
        try:
            self._dispatch(msg, now)
        except (ValueError, ArithmeticError) as err:  # never die of a frame's content
            self._refuse("range", f"{type(msg).__name__}: {err}")

    def _from_peer(self, dg: Datagram, msgs: list[Message], now: float) -> bool:
        """Is ``dg`` from the vehicle's address? Locks onto the first address that sends
        the vehicle's frames; moves only after PEER_RELOCK_S of silence from it, to an
        address that sends the vehicle's autopilot heartbeat."""
        mine = any(m.src_system == self.expected_sysid for m in msgs)
        if self.peer is None or dg.addr == self.peer:
            if mine:
                if self.peer is None:
                    log.info("vehicle %d speaks from %s", self.expected_sysid, dg.addr)
                self.peer = dg.addr
                self._peer_seen = now
            return True
        hb = any(
            isinstance(m, Heartbeat)
            and m.src_system == self.expected_sysid
            and m.src_component == AUTOPILOT_COMPID
            for m in msgs
        )
        if hb and now - self._peer_seen > PEER_RELOCK_S:
            log.warning(
                "vehicle %d: now speaks from %s (%s silent %.1f s)",
                self.expected_sysid,
                dg.addr,
                self.peer,
                now - self._peer_seen,
            )
            self.peer = dg.addr
            self._peer_seen = now
            return True
        if msgs:
            self._refuse("peer", f"frames from {dg.addr}, the vehicle is at {self.peer}")
        return False

    def _count_seq(self, seq: int) -> None:
        self.table.seq.count_one(self.row, seq)

    @property
    def lost(self) -> int:
        """Frames the vehicle sent on this link that never arrived (estimate)."""
        sq = self.table.seq
        r = self.row
        if not sq.has[r]:
            return 0
        return max(0, int(sq.newest[r] - sq.first[r] + 1 - sq.unique[r]))

    def _dispatch(self, msg: Message, now: float) -> None:
        st = self.status
        if isinstance(msg, Heartbeat):
            if msg.src_component != 1:
                return
            tab, row = self.table, self.row
            tab.hb_last[row] = -1  # not known to be the status until applied in full
            st.sysid = msg.src_system
            st.last_heartbeat = now
            st.mode = decode_custom_mode(msg.custom_mode)
            st.autopilot, st.mav_type, st.custom_mode = msg.autopilot, msg.type, msg.custom_mode
            st.armed = bool(msg.base_mode & ARMED_FLAG)
            # for the tick's vectorised dialect split and engage check (FleetLinks)
            tab.dialect[row] = DIALECTS.index(dialects.dialect(st))
            tab.engaged[row] = dialects.engaged(st)
            tab.last_heartbeat[row] = now
            # the same fields again change nothing but the time (rxbatch's repeats)
            tab.hb_last[row] = (st.sysid, st.autopilot, st.mav_type, st.custom_mode, st.armed)
        elif isinstance(msg, LocalPositionNed):
            if msg.src_component != AUTOPILOT_COMPID:
                self._refuse("compid", f"position from component {msg.src_component}")
                return
            self._position(msg, now)
        elif isinstance(msg, HomePosition):
            if msg.src_component != AUTOPILOT_COMPID:
                self._refuse("compid", f"home from component {msg.src_component}")
                return
            self._home(msg)
        elif isinstance(msg, Timesync):
            self._timesync(msg.tc1, msg.ts1, now)
        elif isinstance(msg, CommandAck):
            # the ACK's source is the command's target: that triple names the command
            fut = self._acks.get((msg.command, msg.src_system, msg.src_component))
            if fut is None and msg.command in PLANE_COMMANDS:
                self.reference_acks.add(msg.result)  # fire-and-forget references
            elif fut is None or fut.done():
                self.unmatched_acks += 1
            elif msg.result != MavResult.IN_PROGRESS:
                fut.set_result(msg)
        elif isinstance(msg, ParamValue):
            if msg.src_component == AUTOPILOT_COMPID and self.on_param is not None:
                self.on_param(self.index, msg)
        elif isinstance(msg, Statustext):
            text = msg.text if isinstance(msg.text, str) else str(msg.text)
            # sanitised, rate-limited and grouped with the fleet's (gcs.service.vehicle_texts)
            st.texts.append(
                self.texts.take(self.index, self.expected_sysid, msg.severity, text, now)
            )
            del st.texts[:-20]

    def take_timesync(self, tc1: int, ts1: int, now: float) -> None:
        """:meth:`take` of a TIMESYNC(tc1, ts1) from the vehicle's autopilot system,
        without the message object (the batched path: a round of answers from every
        vehicle at once)."""
        try:
            self._timesync(tc1, ts1, now)
        except (ValueError, ArithmeticError) as err:  # never die of a frame's content
            self._refuse("range", f"Timesync: {err}")

    def _timesync(self, tc1: int, ts1: int, now: float) -> None:
        if tc1 != 0:
            sent = self.table.pop_timesync(self.row, ts1)
            if sent is not None:
                try:
                    self._timesync_answer(sent, tc1 * 1e-9, now)
                finally:
                    self.publish_placement()

    def _home(self, msg: HomePosition) -> None:
        st = self.status
        lla = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        if st.home_lla == lla:
            self.home_open = self.home_wanted = False
            return
        enu = np.asarray(self.frame.to_enu(*lla), dtype=float)
        kind = home_plausible(*lla, enu, self.gate.bounds.max_range_m)
        if kind:
            self._refuse(kind, f"home {lla}")
            return
        if st.home_lla is not None and not self.home_open:
            self._refuse("home_change", f"home moved to {lla} without a reboot")
            return
        st.home_lla = lla
        st.home_enu = enu
        self.table.home_lla[self.row] = lla  # the batched path's repeated-home check
        self.publish_placement()
        self.home_open = self.home_wanted = False
        log.info(
            "vehicle %d home %.7f, %.7f, %.3f m -> ENU %s",
            self.expected_sysid,
            *lla,
            np.round(st.home_enu, 3),
        )

    def _timesync_answer(self, sent: float, remote: float, now: float) -> None:
        """One TIMESYNC answer: feed the estimator, refuse an outlier, or detect a reboot."""
        if not math.isfinite(remote) or now < sent:
            return
        if getattr(self.timesync, "fixed", False):
            # one clock by construction (lockstep): nothing to estimate or re-synchronise;
            # a raw offset only says how far the followed clock lagged the fleet then
            self.timesync.add(sent, remote, now)
            return
        offset = remote - 0.5 * (sent + now)
        est = self.timesync.offset if self.timesync.ready else None
        rb = self.reboot
        # the position stream's evidence counts only for a jump (RebootDetector.exchange):
        # the usual answer, in line with the estimate, does not read it (a TIMESYNC round
        # answers from every vehicle at once)
        evidence = False
        settled = (
            est is None or not math.isfinite(offset) or abs(offset - est) <= rb.bounds.reboot_jump_s
        )  # exchange's verdict then does not depend on the evidence
        if not settled:
            last = self._clock_last
            evidence = (
                self._clock_run >= rb.evidence_samples
                and last is not None
                and rb.fits(last[0], last[1], offset)
            )
        verdict = rb.exchange(offset, est, evidence)
        if verdict == "ok":
            self.timesync.add(sent, remote, now)
        elif verdict == "outlier":
            self.resync_wanted = True  # confirm or refute it quickly
            self._refuse("timesync", f"offset {offset:.3f} s against {est:.3f} s")
        else:
            self._resynchronise(sent, remote, now, offset - (est or 0.0), verdict == "reboot")

    def _resynchronise(
        self, sent: float, remote: float, now: float, jump: float, reboot: bool
    ) -> None:
        """The vehicle's clock is not where the estimate says: after a reboot (its boot
        clock restarted) new offset, new track, a new home allowed; otherwise (the
        estimate was wrong) new offset and track only."""
        log.warning(
            "vehicle %d %s (clock %+.3f s against the estimate): re-synchronising",
            self.expected_sysid,
            "rebooted" if reboot else "clock estimate was wrong",
            jump,
        )
        self.timesync.reset()
        self.timesync.add(sent, remote, now)
        self.gate.reset()
        self._clock_run = 0
        self._clock_last = None
        self.resync_wanted = False
        if reboot:
            self.home_open = self.home_wanted = True
            self.reboot_times.append(now)
        else:
            self.resyncs += 1
        keep = self._last_good_t
        self._last_good_t = -math.inf
        if self.on_reset is not None:
            # after a reboot the samples before it were stamped right; after a wrong
            # estimate none were
            self.on_reset(self.index, keep if reboot else -math.inf)

    def _position(self, msg: LocalPositionNed, now: float) -> None:
        st = self.status
        self.publish_placement()
        if st.home_enu is None or not self.timesync.ready:
            return  # not yet placeable in the common frame or on the service clock
        t = self.timesync.to_local(msg.time_boot_ms * 1e-3)
        h = st.home_enu
        # NED (north, east, down) about the home -> ENU (east, north, up) common frame
        state = np.array([h[0] + msg.y, h[1] + msg.x, h[2] - msg.z, msg.vy, msg.vx, -msg.vz])
        if self.on_stamp is not None and math.isfinite(t):
            self.on_stamp(t)
            now = max(now, self.clock.now())
        kind = self.gate.check(t, state, now)
        if kind is not None:
            self.warn_refused(kind, msg.time_boot_ms, t, now)
            if kind in ("past", "future"):
                self.resync_wanted = True  # a clock that disagrees: check it at once
                self._clock_run += 1
                self._clock_last = (msg.time_boot_ms * 1e-3, now)
            return
        self.resync_wanted = False
        self._clock_run = 0
        self._clock_last = None
        self.last_position_rx = now
        self._last_good_t = max(self._last_good_t, t)
        self.samples += 1
        self.on_sample(self.index, t, state)

    def warn_refused(self, kind: str, time_boot_ms: int, t: float, now: float) -> None:
        """Log a refused position sample, once per link and kind (the counter says the rest)."""
        if kind not in self._told:
            self._tell(kind)
            log.warning(
                "vehicle %d: refused %s position (time_boot_ms %d -> t %.3f s at %.3f s; "
                "counted, further ones silently)",
                self.expected_sysid,
                kind,
                time_boot_ms,
                t,
                now,
            )

    # -- sending ---------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        self.send_frame(self.encoder.encode(msg))

    def send_frame(self, data: bytes) -> None:
        """Send an already encoded frame (and log it). On a shared port
        (:attr:`shared`) it goes to this vehicle's address only, and nowhere while that
        is unknown."""
        if self.tlog is not None and self.unix_time is not None:
            self.tlog.write_frame(data, self.unix_time())
        if self.shared:
            if self.peer is not None:
                self.endpoint.send_to(data, self.peer)
            return
        self.endpoint.send(data)

    def send_frames(self, frames: list[bytes]) -> None:
        """Send already encoded frames in one datagram (each logged as its own frame): a
        reference that takes several messages (ArduPlane's three GUIDED_CHANGE_*) arrives
        whole, so a lockstep vehicle never steps on part of it."""
        if self.tlog is not None and self.unix_time is not None:
            for data in frames:
                self.tlog.write_frame(data, self.unix_time())
        if self.shared:
            if self.peer is not None:
                self.endpoint.send_to(b"".join(frames), self.peer)
            return
        self.endpoint.send(b"".join(frames))

    def send_timesync(self) -> None:
        now = self.clock.now()
        ts1 = int(now * 1e9)
        self.expect_timesync(ts1, now)
        self.send(Timesync(tc1=0, ts1=ts1))

    def expect_timesync(self, ts1: int, now: float) -> None:
        """A TIMESYNC request ``ts1`` went to this vehicle at ``now`` (service clock): its
        answer is awaited (on a shared port one request goes to every vehicle behind an
        address, and each answers it)."""
        self.table.expect_timesync(self.row, ts1, now)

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

    def arrived_many(self, rows: np.ndarray, now: float) -> None:
        """Samples of the distinct vehicles ``rows`` arrived at ``now``."""
        restart = ~(now - self.last[rows] <= self.gap) | np.isnan(self._streak[rows])
        self._streak[rows[restart]] = now
        self.last[rows] = np.maximum(self.last[rows], now)

    def fresh(self, now: float) -> np.ndarray:
        """(n,) True where a sample arrived within ``lost_after`` of ``now``."""
        return (now - self.last) < self.lost_after

    def peek(self, now: float) -> np.ndarray:
        """The (n,) mask :meth:`update` would return at ``now``, without applying it (a
        reader, e.g. a status report, must not move the hysteresis the control sees)."""
        since = now - self.last
        streak = np.where(since > self.gap, np.nan, self._streak)
        stale = since >= self.lost_after
        steady = np.nan_to_num(now - streak, nan=-1.0)
        join = ~self.alive & ~stale & ~np.isnan(streak)
        join &= (steady >= self.rejoin_after) | ~self._ever
        alive = self.alive.copy()
        alive[self.alive & stale] = False
        alive[join] = True
        return alive

    def update(self, now: float) -> np.ndarray:
        """Apply the hysteresis at ``now``; returns a copy of the (n,) alive mask."""
        since = now - self.last
        self._streak[since > self.gap] = np.nan  # a pause ends the steady run
        stale = since >= self.lost_after
        lost = self.alive & stale
        steady = now - self._streak
        if not math.isfinite(steady.sum()):  # (np.nan_to_num's per-call cost only then)
            steady = np.nan_to_num(steady, nan=-1.0)
        join = ~self.alive & ~stale & ~np.isnan(self._streak)
        join &= (steady >= self.rejoin_after) | ~self._ever
        self.alive[lost] = False
        self.alive[join] = True
        self._ever |= join
        self.switches += int(lost.sum() + join.sum())
        return self.alive.copy()
