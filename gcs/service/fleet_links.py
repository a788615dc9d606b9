"""The fleet's MAVLink links: set-up, signing, the periodic exchanges, setpoints out.

:class:`FleetLinks` opens one :class:`gcs.service.link.VehicleLink` per vehicle and one UDP
endpoint per distinct URL (``udpin://`` binds and answers whoever sends, ``udpout://``
sends to a vehicle that listens). Vehicles that share a URL share its endpoint, the way
QGroundControl and MAVProxy take every vehicle on 14550: a :class:`SharedPort` routes each
received frame to its vehicle's link by the frame's system id (a system not in the fleet
is counted and dropped), and each link keeps its own address lock, decoder and gate. It
holds the signing key and state shared by all links, hands every
received datagram to its link (which decodes it, gates it through
:mod:`gcs.service.plausibility` and maps it into the common ENU frame), and runs the
exchanges every link needs: the GCS heartbeat, TIMESYNC, the position stream rate and the
home position (re-requested when they stop). :meth:`FleetLinks.send_setpoints` encodes
the fleet's references in one vectorised batch and sends each vehicle its frame.

The coroutines here are run as named tasks of the service's TaskGroup; the links read
no clock but the injected one.
"""

from __future__ import annotations

import asyncio
import logging
import math
from pathlib import Path

import numpy as np

from fcbase.errors import ConfigError, LinkTimeoutError
from gcs.core.timesync import OffsetEstimator
from gcs.service import dialect as dialects
from gcs.service.link import GCS_COMPID, GCS_SYSID, VehicleLink
from gcs.service.plausibility import REJECT_KINDS, GateBounds
from gcs.service.rxbatch import BatchReceiver, OnSamples, compiled_kernels
from gcs.service.rxtable import DIALECTS, LinkTable
from gcs.service.vehicle_texts import VehicleTexts
from protocol.clock import Clock
from protocol.codec import BatchEncoder, Decoder, Encoder, frame_spans
from protocol.dialect import Dialect, plane_reference_fields
from protocol.enums import MavAutopilot, MavFrame, MavState, MavType
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    SetPositionTargetLocalNed,
    Timesync,
)
from protocol.setpoint import SetpointKind
from protocol.tlog import TlogWriter
from protocol.udp import Address, Datagram, Inbox, UdpEndpoint

log = logging.getLogger("gcs.service")


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpin://HOST:PORT`` or ``udpout://HOST:PORT`` -> (kind, host, port)."""
    kind, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or kind not in ("udpin", "udpout") or not host or not port.isdigit():
        raise ConfigError(
            f"bad vehicle URL {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT"
        )
    if not 0 < int(port) < 65536:
        raise ConfigError(f"bad port in {url!r}")
    return kind, host, int(port)


class SharedTimeOffset(OffsetEstimator):
    """Lockstep: the vehicles' clock is the service's, so the offset is zero by
    construction (the exchanges still measure the round trip; the link neither refuses
    nor re-synchronises on them: in ``gcs serve --lockstep`` the followed clock lags the
    fleet by up to seconds before the fleet is coupled, and a raw offset that size was
    taken for a wrong estimate, a re-sync every 0.4 s that never converged)."""

    fixed = True

    @property
    def offset(self) -> float:
        if not self.ready:
            raise LookupError("no TIMESYNC exchange yet")
        return 0.0


SHARED_QUEUE_PER_VEHICLE = 64
"""Datagrams held per vehicle of a shared port in the service's inbox (a per-vehicle
endpoint holds the inbox's own limit)."""
SHARED_RCVBUF = 4 << 20
"""SO_RCVBUF asked for a shared port (the kernel caps it at net.core.rmem_max)."""
MAX_TOLD_SYSIDS = 32
"""Foreign system ids logged by name on one port; the rest are only counted."""


def format_url(url: tuple[str, str, int]) -> str:
    kind, host, port = url
    return f"{kind}://{host}:{port}"


def _one_system(data: bytes) -> int | None:
    """The system id of a datagram made of whole MAVLink 2 frames of one system (a
    vehicle's own datagram), else None (then :func:`protocol.codec.frame_spans` splits
    it). Reads only the headers' length, flags and system id bytes."""
    n = len(data)
    if n < 12 or data[0] != 0xFD:
        return None
    sysid = data[5]
    i = 0
    while i + 12 <= n:
        if data[i] != 0xFD or data[i + 5] != sysid:
            return None
        i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
    return sysid if i == n else None


class SharedPort:
    """One UDP endpoint carrying several vehicles' links, demultiplexed by system id.

    Every frame goes to the link of its header's system id, in its datagram's order (a
    datagram of one system, the usual case, goes whole); the link then applies the
    rules it applies on a port of its own (its address lock, signature check, component
    and plausibility rules: docs/security.md). Frames of a system id not in ``links`` are
    counted in ``foreign`` and dropped, bytes that are no frame in ``junk``.
    """

    def __init__(self, url: tuple[str, str, int], endpoint: UdpEndpoint, links) -> None:
        self.url = url
        self.endpoint = endpoint
        self.links: list[VehicleLink] = list(links)
        self.by_sysid: dict[int, VehicleLink] = {}
        for lk in self.links:
            other = self.by_sysid.get(lk.expected_sysid)
            if other is not None:
                raise ConfigError(
                    f"vehicles {other.index + 1} and {lk.index + 1} (fleet order) both have "
                    f"system id {lk.expected_sysid} on {format_url(url)}: one port carries "
                    "each system id once"
                )
            self.by_sysid[lk.expected_sysid] = lk
            lk.shared = True
        self.foreign = 0
        """Frames of a system id that is not in the fleet (dropped)."""
        self.foreign_by_sysid: dict[int, int] = {}
        self.junk = 0
        """Datagrams with bytes that belong to no frame (those bytes dropped)."""

    def dispatch(self, dg: Datagram) -> None:
        """Route one datagram's frames to their vehicles' links."""
        data = dg.data
        sysid = _one_system(data)
        if sysid is not None:  # the usual datagram: MAVLink 2 frames of one system
            lk = self.by_sysid.get(sysid)
            if lk is None:
                self._foreign(sysid)
            else:
                lk.handle(dg)
            return
        spans, junk = frame_spans(data)
        if junk:
            self.junk += 1
        parts: dict[int, list[bytes]] = {}
        for sp in spans:
            parts.setdefault(sp.sysid, []).append(data[sp.start : sp.end])
        for sysid, frames in parts.items():
            lk = self.by_sysid.get(sysid)
            if lk is None:
                self._foreign(sysid, len(frames))
            else:
                lk.handle(Datagram(dg.source, b"".join(frames), dg.addr))

    def _foreign(self, sysid: int, frames: int = 1) -> None:
        self.foreign += frames
        seen = self.foreign_by_sysid
        if sysid in seen or len(seen) < MAX_TOLD_SYSIDS:
            if sysid not in seen:
                log.warning(
                    "%s: frames of system id %d, not in the fleet: dropped (counted; "
                    "further ones silently)",
                    format_url(self.url),
                    sysid,
                )
            seen[sysid] = seen.get(sysid, 0) + frames

    def addresses(self) -> dict[Address, list[VehicleLink]]:
        """The links behind each known vehicle address (vehicles not heard yet: none)."""
        out: dict[Address, list[VehicleLink]] = {}
        for lk in self.links:
            if lk.peer is not None:
                out.setdefault(lk.peer, []).append(lk)
        return out

    def send_to(self, frame: bytes, addr: Address, tlog: TlogWriter | None, unix_time) -> None:
        if tlog is not None and unix_time is not None:
            tlog.write_frame(frame, unix_time())
        self.endpoint.send_to(frame, addr)

    def counters(self) -> dict:
        return {
            "url": format_url(self.url),
            "vehicles": len(self.links),
            "foreign_frames": self.foreign,
            "foreign_by_sysid": dict(self.foreign_by_sysid),
            "junk_datagrams": self.junk,
            "rx_datagrams": self.endpoint.stats.rx_datagrams,
            "rx_dropped": self.endpoint.stats.rx_dropped,
            "rx_overflow": self.endpoint.stats.rx_overflow,
        }


PACK_BYTES = 1100
"""Setpoint frames packed into one datagram for vehicles behind one address start below
this offset (so a datagram stays under 1100 + one frame, within a 1500-byte MTU)."""


def px4_setpoint_fields(stamp_s, sysids, refs, idx, home_up, vertical, climb_rate) -> dict:
    """The SET_POSITION_TARGET_LOCAL_NED fields (a batch encoder's columns) of the PX4
    setpoints for rows ``idx`` of the ENU references ``refs`` (n, 3), stamped ``stamp_s``:
    velocity + altitude, or with ``climb_rate`` the ``vertical`` field given (``{"vz":
    ...}`` of the rows ``idx``)."""
    return {
        "time_boot_ms": round(stamp_s * 1000) & 0xFFFFFFFF,
        "target_system": sysids[idx],
        "target_component": 1,
        "coordinate_frame": MavFrame.LOCAL_NED,
        "type_mask": (
            SetpointKind.VELOCITY if climb_rate else SetpointKind.VELOCITY_ALTITUDE
        ).heading_free_mask,
        # ENU (x east, y north, z up) -> the vehicle's LOCAL_NED
        "vx": refs[idx, 1],
        "vy": refs[idx, 0],
        **(vertical if vertical is not None else {"z": home_up[idx] - refs[idx, 2]}),
    }


def pack_plan(data: np.ndarray, length: np.ndarray, key: np.ndarray, jit=None) -> tuple:
    """How the frames of a batch (``data`` (m, W) uint8, ``length`` (m,)) go out packed,
    for every address group at once: frame j belongs to group ``key[j]`` (-1: none, left
    out). Returns (the frames back to back as bytes, the groups in ascending key order and
    each group's frames in frame order; each datagram's start and end offset in them; its
    group), as lists: a datagram starts at each frame of a group that begins past a
    multiple of :data:`PACK_BYTES` counted from the group's first byte (so it stays under
    PACK_BYTES plus one frame). No Python per group or per frame; ``jit``:
    :mod:`protocol.encodejit`, whose :func:`~protocol.encodejit.pack_groups` does it in
    one compiled loop (the same bytes and cuts)."""
    if jit is not None:
        return jit.pack_groups(data, length, key, PACK_BYTES)
    have = np.flatnonzero(key >= 0)
    if not have.size:
        return b"", [], [], []
    order = have[np.argsort(key[have], kind="stable")]
    ks = key[order]
    ln = length[order].astype(np.int64)
    packed = data[order][np.arange(data.shape[1]) < ln[:, None]].tobytes()
    ends = np.cumsum(ln)
    starts = ends - ln
    first = np.empty(ks.size, dtype=bool)
    first[0] = True
    np.not_equal(ks[1:], ks[:-1], out=first[1:])
    # each frame's offset in its own group's bytes, in blocks of PACK_BYTES
    block = (starts - starts[first][np.cumsum(first) - 1]) // PACK_BYTES
    cut = first.copy()
    cut[1:] |= block[1:] != block[:-1]
    at = starts[cut]
    return packed, at.tolist(), [*at[1:].tolist(), int(ends[-1])], ks[cut].tolist()


class FleetLinks:
    """The links to ``vehicle_ids`` (fleet order) at ``urls`` ((kind, host, port) per
    vehicle; one URL for a fleet of several: the whole fleet on that one port).

    Vehicles with the same URL share one endpoint (:class:`SharedPort`). ``sysids``: the
    vehicles' MAVLink system ids (default ``vehicle_ids``; a fleet above 254 vehicles
    repeats system ids on different links). ``unix_time`` stamps the tlog and the
    signatures; ``signing_key`` (a key file, None: unsigned) signs everything sent and
    refuses unsigned or replayed input.
    """

    def __init__(
        self,
        vehicle_ids,
        urls: tuple[tuple[str, str, int], ...],
        clock: Clock,
        unix_time,
        origin: tuple[float, float, float],
        *,
        signing_key: Path | str | None = None,
        signing_link_id: int = 0,
        signing_state: Path | str | None = None,
        sysids=None,
    ) -> None:
        self.vehicle_ids = tuple(vehicle_ids)
        n = len(self.vehicle_ids)
        if len(urls) == 1 and n > 1:
            urls = tuple(urls) * n  # one port for the whole fleet
        if len(urls) != n:
            raise ConfigError(
                f"{len(urls)} vehicle links given for {n} vehicles (give one URL per "
                "vehicle, or one URL for the whole fleet)"
            )
        self.urls = tuple(urls)
        self.sysids = tuple(sysids) if sysids is not None else self.vehicle_ids
        if len(self.sysids) != n:
            raise ConfigError(f"{len(self.sysids)} system ids given for {n} vehicles")
        bad = [s for s in self.sysids if not 1 <= s <= 255]
        if bad:
            raise ConfigError(f"system ids must be 1..255, got {bad[0]}")
        self.ports: list[SharedPort] = []
        self._handlers: list = []
        self.table: LinkTable | None = None
        self.rx: BatchReceiver | None = None
        self._groups: tuple[int, np.ndarray, list] | None = None
        self._attention: list[asyncio.Event] | None = None
        self._watch_busy: np.ndarray | None = None
        self._peer_groups: tuple | None = None
        self._solo: tuple[list, list[VehicleLink]] | None = None
        self._ts_due: np.ndarray | None = None
        self._group_rows_cache: tuple[int, list] | None = None
        """When each link's next TIMESYNC request is due (service clock, s; by row)."""
        """The batched receive path (:mod:`gcs.service.rxbatch`), when ``open`` was given
        ``on_samples``; None: every datagram takes the per-frame path."""
        self.clock = clock
        self.unix_time = unix_time
        self.frame = LocalFrame(*origin)
        self.links: list[VehicleLink] = []
        self.texts = VehicleTexts(self.vehicle_ids)
        """The fleet's STATUSTEXTs into the log (every link's; grouped across vehicles)."""
        self.endpoints: list[UdpEndpoint] = []
        self.tlog: TlogWriter | None = None
        self.signer = None
        self._key = None
        self._signing_state = None
        if signing_key is not None:
            from protocol.signing import Signer, SigningState, default_state_path, load_key

            self._key = load_key(signing_key)
            self._signing_state = SigningState(
                signing_state or default_state_path(signing_key, "gcs"), self._key
            )
            # one signer for everything we send, so timestamps to a vehicle always rise
            self.signer = Signer(
                self._key,
                link_id=signing_link_id,
                clock_unix=unix_time,
                state=self._signing_state,
            )
            log.info(
                "MAVLink 2 signing on (key %s, link id %d, state %s); unsigned input is rejected",
                self._key.fingerprint,
                signing_link_id,
                self._signing_state.path,
            )
        self.encoder = Encoder(GCS_SYSID, GCS_COMPID, signer=self.signer)
        self._sp_encoder = BatchEncoder(SetPositionTargetLocalNed, signer=self.signer)
        self._cmd_encoder = BatchEncoder(CommandInt, signer=self.signer)
        self.lateral_accel = np.full(n, 50.0)
        """ArduPlane GUIDED_CHANGE_HEADING param3, m/s² per vehicle (the service sets the
        mission's v_max·ω_max)."""
        self.speed_band = (0.0, math.inf)
        """ArduPlane GUIDED_CHANGE_SPEED is sent inside it (the service sets the mission's
        [v_min, v_max]; ArduPlane refuses a speed outside its airspeed band)."""
        self._sysids = np.array(self.sysids)

    # -- set-up ------------------------------------------------------------------------
    def compile_setpoints(self) -> bool:
        """Frame the setpoint and command batches with :mod:`protocol.encodejit` (its
        kernels loaded now; the same bytes as numpy, for a tenth of the CPU at 1000
        vehicles) where numba imports. Returns whether they are."""
        try:
            from protocol import encodejit
        except ImportError:  # numba not installed, or its llvmlite broken
            return False
        encodejit.warm()
        self._sp_encoder.jit = encodejit
        self._cmd_encoder.jit = encodejit
        return True

    def _decoder(self) -> Decoder:
        if self._key is None:
            return Decoder()
        from protocol.signing import Verifier

        return Decoder(signing=Verifier(self._key, signer=self.signer, state=self._signing_state))

    async def open(
        self,
        inbox: Inbox,
        limits,
        on_sample,
        on_reset,
        on_stamp=None,
        *,
        tlog_path: Path | None = None,
        shared_clock: bool = False,
        on_samples: OnSamples | None = None,
        rx_compiled: bool = False,
    ) -> None:
        """Open every endpoint into ``inbox`` and make its link (samples gated with the
        mission's ``limits``; callbacks as :class:`VehicleLink`'s). ``shared_clock``: the
        vehicles' clock is the service's (lockstep), so their TIMESYNC offset is zero.
        ``on_samples``: take received batches through the batched path
        (:class:`gcs.service.rxbatch.BatchReceiver`), whose accepted samples go there
        (``on_sample`` still gets those of the per-frame path); ``rx_compiled``: its byte
        loops compiled (:func:`gcs.service.rxbatch.compiled_kernels`) where numba imports.
        What was opened before a failure is closed by :meth:`close`."""
        if tlog_path is not None:
            self.tlog = TlogWriter(tlog_path)
        groups: dict[tuple[str, str, int], list[int]] = {}
        for k, url in enumerate(self.urls):
            groups.setdefault(url, []).append(k)
        links: list[VehicleLink | None] = [None] * len(self.urls)
        bounds = GateBounds.from_limits(limits)
        self.table = table = LinkTable([bounds] * len(self.urls))
        owners: list[VehicleLink | None] = []
        for src, ((kind, host, port), members) in enumerate(groups.items()):
            shared = len(members) > 1
            extra = {"buffer_bytes": SHARED_RCVBUF, "read_budget": 1024} if shared else {}
            if kind == "udpin":
                ep = await UdpEndpoint.open(
                    bind=(host, port), inbox=inbox, source=src, clock=self.clock, **extra
                )
            else:
                ep = await UdpEndpoint.open(
                    bind=("0.0.0.0", 0),
                    target=(host, port),
                    inbox=inbox,
                    source=src,
                    clock=self.clock,
                    **extra,
                )
            self.endpoints.append(ep)
            for k in members:
                links[k] = VehicleLink(
                    k,
                    self.sysids[k],
                    ep,
                    self.encoder,
                    self.frame,
                    self.clock,
                    on_sample,
                    self.tlog,
                    self.unix_time,
                    self._decoder(),
                    bounds=bounds,
                    on_reset=on_reset,
                    on_stamp=on_stamp,
                    table=table,
                    row=k,
                    texts=self.texts,
                )
            if shared:
                inbox.set_limit(src, max(inbox.limit, SHARED_QUEUE_PER_VEHICLE * len(members)))
                sp = SharedPort((kind, host, port), ep, [links[k] for k in members])
                self.ports.append(sp)
                self._handlers.append(sp.dispatch)
                owners.append(None)
            else:
                self._handlers.append(links[members[0]].handle)  # type: ignore[union-attr]
                owners.append(links[members[0]])
        self.links = [lk for lk in links if lk is not None]
        if shared_clock:
            for lk in self.links:
                lk.timesync = SharedTimeOffset()
        if on_samples is not None:
            port_of: dict[int, SharedPort] = {id(p.endpoint): p for p in self.ports}
            self.rx = BatchReceiver(
                self.links,
                table,
                self._handlers,
                [port_of.get(id(ep)) for ep in self.endpoints],
                owners,
                self.clock,
                on_samples,
                compiled_kernels() if rx_compiled else None,
            )
        log.info(
            "links: %s",
            ", ".join(
                f"{format_url(url)}" + (f" ({len(m)} vehicles)" if len(m) > 1 else "")
                for url, m in groups.items()
            ),
        )

    def close(self) -> None:
        """Close the sockets, the tlog and the signing state."""
        for ep in self.endpoints:
            ep.close()
        if self.tlog is not None:
            self.tlog.close()
        if self._signing_state is not None:
            self._signing_state.close()

    def dispatch(self, batch) -> None:
        """Hand each received datagram to its vehicle's link (through the batched path
        when there is one)."""
        if self.rx is not None:
            self.rx.receive(batch)
            return
        handlers = self._handlers
        for dg in batch:
            handlers[dg.source](dg)

    # -- what the links know -----------------------------------------------------------
    def home_up(self) -> np.ndarray:
        """Each vehicle's home height in the common frame (n,), NaN where unknown."""
        assert self.table is not None
        return self.table.home_enu[:, 2].copy()  # published by each link on a new home

    def ready(self, fresh: np.ndarray) -> np.ndarray:
        """(n,) links with a home, a clock offset and (``fresh``) steady telemetry."""
        return np.array(
            [
                lk.status.home_enu is not None and lk.timesync.ready and bool(fresh[i])
                for i, lk in enumerate(self.links)
            ]
        )

    def offboard(self, i: int) -> bool:
        """Vehicle i reports the mode it follows the service in (PX4 OFFBOARD, ArduPilot
        GUIDED; :mod:`gcs.service.dialect`)."""
        return dialects.engaged(self.links[i].status)

    def offboard_mask(self) -> np.ndarray:
        """(n,) :meth:`offboard` of every vehicle (as their last HEARTBEATs say)."""
        assert self.table is not None
        return self.table.engaged.copy()

    def offboard_loss_applies(self) -> np.ndarray:
        """(n,) the vehicles whose autopilot fails safe on a gap in the setpoints (PX4's
        offboard loss; before a HEARTBEAT says otherwise, every vehicle)."""
        assert self.table is not None
        return self.table.dialect == DIALECTS.index(Dialect.PX4)

    def guided_timeout_applies(self) -> np.ndarray:
        """(n,) the vehicles that stop in GUIDED on a gap in the setpoints (ArduCopter's
        GUID_TIMEOUT), as their last HEARTBEATs say."""
        assert self.table is not None
        return self.table.dialect == DIALECTS.index(Dialect.ARDUCOPTER)

    def heartbeat_times(self) -> np.ndarray:
        """(n,) when each vehicle's last autopilot HEARTBEAT arrived (service clock, s;
        −inf before one), as :meth:`offboard_mask`'s modes were read from it."""
        assert self.table is not None
        return self.table.last_heartbeat.copy()

    def _split(self, idx: np.ndarray) -> dict[Dialect, np.ndarray]:
        """:func:`gcs.service.dialect.split` from the links' table (no per-vehicle call)."""
        assert self.table is not None
        by = self.table.dialect[idx]
        if not by.any():  # (every vehicle PX4, the first dialect: the same dict)
            return {DIALECTS[0]: idx.copy()} if idx.size else {}
        return {d: idx[by == j] for j, d in enumerate(DIALECTS) if (by == j).any()}

    def _send_rows(self, batch, rows: np.ndarray) -> None:
        """Frame j of ``batch`` to vehicle ``rows[j]``. Vehicles behind one address of a
        shared port (one router, one simulated fleet) get their frames packed into
        datagrams of up to :data:`PACK_BYTES` (MAVLink frames back to back, which every
        MAVLink parser reads and a router splits by target system): 250 vehicles cost
        about a dozen ``sendto`` calls instead of 250. The rest, or all with a tlog
        (it logs frame by frame), get one datagram per frame."""
        links = self.links
        if self.tlog is not None:
            solo = np.arange(rows.size)
        else:
            key, dests = self._address_groups()
            k = key[rows]
            solo = np.flatnonzero(k < 0)
            if solo.size < rows.size:
                self._send_packed(batch, k, dests)
        if solo.size:
            w = batch.data.shape[1]
            blob = batch.data.tobytes()
            for j, i, n in zip(
                solo.tolist(), rows[solo].tolist(), batch.length[solo].tolist(), strict=True
            ):
                links[i].send_frame(blob[j * w : j * w + n])

    def _address_groups(self) -> tuple[np.ndarray, list]:
        """(group of each link (n,), -1 where it has no shared address; the (endpoint,
        address) of each group), recomputed only after an address changed."""
        assert self.table is not None
        version = self.table.peer_changes
        if self._groups is None or self._groups[0] != version:
            ids: dict[tuple, int] = {}
            key = np.full(len(self.links), -1, dtype=np.int64)
            for i, lk in enumerate(self.links):
                if lk.shared and lk.peer is not None:
                    key[i] = ids.setdefault((id(lk.endpoint), lk.peer), len(ids))
            dests = [None] * len(ids)
            for i, lk in enumerate(self.links):
                if key[i] >= 0:
                    dests[key[i]] = (lk.endpoint, lk.peer)
            self._groups = (version, key, dests)
        return self._groups[1], self._groups[2]

    def _send_packed(self, batch, key: np.ndarray, dests: list) -> None:
        """The frames j with an address group (``key[j] >= 0``), packed per group into
        datagrams of about :data:`PACK_BYTES` at most, each group's in frame order, the
        groups in key order (:func:`pack_plan`: one pass for every group)."""
        packed, starts, ends, group = pack_plan(batch.data, batch.length, key, self._sp_encoder.jit)
        a, m = 0, len(group)
        while a < m:  # one run of datagrams per address group
            g = group[a]
            b = a + 1
            while b < m and group[b] == g:
                b += 1
            ep, addr = dests[g]
            ep.send_spans(packed, starts[a:b], ends[a:b], addr)
            a = b

    def signing_problem(self, i: int) -> str | None:
        """Why vehicle i's frames are refused by signing (e.g. a wrong key), or None."""
        policy = self.links[i].decoder.signing
        sysid = self.sysids[i]
        return None if policy is None else policy.explain(sysid, f"vehicle {sysid}")

    def port_counters(self) -> list[dict]:
        """Each shared port's figures (URL, vehicles, foreign frames, drops)."""
        return [p.counters() for p in self.ports]

    def rejected_totals(self) -> dict[str, int]:
        """Refused telemetry of all links by kind (per link: ``links[k]["rejected"]``)."""
        if not self.links or self.table is None:
            return {}
        # the sums of the table's columns, keyed in the order a walk over the links met
        # them: by the first link with that kind refused, then in kind order (issue 12)
        c = self.table.gate.counts[:, 1:]  # row k: links[k] (every link has its row)
        has = c > 0
        tot = c.sum(axis=0)
        kinds = np.flatnonzero(has.any(axis=0))
        first = has.argmax(axis=0)[kinds]
        kinds = kinds[np.lexsort((kinds, first))]
        return {REJECT_KINDS[k]: int(tot[k]) for k in kinds.tolist()}

    # -- setpoints out -----------------------------------------------------------------
    def send_setpoints(
        self,
        stamp_s: float,
        refs: np.ndarray,
        idx: np.ndarray,
        home_up: np.ndarray,
        vertical: dict | None = None,
        climb_rate: bool = False,
        climb_up: np.ndarray | None = None,
    ) -> None:
        """Send vehicles ``idx`` their references (rows of ``refs``, (n, 3) ENU: vx, vy m/s,
        altitude m) as SET_POSITION_TARGET_LOCAL_NED velocity + altitude setpoints in their
        own LOCAL_NED frame (home heights ``home_up``), stamped ``stamp_s`` (the step the
        setpoint is for, s): one vectorised encode for all of them. ``vertical``: the
        vertical field of the rows ``idx`` instead (``{"vz": ...}`` with ``climb_rate``: a
        VELOCITY setpoint, gcs.core.climbrate). ArduPilot vehicles get their own dialect's
        form of the same references (:meth:`_send_ardupilot`; ``climb_up``: the rows'
        climb rates, m/s up, for ArduCopter)."""
        if not idx.size:
            return
        groups = self._split(idx)
        px4 = groups.pop(Dialect.PX4, None)
        if groups:
            self._send_ardupilot(stamp_s, refs, idx, home_up, climb_up, groups)
            if px4 is None:
                return
            keep = np.isin(idx, px4)
            if vertical is not None:
                vertical = {k: np.asarray(v)[keep] for k, v in vertical.items()}
            idx = px4
        enc = self.encoder
        seq = (enc.seq + np.arange(idx.size)) & 0xFF
        enc.seq = enc.seq + idx.size
        batch = self._sp_encoder.encode(
            px4_setpoint_fields(stamp_s, self._sysids, refs, idx, home_up, vertical, climb_rate),
            system=GCS_SYSID,
            component=GCS_COMPID,
            seq=seq,
            n=idx.size,
            channels=idx,
        )
        self._send_rows(batch, idx)

    def _send_ardupilot(self, stamp_s, refs, idx, home_up, climb_up, groups) -> None:
        """ArduCopter velocity setpoints and ArduPlane GUIDED_CHANGE_* commands for the
        ArduPilot ``groups`` (dialect -> vehicle indices, a subset of ``idx``)."""
        stamp_ms = round(stamp_s * 1000) & 0xFFFFFFFF
        enc = self.encoder
        copters = groups.get(Dialect.ARDUCOPTER)
        if copters is not None:
            if climb_up is None:
                raise ValueError("ArduCopter setpoints need the climb rates (climb_up)")
            # the copters' rows of ``climb_up``: where they are in ``idx`` (a subset of
            # the distinct indices ``idx``, in its order)
            up = np.asarray(climb_up)[np.flatnonzero(np.isin(idx, copters))]
            seq = (enc.seq + np.arange(copters.size)) & 0xFF
            enc.seq = enc.seq + copters.size
            batch = self._sp_encoder.encode(
                {
                    "time_boot_ms": stamp_ms,
                    "target_system": self._sysids[copters],
                    "target_component": 1,
                    **dialects.copter_fields(refs[copters], up),
                },
                system=GCS_SYSID,
                component=GCS_COMPID,
                seq=seq,
                n=copters.size,
                channels=copters,
            )
            self._send_rows(batch, copters)
        planes = groups.get(Dialect.ARDUPLANE)
        if planes is not None:
            fields = plane_reference_fields(
                refs[planes],
                home_up[planes],
                stamp_ms,
                self.lateral_accel[planes],
                self.speed_band,
            )
            frames: list[list[bytes]] = [[] for _ in range(planes.size)]
            for cmd in dialects.PLANE_ORDER:
                seq = (enc.seq + np.arange(planes.size)) & 0xFF
                enc.seq = enc.seq + planes.size
                batch = self._cmd_encoder.encode(
                    {
                        "target_system": self._sysids[planes],
                        "target_component": 1,
                        "command": int(cmd),
                        **fields[cmd],
                    },
                    system=GCS_SYSID,
                    component=GCS_COMPID,
                    seq=seq,
                    n=planes.size,
                    channels=planes,
                )
                for j in range(planes.size):
                    frames[j].append(batch.frame(j))
            for j, i in enumerate(planes.tolist()):
                self.links[i].send_frames(frames[j])  # the three in one datagram

    # -- exchanges (tasks) -------------------------------------------------------------
    async def heartbeats(self) -> None:
        """The GCS heartbeat on every link, once a second (and the vehicles' grouped
        STATUSTEXT lines, :meth:`gcs.service.vehicle_texts.VehicleTexts.flush`)."""
        hb = Heartbeat(
            type=MavType.GCS,
            autopilot=MavAutopilot.INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=MavState.ACTIVE,
            mavlink_version=3,
        )
        while True:
            self.texts.flush(self.clock.now())  # the vehicles' grouped texts (once a second)
            for link in self._solo_links():
                link.send(hb)
            for port, groups in self._port_groups()[0]:  # once per vehicle address
                frame = self.encoder.encode(hb)
                for addr, _behind in groups:
                    port.send_to(frame, addr, self.tlog, self.unix_time)
            await self.clock.sleep(1.0)

    def _solo_links(self) -> list[VehicleLink]:
        """The links on an endpoint of their own (not shared), in fleet order (a link is
        made shared once, when its port is opened)."""
        if self._solo is None or self._solo[0] is not self.links:
            self._solo = (self.links, [lk for lk in self.links if not lk.shared])
        return self._solo[1]

    def _port_groups(self) -> tuple[list[tuple[SharedPort, list]], list, np.ndarray]:
        """The shared ports' vehicles by address, as :meth:`SharedPort.addresses` has them
        (vehicles not heard yet: none), recomputed only after an address changed (the
        table's ``peer_changes``): per port its (address, links) groups; every group
        flat, in that order, as (port, address, links); and each link's group (by row;
        -1: none)."""
        assert self.table is not None
        version = self.table.peer_changes
        if self._peer_groups is None or self._peer_groups[0] != version:
            per_port, flat = [], []
            key = np.full(len(self.links), -1, dtype=np.int64)
            for port in self.ports:
                groups = list(port.addresses().items())
                per_port.append((port, groups))
                for addr, behind in groups:
                    key[[lk.row for lk in behind]] = len(flat)
                    flat.append((port, addr, behind))
            self._peer_groups = (version, per_port, flat, key)
        return self._peer_groups[1], self._peer_groups[2], self._peer_groups[3]

    async def timesync(self) -> None:
        """TIMESYNC every 2 s per link; every 0.2 s on a link not (or no longer) in sync."""
        while True:
            self.timesync_round(self.clock.now())
            await self.clock.sleep(0.2)

    def timesync_round(self, now: float) -> None:
        """One wake-up of :meth:`timesync` at ``now``: a request to every link due (a
        link of its own) or to every address with a vehicle due behind it (a shared
        port: one request, every vehicle behind it answers), in fleet order. Due: 2 s
        after the last request, 0.2 s while not (or no longer) in sync; found for the
        whole fleet in one pass over the table."""
        assert self.table is not None
        due = self._ts_due
        if due is None:
            due = self._ts_due = np.full(len(self.links), -math.inf)
        # as the link-by-link rule: now >= due or (resync wanted and now >= due - 1.8)
        wanted = (now >= due) | (self.table.resync_wanted & (now >= due - 1.8))
        if not wanted.any():
            return

        def schedule(link: VehicleLink) -> None:
            fast = not link.timesync.ready or link.resync_wanted
            due[link.row] = now + (0.2 if fast else 2.0)

        for link in self._solo_links():
            if wanted[link.row]:
                link.send_timesync()
                schedule(link)
        if not self.ports:
            return
        _, flat, key = self._port_groups()
        rows_of = self._group_rows()
        tab = self.table
        # the groups with a vehicle due, in their order (a group's links share one port);
        # each group's links awaited and scheduled in arrays (schedule's rule)
        for g in np.unique(key[wanted & (key >= 0)]).tolist():
            port, addr, behind = flat[g]
            ts1 = int(now * 1e9)
            rows = rows_of[g]
            if rows is None:  # a link twice behind one address: one by one
                for lk in behind:
                    lk.expect_timesync(ts1, now)
                    schedule(lk)
            else:
                tab.expect_timesync_many(rows, ts1, now)
                ready = tab.timesync.count[rows] > 0
                odd = ~tab.ts_banked[rows]
                for i in np.flatnonzero(odd).tolist():  # an estimator not the table's
                    ready[i] = self.links[int(rows[i])].timesync.ready
                fast = ~ready | tab.resync_wanted[rows]
                due[rows] = now + np.where(fast, 0.2, 2.0)
            frame = self.encoder.encode(Timesync(tc1=0, ts1=ts1))
            port.send_to(frame, addr, self.tlog, self.unix_time)

    def _group_rows(self) -> list[np.ndarray | None]:
        """Per group of :meth:`_port_groups` (its flat order), its links' rows (None if a
        link is in it twice), recomputed with the groups."""
        version = self.table.peer_changes if self.table is not None else -1
        cached = self._group_rows_cache
        if cached is None or cached[0] != version:
            out: list[np.ndarray | None] = []
            for _, _, behind in self._port_groups()[1]:
                rows = np.array([lk.row for lk in behind], dtype=np.int64)
                out.append(rows if np.unique(rows).size == rows.size else None)
            cached = self._group_rows_cache = (version, out)
        return cached[1]

    async def acquire(self, link: VehicleLink, hz: float, link_timeout: float) -> None:
        """Ask a vehicle for its position stream at ``hz`` and for its home; then keep
        them coming (:meth:`keep_streaming`)."""
        rate_ok = False
        while not rate_ok or link.status.home_enu is None:
            if link.status.last_heartbeat > -math.inf:
                try:
                    if not rate_ok:
                        rate_ok = await link.set_message_interval(LocalPositionNed.msg_id, hz)
                        if not rate_ok:
                            log.warning(
                                "vehicle %d refused a %g Hz position stream",
                                link.expected_sysid,
                                hz,
                            )
                            rate_ok = True  # fly with what it streams
                    if link.status.home_enu is None:
                        await link.request_message(HomePosition.msg_id)
                except LinkTimeoutError as err:
                    log.warning("%s", err)
            await self.clock.sleep(0.5)
        await self.keep_streaming(link, hz, link_timeout)

    async def keep_streaming(self, link: VehicleLink, hz: float, link_timeout: float) -> None:
        """Re-request a position stream that stopped while heartbeats continue (e.g. a
        third party sent the vehicle SET_MESSAGE_INTERVAL(-1)), with backoff, and the home
        after a reboot."""
        while True:
            if self._attention is not None:  # woken by watch_streams when there is work
                ev = self._attention[link.row]
                await ev.wait()
                ev.clear()
            else:
                await self.clock.sleep(0.25)  # a few wake-ups per second: the loop is shared
            st = link.status
            now = self.clock.now()
            try:
                if link.watchdog.due(now, st.last_heartbeat, link.last_position_rx, link_timeout):
                    log.warning(
                        "vehicle %d: position stream silent %.1f s, heartbeats flowing: "
                        "re-requesting it (%d)",
                        link.expected_sysid,
                        now - link.last_position_rx,
                        link.watchdog.requests,
                    )
                    await link.set_message_interval(
                        LocalPositionNed.msg_id, hz, timeout=0.3, retries=1
                    )
                if link.home_wanted:
                    await link.request_message(HomePosition.msg_id, timeout=0.3, retries=1)
                    await self.clock.sleep(0.5)
            except LinkTimeoutError as err:
                log.warning("%s", err)
            if self._watch_busy is not None:
                self._watch_busy[link.row] = not link.watchdog.idle

    async def watch_streams(self, period: float = 0.25) -> None:
        """Forever, every ``period`` s: wake the :meth:`keep_streaming` of each link with
        something to check (no sample for its watchdog's timeout, a home wanted, or a
        re-request outstanding), found in one pass over the links' table. Without it each
        link's task wakes every ``period`` itself: 4000 task wake-ups a second for 1000
        vehicles, bunched in phase (the tasks start together), a burst of loop time
        before some ticks."""
        assert self.table is not None
        tab = self.table
        n = len(self.links)
        timeout = np.array([lk.watchdog.timeout for lk in self.links])
        self._watch_busy = np.zeros(n, dtype=bool)
        self._attention = [asyncio.Event() for _ in range(n)]
        try:
            while True:
                await self.clock.sleep(period)
                now = self.clock.now()
                wake = (now - tab.last_position_rx > timeout) | tab.home_wanted | self._watch_busy
                for i in np.flatnonzero(wake).tolist():
                    self._attention[i].set()
        finally:
            attention, self._attention, self._watch_busy = self._attention, None, None
            for ev in attention:  # the links' tasks go back to their own wake-ups
                ev.set()

    async def engage(self, i: int) -> bool:
        """Ask vehicle i for OFFBOARD; True if it accepted (a refusal or a timeout is
        logged, not raised)."""
        link = self.links[i]
        try:
            return await dialects.engage(link)
        except LinkTimeoutError as err:
            log.warning("%s", err)
            return False

    async def hold_all(self, timeout: float = 1.5) -> None:
        """Command HOLD (loiter for fixed-wing) on every vehicle that was ever heard,
        bounded by ``timeout`` wall seconds (the per-attempt ACK waits are on the service
        clock; the bound holds even if that clock stops, e.g. a stepped clock whose fleet
        is gone)."""
        heard = [lk for lk in self.links if lk.status.last_heartbeat > -math.inf]
        if not heard:
            return

        async def one(link: VehicleLink) -> None:
            await dialects.hold(link, timeout=0.3, retries=2)

        try:
            async with asyncio.timeout(timeout):
                await asyncio.gather(*(one(lk) for lk in heard))
        except TimeoutError:
            log.warning("HOLD not confirmed by every vehicle within %.1f s", timeout)
