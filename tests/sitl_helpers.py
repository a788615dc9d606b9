"""Helpers for the SITL tests: free ports, a fleet served in-process, a raw pymavlink client.

The raw client deliberately uses pymavlink's own generated ``MAVLink`` class (pack and
``parse_buffer``) rather than the project's codec, so it is an independent check of what
the vehicles put on the wire.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import sys
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import ports
from pymavlink.dialects.v20 import common as mavlink

from protocol.clock import SimClock
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.server import SitlServer

NAN = math.nan
GCS_SYS, GCS_COMP = 245, 190
ROOT = Path(__file__).resolve().parent.parent


def free_port_block(n: int = 1) -> int:
    """A base port P such that P .. P+n-1 are all free (UDP) right now (tests/ports.py:
    from this worker's own range, below the kernel's ephemeral ports)."""
    return ports.free_port_block(n)


@contextlib.asynccontextmanager
async def serving(
    config: FleetConfig, *, speed: float = 1.0, **server_kw: Any
) -> AsyncIterator[tuple[SitlEngine, SitlServer]]:
    """Run a fleet in this event loop for the duration of the ``async with`` block."""
    engine = SitlEngine(config, SimClock(config.dt, speed=speed))
    server = SitlServer(engine, **server_kw)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(server.run(), name="sitl-server")
        async with asyncio.timeout(5):
            await server.ready.wait()
        try:
            yield engine, server
        finally:
            server.stop()


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, client: RawClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.client._on_datagram(data, addr)


class RawClient:
    """A GCS made of a UDP socket and pymavlink's MAVLink codec (sysid 245, compid 190).

    Bound to ``127.0.0.1:port`` (the vehicle targets that port); it learns the vehicle's
    address from the first datagram. Every decoded message is kept in ``received``.
    """

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, GCS_SYS, GCS_COMP)
        self.received: list[Any] = []
        self.bad = 0
        self.peer: tuple[str, int] | None = None
        self._changed = asyncio.Event()
        self.transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open(cls, port: int, peer: tuple[str, int] | None = None) -> RawClient:
        c = cls()
        c.peer = peer
        loop = asyncio.get_running_loop()
        c.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(c), local_addr=("127.0.0.1", port)
        )
        return c

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        if self.peer is None:
            self.peer = (addr[0], addr[1])
        rx = mavlink.MAVLink(None, GCS_SYS, GCS_COMP)
        rx.robust_parsing = True
        for m in rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
            else:
                self.received.append(m)
        self._changed.set()

    def send(self, msg: Any) -> None:
        """Pack a pymavlink message and send it to the vehicle."""
        self.send_raw(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None and self.peer is not None
        self.transport.sendto(data, self.peer)

    def wait_for(
        self, pred: Callable[[Any], bool], timeout: float = 5.0, *, since: int = 0
    ) -> Awaitable[Any]:
        """The first received message (index ≥ ``since``) for which ``pred`` holds.

        Bounded: raises TimeoutError after ``timeout`` seconds.
        """
        return asyncio.wait_for(self._first(pred, since), timeout)

    async def _first(self, pred: Callable[[Any], bool], i: int) -> Any:
        while True:
            while i < len(self.received):
                m = self.received[i]
                i += 1
                if pred(m):
                    return m
            self._changed.clear()
            await self._changed.wait()

    def mark(self) -> int:
        """Index to pass as ``since`` to only see messages received from now on."""
        return len(self.received)

    async def command(self, sysid: int, command: int, *params: float) -> int:
        """COMMAND_LONG with NaN-padded params; the COMMAND_ACK result (waits at most 2 s)."""
        p = list(params) + [NAN] * (7 - len(params))
        since = self.mark()
        self.send(mavlink.MAVLink_command_long_message(sysid, 1, command, 0, *p))
        ack = await self.wait_for(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, 2.0, since=since
        )
        return int(ack.result)

    def of_type(self, name: str, sysid: int | None = None, since: int = 0) -> list[Any]:
        return [
            m
            for m in self.received[since:]
            if m.get_type() == name and (sysid is None or m.get_srcSystem() == sysid)
        ]


class Sink:
    """``n`` UDP sockets on 127.0.0.1 ports ``base .. base+n-1`` that decode what arrives.

    ``messages[i]`` holds (wall time, message) pairs received on port ``base + i``,
    decoded with the project's codec (checked against pymavlink in its own tests).
    """

    def __init__(self, socks: list[socket.socket]) -> None:
        from protocol.clock import WallClock
        from protocol.codec import Decoder

        self.socks = socks
        self.wall = WallClock()
        self.decoders = [Decoder() for _ in socks]
        self.messages: list[list[tuple[float, Any]]] = [[] for _ in socks]
        self.peers: list[set[tuple[str, int]]] = [set() for _ in socks]
        self._loop = asyncio.get_running_loop()
        for i, s in enumerate(socks):
            self._loop.add_reader(s.fileno(), self._drain, i)

    @classmethod
    async def open(cls, base: int, n: int) -> Sink:
        socks = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind(("127.0.0.1", base + i))
            s.setblocking(False)
            socks.append(s)
        return cls(socks)

    def _drain(self, i: int) -> None:
        s = self.socks[i]
        now = self.wall.now()
        while True:
            try:
                data, addr = s.recvfrom(65536)
            except BlockingIOError:
                return
            self.peers[i].add(addr)
            self.messages[i].extend((now, m) for m in self.decoders[i].decode(data))

    def drain_all(self) -> None:
        """Read whatever is waiting in every socket now (e.g. after the sender exited)."""
        for i in range(len(self.socks)):
            self._drain(i)

    def close(self) -> None:
        for s in self.socks:
            self._loop.remove_reader(s.fileno())
            s.close()

    def of(self, i: int, cls: type) -> list[Any]:
        return [m for _, m in self.messages[i] if isinstance(m, cls)]


async def run_cli(*args: str, timeout: float = 30.0) -> tuple[int, str]:
    """Run ``python -m vehicle_sim ARGS`` from the repository root; (exit code, stderr)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "vehicle_sim", *args,
        cwd=ROOT, env=env,
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        async with asyncio.timeout(timeout):
            _, err = await proc.communicate()
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    return int(proc.returncode or 0), err.decode(errors="replace")
