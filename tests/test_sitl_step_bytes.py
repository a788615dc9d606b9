"""The fleet's bytes and states pinned: a fleet fed the service's packed setpoints (and a
few commands) for a hundred-odd steps sends, datagram for datagram, what the code sent
before the send-side work of session 14 (vectorised telemetry encode and packing), and
its states follow the same trajectory, bit for bit.

The digests were recorded from the tree before that work (commit f0d2c32, numpy 2.4,
x86-64, with this file and ``SitlEngine``'s ``kernels`` argument, which that tree does
not have, dropped). They hash every datagram each link's endpoint was asked to send, in
order, and after every step the fleet's state, setpoints, sequence numbers, receive
counters, refusals, the endpoints' peers and each vehicle's budget peers, and at the end
every vehicle's decoder counters; a change of any byte or bit of any of them changes the
digest. numpy's arctan2 differs between kinds of x86-64 machine (``tests/platform_math.py``),
so the digests are kept per kind. Should a numpy or libm upgrade, or another kind of
machine, change the last bit of a transcendental function, re-record the digests from that
commit's tree with the new library (``python tests/test_sitl_step_bytes.py`` there, with
this file's ``kernels`` argument dropped), never from the changed code.
"""

from __future__ import annotations

import asyncio
import hashlib
import itertools
from dataclasses import replace

import numpy as np
import pytest

from gcs.mission.synthetic import synthetic
from gcs.service.fleet_links import px4_setpoint_fields
from protocol.codec import BatchEncoder, Encoder
from protocol.enums import MavCmd, MavModeFlag
from protocol.messages import CommandLong
from protocol.px4 import Px4Mode
from protocol.udp import Datagram
from tests.platform_math import platform
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.profiles import MULTICOPTER
from vehicle_sim.server import SitlServer

GCS = ("127.0.0.1", 14550)
DT = 0.02


class _Ep:
    """The part of :class:`protocol.udp.UdpEndpoint` the server uses, logging sends."""

    def __init__(self) -> None:
        self.peers: dict[tuple[str, int], int] = {}
        self.sent: list[bytes] = []

    def add_peer(self, addr: tuple[str, int]) -> bool:
        self.peers[addr] = 1
        return True

    def destinations(self) -> tuple[tuple[str, int], ...]:
        return tuple(self.peers)

    def send(self, data: bytes) -> None:
        self.sent.append(bytes(data))

    def send_to(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sent.append(b"to" + bytes(data))

    def send_many(self, datagrams) -> None:
        for d in datagrams:
            self.send(d)


def _setpoints(enc: BatchEncoder, rows: int, step: int, link: int) -> list[bytes]:
    """The service's packed setpoints for vehicles 1..rows of one link (as
    ``bench_service.py`` sends them), the velocity turning with the step and the link."""
    refs = np.zeros((rows, 3))
    ang = 0.05 * step + 0.3 * link + 0.01 * np.arange(rows)
    refs[:, 0] = 6.0 * np.cos(ang)
    refs[:, 1] = 6.0 * np.sin(ang)
    refs[:, 2] = 60.0 + (np.arange(rows) % 7)
    idx = np.arange(rows)
    fields = px4_setpoint_fields(step * DT, idx + 1, refs, idx, 0.02 * idx, None, climb_rate=False)
    batch = enc.encode(fields, system=255, component=190, seq=(idx + step) & 0xFF)
    lens = batch.length.astype(np.int64)
    cols = np.arange(batch.data.shape[1])
    packed = batch.data[cols < lens[:, None]].tobytes()
    ends = np.cumsum(lens)
    starts = ends - lens
    cut = np.flatnonzero(np.diff(starts // 1400, prepend=-1))
    bounds = [*starts[cut].tolist(), int(ends[-1])]
    return [packed[a:b] for a, b in itertools.pairwise(bounds)]


def _command(target: int, command: MavCmd, *params: float) -> CommandLong:
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    return CommandLong(
        target_system=target,
        target_component=1,
        command=int(command),
        param1=p[0],
        param2=p[1],
        param3=p[2],
        param4=p[3],
        param5=p[4],
        param6=p[5],
        param7=p[6],
        confirmation=0,
    )


def _commands(step: int, rows: int) -> list[CommandLong]:
    """Commands some steps carry: OFFBOARD for every vehicle, stream rates changed for a
    few (so the streams run several intervals at once)."""
    main, _ = Px4Mode.OFFBOARD.value
    mode = (float(MavModeFlag.CUSTOM_MODE_ENABLED), float(main))
    if step == 1:
        return [_command(s, MavCmd.DO_SET_MODE, *mode) for s in range(1, rows + 1)]
    if step == 4:
        return [
            _command(3, MavCmd.SET_MESSAGE_INTERVAL, 33, 100_000.0),  # GLOBAL_POSITION_INT
            _command(7, MavCmd.SET_MESSAGE_INTERVAL, 30, -1.0),  # ATTITUDE off
            _command(11, MavCmd.SET_MESSAGE_INTERVAL, 0, 60_000.0),  # HEARTBEAT
            _command(12, MavCmd.SET_MESSAGE_INTERVAL, 74, 40_000.0),  # VFR_HUD on
        ]
    if step == 60:
        return [_command(7, MavCmd.SET_MESSAGE_INTERVAL, 30, 0.0)]  # ATTITUDE back
    return []


def _fly(
    eng: SitlEngine, srv: SitlServer, eps: list[_Ep], spans, steps: int, own: bool = False
) -> str:
    """``own``: each link's traffic from a sender of its own (as the service's one port
    per link sends it), else all from one."""
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    cmd = Encoder(255, 190)
    h = hashlib.sha256()
    f = eng.fleet
    for s in range(steps):
        batch = []
        for c, (a, b) in enumerate(spans):
            src = (GCS[0], GCS[1] + c) if own else GCS
            batch += [Datagram(c, d, src) for d in _setpoints(enc, b - a, s, c)]
            batch += [Datagram(c, cmd.encode(m), src) for m in _commands(s, b - a)]
        asyncio.run(srv.handle_batch(batch))
        srv.send_step(eng.step())
        for ep in eps:
            h.update(len(ep.sent).to_bytes(4, "little"))
            for d in ep.sent:
                h.update(len(d).to_bytes(4, "little") + d)
            ep.sent.clear()
        rej = eng.rejections.counts
        for arr in (
            f.state,
            f.yaw,
            f.mode,
            f.sp_pos,
            f.sp_vel,
            f.sp_time,
            eng.seq,
            eng.counts,
            rej,
        ):
            h.update(np.ascontiguousarray(arr).tobytes())
        h.update(repr([sorted(ep.peers) for ep in eps]).encode())
        if eng.budget is not None:
            h.update(bytes(min(eng.budget.peers(k), 255) for k in range(eng.n)))
    h.update(repr([d.counters.as_dict() for d in eng.decoders]).encode())  # the totals
    return h.hexdigest()


def _links_fleet(n: int, per_link: int, pack: int | None, kernels: str, own: bool = False) -> str:
    """``own``: each link's traffic from its own sender, under a byte budget that refuses
    some of it (so which sender each frame is charged to shows)."""
    """The fleet of ``bench_fleet_step.py`` (the synthetic ring, links of ``per_link``),
    every stream on, 110 steps (past the 1 Hz streams' interval of 50)."""
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    links = tuple(k // per_link for k in range(n))
    sc = replace(
        sc,
        vehicle_ids=tuple(range(1, n + 1)),
        vehicle_sysids=tuple(k % per_link + 1 for k in range(n)),
    )
    rates = {"LOCAL_POSITION_NED": 50.0, "ATTITUDE_QUATERNION": 10.0, "VFR_HUD": 5.0}
    budget = (
        RxBudget(bytes_per_s=2_000.0, bytes_burst=1_400.0, max_datagram=1_400)
        if own
        else RxBudget()
    )
    cfg = FleetConfig.from_scenario(sc, rates_hz=rates, links=links, rx_budget=budget)
    eng = SitlEngine(cfg, kernels=kernels)
    assert (eng.telemetry.encode_jit is None) == (kernels == "numpy")
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, pack_bytes=pack)
    eps = [_Ep() for _ in cfg.link_spans]
    srv.endpoints = [eps[c] for c, (a, b) in enumerate(cfg.link_spans) for _ in range(a, b)]  # type: ignore[misc]
    return _fly(eng, srv, eps, cfg.link_spans, 110, own)


def _landed_multicopters(kernels: str) -> str:
    """Multicopters landed at their homes, one link, one datagram per vehicle (unpacked)."""
    cfg = FleetConfig(count=70, profile=MULTICOPTER, dt=DT)
    eng = SitlEngine(cfg, kernels=kernels)
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True)
    ep = _Ep()
    srv.endpoints = [ep] * 70  # type: ignore[list-item]
    return _fly(eng, srv, [ep], cfg.link_spans, 60)


RECORDED = {
    # numpy's arctan2 is libm's (AVX2 and older x86-64; the digests as first recorded)
    "libm-atan2": {
        "links-300-packed": "5003fad00254b1d75a6783a83aa1fb3346373835d1a91344442297420eab6554",
        "links-300-own-senders": "af64850f22deab75e0b45a7f7c98da238ef82b71cbb370e51d98b7884cf331a6",
        "links-300-unpacked": "0689faaf3e7db86402e0c31a7621958d1eb178c9e70c20c675470327c5a5b3b5",
        "one-link-200-packed": "3a72c6ebd65f652a150b5a7568d1da855feeb671dc24a3cb0f35f69b761b9817",
        "multicopters-landed": "5d1b1b72e4b70e3a8aea359e4e191dd28c61cffb051adec64319e5aa9cacdf25",
    },
    # numpy's AVX-512 arctan2 (x86-64-v4 CPUs): recorded from f0d2c32's tree on such a
    # machine (session 16); the landed multicopters take no arctan2 that differs
    "avx512-atan2": {
        "links-300-packed": "7a4c9e210aa652c2190a962c02d15d5ba2098efa4cd1614023c2b82068d48c81",
        "links-300-own-senders": "0d2b7cab6a1a511fe0eb0bc4f5dfb50d04b207dfd6a222ac1afc2b929579b263",
        "links-300-unpacked": "d4d4114122f6db633837b401f0fdd1d193ae69f859f109dd8529dbe53224ae4d",
        "one-link-200-packed": "e847ffa1b7f850f79fcd2980d50ff776e3e44d5933c17fc63aa6aa29f00d4d69",
        "multicopters-landed": "5d1b1b72e4b70e3a8aea359e4e191dd28c61cffb051adec64319e5aa9cacdf25",
    },
}
CASES = sorted(RECORDED["libm-atan2"])


def _digest(case: str, kernels: str = "numpy") -> str:
    if case == "links-300-packed":
        return _links_fleet(300, 150, 1400, kernels)
    if case == "links-300-unpacked":
        return _links_fleet(300, 150, None, kernels)
    if case == "links-300-own-senders":
        return _links_fleet(300, 150, 1400, kernels, own=True)
    if case == "one-link-200-packed":
        return _links_fleet(200, 200, 1400, kernels)
    return _landed_multicopters(kernels)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("kernels", ["numpy", "numba"])
def test_the_fleet_sends_and_flies_as_before(case: str, kernels: str) -> None:
    """numpy: the telemetry encoded stream by stream; numba: by protocol.encodejit."""
    if kernels == "numba":
        pytest.importorskip("numba")
    assert _digest(case, kernels) == RECORDED[platform()][case]


def test_each_kind_of_machine_pins_every_case() -> None:
    assert all(sorted(d) == CASES for d in RECORDED.values())
    assert platform() in RECORDED


if __name__ == "__main__":  # re-record (only from the tree the digests pin)
    print(f'    "{platform()}": {{')
    for case in CASES:
        print(f'        "{case}": "{_digest(case)}",')
    print("    },")
