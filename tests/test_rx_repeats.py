"""The batched receive path's repeated HEARTBEATs and HOME_POSITIONs (issue 12, session 15).

A vehicle streams both at 1 Hz, nearly always the same fields: the batched path applies
a repeat in arrays (the time of the last HEARTBEAT; the home flags) instead of building a
message and calling its link. These tests drive the per-frame path (the oracle: every
frame through :meth:`VehicleLink.handle`) and the batched path, numpy and compiled, with
the same hostile streams of repeats, changes, a change and its revert in one flush, a
vehicle's datagrams on both sides of a per-frame one, moved and foreign homes, bad CRCs
and cut frames, and compare every piece of link state after each flush.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_rxbatch import ADDR, OTHER, _Clock, _Fleet

from gcs.service.link import VehicleLink
from gcs.service.rxbatch import compiled_kernels
from protocol.codec import Encoder
from protocol.messages import Heartbeat, HomePosition, LocalPositionNed, Statustext
from protocol.udp import Datagram

HBS = [
    dict(type=2, autopilot=12, base_mode=129, custom_mode=6 << 16),  # PX4 OFFBOARD armed
    dict(type=2, autopilot=12, base_mode=1, custom_mode=6 << 16),  # disarmed
    dict(type=2, autopilot=12, base_mode=129, custom_mode=3 << 16),  # another mode
    dict(type=2, autopilot=3, base_mode=129, custom_mode=4),  # ArduCopter GUIDED
    dict(type=1, autopilot=3, base_mode=129, custom_mode=15),  # ArduPlane GUIDED
]


def _state(f: _Fleet) -> list:
    per, foreign, junk, got = f.figures()
    extra = [
        (
            lk.home_open,
            lk.home_wanted,
            lk.status.home_lla,
            lk.status.sysid,
            dict(lk.rejected),
            float(f.table.last_heartbeat[lk.row]),
            f.table.hb_last[lk.row].tolist(),
            f.table.home_lla[lk.row].tolist(),
        )
        for lk in f.links
    ]
    return [per, foreign, junk, got, repr(extra)]  # repr: NaN equal to NaN


def _stream(seed: int, n: int, flushes: int = 14):
    """Flushes of datagrams (and the home flags to set before each): mostly repeats."""
    rng = np.random.default_rng(seed)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    boot = np.full(n, 107_000)
    last = [int(rng.integers(len(HBS))) for _ in range(n)]
    out = []
    autopilot_hbs = 0
    for _ in range(flushes):
        batch = []
        for _ in range(int(rng.integers(1, 3 * n))):
            k = int(rng.integers(n))
            boot[k] += 20
            frames = [enc[k].encode(LocalPositionNed(int(boot[k]), float(k), 0.0, -1.0))]
            kind = int(rng.integers(12))
            if kind < 6:  # the HEARTBEAT it sent last (the usual)
                frames.append(enc[k].encode(Heartbeat(**HBS[last[k]])))
                autopilot_hbs += 1
            elif kind == 6:  # a new one
                last[k] = int(rng.integers(len(HBS)))
                frames.append(enc[k].encode(Heartbeat(**HBS[last[k]])))
                autopilot_hbs += 1
            elif kind == 7:  # a change and its revert in one datagram
                other = int(rng.integers(len(HBS)))
                frames.append(enc[k].encode(Heartbeat(**HBS[other])))
                frames.append(enc[k].encode(Heartbeat(**HBS[last[k]])))
                autopilot_hbs += 2
            elif kind == 8:  # another component's (ignored)
                frames.append(Encoder(k + 1, 100).encode(Heartbeat(type=30, custom_mode=9)))
            lat = 473900000 + k * 100
            home = int(rng.integers(8))
            if home < 3:  # the home it has
                frames.append(enc[k].encode(HomePosition(latitude=lat, longitude=85400000)))
            elif home == 3:  # moved (refused, or taken after a reboot)
                frames.append(enc[k].encode(HomePosition(latitude=lat + 50, longitude=85400000)))
            elif home == 4:  # from another component
                frames.append(
                    Encoder(k + 1, 42).encode(HomePosition(latitude=lat, longitude=85400000))
                )
            if kind != 7:
                rng.shuffle(frames)
            d = b"".join(frames)
            fault = int(rng.integers(16))
            addr = ADDR
            if fault == 0:  # a flipped byte: that frame's CRC fails
                i = int(rng.integers(10, len(d)))
                d = d[:i] + bytes([d[i] ^ 0x5A]) + d[i + 1 :]
            elif fault == 1:  # cut
                d = d[: int(rng.integers(1, len(d)))]
            elif fault == 2:  # a STATUSTEXT: this datagram per frame, a round boundary
                d += enc[k].encode(Statustext(severity=6, text="x"))
            elif fault == 3:
                addr = OTHER  # an injector
            batch.append(Datagram(0, d, addr))
        flags = rng.integers(0, 2, (n, 2)).astype(bool) if rng.integers(3) == 0 else None
        out.append((batch, flags))
    return out, autopilot_hbs


def _fleets(n: int):
    kernels = compiled_kernels()
    clocks = [_Clock() for _ in range(3)]
    fleets = [
        _Fleet(n, clocks[0], batched=False),
        _Fleet(n, clocks[1], batched=True),
        _Fleet(n, clocks[2], batched=True, jit=kernels),
    ]
    return clocks, fleets if kernels is not None else fleets[:2]


def _counting_takes(f: _Fleet) -> list[int]:
    """Wrap every link's ``take`` to count its HEARTBEATs."""
    seen = [0]
    for lk in f.links:

        def take(msg, now, _take=lk.take):
            seen[0] += isinstance(msg, Heartbeat)
            return _take(msg, now)

        lk.take = take
    return seen


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(12))
def test_repeats_in_arrays_leave_the_links_as_the_per_frame_path(seed):
    n = 6
    clocks, fleets = _fleets(n)
    every, calls = _counting_takes(fleets[0]), _counting_takes(fleets[1])
    stream, sent = _stream(seed, n)
    for batch, flags in stream:
        if flags is not None:  # some links open to a new home, some wanting theirs
            for f in fleets:
                for lk in f.links:
                    lk.home_open, lk.home_wanted = (bool(x) for x in flags[lk.row])
        for c in clocks:
            c.t += 0.02
        for f in fleets:
            f.receive(batch)
        ref = _state(fleets[0])
        for f in fleets[1:]:
            assert _state(f) == ref
    assert fleets[1].rx.fast_datagrams > 0
    # the per frame path takes every autopilot HEARTBEAT from the vehicle's address; the
    # batched one leaves the repeats out (a HEARTBEAT message each)
    assert 0 < every[0] <= 2 * sent
    assert 0 < calls[0] < 0.8 * every[0]


def test_a_change_and_its_revert_in_one_flush_are_both_applied():
    """Vehicle 1 is in mode A; a flush holds HEARTBEATs B then A (both from its address):
    the status ends in A and its time is the flush's, as per frame; with B alone it ends in
    B (a repeat of the status before the flush is not taken for one after a change)."""
    for tail in ([HBS[2], HBS[0]], [HBS[2]], [HBS[0], HBS[2]], [HBS[0], HBS[0]]):
        clocks, fleets = _fleets(1)
        e = Encoder(1, 1)
        first = [Datagram(0, e.encode(Heartbeat(**HBS[0])), ADDR)]
        flush = [Datagram(0, e.encode(Heartbeat(**hb)), ADDR) for hb in tail]
        for batch in (first, flush):
            for c in clocks:
                c.t += 0.02
            for f in fleets:
                f.receive(batch)
            for f in fleets[1:]:
                assert _state(f) == _state(fleets[0])
        assert fleets[1].links[0].status.custom_mode == tail[-1]["custom_mode"]


def test_a_repeat_after_a_refused_heartbeat_is_applied_in_full(monkeypatch):
    """A HEARTBEAT whose handling failed part way (here: the dialect lookup raising)
    leaves no repeat key: the same HEARTBEAT again goes through the link, as per frame,
    and is then the key."""
    import gcs.service.link as link_mod

    clocks, fleets = _fleets(1)
    e = Encoder(1, 1)
    hb = Datagram(0, e.encode(Heartbeat(**HBS[0])), ADDR)
    with monkeypatch.context() as m:
        m.setattr(link_mod.dialects, "dialect", _raise)
        for f in fleets:
            f.receive([hb])
    for f in fleets:
        assert f.links[0].rejected.get("range") == 1
        assert (f.table.hb_last[0] == -1).all()  # part of the status set, not all of it
        assert f.links[0].status.custom_mode == HBS[0]["custom_mode"]
    for c in clocks:
        c.t += 0.02
    for f in fleets:
        f.receive([hb])  # applied in full now: the key is set
    ref = _state(fleets[0])
    for f in fleets[1:]:
        assert _state(f) == ref
        assert (f.table.hb_last[0] >= 0).all()
        assert f.table.engaged[0]  # PX4 OFFBOARD: the dialect and mode were set


def _raise(*_):
    raise ValueError("bad")


def test_the_repeat_key_is_what_the_status_holds():
    """After any HEARTBEAT applied in full, :attr:`LinkTable.hb_last` is the status's
    (system id, autopilot, type, custom mode, armed)."""
    lk = VehicleLink(0, 3, None, None, None, _Clock(), None)
    for hb in HBS:
        lk.take(Heartbeat(**hb, src_system=3, src_component=1), 1.0)
        st = lk.status
        want = [st.sysid, st.autopilot, st.mav_type, st.custom_mode, int(st.armed)]
        assert lk.table.hb_last[0].tolist() == want
