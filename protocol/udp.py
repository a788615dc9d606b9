"""Asyncio UDP endpoints for MAVLink links: bind or target, remember peers, bounded queues.

No protocol logic here: datagrams in, datagrams out, counters.

* :class:`UdpEndpoint` owns one socket. It sends from the socket it receives on (MAVSDK
  replies to the source address it heard from), to its fixed ``target`` if it has one
  and to every peer heard within ``peer_timeout`` seconds (like MAVSDK's ``udpin``).
* Received datagrams go into an :class:`Inbox`: bounded per source, so a flood on one
  endpoint cannot crowd out another; what does not fit is dropped and counted. Many
  endpoints can share one inbox so that a single task serves a whole fleet.
* Optionally a token bucket (``rx_rate`` datagrams/s, ``rx_burst``) drops and counts a
  flood before it costs any decoding.
* The socket is drained up to ``read_budget`` datagrams per wake-up (asyncio's own
  datagram transport reads one, so a flood overflows the kernel buffer instead), and on
  Linux the kernel's own overflow count (``SO_RXQ_OVFL``) is read too, so datagrams the
  kernel dropped are counted as well (``rx_overflow``).
* With ``learn_peers=False`` a sender becomes a peer only when the owner says so
  (:meth:`UdpEndpoint.add_peer`, e.g. after a valid MAVLink frame), and ``max_peers``
  bounds the peer table (a new peer is refused, and counted, while it is full of live
  ones).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import repeat
from typing import NamedTuple

from protocol.clock import Clock, WallClock

__all__ = ["Address", "Datagram", "EndpointStats", "Inbox", "UdpEndpoint", "parse_host_port"]

Address = tuple[str, int]

_SO_RXQ_OVFL: int | None = getattr(
    socket, "SO_RXQ_OVFL", 40 if hasattr(socket, "AF_NETLINK") else None
)
_CMSG_SPACE = socket.CMSG_SPACE(4) if hasattr(socket, "CMSG_SPACE") else 0


def parse_host_port(text: str, *, default_host: str = "127.0.0.1") -> Address:
    """``"HOST:PORT"`` or ``"PORT"`` → ``(host, port)``; raises ValueError if malformed."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"not a HOST:PORT: {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"port out of range in {text!r}")
    return (host or default_host, p)


class Datagram(NamedTuple):
    """One received datagram: which inbox source it came in on, its bytes and sender.

    A named tuple rather than a frozen dataclass: one is made per datagram (50,000 a
    second for 1000 vehicles at 50 Hz), and a tuple is built in C (:data:`_make_datagram`)
    where a frozen dataclass's ``__init__`` costs about 1 µs; immutable all the same, and
    ``zip(*batch)`` splits a batch into its fields without a Python loop."""

    source: int
    data: bytes
    addr: Address


_make_datagram = partial(tuple.__new__, Datagram)
"""``_make_datagram((source, data, addr))``: a :class:`Datagram` without a Python frame."""


@dataclass(slots=True)
class EndpointStats:
    """Counters of one endpoint (mutable; read them, do not write them)."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_dropped: int = 0
    """Datagrams dropped because the inbox queue was full or the rate limit hit (a flood)."""
    rx_overflow: int = 0
    """Datagrams the kernel dropped because the socket buffer was full (Linux only)."""
    rx_errors: int = 0
    tx_datagrams: int = 0
    tx_bytes: int = 0
    tx_errors: int = 0
    """Sends that failed (no route, buffer full, ...): the datagram is lost, as UDP allows."""
    peers_refused: int = 0
    """Would-be peers refused because the peer table was full (``max_peers``)."""

    @property
    def rx_lost(self) -> int:
        """Everything received but not delivered: ``rx_dropped + rx_overflow``."""
        return self.rx_dropped + self.rx_overflow


class Inbox:
    """Bounded per-source FIFO queues drained round-robin by one consumer.

    Args:
        limit: most datagrams held per source; more are dropped (``put`` returns False).
    """

    def __init__(self, limit: int = 256) -> None:
        if limit < 1:
            raise ValueError("limit must be >= 1")
        self.limit = limit
        self._queues: dict[int, list[Datagram]] = {}
        self._ready: deque[int] = deque()
        self._event = asyncio.Event()
        self.dropped = 0
        self._limits: dict[int, int] = {}
        self._looked: dict[int, int] = {}
        """Per source, how many datagrams at the head of its queue :meth:`pull` has
        looked at and left (it looks at each datagram once)."""

    def set_limit(self, source: int, limit: int) -> None:
        """Hold up to ``limit`` datagrams of ``source`` instead of :attr:`limit` (a port
        that carries a whole fleet needs a queue in proportion)."""
        if limit < 1:
            raise ValueError("limit must be >= 1")
        self._limits[source] = limit

    def put(self, item: Datagram) -> bool:
        """Queue ``item``; False (and counted in ``dropped``) if its source's queue is full."""
        q = self._queues.get(item.source)
        if q is None:
            q = self._queues[item.source] = []
        if len(q) >= self._limits.get(item.source, self.limit):
            self.dropped += 1
            return False
        if not q:
            self._ready.append(item.source)
        q.append(item)
        self._event.set()
        return True

    def put_many(self, source: int, datas: Sequence[bytes], addrs: Sequence[Address]) -> int:
        """Queue datagrams ``datas[k]`` from ``addrs[k]`` of ``source``, in order, as
        :meth:`put` one by one would: those past the source's limit are dropped (counted
        in ``dropped``). Returns how many were queued."""
        q = self._queues.get(source)
        if q is None:
            q = self._queues[source] = []
        room = max(0, self._limits.get(source, self.limit) - len(q))
        k = min(room, len(datas))
        self.dropped += len(datas) - k
        if not k:
            return 0
        if not q:
            self._ready.append(source)
        q.extend(map(_make_datagram, zip(repeat(source, k), datas[:k], addrs[:k], strict=False)))
        self._event.set()
        return k

    def pending(self) -> int:
        """Datagrams waiting."""
        return sum(len(q) for q in self._queues.values())

    def get_nowait(self, max_items: int = 256, per_source: int = 16) -> list[Datagram]:
        """Up to ``max_items`` waiting datagrams, at most ``per_source`` per source per round."""
        out: list[Datagram] = []
        ready = self._ready
        while ready and len(out) < max_items:
            src = ready.popleft()
            q = self._queues[src]
            m = min(per_source, len(q), max_items - len(out))
            out += q[:m]
            del q[:m]
            if q:
                ready.append(src)
            looked = self._looked
            if looked and src in looked:
                looked[src] = max(0, looked[src] - m)
        if not ready:
            self._event.clear()
        return out

    def pull(self, choose: Callable[[list[Datagram]], Sequence[bool]]) -> list[Datagram]:
        """Take out of the queues, from wherever they wait, the datagrams ``choose``
        picks, and return them; the others keep their places and order.

        ``choose`` is called once, with every waiting datagram no earlier ``pull`` has
        looked at (each source's in arrival order, the sources in the order they first
        queued), and returns a flag for each; the picked come back in that order. A
        datagram looked at and left is not shown again (so ``choose`` must decide by the
        datagram alone), which keeps repeated pulls over a long backlog at the cost of
        what arrived since the last one."""
        looked = self._looked
        fresh: list[Datagram] = []
        spans: list[tuple[int, int, int]] = []  # (source, first new, its offset in fresh)
        for src, q in self._queues.items():
            a = looked.get(src, 0)
            if a < len(q):
                spans.append((src, a, len(fresh)))
                fresh += q[a:]
        if not fresh:
            return []
        flags = list(choose(fresh))
        if len(flags) != len(fresh):
            raise ValueError("choose must give one flag per datagram")
        out: list[Datagram] = []
        for j, (src, a, at) in enumerate(spans):
            q = self._queues[src]
            end = spans[j + 1][2] if j + 1 < len(spans) else len(fresh)
            mine = flags[at:end]
            if any(mine):
                out += [d for d, f in zip(q[a:], mine, strict=True) if f]
                q[a:] = [d for d, f in zip(q[a:], mine, strict=True) if not f]
                if not q:
                    self._ready.remove(src)
            looked[src] = len(q)
        if not self._ready:
            self._event.clear()
        return out

    async def get(self, max_items: int = 256, per_source: int = 16) -> list[Datagram]:
        """Wait for datagrams and return a non-empty batch (bound it with ``asyncio.timeout``)."""
        while not self._ready:
            await self._event.wait()
        return self.get_nowait(max_items, per_source)

    async def pump(
        self, handle, wake: float = 1.0, max_items: int = 256, per_source: int = 16
    ) -> None:
        """Forever: hand every batch to ``handle`` (the consumer loop of the service and
        of an agent); the wait is re-armed every ``wake`` s of wall time. ``max_items``,
        ``per_source``: the batch bounds of :meth:`get`."""
        while True:
            try:
                async with asyncio.timeout(wake):
                    batch = await self.get(max_items, per_source)
            except TimeoutError:
                continue
            handle(batch)


class UdpEndpoint:
    """One UDP socket: receive into an :class:`Inbox`, send to the target and live peers.

    Use :meth:`open`. ``source`` tags this endpoint's datagrams in a shared inbox.
    ``clock`` times peer expiry (``peer_timeout``) and the receive rate limit, in its own
    seconds: pass a wall clock unless those should follow sim time.
    """

    def __init__(
        self,
        sock: socket.socket,
        *,
        target: Address | None,
        inbox: Inbox,
        source: int,
        clock: Clock,
        peer_timeout: float,
        rx_rate: float | None = None,
        rx_burst: float = 100.0,
        read_budget: int = 256,
        learn_peers: bool = True,
        max_peers: int | None = None,
    ) -> None:
        self._sock = sock
        self.learn_peers = learn_peers
        self.max_peers = max_peers
        self._loop = asyncio.get_running_loop()
        self.read_budget = read_budget
        self.target = target
        self.inbox = inbox
        self.source = source
        self.clock = clock
        self.peer_timeout = peer_timeout
        self.stats = EndpointStats()
        self._peers: dict[Address, float] = {}
        self._dests: tuple[Address, ...] = (target,) if target else ()
        self._dests_valid_until = -float("inf")
        self.rx_rate = rx_rate
        self.rx_burst = float(rx_burst)
        self._tokens = float(rx_burst)
        self._tokens_at = clock.now()
        self._ovfl = False
        if _SO_RXQ_OVFL is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
                self._ovfl = True
            except OSError:
                pass
        self._closed = False
        self._loop.add_reader(sock.fileno(), self._readable)

    @classmethod
    async def open(
        cls,
        *,
        bind: Address = ("0.0.0.0", 0),
        target: Address | None = None,
        inbox: Inbox | None = None,
        source: int = 0,
        clock: Clock | None = None,
        peer_timeout: float = 10.0,
        queue_limit: int = 256,
        buffer_bytes: int | None = None,
        rx_rate: float | None = None,
        rx_burst: float = 100.0,
        learn_peers: bool = True,
        max_peers: int | None = None,
        read_budget: int = 256,
    ) -> UdpEndpoint:
        """Bind a socket (``bind``), optionally with a fixed ``target`` to send to.

        ``target`` host names are resolved once here. ``buffer_bytes`` sets SO_RCVBUF
        and SO_SNDBUF when given. ``rx_rate`` (datagrams/s, None = unlimited) and
        ``rx_burst`` bound what is accepted; the rest is dropped and counted.
        ``learn_peers`` and ``max_peers``: see the module docstring. ``read_budget``:
        datagrams read per wake-up.
        """
        loop = asyncio.get_running_loop()
        if target is not None:
            infos = await loop.getaddrinfo(target[0], target[1], family=socket.AF_INET)
            target = (infos[0][4][0], infos[0][4][1])
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if buffer_bytes:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, buffer_bytes)
            sock.bind(bind)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        ep = cls(
            sock,
            target=target,
            inbox=inbox if inbox is not None else Inbox(queue_limit),
            source=source,
            clock=clock if clock is not None else WallClock(),
            peer_timeout=peer_timeout,
            rx_rate=rx_rate,
            rx_burst=rx_burst,
            learn_peers=learn_peers,
            max_peers=max_peers,
            read_budget=read_budget,
        )
        return ep

    # -- receiving ------------------------------------------------------------------
    def _readable(self) -> None:
        # one wake-up reads up to read_budget datagrams and hands them over together
        # (:meth:`_received_many`): the per-datagram Python is the read and two appends
        sock = self._sock
        st = self.stats
        datas: list[bytes] = []
        addrs: list[Address] = []
        keep_data, keep_addr = datas.append, addrs.append
        if self._ovfl:
            recvmsg, space = sock.recvmsg, _CMSG_SPACE
            for _ in range(self.read_budget):
                try:
                    data, anc, _flags, addr = recvmsg(65536, space)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    st.rx_errors += 1  # e.g. an ICMP error reported on the socket
                    continue
                if anc:
                    for level, kind, cdata in anc:
                        if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(cdata) >= 4:
                            st.rx_overflow = struct.unpack("I", cdata[:4])[0]
                keep_data(data)
                keep_addr(addr)
        else:
            recvfrom = sock.recvfrom
            for _ in range(self.read_budget):
                try:
                    data, addr = recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    st.rx_errors += 1
                    continue
                keep_data(data)
                keep_addr(addr)
        if datas:
            if sock.family != socket.AF_INET:  # (host, port) only, as on IPv4
                addrs = [(a[0], a[1]) for a in addrs]
            self._received_many(datas, addrs)

    def _received(self, data: bytes, addr: Address) -> None:
        self._received_many([data], [addr])

    def _received_many(self, datas: list[bytes], addrs: list[Address]) -> None:
        """Datagrams of one wake-up, in arrival order: counted, their senders learnt as
        peers (first seen first), rate-limited, queued. One reading of the clock for
        them all (they were read within microseconds of each other)."""
        st = self.stats
        k = len(datas)
        st.rx_datagrams += k
        st.rx_bytes += sum(map(len, datas))
        now = self.clock.now()
        if self.learn_peers:
            for a in dict.fromkeys(addrs):
                self._add_peer(a, now)
        if self.rx_rate is not None:
            self._tokens = min(self.rx_burst, self._tokens + (now - self._tokens_at) * self.rx_rate)
            self._tokens_at = now
            take = min(k, max(0, int(self._tokens)))
            self._tokens -= take
            if take < k:
                st.rx_dropped += k - take
                datas, addrs = datas[:take], addrs[:take]
        if datas:
            st.rx_dropped += len(datas) - self.inbox.put_many(self.source, datas, addrs)

    async def recv(self) -> Datagram:
        """The next datagram of this endpoint's inbox (bound the wait with ``asyncio.timeout``)."""
        return (await self.inbox.get(max_items=1))[0]

    # -- sending --------------------------------------------------------------------
    @property
    def local_address(self) -> Address:
        host, port = self._sock.getsockname()[:2]
        return (host, port)

    def add_peer(self, addr: Address) -> bool:
        """Make ``addr`` a peer (or refresh it); False if the peer table is full."""
        return self._add_peer(addr, self.clock.now())

    def _add_peer(self, addr: Address, now: float) -> bool:
        peers = self._peers
        if addr not in peers:
            cap = self.max_peers
            if cap is not None and len(peers) >= cap:
                cutoff = now - self.peer_timeout
                for a in [a for a, t in peers.items() if t < cutoff]:
                    del peers[a]
                if len(peers) >= cap:
                    self.stats.peers_refused += 1
                    return False
            self._dests_valid_until = -float("inf")
        peers[addr] = now
        return True

    def peers(self) -> list[Address]:
        """Addresses heard from within ``peer_timeout`` seconds."""
        cutoff = self.clock.now() - self.peer_timeout
        return [a for a, t in self._peers.items() if t >= cutoff]

    def destinations(self) -> tuple[Address, ...]:
        """Where :meth:`send` goes: the target (if any) and the live peers, deduplicated."""
        now = self.clock.now()
        if now < self._dests_valid_until:
            return self._dests
        cutoff = now - self.peer_timeout
        for a in [a for a, t in self._peers.items() if t < cutoff]:
            del self._peers[a]
        dests = [self.target] if self.target else []
        dests += [a for a in self._peers if a != self.target]
        self._dests = tuple(dests)
        # Recompute at most every second, or at once when a new peer appears.
        self._dests_valid_until = now + min(1.0, self.peer_timeout)
        return self._dests

    def send(self, data: bytes | memoryview) -> int:
        """Send ``data`` to every destination; returns how many it went to."""
        dests = self.destinations()
        for addr in dests:
            self._sendto(data, addr)
        return len(dests)

    def send_to(self, data: bytes | memoryview, addr: Address) -> None:
        """Send ``data`` to ``addr`` only."""
        self._sendto(data, addr)

    def send_spans(self, data: bytes, starts, ends, addr: Address) -> None:
        """Send ``data[starts[k]:ends[k]]`` to ``addr`` for each k, in order (what
        :meth:`send_to` does for each, with the counters added up once)."""
        sendto = self._sock.sendto
        sent = sent_bytes = errors = 0
        for x, y in zip(starts, ends, strict=True):
            try:
                sendto(data[x:y], addr)
            except OSError:  # includes a full send buffer: UDP may lose a datagram
                errors += 1
                continue
            sent += 1
            sent_bytes += y - x
        st = self.stats
        st.tx_datagrams += sent
        st.tx_bytes += sent_bytes
        st.tx_errors += errors

    def send_many(self, datagrams: Iterable[bytes | memoryview]) -> None:
        """Send each datagram to every destination (what :meth:`send` does for each, with
        the destinations looked up once and the counters added up once)."""
        dests = self.destinations()
        sendto = self._sock.sendto
        st = self.stats
        sent = sent_bytes = errors = 0
        for d in datagrams:
            for addr in dests:
                try:
                    sendto(d, addr)
                except OSError:  # includes a full send buffer: UDP may lose a datagram
                    errors += 1
                    continue
                sent += 1
                sent_bytes += len(d)
        st.tx_datagrams += sent
        st.tx_bytes += sent_bytes
        st.tx_errors += errors

    def _sendto(self, data: bytes | memoryview, addr: Address) -> None:
        st = self.stats
        try:
            self._sock.sendto(data, addr)
        except OSError:  # includes a full send buffer: UDP may lose a datagram
            st.tx_errors += 1
            return
        st.tx_datagrams += 1
        st.tx_bytes += len(data)

    def close(self) -> None:
        """Stop reading and close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(ValueError, RuntimeError):  # the loop is already closed
            self._loop.remove_reader(self._sock.fileno())
        self._sock.close()
