"""The link emulator's TCP proxy mode (protocol.linkemu.tcp) and its mission front end for
the agents (gcs.agent.netem): MQTT framing, per-key delays on a stepped clock over real
loopback TCP, TCP's loss/outage/FIN semantics, bounds, and the mission's per-edge delays
between real MQTT clients and a real Mosquitto.

On the stepped clock (SimClock, advanced by the test) nothing can arrive before its
delivery time, whatever the load: those assertions are exact. A "nothing arrived yet"
check waits a short wall time, which under load can only make it pass more easily, never
fail wrongly.
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
import struct
import time

import aiomqtt
import pytest
from agent_helpers import MOSQUITTO
from network_helpers import MISSIONS, free_port_block

from fcbase.errors import ConfigError
from gcs.agent.netem import edge_faults, mission_proxy
from gcs.mission import load_mission
from protocol.clock import SimClock, WallClock
from protocol.faults import ConstantDelay, DirectionFaults
from protocol.linkemu.mqttframes import FrameError, MqttFramer, publish
from protocol.linkemu.tcp import FROM_BROKER, TO_BROKER, TcpLinkProxy

PINGRESP = bytes([0xD0, 0x00])


def asynctest(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        async def bounded():
            async with asyncio.timeout(30):
                await fn(*args, **kwargs)

        asyncio.run(bounded())

    return wrapper


# -- framing ---------------------------------------------------------------------------
def test_the_framer_cuts_whole_packets_however_the_bytes_are_split():
    stream = publish("a/1/state", b"x" * 200) + PINGRESP + publish("b", b"", qos=1, packet_id=7)
    for cut in range(1, len(stream)):
        f = MqttFramer()
        packets = f.feed(stream[:cut]) + f.feed(stream[cut:])
        assert [p.data for p in packets] == [
            publish("a/1/state", b"x" * 200),
            PINGRESP,
            publish("b", b"", qos=1, packet_id=7),
        ]
        assert f.pending == 0
    first, ping, last = MqttFramer().feed(stream)
    assert (first.kind, first.topic, first.qos) == (3, "a/1/state", 0)
    assert (ping.kind, ping.topic) == (13, None)
    assert (last.topic, last.qos) == ("b", 1)


def test_the_framer_refuses_what_is_not_mqtt():
    with pytest.raises(FrameError, match="four bytes"):
        MqttFramer().feed(bytes([0x30, 0xFF, 0xFF, 0xFF, 0xFF, 0x01]))
    with pytest.raises(FrameError, match="above"):
        MqttFramer(max_packet=100).feed(publish("t", b"y" * 200)[:4])
    with pytest.raises(FrameError, match="reserved"):
        MqttFramer().feed(b"\x00\x00")
    bad = MqttFramer().feed(bytes([0x30, 0x04, 0x00, 0x02, 0xFF, 0xFE]))[0]
    assert bad.kind == 3 and bad.topic is None  # not UTF-8: kept, never routed


# -- the proxy on a stepped clock --------------------------------------------------------
class FakeBroker:
    """A TCP server that records what it receives and sends what the test asks."""

    def __init__(self) -> None:
        self.received = bytearray()
        self.writers: list[asyncio.StreamWriter] = []
        self.connected = asyncio.Event()

    async def open(self) -> tuple[str, int]:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[:2]

    async def _client(self, reader, writer) -> None:
        self.writers.append(writer)
        self.connected.set()
        while data := await reader.read(4096):
            self.received += data

    def close(self) -> None:
        for w in self.writers:
            w.close()
        self.server.close()


def by_topic(delays: dict[str, float], **kw):
    """A proxy whose FROM_BROKER PUBLISHes are keyed by topic, delayed per ``delays``."""

    def route(link, direction, packet):
        return packet.topic if direction == FROM_BROKER else None

    def faults_for(link, direction, key):
        return DirectionFaults(delay=ConstantDelay(delays[key]), **kw.pop("faults", {}))

    return route, faults_for


async def read_packets(reader, n: int, timeout: float = 5.0):
    framer, out = MqttFramer(), []
    async with asyncio.timeout(timeout):
        while len(out) < n:
            data = await reader.read(4096)
            if not data:
                break
            out += framer.feed(data)
    return out


async def until(pred, wall_s: float = 5.0) -> bool:
    for _ in range(int(wall_s / 0.01)):
        if pred():
            return True
        await asyncio.sleep(0.01)
    return False


async def nothing_within(reader, wall_s: float = 0.2) -> bool:
    try:
        async with asyncio.timeout(wall_s):
            return not await reader.read(4096)
    except TimeoutError:
        return True


async def setup(clock, delays, **proxy_kw):
    broker = FakeBroker()
    target = await broker.open()
    route, faults_for = by_topic(delays, faults=proxy_kw.pop("faults", {}))
    proxy = TcpLinkProxy(1, target, route, faults_for, clock=clock, **proxy_kw)
    await proxy.__aenter__()
    reader, writer = await asyncio.open_connection(*proxy.address(1))
    async with asyncio.timeout(5):
        await broker.connected.wait()
    return broker, proxy, reader, writer


@asynctest
async def test_each_key_is_held_for_its_own_delay_and_control_packets_pass_at_once():
    clock = SimClock(0.01)
    broker, proxy, reader, writer = await setup(clock, {"slow": 0.3, "fast": 0.1})
    try:
        b = broker.writers[0]
        b.write(publish("slow", b"S") + publish("fast", b"F") + PINGRESP)
        await b.drain()
        (ping,) = await read_packets(reader, 1)
        assert ping.data == PINGRESP  # a control packet overtakes the held states
        assert await nothing_within(reader)
        clock.advance(10)  # t = 0.10
        (fast,) = await read_packets(reader, 1)
        assert fast.topic == "fast"  # the later, faster edge overtakes the slower one
        clock.advance(19)  # t = 0.29
        assert await nothing_within(reader)
        clock.advance(1)
        (slow,) = await read_packets(reader, 1)
        assert slow.topic == "slow"
        # the client's bytes to the broker are not held (no key)
        writer.write(PINGRESP)
        await writer.drain()
        assert await until(lambda: bytes(broker.received) == PINGRESP)
        rows = {(r["direction"], r["key"]): r for r in proxy.stats()["keys"]}
        assert rows[("from_broker", "slow")]["delay_max_s"] == pytest.approx(0.3)
        assert rows[("from_broker", "fast")]["packets"] == 1
        assert proxy.stats()["connections"] == [1]
    finally:
        writer.close()
        broker.close()
        await proxy.__aexit__(None, None, None)


@asynctest
async def test_loss_is_a_retransmission_and_an_outage_holds_until_its_end():
    clock = SimClock(0.01)
    faults = {"loss": 1.0, "outages": ((0.0, 0.5),)}
    broker, proxy, reader, writer = await setup(clock, {"t": 0.1}, faults=faults, retransmit=0.2)
    try:
        b = broker.writers[0]
        b.write(publish("t", b"1") + publish("t", b"2"))
        await b.drain()
        await asyncio.sleep(0.1)
        clock.advance(79)  # 0.79 < 0.5 + 0.1 + 0.2
        assert await nothing_within(reader)
        clock.advance(1)
        got = await read_packets(reader, 2)
        assert [p.data[-1:] for p in got] == [b"1", b"2"]  # in order (one key)
        (row,) = proxy.stats()["keys"]
        assert (row["retransmitted"], row["outage_held"]) == (2, 2)
    finally:
        writer.close()
        broker.close()
        await proxy.__aexit__(None, None, None)


@asynctest
async def test_the_fin_follows_the_packets_in_flight():
    clock = SimClock(0.01)
    broker, proxy, reader, writer = await setup(clock, {"t": 0.2})
    try:
        b = broker.writers[0]
        b.write(publish("t", b"last"))
        await b.drain()
        b.close()
        await asyncio.sleep(0.1)
        assert await nothing_within(reader)  # neither the packet nor the FIN yet
        clock.advance(20)
        (p,) = await read_packets(reader, 1)
        assert p.data.endswith(b"last")
        async with asyncio.timeout(5):
            assert await reader.read(10) == b""
    finally:
        writer.close()
        broker.close()
        await proxy.__aexit__(None, None, None)


@asynctest
async def test_a_stream_that_is_not_mqtt_is_closed_and_counted():
    broker, proxy, reader, writer = await setup(WallClock(), {})
    try:
        writer.write(PINGRESP + bytes([0x30, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF]))
        await writer.drain()
        async with asyncio.timeout(5):
            while await reader.read(100):
                pass
        assert proxy.stats()["frame_errors"] == [1]
    finally:
        writer.close()
        broker.close()
        await proxy.__aexit__(None, None, None)


@asynctest
async def test_a_full_queue_drops_qos0_publishes_only():
    clock = SimClock(0.01)
    broker, proxy, reader, writer = await setup(clock, {"t": 1.0}, queue_limit=3)
    try:
        b = broker.writers[0]
        b.write(b"".join(publish("t", bytes([k])) for k in range(5)))
        await b.drain()
        assert await until(lambda: [r["dropped_queue"] for r in proxy.stats()["keys"]] == [2])
        clock.advance(100)
        got = await read_packets(reader, 3)
        assert [p.data[-1] for p in got] == [0, 1, 2]
    finally:
        writer.close()
        broker.close()
        await proxy.__aexit__(None, None, None)


def test_tcp_semantics_refuse_duplication_and_reordering():
    proxy = TcpLinkProxy(
        1,
        ("127.0.0.1", 1),
        lambda *a: "k",
        lambda *a: DirectionFaults(duplicate=0.1),
    )
    with pytest.raises(ConfigError, match="duplicates"):
        proxy.model(1, TO_BROKER, "k")


# -- the mission's edges -----------------------------------------------------------------
def test_the_mission_proxy_routes_state_messages_by_edge():
    sc = load_mission(MISSIONS / "paper-section4.yaml")
    faults = edge_faults(sc)
    # the union of G1..G3's edges, each with its delay class (tau2: i hears i+1)
    assert set(faults) == {(2, 1), (1, 2), (5, 4), (4, 5), (3, 2), (2, 3), (6, 5), (5, 6),
                           (3, 4), (6, 1)}  # fmt: skip
    proxy = mission_proxy(sc, "f", ("127.0.0.1", 1))
    route = proxy.route

    def key(link, topic, direction=FROM_BROKER):
        (p,) = MqttFramer().feed(publish(topic, b"x"))
        return route(link, direction, p)

    assert key(1, "formation/f/agents/2/state") == (2, 1)
    assert key(1, "formation/f/agents/6/state") == (6, 1)
    assert key(1, "formation/f/agents/3/state") is None  # 1 does not hear 3
    assert key(1, "formation/f/agents/2/status") is None
    assert key(1, "formation/g/agents/2/state") is None  # another fleet
    assert key(1, "formation/f/agents/x2/state") is None
    assert key(1, "formation/f/agents/2/state", TO_BROKER) is None
    # tau2 = 0.035 (1 + sin(2π 0.7 t + 1)) for 2 -> 1 (1 hears 2)
    m = proxy.model(1, FROM_BROKER, (2, 1))
    t = 0.3
    expected = 0.035 * (1 + math.sin(2 * math.pi * 0.7 * t + 1.0))
    assert m.due(t, 10, 0.2) == pytest.approx(t + expected, abs=1e-9)


async def _broker_on(port: int, tmp_path):
    conf = tmp_path / "m.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = await asyncio.create_subprocess_exec(
        MOSQUITTO, "-c", str(conf), stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    for _ in range(100):
        try:
            _, w = await asyncio.open_connection("127.0.0.1", port)
            w.close()
            return proc
        except OSError:
            await asyncio.sleep(0.05)
    proc.kill()
    raise RuntimeError("mosquitto did not start")


STAMP = struct.Struct("<d")


@pytest.mark.timeout(60)
def test_real_mqtt_clients_through_the_proxy_see_the_mission_edge_delays(tmp_path):
    """Vehicle 2 and 6 publish time-stamped messages straight to a real Mosquitto;
    vehicle 1's subscriber goes through the proxy: its measured delays per publisher are
    the mission's τ_12 (tau2, mean 35 ms) and τ_16 (tau3, mean 40 ms) plus the broker's
    latency, which is small but under load not bounded: the assertions are lower bounds
    (exact) and a loose upper bound on the mean."""
    sc = load_mission(MISSIONS / "paper-section4.yaml")
    port = free_port_block(1 + sc.n)

    async def go():
        proc = await _broker_on(port, tmp_path)
        try:
            proxy = mission_proxy(sc, "f", ("127.0.0.1", port), listen_port=port + 1)
            async with proxy:
                host, p1 = proxy.address(1)
                assert p1 == port + 1
                got: dict[int, list[float]] = {2: [], 6: [], 3: []}
                t0 = time.time()
                async with (
                    aiomqtt.Client(host, p1, identifier="sub-1") as sub,
                    aiomqtt.Client("127.0.0.1", port, identifier="pub") as pub,
                ):
                    await sub.subscribe("formation/f/agents/+/state")
                    await asyncio.sleep(0.2)

                    async def listen():
                        async for m in sub.messages:
                            sender = int(str(m.topic).split("/")[3])
                            stamp = STAMP.unpack(bytes(m.payload))[0]
                            got[sender].append(time.time() - stamp)
                            # 4 s: two periods of tau3, so the sample mean is the process's
                            enough = min(len(got[2]), len(got[6]), len(got[3])) >= 40
                            if enough and time.time() - t0 > 4.2:
                                return

                    task = asyncio.create_task(listen())
                    while not task.done() and time.time() - t0 < 40:
                        for v in (2, 6, 3):
                            body = STAMP.pack(time.time())
                            await pub.publish(f"formation/f/agents/{v}/state", body)
                        await asyncio.sleep(0.02)
                    await task
                return got, proxy.stats()
        finally:
            proc.terminate()
            await proc.wait()

    got, stats = asyncio.run(go())
    mean = {v: sum(d) / len(d) for v, d in got.items()}
    # τ(t) >= 0 everywhere, so no message beats the broker; its minimum is the delay
    # process's minimum (0) plus the broker's latency
    rows = {r["key"]: r for r in stats["keys"] if r["key"]}
    assert rows["(2, 1)"]["delay_max_s"] <= 0.07 + 1e-9
    assert rows["(6, 1)"]["delay_max_s"] <= 0.08 + 1e-9
    assert rows["(2, 1)"]["delay_mean_s"] == pytest.approx(0.035, abs=0.015)
    assert rows["(6, 1)"]["delay_mean_s"] == pytest.approx(0.04, abs=0.015)
    assert "(3, 1)" not in rows  # 1 does not hear 3: not held
    # measured end to end: the held edges are slower than the unheld one by about the
    # mission's mean delay
    assert mean[2] - mean[3] > 0.015 and mean[6] - mean[3] > 0.015, mean
    assert mean[2] < 0.035 + 0.5 and mean[6] < 0.04 + 0.5, mean
    json.dumps(stats)
