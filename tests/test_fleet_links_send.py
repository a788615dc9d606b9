"""The setpoints' send path (session 17): the packed datagrams planned for every address
group in one pass (:func:`gcs.service.fleet_links.pack_plan`, sent with
:meth:`protocol.udp.UdpEndpoint.send_spans`) are byte for byte those of the old path (one
numpy pass and one ``send_to`` per datagram for each group in turn, kept here verbatim),
on real loopback sockets, through :meth:`FleetLinks.send_setpoints`."""

from __future__ import annotations

import asyncio
import itertools
import socket

import numpy as np
import pytest
from network_helpers import free_port_block, section4

from gcs.service.fleet_links import PACK_BYTES, FleetLinks, pack_plan
from protocol.clock import WallClock
from protocol.codec import Encoder
from protocol.messages import Heartbeat
from protocol.udp import Inbox


def old_send_packed(self, batch, key, dests) -> None:
    """FleetLinks._send_packed before session 17, verbatim."""
    data, lens = batch.data, batch.length.astype(np.int64)
    cols = np.arange(data.shape[1])
    have = np.flatnonzero(key >= 0)
    order = have[np.argsort(key[have], kind="stable")]
    ks = key[order]
    firsts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    for a, b in zip(firsts.tolist(), np.r_[firsts[1:], ks.size].tolist(), strict=True):
        sel = order[a:b]
        ln = lens[sel]
        packed = data[sel][cols < ln[:, None]].tobytes()  # the frames back to back
        ends = np.cumsum(ln)
        starts = ends - ln
        cut = np.flatnonzero(np.diff(starts // PACK_BYTES, prepend=-1))
        bounds = np.r_[starts[cut], ends[-1]].tolist()
        ep, addr = dests[int(ks[a])]
        for x, y in itertools.pairwise(bounds):
            ep.send_to(packed[x:y], addr)


def old_plan(data, length, key):
    """The datagrams (group, bytes) :func:`old_send_packed` sends, in order."""
    sent = []

    class Ep:
        def send_to(self, d, addr):
            sent.append((addr, d))

    if not (key >= 0).any():
        return sent  # (its caller calls it only with some frame in a group)
    groups = int(key.max()) + 1
    old_send_packed(None, _Batch(data, length), key, [(Ep(), g) for g in range(groups)])
    return sent


class _Batch:
    def __init__(self, data, length):
        self.data, self.length = data, length


def _jits():
    try:
        from protocol import encodejit
    except ImportError:  # numba not installed: the numpy plan alone
        return [None]
    return [None, encodejit]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("jit", _jits(), ids=lambda j: "numpy" if j is None else "numba")
def test_the_pack_plan_cuts_the_same_datagrams_as_the_group_by_group_path(jit):
    """Random batches (frame lengths 12..W, up to 6 groups interleaved, frames with no
    group, groups with no frame, runs long enough to cross PACK_BYTES several times): the
    same datagrams, in the same order, to the same groups, with numpy and with the
    compiled plan (:func:`protocol.encodejit.pack_groups`)."""
    rng = np.random.default_rng(17)
    for case in range(300):
        m = int(rng.integers(1, 400))
        w = int(rng.integers(20, 80))
        data = rng.integers(0, 256, size=(m, w), dtype=np.uint8)
        length = rng.integers(12, w + 1, size=m).astype(np.int64)
        groups = int(rng.integers(1, 7))
        key = rng.integers(-1 if case % 3 else 0, groups, size=m).astype(np.int64)
        if case % 5 == 0:
            key = np.sort(key)  # groups in runs, as a fleet's links
        if case % 7 == 0:
            key[key == 1] = 2  # group 1 empty
        packed, starts, ends, group = pack_plan(data, length, key, jit)
        got = [(g, packed[x:y]) for g, x, y in zip(group, starts, ends, strict=True)]
        assert got == old_plan(data, length, key)
        assert all(isinstance(g, int) for g in group)
    # no frame with a group: nothing to send
    data = np.zeros((3, 40), dtype=np.uint8)
    assert pack_plan(data, np.full(3, 30), np.full(3, -1), jit) == (b"", [], [], [])
    assert old_plan(data, np.full(3, 30), np.full(3, -1)) == []


def _hb(sysid: int) -> bytes:
    return Encoder(sysid, 1).encode(Heartbeat(type=1, autopilot=12, base_mode=1))


def _recv_all(sock) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65536))
        except BlockingIOError:
            return out


@pytest.mark.timeout(60)
@pytest.mark.parametrize("jit", _jits(), ids=lambda j: "numpy" if j is None else "numba")
def test_send_setpoints_sends_the_same_datagrams_as_the_old_path_over_udp(jit):
    """Two shared ports (120 vehicles behind one router address, 50 and 1 behind two
    addresses of the other port) and one link of its own: every router receives the
    same datagrams, byte for byte, from the new and the old send path, ticks with every
    vehicle and with random subsets; the endpoints count the same datagrams and bytes.
    With numba the encode and the plan are compiled (the service's warm-up,
    :meth:`FleetLinks.compile_setpoints`), in both paths."""
    base = free_port_block(3)
    ids = tuple(range(1, 173))
    urls = (
        (("udpin", "127.0.0.1", base),) * 120
        + (("udpin", "127.0.0.1", base + 1),) * 51
        + (("udpin", "127.0.0.1", base + 2),)
    )
    sysids = tuple(range(1, 121)) + tuple(range(1, 52)) + (1,)

    async def main():
        inbox = Inbox(4096)
        fl = FleetLinks(
            ids, urls, WallClock(), WallClock().unix, (47.39, 8.54, 488.0), sysids=sysids
        )
        await fl.open(inbox, section4().limits, lambda *a: None, lambda *a: None)
        if jit is not None:
            assert fl.compile_setpoints()
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
        try:
            for s in socks:
                s.bind(("127.0.0.1", 0))
                s.setblocking(False)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            r0, r1, r1b, solo = socks
            for a in range(0, 120, 30):
                r0.sendto(b"".join(_hb(k) for k in range(a + 1, a + 31)), ("127.0.0.1", base))
            r1.sendto(b"".join(_hb(k) for k in range(1, 51)), ("127.0.0.1", base + 1))
            r1b.sendto(_hb(51), ("127.0.0.1", base + 1))
            solo.sendto(_hb(1), ("127.0.0.1", base + 2))
            loop = asyncio.get_running_loop()
            end = loop.time() + 5.0
            while loop.time() < end and any(lk.peer is None for lk in fl.links):
                try:
                    async with asyncio.timeout(0.2):
                        fl.dispatch(await inbox.get())
                except TimeoutError:
                    pass
            assert all(lk.peer is not None for lk in fl.links)
            n = len(ids)
            rng = np.random.default_rng(3)
            new_packed = fl._send_packed
            for k in range(12):
                refs = rng.normal(size=(n, 3)) * 5.0
                idx = np.arange(n) if k % 3 == 0 else np.flatnonzero(rng.random(n) < 0.6)
                home = rng.normal(size=n)
                got = {}
                for name, fn in (("new", new_packed), ("old", old_send_packed.__get__(fl))):
                    fl._send_packed = fn
                    fl.encoder.seq = 7 * k  # the same sequence numbers for both
                    before = [(ep.stats.tx_datagrams, ep.stats.tx_bytes) for ep in fl.endpoints]
                    fl.send_setpoints(20.0 + k * 0.02, refs, idx, home)
                    after = [(ep.stats.tx_datagrams, ep.stats.tx_bytes) for ep in fl.endpoints]
                    await asyncio.sleep(0.02)
                    got[name] = (
                        [_recv_all(s) for s in socks],
                        [(a[0] - b[0], a[1] - b[1]) for a, b in zip(after, before, strict=True)],
                    )
                assert got["new"] == got["old"]
                dgs, counts = got["new"]
                assert sum(len(d) for d in dgs) == sum(c[0] for c in counts)
                assert len(dgs[0]) > 1 and all(len(x) <= PACK_BYTES + 100 for x in dgs[0])
        finally:
            for s in socks:
                s.close()
            fl.close()

    asyncio.run(main())
