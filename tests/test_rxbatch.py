"""The batched receive path (gcs/service/rxbatch.py) against the per-frame path.

Oracles: pymavlink's checksum for the batched CRC, the per-frame Decoder for framing and
payload zero-extension, the set-based sequence estimator the links used before for
SeqLoss, TelemetryGate for GateArray, and the whole per-frame path (VehicleLink.handle,
SharedPort.dispatch) for BatchReceiver: the same accepted samples, in each vehicle's
order, and the same counters, on random honest and hostile batches.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.service.fleet_links import SharedPort
from gcs.service.gatebatch import KIND_INDEX, GateArray
from gcs.service.link import VehicleLink
from gcs.service.plausibility import REJECT_KINDS, GateBounds, TelemetryGate
from gcs.service.rxbatch import BatchReceiver
from gcs.service.rxtable import LinkTable
from gcs.service.seqloss import SeqLoss
from protocol import framebatch as fb
from protocol.codec import BatchEncoder, Decoder, Encoder, frame_spans
from protocol.crc import mcrf4xx
from protocol.geo import LocalFrame
from protocol.messages import (
    Attitude,
    GlobalPositionInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Statustext,
    SysStatus,
    Timesync,
)
from protocol.udp import Datagram

# --- the batched codec ----------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=40))
def test_crc_rows_is_pymavlinks_checksum(chunks):
    w = max(len(c) for c in chunks)
    w += w & 1
    rows = np.zeros((len(chunks), w), dtype=np.uint8)
    for i, c in enumerate(chunks):
        rows[i, w - len(c) :] = np.frombuffer(c, dtype=np.uint8)
    got = fb.crc_rows(rows, np.array([len(c) for c in chunks]))
    assert got.tolist() == [mcrf4xx(c) for c in chunks]


def _frames(rng, n):
    enc = Encoder(7, 1)
    out = []
    for k in range(n):
        kind = rng.integers(4)
        if kind == 0:  # zeros at the end: MAVLink 2 truncates the payload
            m = LocalPositionNed(time_boot_ms=k, x=float(rng.normal()), vz=0.0)
        elif kind == 1:
            m = LocalPositionNed(k, *(float(v) for v in rng.normal(size=6)))
        elif kind == 2:
            m = Attitude(time_boot_ms=k, roll=float(rng.normal()))
        else:
            m = LocalPositionNed(time_boot_ms=0)  # all zeros: one payload byte
        out.append(enc.encode(m))
    return out


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_walk_crc_and_payloads_match_the_decoder(seed):
    rng = np.random.default_rng(seed)
    frames = _frames(rng, 40)
    dgs = []
    for _ in range(25):
        d = b"".join(frames[j] for j in rng.integers(0, len(frames), rng.integers(1, 4)))
        fault = rng.integers(6)
        if fault == 1:  # a flipped byte (bad CRC, or a header that no longer frames)
            i = int(rng.integers(len(d)))
            d = d[:i] + bytes([d[i] ^ 0x41]) + d[i + 1 :]
        elif fault == 2:
            d = d[: int(rng.integers(len(d)))]
        elif fault == 3:
            d = d + b"\x00junk"
        dgs.append(d)
    buf, starts, ends = fb.pack(dgs)
    w = fb.walk(buf, starts, ends)
    extra = fb.crc_extras(w.msgid)
    known = extra >= 0
    good = known & fb.crc_ok(buf, w.start, w.plen, extra)
    lpn = good & (w.msgid == LocalPositionNed.msg_id)
    rec = fb.payload_rows(buf, w.start[lpn], w.plen[lpn], BatchEncoder(LocalPositionNed).dtype)
    got = iter(rec.tolist())
    for d, (ok, s, e) in enumerate(zip(w.ok, starts, ends, strict=True)):
        dec = Decoder()
        msgs = dec.decode(bytes(buf[s:e]))
        if not ok:
            continue  # the per-frame decoder's business
        frames_here = w.dg == d
        assert int((good & frames_here).sum()) == len(msgs) == dec.counters.messages
        assert int((known & ~good & frames_here).sum()) == dec.counters.bad_crc
        assert int((~known & frames_here).sum()) == dec.counters.unknown_msgid
        for m in msgs:
            if isinstance(m, LocalPositionNed):
                want = (m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz)
                assert next(got) == want


def test_walk_leaves_signed_mavlink1_and_cut_datagrams_to_the_decoder():
    f = Encoder(7, 1).encode(LocalPositionNed(time_boot_ms=1, x=1.0))
    signed = f[:2] + b"\x01" + f[3:] + bytes(13)
    v1 = b"\xfe" + f[1:]
    w = fb.walk(*fb.pack([f, signed, v1, f[:-1], f + f, b""])[0:3])
    assert w.ok.tolist() == [True, False, False, False, True, False]
    assert w.dg.tolist() == [0, 4, 4]


# --- sequence numbers -----------------------------------------------------------------


class _SetOracle:
    """The links' sequence estimator before SeqLoss (a set of unwrapped numbers)."""

    def __init__(self):
        self.max = None
        self.first = 0
        self.recent: set[int] = set()
        self.unique = 0

    def count(self, seq):
        if self.max is None:
            self.max = self.first = seq
            self.recent = {seq}
            self.unique = 1
            return
        ext = self.max + ((seq - self.max + 128) & 0xFF) - 128
        if ext in self.recent or ext < self.max - 200:
            return
        self.recent.add(ext)
        self.unique += 1
        self.max = max(self.max, ext)

    @property
    def lost(self):
        return 0 if self.max is None else max(0, self.max - self.first + 1 - self.unique)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_seqloss_batches_count_as_the_set_oracle(seed):
    rng = np.random.default_rng(seed)
    n = 4
    oracle = [_SetOracle() for _ in range(n)]
    batch, one = SeqLoss(n), SeqLoss(n)
    nxt = rng.integers(0, 256, n)
    for _ in range(30):
        rows, seqs = [], []
        for _ in range(int(rng.integers(1, 25))):
            r = int(rng.integers(n))
            mode = rng.integers(10)
            if mode < 6:
                nxt[r] += rng.integers(1, 4)  # in order, with gaps
                s = nxt[r]
            elif mode < 8:
                s = nxt[r] - rng.integers(0, 260)  # late, duplicate or far behind
            else:
                s = rng.integers(0, 256)  # anything
            rows.append(r)
            seqs.append(int(s) & 0xFF)
        batch.count(np.array(rows), np.array(seqs))
        for r, s in zip(rows, seqs, strict=True):
            oracle[r].count(s)
            one.count_one(r, s)
        want = [o.lost for o in oracle]
        assert batch.lost().tolist() == want == one.lost().tolist()
        assert batch.unique.tolist() == [o.unique for o in oracle]


# --- the gate -------------------------------------------------------------------------

B = GateBounds(v_max=30.0, vz_max=5.0, reanchor_after=4)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_gate_array_gives_telemetry_gates_verdicts(seed):
    rng = np.random.default_rng(seed)
    n = 5
    ref = [TelemetryGate(B) for _ in range(n)]
    arr = GateArray([B] * n)
    one = GateArray([B] * n)  # the per-frame path's scalar form
    pos = rng.normal(0, 100, (n, 3))
    t = np.zeros(n)
    for step in range(60):
        now = step * 0.02
        rows = rng.choice(n, int(rng.integers(1, n + 1)), replace=False)
        ts = np.empty(rows.size)
        ss = np.empty((rows.size, 6))
        for j, r in enumerate(rows):
            t[r] += 0.02
            pos[r] += rng.normal(0, 0.3, 3)
            s = np.r_[pos[r], rng.normal(0, 3, 3)]
            tt = t[r]
            fault = rng.integers(12)
            if fault == 0:
                s[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
            elif fault == 1:
                s[:3] += rng.normal(0, 500, 3)  # a teleport (or a new track, repeated)
            elif fault == 2:
                s[:3] = 2e5
            elif fault == 3:
                tt = now + rng.choice([5.0, -50.0])  # far future or past
            elif fault == 4:
                s[3:] *= 100  # too fast
            elif fault == 5:
                tt = t[r] - 0.04  # older than the last accepted
            elif fault == 6:
                s = np.full(6, 3.4e38)
            ts[j], ss[j] = tt, s
        code = arr.check(rows, ts, ss, now)
        for j, r in enumerate(rows):
            want = ref[r].check(ts[j], ss[j], now)
            assert code[j] == (0 if want is None else KIND_INDEX[want])
            assert one.check_one(int(r), float(ts[j]), ss[j], now) == code[j]
        if rng.integers(20) == 0:
            r = int(rng.integers(n))
            ref[r].reset()
            arr.reset(r)
            one.reset(r)
    for r in range(n):
        assert arr.accepted[r] == ref[r].accepted and arr.reanchored[r] == ref[r].reanchored
        for kind in REJECT_KINDS:
            assert arr.counts[r, KIND_INDEX[kind]] == ref[r].counts[kind]
    assert np.array_equal(one.counts, arr.counts) and np.array_equal(one.last_s, arr.last_s)


# --- the whole path: BatchReceiver against VehicleLink.handle / SharedPort.dispatch ----


class _Endpoint:
    target = None

    def send(self, data):
        pass

    def send_to(self, data, addr):
        pass


class _Clock:
    def __init__(self):
        self.t = 100.0

    def now(self):
        return self.t


ORIGIN = (47.39, 8.54, 488.0)
ADDR = ("10.0.0.1", 5000)
OTHER = ("10.0.0.2", 5000)


class _Fleet:
    """Links of vehicles 1..n on one shared port, placed (home, clock offset)."""

    def __init__(self, n, clock, batched, homed=None, jit=None):
        self.table = LinkTable([B] * n)
        self.got: list[tuple[int, float, tuple]] = []
        self.links = [
            VehicleLink(
                k,
                k + 1,
                _Endpoint(),
                Encoder(255, 190),
                LocalFrame(*ORIGIN),
                clock,
                self._one,
                table=self.table,
                row=k,
            )
            for k in range(n)
        ]
        self.port = SharedPort(("udpin", "0.0.0.0", 1), _Endpoint(), self.links)
        self.rx = (
            BatchReceiver(
                self.links,
                self.table,
                [self.port.dispatch],
                [self.port],
                [None],
                clock,
                self._many,
                jit,
            )
            if batched
            else None
        )
        for lk in self.links:
            lk.timesync.add(99.0, 99.0 + 7.0 + 0.005, 99.01)  # offset ~7 s
            lk.publish_placement()
            if homed is not None and not homed[lk.index]:
                continue  # its HOME_POSITION comes in the batches
            home = HomePosition(latitude=473900000 + lk.index * 100, longitude=85400000)
            self.receive([Datagram(0, Encoder(lk.expected_sysid, 1).encode(home), ADDR)])

    def _one(self, i, t, s):
        self.got.append((i, t, tuple(s.tolist())))

    def _many(self, rows, t, states, now):
        for i, tt, s in zip(rows.tolist(), t.tolist(), states, strict=True):
            self._one(i, tt, s)

    def receive(self, batch):
        if self.rx is None:
            for dg in batch:
                self.port.dispatch(dg)
        else:
            self.rx.receive(batch)

    def figures(self):
        per = []
        for lk in self.links:
            per.append(
                (
                    lk.samples,
                    dict(lk.rejected),
                    lk.gate.accepted,
                    lk.lost,
                    lk.unique_frames,
                    lk.decode_counts(),
                    lk.last_position_rx,
                    lk.resync_wanted,
                    lk._clock_last,
                    lk.peer,
                    lk.status.last_heartbeat,
                    (lk.status.mode, lk.status.armed, lk.status.custom_mode, lk.status.autopilot),
                    (lk.status.mav_type, lk.status.sysid),
                    (
                        int(self.table.dialect[lk.row]),
                        bool(self.table.engaged[lk.row]),
                        float(self.table.last_heartbeat[lk.row]),
                    ),
                    lk.timesync.offset if lk.timesync.ready else None,
                    None if lk.status.home_enu is None else lk.status.home_enu.tolist(),
                    lk.resyncs,
                    len(lk.reboot_times),
                )
            )
        by_vehicle = sorted(self.got, key=lambda g: g[0])  # stable: each vehicle's order
        return per, self.port.foreign, self.port.junk, by_vehicle


def _batches(seed, n, hostile):
    rng = np.random.default_rng(seed)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    pos = rng.normal(0, 50, (n, 3))
    boot = np.full(n, 107_000)  # ~ the service clock + the offset (7 s)
    batches = []
    for _ in range(12):
        batch = []
        for _ in range(int(rng.integers(1, 3 * n))):
            k = int(rng.integers(n))
            boot[k] += 20
            pos[k] += rng.normal(0, 0.2, 3)
            lpn = dict(
                time_boot_ms=int(boot[k]),
                x=float(pos[k, 0]),
                y=float(pos[k, 1]),
                z=float(pos[k, 2]),
                vx=float(rng.normal()),
                vy=float(rng.normal()),
                vz=0.0 if rng.integers(2) else float(rng.normal()),
            )
            addr = ADDR
            extra = [Attitude(time_boot_ms=int(boot[k]), roll=0.1)]
            if rng.integers(3) == 0:
                extra.append(GlobalPositionInt(time_boot_ms=int(boot[k]), lat=1, lon=2))
            if rng.integers(15) == 0:
                extra.append(SysStatus())
            if rng.integers(8) == 0:  # PX4 or ArduPilot, armed or not, in some mode
                extra.append(
                    Heartbeat(
                        type=2,
                        autopilot=int(rng.choice([12, 3])),
                        base_mode=int(rng.choice([1, 129])),
                        custom_mode=int(rng.choice([6 << 16, 4, 3 << 16, 0])),
                    )
                )
            fault = int(rng.integers(20)) if hostile else 99
            if fault == 0:
                lpn["x"] = float(rng.choice([np.nan, np.inf, 3.4e38]))
            elif fault == 1:
                lpn["y"] += 5000.0  # a teleport
            elif fault == 2:
                lpn["time_boot_ms"] = int(boot[k]) + 60_000  # far future
            elif fault == 3:
                lpn["time_boot_ms"] = max(0, int(boot[k]) - 30_000)  # far past
            elif fault == 4:
                lpn["vx"] = 900.0
            frames = [enc[k].encode(LocalPositionNed(**lpn))]
            frames += [enc[k].encode(m) for m in extra]
            rng.shuffle(frames)
            d = b"".join(frames)
            if fault == 5:  # a flipped payload byte: bad CRC
                i = 10 + int(rng.integers(5))
                d = d[:i] + bytes([d[i] ^ 0xFF]) + d[i + 1 :]
            elif fault == 6:
                d = d[: int(rng.integers(1, len(d)))]
            elif fault == 7:
                d = b"\x13\x37" + d
            elif fault == 8:
                addr = OTHER  # an injector on another address
            elif fault == 9:  # another system's frame inside the vehicle's datagram
                d += Encoder((k + 1) % n + 1, 1).encode(LocalPositionNed(time_boot_ms=5))
            elif fault == 10:  # a position from another component
                d += Encoder(k + 1, 42).encode(LocalPositionNed(time_boot_ms=int(boot[k])))
            elif fault == 11:  # a system not in the fleet
                d = Encoder(200, 1).encode(LocalPositionNed(time_boot_ms=1))
            elif fault == 12:  # an unknown message id
                f = bytearray(enc[k].encode(Attitude(time_boot_ms=1)))
                f[7:10] = b"\xaa\xaa\x0f"
                d += bytes(f)
            elif fault == 13 and batch:  # a replayed datagram
                batch.append(batch[int(rng.integers(len(batch)))])
                continue
            elif fault == 15:  # a HEARTBEAT from another component (the camera's)
                d += Encoder(k + 1, 100).encode(Heartbeat(type=30, custom_mode=4))
            elif fault == 14:  # a signed-looking frame (no verifier: skipped unverified)
                f = enc[k].encode(Attitude(time_boot_ms=1))
                d += f[:2] + b"\x01" + f[3:] + bytes(13)
            batch.append(Datagram(0, d, addr))
        batches.append((batch, float(rng.uniform(0.01, 0.05))))
    return batches


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_batched_path_accepts_and_counts_as_the_per_frame_path(seed, hostile):
    n = 5
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(n, ca, batched=False), _Fleet(n, cb, batched=True)
    for batch, dt in _batches(seed, n, hostile):
        ca.t += dt
        cb.t += dt
        a.receive(batch)
        b.receive(batch)
        assert a.figures() == b.figures()
    assert b.rx.fast_datagrams > 0
    assert sum(s[0] for s in b.figures()[0]) > 0


def test_batched_path_sends_odd_datagrams_to_the_per_frame_path():
    clock = _Clock()
    f = _Fleet(3, clock, batched=True)
    e = Encoder(2, 1)
    f.rx.slow_datagrams = f.rx.fast_datagrams = 0
    good = e.encode(LocalPositionNed(time_boot_ms=107_020, x=1.0))
    text = e.encode(Statustext(severity=6, text="hello"))
    f.receive([Datagram(0, good, ADDR), Datagram(0, good + text, ADDR)])
    # a STATUSTEXT in the vehicle's second datagram: only that one goes per frame
    assert (f.rx.fast_datagrams, f.rx.slow_datagrams) == (1, 1)
    f.receive([Datagram(0, e.encode(LocalPositionNed(time_boot_ms=107_040, x=1.1)), ADDR)])
    assert f.rx.fast_datagrams == 2
    assert [g[0] for g in f.got] == [1, 1, 1]  # a repeated time: the tracks drop it
    assert f.got[0][1:] == f.got[1][1:]  # the fast one first, then the slow one
    assert math.isclose(f.got[-1][1], 107.04 - f.links[1].timesync.offset)


def test_heartbeats_take_the_batched_path_and_set_the_status_as_per_frame():
    """A vehicle's HEARTBEATs beside its positions: decoded in the batch (no datagram
    goes per frame), the link's status, mode, dialect and engaged flag as the per-frame
    path sets them, the last one of a flush winning; another component's is ignored."""
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(2, ca, batched=False), _Fleet(2, cb, batched=True)
    e = [Encoder(1, 1), Encoder(2, 1)]
    b.rx.slow_datagrams = b.rx.fast_datagrams = 0

    def dg(k, ms, **hb):
        pos = e[k].encode(LocalPositionNed(time_boot_ms=ms, x=float(k)))
        return Datagram(0, pos + e[k].encode(Heartbeat(type=2, **hb)), ADDR)

    camera = Encoder(2, 100).encode(Heartbeat(type=30, autopilot=3, custom_mode=4))
    batches = [
        [dg(0, 107_020, autopilot=12, base_mode=129, custom_mode=6 << 16)],
        [
            dg(0, 107_040, autopilot=12, base_mode=1, custom_mode=3 << 16),
            dg(1, 107_040, autopilot=3, base_mode=129, custom_mode=4),
            dg(0, 107_060, autopilot=12, base_mode=129, custom_mode=6 << 16),
            Datagram(0, camera, ADDR),
        ],
    ]
    for batch in batches:
        ca.t += 0.02
        cb.t += 0.02
        a.receive(batch)
        b.receive(batch)
        assert a.figures() == b.figures()
    assert b.rx.slow_datagrams == 0 and b.rx.fast_datagrams == 5
    st = [lk.status for lk in b.links]
    assert [s.armed for s in st] == [True, True]
    assert st[0].custom_mode == 6 << 16 and b.table.engaged.tolist() == [True, True]
    assert st[1].autopilot == 3  # the camera's HEARTBEAT did not overwrite it


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_a_repeated_home_beside_positions_keeps_the_batched_path(seed):
    """A vehicle's 1 Hz HOME_POSITION in its step's datagram: the home its link has
    takes the batched path (its flags cleared as per frame), a moved one, one from another
    component, or any home of a vehicle whose home moves in the same flush goes per frame
    and is refused or taken there; everything as the per-frame path has it."""
    rng = np.random.default_rng(seed)
    n = 4
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(n, ca, batched=False), _Fleet(n, cb, batched=True)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    boot = np.full(n, 107_000)
    plain = 0
    for _ in range(8):
        batch = []
        for _ in range(int(rng.integers(1, 3 * n))):
            k = int(rng.integers(n))
            boot[k] += 20
            frames = [enc[k].encode(LocalPositionNed(int(boot[k]), float(k), 0.0, -1.0))]
            kind = int(rng.integers(6))
            lat = 473900000 + k * 100
            if kind < 3:  # the home it has
                frames.append(enc[k].encode(HomePosition(latitude=lat, longitude=85400000)))
            elif kind == 3:  # moved (refused: no reboot)
                frames.append(enc[k].encode(HomePosition(latitude=lat + 50, longitude=85400000)))
            elif kind == 4:  # from another component
                frames.append(
                    Encoder(k + 1, 42).encode(HomePosition(latitude=lat, longitude=85400000))
                )
            rng.shuffle(frames)
            batch.append(Datagram(0, b"".join(frames), ADDR))
        for la, lb in zip(a.links, b.links, strict=True):  # some want their home again
            la.home_wanted = lb.home_wanted = bool(rng.integers(2))
        ca.t += 0.02
        cb.t += 0.02
        before = b.rx.fast_datagrams
        a.receive(batch)
        b.receive(batch)
        assert a.figures() == b.figures()
        assert [lk.home_wanted for lk in a.links] == [lk.home_wanted for lk in b.links]
        plain += b.rx.fast_datagrams - before
    assert plain > 0  # repeated homes took the batched path


def test_a_signing_link_keeps_the_per_frame_path():
    clock = _Clock()
    f = _Fleet(2, clock, batched=True)
    f.links[1].decoder = Decoder(verify_signature=lambda frame, sysid, compid: True)
    rx = BatchReceiver(
        f.links, f.table, [f.port.dispatch], [f.port], [None], clock, f._many
    )  # built after the decoder changed: the link's signing policy is read at set-up
    lpn = [Encoder(k + 1, 1).encode(LocalPositionNed(time_boot_ms=107_020, x=1.0)) for k in (0, 1)]
    rx.receive([Datagram(0, lpn[0], ADDR), Datagram(0, lpn[1], ADDR)])
    assert (rx.fast_datagrams, rx.slow_datagrams) == (1, 1)
    assert sorted(g[0] for g in f.got) == [0, 1]


def _mixed_batches(seed, n, links, heard):
    """Batches where each vehicle's position samples come between its own HEARTBEATs,
    HOME_POSITIONs (a vehicle's first home, a repeated one, a moved one), TIMESYNC answers
    (in line, outliers, a jump) and STATUSTEXTs, several of them per vehicle and batch."""
    rng = np.random.default_rng(seed)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    pos = rng.normal(0, 50, (n, 3))
    boot = np.full(n, 107_000)
    ts_seq = 1
    batches = []
    for _ in range(10):
        batch = []
        for _ in range(int(rng.integers(n, 6 * n))):
            k = int(rng.integers(n))
            kind = int(rng.integers(12))
            if kind < 6:
                boot[k] += 20
                pos[k] += rng.normal(0, 0.2, 3)
                m = LocalPositionNed(int(boot[k]), *(float(v) for v in pos[k]), 0.5, -0.2, 0.0)
                frames = [enc[k].encode(m), enc[k].encode(Attitude(time_boot_ms=int(boot[k])))]
            elif kind == 6:
                frames = [enc[k].encode(Heartbeat(type=2, autopilot=12, base_mode=129))]
            elif kind == 7:
                lat = 473900000 + k * 100 + int(rng.choice([0, 0, 50]))  # sometimes moved
                frames = [enc[k].encode(HomePosition(latitude=lat, longitude=85400000))]
            elif kind in (8, 9):
                ts1 = ts_seq = ts_seq + 1
                for lks in links:  # the request went out on both fleets
                    lks[k].expect_timesync(ts1, 99.5)
                off = 7.0 + float(rng.choice([0.0, 0.001, 0.8, 40.0]))
                tc1 = int((99.5 + off + 0.005) * 1e9)
                frames = [enc[k].encode(Timesync(tc1=tc1, ts1=ts1))]
            elif kind == 10:
                frames = [enc[k].encode(Statustext(severity=6, text="hello"))]
            else:  # a position and a heartbeat in one datagram
                boot[k] += 20
                m = LocalPositionNed(int(boot[k]), *(float(v) for v in pos[k]), 0.0, 0.0, 0.0)
                frames = [enc[k].encode(m), enc[k].encode(Heartbeat(type=2, autopilot=12))]
            batch.append(Datagram(0, b"".join(frames), ADDR))
        if not batches:  # every vehicle's first home among its positions of one batch
            for k in range(n):
                home = HomePosition(latitude=473900000 + k * 100, longitude=85400000)
                batch.insert(
                    int(rng.integers(len(batch) + 1)), Datagram(0, enc[k].encode(home), ADDR)
                )
        batches.append((batch, float(rng.uniform(0.01, 0.05))))
    # the fast path's share: datagrams of positions and heartbeats only
    # (LOCAL_POSITION_NED, ATTITUDE, HEARTBEAT), or of TIMESYNC answers without a position,
    # from a locked address (a vehicle's first datagram locks it, per frame)
    heard = list(heard)
    fast_ids = {LocalPositionNed.msg_id, Attitude.msg_id, Heartbeat.msg_id}
    answers = {Timesync.msg_id, Attitude.msg_id, Heartbeat.msg_id}  # no position with them
    plain = 0
    for batch, _ in batches:
        for dg in batch:
            k = dg.data[5] - 1
            ids = {m.msg_id for m in Decoder().decode(dg.data)}
            plain += heard[k] and (ids <= fast_ids or ids <= answers)
            heard[k] = True
    return batches, plain


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_mixed_batches_keep_each_vehicles_order(seed):
    """Slow datagrams (HOME_POSITION, STATUSTEXT; TIMESYNC answers decoded in the batch
    but taken at their turn) among a vehicle's positions and HEARTBEATs in one batch:
    only they go per frame, and every sample is accepted, placed
    and stamped as the per-frame path does (samples before a vehicle's first home are
    not placeable; a TIMESYNC answer moves the clock of the samples after it)."""
    n = 6
    homed = [k % 2 == 0 for k in range(n)]
    ca, cb = _Clock(), _Clock()
    a = _Fleet(n, ca, batched=False, homed=homed)
    b = _Fleet(n, cb, batched=True, homed=homed)
    b.rx.fast_datagrams = b.rx.slow_datagrams = 0
    batches, plain = _mixed_batches(seed, n, (a.links, b.links), homed)
    locked = list(homed)
    for batch, dt in batches:
        # a repeated home (every home of its vehicle in the batch the one its link has at
        # the batch's start, from a locked address) takes the batched path too
        msgs = [Decoder().decode(dg.data) for dg in batch]
        homes: dict[int, list] = {}
        for ms in msgs:
            for m in ms:
                if isinstance(m, HomePosition):
                    homes.setdefault(m.src_system - 1, []).append(m)
        inert = {
            k
            for k, hs in homes.items()
            if all(
                h.src_component == 1
                and a.links[k].status.home_lla
                == (h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3)
                for h in hs
            )
        }
        for dg, ms in zip(batch, msgs, strict=True):
            k = dg.data[5] - 1
            if locked[k] and k in inert and {m.msg_id for m in ms} == {HomePosition.msg_id}:
                plain += 1
            locked[k] = True
        ca.t += dt
        cb.t += dt
        a.receive(batch)
        b.receive(batch)
        assert a.figures() == b.figures()
    # every datagram of positions only took the batched path, and the repeated homes known
    # as such at the batch's start (one repeated after a first home earlier in the same
    # batch may too); the rest went per frame
    total = sum(len(bt) for bt, _ in batches)
    assert (
        plain
        <= b.rx.fast_datagrams
        <= plain
        + sum(
            {m.msg_id for m in Decoder().decode(dg.data)} == {HomePosition.msg_id}
            for bt, _ in batches
            for dg in bt
        )
    )
    assert b.rx.slow_datagrams == total - b.rx.fast_datagrams
    assert all(lk.status.home_enu is not None for lk in b.links)
    assert sum(s[0] for s in b.figures()[0]) > 0


# --- packed datagrams: a fleet's frames, several vehicles a datagram ------------------


def _pack_batch(batch, limit, once_per_vehicle):
    """``batch``'s datagrams from ADDR joined, in order, into datagrams of at most
    ``limit`` bytes (a longer one alone); ``once_per_vehicle``: a vehicle's second
    datagram starts a new one (each vehicle's part is then exactly its datagram)."""
    out, cur, who = [], [], set()

    def close():
        if cur:
            out.append(Datagram(0, b"".join(cur), ADDR))
            cur.clear()
            who.clear()

    for dg in batch:
        if dg.addr != ADDR:
            close()
            out.append(dg)
            continue
        sysid = dg.data[5] if len(dg.data) > 5 else -1
        if sum(map(len, cur)) + len(dg.data) > limit or (once_per_vehicle and sysid in who):
            close()
        cur.append(dg.data)
        who.add(sysid)
    close()
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([300, 1400]))
def test_a_packed_fleet_gives_the_samples_and_counters_of_an_unpacked_one(seed, limit):
    """Each vehicle's datagrams of a step, several vehicles a datagram: the service gets
    the same samples and counters as from one datagram each (batched path both)."""
    n = 5
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(n, ca, batched=True), _Fleet(n, cb, batched=True)
    a.rx.fast_datagrams = b.rx.fast_datagrams = 0
    for batch, dt in _batches(seed, n, hostile=False):
        ca.t += dt
        cb.t += dt
        a.receive(batch)
        b.receive(_pack_batch(batch, limit, once_per_vehicle=True))
        assert a.figures() == b.figures()
    assert b.rx.packed_datagrams > 0
    assert b.rx.fast_datagrams == a.rx.fast_datagrams > 0  # the parts took the fast path
    assert sum(s[0] for s in b.figures()[0]) > 0


def _hostile_packed(batch, rng, n, turn):
    """A packed batch with garbage between frames, cut trailing frames, frames of a
    system not in the fleet and a fleet vehicle's system id from another address (each
    fault in turn: ``turn``, an iterator over the run)."""
    out = []
    for dg in _pack_batch(batch, 1400, once_per_vehicle=False):
        d = dg.data
        fault = next(turn) % 6
        if fault == 0 and len(d) > 40:  # garbage between two frames
            i = 12 + d[1]
            d = d[:i] + bytes(rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8)) + d[i:]
        elif fault == 1:  # the trailing frame cut short
            d = d[: len(d) - int(rng.integers(1, 10))]
        elif fault == 2:  # a system not in the fleet, packed among the vehicles
            spoof = Encoder(200 + int(rng.integers(3)), 1).encode(LocalPositionNed(time_boot_ms=1))
            d = spoof + d + spoof
        elif fault == 3:  # a vehicle's system id packed in from another address
            k = int(rng.integers(n))
            spoof = Encoder(k + 1, 1).encode(LocalPositionNed(time_boot_ms=107_500, x=99.0))
            out.append(Datagram(0, d[: 12 + d[1]] + spoof, OTHER))
        elif fault == 4:  # a frame with a bad CRC among good ones
            i = min(len(d) - 1, 11)
            d = d[:i] + bytes([d[i] ^ 0x5A]) + d[i + 1 :]
        out.append(Datagram(dg.source, d, dg.addr))
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_hostile_packed_datagrams_are_counted_as_the_per_frame_path_counts_them(seed, hostile):
    n = 5
    rng = np.random.default_rng(seed ^ 0x5EED)
    ca, cb = _Clock(), _Clock()
    a, b = _Fleet(n, ca, batched=False), _Fleet(n, cb, batched=True)
    cut = 0
    turn = itertools.count(int(rng.integers(6)))
    for batch, dt in _batches(seed, n, hostile):
        packed = _hostile_packed(batch, rng, n, turn)
        cut += sum(map(_several_whole_systems, packed))
        ca.t += dt
        cb.t += dt
        a.receive(packed)
        b.receive(packed)
        assert a.figures() == b.figures()
    assert b.rx.packed_datagrams == cut  # those made of whole frames were cut in numpy
    assert cut > 0 or hostile
    assert b.port.junk > 0 and b.port.foreign > 0


def _several_whole_systems(dg):
    """The datagram is whole unsigned MAVLink 2 frames (no junk) of several systems."""
    spans, junk = frame_spans(dg.data)
    whole = not junk and all(
        dg.data[sp.start] == 0xFD and not dg.data[sp.start + 2] for sp in spans
    )
    return whole and len({sp.sysid for sp in spans}) > 1


def test_packed_faults_each_counted():
    """One of each: a foreign system's frames inside a packed datagram are counted per
    frame and dropped (the vehicles' frames in it still count), a cut trailing frame is
    junk, a fleet system id from another address is refused by its link."""
    clock = _Clock()
    f = _Fleet(3, clock, batched=True)
    enc = [Encoder(k + 1, 1) for k in range(3)]

    def pos(k, ms):
        return enc[k].encode(LocalPositionNed(time_boot_ms=ms, x=float(k)))

    spoof = Encoder(77, 1).encode(LocalPositionNed(time_boot_ms=1))
    before = [lk.samples for lk in f.links]
    f.receive([Datagram(0, pos(0, 107_020) + spoof + pos(1, 107_020) + spoof, ADDR)])
    assert f.port.foreign == 2 and f.port.foreign_by_sysid == {77: 2}
    assert [lk.samples - s for lk, s in zip(f.links, before, strict=True)] == [1, 1, 0]
    assert f.rx.packed_datagrams == 1
    f.receive([Datagram(0, pos(0, 107_040) + pos(2, 107_040)[:-3], ADDR)])
    assert f.port.junk == 1
    assert [lk.samples for lk in f.links] == [2, 1, 0]  # the whole frame before it counts
    f.receive([Datagram(0, pos(0, 107_060) + pos(1, 107_060), OTHER)])
    assert f.links[0].rejected["peer"] == 1 and f.links[1].rejected["peer"] == 1
    assert [lk.samples for lk in f.links] == [2, 1, 0]


def test_demux_cuts_packed_datagrams_into_their_systems_frames():
    enc = {s: Encoder(s, 1) for s in (1, 2, 3)}
    fr = {s: [enc[s].encode(Attitude(time_boot_ms=j)) for j in range(3)] for s in enc}
    dgs = [
        fr[1][0] + fr[2][0] + fr[1][1] + fr[3][0],  # packed
        fr[2][1],  # whole
        fr[3][1] + fr[3][2],  # one system: whole
        fr[2][2] + fr[1][2],  # packed
    ]
    buf, starts, ends = fb.pack(dgs)
    w = fb.walk(buf, starts, ends)
    m = fb.demux(buf, starts, ends, w, np.array([True, False, False, True]))
    got = [bytes(m.buf[s:e]) for s, e in zip(m.starts, m.ends, strict=True)]
    assert got == [
        fr[1][0] + fr[1][1],
        fr[2][0],
        fr[3][0],
        fr[2][1],
        fr[3][1] + fr[3][2],
        fr[2][2],
        fr[1][2],
    ]
    assert m.parent.tolist() == [0, 0, 0, 1, 2, 3, 3]
    assert m.sysid.tolist() == [1, 2, 3, -1, -1, 2, 1]
    assert m.frames.tolist() == [2, 1, 1, 0, 0, 1, 1]
    assert not m.buf[m.ends[-1] :].any()  # padded for the next walk


def test_a_packed_datagram_of_signed_frames_is_verified_per_frame():
    """Signing on: a packed datagram of signed frames is not cut in numpy; the shared
    port splits it and each link checks its own frames' signatures (vehicle 2's key is
    wrong: refused and counted, vehicle 1's sample accepted)."""
    import time as _time

    from protocol.signing import Signer, SigningKey, Verifier

    key = SigningKey.from_passphrase("formation test key")
    wrong = SigningKey.from_passphrase("not the formation key")
    clock = _Clock()
    f = _Fleet(2, clock, batched=True)
    for lk in f.links:
        lk.decoder = Decoder(signing=Verifier(key, clock_unix=_time.time))
    rx = BatchReceiver(f.links, f.table, [f.port.dispatch], [f.port], [None], clock, f._many)
    frames = [
        Encoder(k + 1, 1, signer=Signer(kk, 0, clock_unix=_time.time)).encode(
            LocalPositionNed(time_boot_ms=107_020, x=1.0)
        )
        for k, kk in enumerate((key, wrong))
    ]
    rx.receive([Datagram(0, frames[0] + frames[1], ADDR)])
    assert (rx.packed_datagrams, rx.fast_datagrams, rx.slow_datagrams) == (0, 0, 1)
    assert [g[0] for g in f.got] == [0]  # only the frame that verified
    assert f.links[0].decoder.counters.messages == 1
    assert f.links[1].decoder.counters.messages == 0
