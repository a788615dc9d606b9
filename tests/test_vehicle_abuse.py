"""Regression tests for each attack on the simulated vehicles of issue 8, item 1.

Engine tests run on a stepped clock (exact sim time); the UDP tests serve a fleet in
this event loop and bound every wait.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
import struct

import numpy as np
import pytest
from sitl_helpers import free_port_block

from protocol.clock import SimClock
from protocol.codec import Decoder, encode
from protocol.enums import MavCmd, MavMissionResult, MavResult
from protocol.messages import (
    CommandAck,
    CommandLong,
    GenericMessage,
    Heartbeat,
    LocalPositionNed,
    Message,
    MessageInterval,
    MissionAck,
    MissionCount,
    MissionItemInt,
    MissionRequestInt,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
)
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.params import MavParamError, wire_to_value
from vehicle_sim.profiles import FIXED_WING, MULTICOPTER
from vehicle_sim.server import SitlServer

NAN = math.nan
INF = math.inf
GCS = {"system": 245, "component": 190}
HOSTILE = {"system": 66, "component": 1}
LPN = LocalPositionNed.msg_id


def mc(n: int = 2, **kw: object) -> SitlEngine:
    init = np.array([[5.0 * k, 0, 10, 0, 0, 0] for k in range(n)])
    return SitlEngine(FleetConfig(count=n, profile=MULTICOPTER, initial_state=init, **kw))  # type: ignore[arg-type]


def fw(n: int = 2) -> SitlEngine:
    init = np.array([[50.0 * k, 0, 100, 20, 0, 0] for k in range(n)])
    return SitlEngine(FleetConfig(count=n, profile=FIXED_WING, initial_state=init))


def send(
    eng: SitlEngine, k: int, msg: Message, peer: object = "gcs", who: dict | None = None
) -> list[Message]:
    data = encode(msg, **(who or GCS))
    return [m for d in eng.receive(k, data, peer) for m in Decoder().decode(d)]


def ack_of(out: list[Message]) -> CommandAck:
    (ack,) = [m for m in out if isinstance(m, CommandAck)]
    return ack


def param_errors(out: list[Message]) -> list[GenericMessage]:
    return [m for m in out if isinstance(m, GenericMessage) and m.msg_name == "PARAM_ERROR"]


def fly(eng: SitlEngine, seconds: float) -> None:
    for _ in range(round(seconds / eng.config.dt)):
        eng.step()
    assert np.isfinite(eng.fleet.state).all()


# ---------------------------------------------------------------- message intervals


@pytest.mark.parametrize("msgid", [-1.0, 70000.0, 1e30, 65536.0, NAN, INF, 0.5])
def test_get_message_interval_with_a_bad_message_id_is_denied_not_fatal(msgid: float) -> None:
    eng = mc()
    out = send(eng, 1, CommandLong(2, 1, MavCmd.GET_MESSAGE_INTERVAL, 0, msgid, *[0.0] * 6))
    assert ack_of(out).result == MavResult.DENIED
    assert not [m for m in out if isinstance(m, MessageInterval)]
    assert eng.rx_stats()["encode_error"] == 0 and eng.rx_stats()["command_refused"] == 1
    fly(eng, 0.5)  # the vehicle lives on


def test_get_message_interval_of_a_stream_answers_it() -> None:
    eng = mc()
    out = send(eng, 0, CommandLong(1, 1, MavCmd.GET_MESSAGE_INTERVAL, 0, LPN, *[0.0] * 6))
    assert ack_of(out).result == MavResult.ACCEPTED
    (mi,) = [m for m in out if isinstance(m, MessageInterval)]
    assert (mi.message_id, mi.interval_us) == (LPN, 20000)


@pytest.mark.parametrize("interval", [1e30, 2.0**31, INF, NAN, 1.9e9])
def test_set_message_interval_out_of_range_is_denied_with_an_ack(interval: float) -> None:
    eng = mc()
    before = eng.telemetry.get_interval_us(0, LPN)
    out = send(eng, 0, CommandLong(1, 1, MavCmd.SET_MESSAGE_INTERVAL, 0, LPN, interval, *[0.0] * 5))
    assert ack_of(out).result == MavResult.DENIED
    assert eng.telemetry.get_interval_us(0, LPN) == before
    assert eng.rx_stats()["handler_error"] == 0


def test_set_message_interval_in_range_still_works() -> None:
    eng = mc()
    out = send(eng, 0, CommandLong(1, 1, MavCmd.SET_MESSAGE_INTERVAL, 0, LPN, 1e6, *[0.0] * 5))
    assert ack_of(out).result == MavResult.ACCEPTED
    assert eng.telemetry.get_interval_us(0, LPN) == 1_000_000
    out = send(eng, 0, CommandLong(1, 1, MavCmd.SET_MESSAGE_INTERVAL, 0, LPN, -1, *[0.0] * 5))
    assert ack_of(out).result == MavResult.ACCEPTED
    assert eng.telemetry.get_interval_us(0, LPN) == -1


# ---------------------------------------------------------------------- parameters


@pytest.mark.parametrize("name", ["SIM_V_MIN", "SIM_V_MAX", "SIM_ACC_MAX", "SIM_ACC_MIN"])
@pytest.mark.parametrize("value", [INF, -INF, NAN])
def test_non_finite_parameter_is_refused_with_param_error(name: str, value: float) -> None:
    eng = fw()
    before = eng.params.get(0, name)
    out = send(eng, 0, ParamSet(1, 1, name, value, 9))
    (err,) = param_errors(out)
    assert err.values["param_id"] == name
    assert err.values["error"] == MavParamError.VALUE_OUT_OF_RANGE
    assert (err.values["target_system"], err.values["target_component"]) == (245, 190)
    (pv,) = [m for m in out if isinstance(m, ParamValue)]  # unchanged echo, as PX4 sends
    assert pv.param_value == pytest.approx(before) and eng.params.get(0, name) == before
    assert eng.rx_stats()["param_refused"] == 1


def test_the_issues_param_attack_leaves_the_state_finite() -> None:
    """SIM_V_MIN=inf, SIM_V_MAX=inf, SIM_ACC_MAX=inf gave a NaN state 0.01 s later."""
    for eng in (fw(), mc()):
        for name in ("SIM_V_MIN", "SIM_V_MAX", "SIM_ACC_MAX"):
            assert param_errors(send(eng, 0, ParamSet(1, 1, name, INF, 9)))
        fly(eng, 2.0)
        assert np.abs(eng.fleet.state[:, 3:5]).max() <= eng.params.array("SIM_V_MAX").max()


def test_limit_pairs_must_stay_ordered() -> None:
    eng = mc()
    assert param_errors(send(eng, 0, ParamSet(1, 1, "SIM_VZ_MIN", 3.4e38, 9)))
    assert param_errors(send(eng, 0, ParamSet(1, 1, "SIM_V_MIN", 20.0, 9)))  # > V_MAX 15
    assert param_errors(send(eng, 0, ParamSet(1, 1, "SIM_V_MAX", 0.0, 9)))  # = V_MIN 0
    assert not param_errors(send(eng, 0, ParamSet(1, 1, "SIM_V_MIN", 2.0, 9)))
    assert eng.params.get(0, "SIM_V_MIN") == 2.0
    assert eng.params.get(1, "SIM_V_MIN") == 0.0  # per vehicle
    f = fw()
    assert param_errors(send(f, 0, ParamSet(1, 1, "SIM_V_MAX", 5.0, 9)))  # < V_MIN 10
    assert not param_errors(send(f, 0, ParamSet(1, 1, "SIM_V_MAX", 12.0, 9)))
    assert f.params.get(0, "SIM_V_MAX") == 12.0
    fly(f, 1.0)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("COM_OF_LOSS_T", 1e9),
        ("SIM_TAU_V", 0.0),
        ("SIM_TAU_Z", -1.0),
        ("MPC_XY_CRUISE", 1e6),
        ("NAV_ACC_RAD", 3.4e38),
        ("SIM_OMEGA_MAX", 0.0),
        ("SIM_CLAMP_SP", 2.0),
        ("SIM_VZ_MAX", 1e4),
    ],
)
def test_values_outside_the_documented_range_are_refused(name: str, value: float) -> None:
    eng = mc()
    before = eng.params.get(0, name)
    ptype = int(eng.params.by_name[name].type)
    wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == 6 else value
    out = send(eng, 0, ParamSet(1, 1, name, wire, ptype))
    assert param_errors(out)[0].values["error"] == MavParamError.VALUE_OUT_OF_RANGE
    assert eng.params.get(0, name) == before


def test_unknown_and_read_only_parameters() -> None:
    eng = mc()
    out = send(eng, 0, ParamSet(1, 1, "NO_SUCH_PARAM", 1.0, 9))
    assert [e.values["error"] for e in param_errors(out)] == [MavParamError.DOES_NOT_EXIST]
    assert not [m for m in out if isinstance(m, ParamValue)]
    out = send(eng, 0, ParamSet(1, 1, "MAV_SYS_ID", 9.0, 6))
    assert [e.values["error"] for e in param_errors(out)] == [MavParamError.READ_ONLY]
    (pv,) = [m for m in out if isinstance(m, ParamValue)]
    assert wire_to_value(6, pv.param_value) == 1
    out = send(eng, 0, ParamRequestRead(1, 1, "", 5000))
    assert [e.values["error"] for e in param_errors(out)] == [MavParamError.DOES_NOT_EXIST]


def test_do_change_speed_cannot_push_cruise_out_of_range() -> None:
    eng = mc()
    for speed in (1e-45, INF, NAN, -3.0):
        out = send(eng, 0, CommandLong(1, 1, MavCmd.DO_CHANGE_SPEED, 0, 1, speed, -1, 0, 0, 0, 0))
        assert ack_of(out).result == MavResult.DENIED
    assert eng.params.get(0, "MPC_XY_CRUISE") == MULTICOPTER.cruise_speed


# ------------------------------------------------------------------------ commands


def test_three_thousand_random_command_longs_are_all_acked() -> None:
    """The issue's experiment: 56 of 3000 random COMMAND_LONGs killed the process."""
    rng = random.Random(3000)
    pool = [NAN, INF, -INF, -1.0, 0.0, 1.0, 70000.0, 1e30, 3.4e38, 21196.0, 2.0**31]
    eng = fw()
    commands = [int(c) for c in MavCmd]
    for i in range(3000):
        cmd = rng.choice(commands) if rng.random() < 0.8 else rng.randrange(65536)
        p = [rng.choice(pool) if rng.random() < 0.6 else rng.uniform(-1e5, 1e5) for _ in range(7)]
        ack = ack_of(send(eng, i % 2, CommandLong(i % 2 + 1, 1, cmd, 0, *p)))
        assert ack.command == cmd
        eng.step()  # 100 commands per sim second per vehicle: inside the work budget
    st = eng.rx_stats()
    assert st["handler_error"] == 0 and st["encode_error"] == 0
    assert st["command_unsupported"] > 0 and st["command_refused"] > 0
    fly(eng, 1.0)


def test_a_reply_that_cannot_be_encoded_becomes_command_ack_failed(monkeypatch) -> None:
    """The guarantee behind every handler: an encoding error is a refusal, not a crash."""
    eng = mc()
    real = eng.surface.command

    def bad_reply(k, command, p):  # a handler bug: a field that does not fit uint16
        if command == MavCmd.GET_MESSAGE_INTERVAL:
            return MavResult.ACCEPTED, [MessageInterval(message_id=70000, interval_us=1)]
        return real(k, command, p)

    monkeypatch.setattr(eng.surface, "command", bad_reply)
    seq_before = int(eng.seq[0])
    out = send(eng, 0, CommandLong(1, 1, MavCmd.GET_MESSAGE_INTERVAL, 0, 33, *[0.0] * 6))
    assert ack_of(out).result == MavResult.FAILED
    assert not [m for m in out if isinstance(m, MessageInterval)]
    assert eng.rx_stats()["encode_error"] == 1
    assert int(eng.seq[0]) == (seq_before + 1) % 256  # only the ACK used a sequence number


def test_a_handler_that_raises_becomes_a_refusal(monkeypatch) -> None:
    eng = mc()

    def boom(k, command, p):
        raise ZeroDivisionError("a handler bug")

    monkeypatch.setattr(eng.surface, "command", boom)
    out = send(eng, 0, CommandLong(1, 1, MavCmd.NAV_LAND, 0, *[0.0] * 7))
    assert ack_of(out).result == MavResult.FAILED
    assert eng.rx_stats()["handler_error"] == 1
    fly(eng, 0.2)


def test_implausible_setpoints_and_takeoff_altitudes_are_refused() -> None:
    from protocol.messages import SetPositionTargetLocalNed

    eng = mc()
    assert ack_of(send(eng, 0, CommandLong(1, 1, MavCmd.NAV_TAKEOFF, 0, *[NAN] * 6, 3e38)))
    assert eng.rx_stats()["command_refused"] == 1
    for x, vx in ((1e7, 0.0), (0.0, 3e38), (0.0, 1e5)):  # beyond MAX_SPEED (1e4 m/s)
        mask = 0x0DF8 if vx == 0.0 else 0x0DC7
        send(
            eng, 0, SetPositionTargetLocalNed(0, 1, 1, 1, mask, x, 0, -10, vx, 0, 0, 0, 0, 0, 0, 0)
        )
    assert eng.rx_stats()["setpoint_refused"] == 3
    assert eng.fleet.sp_kind[0] == 0  # none reached the autopilot


# --------------------------------------------------------------------- missions


def _item(seq: int, count: int = 3) -> MissionItemInt:
    return MissionItemInt(
        1, 1, seq, 6, 16, int(seq == 0), 1, 0, 1, 0, NAN, 473977420, 85455940, 20, 0
    )


def test_mission_with_an_absurd_altitude_is_rejected() -> None:
    eng = mc()
    send(eng, 0, MissionCount(1, 1, 2, 0))
    send(eng, 0, _item(0))
    bad = MissionItemInt(1, 1, 1, 6, 16, 0, 1, 0, 1, 0, NAN, 473977420, 85455940, 3e38, 0)
    (ack,) = [m for m in send(eng, 0, bad) if isinstance(m, MissionAck)]
    assert ack.type == MavMissionResult.INVALID_PARAM7
    assert eng.rx_stats()["mission_refused"] == 1 and not eng.missions.store.items[0]


def test_a_third_party_cannot_restart_an_upload_in_progress() -> None:
    eng = mc()
    (req,) = send(eng, 0, MissionCount(1, 1, 3, 0))
    assert isinstance(req, MissionRequestInt) and req.seq == 0
    send(eng, 0, _item(0))
    out = send(eng, 0, MissionCount(1, 1, 1, 0), peer="evil", who=HOSTILE)
    assert [m.type for m in out if isinstance(m, MissionAck)] == [MavMissionResult.DENIED]
    send(eng, 0, _item(1))
    (ack,) = [m for m in send(eng, 0, _item(2)) if isinstance(m, MissionAck)]
    assert ack.type == MavMissionResult.ACCEPTED and len(eng.missions.store.items[0]) == 3


# -------------------------------------------------------------------- work budget


def _position_frames(out) -> np.ndarray:
    """Vehicles that sent LOCAL_POSITION_NED in one step's output."""
    return np.array(
        [k for k, d in out.datagrams() for m in Decoder().decode(bytes(d)) if m.msg_id == LPN],
        dtype=int,
    )


def test_param_list_flood_is_bounded_and_honest_requests_still_answered() -> None:
    """100 PARAM_REQUEST_LIST/s per vehicle (the issue's flood) for 10 s of sim time."""
    cfg = RxBudget()
    eng = mc(3, rx_budget=cfg)
    flood = encode(ParamRequestList(0, 0), **HOSTILE)
    sent = got = 0
    per_vehicle_pos = np.zeros(3, dtype=int)
    honest_answered = 0
    steps = round(10.0 / eng.config.dt)
    for step in range(steps):
        if True:  # 100/s per vehicle (one per 10 ms step)
            for k in range(3):
                sent += len(flood)
                got += sum(len(r) for r in eng.receive(k, flood, "attacker"))
        if step % 100 == 50:  # the honest GCS reads one parameter per second
            out = send(eng, 0, ParamRequestRead(1, 1, "SIM_V_MAX", -1), peer="gcs")
            honest_answered += any(isinstance(m, ParamValue) for m in out)
        np.add.at(per_vehicle_pos, _position_frames(eng.step()), 1)
    st = eng.rx_stats()
    assert st["budget_messages"] + st["budget_bytes"] > 0
    assert honest_answered == 10  # every honest request was answered
    assert (per_vehicle_pos == 500).all()  # 50 Hz exactly, for every vehicle
    # the attacker's replies are bounded by its own budget, not by what it asks for
    assert got <= 3 * (cfg.bytes_per_s * 10.0 + cfg.bytes_burst) + 3 * 4096
    requested = 1000 * 3 * 1100  # what 100 lists/s would have returned (~1.1 KB each)
    assert got < requested / 2


def test_mission_flood_and_oversize_datagrams_are_dropped_and_counted() -> None:
    eng = mc(1)
    count = encode(MissionCount(1, 1, 2000, 0), **HOSTILE)
    items = b"".join(encode(_item(i), **HOSTILE) for i in range(4))
    huge = (count + items) * (65000 // len(count + items))
    assert len(huge) > 60_000
    datagrams_before = eng.decoders[0].counters.datagrams
    assert eng.receive(0, huge, "attacker") == []
    assert eng.decoders[0].counters.datagrams == datagrams_before  # not even decoded
    assert eng.rx_stats()["oversize"] == 1
    for _step in range(500):  # 5 s: 40 COUNT+items datagrams per step
        for _ in range(40):
            eng.receive(0, count + items, "attacker")
        eng.step()
    st = eng.rx_stats()
    assert st["budget_messages"] + st["budget_bytes"] > 0
    handled = eng.decoders[0].counters.messages - st["budget_messages"]
    assert handled <= RxBudget().vehicle_factor * (400 * 5.0 + 200) + 1
    assert np.isfinite(eng.fleet.state).all()


# --------------------------------------------------------------------------- UDP


class _Client:
    """A UDP socket that records what it receives (decoded), with its arrival times."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.dec = Decoder()
        self.received: list[tuple[float, Message]] = []
        self.changed = asyncio.Event()
        loop = asyncio.get_running_loop()
        loop.add_reader(self.sock.fileno(), self._read)
        self.loop = loop

    def _read(self) -> None:
        for _ in range(256):
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            t = self.loop.time()
            self.received += [(t, m) for m in self.dec.decode(data)]
            self.changed.set()

    def send(self, data: bytes) -> None:
        with contextlib.suppress(BlockingIOError):
            self.sock.sendto(data, self.dest)

    def close(self) -> None:
        self.loop.remove_reader(self.sock.fileno())
        self.sock.close()


async def _serve(engine: SitlEngine, **kw):
    server = SitlServer(engine, **kw)
    task = asyncio.create_task(server.run(), name="sitl-server")
    async with asyncio.timeout(5):
        await server.ready.wait()
    return server, task


async def _stop(server: SitlServer, task: asyncio.Task) -> None:
    server.stop()
    async with asyncio.timeout(5):
        await task


def test_a_sender_becomes_a_peer_only_after_a_valid_frame() -> None:
    async def main() -> None:
        base = free_port_block(1)
        eng = SitlEngine(FleetConfig(count=1, profile=MULTICOPTER), SimClock(0.01, speed=1.0))
        server, task = await _serve(eng, listen=("127.0.0.1", base))
        garbage, bad_crc, honest = (_Client(base) for _ in range(3))
        try:
            garbage.send(b"\x00")
            frame = bytearray(encode(Heartbeat(6, 8, 0, 0, 4, 3), **GCS))
            frame[-1] ^= 0xFF
            bad_crc.send(bytes(frame))
            honest.send(encode(Heartbeat(6, 8, 0, 0, 4, 3), **GCS))
            await asyncio.sleep(1.0)
            assert garbage.received == [] and bad_crc.received == []
            assert any(m.msg_id == LPN for _, m in honest.received)
            assert server.engine.rx_stats()["bad_crc"] == 1
        finally:
            for c in (garbage, bad_crc, honest):
                c.close()
            await _stop(server, task)

    asyncio.run(main())


async def _until(c: _Client, pred, timeout: float = 5.0) -> None:
    """Wait (bounded) until ``pred()`` holds, re-checking whenever ``c`` receives."""
    async with asyncio.timeout(timeout):
        while not pred():
            c.changed.clear()
            await c.changed.wait()


def _has(c: _Client, what) -> int:
    return sum(1 for _, m in c.received if what(m))


def _is_lpn(m: Message) -> bool:
    return m.msg_id == LPN


def test_peers_are_bounded_and_expire() -> None:
    async def main() -> None:
        base = free_port_block(1)
        eng = SitlEngine(FleetConfig(count=1, profile=MULTICOPTER), SimClock(0.01, speed=1.0))
        server, task = await _serve(eng, listen=("127.0.0.1", base), max_peers=2, peer_timeout=2.0)
        a, b, c = (_Client(base) for _ in range(3))
        hb = encode(Heartbeat(6, 8, 0, 0, 4, 3), **GCS)
        try:
            a.send(hb)
            b.send(hb)
            await _until(a, lambda: _has(a, _is_lpn))
            await _until(b, lambda: _has(b, _is_lpn))
            c.send(hb)  # the table is full of live peers: c is refused as a peer ...
            c.send(encode(CommandLong(1, 1, MavCmd.REQUEST_MESSAGE, 0, 0, *[0.0] * 6), **GCS))
            await _until(c, lambda: _has(c, lambda m: isinstance(m, CommandAck)))  # ... answered
            assert server.stats().rejected["peers_refused"] >= 1
            assert not _has(c, _is_lpn)
            await asyncio.sleep(2.2)  # a and b fall silent past the expiry
            c.send(hb)
            await _until(c, lambda: _has(c, _is_lpn))  # c is a peer now
            n_a = _has(a, _is_lpn)
            await asyncio.sleep(0.5)
            assert _has(a, _is_lpn) == n_a  # and a, silent, was forgotten
            # a peer that keeps talking stays a peer past the timeout (refreshed by every
            # valid frame, not only by the first)
            addr = c.sock.getsockname()
            ep = server.endpoints[0]
            always = True
            for i in range(60):  # 3 s > peer_timeout, sampled every 50 ms
                if i % 5 == 0:
                    c.send(hb)
                await asyncio.sleep(0.05)
                always &= addr in ep.peers()
            assert always
        finally:
            for x in (a, b, c):
                x.close()
            await _stop(server, task)

    asyncio.run(main())


def test_a_flood_under_the_rate_limit_keeps_the_position_stream() -> None:
    """100 PARAM_REQUEST_LIST/s, mission floods and 65 KB datagrams per vehicle: the
    honest GCS still gets LOCAL_POSITION_NED at >= 50 % of 50 Hz with no gap > 0.5 s of
    sim time (the issue measured 1.5 Hz and a 2.7 s gap)."""

    async def main() -> None:
        n = 3
        base = free_port_block(n)
        eng = SitlEngine(FleetConfig(count=n, profile=MULTICOPTER), SimClock(0.01, speed=1.0))
        server, task = await _serve(eng, listen=("127.0.0.1", base))
        honest = [_Client(base + k) for k in range(n)]
        attackers = [_Client(base + k) for k in range(n)]
        hb = encode(Heartbeat(6, 8, 0, 0, 4, 3), **GCS)
        plist = encode(ParamRequestList(0, 0), **HOSTILE)
        mission = encode(MissionCount(0, 0, 2000, 0), **HOSTILE) + b"".join(
            encode(_item(i), **HOSTILE) for i in range(8)
        )
        huge = mission * (65000 // len(mission))
        loop = asyncio.get_running_loop()
        try:
            for c in honest:
                c.send(hb)
            await asyncio.sleep(0.5)
            t0 = loop.time()
            i = 0
            while loop.time() - t0 < 4.0:
                for a in attackers:
                    a.send(plist)
                    a.send(mission)
                    if i % 10 == 0:
                        a.send(huge)
                if i % 100 == 0:
                    for c in honest:
                        c.send(hb)
                i += 1
                await asyncio.sleep(0.01)  # ~100 datagrams/s of each kind per vehicle
            t1 = loop.time()
            stats = server.stats()
        finally:
            for c in honest + attackers:
                c.close()
            await _stop(server, task)
        rej = eng.rejections
        delivered = [  # datagrams that reached the engine: decoded or dropped by it
            eng.decoders[k].counters.datagrams + rej.get("budget_bytes", k) + rej.get("oversize", k)
            for k in range(n)
        ]
        assert stats.rejected["oversize"] > 0 and min(delivered) >= 300, (delivered, stats)
        if min(delivered) >= 600:  # the flood got through at full strength: it hit the budget
            assert stats.rejected["budget_messages"] + stats.rejected["budget_bytes"] > 0, stats
        for c in honest:
            pos = [(t, m) for t, m in c.received if m.msg_id == LPN and t0 <= t <= t1]
            rate = len(pos) / (t1 - t0)
            assert rate >= 25.0, (rate, stats)
            boot = np.array([m.time_boot_ms for _, m in pos]) / 1000.0
            assert np.diff(boot).max() <= 0.5, np.diff(boot).max()

    asyncio.run(main())
