"""A service's engage burst at 1000 vehicles on 4 links in one vehicle_sim process: every
vehicle's SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, PARAM_REQUEST_READ and DO_SET_MODE
OFFBOARD (a retry of it for some), the link's HEARTBEAT and TIMESYNC, and the step's
setpoints, all in one receive batch on a stepped sim clock. The batched path
(:meth:`vehicle_sim.engine.SitlEngine.receive_frames`) answers every command as a stock
client expects (COMMAND_ACK from component 1 to the sender, PARAM_VALUE, TIMESYNC,
HOME_POSITION), nobody fails safe, and everything it does (acks, modes, params, stream
rates, counters, budget, sequence numbers, the bytes sent) is what the per-frame path does
with the same frames; it does not fall back to the per-frame decode or reply encode."""

from __future__ import annotations

import asyncio
import math
from collections import Counter as Tally

import numpy as np
import pytest

from protocol.codec import Decoder, Encoder
from protocol.enums import MavCmd, MavResult
from protocol.messages import (
    CommandAck,
    CommandLong,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    ParamRequestRead,
    ParamValue,
    Statustext,
    Timesync,
)
from protocol.px4 import Px4Mode
from protocol.udp import Datagram
from tests.test_sitl_links import _Ep
from tests.test_sitl_rxbatch import _packed, _sp
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Mode
from vehicle_sim.profiles import FIXED_WING
from vehicle_sim.server import SitlServer

M, L = 250, 4
N = M * L
GCS = ("127.0.0.1", 14550)
NAN = math.nan
RETRIED = range(1, M + 1, 7)
"""System ids (on every link) whose DO_SET_MODE is sent twice (a retry, confirmation 1)."""


def _fleet(batched: bool) -> tuple[SitlEngine, SitlServer, list[_Ep]]:
    state = np.zeros((N, 6))
    state[:, 0] = 20.0 * np.arange(N)
    state[:, 2] = 50.0
    state[:, 3] = 15.0
    cfg = FleetConfig(
        count=N,
        profile=FIXED_WING,
        dt=0.02,
        initial_state=state,
        rx_budget=RxBudget(),
        links=tuple(k // M for k in range(N)),
    )
    eng = SitlEngine(cfg)
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, batched_rx=batched)
    eps = [_Ep() for _ in range(L)]
    srv.endpoints = [eps[k // M] for k in range(N)]  # type: ignore[misc]
    return eng, srv, eps


def _cmd(enc: Encoder, sysid: int, command: int, *p: float, confirmation: int = 0) -> bytes:
    q = (list(p) + [NAN] * 7)[:7]  # unused params NaN, as the service and MAVSDK send them
    return enc.encode(
        CommandLong(
            target_system=sysid,
            target_component=1,
            command=int(command),
            confirmation=confirmation,
            param1=q[0],
            param2=q[1],
            param3=q[2],
            param4=q[3],
            param5=q[4],
            param6=q[5],
            param7=q[6],
        )
    )


def _setpoints(encs: list[Encoder], step: int) -> list[Datagram]:
    out = []
    for c, enc in enumerate(encs):
        frames = [enc.encode(_sp(s, t_ms=20 * step, vx=2.0 + c)) for s in range(1, M + 1)]
        out += [Datagram(c, d, GCS) for d in _packed(frames, 1400)]
    return out


def _burst(encs: list[Encoder], step: int) -> list[Datagram]:
    """What the service sends when it connects and engages, every link's datagrams
    interleaved (the inbox serves the links round robin), then the step's setpoints."""
    per_link: list[list[bytes]] = []
    for enc in encs:
        dgs = [
            enc.encode(Heartbeat(type=6, autopilot=8, system_status=4)),
            enc.encode(Timesync(tc1=0, ts1=123_456_789)),
        ]
        for s in range(1, M + 1):
            dgs.append(_cmd(enc, s, MavCmd.SET_MESSAGE_INTERVAL, LocalPositionNed.msg_id, 2e4))
            dgs.append(_cmd(enc, s, MavCmd.REQUEST_MESSAGE, HomePosition.msg_id))
            dgs.append(
                enc.encode(
                    ParamRequestRead(
                        target_system=s,
                        target_component=1,
                        param_id="COM_OF_LOSS_T",
                        param_index=-1,
                    )
                )
            )
        for s in range(1, M + 1):
            mode = Px4Mode.OFFBOARD
            dgs.append(_cmd(enc, s, MavCmd.DO_SET_MODE, 129, mode.main, mode.sub))
        for s in RETRIED:
            dgs.append(_cmd(enc, s, MavCmd.DO_SET_MODE, 129, 6, 0, confirmation=1))
        per_link.append(dgs)
    mixed = [
        Datagram(c, per_link[c][j], GCS)
        for j in range(max(map(len, per_link)))
        for c in range(L)
        if j < len(per_link[c])
    ]
    return mixed + _setpoints(encs, step)


def _state(eng: SitlEngine, eps: list[_Ep], events: list) -> dict[str, object]:
    f = eng.fleet
    return {
        "mode": f.mode.tolist(),
        "guidance": f.guidance.tolist(),
        "sp_time": f.sp_time.tolist(),
        "state": f.state.tolist(),
        "counts": eng.counts.tolist(),
        "rejections": eng.rejections.counts.tolist(),
        "decoders": [d.counters.as_dict() for d in eng.decoders],
        "peers": [eng.budget.peers(k) for k in range(N)] if eng.budget else None,
        "seq": eng.seq.tolist(),
        "lpn_interval": [
            eng.telemetry.get_interval_us(k, LocalPositionNed.msg_id) for k in range(N)
        ],
        "offboard_loss": [eng.params.wire_value(k, "COM_OF_LOSS_T") for k in range(N)],
        "sent": [ep.sent for ep in eps],
        "ep_peers": [list(ep.peers) for ep in eps],
        "events": events,
    }


def _messages(frames: list[bytes]) -> list:
    dec = Decoder()
    out = []
    for fr in frames:
        out.extend(dec.decode(fr))
    assert dec.counters.bad_crc == 0 and dec.counters.malformed == 0
    return out


def _run(batched: bool, watch: bool = False) -> tuple[dict, dict, dict]:
    """Warm up (setpoints: the GCS becomes each vehicle's peer), the burst in one batch,
    then 1.2 s of setpoints; the state after the burst and at the end, and (``watch``)
    what the batched path left to the per-frame decode and reply encode in the burst."""
    eng, srv, eps = _fleet(batched)
    encs = [Encoder(255, 190) for _ in range(L)]
    events: list = []

    def step() -> None:
        events.extend(eng.step().events)

    for s in range(5):
        asyncio.run(srv.handle_batch(_setpoints(encs, s)))
        step()
    calls = {"receive_from": 0, "encode": 0}
    if watch:
        recv, enc = eng.receive_from, eng._encoder.encode

        def counting_receive(*a, **kw):
            calls["receive_from"] += 1
            return recv(*a, **kw)

        def counting_encode(*a, **kw):
            calls["encode"] += 1
            return enc(*a, **kw)

        eng.receive_from = counting_receive  # type: ignore[method-assign]
        eng._encoder.encode = counting_encode  # type: ignore[method-assign]
    asyncio.run(srv.handle_batch(_burst(encs, 5)))
    if watch:
        del eng.receive_from
        del eng._encoder.encode
    step()
    after_burst = _state(eng, eps, list(events))
    for s in range(6, 66):  # 1.2 s: past the 0.5 s offboard-loss timeout
        asyncio.run(srv.handle_batch(_setpoints(encs, s)))
        step()
    return after_burst, _state(eng, eps, events), calls


@pytest.mark.timeout(300)
def test_a_1000_vehicle_engage_burst_in_one_batch_is_answered_as_frame_by_frame() -> None:
    ref_burst, ref_end, _ = _run(batched=False)
    new_burst, new_end, calls = _run(batched=True, watch=True)
    # the burst went through the batched path: no per-frame decode, no per-reply encode
    assert calls == {"receive_from": 0, "encode": 0}
    for key in ref_burst:
        assert new_burst[key] == ref_burst[key], f"after the burst: {key}"
    for key in ref_end:
        assert new_end[key] == ref_end[key], f"after the flight: {key}"

    # every vehicle answered every command, as a stock client expects
    for c, sent in enumerate(new_burst["sent"]):  # type: ignore[arg-type]
        frames = [d for d, to in sent if to is None]  # to its peers (the GCS)
        assert len(frames) == len(sent)  # the GCS was a known peer: nothing sent twice
        msgs = _messages(frames)
        acks = Tally(
            (m.src_system, m.command, m.result)
            for m in msgs
            if isinstance(m, CommandAck)
            and m.src_component == 1
            and (m.target_system, m.target_component) == (255, 190)
        )
        want = Tally()
        for s in range(1, M + 1):
            want[(s, MavCmd.SET_MESSAGE_INTERVAL, MavResult.ACCEPTED)] = 1
            want[(s, MavCmd.REQUEST_MESSAGE, MavResult.ACCEPTED)] = 1
            want[(s, MavCmd.DO_SET_MODE, MavResult.ACCEPTED)] = 2 if s in RETRIED else 1
        assert acks == want, f"link {c}"
        assert len([m for m in msgs if isinstance(m, CommandAck)]) == want.total()
        params = {
            m.src_system: m
            for m in msgs
            if isinstance(m, ParamValue) and m.param_id == "COM_OF_LOSS_T"
        }
        assert sorted(params) == list(range(1, M + 1))
        assert {round(p.param_value, 6) for p in params.values()} == {0.5}
        ts = Tally(m.src_system for m in msgs if isinstance(m, Timesync) and m.ts1 == 123_456_789)
        assert ts == Tally(range(1, M + 1))
        homes = Tally(m.src_system for m in msgs if isinstance(m, HomePosition))
        assert homes == Tally(range(1, M + 1))

    # all of them flew OFFBOARD from the burst on, none failed safe
    assert set(new_burst["mode"]) == {Mode.OFFBOARD}  # type: ignore[arg-type]
    assert set(new_end["mode"]) == {Mode.OFFBOARD}  # type: ignore[arg-type]
    assert new_end["lpn_interval"] == [20_000] * N
    texts = [
        m.text
        for m in _messages([d for _, d in new_end["events"]])  # type: ignore[union-attr]
        if isinstance(m, Statustext)
    ]
    assert not [t for t in texts if "Failsafe" in t or "denied" in t], texts[:5]


class _TickingWall:
    """A wall clock that moves 1 ms each time it is read (a drain that never empties the
    inbox must still end)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        self.t += 1e-3
        return self.t


@pytest.mark.timeout(120)
def test_a_step_first_lets_the_receive_task_take_the_queued_burst() -> None:
    """The whole burst and the step's setpoints wait in the inbox (a fleet running behind
    its schedule): before the step, the physics task gives the receive task turns until
    they are all taken, so every vehicle enters OFFBOARD with its setpoint of this step,
    however many batches (``rx_batch``) the burst takes."""
    eng, srv, eps = _fleet(batched=True)
    srv.rx_drain = 60.0  # a bound only: the drain ends when the inbox is empty
    encs = [Encoder(255, 190) for _ in range(L)]
    for s in range(5):
        asyncio.run(srv.handle_batch(_setpoints(encs, s)))
        eng.step()
    burst = _burst(encs, 5)

    async def main() -> int:
        for d in burst:
            assert srv.inbox.put(d)
        rx = asyncio.create_task(srv._receive(), name="sitl-rx")
        try:
            return await srv._drain_inbox()
        finally:
            rx.cancel()

    turns = asyncio.run(main())
    assert srv.inbox.pending() == 0
    assert turns >= len(burst) // srv.rx_batch  # one batch a turn: many turns, one step
    assert set(eng.fleet.mode.tolist()) == {Mode.OFFBOARD}
    acks = [
        m for ep in eps for m in _messages([d for d, _ in ep.sent]) if isinstance(m, CommandAck)
    ]
    assert len(acks) == L * (3 * M + len(RETRIED))


def test_the_drain_before_a_step_is_bounded() -> None:
    """Nobody takes the queued datagrams (a flood, a stuck receive task): the step waits
    ``rx_drain`` wall seconds, then runs."""
    eng, _, _ = _fleet(batched=True)
    srv = SitlServer(eng, target=("127.0.0.1", 9), shared=True, wall=_TickingWall(), rx_drain=0.01)
    encs = [Encoder(255, 190) for _ in range(L)]
    for d in _setpoints(encs, 0):
        srv.inbox.put(d)
    turns = asyncio.run(srv._drain_inbox())
    assert 1 <= turns <= 10
    assert srv.inbox.pending() > 0
    assert asyncio.run(SitlServer(eng, target=("127.0.0.1", 9), shared=True)._drain_inbox()) == 0
