"""The SITL fleet's batched receive path (one port for the fleet, packed setpoints) against
the per-frame path it replaces: the same counters, refusals, budget charges, stored
setpoints, peers and replies, hostile input included; and the array-backed work budget
against the OrderedDict one it replaced."""

from __future__ import annotations

import asyncio
import math
import random
from collections import OrderedDict
from collections.abc import Hashable

import numpy as np
import pytest

from protocol.codec import Encoder
from protocol.enums import MavCmd, MavFrame, MavModeFlag
from protocol.messages import CommandLong, Heartbeat, SetPositionTargetLocalNed
from protocol.px4 import Px4Mode
from protocol.setpoint import SetpointKind
from protocol.signing import SigningKey
from protocol.udp import Datagram
from vehicle_sim.budget import RxBudget, WorkBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Mode
from vehicle_sim.profiles import FIXED_WING, MULTICOPTER
from vehicle_sim.server import SitlServer, pack_spans

N = 12
GCS = ("127.0.0.1", 14550)
OTHER = ("127.0.0.1", 14551)


class FakeEndpoint:
    """The part of :class:`protocol.udp.UdpEndpoint` the receive path uses: a peer table
    of at most ``cap`` addresses (refusals counted) and a log of what was sent."""

    def __init__(self, cap: int = 8) -> None:
        self.cap = cap
        self.peers: dict[tuple[str, int], int] = {}
        self.refused = 0
        self.sent: list[tuple[bytes, tuple[str, int] | None]] = []

    def add_peer(self, addr: tuple[str, int]) -> bool:
        if addr not in self.peers and len(self.peers) >= self.cap:
            self.refused += 1
            return False
        self.peers[addr] = 1
        return True

    def destinations(self) -> tuple[tuple[str, int], ...]:
        return tuple(self.peers)

    def send(self, data: bytes) -> None:
        self.sent.append((bytes(data), None))

    def send_to(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sent.append((bytes(data), addr))


def _fleet(
    batched: bool, *, budget: RxBudget | None = None, cap: int = 8, **cfg: object
) -> tuple[SitlEngine, SitlServer, FakeEndpoint]:
    state = np.zeros((N, 6))
    state[:, 0] = 20.0 * np.arange(N)
    state[:, 2] = 50.0
    state[:, 3] = 15.0
    config = FleetConfig(
        count=N,
        profile=cfg.pop("profile", FIXED_WING),  # type: ignore[arg-type]
        dt=0.02,
        initial_state=state,
        rx_budget=budget if budget is not None else RxBudget(),
        **cfg,  # type: ignore[arg-type]
    )
    eng = SitlEngine(config)
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, batched_rx=batched)
    ep = FakeEndpoint(cap)
    srv.endpoints = [ep] * N  # type: ignore[list-item]
    return eng, srv, ep


def _sp(target: int, *, t_ms: int = 0, **kw: object) -> SetPositionTargetLocalNed:
    fields: dict[str, object] = {
        "time_boot_ms": t_ms,
        "target_system": target,
        "target_component": 1,
        "coordinate_frame": MavFrame.LOCAL_NED,
        "type_mask": SetpointKind.VELOCITY_ALTITUDE.heading_free_mask,
        "vx": 3.0 + target,
        "vy": -2.0,
        "z": -60.0,
    }
    fields.update(kw)
    return SetPositionTargetLocalNed(**fields)  # type: ignore[arg-type]


def _frames(msgs: list, seq0: int = 0) -> list[bytes]:
    enc = Encoder(255, 190)
    enc.seq = seq0 & 0xFF
    return [enc.encode(m) for m in msgs]


def _packed(frames: list[bytes], limit: int = 1100) -> list[bytes]:
    """Frames back to back in datagrams of at most ``limit`` bytes (as the service packs;
    cut by the fleet's own :func:`vehicle_sim.server.pack_spans`)."""
    data = b"".join(frames)
    offsets = np.cumsum([0, *map(len, frames)])
    return [data[a:b] for a, b in pack_spans(offsets, limit)]


def _state(eng: SitlEngine, srv: SitlServer, ep: FakeEndpoint) -> dict[str, object]:
    f = eng.fleet
    return {
        "sp_kind": f.sp_kind.tolist(),
        "sp_pos": f.sp_pos.tolist(),
        "sp_vel": f.sp_vel.tolist(),
        "sp_time": f.sp_time.tolist(),
        "yaw_target": f.yaw_target.tolist(),
        "mode": f.mode.tolist(),
        "counts": eng.counts.tolist(),
        "rejections": eng.rejections.counts.tolist(),
        "decoders": [d.counters.as_dict() for d in eng.decoders],
        "peers": [eng.budget.peers(k) for k in range(N)] if eng.budget else None,
        "foreign": srv.foreign,
        "ep_peers": list(ep.peers),
        "ep_refused": ep.refused,
        "sent": ep.sent,
        "seq": eng.seq.tolist(),
    }


def _fly(batches_per_step: list[list[list[tuple[bytes, tuple[str, int]]]]], **kw: object) -> dict:
    """Feed both paths the same batches (a list per step, each batch a list of (bytes,
    sender)), stepping the fleets between steps; returns the per-frame path's state after
    each step and asserts the batched path's equals it."""
    ref = _fleet(False, **kw)  # type: ignore[arg-type]
    new = _fleet(True, **kw)  # type: ignore[arg-type]
    out: dict = {}
    for step, batches in enumerate(batches_per_step):
        for fleet in (ref, new):
            for b in batches:
                asyncio.run(fleet[1].handle_batch([Datagram(0, d, a) for d, a in b]))
            fleet[0].step()
        out = _state(*ref)
        assert _state(*new) == out, f"step {step}"
    return out


def _all_setpoints(step: int, addr: tuple[str, int] = GCS) -> list[tuple[bytes, tuple]]:
    return [(d, addr) for d in _packed(_frames([_sp(s, t_ms=20 * step) for s in range(1, N + 1)]))]


def test_clean_packed_setpoints_take_the_batched_path_with_the_same_effects() -> None:
    steps = [[_all_setpoints(s)] for s in range(6)]
    # a backlog: three steps' setpoints in one batch (each vehicle three times in a run)
    steps.append([_all_setpoints(6) + _all_setpoints(7) + _all_setpoints(8)])
    st = _fly(steps)
    assert st["decoders"][0]["messages"] == 9  # type: ignore[index]
    # the setpoints were stored: east -2 (vy), north 3 + sysid (vx), altitude 60 above home
    vel = np.array(st["sp_vel"])
    np.testing.assert_array_equal(vel[:, 0], -2.0)
    np.testing.assert_array_equal(vel[:, 1], 3.0 + np.arange(1, N + 1))
    assert st["ep_peers"] == [GCS]


def test_the_batched_path_is_taken() -> None:
    """The numpy path handles clean packed setpoints itself (the per-frame decode is not
    run for them): a decoder's counters still advance, through the batch."""
    eng, srv, _ep = _fleet(True)
    calls = []
    orig = eng.receive_from

    def counting(k: int, data: bytes, peer: Hashable = None):
        calls.append(k)
        return orig(k, data, peer)

    eng.receive_from = counting  # type: ignore[method-assign]
    for s in range(4):
        asyncio.run(srv.handle_batch([Datagram(0, d, a) for d, a in _all_setpoints(s)]))
        eng.step()
    # the first batch makes GCS a peer of each vehicle's budget frame by frame; then numpy
    assert len(calls) == N
    assert eng.decoders[3].counters.messages == 4


def _hostile_step(step: int) -> list[list[tuple[bytes, tuple]]]:
    good = _frames([_sp(s, t_ms=20 * step) for s in range(1, N + 1)], seq0=step * N)
    bad_crc = bytearray(good[2])
    bad_crc[-1] ^= 0xFF
    odd = _frames(
        [
            _sp(4, vx=math.nan),  # not finite: refused
            _sp(5, vx=1e6),  # implausible: refused
            _sp(6, type_mask=0x123),  # no such kind: refused
            _sp(7, coordinate_frame=MavFrame.BODY_NED),  # rotated frame-by-frame
            _sp(8, target_component=5),  # another component: counted, dropped
            _sp(9, type_mask=SetpointKind.VELOCITY.mask, yaw=1.25, vz=0.5),  # yaw used
            _sp(200),  # not in the fleet: foreign
            _sp(0),  # for every vehicle
        ]
    )
    cmd = _frames(
        [
            CommandLong(
                target_system=10,
                target_component=1,
                command=int(MavCmd.DO_SET_MODE),
                param1=float(MavModeFlag.CUSTOM_MODE_ENABLED),
                param2=float(Px4Mode.OFFBOARD.value[0]),
                param3=float(Px4Mode.OFFBOARD.value[1]),
            )
        ]
    )
    hb = _frames([Heartbeat(type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)])
    clean = [(d, GCS) for d in _packed(good[3:])]
    return [
        [
            (b"".join(good[:2]) + bytes(bad_crc), GCS),  # a bad CRC among good frames
            *clean,
            (good[0] + b"\x00garbage" + good[1], GCS),  # garbage between frames
            (good[0] + good[1][:20], GCS),  # a frame cut short
            (b"".join(odd[:6]), GCS),
            (odd[6] + good[11], GCS),  # a foreign frame packed with a good one
            (odd[7] + good[10], GCS),  # a broadcast setpoint packed with a good one
            (cmd[0] + good[9], GCS),  # a command beside vehicle 10's setpoint
            (good[5] + good[5], GCS),  # one vehicle twice in a datagram
            (hb[0] + good[4], GCS),  # a HEARTBEAT (no target: every vehicle)
            (good[7] + good[8], OTHER),  # another sender
            (b"\xfe\x05garbage", GCS),  # MAVLink 1 start, garbage
            (bytes(300), GCS),
        ]
    ]


def test_hostile_frames_inside_packed_datagrams_are_counted_and_dropped_as_before() -> None:
    st = _fly([_hostile_step(s) for s in range(5)])
    c = st["decoders"]
    assert c[2]["bad_crc"] >= 5  # type: ignore[index]
    assert st["foreign"] >= 5
    assert any(r != [0] * len(r) for r in st["rejections"])  # type: ignore[attr-defined]
    assert st["mode"][9] == Mode.OFFBOARD  # type: ignore[index]
    assert OTHER in st["ep_peers"]  # type: ignore[operator]
    assert st["sent"]  # the command's ACK and the refusals' STATUSTEXTs


def test_a_tight_budget_refuses_the_same_frames_on_both_paths() -> None:
    tight = RxBudget(
        messages_per_s=60.0, messages_burst=3.0, bytes_per_s=3000.0, bytes_burst=8192.0
    )
    steps = [[_all_setpoints(s) + _all_setpoints(s + 100)] for s in range(8)]
    st = _fly(steps, budget=tight)
    kinds = np.array(st["rejections"]).sum(axis=0)
    assert kinds.sum() > 0  # the budget refused some


def test_a_full_peer_table_refuses_as_before() -> None:
    steps = [[_all_setpoints(s, addr=("127.0.0.1", 20000 + s))] for s in range(4)]
    st = _fly(steps, cap=2)
    assert st["ep_refused"] > 0


def test_no_budget_and_mixed_autopilots_and_multicopters() -> None:
    st = _fly(
        [[_all_setpoints(s)] for s in range(3)],
        budget=None,
        profile=MULTICOPTER,
        autopilots=("px4", "ardupilot") * (N // 2),
    )
    assert st["decoders"][1]["messages"] == 3  # type: ignore[index]


def test_a_signed_fleet_takes_every_frame_frame_by_frame() -> None:
    key = SigningKey(bytes(range(32)))
    st = _fly([[_all_setpoints(s)] for s in range(3)], signing_key=key)
    assert st["counts"][0][7] == 3  # type: ignore[index]  # unsigned, refused: 3 each


def test_random_packed_traffic_matches_frame_by_frame() -> None:
    rng = random.Random(7)
    pool = _hostile_step(0)[0]
    steps = []
    for s in range(12):
        dgs = [*_all_setpoints(s), *rng.sample(pool, 5)]
        rng.shuffle(dgs)
        cut = rng.randrange(1, len(dgs))
        steps.append([dgs[:cut], dgs[cut:]])
    _fly(steps)


# --------------------------------------------------------------------------- the budget


class _RefBucket:
    __slots__ = ("bytes", "msgs", "t")

    def __init__(self, msgs: float, nbytes: float, t: float) -> None:
        self.msgs, self.bytes, self.t = msgs, nbytes, t


class RefBudget:
    """The OrderedDict work budget the array one replaced (the reference)."""

    def __init__(self, n: int, cfg: RxBudget) -> None:
        self.config = cfg
        self._peers: list[OrderedDict[Hashable, _RefBucket]] = [OrderedDict() for _ in range(n)]
        f = cfg.vehicle_factor
        self._vehicle = [
            _RefBucket(cfg.messages_burst * f, cfg.bytes_burst * f, 0.0) for _ in range(n)
        ]
        self._started = [False] * n

    def _refill(self, b: _RefBucket, now: float, factor: float) -> None:
        cfg = self.config
        dt = now - b.t
        if dt > 0:
            b.msgs = min(cfg.messages_burst * factor, b.msgs + dt * cfg.messages_per_s * factor)
            b.bytes = min(cfg.bytes_burst * factor, b.bytes + dt * cfg.bytes_per_s * factor)
        b.t = now

    def _buckets(self, k: int, peer: Hashable, now: float) -> tuple[_RefBucket, _RefBucket]:
        cfg = self.config
        peers = self._peers[k]
        b = peers.get(peer)
        if b is None:
            cutoff = now - cfg.peer_expiry
            while peers and next(iter(peers.values())).t < cutoff:
                peers.popitem(last=False)
            if len(peers) >= cfg.max_peers:
                peers.popitem(last=False)
            b = peers[peer] = _RefBucket(cfg.messages_burst, cfg.bytes_burst, now)
        else:
            peers.move_to_end(peer)
            self._refill(b, now, 1.0)
        v = self._vehicle[k]
        if not self._started[k]:
            self._started[k] = True
            v.t = now
        self._refill(v, now, cfg.vehicle_factor)
        return b, v

    def admit_bytes(self, k: int, peer: Hashable, nbytes: int, now: float) -> bool:
        b, v = self._buckets(k, peer, now)
        if b.bytes < nbytes or v.bytes < nbytes:
            return False
        b.bytes -= nbytes
        v.bytes -= nbytes
        return True

    def admit_message(self, k: int, peer: Hashable, now: float) -> bool:
        b, v = self._buckets(k, peer, now)
        if b.msgs < 1.0 or v.msgs < 1.0 or b.bytes <= 0 or v.bytes <= 0:
            return False
        b.msgs -= 1.0
        v.msgs -= 1.0
        return True

    def charge_reply(self, k: int, peer: Hashable, nbytes: int, now: float) -> None:
        b, v = self._buckets(k, peer, now)
        b.bytes -= nbytes
        v.bytes -= nbytes

    def peers(self, k: int) -> int:
        return len(self._peers[k])


def test_the_array_budget_answers_as_the_ordered_dict_one() -> None:
    """Random calls from a dozen peers over 4 vehicles, time creeping on and sometimes
    jumping past the peer expiry: every answer and every peer count the same."""
    cfg = RxBudget(
        messages_per_s=50.0, messages_burst=6.0, bytes_per_s=900.0, bytes_burst=8192.0, max_peers=3
    )
    rng = random.Random(3)
    ref, new = RefBudget(4, cfg), WorkBudget(4, cfg)
    now = 0.0
    for _ in range(6000):
        now += rng.choice((0.0, 0.0, 0.001, 0.013, 0.3, 4.0))
        k, peer = rng.randrange(4), ("10.0.0.1", rng.randrange(12))
        op = rng.random()
        if op < 0.45:
            n = rng.choice((40, 65, 900, 5000, 9000))
            assert ref.admit_bytes(k, peer, n, now) == new.admit_bytes(k, peer, n, now)
        elif op < 0.9:
            assert ref.admit_message(k, peer, now) == new.admit_message(k, peer, now)
        else:
            n = rng.choice((10, 600, 3000))
            ref.charge_reply(k, peer, n, now)
            new.charge_reply(k, peer, n, now)
        assert ref.peers(k) == new.peers(k)


def test_admit_frames_is_admit_bytes_then_admit_message_for_each_vehicle() -> None:
    cfg = RxBudget(messages_per_s=40.0, messages_burst=5.0, bytes_per_s=2000.0, bytes_burst=8192.0)
    n = 40
    rng = np.random.default_rng(5)
    ref, new = WorkBudget(n, cfg), WorkBudget(n, cfg)
    peer = ("10.0.0.2", 5)
    now = 0.0
    for k in range(n):  # the peer known everywhere
        ref.admit_message(k, peer, now)
        new.admit_message(k, peer, now)
    for _ in range(300):
        now += float(rng.choice([0.0, 0.005, 0.02, 0.5]))
        ks = rng.choice(n, size=int(rng.integers(1, n)), replace=False)
        sizes = rng.choice([65, 300, 3000], size=ks.size)
        slot = new.known(ks, peer)
        assert (slot >= 0).all()
        ok_b, ok_m = new.admit_frames(ks, slot, sizes, now)
        for i, k in enumerate(ks.tolist()):
            b = ref.admit_bytes(k, peer, int(sizes[i]), now)
            m = b and ref.admit_message(k, peer, now)
            assert (b, m) == (bool(ok_b[i]), bool(ok_m[i]))
        if rng.random() < 0.1:  # a reply or another sender now and then, frame by frame
            k = int(rng.integers(n))
            for b in (ref, new):
                b.charge_reply(k, peer, 700, now)
                b.admit_bytes(k, ("10.0.0.3", 1), 65, now)


@pytest.mark.parametrize(
    "mask",
    [
        SetpointKind.VELOCITY_ALTITUDE.heading_free_mask,
        SetpointKind.VELOCITY.mask,  # yaw used
        SetpointKind.POSITION.mask,
        SetpointKind.POSITION_VELOCITY.heading_free_mask,
        0x123,  # no kind: every one refused
    ],
)
def test_one_type_mask_per_batch_with_bad_values_among_good(mask: int) -> None:
    """A batch of one type_mask takes the check of that kind only; NaN, infinite and
    implausible fields (used or not) among good setpoints go as frame by frame."""
    bad = {
        2: {"vx": math.nan},
        3: {"vy": math.inf},
        4: {"vz": -math.inf},
        5: {"x": math.nan},
        6: {"y": 2e6},
        7: {"z": math.inf},
        8: {"z": -2e4},
        9: {"vx": 2e4},
        10: {"yaw": math.nan},
        11: {"vz": 3e4},
    }

    def step(s: int) -> list[list[tuple[bytes, tuple]]]:
        msgs = [
            _sp(
                k,
                t_ms=20 * s,
                type_mask=mask,
                **{"x": 5.0 * k, "y": -3.0, "yaw": 0.5, **bad.get(k, {})},
            )
            for k in range(1, N + 1)
        ]
        return [[(d, GCS) for d in _packed(_frames(msgs, seq0=s * N))]]

    st = _fly([step(s) for s in range(4)], profile=MULTICOPTER)
    assert len(set(map(tuple, st["sp_vel"]))) > 1 or mask == 0x123  # type: ignore[arg-type]
