"""Setpoints first under a receive backlog (``SitlServer(rx_reorder=)``): a fleet starved of
CPU (one receive batch between two steps, no drain) with a burst of commands queued ahead
of the service's setpoints. In the order of the wire the setpoints wait behind the burst
past COM_OF_LOSS_T (0.5 s) although every one arrived in time, so DO_SET_MODE OFFBOARD is
denied for a stale stream, or the vehicles already in OFFBOARD fail safe; with the
setpoints taken first none is, and every command is still answered, every datagram still
checked and counted as in wire order. Without a backlog nothing changes (the same bytes
and states as with the reordering off). All on a stepped sim clock and a frozen wall
clock: deterministic."""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter as Tally

import numpy as np
import pytest

from protocol.codec import Decoder, Encoder
from protocol.enums import MavCmd
from protocol.messages import CommandAck, CommandLong, ParamRequestRead, Statustext
from protocol.px4 import Px4Mode
from protocol.udp import Datagram, Inbox
from tests.test_sitl_engage_burst import GCS, RETRIED, L, M, N, _burst, _cmd, _setpoints
from tests.test_sitl_links import _Ep
from tests.test_sitl_rxbatch import _packed, _sp
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.mavlink_surface import Counter
from vehicle_sim.modes import Mode
from vehicle_sim.profiles import FIXED_WING
from vehicle_sim.server import SitlServer, setpoint_datagrams

DENIED = "Offboard denied"
FAILSAFE = "Failsafe: offboard signal lost"


class _FrozenWall:
    """A wall clock that stands still: the receive path never runs out of its slice (no
    yield inside a batch), so the turns are those the test gives."""

    def now(self) -> float:
        return 0.0


def _fleet(reorder: bool, n: int = N, links: int = L) -> tuple[SitlEngine, SitlServer, list]:
    m = n // links
    state = np.zeros((n, 6))
    state[:, 0] = 20.0 * np.arange(n)
    state[:, 2] = 50.0
    state[:, 3] = 15.0
    cfg = FleetConfig(
        count=n,
        profile=FIXED_WING,
        dt=0.02,
        initial_state=state,
        rx_budget=RxBudget(),
        links=tuple(k // m for k in range(n)) if links > 1 else (),
    )
    eng = SitlEngine(cfg)
    srv = SitlServer(
        eng,
        target=("127.0.0.1", 9),
        shared=True,
        wall=_FrozenWall(),
        rx_drain=0.0,
        rx_reorder=reorder,
    )
    eps = [_Ep() for _ in range(links)]
    srv.endpoints = [eps[k // m] for k in range(n)]  # type: ignore[misc]
    return eng, srv, eps


def _engage(encs: list[Encoder]) -> list[Datagram]:
    mode = Px4Mode.OFFBOARD
    return [
        Datagram(c, _cmd(enc, s, MavCmd.DO_SET_MODE, 129, mode.main, mode.sub), GCS)
        for c, enc in enumerate(encs)
        for s in range(1, M + 1)
    ]


def _in_flight_burst(encs: list[Encoder], step: int) -> list[Datagram]:
    """The engage burst's commands and parameter reads without the DO_SET_MODEs (a service
    that reconnects to a fleet already flying OFFBOARD), then the step's setpoints."""
    dec = Decoder()

    def mode_change(d: Datagram) -> bool:
        return any(
            isinstance(m, CommandLong) and m.command == MavCmd.DO_SET_MODE
            for m in dec.decode(d.data)
        )

    return [d for d in _burst(encs, step) if not mode_change(d)]


def _texts(eps: list) -> Tally:
    dec = Decoder()
    got: Tally = Tally()
    for ep in eps:
        for data, _ in ep.sent:
            for m in dec.decode(data):
                if isinstance(m, Statustext):
                    got[m.text.split(":")[0] if DENIED in m.text else m.text[: len(FAILSAFE)]] += 1
    return got


def _acks(eps: list) -> Tally:
    dec = Decoder()
    return Tally(
        (m.src_system, m.command, m.result)
        for ep in eps
        for data, _ in ep.sent
        for m in dec.decode(data)
        if isinstance(m, CommandAck)
    )


def _starved(reorder: bool, scenario: str, steps: int) -> tuple[SitlEngine, SitlServer, list]:
    """Warm up (setpoints handled at once; ``in_flight``: DO_SET_MODE OFFBOARD too), then
    the burst and the step's setpoints queued in the inbox, and ``steps`` steps of a fleet
    behind its schedule: each step's setpoints arrive in time, the physics loop
    (:meth:`SitlServer._physics` without a drain) gives the receive task one turn (one
    batch of ``rx_batch``) between two steps; then turns without steps until the inbox is
    empty."""
    eng, srv, eps = _fleet(reorder)
    encs = [Encoder(255, 190) for _ in range(L)]
    for s in range(5):
        asyncio.run(srv.handle_batch(_setpoints(encs, s)))
        if scenario == "in_flight" and s == 3:
            asyncio.run(srv.handle_batch(_engage(encs)))
        srv.send_step(eng.step())
    if scenario == "in_flight":
        assert set(eng.fleet.mode.tolist()) == {Mode.OFFBOARD}

    async def main() -> None:
        rx = asyncio.create_task(srv._receive(), name="sitl-rx")
        try:
            for s in range(5, 5 + steps):
                if s == 5:
                    first = _burst(encs, s) if scenario == "engage" else _in_flight_burst(encs, s)
                else:
                    first = _setpoints(encs, s)
                for d in first:
                    assert srv.inbox.put(d)
                assert await srv._drain_inbox() == 0  # starved: no drain before the step
                srv.send_step(eng.step())
                await asyncio.sleep(0)  # one receive turn between two catch-up steps
            # then the CPU comes back: the receive task takes what still waits, no step
            for _ in range(1000):
                if not srv.inbox.pending():
                    break
                await asyncio.sleep(0)
        finally:
            await _stop(rx)

    asyncio.run(main())
    return eng, srv, eps


@pytest.mark.timeout(300)
@pytest.mark.parametrize("scenario", ["engage", "in_flight"])
def test_a_starved_fleet_keeps_its_setpoints_fresh_behind_a_burst(scenario: str) -> None:
    steps = 100  # the burst takes ~65 turns of 64 datagrams; then 0.7 s more
    old_eng, old_srv, old_eps = _starved(False, scenario, steps)
    new_eng, new_srv, new_eps = _starved(True, scenario, steps)
    old_texts, new_texts = _texts(old_eps), _texts(new_eps)

    # in wire order the setpoints wait behind the burst: stale for every vehicle
    assert old_srv.setpoints_first == 0
    if scenario == "engage":
        assert old_texts[DENIED] == N + L * len(RETRIED), old_texts  # every request denied
        assert Mode.OFFBOARD not in set(old_eng.fleet.mode.tolist())
    else:
        assert old_texts[FAILSAFE] == N, old_texts
        assert set(old_eng.fleet.mode.tolist()) == {Mode.HOLD}
    # setpoints first: none stale, all flying OFFBOARD
    assert new_srv.setpoints_first > 0
    assert new_texts[DENIED] == 0 and new_texts[FAILSAFE] == 0, new_texts
    assert set(new_eng.fleet.mode.tolist()) == {Mode.OFFBOARD}
    assert new_srv.inbox.pending() == old_srv.inbox.pending() == 0

    # every command answered in both (the DO_SET_MODEs with DENIED in the old order), and
    # every datagram checked and counted alike: the reordering loses and adds nothing
    old_acks, new_acks = _acks(old_eps), _acks(new_eps)
    assert sorted((s, c) for s, c, _ in old_acks.elements()) == sorted(
        (s, c) for s, c, _ in new_acks.elements()
    )
    assert old_acks.total() == new_acks.total() > 0
    assert [d.counters.as_dict() for d in old_eng.decoders] == [
        d.counters.as_dict() for d in new_eng.decoders
    ]
    refused = old_eng.rejections.totals()
    assert refused.pop("command_refused") == (old_texts[DENIED] if scenario == "engage" else 0)
    assert not any(refused.values()), refused  # no budget refusal in either order
    assert not new_eng.rejections.counts.any()
    assert (old_eng.counts == new_eng.counts).all()
    # the newest setpoint is the one held (the last step's), in both orders
    np.testing.assert_array_equal(new_eng.fleet.sp_vel, old_eng.fleet.sp_vel)


def _one_link(reorder: bool) -> tuple[SitlEngine, SitlServer, list, Encoder]:
    eng, srv, eps = _fleet(reorder, n=4, links=1)
    srv.rx_batch = 4
    return eng, srv, eps, Encoder(255, 190)


def _dg(frames: list[bytes]) -> list[Datagram]:
    return [Datagram(0, d, GCS) for d in _packed(frames, 1400)]


def _reads(enc: Encoder, count: int) -> list[Datagram]:
    return [
        Datagram(
            0,
            enc.encode(
                ParamRequestRead(
                    target_system=1 + i % 4,
                    target_component=1,
                    param_id="COM_OF_LOSS_T",
                    param_index=-1,
                )
            ),
            GCS,
        )
        for i in range(count)
    ]


async def _stop(rx: asyncio.Task) -> None:
    """End the receive task; raise what it died of, if it did."""
    if rx.done():
        rx.result()
    rx.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await rx


def _turns(srv: SitlServer, turns: int = 1) -> None:
    """``turns`` turns of the receive task (its loop, with nothing else to run)."""

    async def main() -> None:
        rx = asyncio.create_task(srv._receive(), name="sitl-rx")
        for _ in range(turns):
            await asyncio.sleep(0)
        await _stop(rx)

    asyncio.run(main())


def test_setpoints_keep_their_order_and_every_one_is_checked_and_counted() -> None:
    """Behind a backlog: two steps' setpoints for the same vehicles, one of them with a bad
    CRC, queued behind parameter reads. One turn takes both steps' setpoints ahead of the
    reads, in order: the newest is held, the older counted as received, the bad one as a
    bad CRC, as frame by frame; the reads stay queued, in their order."""
    eng, srv, _, enc = _one_link(True)
    asyncio.run(srv.handle_batch(_dg([enc.encode(_sp(s, vx=1.0)) for s in range(1, 5)])))
    reads = _reads(enc, 12)
    older = _dg([enc.encode(_sp(s, vx=2.0)) for s in range(1, 5)])
    bad = bytearray(enc.encode(_sp(1, vx=9.0)))
    bad[-1] ^= 0xFF
    newer = _dg([enc.encode(_sp(s, vx=3.0)) for s in range(1, 5)])
    for d in [*reads[:6], *older, *reads[6:], Datagram(0, bytes(bad), GCS), *newer]:
        srv.inbox.put(d)
    before = [d.counters.as_dict() for d in eng.decoders]
    _turns(srv)
    assert srv.setpoints_first == len(older) + 1 + len(newer)
    # north velocity 3 (ENU y): the newest setpoints, not the older nor the bad one
    np.testing.assert_array_equal(eng.fleet.sp_vel[:, 1], [3.0] * 4)
    # the turn's batch then took the first reads (one for each vehicle), the rest wait in
    # their order
    left = srv.inbox.get_nowait(100)
    assert left == reads[srv.rx_batch :]
    after = [d.counters.as_dict() for d in eng.decoders]
    got = [a["messages"] - b["messages"] for a, b in zip(after, before, strict=True)]
    assert got == [2 + 1] * 4  # both setpoints and a read each
    assert [a["bad_crc"] - b["bad_crc"] for a, b in zip(after, before, strict=True)] == [1, 0, 0, 0]
    assert eng.counts[:, Counter.BAD_CRC].tolist() == [1, 0, 0, 0]


def test_an_offboard_request_sees_the_setpoint_before_it_and_those_pulled_ahead() -> None:
    """The wire: a vehicle's setpoint, a backlog, its DO_SET_MODE OFFBOARD, its next
    setpoint. In order the command sees the first setpoint (fresh); setpoints first it
    sees both (the second is newer): accepted either way. A vehicle whose only setpoint
    comes after its DO_SET_MODE behind the backlog is accepted with setpoints first, as a
    PX4 whose command waits in the commander's queue while the setpoint is read."""
    mode = Px4Mode.OFFBOARD
    for reorder in (False, True):
        eng, srv, eps, enc = _one_link(reorder)
        wire = [
            *_dg([enc.encode(_sp(s, vx=1.0)) for s in (1, 2, 3)]),  # not vehicle 4
            *_reads(enc, 10),
            *(
                Datagram(0, _cmd(enc, s, MavCmd.DO_SET_MODE, 129, mode.main, mode.sub), GCS)
                for s in (1, 2, 3, 4)
            ),
            *_dg([enc.encode(_sp(s, vx=2.0)) for s in (1, 2, 3, 4)]),
        ]
        for d in wire:
            srv.inbox.put(d)
        _turns(srv, 10)
        assert srv.inbox.pending() == 0
        modes = eng.fleet.mode.tolist()
        assert modes[:3] == [Mode.OFFBOARD] * 3
        assert modes[3] == (Mode.OFFBOARD if reorder else Mode.POSCTL)
        assert (_texts(eps)[DENIED] == 1) is not reorder


def test_without_a_backlog_nothing_changes() -> None:
    """The service's traffic with no backlog (a step's setpoints and a few commands per
    turn, less than a batch): the same bytes sent, states and counters with the
    reordering on as off, and nothing taken ahead."""
    runs = []
    for reorder in (False, True):
        eng, srv, eps = _fleet(reorder, n=500, links=2)
        encs = [Encoder(255, 190) for _ in range(2)]

        async def main(srv: SitlServer = srv, eng: SitlEngine = eng, encs=encs) -> None:
            rx = asyncio.create_task(srv._receive())
            try:
                for s in range(40):
                    for c, enc in enumerate(encs):
                        frames = [
                            enc.encode(_sp(k, t_ms=20 * s, vx=1.0 + c)) for k in range(1, M + 1)
                        ]
                        for d in _packed(frames, 1400):
                            srv.inbox.put(Datagram(c, d, GCS))
                        if s % 7 == 3:  # a few commands among them
                            mode = Px4Mode.OFFBOARD
                            for k in range(1 + s % 5, M + 1, 50):
                                cmd = _cmd(enc, k, MavCmd.DO_SET_MODE, 129, mode.main, mode.sub)
                                srv.inbox.put(Datagram(c, cmd, GCS))
                    assert srv.inbox.pending() <= srv.rx_batch
                    await asyncio.sleep(0)
                    srv.send_step(eng.step())
            finally:
                await _stop(rx)

        asyncio.run(main())
        assert srv.setpoints_first == 0
        f = eng.fleet
        runs.append(
            {
                "sent": [ep.sent for ep in eps],
                "state": f.state.tolist(),
                "mode": f.mode.tolist(),
                "sp_time": f.sp_time.tolist(),
                "counts": eng.counts.tolist(),
                "decoders": [d.counters.as_dict() for d in eng.decoders],
                "seq": eng.seq.tolist(),
            }
        )
    assert runs[0] == runs[1]
    assert Mode.OFFBOARD in runs[1]["mode"]


def test_the_reordering_is_off_in_lockstep_with_signing_and_for_ardupilot() -> None:
    cfg = FleetConfig(count=2, profile=FIXED_WING, dt=0.02)
    assert SitlServer(SitlEngine(cfg), shared=True).rx_reorder
    assert not SitlServer(SitlEngine(cfg), shared=True, rx_reorder=False).rx_reorder
    assert not SitlServer(SitlEngine(cfg, lockstep=True), shared=True).rx_reorder
    apm = FleetConfig(count=2, profile=FIXED_WING, dt=0.02, autopilots=("px4", "ardupilot"))
    assert not SitlServer(SitlEngine(apm), shared=True).rx_reorder


@pytest.mark.parametrize("kernels", ["numpy", "numba"])
def test_setpoint_datagrams_reads_only_whole_unsigned_setpoint_datagrams(kernels: str) -> None:
    jit = None
    if kernels == "numba":
        from protocol import encodejit as jit
    enc = Encoder(255, 190)
    sp = [enc.encode(_sp(s)) for s in (1, 2, 3)]
    read = _reads(enc, 1)[0].data
    signed = bytearray(sp[0])
    signed[2] = 1  # the signed flag without a signature: not whole frames
    cases = [b"".join(sp), sp[0], read, sp[0] + read, sp[0][:-1], bytes(signed), b"", b"\xfd"]
    assert setpoint_datagrams(cases, jit) == [True, True, False, False, False, False, False, False]
    # a batch of the service's setpoints only (frames of one length: the uniform walk)
    assert setpoint_datagrams([b"".join(sp), sp[1], sp[2] + sp[0]], jit) == [True] * 3
    assert setpoint_datagrams([sp[0], sp[0][:-1]], jit) == [True, False]
    assert setpoint_datagrams([], jit) == []


def test_inbox_pull_takes_what_it_picks_and_looks_at_each_datagram_once() -> None:
    box = Inbox(100)
    for i in range(6):
        box.put(Datagram(i % 2, bytes([i]), GCS))
    shown: list[list[int]] = []

    def even_bytes(ds: list[Datagram]) -> list[bool]:
        shown.append([d.data[0] for d in ds])
        return [d.data[0] % 3 == 0 for d in ds]

    assert [d.data[0] for d in box.pull(even_bytes)] == [0, 3]
    assert shown == [[0, 2, 4, 1, 3, 5]]  # each source's in order, the sources in turn
    assert box.pending() == 4
    box.put(Datagram(0, bytes([6]), GCS))
    box.put(Datagram(1, bytes([9]), GCS))
    assert [d.data[0] for d in box.get_nowait(2, per_source=1)] == [2, 1]
    assert [d.data[0] for d in box.pull(even_bytes)] == [6, 9]
    assert shown[-1] == [6, 9]  # only what came since
    assert box.pull(even_bytes) == [] and len(shown) == 2
    assert [d.data[0] for d in box.get_nowait(10)] == [4, 5]
    box.put(Datagram(1, bytes([12]), GCS))
    assert [d.data[0] for d in box.pull(even_bytes)] == [12]
    assert box.pending() == 0 and box.get_nowait() == []
    box.put(Datagram(0, b"\x01", GCS))
    with pytest.raises(ValueError, match="one flag per datagram"):
        box.pull(lambda ds: [])


def test_setpoints_first_within_a_step_change_nothing_but_the_order_of_work() -> None:
    """The whole engage burst and the step's setpoints queued (a backlog), all taken
    before the next step: with the setpoints first, every vehicle ends as in wire order
    (the same bytes sent, modes, setpoints, counters, budget, sequence numbers), since
    nothing a setpoint stores moves with the mode here (no yaw) and no step comes between:
    what the reordering changes is only when a setpoint counts, never what it does."""
    runs = []
    for reorder in (False, True):
        eng, srv, eps = _fleet(reorder)
        encs = [Encoder(255, 190) for _ in range(L)]
        for s in range(5):
            asyncio.run(srv.handle_batch(_setpoints(encs, s)))
            srv.send_step(eng.step())
        for d in _burst(encs, 5):
            assert srv.inbox.put(d)
        _turns(srv, 200)
        assert srv.inbox.pending() == 0
        assert (srv.setpoints_first > 0) is reorder
        srv.send_step(eng.step())
        f = eng.fleet
        runs.append(
            {
                "sent": [ep.sent for ep in eps],
                "ep_peers": [list(ep.peers) for ep in eps],
                "mode": f.mode.tolist(),
                "sp": [f.sp_kind.tolist(), f.sp_pos.tolist(), f.sp_vel.tolist()],
                "sp_time": f.sp_time.tolist(),
                "yaw_target": f.yaw_target.tolist(),
                "state": f.state.tolist(),
                "counts": eng.counts.tolist(),
                "rejections": eng.rejections.counts.tolist(),
                "decoders": [d.counters.as_dict() for d in eng.decoders],
                "budget": [eng.budget.peers(k) for k in range(eng.n)] if eng.budget else None,
                "seq": eng.seq.tolist(),
            }
        )
    for key in runs[0]:
        assert runs[1][key] == runs[0][key], key
    assert set(runs[1]["mode"]) == {Mode.OFFBOARD}


def test_the_command_line_turns_the_reordering_off() -> None:
    """``python -m vehicle_sim --no-rx-reorder``: setpoints in wire order behind a backlog
    (the server the CLI builds, not a second copy of its arguments)."""
    from vehicle_sim.cli import build_parser, config_from_args, server_from_args

    common = ["--count", "3", "--target", "udpout://127.0.0.1:14550"]
    for extra, on in (([], True), (["--no-rx-reorder"], False)):
        args = build_parser().parse_args(common + extra)
        engine = SitlEngine(config_from_args(args))
        assert server_from_args(args, engine).rx_reorder is on
