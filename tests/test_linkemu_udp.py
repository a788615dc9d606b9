"""The emulator on loopback: fake vehicle and GCS sockets exchange timestamped datagrams.

Every socket binds port 0 (or a free pair found at run time), so runs never collide.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.clock import ScaledClock, SimClock, WallClock
from protocol.faults import Channel, DirectionFaults
from protocol.linkemu import LinkEmulator, run
from protocol.linkemu.cli import main

ROOT = Path(__file__).resolve().parents[1]
WALL = WallClock()
STAMP = struct.Struct("!Id")  # sequence number, wall send time
LATE = 0.05
"""Seconds a datagram may arrive after its emulated delay on a loaded machine (wall clock:
a busy 2-core machine delays a Python process by tens of ms; quiet, it is < 1 ms)."""


def asynctest(fn):
    """Run an async test in a fresh event loop, bounded to 10 s (no pytest plugin needed)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        async def bounded():
            async with asyncio.timeout(10):
                await fn(*args, **kwargs)

        asyncio.run(bounded())

    return wrapper


class Peer(asyncio.DatagramProtocol):
    """A fake vehicle or ground station: records what arrives with its wall arrival time."""

    def __init__(self) -> None:
        self.received: list[tuple[float, bytes, tuple[str, int]]] = []
        self._event = asyncio.Event()
        self.transport: asyncio.DatagramTransport

    @classmethod
    async def open(cls, sock: socket.socket | None = None) -> Peer:
        """A peer on ``sock`` (already bound), or on a free loopback port."""
        peer = cls()
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
        await asyncio.get_running_loop().create_datagram_endpoint(lambda: peer, sock=sock)
        return peer

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.received.append((WALL.now(), data, (addr[0], addr[1])))
        self._event.set()

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def send(self, data: bytes, addr: tuple[str, int]) -> None:
        self.transport.sendto(data, addr)

    def send_stamped(self, seq: int, addr: tuple[str, int]) -> None:
        self.send(STAMP.pack(seq, WALL.now()), addr)

    async def wait_for(self, count: int, within: float = 2.0) -> None:
        async with asyncio.timeout(within):
            while len(self.received) < count:
                self._event.clear()
                await self._event.wait()

    def delays(self) -> list[float]:
        return [t - STAMP.unpack(d)[1] for t, d, _ in self.received]

    def close(self) -> None:
        self.transport.close()


def free_port_pair() -> tuple[socket.socket, socket.socket]:
    """Two bound UDP sockets on consecutive loopback ports (the GCS of a 2-link fleet)."""
    for _ in range(50):
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", 0))
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            b.bind(("127.0.0.1", a.getsockname()[1] + 1))
        except OSError:
            a.close()
            b.close()
            continue
        return a, b
    raise RuntimeError("no free consecutive UDP ports")


async def poll_until(predicate, within: float = 10.0) -> None:
    """Wait until ``predicate()`` holds (the emulator's counters have no event to await)."""
    async with asyncio.timeout(within):
        while not predicate():  # noqa: ASYNC110
            await asyncio.sleep(0.002)


def config(gcs_port: int, **default) -> dict:
    return {"links": 1, "vehicle_port": 0, "gcs_port": gcs_port, "default": default}


async def one_link(**default):
    """A GCS peer, a vehicle peer and a 1-link emulator config between them."""
    gcs, vehicle = await Peer.open(), await Peer.open()
    return gcs, vehicle, config(gcs.port, **default)


def median(xs: list[float]) -> float:
    s = sorted(xs)
    return s[len(s) // 2]


@asynctest
async def test_non_symmetric_constant_delays():
    gcs, vehicle, cfg = await one_link(
        downlink={"delay": "40 ms"}, uplink={"delay": {"model": "constant", "value": 0.015}}
    )
    async with LinkEmulator(cfg) as emu:
        to_emu = emu.vehicle_address(1)
        for i in range(10):
            vehicle.send_stamped(i, to_emu)
            await gcs.wait_for(i + 1)
            _, _, source = gcs.received[-1]
            gcs.send_stamped(i, source)  # the GCS replies to the source it heard
            await vehicle.wait_for(i + 1)
        stats = emu.stats()
    down, up = gcs.delays(), vehicle.delays()
    # On the wall clock a datagram is never early; how late it is depends on the machine's
    # load (bench_linkemu.py measures the precision). Each direction keeps its own delay:
    # the medians are far apart, and the emulator scheduled exactly 40 and 15 ms.
    assert min(down) >= 0.040 - 5e-4 and min(up) >= 0.015 - 5e-4
    assert median(down) < 0.040 + LATE and median(up) < 0.015 + LATE
    assert {src for _, _, src in gcs.received} == {emu.gcs_source_address(1)}  # one source
    d, u = stats.get(1, "downlink"), stats.get(1, "uplink")
    assert (d.received, d.forwarded, d.sent) == (10, 10, 10)
    assert (u.received, u.sent, u.unroutable) == (10, 10, 0)
    assert d.delay.p50 == pytest.approx(0.040) and u.delay.max == pytest.approx(0.015)
    gcs.close()
    vehicle.close()


@asynctest
async def test_loss_matches_the_seeded_model():
    n, p = 1000, 0.3
    gcs, vehicle, cfg = await one_link(downlink={"loss": p})
    cfg["seed"] = 42
    async with LinkEmulator(cfg) as emu:
        down = lambda: emu.stats().get(1, "downlink")  # noqa: E731
        for i in range(n):
            vehicle.send_stamped(i, emu.vehicle_address(1))
            if i % 50 == 49:
                # never more than 50 in flight, however slowly a loaded machine lets each end
                # read (the GCS peer, a plain asyncio protocol, reads one datagram per loop
                # pass): a datagram lost by a socket buffer would shift the seeded draws
                await poll_until(lambda i=i: down().sent + down().dropped_loss > i)
                await poll_until(lambda: len(gcs.received) >= down().sent)
        await poll_until(lambda: down().sent + down().dropped_loss >= n)  # all decided
        await poll_until(lambda: len(gcs.received) >= down().sent)  # and all delivered
        stats = down()
    # The emulator draws exactly what the pure model draws for the same seed, link, direction.
    ch = Channel(DirectionFaults(loss=p), seed=42, link=1)
    expected = {i for i in range(n) if ch.send(0.0, b"")}
    got = {STAMP.unpack(d)[0] for _, d, _ in gcs.received}
    assert got == expected
    assert stats.dropped_loss == n - len(expected)
    assert abs(stats.dropped_loss - n * p) < 5 * (n * p * (1 - p)) ** 0.5
    gcs.close()
    vehicle.close()


@asynctest
async def test_outage_window_cuts_traffic_and_it_resumes():
    # speed 4: the outage [0.8, 1.6) sim s is [0.2, 0.4) s of wall time after the start
    gcs, vehicle, cfg = await one_link(downlink={"delay": 0.02, "outages": [[0.8, 1.6]]})
    cfg["speed"] = 4.0
    sent: list[tuple[int, float]] = []
    async with LinkEmulator(cfg) as emu:
        for i in range(60):  # 0.6 s of wall time
            sent.append((i, emu.now()))
            vehicle.send(STAMP.pack(i, WALL.now()), emu.vehicle_address(1))
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)
        stats = emu.stats().get(1, "downlink")
    got = {STAMP.unpack(d)[0] for _, d, _ in gcs.received}
    tol = 0.02  # sim s: the datagram is stamped a moment after it is sent
    for i, t in sent:
        if 0.8 + tol < t < 1.6 - tol:
            assert i not in got
        elif t < 0.8 - tol or t > 1.6 + tol:
            assert i in got
    assert 15 <= stats.dropped_outage <= 25  # 0.2 s of wall time at one datagram per 10 ms
    assert stats.received == 60 and stats.sent == len(got) == 60 - stats.dropped_outage
    gcs.close()
    vehicle.close()


@asynctest
async def test_delays_are_in_sim_time():
    gcs, vehicle, cfg = await one_link(downlink={"delay": 0.2})
    cfg["speed"] = 4.0
    async with LinkEmulator(cfg) as emu:
        for i in range(5):
            vehicle.send_stamped(i, emu.vehicle_address(1))
            await gcs.wait_for(i + 1)
    # 0.2 s of sim time at 4x is 0.05 s of wall time, never less; a loaded machine may add
    # to it, but not the 0.15 s that a delay taken as wall time would
    assert min(gcs.delays()) >= 0.05 - 5e-4
    assert median(gcs.delays()) < 0.05 + LATE
    gcs.close()
    vehicle.close()


@asynctest
async def test_links_are_addressed_by_number_and_overridden_separately(caplog):
    caplog.set_level(logging.INFO, logger="protocol.linkemu")
    a, b = free_port_pair()
    gcs1, gcs2 = await Peer.open(a), await Peer.open(b)
    v1, v2 = await Peer.open(), await Peer.open()
    cfg = {
        "links": 2,
        "vehicle_port": 0,
        "gcs_port": gcs1.port,
        "default": {"downlink": {"delay": 0.005}},
        "overrides": {2: {"downlink": {"outages": [[0, 1000]]}}},
    }
    async with LinkEmulator(cfg) as emu:
        assert emu.gcs_address(2) == ("127.0.0.1", gcs1.port + 1)
        for i in range(5):
            v1.send_stamped(i, emu.vehicle_address(1))
            v2.send_stamped(i, emu.vehicle_address(2))
        await gcs1.wait_for(5)
        await asyncio.sleep(0.03)
        s = emu.stats()
    assert len(gcs1.received) == 5 and not gcs2.received
    log = caplog.text  # the faults are announced at start, one line per faulty direction
    assert "link 1 downlink: delay constant 5 ms" in log
    assert "link 2 downlink: delay constant 5 ms, outages [0, 1000) s" in log
    assert "link 1 uplink" not in log
    assert s.get(2, "downlink").dropped_outage == 5 and s.get(1, "downlink").dropped_outage == 0
    for p in (gcs1, gcs2, v1, v2):
        p.close()


@asynctest
async def test_uplink_before_the_vehicle_is_heard_is_unroutable():
    gcs, vehicle, cfg = await one_link()
    async with LinkEmulator(cfg) as emu:
        gcs.send(b"early", emu.gcs_source_address(1))
        await poll_until(lambda: emu.stats().get(1, "uplink").unroutable >= 1)
        vehicle.send(b"hello", emu.vehicle_address(1))
        await gcs.wait_for(1)
        gcs.send(b"late", gcs.received[0][2])
        await vehicle.wait_for(1)
        s = emu.stats().get(1, "uplink")
    assert [d for _, d, _ in vehicle.received] == [b"late"]
    assert (s.received, s.unroutable, s.sent) == (2, 1, 1)
    gcs.close()
    vehicle.close()


@asynctest
async def test_runs_on_an_injected_stepped_clock():
    """With a SimClock the delays are counted in its steps, whatever the wall clock does."""
    clock = SimClock(0.01)
    gcs, vehicle, cfg = await one_link(downlink={"delay": 0.05})
    async with LinkEmulator(cfg, clock=clock, epoch=0.0) as emu:
        vehicle.send(b"x", emu.vehicle_address(1))
        await poll_until(lambda: emu.stats().get(1, "downlink").received >= 1)
        steps = 0
        while not gcs.received:
            assert steps < 20
            clock.advance()
            steps += 1
            await asyncio.sleep(0.005)
    assert steps == 5  # 50 ms of sim time, however long the wall took
    gcs.close()
    vehicle.close()


@asynctest
async def test_scaled_clock_maps_sim_to_wall_time():
    clock = ScaledClock(4.0, start=10.0)
    t0 = WALL.now()
    await clock.sleep(0.2)
    assert 0.05 - 1e-3 <= WALL.now() - t0 <= 0.05 + 0.01
    assert clock.now() == pytest.approx(10.2, abs=0.04)


@asynctest
async def test_run_stops_on_its_event_and_returns_statistics():
    gcs, vehicle, cfg = await one_link()
    stop = asyncio.Event()
    addresses = []

    def ready(emu: LinkEmulator) -> None:
        addresses.append(emu.vehicle_address(1))
        vehicle.send(b"x", emu.vehicle_address(1))

    async def stopper():
        await gcs.wait_for(1)
        stop.set()

    async with asyncio.TaskGroup() as tg:
        tg.create_task(stopper())
        stats = await run(cfg, stop=stop, on_ready=ready)
    assert stats.get(1, "downlink").sent == 1 and addresses
    gcs.close()
    vehicle.close()


@asynctest
async def test_periodic_report(caplog):
    caplog.set_level(logging.INFO, logger="protocol.linkemu")
    gcs, vehicle, cfg = await one_link()
    async with LinkEmulator(cfg, report_interval=0.03):
        await asyncio.sleep(0.1)
    assert caplog.text.count("linkemu t=") >= 2
    gcs.close()
    vehicle.close()


def test_main_runs_for_a_duration(tmp_path, capsys):
    path = tmp_path / "emu.yaml"
    path.write_text("links: 2\nvehicle_port: 0\ngcs_port: 9\ndefault: {downlink: {loss: 0.1}}\n")
    out = tmp_path / "stats.json"
    assert main(["--config", str(path), "--duration", "0.2", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert table.splitlines()[0].split()[:3] == ["link", "dir", "recv"]
    assert len(table.splitlines()) == 1 + 4 + 1
    assert '"directions"' in out.read_text()


def test_cli_subprocess_stops_on_sigint(tmp_path):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(5)
    path = tmp_path / "emu.yaml"
    path.write_text(
        f"links: 1\nvehicle_port: 0\ngcs_port: {gcs.getsockname()[1]}\n"
        "default: {downlink: {delay: 5 ms}}\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "protocol.linkemu", "--config", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        port = None
        assert proc.stderr is not None
        for line in proc.stderr:  # the start-up log names the bound port
            if "vehicles send to 127.0.0.1:" in line:
                port = int(line.split("vehicles send to 127.0.0.1:")[1].split(";")[0])
            if "linkemu ready" in line:
                break
        assert port is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
            vehicle.sendto(b"ping", ("127.0.0.1", port))
            assert gcs.recvfrom(100)[0] == b"ping"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        gcs.close()
    assert proc.returncode == 0
    row = out.splitlines()[1].split()
    assert row[:4] == ["1", "down", "1", "1"]
