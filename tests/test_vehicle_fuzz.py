"""Fuzzing the simulated vehicles' bytes-in entry point (``SitlEngine.receive_from``).

Seeded random traffic (:mod:`vehicle_fuzzing`: random bytes, oversize datagrams, frames
of any message with random payload bytes and a valid CRC, COMMAND_LONG/INT, PARAM_SET
with NaN/inf/huge values, parameter and mission protocol messages, setpoints, many
frames per datagram), 10^5 datagrams in the default run (``VEHICLE_FUZZ_N`` scales
it), plus hypothesis properties. Every datagram must leave the engine with finite state
inside its own limits and parameters inside their ranges; no handler or encoding
error may occur; every command addressed to a vehicle gets exactly one COMMAND_ACK and
every refusal is counted, by kind, exactly once.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from vehicle_fuzzing import Envelope, HostileTraffic, check_invariants

from protocol.codec import Decoder, encode
from protocol.enums import MavCmd, MavResult
from protocol.messages import (
    CommandAck,
    CommandInt,
    CommandLong,
    GenericMessage,
    ParamSet,
    ParamValue,
)
from vehicle_sim.budget import RxBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.params import wire_to_value
from vehicle_sim.profiles import FIXED_WING, MULTICOPTER

FUZZ_N = int(os.environ.get("VEHICLE_FUZZ_N", "100000"))
GCS = {"system": 245, "component": 190}
RATES = {"ATTITUDE": 0.0, "GLOBAL_POSITION_INT": 10.0}  # lighter streams: the fuzz is the load

AIRBORNE = {
    "multicopter": (MULTICOPTER, np.array([[0, 0, 10, 1, 0, 0], [20, 0, 15, 0, 2, 0.5]], float)),
    "fixed-wing": (FIXED_WING, np.array([[0, 0, 100, 20, 0, 0], [50, 0, 120, 0, 25, 1]], float)),
}


def _engine(profile: str, **kw: object) -> SitlEngine:
    prof, init = AIRBORNE[profile]
    kw.setdefault("rates_hz", RATES)
    return SitlEngine(FleetConfig(count=2, profile=prof, initial_state=init, **kw))  # type: ignore[arg-type]


def _addressed(eng: SitlEngine, k: int, m: object) -> bool:
    return getattr(m, "target_system", 0) in (0, int(eng.sysids[k])) and getattr(
        m, "target_component", 0
    ) in (0, 1)


def _refusals(eng: SitlEngine, k: int, *kinds: str) -> int:
    return sum(eng.rejections.get(kind, k) for kind in kinds)


@pytest.mark.slow  # ~25 s of CPU per profile; the quick hostile-input tests stay in make test
@pytest.mark.timeout(600)
@pytest.mark.parametrize("profile", ["multicopter", "fixed-wing"])
def test_fuzz_engine_bytes_in(profile: str) -> None:
    """FUZZ_N/2 hostile datagrams per profile (no work budget: every message handled)."""
    eng = _engine(profile, rx_budget=None)
    env = Envelope.of(eng)
    names = tuple(s.name for s in eng.params.specs)
    traffic = HostileTraffic(
        seed=8 + len(profile), sysids=tuple(map(int, eng.sysids)), param_names=names
    )
    mine, theirs = Decoder(), Decoder()
    n = FUZZ_N // 2
    kinds: dict[str, int] = {}
    acks = 0
    for i in range(n):
        d = traffic.next()
        kinds[d.kind] = kinds.get(d.kind, 0) + 1
        k = i % 2
        sent = mine.decode(d.data) if d.kind in ("command", "param_set") else []
        before_cmd = _refusals(eng, k, "command_refused", "command_unsupported")
        before_par = eng.rejections.get("param_refused", k)
        m = sent[0] if len(sent) == 1 else None
        old = (
            eng.params.get(k, m.param_id)
            if isinstance(m, ParamSet) and m.param_id in eng.params.by_name
            else None
        )
        replies = eng.receive_from(k, d.data, d.peer).replies
        if m is not None and _addressed(eng, k, m):
            got = [r for x in replies for r in theirs.decode(x)]
            if isinstance(m, CommandLong | CommandInt):
                (ack,) = [r for r in got if isinstance(r, CommandAck)]
                assert ack.command == m.command
                assert (ack.target_system, ack.target_component) == (m.src_system, 190)
                assert ack.result in (0, 2, 3, 4), ack
                refused = _refusals(eng, k, "command_refused", "command_unsupported") - before_cmd
                assert refused == (ack.result != MavResult.ACCEPTED)
                acks += 1
            elif isinstance(m, ParamSet):
                errors = [
                    r for r in got if isinstance(r, GenericMessage) and r.msg_name == "PARAM_ERROR"
                ]
                refused = eng.rejections.get("param_refused", k) - before_par
                assert refused == len(errors) <= 1
                if errors and old is not None:
                    assert eng.params.get(k, m.param_id) == old or math.isnan(old)
                    (pv,) = [r for r in got if isinstance(r, ParamValue)]  # the unchanged echo
                    assert pv.param_id == m.param_id
                if not errors:
                    (pv,) = [r for r in got if isinstance(r, ParamValue)]
                    assert pv.param_id == m.param_id
        if i % 10 == 9:
            eng.step()
            check_invariants(eng, env)
    check_invariants(eng, env)
    stats = eng.rx_stats()
    assert stats["handler_error"] == 0 and stats["encode_error"] == 0, stats
    assert min(kinds.values()) > 0 and len(kinds) == 10, kinds
    assert acks > n // 10  # a good share of the commands reached a vehicle and were acked
    for kind in (
        "command_refused",
        "command_unsupported",
        "param_refused",
        "mission_refused",
        "setpoint_refused",
    ):
        assert stats[kind] > 0, (kind, stats)
    assert stats["malformed"] > 0 and stats["bad_crc"] > 0 and stats["other_sys"] > 0
    # the fleet kept flying: the clock advanced with every step and state is finite
    assert eng.clock.step == n // 10


def test_fuzz_with_work_budget_bounds_work_per_peer() -> None:
    """Hostile traffic far above the budget from 4 peers: the messages handled and the
    reply bytes of each vehicle stay within its aggregate budget per sim second."""
    cfg = RxBudget()
    eng = _engine("multicopter", rx_budget=cfg)
    env = Envelope.of(eng)
    names = tuple(s.name for s in eng.params.specs)
    traffic = HostileTraffic(seed=99, sysids=tuple(map(int, eng.sysids)), param_names=names)
    n = 20_000
    reply_bytes = np.zeros(2)
    for i in range(n):
        d = traffic.next()
        k = i % 2
        reply_bytes[k] += sum(len(r) for r in eng.receive_from(k, d.data, d.peer).replies)
        if i % 20 == 19:  # 1000 datagrams per sim second per vehicle
            eng.step()
            check_invariants(eng, env)
    t = eng.now()
    f = cfg.vehicle_factor
    stats = eng.rx_stats()
    assert stats["budget_messages"] + stats["budget_bytes"] > 0
    assert stats["handler_error"] == 0 and stats["encode_error"] == 0
    for k in range(2):
        handled = eng.decoders[k].counters.messages - eng.rejections.get("budget_messages", k)
        assert handled <= f * (cfg.messages_per_s * t + cfg.messages_burst) + 1
        # each reply may overdraw the bucket by one message's worth (< 4 KB)
        assert reply_bytes[k] <= f * (cfg.bytes_per_s * t + cfg.bytes_burst) + 4096


# ------------------------------------------------------------------------ properties

_SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_F32 = st.floats(width=32) | st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38])


@_SETTINGS
@given(data=st.binary(max_size=1500))
def test_any_bytes_never_raise(data: bytes) -> None:
    eng = _engine("multicopter")
    for k in range(2):
        eng.receive_from(k, data, ("127.0.0.1", 1))
    eng.step()
    check_invariants(eng)
    assert eng.rx_stats()["handler_error"] == 0


_PARAM_NAMES = [s.name for s in SitlEngine(FleetConfig(count=1, profile=MULTICOPTER)).params.specs]


@_SETTINGS
@given(
    profile=st.sampled_from(sorted(AIRBORNE)),
    name=st.sampled_from(_PARAM_NAMES),
    value=_F32,
    ptype=st.sampled_from([9, 6]),
)
def test_param_set_is_checked_and_a_refusal_changes_nothing(
    profile: str, name: str, value: float, ptype: int
) -> None:
    eng = _engine(profile)
    before = {n: eng.params.array(n).copy() for n in eng.params.values}
    out = [
        m
        for d in eng.receive(0, encode(ParamSet(1, 1, name, value, ptype), **GCS))
        for m in Decoder().decode(d)
    ]
    errors = [m for m in out if isinstance(m, GenericMessage) and m.msg_name == "PARAM_ERROR"]
    values = [m for m in out if isinstance(m, ParamValue)]
    assert len(values) == 1 and values[0].param_id == name
    spec = eng.params.by_name[name]
    wire = wire_to_value(spec.type, float(np.float32(value)))
    if errors:
        assert eng.rejections.get("param_refused") == 1
        for n, arr in before.items():
            np.testing.assert_array_equal(eng.params.array(n), arr)
    else:
        assert math.isfinite(wire) and spec.min <= wire <= spec.max
        assert eng.params.get(0, name) == wire
    for _ in range(50):
        eng.step()
    check_invariants(eng)


_COMMANDS = [int(c) for c in MavCmd] + [0, 9999, 65535]


@_SETTINGS
@given(
    command=st.sampled_from(_COMMANDS),
    params=st.lists(_F32, min_size=7, max_size=7),
    as_int=st.booleans(),
)
def test_every_command_gets_one_ack_and_the_state_stays_finite(
    command: int, params: list[float], as_int: bool
) -> None:
    eng = _engine("fixed-wing")
    if as_int:
        xy = [int(v) if math.isfinite(v) and abs(v) < 2**31 else 0 for v in params[4:6]]
        msg: CommandInt | CommandLong = CommandInt(
            1, 1, 6, command, 0, 0, *params[:4], *xy, params[6]
        )
    else:
        msg = CommandLong(1, 1, command, 0, *params)
    out = [m for d in eng.receive(0, encode(msg, **GCS)) for m in Decoder().decode(d)]
    acks = [m for m in out if isinstance(m, CommandAck)]
    assert len(acks) == 1 and acks[0].command == command
    assert acks[0].result in (MavResult.ACCEPTED, MavResult.DENIED, MavResult.UNSUPPORTED)
    for _ in range(100):
        eng.step()
    check_invariants(eng)
    assert eng.rx_stats()["encode_error"] == 0
