"""The link emulator's TCP proxy mode: per-packet delays on MQTT connections, in sim time.

MQTT runs over TCP, so the UDP emulator cannot sit between MQTT clients and their broker.
:class:`TcpLinkProxy` can: link k (1..links) is a listening socket; every connection a
client opens to it is joined to a new connection to the broker (``target``), and each
direction of it is cut into whole MQTT control packets (:mod:`protocol.linkemu.
mqttframes`) that are held until their delivery time, then written unchanged.

What decides a packet's delay: ``route(link, direction, packet)`` gives it a *key*
(None: a control packet, forwarded at once); every (link, direction, key) has its own
:class:`protocol.faults.DirectionFaults` from ``faults_for(link, direction, key)``, with
its own seeded draws. A key is e.g. the publisher of a state message, so the broker → client
direction of link i holds the states of vehicle j for the edge delay τ_ij while the
states of another neighbour pass with theirs — the per-edge delays of a mission on one
subscriber connection, as a broker network whose paths have different latencies.

TCP's semantics, not UDP's (this is what the mode changes):

* order: a packet never overtakes an earlier one of the same key (TCP, and MQTT's
  per-topic order); packets of different keys interleave, as messages from different
  publishers do in a broker. A connection's FIN follows every packet in flight.
* loss is a retransmission, not a drop: a lost packet (the model's ``loss``/``burst``
  draw) is delivered ``retransmit`` s (default 0.2, Linux's minimum RTO) later, and the
  packets of its key wait behind it (head-of-line blocking);
* an outage ``[a, b)`` holds every packet of the key that arrives in it until ``b`` (TCP
  keeps retransmitting); an outage longer than the MQTT keepalive ends the session at
  the MQTT level, as it would on a real network;
* ``duplicate`` and ``reorder`` are refused (:class:`fcbase.errors.ConfigError`): TCP
  delivers neither;
* the in-flight queue is bounded (``queue_limit`` packets per direction): beyond it a
  QoS 0 PUBLISH is dropped (counted; a broker drops QoS 0 messages under overload too)
  and anything else closes the connection, as does a stream that is not MQTT.

Time: one injected clock, sim seconds since ``epoch`` (as :class:`protocol.linkemu.
LinkEmulator`): at speed X a delay of 80 ms takes 80/X ms of wall time.

Concurrency: one TaskGroup for the proxy; each connection is one task with its own group
of four named tasks (two readers, two writers). There is no task per packet.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import logging
import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace
from types import TracebackType

from fcbase.errors import ConfigError
from protocol.clock import Clock, WallClock
from protocol.faults import ConstantDelay, DelayStats, DirectionFaults, FaultModel
from protocol.linkemu.mqttframes import MAX_PACKET, PUBLISH, FrameError, MqttFramer, Packet

__all__ = ["FROM_BROKER", "TO_BROKER", "DirectionCounts", "TcpLinkProxy"]

log = logging.getLogger("protocol.linkemu.tcp")

TO_BROKER = 0
"""Direction index of client → broker bytes (part of the seed)."""
FROM_BROKER = 1
"""Direction index of broker → client bytes."""
DIRECTION_NAMES = ("to_broker", "from_broker")

Route = Callable[[int, int, Packet], Hashable | None]
FaultsFor = Callable[[int, int, Hashable], DirectionFaults]

_EPS = 1e-6
_READ = 65536
_CONNECT_TIMEOUT = 5.0
_DRAIN_TIMEOUT = 10.0
"""Wall seconds a peer may leave our writes unread before its connection is closed."""
_LINGER = 2.0
"""Wall seconds the other direction gets to finish once one direction has closed."""
_EOF = b""


class _ClosedError(Exception):
    """A connection's peer went away (ends that connection's task group)."""


@dataclass(slots=True)
class DirectionCounts:
    """Counters of one (link, direction, key); ``delay`` are the held times, sim s."""

    packets: int = 0
    bytes: int = 0
    retransmitted: int = 0
    outage_held: int = 0
    dropped_queue: int = 0
    delay: DelayStats = field(default_factory=DelayStats)


class KeyModel:
    """The faults of one (link, direction, key) under TCP's semantics (module docstring)."""

    def __init__(self, faults: DirectionFaults, seed: int, link: int, direction: int) -> None:
        if faults.duplicate or faults.reorder:
            raise ConfigError("a TCP link delivers neither duplicates nor reordered packets")
        self.faults = faults
        timing = replace(faults, loss=0.0, burst=None, outages=(), fifo=False)
        self.delay = FaultModel(timing, seed=seed, link=link, direction=direction)
        self.loss: FaultModel | None = None
        if faults.loss or faults.burst is not None:
            lossy = DirectionFaults(delay=ConstantDelay(0.0), loss=faults.loss, burst=faults.burst)
            self.loss = FaultModel(lossy, seed=seed, link=link, direction=direction)
        self.outage = (
            FaultModel(DirectionFaults(outages=faults.outages)) if faults.outages else None
        )
        self.last = -math.inf
        self.counts = DirectionCounts()

    def due(self, t: float, size: int, retransmit: float) -> float:
        """Delivery time (sim s) of a packet of ``size`` bytes arriving at ``t``."""
        c = self.counts
        c.packets += 1
        c.bytes += size
        start = t
        if self.outage is not None and self.outage.in_outage(t):
            c.outage_held += 1
            start = next(b for a, b in self.faults.outages if a <= t < b)
        due = self.delay.process(start, _EOF)[0][0]
        if self.loss is not None and not self.loss.process(t, _EOF):
            c.retransmitted += 1
            due += retransmit
        due = max(due, self.last)
        self.last = due
        c.delay.add(due - t)
        return due


class _Pipe:
    """One direction of one connection: packets held in a heap by delivery time."""

    def __init__(self) -> None:
        self.heap: list[tuple[float, int, bytes]] = []
        self.seq = 0
        self.last_due = -math.inf
        self.wake = asyncio.Event()

    def put(self, due: float, data: bytes) -> None:
        heapq.heappush(self.heap, (due, self.seq, data))
        self.seq += 1
        self.last_due = max(self.last_due, due)
        self.wake.set()


class TcpLinkProxy:
    """``links`` MQTT connections' worth of emulated links; ``async with`` it.

    Args:
        links: how many listening sockets (link k = 1..links).
        target: the broker's (host, port).
        route: packet → key (None: forwarded at once); see the module docstring.
        faults_for: (link, direction, key) → the faults of that key's packets.
        listen_host, listen_port: link k listens on ``listen_port + k − 1`` (0: a free
            port each, read them from :meth:`address`).
        clock, epoch: the sim clock (default the wall clock) and the reading that is sim
            time 0 for delay models and outages (default: the reading at start).
        seed: the emulator's seed (every key's draws are seeded from it, link, direction
            and the key's order of appearance).
        retransmit: sim seconds a lost packet takes more (TCP's retransmission).
        queue_limit: most packets in flight per direction of a connection.
    """

    def __init__(
        self,
        links: int,
        target: tuple[str, int],
        route: Route,
        faults_for: FaultsFor,
        *,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        clock: Clock | None = None,
        epoch: float | None = None,
        seed: int = 0,
        retransmit: float = 0.2,
        queue_limit: int = 4096,
        max_packet: int = MAX_PACKET,
    ) -> None:
        if links < 1 or not 0 <= listen_port <= 65535 - links + 1:
            raise ConfigError(f"links {links} on port {listen_port}: out of range")
        if not (math.isfinite(retransmit) and retransmit >= 0) or queue_limit < 1:
            raise ConfigError("retransmit must be finite >= 0 and queue_limit >= 1")
        self.links = int(links)
        self.target = target
        self.route = route
        self.faults_for = faults_for
        self.listen_host = listen_host
        self.listen_port = int(listen_port)
        self.clock: Clock = clock if clock is not None else WallClock()
        self._epoch_arg = epoch
        self.epoch = 0.0
        self.seed = int(seed)
        self.retransmit = float(retransmit)
        self.queue_limit = int(queue_limit)
        self.max_packet = int(max_packet)
        self._models: dict[tuple[int, int, Hashable], KeyModel] = {}
        self._servers: list[asyncio.Server] = []
        self._tg: asyncio.TaskGroup | None = None
        self._sessions: set[asyncio.Task] = set()
        self.connections = [0] * self.links
        self.open_connections = [0] * self.links
        self.refused = [0] * self.links
        """Connections that could not reach the broker, per link."""
        self.frame_errors = [0] * self.links
        self.overflows = [0] * self.links
        """Connections closed because a non-droppable packet met a full queue."""

    def now(self) -> float:
        """Sim seconds since the epoch."""
        return self.clock.now() - self.epoch

    def address(self, link: int) -> tuple[str, int]:
        """Where clients of link ``link`` connect (after entering)."""
        host, port = self._servers[link - 1].sockets[0].getsockname()[:2]
        return host, port

    # -- lifecycle --------------------------------------------------------------------
    async def __aenter__(self) -> TcpLinkProxy:
        self.epoch = self.clock.now() if self._epoch_arg is None else float(self._epoch_arg)
        tg = asyncio.TaskGroup()
        await tg.__aenter__()
        self._tg = tg
        try:
            for k in range(1, self.links + 1):
                port = self.listen_port + k - 1 if self.listen_port else 0
                server = await asyncio.start_server(
                    lambda r, w, k=k: self._accept(k, r, w), self.listen_host, port
                )
                self._servers.append(server)
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        first, last = self.address(1), self.address(self.links)
        log.info(
            "linkemu tcp: %d link(s) on %s:%d..%d -> broker %s:%d (retransmit %g s)",
            self.links,
            first[0],
            first[1],
            last[1],
            *self.target,
            self.retransmit,
        )
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for server in self._servers:
            server.close()
        tg, self._tg = self._tg, None
        if tg is not None:
            for task in list(self._sessions):
                task.cancel()
            cancelled = exc_type is not None and issubclass(exc_type, asyncio.CancelledError)
            await tg.__aexit__(*((exc_type, exc, tb) if cancelled else (None, None, None)))
        for server in self._servers:
            with contextlib.suppress(Exception):
                await server.wait_closed()

    def _accept(self, link: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        if self._tg is None:
            writer.close()
            return
        task = self._tg.create_task(self._session(link, reader, writer), name=f"linkemu.tcp.{link}")
        self._sessions.add(task)
        task.add_done_callback(self._sessions.discard)

    # -- one connection ---------------------------------------------------------------
    async def _session(
        self, link: int, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter
    ) -> None:
        i = link - 1
        try:
            async with asyncio.timeout(_CONNECT_TIMEOUT):
                b_reader, b_writer = await asyncio.open_connection(*self.target)
        except (OSError, TimeoutError) as exc:
            self.refused[i] += 1
            log.warning("linkemu tcp link %d: broker %s:%d: %s", link, *self.target, exc)
            c_writer.close()
            return
        self.connections[i] += 1
        self.open_connections[i] += 1
        up, down = _Pipe(), _Pipe()
        tasks: list[asyncio.Task] = []
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._read(link, TO_BROKER, c_reader, up), name="read.up"),
                    tg.create_task(self._read(link, FROM_BROKER, b_reader, down), name="read.dn"),
                    tg.create_task(self._write(up, b_writer), name="write.up"),
                    tg.create_task(self._write(down, c_writer), name="write.dn"),
                ]
                writers = tasks[2:]
                done, _ = await asyncio.wait(writers, return_when=asyncio.FIRST_COMPLETED)
                rest = [t for t in writers if t not in done]
                if rest:
                    await asyncio.wait(rest, timeout=_LINGER)
                for t in tasks:
                    t.cancel()
        except* (_ClosedError, OSError, TimeoutError):
            pass
        except* FrameError as group:
            self.frame_errors[i] += 1
            log.warning("linkemu tcp link %d: not MQTT (%s), closed", link, group.exceptions[0])
        finally:
            self.open_connections[i] -= 1
            for w in (b_writer, c_writer):
                w.close()

    async def _read(
        self, link: int, direction: int, reader: asyncio.StreamReader, pipe: _Pipe
    ) -> None:
        framer = MqttFramer(self.max_packet)
        while True:
            try:
                data = await reader.read(_READ)
            except OSError:
                data = b""
            if not data:
                pipe.put(max(self.now(), pipe.last_due), _EOF)  # FIN after what is in flight
                return
            now = self.now()
            for packet in framer.feed(data):
                self._arrive(link, direction, packet, now, pipe)

    def _arrive(self, link: int, direction: int, packet: Packet, now: float, pipe: _Pipe) -> None:
        key = self.route(link, direction, packet)
        if len(pipe.heap) >= self.queue_limit:
            if packet.kind == PUBLISH and packet.qos == 0:
                self.model(link, direction, key).counts.dropped_queue += 1
                return
            self.overflows[link - 1] += 1
            raise _ClosedError("queue full")
        if key is None:
            pipe.put(now, packet.data)
            return
        pipe.put(
            self.model(link, direction, key).due(now, len(packet.data), self.retransmit),
            packet.data,
        )

    def model(self, link: int, direction: int, key: Hashable) -> KeyModel:
        """The faults of (link, direction, key), built on first use (ConfigError if the
        faults are not TCP's)."""
        m = self._models.get((link, direction, key))
        if m is None:
            faults = self.faults_for(link, direction, key) if key is not None else DirectionFaults()
            # the seed's link part also numbers the keys, so two keys draw independently
            number = link * 4096 + sum(1 for k in self._models if k[:2] == (link, direction))
            m = self._models[(link, direction, key)] = KeyModel(
                faults, self.seed, number, direction
            )
            if not faults.transparent:
                log.info(
                    "linkemu tcp link %d %s %s: %s",
                    link,
                    DIRECTION_NAMES[direction],
                    key,
                    faults.describe(),
                )
        return m

    async def _write(self, pipe: _Pipe, writer: asyncio.StreamWriter) -> None:
        heap = pipe.heap
        while True:
            now = self.now()
            wrote = False
            while heap and heap[0][0] <= now + _EPS:
                data = heapq.heappop(heap)[2]
                if not data:  # the FIN marker (an MQTT packet has >= 2 bytes)
                    with contextlib.suppress(OSError):
                        async with asyncio.timeout(_DRAIN_TIMEOUT):
                            await writer.drain()
                    return
                writer.write(data)
                wrote = True
            if wrote:
                async with asyncio.timeout(_DRAIN_TIMEOUT):
                    await writer.drain()
                continue
            pipe.wake.clear()
            if not heap:
                await pipe.wake.wait()  # an arrival sets it; not a network wait
                continue
            await self._sleep_or_wake(heap[0][0], pipe.wake)

    async def _sleep_or_wake(self, due: float, wake: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        sleeper = loop.create_task(self.clock.sleep_until(due + self.epoch), name="linkemu.sleep")
        waker = loop.create_task(wake.wait(), name="linkemu.wake")
        try:
            await asyncio.wait((sleeper, waker), return_when=asyncio.FIRST_COMPLETED)
        finally:
            sleeper.cancel()
            waker.cancel()

    # -- statistics -------------------------------------------------------------------
    def counts(self) -> dict[tuple[int, int, Hashable], DirectionCounts]:
        """Counters by (link, direction, key)."""
        return {k: m.counts for k, m in self._models.items()}

    def stats(self) -> dict:
        """Counters as JSON-able data: per link its connections, and per direction and
        key the packets held, retransmitted, outage-held, dropped, and the held times."""
        rows = []
        for (link, direction, key), c in sorted(
            self._models.items(), key=lambda kv: (kv[0][0], kv[0][1], str(kv[0][2]))
        ):
            s = c.counts.delay.summary()
            rows.append(
                {
                    "link": link,
                    "direction": DIRECTION_NAMES[direction],
                    "key": None if key is None else str(key),
                    "packets": c.counts.packets,
                    "bytes": c.counts.bytes,
                    "retransmitted": c.counts.retransmitted,
                    "outage_held": c.counts.outage_held,
                    "dropped_queue": c.counts.dropped_queue,
                    "delay_mean_s": None if s.count == 0 else s.mean,
                    "delay_max_s": None if s.count == 0 else s.max,
                }
            )
        return {
            "sim_time": self.now(),
            "connections": list(self.connections),
            "open": list(self.open_connections),
            "refused": list(self.refused),
            "frame_errors": list(self.frame_errors),
            "overflows": list(self.overflows),
            "keys": rows,
        }
