"""The fleet's MAVLink links: set-up, signing, the periodic exchanges, setpoints out.

:class:`FleetLinks` opens one UDP endpoint and one :class:`gcs.service.link.VehicleLink`
per vehicle (``udpin://`` binds and answers whoever sends, ``udpout://`` sends to a
vehicle that listens), holds the signing key and state shared by all links, hands every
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
from gcs.service.plausibility import GateBounds
from protocol.clock import Clock
from protocol.codec import BatchEncoder, Decoder, Encoder
from protocol.dialect import Dialect, plane_reference_fields
from protocol.enums import MavAutopilot, MavFrame, MavState, MavType
from protocol.geo import LocalFrame
from protocol.messages import (
    CommandInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    SetPositionTargetLocalNed,
)
from protocol.setpoint import SetpointKind
from protocol.tlog import TlogWriter
from protocol.udp import Inbox, UdpEndpoint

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


class FleetLinks:
    """The links to ``vehicle_ids`` (fleet order) at ``urls`` ((kind, host, port) each).

    ``unix_time`` stamps the tlog and the signatures; ``signing_key`` (a key file, None:
    unsigned) signs everything sent and refuses unsigned or replayed input.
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
    ) -> None:
        self.vehicle_ids = tuple(vehicle_ids)
        n = len(self.vehicle_ids)
        if len(urls) != n:
            raise ConfigError(f"{len(urls)} vehicle links given for {n} vehicles")
        self.urls = urls
        self.clock = clock
        self.unix_time = unix_time
        self.frame = LocalFrame(*origin)
        self.links: list[VehicleLink] = []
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
        self._sysids = np.array(self.vehicle_ids)

    # -- set-up ------------------------------------------------------------------------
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
    ) -> None:
        """Open every endpoint into ``inbox`` and make its link (samples gated with the
        mission's ``limits``; callbacks as :class:`VehicleLink`'s). ``shared_clock``: the
        vehicles' clock is the service's (lockstep), so their TIMESYNC offset is zero.
        What was opened before a failure is closed by :meth:`close`."""
        if tlog_path is not None:
            self.tlog = TlogWriter(tlog_path)
        for k, (kind, host, port) in enumerate(self.urls):
            if kind == "udpin":
                ep = await UdpEndpoint.open(
                    bind=(host, port), inbox=inbox, source=k, clock=self.clock
                )
            else:
                ep = await UdpEndpoint.open(
                    bind=("0.0.0.0", 0),
                    target=(host, port),
                    inbox=inbox,
                    source=k,
                    clock=self.clock,
                )
            self.endpoints.append(ep)
            self.links.append(
                VehicleLink(
                    k,
                    self.vehicle_ids[k],
                    ep,
                    self.encoder,
                    self.frame,
                    self.clock,
                    on_sample,
                    self.tlog,
                    self.unix_time,
                    self._decoder(),
                    bounds=GateBounds.from_limits(limits),
                    on_reset=on_reset,
                    on_stamp=on_stamp,
                )
            )
        if shared_clock:
            for lk in self.links:
                lk.timesync = SharedTimeOffset()
        log.info("links: %s", ", ".join(f"{k}://{h}:{p}" for k, h, p in self.urls))

    def close(self) -> None:
        """Close the sockets, the tlog and the signing state."""
        for ep in self.endpoints:
            ep.close()
        if self.tlog is not None:
            self.tlog.close()
        if self._signing_state is not None:
            self._signing_state.close()

    def dispatch(self, batch) -> None:
        """Hand each received datagram to its vehicle's link."""
        for dg in batch:
            self.links[dg.source].handle(dg)

    # -- what the links know -----------------------------------------------------------
    def home_up(self) -> np.ndarray:
        """Each vehicle's home height in the common frame (n,), NaN where unknown."""
        return np.array(
            [np.nan if lk.status.home_enu is None else lk.status.home_enu[2] for lk in self.links]
        )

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

    def signing_problem(self, i: int) -> str | None:
        """Why vehicle i's frames are refused by signing (e.g. a wrong key), or None."""
        policy = self.links[i].decoder.signing
        sysid = self.vehicle_ids[i]
        return None if policy is None else policy.explain(sysid, f"vehicle {sysid}")

    def rejected_totals(self) -> dict[str, int]:
        """Refused telemetry of all links by kind (per link: ``links[k]["rejected"]``)."""
        out: dict[str, int] = {}
        for lk in self.links:
            for kind, c in lk.rejected.items():
                out[kind] = out.get(kind, 0) + c
        return out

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
        groups = dialects.split(self.links, idx)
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
            {
                "time_boot_ms": round(stamp_s * 1000) & 0xFFFFFFFF,
                "target_system": self._sysids[idx],
                "target_component": 1,
                "coordinate_frame": MavFrame.LOCAL_NED,
                "type_mask": (
                    SetpointKind.VELOCITY if climb_rate else SetpointKind.VELOCITY_ALTITUDE
                ).mask,
                # ENU (x east, y north, z up) -> the vehicle's LOCAL_NED
                "vx": refs[idx, 1],
                "vy": refs[idx, 0],
                **(vertical if vertical is not None else {"z": home_up[idx] - refs[idx, 2]}),
            },
            system=GCS_SYSID,
            component=GCS_COMPID,
            seq=seq,
            n=idx.size,
            channels=idx,
        )
        for j, i in enumerate(idx.tolist()):
            self.links[i].send_frame(batch.frame(j))

    def _send_ardupilot(self, stamp_s, refs, idx, home_up, climb_up, groups) -> None:
        """ArduCopter velocity setpoints and ArduPlane GUIDED_CHANGE_* commands for the
        ArduPilot ``groups`` (dialect -> vehicle indices, a subset of ``idx``)."""
        stamp_ms = round(stamp_s * 1000) & 0xFFFFFFFF
        enc = self.encoder
        copters = groups.get(Dialect.ARDUCOPTER)
        if copters is not None:
            if climb_up is None:
                raise ValueError("ArduCopter setpoints need the climb rates (climb_up)")
            row = {i: j for j, i in enumerate(idx.tolist())}
            up = np.asarray(climb_up)[[row[i] for i in copters.tolist()]]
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
            for j, i in enumerate(copters.tolist()):
                self.links[i].send_frame(batch.frame(j))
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
        """The GCS heartbeat on every link, once a second."""
        hb = Heartbeat(
            type=MavType.GCS,
            autopilot=MavAutopilot.INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=MavState.ACTIVE,
            mavlink_version=3,
        )
        while True:
            for link in self.links:
                link.send(hb)
            await self.clock.sleep(1.0)

    async def timesync(self) -> None:
        """TIMESYNC every 2 s per link; every 0.2 s on a link not (or no longer) in sync."""
        due = [-math.inf] * len(self.links)
        while True:
            now = self.clock.now()
            for k, link in enumerate(self.links):
                if now >= due[k] or (link.resync_wanted and now >= due[k] - 1.8):
                    link.send_timesync()
                    fast = not link.timesync.ready or link.resync_wanted
                    due[k] = now + (0.2 if fast else 2.0)
            await self.clock.sleep(0.2)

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

    async def engage(self, i: int) -> None:
        """Ask vehicle i for OFFBOARD (a refusal or a timeout is logged, not raised)."""
        link = self.links[i]
        try:
            await dialects.engage(link)
        except LinkTimeoutError as err:
            log.warning("%s", err)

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
