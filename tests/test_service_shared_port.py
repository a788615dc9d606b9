"""One UDP port for a whole fleet (issue 12): the service demultiplexes by system id,
vehicle_sim sends its fleet from one socket, missions map fleets onto several links.

Everything on real loopback UDP; missions are small edits of paper-section4.yaml so the
errors can be checked as ``file:line: key.path: message``.
"""

from __future__ import annotations

import asyncio
import math
import socket
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from network_helpers import MISSIONS, free_port_block, near_formation, section4

from fcbase.errors import ConfigError
from gcs.core.scenario import with_overrides
from gcs.mission import MissionError, load_mission, load_mission_text
from gcs.service.fleet_links import PACK_BYTES, FleetLinks
from gcs.service.service import FormationService, ServiceOptions
from protocol.clock import SimClock, WallClock
from protocol.codec import Decoder, Encoder, frame_spans
from protocol.messages import CommandLong, Heartbeat, HomePosition, LocalPositionNed, Timesync
from protocol.udp import Inbox
from vehicle_sim.cli import link_subset
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.server import SitlServer, pack_spans

GOOD = (MISSIONS / "paper-section4.yaml").read_text(encoding="utf-8")
LIMITS = section4().limits


def hb(sysid: int, compid: int = 1) -> bytes:
    return Encoder(sysid, compid).encode(Heartbeat(type=1, autopilot=12, base_mode=1))


# --- the codec's routing view --------------------------------------------------------------


def test_frame_spans_split_a_router_datagram_by_system_and_target():
    a = Encoder(255, 190).encode(CommandLong(target_system=7, target_component=1, command=400))
    b = hb(3)
    c = Encoder(4, 1).encode(LocalPositionNed(time_boot_ms=5, x=1.0))
    spans, junk = frame_spans(a + b + b"\x00\x01" + c + a[:9])
    assert [(s.sysid, s.msgid, s.target) for s in spans] == [(255, 76, 7), (3, 0, 0), (4, 32, 0)]
    assert junk == 2 + 9  # the two garbage bytes and the frame cut short
    assert spans[2].end - spans[2].start == len(c)


# --- the service's shared port -------------------------------------------------------------


async def _open(n_ids, url, **kw):
    inbox = Inbox(256)
    fl = FleetLinks(n_ids, (url,), WallClock(), WallClock().unix, (47.39, 8.54, 488.0), **kw)
    got = []
    await fl.open(inbox, LIMITS, lambda i, t, s: got.append(i), lambda i, t: None)
    return fl, inbox, got


async def _drain(fl, inbox, seconds=0.3):
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        try:
            async with asyncio.timeout(end - loop.time()):
                fl.dispatch(await inbox.get())
        except TimeoutError:
            break


@pytest.mark.timeout(60)
def test_one_port_routes_frames_by_sysid_and_keeps_each_vehicles_address_lock():
    port = free_port_block(1)

    async def main():
        fl, inbox, _ = await _open((1, 2, 3), ("udpin", "127.0.0.1", port))
        try:
            assert len(fl.endpoints) == 1 and len(fl.ports) == 1 and len(fl.links) == 3
            router = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            router.bind(("127.0.0.1", 0))
            other.bind(("127.0.0.1", 0))
            router.setblocking(False)
            # a router's datagram with vehicles 1 and 2 in it, one of a stranger (sysid 9)
            router.sendto(hb(1) + hb(2), ("127.0.0.1", port))
            router.sendto(hb(9), ("127.0.0.1", port))
            await _drain(fl, inbox)
            lk1, lk2, lk3 = fl.links
            assert math.isfinite(lk1.status.last_heartbeat)
            assert math.isfinite(lk2.status.last_heartbeat)
            assert lk3.status.last_heartbeat == -math.inf
            assert lk1.peer == lk2.peer == router.getsockname()
            sp = fl.ports[0]
            assert sp.foreign == 1 and sp.foreign_by_sysid == {9: 1}
            # vehicle 1's system id from another address: refused by vehicle 1's lock
            other.sendto(Encoder(1, 1).encode(LocalPositionNed(x=1e6)), ("127.0.0.1", port))
            await _drain(fl, inbox)
            assert lk1.rejected.get("peer") == 1 and lk1.peer == router.getsockname()
            # the GCS heartbeat and TIMESYNC go once to the router's address, not per vehicle
            hb_task = asyncio.create_task(fl.heartbeats())
            ts_task = asyncio.create_task(fl.timesync())
            await asyncio.sleep(0.1)
            hb_task.cancel()
            ts_task.cancel()
            frames = []
            while True:
                try:
                    frames.append(router.recv(2048))
                except BlockingIOError:
                    break
            msgs = [m for f in frames for m in Decoder().decode(f)]
            assert sum(isinstance(m, Heartbeat) for m in msgs) == 1
            ts = [m for m in msgs if isinstance(m, Timesync)]
            assert len(ts) == 1
            # both vehicles behind the router await that one request's answers
            for lk in (lk1, lk2):
                assert ts[0].ts1 in lk._ts_pending
            assert not lk3._ts_pending  # not heard: no address to send to
            # a setpoint to vehicle 2 reaches the router only
            lk2.send(Heartbeat())
            await asyncio.sleep(0.05)
            assert router.recv(2048)
            other.setblocking(False)
            with pytest.raises(BlockingIOError):
                other.recv(2048)
            router.close()
            other.close()
        finally:
            fl.close()

    asyncio.run(main())


@pytest.mark.timeout(60)
def test_setpoints_to_vehicles_behind_one_address_are_packed_into_few_datagrams():
    """60 vehicles behind one router address, 3 behind another, one never heard: each
    heard vehicle gets exactly its own setpoint, packed into datagrams within the MTU
    (PACK_BYTES plus one frame), one address's frames never in the other's datagrams."""
    port = free_port_block(1)
    ids = tuple(range(1, 65))

    async def main():
        fl, inbox, _ = await _open(ids, ("udpin", "127.0.0.1", port))
        try:
            router, small = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in "ab")
            for s in (router, small):
                s.bind(("127.0.0.1", 0))
                s.setblocking(False)
            router.sendto(b"".join(hb(k) for k in range(1, 61)), ("127.0.0.1", port))
            small.sendto(b"".join(hb(k) for k in range(61, 64)), ("127.0.0.1", port))
            await _drain(fl, inbox)
            n = len(ids)
            refs = np.column_stack([np.arange(n) * 0.1, -np.arange(n) * 0.2, np.full(n, 30.0)])
            fl.send_setpoints(12.34, refs, np.arange(n), np.zeros(n))
            await asyncio.sleep(0.05)
            for sock, want in ((router, range(1, 61)), (small, range(61, 64))):
                dgs = []
                while True:
                    try:
                        dgs.append(sock.recv(65536))
                    except BlockingIOError:
                        break
                assert all(len(d) <= PACK_BYTES + 100 for d in dgs)
                msgs = [m for d in dgs for m in Decoder().decode(d)]
                assert [m.target_system for m in msgs] == list(want)
                for m in msgs:
                    i = m.target_system - 1
                    assert m.time_boot_ms == 12340
                    assert (m.vx, m.vy, m.z) == pytest.approx((refs[i, 1], refs[i, 0], -30.0))
                # a new datagram at each frame that starts past a multiple of PACK_BYTES
                spans, junk = frame_spans(b"".join(dgs))
                assert junk == 0
                assert len(dgs) == len({sp.start // PACK_BYTES for sp in spans})
                assert len(dgs) < len(want) / 10 or len(want) < 10
            # vehicle 1 moves to the small router's address: its next setpoint goes there
            fl.links[0].peer = small.getsockname()
            fl.send_setpoints(12.36, refs, np.arange(n), np.zeros(n))
            await asyncio.sleep(0.05)
            got = {}
            for sock in (router, small):
                got[sock] = []
                while True:
                    try:
                        got[sock] += [m.target_system for m in Decoder().decode(sock.recv(65536))]
                    except BlockingIOError:
                        break
            assert got[router] == list(range(2, 61))
            assert got[small] == [1, 61, 62, 63]
            router.close()
            small.close()
        finally:
            fl.close()

    asyncio.run(main())


@pytest.mark.timeout(60)
def test_one_watcher_wakes_only_the_links_with_a_silent_stream_or_a_home_wanted():
    """FleetLinks.watch_streams: vehicle 1's position stream is silent while its
    heartbeats flow (re-requested), vehicle 2 streams but wants its home again (requested),
    vehicle 3 is silent altogether (nothing asked); nothing else goes out."""
    from protocol.enums import MavCmd

    port = free_port_block(1)

    async def main():
        fl, inbox, _ = await _open((1, 2, 3), ("udpin", "127.0.0.1", port))
        tasks = []
        try:
            router = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            router.bind(("127.0.0.1", 0))
            router.setblocking(False)
            router.sendto(hb(1) + hb(2) + hb(3), ("127.0.0.1", port))
            await _drain(fl, inbox, 0.2)
            lk1, lk2, lk3 = fl.links
            lk2.table.last_position_rx[lk2.row] = math.inf  # streaming (never stale here)
            lk2.home_wanted = True
            lk3.status.last_heartbeat = -math.inf  # the vehicle itself is silent
            tasks = [asyncio.create_task(fl.watch_streams(0.05))]
            tasks += [asyncio.create_task(fl.keep_streaming(lk, 50.0, 2.0)) for lk in fl.links]
            await asyncio.sleep(0.3)
            cmds = []
            while True:
                try:
                    cmds += [m for m in Decoder().decode(router.recv(65536))]
                except BlockingIOError:
                    break
            got = {(m.target_system, m.command, int(m.param1)) for m in cmds}
            lpn, home = LocalPositionNed.msg_id, HomePosition.msg_id
            assert got == {
                (1, MavCmd.SET_MESSAGE_INTERVAL, lpn),
                (2, MavCmd.REQUEST_MESSAGE, home),
            }
            assert (lk1.watchdog.requests, lk2.watchdog.requests, lk3.watchdog.requests) == (
                1,
                0,
                0,
            )
            router.close()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            fl.close()

    asyncio.run(main())


def test_one_port_refuses_a_fleet_with_a_system_id_twice():
    port = free_port_block(1)

    async def main():
        fl = FleetLinks(
            (1, 2),
            (("udpin", "127.0.0.1", port),),
            WallClock(),
            WallClock().unix,
            (47.39, 8.54, 488.0),
            sysids=(5, 5),
        )
        try:
            with pytest.raises(ConfigError, match="both have system id 5"):
                await fl.open(Inbox(), LIMITS, lambda *a: None, lambda *a: None)
        finally:
            fl.close()

    asyncio.run(main())
    with pytest.raises(ConfigError, match="one URL for the whole fleet"):
        FleetLinks((1, 2, 3), (("udpin", "h", 1),) * 2, WallClock(), WallClock().unix, (0, 0, 0))


# --- vehicle_sim on one socket -------------------------------------------------------------


@pytest.mark.timeout(60)
def test_vehicle_sim_one_socket_answers_by_target_system():
    port = free_port_block(1)
    sc = section4()

    async def main():
        clock = SimClock(sc.dt, speed=1.0)
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", port))
        gcs.setblocking(False)
        server = SitlServer(
            SitlEngine(FleetConfig.from_scenario(sc), clock),
            target=("127.0.0.1", port),
            shared=True,
        )
        task = asyncio.create_task(server.run())
        await asyncio.sleep(0.5)
        assert len(set(server.endpoints)) == 1
        src = set()
        sysids = set()
        for _ in range(200):
            try:
                data, addr = gcs.recvfrom(4096)
            except BlockingIOError:
                await asyncio.sleep(0.01)
                continue
            src.add(addr)
            sysids |= {m.src_system for m in Decoder().decode(data)}
        assert len(src) == 1 and sysids == {1, 2, 3, 4, 5, 6}  # the fleet from one socket
        enc = Encoder(255, 190)
        to = next(iter(src))
        gcs.sendto(enc.encode(CommandLong(target_system=4, target_component=1, command=520)), to)
        gcs.sendto(enc.encode(Timesync(tc1=0, ts1=123)), to)  # no target: every vehicle
        gcs.sendto(Encoder(255, 190).encode(CommandLong(target_system=99, command=520)), to)
        acks, answers = set(), set()
        for _ in range(300):
            try:
                data = gcs.recv(4096)
            except BlockingIOError:
                await asyncio.sleep(0.01)
                continue
            for m in Decoder().decode(data):
                if type(m).__name__ == "CommandAck":
                    acks.add(m.src_system)
                if isinstance(m, Timesync) and m.ts1 == 123:
                    answers.add(m.src_system)
        server.stop()
        await task
        gcs.close()
        assert acks == {4}
        assert answers == {1, 2, 3, 4, 5, 6}
        assert server.stats().rejected["foreign"] == 1

    asyncio.run(main())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 700), max_size=40), st.integers(280, 1400))
def test_pack_spans_cut_whole_datagrams_in_order_under_the_bound(sizes, limit):
    off = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    spans = pack_spans(off, limit)
    want, start, size = [], 0, 0  # greedy, one datagram at a time
    for k, n in enumerate(sizes):
        if size and size + n > limit:
            want.append((start, int(off[k])))
            start, size = int(off[k]), 0
        size += n
    if sizes:
        want.append((start, int(off[-1])))
    assert spans == want
    assert all(b - a <= limit or np.isin([a, b], off).all() for a, b in spans)


@pytest.mark.timeout(60)
def test_vehicle_sim_packs_the_fleets_frames_and_pymavlink_reads_them():
    """--pack: datagrams of several vehicles' frames, none over the bound, each vehicle's
    datagram whole; pymavlink's own parser reads every frame of them."""
    from pymavlink.dialects.v20 import common as mavlink

    port = free_port_block(1)
    sc = section4()

    async def main():
        clock = SimClock(sc.dt, speed=1.0)
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", port))
        gcs.setblocking(False)
        server = SitlServer(
            SitlEngine(FleetConfig.from_scenario(sc), clock),
            target=("127.0.0.1", port),
            shared=True,
            pack_bytes=300,
        )
        task = asyncio.create_task(server.run())
        got: list[bytes] = []
        try:
            async with asyncio.timeout(20):
                while len(got) < 150:
                    try:
                        got.append(gcs.recv(65536))
                    except BlockingIOError:
                        await asyncio.sleep(0.01)
        finally:
            server.stop()
            await task
            gcs.close()
        return got

    got = asyncio.run(main())
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    several = 0
    for data in got:
        ours = Decoder().decode(data)
        theirs = parser.parse_buffer(data) or []
        assert ours and all(m.get_type() != "BAD_DATA" for m in theirs)
        assert [(m.get_msgId(), m.get_srcSystem(), m.get_seq()) for m in theirs] == [
            (m.msg_id, m.src_system, m.packet_seq) for m in ours
        ]
        systems = {m.src_system for m in ours}
        assert len(data) <= 300 or len(systems) == 1  # a longer one: one vehicle's, alone
        several += len(systems) > 1
    assert several > len(got) // 2  # most datagrams carry several vehicles
    assert parser.total_receive_errors == 0


# --- a whole flight on one port ------------------------------------------------------------


@pytest.mark.timeout(180)
def test_a_fleet_on_one_port_flies_and_a_stranger_is_counted_not_flown():
    sc = with_overrides(near_formation(section4()), duration=8.0)
    port = free_port_block(1)

    async def main():
        clock = SimClock(sc.dt, speed=2.0)
        server = SitlServer(
            SitlEngine(FleetConfig.from_scenario(sc), clock),
            target=("127.0.0.1", port),
            shared=True,
        )
        svc = FormationService(
            sc,
            ServiceOptions(vehicles=(f"udpin://127.0.0.1:{port}",), connect_timeout=30),
            clock,
        )
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        async def inject():
            enc = Encoder(42, 1)
            while True:
                stranger.sendto(
                    enc.encode(LocalPositionNed(time_boot_ms=1, x=5e5)), ("127.0.0.1", port)
                )
                await clock.sleep(0.1)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run())
            inj = tg.create_task(inject())
            try:
                res = await svc.run()
            finally:
                server.stop()
                inj.cancel()
        stranger.close()
        return res

    res = asyncio.run(main())
    ex = res.extra
    assert len(ex["shared_ports"]) == 1
    shared = ex["shared_ports"][0]
    assert shared["vehicles"] == 6 and shared["foreign_frames"] > 10
    assert set(shared["foreign_by_sysid"]) == {42}
    assert all(lk["position_samples"] > 100 for lk in ex["links"])
    assert ex["telemetry_rejected"] == {}
    assert res.summary()["formation_error_m"] < 0.5 * res.formation_error.max()


@pytest.mark.timeout(120)
def test_a_packed_fleet_flies_on_one_port():
    """vehicle_sim --pack against the service over loopback: the packed datagrams are cut
    by system id on the batched path, every vehicle flies, nothing is refused."""
    sc = with_overrides(near_formation(section4()), duration=6.0)
    port = free_port_block(1)

    async def main():
        clock = SimClock(sc.dt, speed=2.0)
        server = SitlServer(
            SitlEngine(FleetConfig.from_scenario(sc), clock),
            target=("127.0.0.1", port),
            shared=True,
            pack_bytes=1400,
        )
        svc = FormationService(
            sc,
            ServiceOptions(vehicles=(f"udpin://127.0.0.1:{port}",), connect_timeout=30),
            clock,
        )
        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run())
            try:
                res = await svc.run()
            finally:
                server.stop()
        return res, svc.fleet.rx, server.endpoints

    res, rx, _ = asyncio.run(main())
    ex = res.extra
    shared = ex["shared_ports"][0]
    assert shared["foreign_frames"] == 0 and shared["junk_datagrams"] == 0
    assert all(lk["position_samples"] > 100 for lk in ex["links"])
    assert ex["telemetry_rejected"] == {}
    # the fleet's 6 vehicles in few datagrams: cut apart in numpy, mostly on the fast path
    assert rx.packed_datagrams > 100
    assert rx.fast_datagrams > 3 * rx.slow_datagrams
    assert res.summary()["formation_error_m"] < 0.5 * res.formation_error.max()


# --- missions mapped onto several links ----------------------------------------------------


def _links_mission(links: str, vehicles: str) -> str:
    old = GOOD[GOOD.index("fleet:") : GOOD.index("formations:")]
    new = f"fleet:\n  profile: fixed-wing\n{links}  vehicles:\n{vehicles}\n"
    return GOOD.replace(old, new)


V = [
    "    - {id: 1, link: a, position: [20, 66, 50],  speed: 15, heading_deg: 36}",
    "    - {id: 2, link: a, position: [60, 56, 10],  speed: 35, heading_deg: -36}",
    "    - {id: 3, link: b, sysid: 1, position: [10, 96, 40],  speed: 55, heading_deg: 45}",
    "    - {id: 4, link: b, sysid: 2, position: [90, 56, 330], speed: 75, heading_deg: -45}",
    "    - {id: 5, link: b, sysid: 3, position: [43, 86, 350], speed: 65, heading_deg: -20}",
    "    - {id: 6, link: b, sysid: 4, position: [60, 86, 240], speed: 90, heading_deg: 45}",
]
LINKS = "  links:\n    a: udpin://0.0.0.0:14550\n    b: udpout://10.0.0.2:14551\n"


def test_a_mission_maps_its_fleet_onto_links():
    sc = load_mission_text(_links_mission(LINKS, "\n".join(V)), "m.yaml")
    assert sc.vehicle_ids == (1, 2, 3, 4, 5, 6)
    assert sc.sysids == (1, 2, 1, 2, 3, 4)
    assert sc.vehicle_links[:3] == (
        "udpin://0.0.0.0:14550",
        "udpin://0.0.0.0:14550",
        "udpout://10.0.0.2:14551",
    )
    b = link_subset(sc, "b")
    assert b.vehicle_ids == (3, 4, 5, 6) and b.sysids == (1, 2, 3, 4)
    assert np.array_equal(b.initial_state, sc.initial_state[2:])
    assert FleetConfig.from_scenario(b).ids == (1, 2, 3, 4)


def _issue(text: str) -> tuple[str, ...]:
    with pytest.raises(MissionError) as info:
        load_mission_text(text, "m.yaml")
    return info.value.issues


def _line(text: str, needle: str) -> int:
    return text[: text.index(needle)].count("\n") + 1


@pytest.mark.parametrize(
    ("change", "links", "needle", "where", "message"),
    [
        (
            (3, "sysid: 2", "sysid: 1"),
            LINKS,
            "id: 4,",
            "fleet.vehicles[3].sysid",
            "system id 1 is already used on link 'b' by fleet.vehicles[2]",
        ),
        (
            (1, "link: a", "link: c"),
            LINKS,
            "id: 2,",
            "fleet.vehicles[1].link",
            "unknown link 'c'",
        ),
        (
            (0, "id: 1, link: a", "id: 300, link: a"),
            LINKS,
            "id: 300",
            "fleet.vehicles[0].id",
            "vehicle 300 needs a sysid (1..254) on link 'a'",
        ),
        (
            (0, "id: 1, link: a", "id: 300, link: a"),
            "",
            "id: 300",
            "fleet.vehicles[0].id",
            "must be <= 255, got 300",
        ),
        (
            (0, "", ""),
            "  links:\n    a: udpin://0.0.0.0:14550\n    b: tcp://x:1\n",
            "b: tcp",
            "fleet.links.b",
            "expected udpin://HOST:PORT or udpout://HOST:PORT",
        ),
    ],
)
def test_link_mapping_errors_name_the_file_line_and_key(change, links, needle, where, message):
    rows = list(V)
    k, old, new = change
    rows[k] = rows[k].replace(old, new) if old else rows[k]
    if not links:  # one link: no link names, no sysids
        for cut in (", link: a", ", link: b", *(f", sysid: {j}" for j in (1, 2, 3, 4))):
            rows = [r.replace(cut, "") for r in rows]
    text = _links_mission(links, "\n".join(rows))
    issues = _issue(text)
    want = f"m.yaml:{_line(text, needle)}: {where}: {message}"
    assert any(i.startswith(want) for i in issues), (want, issues)


def test_a_fleet_above_255_vehicles_loads_over_two_links(tmp_path: Path):
    from gcs.mission.synthetic import synthetic, to_mission_yaml

    sc = synthetic(300, "ring", duration=2.0, dt=0.02)
    text = to_mission_yaml(sc)
    # map vehicles 1..254 onto link a, the rest onto link b with their own sysids
    out = []
    for line in text.splitlines():
        out.append(line)
        if line.startswith("  profile:"):
            out += ["  links:", "    a: udpin://0.0.0.0:14550", "    b: udpin://0.0.0.0:14551"]
    text = "\n".join(out)
    for vid in range(300, 0, -1):
        link = "a" if vid <= 254 else "b"
        sysid = f"\n    sysid: {vid - 254}" if vid > 254 else ""
        text = text.replace(f"  - id: {vid}\n", f"  - id: {vid}\n    link: {link}{sysid}\n", 1)
    path = tmp_path / "big.yaml"
    path.write_text(text)
    big = load_mission(path)
    assert big.n == 300 and big.sysids[253:256] == (254, 1, 2)
    assert set(big.vehicle_links) == {"udpin://0.0.0.0:14550", "udpin://0.0.0.0:14551"}
