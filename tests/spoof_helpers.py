"""Helpers for the hostile-telemetry tests of the formation service.

* :class:`LinkBench`: one :class:`gcs.service.link.VehicleLink` driven without sockets: a
  fake endpoint records what the service sends, a manual clock, and an honest vehicle
  whose frames (heartbeat, home, TIMESYNC answers, positions) the bench encodes with the
  project's codec and hands to ``link.handle`` as datagrams from the vehicle's address.
* :class:`RebootProxy`: a UDP proxy between the SITL fleet and the service that, from a
  given sim time on, makes one vehicle's boot clock restart (its LOCAL_POSITION_NED
  ``time_boot_ms`` and TIMESYNC ``tc1`` shifted back by that time), as a vehicle rebooted
  in flight would look to the service.
"""

from __future__ import annotations

import asyncio
from dataclasses import replace

import numpy as np

from gcs.core.tracks import TrackStore
from gcs.service.link import VehicleLink
from gcs.service.plausibility import GateBounds
from protocol.codec import Decoder, Encoder
from protocol.geo import LocalFrame
from protocol.messages import Heartbeat, HomePosition, LocalPositionNed, Timesync
from protocol.udp import Datagram

ORIGIN = (47.397742, 8.545594, 488.0)
VEHICLE_ADDR = ("127.0.0.1", 40001)
OFFSET = 1000.0  # vehicle boot clock − service clock, s


class ManualClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


class FakeEndpoint:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(bytes(data))


class LinkBench:
    """A link of vehicle ``sysid`` and its honest vehicle flying at constant velocity."""

    def __init__(self, sysid: int = 1, bounds: GateBounds | None = None) -> None:
        self.clock = ManualClock(10.0)
        self.ep = FakeEndpoint()
        self.tracks = TrackStore(1)
        self.samples: list[tuple[float, np.ndarray]] = []
        self.resets = 0
        self.frame = LocalFrame(*ORIGIN)
        self.link = VehicleLink(
            0,
            sysid,
            self.ep,  # type: ignore[arg-type]
            Encoder(255, 190),
            self.frame,
            self.clock,
            self._on_sample,
            bounds=bounds or GateBounds(v_max=30.0, vz_max=5.0),
            on_reset=self._on_reset,
        )
        self.sysid = sysid
        self.enc = Encoder(sysid, 1)
        self.offset = OFFSET
        self.home = (ORIGIN[0] + 0.001, ORIGIN[1], ORIGIN[2])
        self.p0 = np.array([100.0, 50.0, -300.0])  # NED about home at t = 0 (service)
        self.v = np.array([20.0, 5.0, 0.0])  # NED m/s

    def _on_sample(self, i: int, t: float, state: np.ndarray) -> None:
        self.tracks.add(i, t, state)
        self.samples.append((t, state.copy()))

    def _on_reset(self, i: int, keep_until: float) -> None:
        self.resets += 1
        self.tracks.drop_after(i, keep_until)

    # -- what the vehicle sends
    def datagram(self, *msgs, addr=VEHICLE_ADDR, enc: Encoder | None = None) -> Datagram:
        enc = enc or self.enc
        return Datagram(0, b"".join(enc.encode(m) for m in msgs), addr)

    def feed(self, *msgs, **kw) -> None:
        self.link.handle(self.datagram(*msgs, **kw))

    def heartbeat(self) -> Heartbeat:
        return Heartbeat(type=1, autopilot=12, base_mode=128 | 1, custom_mode=0)

    def home_msg(self, lla=None) -> HomePosition:
        lat, lon, alt = lla or self.home
        return HomePosition(
            latitude=round(lat * 1e7), longitude=round(lon * 1e7), altitude=round(alt * 1e3)
        )

    def position(self, t: float | None = None, boot_ms: int | None = None, **over):
        """The honest sample at service time t (default now), or with overrides."""
        t = self.clock.now() if t is None else t
        p = self.p0 + self.v * t
        if boot_ms is None:
            boot_ms = round((t + self.offset) * 1e3) & 0xFFFFFFFF
        msg = LocalPositionNed(
            time_boot_ms=boot_ms,
            x=p[0],
            y=p[1],
            z=p[2],
            vx=self.v[0],
            vy=self.v[1],
            vz=self.v[2],
        )
        return replace(msg, **over) if over else msg

    def timesync_round(self, rtt: float = 0.01) -> None:
        """One TIMESYNC exchange: the link asks, the vehicle answers after ``rtt``."""
        self.link.send_timesync()
        req = Decoder().decode(self.ep.sent[-1])[0]
        self.clock.t += rtt / 2
        tc1 = round((self.clock.now() + self.offset) * 1e9)
        self.clock.t += rtt / 2
        self.feed(Timesync(tc1=tc1, ts1=req.ts1))

    def connect(self) -> None:
        """Heartbeat, home and a TIMESYNC exchange: positions are placeable from now."""
        self.feed(self.heartbeat())
        self.feed(self.home_msg())
        self.timesync_round()
        assert self.link.timesync.ready and self.link.status.home_enu is not None

    def fly(self, seconds: float, dt: float = 0.02) -> int:
        """Honest samples every dt for ``seconds``; returns how many were accepted."""
        before = len(self.samples)
        for _ in range(round(seconds / dt)):
            self.clock.t += dt
            self.feed(self.position())
        return len(self.samples) - before


class RebootProxy:
    """UDP proxy SITL vehicle k <-> service port k, for ``n`` vehicles.

    The SITL fleet targets ``listen_base + k``; the proxy forwards to ``service_base + k``
    from one socket per vehicle and sends the service's answers back to the vehicle's
    address. From sim time ``at`` on, vehicle index ``who``'s boot clock reads
    ``now − at`` (a reboot at ``at``): its LOCAL_POSITION_NED and TIMESYNC answers are
    re-encoded with the shifted times (same sysid, compid and sequence numbers).
    """

    def __init__(self, n: int, listen_base: int, service_base: int, clock, who: int, at: float):
        self.n = n
        self.listen_base = listen_base
        self.service_base = service_base
        self.clock = clock
        self.who = who
        self.at = at
        self.rewritten = 0
        self._veh: list[tuple | None] = [None] * n
        self._down: list[asyncio.DatagramTransport] = []
        self._up: list[asyncio.DatagramTransport] = []

    async def __aenter__(self) -> RebootProxy:
        loop = asyncio.get_running_loop()
        proxy = self

        class FromVehicle(asyncio.DatagramProtocol):
            def __init__(self, k: int) -> None:
                self.k = k

            def datagram_received(self, data, addr):
                proxy._veh[self.k] = addr
                proxy._up[self.k].sendto(proxy._rewrite(self.k, data))

        class FromService(asyncio.DatagramProtocol):
            def __init__(self, k: int) -> None:
                self.k = k

            def datagram_received(self, data, addr):
                dest = proxy._veh[self.k]
                if dest is not None:
                    proxy._down[self.k].sendto(data, dest)

        for k in range(self.n):
            tr, _ = await loop.create_datagram_endpoint(
                lambda k=k: FromVehicle(k), local_addr=("127.0.0.1", self.listen_base + k)
            )
            self._down.append(tr)
            tr2, _ = await loop.create_datagram_endpoint(
                lambda k=k: FromService(k),
                local_addr=("127.0.0.1", 0),
                remote_addr=("127.0.0.1", self.service_base + k),
            )
            self._up.append(tr2)
        return self

    async def __aexit__(self, *exc) -> None:
        for tr in (*self._down, *self._up):
            tr.close()

    def _rewrite(self, k: int, data: bytes) -> bytes:
        now = self.clock.now()
        if k != self.who or now < self.at:
            return data
        out = b""
        i = 0
        while i + 12 <= len(data) and data[i] == 0xFD:  # MAVLink 2 frames, unsigned
            end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            frame = data[i:end]
            msgid = int.from_bytes(frame[7:10], "little")
            if msgid in (LocalPositionNed.msg_id, Timesync.msg_id):
                frame = self._shift(frame)
            out += frame
            i = end
        return out + data[i:]

    def _shift(self, frame: bytes) -> bytes:
        msgs = Decoder().decode(frame)
        if len(msgs) != 1:
            return frame
        m = msgs[0]
        if isinstance(m, LocalPositionNed):
            new = replace(m, time_boot_ms=max(0, m.time_boot_ms - round(self.at * 1e3)))
        elif isinstance(m, Timesync) and m.tc1 != 0:
            new = replace(m, tc1=max(1, m.tc1 - round(self.at * 1e9)))
        else:
            return frame
        self.rewritten += 1
        enc = Encoder(m.src_system, m.src_component)
        enc.seq = m.packet_seq
        return enc.encode(new)
