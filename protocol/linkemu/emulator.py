"""The link emulator: a UDP proxy per vehicle link that applies :mod:`protocol.faults`.

Link k (1..N) owns two sockets. Vehicle k sends to the *vehicle-side* socket
(``vehicle_host:vehicle_port + k − 1``); its datagrams go through the downlink fault model
and leave through the *GCS-side* socket (an ephemeral port) to ``gcs_host:gcs_port + k − 1``,
so the ground station sees one stable source per link and replies to it. Those replies
are the uplink: they go through the uplink fault model and out of the vehicle-side socket
to the vehicle's address, learned from its datagrams.

Time: the emulator runs on one injected clock (a :class:`protocol.clock.ScaledClock` at ``speed`` by
default) and measures everything in sim seconds since its epoch, so at ``speed = 4`` an
80 ms delay takes 20 ms of wall time and outage windows line up with the fleet's sim time.

Concurrency: one TaskGroup with two tasks. ``linkemu.receive`` drains every socket (one
shared bounded inbox) and hands each datagram to its direction's :class:`Channel`;
``linkemu.deliver`` sleeps until the earliest delivery time over all channels (a heap of
per-channel deadlines) and sends what is due. There is no task per packet.
"""

from __future__ import annotations

import asyncio
import heapq
import ipaddress
import logging
import math
import signal
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any

from protocol.clock import Clock, ScaledClock, WallClock
from protocol.faults import DOWNLINK, UPLINK, Channel
from protocol.linkemu.config import DIRECTIONS, EmulatorConfig, LinkFaults, config_from_mapping
from protocol.linkemu.stats import DirectionStats, EmulatorStats
from protocol.udp import Address, Datagram, Inbox, UdpEndpoint

__all__ = ["LinkEmulator", "run"]

log = logging.getLogger("protocol.linkemu")

_EPS = 1e-6
"""Sim seconds of slack when deciding what is due (timers may fire a hair early)."""
_IDLE = 1.0
"""Bound on one wait for datagrams, wall seconds; an idle emulator just waits again."""
_SOCKET_BUFFER = 1 << 20


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _loop_rate(clock: Clock) -> float | None:
    """Sim seconds per loop second if ``clock`` is tied to the loop's monotonic time.

    For those clocks a delivery is one ``call_later`` timer; any other clock (a stepped
    :class:`protocol.clock.SimClock`) is waited on through its own ``sleep_until``.
    """
    if type(clock) is WallClock:
        return 1.0
    if isinstance(clock, ScaledClock) and type(clock.wall) is WallClock:
        return clock.speed
    return None


def _bind_host_for(target_host: str) -> str:
    """Bind the GCS-side sockets to loopback when the GCS is local, else to every interface."""
    if target_host == "localhost":
        return "127.0.0.1"
    try:
        return "127.0.0.1" if ipaddress.ip_address(target_host).is_loopback else "0.0.0.0"
    except ValueError:
        return "0.0.0.0"


def _span(host: str, ports: list[int]) -> str:
    if len(ports) > 1 and ports == list(range(ports[0], ports[0] + len(ports))):
        return f"{host}:{ports[0]}..{ports[-1]}"
    return ", ".join(f"{host}:{p}" for p in ports)


class _Link:
    """The sockets and learned peer of one link."""

    __slots__ = (
        "faults",
        "gcs_ep",
        "gcs_source",
        "number",
        "vehicle_addr",
        "vehicle_ep",
        "vehicle_side",
    )

    def __init__(self, number: int, faults: LinkFaults) -> None:
        self.number = number
        self.faults = faults
        self.vehicle_ep: UdpEndpoint | None = None
        self.gcs_ep: UdpEndpoint | None = None
        self.vehicle_addr: Address | None = None
        """The vehicle's address, learned from its datagrams (where uplink goes)."""
        self.vehicle_side: Address | None = None
        """Where the vehicle sends (the vehicle-side socket's bound address)."""
        self.gcs_source: Address | None = None
        """Where the GCS sees this link come from (the GCS-side socket's bound address)."""


class LinkEmulator:
    """A fleet's worth of emulated links; use as ``async with LinkEmulator(cfg) as emu:``.

    Args:
        config: an :class:`EmulatorConfig` or a mapping to validate as one.
        clock: the clock to run on; by default a :class:`ScaledClock` at ``config.speed``
            (``config.speed`` is not used when a clock is given).
        epoch: the clock reading that is sim time 0 for delay models and outage windows;
            by default the reading when the emulator starts.
        report_interval: log a one-line summary every this many sim seconds (None: never).

    Entering binds every socket (OSError if a port is taken) and starts the tasks;
    leaving cancels them and closes the sockets. :meth:`stats` works before, during and
    after.
    """

    def __init__(
        self,
        config: EmulatorConfig | Mapping[str, Any],
        *,
        clock: Clock | None = None,
        epoch: float | None = None,
        report_interval: float | None = None,
    ) -> None:
        self.config = config if isinstance(config, EmulatorConfig) else config_from_mapping(config)
        cfg = self.config
        self.clock: Clock = clock if clock is not None else ScaledClock(cfg.speed)
        explicit = "speed" in cfg.model_fields_set
        if clock is not None and explicit and cfg.speed != getattr(clock, "speed", cfg.speed):
            log.warning(
                "linkemu: configured speed %g ignored: running on the injected %s (speed %g)",
                cfg.speed,
                type(clock).__name__,
                clock.speed,  # type: ignore[attr-defined]
            )
        self._epoch_arg = epoch
        self.epoch = 0.0 if epoch is None else float(epoch)
        self.report_interval = report_interval
        self._links = [_Link(k, cfg.link_faults(k)) for k in range(1, cfg.links + 1)]
        # Channel index = 2(k − 1) + direction, also the inbox source of the socket the
        # direction's datagrams arrive on (vehicle side → downlink, GCS side → uplink).
        self._channels: list[Channel] = []
        for link in self._links:
            for direction, faults in (
                (DOWNLINK, link.faults.downlink),
                (UPLINK, link.faults.uplink),
            ):
                self._channels.append(
                    Channel(
                        faults,
                        seed=cfg.seed,
                        link=link.number,
                        direction=direction,
                        queue_limit=cfg.queue_limit,
                    )
                )
        self._unroutable = [0] * len(self._channels)
        self._inbox = Inbox(cfg.queue_limit)
        self._timers: list[tuple[float, int]] = []
        self._registered = [math.inf] * len(self._channels)
        self._armed = math.inf
        self._wake: asyncio.Future[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._used = False
        self._stopped_at: float | None = None
        self._moves = [0] * len(self._links)

    # -- lifecycle --------------------------------------------------------------------
    async def __aenter__(self) -> LinkEmulator:
        if self._used:
            raise RuntimeError("a LinkEmulator runs once; make a new one")
        self._used = True
        await self._open_sockets()
        try:
            self.epoch = self.clock.now() if self._epoch_arg is None else float(self._epoch_arg)
            for line in self.describe():
                log.info("%s", line)
            tg = asyncio.TaskGroup()
            await tg.__aenter__()
        except BaseException:
            self._close_sockets()
            raise
        self._tg = tg
        self._tasks = [
            tg.create_task(self._receive_loop(), name="linkemu.receive"),
            tg.create_task(self._deliver_loop(), name="linkemu.deliver"),
        ]
        if self.report_interval:
            self._tasks.append(tg.create_task(self._report_loop(), name="linkemu.report"))
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        tg, self._tg = self._tg, None
        for task in self._tasks:
            task.cancel()
        try:
            if tg is not None:
                # Only a cancellation is passed on: the group needs it to tell its own
                # cancel (a failed task) from the caller's; any other exception of the
                # body propagates unchanged once the tasks are gone.
                cancelled = exc_type is not None and issubclass(exc_type, asyncio.CancelledError)
                await tg.__aexit__(*((exc_type, exc, tb) if cancelled else (None, None, None)))
        finally:
            self._stopped_at = self.now()
            self._close_sockets()
            log.debug("linkemu stopped after %.3f s of sim time", self._stopped_at)

    async def _open_sockets(self) -> None:
        cfg = self.config
        gcs_bind = _bind_host_for(cfg.gcs_host)
        try:
            for link in self._links:
                i = link.number - 1
                port = cfg.vehicle_port + i if cfg.vehicle_port else 0
                link.vehicle_ep = await self._open(
                    (cfg.vehicle_host, port), None, 2 * i + DOWNLINK, link.number
                )
                link.vehicle_side = link.vehicle_ep.local_address
                link.gcs_ep = await self._open(
                    (gcs_bind, 0), (cfg.gcs_host, cfg.gcs_port + i), 2 * i + UPLINK, link.number
                )
                link.gcs_source = link.gcs_ep.local_address
        except BaseException:
            self._close_sockets()
            raise

    async def _open(
        self, bind: Address, target: Address | None, source: int, number: int
    ) -> UdpEndpoint:
        try:
            return await UdpEndpoint.open(
                bind=bind,
                target=target,
                inbox=self._inbox,
                source=source,
                clock=self.clock,
                buffer_bytes=_SOCKET_BUFFER,
            )
        except OSError as exc:
            what = (
                f"bind {bind[0]}:{bind[1]}" if target is None else f"reach {target[0]}:{target[1]}"
            )
            raise OSError(
                exc.errno, f"link {number}: cannot {what}: {exc.strerror or exc}"
            ) from exc

    def _close_sockets(self) -> None:
        for link in self._links:
            for ep in (link.vehicle_ep, link.gcs_ep):
                if ep is not None:
                    ep.close()

    # -- introspection ----------------------------------------------------------------
    def now(self) -> float:
        """Sim seconds since the epoch (the time the fault models see)."""
        return self.clock.now() - self.epoch

    def vehicle_address(self, link: int) -> Address:
        """Where vehicle ``link`` (1..N) must send (the bound vehicle-side address)."""
        addr = self._links[link - 1].vehicle_side
        if addr is None:
            raise RuntimeError("the emulator has not started")
        return addr

    def gcs_source_address(self, link: int) -> Address:
        """The address the ground station sees link ``link``'s datagrams come from."""
        addr = self._links[link - 1].gcs_source
        if addr is None:
            raise RuntimeError("the emulator has not started")
        return addr

    def gcs_address(self, link: int) -> Address:
        """Where link ``link`` forwards to (resolved once the emulator runs)."""
        ep = self._links[link - 1].gcs_ep
        if ep is not None and ep.target is not None:
            return ep.target
        return (self.config.gcs_host, self.config.gcs_port + link - 1)

    def describe(self) -> list[str]:
        """The start-up log: addressing, then one line per link direction with faults."""
        cfg = self.config
        speed = getattr(self.clock, "speed", None)
        clock = f"speed {speed:g}" if isinstance(speed, float) else type(self.clock).__name__
        lines = [
            f"{cfg.links} link(s), {clock}, seed {cfg.seed}, "
            f"queue limit {cfg.queue_limit}, epoch {self.epoch:g}"
        ]
        if all(link.vehicle_side is not None for link in self._links):
            vports = [self.vehicle_address(k.number)[1] for k in self._links]
        else:
            vports = [cfg.vehicle_port + i for i in range(cfg.links)]
        gports = [cfg.gcs_port + i for i in range(cfg.links)]
        lines.append(
            f"vehicles send to {_span(cfg.vehicle_host, vports)}; "
            f"forwarded to {_span(cfg.gcs_host, gports)}"
        )
        faulty = False
        for link in self._links:
            for name in DIRECTIONS:
                text = getattr(link.faults, name).describe()
                if text:
                    faulty = True
                    lines.append(f"link {link.number} {name}: {text}")
        if not faulty:
            lines.append("no faults configured (transparent proxy)")
        return lines

    def stats(self) -> EmulatorStats:
        """A snapshot of every direction's counters."""
        out: list[DirectionStats] = []
        for ci, ch in enumerate(self._channels):
            link = self._links[ci >> 1]
            downlink = (ci & 1) == DOWNLINK
            rx_ep = link.vehicle_ep if downlink else link.gcs_ep
            tx_ep = link.gcs_ep if downlink else link.vehicle_ep
            s = ch.stats
            out.append(
                DirectionStats(
                    link=link.number,
                    direction=DIRECTIONS[ci & 1],
                    received=s.received,
                    forwarded=s.forwarded,
                    dropped_loss=s.dropped_loss,
                    dropped_outage=s.dropped_outage,
                    dropped_queue=s.dropped_queue,
                    duplicated=s.duplicated,
                    reordered=s.reordered,
                    in_flight=len(ch),
                    sent=tx_ep.stats.tx_datagrams if tx_ep is not None else 0,
                    unroutable=self._unroutable[ci],
                    rx_dropped=rx_ep.stats.rx_dropped if rx_ep is not None else 0,
                    rx_kernel=rx_ep.stats.rx_overflow if rx_ep is not None else 0,
                    tx_errors=tx_ep.stats.tx_errors if tx_ep is not None else 0,
                    delay=s.delay.summary(),
                )
            )
        t = self._stopped_at if self._stopped_at is not None else self.now()
        return EmulatorStats(tuple(out), t)

    # -- the two tasks ----------------------------------------------------------------
    async def _receive_loop(self) -> None:
        inbox = self._inbox
        while True:
            try:
                async with asyncio.timeout(_IDLE):
                    batch = await inbox.get(max_items=512, per_source=64)
            except TimeoutError:
                continue
            now = self.now()
            for dg in batch:
                self._arrive(dg, now)

    def _arrive(self, dg: Datagram, now: float) -> None:
        ci = dg.source
        if (ci & 1) == DOWNLINK:
            link = self._links[ci >> 1]
            if dg.addr != link.vehicle_addr:
                if link.vehicle_addr is None:
                    log.info("link %d: vehicle heard from %s:%d", link.number, *dg.addr)
                else:
                    # Uplink follows the latest sender. Two senders on one port would flap:
                    # log the 1st, 2nd, 4th, 8th... move only.
                    moves = self._moves[ci >> 1] = self._moves[ci >> 1] + 1
                    if moves & (moves - 1) == 0:
                        log.warning(
                            "link %d: vehicle moved to %s:%d (%d moves)",
                            link.number,
                            *dg.addr,
                            moves,
                        )
                link.vehicle_addr = dg.addr
        ch = self._channels[ci]
        if ch.send(now, dg.data):
            nd = ch.next_due()
            assert nd is not None
            if nd < self._registered[ci]:
                self._registered[ci] = nd
                heapq.heappush(self._timers, (nd, ci))
                if nd < self._armed and self._wake is not None:
                    _resolve(self._wake)

    def _service(self, now: float) -> None:
        """Send everything due by ``now`` (sim s), channel by channel in deadline order."""
        timers, registered, limit = self._timers, self._registered, now + _EPS
        while timers and timers[0][0] <= limit:
            due, ci = heapq.heappop(timers)
            if due != registered[ci]:
                continue  # superseded by an earlier deadline of the same channel
            ch = self._channels[ci]
            payloads = ch.pop_due(limit)
            if payloads:
                self._emit(ci, payloads)
            nd = ch.next_due()
            if nd is None:
                registered[ci] = math.inf
            else:
                registered[ci] = nd
                heapq.heappush(timers, (nd, ci))

    def _emit(self, ci: int, payloads: list[bytes]) -> None:
        link = self._links[ci >> 1]
        if (ci & 1) == DOWNLINK:
            ep, addr = link.gcs_ep, link.gcs_ep.target if link.gcs_ep else None
        else:
            ep, addr = link.vehicle_ep, link.vehicle_addr
        if ep is None or addr is None:
            self._unroutable[ci] += len(payloads)
            return
        for data in payloads:
            ep.send_to(data, addr)

    async def _deliver_loop(self) -> None:
        loop = asyncio.get_running_loop()
        rate = _loop_rate(self.clock)
        while True:
            self._service(self.now())
            wake = self._wake = loop.create_future()
            if not self._timers:
                self._armed = math.inf
                await wake  # an arrival resolves it; not a network wait
                continue
            due = self._timers[0][0]
            self._armed = due
            if rate is not None:
                handle = loop.call_later(max(0.0, (due - self.now()) / rate), _resolve, wake)
                try:
                    await wake
                finally:
                    handle.cancel()
            else:
                await self._sleep_or_wake(due, wake)

    async def _sleep_or_wake(self, due: float, wake: asyncio.Future[None]) -> None:
        """Wait on the clock for sim time ``due``, or until an arrival resolves ``wake``."""
        sleeper = asyncio.get_running_loop().create_task(
            self.clock.sleep_until(due + self.epoch), name="linkemu.sleep"
        )
        sleeper.add_done_callback(lambda _: _resolve(wake))
        try:
            await wake
        finally:
            sleeper.cancel()
            if sleeper.done() and not sleeper.cancelled() and sleeper.exception() is not None:
                raise sleeper.exception()  # type: ignore[misc]

    async def _report_loop(self) -> None:
        assert self.report_interval
        while True:
            await self.clock.sleep(self.report_interval)
            s = self.stats()
            recv = sum(d.received for d in s.directions)
            sent = sum(d.sent for d in s.directions)
            dropped = sum(d.dropped + d.rx_dropped + d.rx_kernel for d in s.directions)
            flight = sum(d.in_flight for d in s.directions)
            log.info(
                "linkemu t=%.1f s: received %d, sent %d, dropped %d, in flight %d",
                s.sim_time,
                recv,
                sent,
                dropped,
                flight,
            )


async def run(
    config: EmulatorConfig | Mapping[str, Any],
    *,
    clock: Clock | None = None,
    epoch: float | None = None,
    duration: float | None = None,
    stop: asyncio.Event | None = None,
    on_ready: Callable[[LinkEmulator], None] | None = None,
    report_interval: float | None = None,
) -> EmulatorStats:
    """Run an emulator until SIGINT/SIGTERM, ``stop`` is set, or ``duration`` sim seconds.

    Signal handlers are installed when the loop allows it (the main thread). ``on_ready``
    is called once every socket is bound. Returns the final statistics.
    """
    loop = asyncio.get_running_loop()
    stop = stop if stop is not None else asyncio.Event()
    installed: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass  # not the main thread, or no signals on this platform
    emu = LinkEmulator(config, clock=clock, epoch=epoch, report_interval=report_interval)
    try:
        async with emu:
            log.info("linkemu ready")
            if on_ready is not None:
                on_ready(emu)
            await _until(stop, emu, duration)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
    return emu.stats()


async def _until(stop: asyncio.Event, emu: LinkEmulator, duration: float | None) -> None:
    if duration is None:
        await stop.wait()
        return
    loop = asyncio.get_running_loop()
    waits = {
        loop.create_task(stop.wait(), name="linkemu.stop"),
        loop.create_task(emu.clock.sleep_until(emu.epoch + duration), name="linkemu.duration"),
    }
    try:
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in waits:
            task.cancel()
