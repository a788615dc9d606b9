"""A seeded fuzz of the service's link ingestion: >= 10^5 hostile datagrams through decode,
the plausibility gate and the track update of one vehicle while its honest stream flows,
with the real controller and the last guard run on the tracks every few datagrams.

No sockets (the datagrams go straight into ``VehicleLink.handle``), so it runs in seconds.
Asserted: nothing raises, only plausible samples reach the track, the honest track stays
true, every setpoint that may be sent is finite and within the mission's limits, and the
counters name what was refused."""

import math
import random
from dataclasses import replace

import numpy as np
import pytest
from network_helpers import section4
from spoof_helpers import VEHICLE_ADDR, LinkBench

from gcs.core.controller import FormationController
from gcs.service.plausibility import GateBounds, SetpointGuard
from protocol.codec import Encoder
from protocol.messages import (
    CommandAck,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Timesync,
)

DATAGRAMS = 100_000
POOL = [math.nan, math.inf, -math.inf, 0.0, 1e6, -1e6, 3.4e38, -3.4e38, 1e-30]


def _value(rng: random.Random, honest: float) -> float:
    r = rng.random()
    if r < 0.3:
        return rng.choice(POOL)
    if r < 0.6:
        return honest + rng.uniform(-3.0, 3.0)  # plausible noise: may well be accepted
    return honest + rng.uniform(-1e4, 1e4)


def _hostile(rng: random.Random, b: LinkBench, honest: bytes) -> tuple[bytes, tuple]:  # noqa: PLR0911 (one return per datagram kind)
    """One hostile datagram and the address it comes from."""
    kind = rng.randrange(10)
    addr = VEHICLE_ADDR if rng.random() < 0.9 else ("127.0.0.1", rng.randrange(1024, 65535))
    enc = b.enc
    if rng.random() < 0.05:
        enc = Encoder(rng.choice([0, 2, 77, 255]), rng.choice([1, 1, 191]))
    if kind == 0:
        return rng.randbytes(rng.randrange(0, 300)), addr
    if kind == 1:  # a valid frame with flipped bits (mostly caught by the CRC)
        buf = bytearray(honest)
        for _ in range(rng.randrange(1, 4)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        return bytes(buf), addr
    if kind in (2, 3, 4, 5):  # positions with hostile fields and times
        h = b.position()
        r = rng.random()
        if r < 0.25:
            boot = rng.choice([0, 0xFFFFFF00, 0xFFFFFFFF, rng.randrange(1 << 32)])
        elif r < 0.5:
            boot = (h.time_boot_ms + rng.randrange(-20_000, 20_000)) & 0xFFFFFFFF
        else:
            boot = h.time_boot_ms
        m = LocalPositionNed(
            time_boot_ms=boot,
            x=_value(rng, h.x),
            y=_value(rng, h.y),
            z=_value(rng, h.z),
            vx=_value(rng, h.vx),
            vy=_value(rng, h.vy),
            vz=_value(rng, h.vz),
        )
        return enc.encode(m), addr
    if kind == 6:
        lat = rng.choice([rng.randrange(-(2**31), 2**31), round(b.home[0] * 1e7) + 1000])
        m = HomePosition(latitude=lat, longitude=rng.randrange(-(2**31), 2**31), altitude=0)
        return enc.encode(m), addr
    if kind == 7:  # TIMESYNC answers, some to requests really pending
        ts1 = rng.randrange(1 << 62)
        if b.link._ts_pending and rng.random() < 0.5:
            ts1 = rng.choice(list(b.link._ts_pending))
        tc1 = rng.choice([1, -(2**63), 2**63 - 1, rng.randrange(-(2**62), 2**62)])
        return enc.encode(Timesync(tc1=tc1, ts1=ts1)), addr
    if kind == 8:
        return enc.encode(
            Heartbeat(
                type=rng.randrange(256),
                autopilot=rng.randrange(256),
                base_mode=rng.randrange(256),
                custom_mode=rng.randrange(1 << 32),
                system_status=rng.randrange(256),
            )
        ), addr
    return enc.encode(CommandAck(command=rng.randrange(65536), result=rng.randrange(256))), addr


@pytest.mark.parametrize("seed", [1])
def test_a_hundred_thousand_hostile_datagrams_never_reach_a_setpoint(seed):
    rng = random.Random(seed)
    sc = section4()
    lim = sc.limits
    b = LinkBench(bounds=GateBounds.from_limits(lim))
    b.connect()
    b.fly(1.0)
    # the other five vehicles: honest, in the formation, flying the reference
    ctl = FormationController(replace(sc, initial_state=sc.initial_state))
    guard = SetpointGuard(sc)
    edges = ctl.edges
    x0 = sc.initial_state.copy()
    home_up = np.zeros(sc.n)
    home_up[0] = b.link.status.home_enu[2]
    sent_ok = 0
    honest_sent = honest_ok = 0
    honest = b.datagram(b.position()).data
    for k in range(DATAGRAMS):
        if k % 5 == 0:  # the honest stream: 50 Hz of the manual clock
            b.clock.t += 0.02
            honest = b.datagram(b.position()).data
            a0 = b.link.gate.accepted
            b.link.handle(b.datagram(b.position()))
            honest_sent += 1
            honest_ok += b.link.gate.accepted - a0
            if k % 500 == 0:
                b.timesync_round()
        data, addr = _hostile(rng, b, honest)
        b.link.handle(type(b.datagram())(0, data, addr))
        if k % 25 == 0:
            now = b.clock.now()
            tau = now - 10.0
            s = np.full(edges.rows, now - 0.05)
            reads = x0[edges.src].copy()
            own, _ = b.tracks.read(
                np.zeros(int((edges.src == 0).sum()), dtype=int), s[edges.src == 0]
            )
            reads[edges.src == 0] = own
            state = x0.copy()
            state[0], _ = b.tracks.read(np.array([0]), np.array([now]))
            cmd = ctl.command(tau, state, reads, s - 10.0, ctl.links(tau))
            assert np.isfinite(cmd.refs).all()  # the gate kept every NaN out of the track
            out, ok = guard.check(cmd.refs, state, home_up, np.ones(sc.n, dtype=bool))
            o = out[ok]
            assert np.isfinite(o).all()
            sp = np.hypot(o[:, 0], o[:, 1])
            assert (sp >= lim.v_min * (1 - 1e-6)).all() and (sp <= lim.v_max * (1 + 1e-6)).all()
            agl = o[:, 2] - home_up[ok]
            assert (agl >= 0).all() and (agl <= 10_000).all()
            assert (np.abs(o[:, 2] - state[ok, 2]) <= 2 * 30 + 5 + 1e-6).all()
            sent_ok += int(ok.sum())
    assert sent_ok == sc.n * (DATAGRAMS // 25)  # a feasible setpoint every time
    # only plausible samples entered the track: finite, within the vehicle's limits
    S = np.array([st for _, st in b.samples])
    assert np.isfinite(S).all()
    assert (np.hypot(S[:, 3], S[:, 4]) <= lim.v_max + 5).all()
    # the honest stream was not pushed out: (nearly) every honest sample was accepted
    assert honest_ok >= 0.95 * honest_sent, (honest_ok, honest_sent)
    # and the track still says where the vehicle is
    t = b.clock.now()
    got, _ = b.tracks.read(np.array([0]), np.array([t]))
    true = b.position()
    h = b.link.status.home_enu
    assert got[0, :3] == pytest.approx([h[0] + true.y, h[1] + true.x, h[2] - true.z], abs=10.0)
    rej = b.link.rejected
    for kind in ("non_finite", "future", "past", "teleport", "velocity", "sysid", "peer"):
        assert rej.get(kind, 0) > 100, rej
    assert rej.get("home_change", 0) + rej.get("range", 0) > 100, rej
    assert b.link.decoder.counters.bad_crc > 100
