"""Several MAVLink links in one vehicle_sim process (``FleetConfig.links``, ``--per-link``)
against one process per link, the layout it replaces: each link's vehicles are flown and
answered as a fleet of their own would be (the same datagrams out, byte for byte, packed
or not; the same counters, refusals, setpoints, peers and replies), system ids repeat
across links and are demultiplexed per link, and hostile input on one link leaves the
other link exactly as clean traffic alone would."""

from __future__ import annotations

import asyncio
import random

import numpy as np
import pytest

from protocol.udp import Datagram
from tests.sitl_helpers import free_port_block
from tests.test_sitl_rxbatch import FakeEndpoint, _frames, _hostile_step, _packed, _sp
from vehicle_sim import cli
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import ConfigError, FleetConfig, SitlEngine
from vehicle_sim.profiles import FIXED_WING
from vehicle_sim.server import SitlServer

M = 140
"""Vehicles per link: above telemetry.BATCH (64), so the streams' phases spread a link
over groups, which must be those of a fleet of M (not of the whole fleet)."""
GCS = ("127.0.0.1", 14550)


class _Ep(FakeEndpoint):
    def send_many(self, datagrams) -> None:
        for d in datagrams:
            self.send(d)


def _states(n: int) -> np.ndarray:
    state = np.zeros((n, 6))
    state[:, 0] = 20.0 * np.arange(n)
    state[:, 1] = 7.0 * (np.arange(n) % 5)
    state[:, 2] = 50.0
    state[:, 3] = 15.0
    return state


def _servers(links: int, pack: int | None, budget: RxBudget | None) -> tuple[list, list]:
    """(one process per link, one process for all): each as (engine, server, [endpoint
    per link]) lists."""
    state = _states(M * links)
    ref = []
    for c in range(links):
        cfg = FleetConfig(
            count=M,
            profile=FIXED_WING,
            dt=0.02,
            initial_state=state[c * M : (c + 1) * M],
            rx_budget=budget,
        )
        eng = SitlEngine(cfg)
        srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, pack_bytes=pack)
        ep = _Ep()
        srv.endpoints = [ep] * M  # type: ignore[list-item]
        ref.append((eng, srv, [ep]))
    cfg = FleetConfig(
        count=M * links,
        profile=FIXED_WING,
        dt=0.02,
        initial_state=state,
        rx_budget=budget,
        links=tuple(k // M for k in range(M * links)),
    )
    eng = SitlEngine(cfg)
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, pack_bytes=pack)
    eps = [_Ep() for _ in range(links)]
    srv.endpoints = [eps[k // M] for k in range(M * links)]  # type: ignore[misc]
    return ref, [(eng, srv, eps)]


def _link_state(eng: SitlEngine, ep: _Ep, rows: slice) -> dict[str, object]:
    f = eng.fleet
    ks = range(eng.n)[rows]
    return {
        "state": f.state[rows].tolist(),
        "sp_kind": f.sp_kind[rows].tolist(),
        "sp_pos": f.sp_pos[rows].tolist(),
        "sp_vel": f.sp_vel[rows].tolist(),
        "sp_time": f.sp_time[rows].tolist(),
        "mode": f.mode[rows].tolist(),
        "counts": eng.counts[rows].tolist(),
        "rejections": eng.rejections.counts[rows].tolist(),
        "decoders": [eng.decoders[k].counters.as_dict() for k in ks],
        "peers": [eng.budget.peers(k) for k in ks] if eng.budget else None,
        "seq": eng.seq[rows].tolist(),
        "sysids": eng.sysids[rows].tolist(),
        "ep_peers": list(ep.peers),
        "ep_refused": ep.refused,
        "sent": ep.sent,
    }


def _fly(
    links: int, traffic, steps: int, pack: int | None, budget: RxBudget | None = None
) -> list[dict]:
    """Feed ``traffic(step, link)`` (a list of batches of (bytes, sender)) to each link of
    both layouts, step and send; assert that every link's state equals its own process's
    after each step; return the per-link states after the last."""
    ref, (one,) = _servers(links, pack, budget if budget is not None else RxBudget())
    for s in range(steps):
        batches = [traffic(s, c) for c in range(links)]
        for c, (_eng, srv, _) in enumerate(ref):
            for b in batches[c]:
                asyncio.run(srv.handle_batch([Datagram(0, d, a) for d, a in b]))
        eng, srv, _ = one
        for j in range(max(len(b) for b in batches)):  # the links' batches interleaved
            mixed = [
                Datagram(c, d, a)
                for c in range(links)
                if j < len(batches[c])
                for d, a in batches[c][j]
            ]
            asyncio.run(srv.handle_batch(mixed))
        for eng, srv, _ in [*ref, one]:
            srv.send_step(eng.step())
        got = [_link_state(one[0], one[2][c], slice(c * M, (c + 1) * M)) for c in range(links)]
        want = [_link_state(e, eps[0], slice(0, M)) for e, _, eps in ref]
        for c in range(links):
            assert got[c] == want[c], f"step {s}, link {c}"
    assert one[1].foreign == sum(srv.foreign for _, srv, _ in ref)
    return got


def _setpoints(step: int, link: int) -> list[tuple[bytes, tuple[str, int]]]:
    # the same system ids on every link, different setpoints: each link's own vehicles
    msgs = [_sp(s, t_ms=20 * step, vx=1.0 + s / 10 + 5 * link) for s in range(1, M + 1)]
    return [(d, GCS) for d in _packed(_frames(msgs, seq0=step * M))]


@pytest.mark.parametrize("pack", [None, 1400])
def test_two_links_in_one_process_fly_as_two_processes(pack: int | None) -> None:
    st = _fly(2, lambda s, c: [_setpoints(s, c)], 60, pack)
    for c in range(2):
        vel = np.array(st[c]["sp_vel"])  # ENU: north is vx
        np.testing.assert_allclose(vel[:, 1], 1.0 + np.arange(1, M + 1) / 10 + 5 * c)
        assert st[c]["sysids"] == list(range(1, M + 1))
        assert st[c]["sent"]
    # the streams' phases are a link's: 1 Hz HEARTBEATs from M vehicles over the second
    frames = [f for d, _ in st[1]["sent"] for f in _split(d)]
    assert {f[5] for f in frames} == set(range(1, M + 1))
    hb = [f for f in frames if f[7:10] == bytes(3)]
    assert len(hb) == M  # each vehicle's one HEARTBEAT in 60 steps of 0.02 s


def test_hostile_frames_on_one_link_leave_the_other_as_clean_traffic_alone() -> None:
    rng = random.Random(3)
    pool = _hostile_step(0)[0]

    def traffic(s: int, c: int):
        clean = _setpoints(s, c)
        if c == 1:
            return [clean]
        dgs = [*clean, *rng.sample(pool, 6)]
        rng.shuffle(dgs)
        return [dgs[: len(dgs) // 2], dgs[len(dgs) // 2 :]]

    st = _fly(2, traffic, 12, 1400)
    assert sum(map(sum, st[0]["rejections"])) + sum(map(sum, st[0]["counts"])) > 0
    assert not any(map(any, st[1]["rejections"]))
    assert not any(map(any, st[1]["counts"]))


def test_three_links_a_backlog_and_a_tight_budget() -> None:
    tight = RxBudget(
        messages_per_s=60.0, messages_burst=3.0, bytes_per_s=3000.0, bytes_burst=8192.0
    )
    st = _fly(3, lambda s, c: [_setpoints(s, c) + _setpoints(s + 50, c)], 8, None, tight)
    assert all(st[c]["sent"] for c in range(3))  # the refusals' STATUSTEXTs among them
    assert all(sum(map(sum, st[c]["rejections"])) > 0 for c in range(3))


def test_links_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        FleetConfig(count=4, profile=FIXED_WING, links=(0, 1, 0, 1))  # not in blocks
    with pytest.raises(ConfigError):
        FleetConfig(count=4, profile=FIXED_WING, links=(0, 0, 1, 1), sysids=(1, 1, 2, 3))
    cfg = FleetConfig(count=5, profile=FIXED_WING, links=(0, 0, 0, 1, 1), sysids=(1, 2, 3, 1, 2))
    assert cfg.link_spans == ((0, 3), (3, 5))
    assert FleetConfig(count=5, profile=FIXED_WING, links=(0, 0, 0, 1, 1)).ids == (1, 2, 3, 1, 2)


def test_per_link_over_udp_sends_each_link_to_its_port_and_answers_per_link() -> None:
    """``--per-link 3`` with 6 vehicles on real loopback UDP: link c's vehicles (system ids
    1..3 each) stream to PORT+c, and a command to system 2 sent on link 1 reaches link 1's
    vehicle 2 alone (its COMMAND_ACK comes back on that link only)."""
    from protocol.codec import Encoder
    from protocol.enums import MavCmd
    from protocol.messages import CommandLong

    async def main() -> None:
        base = free_port_block(2)
        args = cli.build_parser().parse_args(
            ["--count", "6", "--per-link", "3", "--target", f"udpout://127.0.0.1:{base}", "--pack"]
        )
        cfg = cli.config_from_args(args)
        target, listen, shared = cli.endpoints_from_args(args)
        from protocol.clock import SimClock

        eng = SitlEngine(cfg, SimClock(cfg.dt, speed=2.0))
        srv = SitlServer(eng, target=target, listen=listen, shared=shared, pack_bytes=args.pack)
        loop = asyncio.get_running_loop()
        got: list[list[tuple[bytes, tuple]]] = [[], []]
        both = asyncio.Event()  # each link has streamed

        class P(asyncio.DatagramProtocol):
            def __init__(self, c: int) -> None:
                self.c = c

            def datagram_received(self, data, addr) -> None:
                got[self.c].append((data, addr))
                if got[0] and got[1]:
                    both.set()

        trs = [
            (
                await loop.create_datagram_endpoint(
                    lambda c=c: P(c), local_addr=("127.0.0.1", base + c)
                )
            )[0]
            for c in range(2)
        ]
        try:
            async with asyncio.timeout(20), asyncio.TaskGroup() as tg:
                task = tg.create_task(srv.run())
                await both.wait()
                cmd = Encoder(255, 190).encode(
                    CommandLong(
                        target_system=2,
                        target_component=1,
                        command=int(MavCmd.REQUEST_MESSAGE),
                        param1=242.0,
                    )
                )
                trs[1].sendto(cmd, got[1][0][1])
                await asyncio.sleep(1.0)
                srv.stop()
                await task
        finally:
            for t in trs:
                t.close()
        ids = [set(), set()]
        acks = [[], []]
        for c in range(2):
            for data, _ in got[c]:
                for f in _split(data):
                    ids[c].add(f[5])
                    if f[7] == 77:  # COMMAND_ACK
                        acks[c].append(f[5])
        assert ids == [{1, 2, 3}, {1, 2, 3}]
        assert acks == [[], [2]]
        assert eng.decoders[4].counters.messages == 1  # link 1's vehicle 2
        assert eng.decoders[1].counters.messages == 0  # link 0's vehicle 2: nothing

    asyncio.run(main())


def _split(data: bytes) -> list[bytes]:
    out, i = [], 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    return out
