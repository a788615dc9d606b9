"""protocol.encodejit gives what its numpy twins give, exactly: the frames of several
batches joined per sender (BatchEncoder.encode of each, then concat_rows, with the
sequence numbers advanced batch after batch), and the CRC check of received frames
(protocol.framebatch.crc_ok), on random batches; and the vectorised MISSION_CURRENT
fields are those of the per-vehicle message."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import framebatch as fb
from protocol.codec import BatchEncoder, concat_rows
from protocol.messages import MissionItemInt
from vehicle_sim.budget import RxBudget, WorkBudget
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.modes import Mode
from vehicle_sim.profiles import MULTICOPTER
from vehicle_sim.server import _uniform_walk, pack_spans

ej = pytest.importorskip("protocol.encodejit")

_TYPES = ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT", "GPS_RAW_INT", "ATTITUDE")


def _batches(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, BatchEncoder, dict]]:
    out = []
    for name in rng.choice(_TYPES, size=rng.integers(0, 6)):
        enc = BatchEncoder(str(name))
        rows = np.sort(rng.choice(n, size=rng.integers(0, n + 1), replace=False))
        m = len(rows)
        rec = np.zeros(m, dtype=enc.dtype)
        raw = rec.view(np.uint8).reshape(m, enc.size)
        raw[:] = rng.integers(0, 256, raw.shape)
        # trailing zeros of every length, and all-zero payloads (one byte kept)
        cut = rng.integers(0, enc.size + 1, m)
        raw[np.arange(enc.size)[None, :] >= cut[:, None]] = 0
        out.append((rows, enc, {f: rec[f] for f in enc.dtype.names}))
    return out


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(40))
def test_frames_by_sender_is_encode_then_concat_rows(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 90))
    sysid = rng.integers(1, 256, n).astype(np.int64)
    seq0 = rng.integers(0, 256, n).astype(np.uint8)  # wraps past 255
    batches = _batches(rng, n)
    seq = seq0.copy()
    parts = []
    for rows, enc, values in batches:
        sq = seq[rows]
        seq[rows] = sq + 1
        parts.append((rows, enc.encode(values, system=sysid[rows], component=1, seq=sq)))
    want = concat_rows(parts, n)
    seq_jit = seq0.copy()
    got = ej.frames_by_sender(
        n,
        [(r, e.payloads(v, len(r)), e.msgid, e.crc_extra) for r, e, v in batches],
        seq_jit,
        sysid,
        1,
    )
    assert got[1] == want[1]
    assert got[0].tolist() == want[0].tolist()
    assert got[2].tolist() == want[2].tolist()
    assert seq_jit.tolist() == seq.tolist()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(20))
def test_crc_ok_and_payload_rows_are_framebatch_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    m = int(rng.integers(1, 300))
    rec = np.zeros(m, dtype=enc.dtype)
    raw = rec.view(np.uint8).reshape(m, enc.size)
    raw[:] = rng.integers(0, 256, raw.shape)
    raw[np.arange(enc.size)[None, :] >= rng.integers(0, enc.size + 1, m)[:, None]] = 0
    b = enc.encode({f: rec[f] for f in enc.dtype.names}, system=255, component=190, seq=0, n=m)
    frames = [b.frame(i) for i in range(m)]
    buf, starts, _ = fb.pack(frames)
    buf = buf.copy()
    hit = rng.random(m) < 0.3  # a byte flipped anywhere in a third of the frames
    for i in np.flatnonzero(hit).tolist():
        buf[starts[i] + 1 + rng.integers(0, len(frames[i]) - 1)] ^= 1 + rng.integers(0, 255)
    plen = buf[starts + 1].astype(np.int64)
    plen = np.where(hit, b.length - 12, plen)  # the length as the walk read it before
    want = fb.crc_ok(buf, starts, plen, np.full(m, enc.crc_extra))
    got = ej.crc_ok(buf, starts, plen, enc.crc_extra)
    assert got.tolist() == want.tolist()
    assert want[~hit].all() and not want[hit].all()
    # payloads: short ones zero-extended, longer ones (extensions) cut to the dtype
    for dt in (enc.dtype, BatchEncoder("HEARTBEAT").dtype, BatchEncoder("GPS_RAW_INT").dtype):
        want_rows = fb.payload_rows(buf, starts, plen, dt)
        got_rows = ej.payload_rows(buf, starts, plen, dt)
        assert got_rows.dtype == want_rows.dtype
        assert got_rows.tobytes() == want_rows.tobytes()


@pytest.mark.timeout(60)
def test_mission_current_arrays_are_the_message_fields() -> None:
    eng = SitlEngine(FleetConfig(count=8, profile=MULTICOPTER), kernels="numpy")
    ex = eng.executor
    it = MissionItemInt(
        target_system=1, target_component=1, seq=0, frame=6, command=16, current=0,
        autocontinue=1, param1=0, param2=0, param3=0, param4=0, x=0, y=0, z=10.0,
        mission_type=0,
    )  # fmt: skip
    for k in (1, 2, 3, 4):
        ex.store.set(k, (it, it, it))
    ex.store.current[2] = 2
    ex.store.complete[3] = True
    eng.fleet.mode[[4, 5]] = Mode.MISSION
    idx = np.array([7, 0, 1, 2, 3, 4, 5])
    want = [ex.current_message(k) for k in idx.tolist()]
    seq, total, state, mode = ex.current_arrays(idx)
    assert seq.tolist() == [m.seq for m in want]
    assert total.tolist() == [m.total for m in want]
    assert state.tolist() == [m.mission_state for m in want]
    assert mode.tolist() == [m.mission_mode for m in want]
    assert len(set(state.tolist())) == 4  # none, not started, complete, active


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(30))
def test_pack_spans_is_the_servers(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 700, rng.integers(0, 200))  # some alone above the limit
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    limit = int(rng.choice([280, 600, 1400]))
    assert ej.pack_spans(offsets, limit) == pack_spans(offsets, limit)
    assert ej.pack_spans(offsets[3:9], limit) == pack_spans(offsets[3:9], limit)  # a slice


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(30))
def test_uniform_walk_is_the_servers(seed: int) -> None:
    """Packed setpoints walked as the server's numpy walk does; a batch that is not all
    whole frames of one length (another length, a cut frame, a bad marker or flags, an
    empty datagram) is refused by both."""
    rng = np.random.default_rng(seed)
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    m = int(rng.integers(1, 120))
    rec = np.zeros(m, dtype=enc.dtype)
    rec.view(np.uint8).reshape(m, enc.size)[:] = rng.integers(1, 256, (m, enc.size))
    b = enc.encode({f: rec[f] for f in enc.dtype.names}, system=255, component=190, seq=7, n=m)
    frames = [b.frame(i) for i in range(m)]
    cut = np.sort(
        rng.choice(np.arange(1, m), size=min(m - 1, int(rng.integers(0, 9))), replace=False)
    )
    datas = [b"".join(frames[a:z]) for a, z in zip([0, *cut], [*cut, m], strict=True)]
    spoil = int(rng.integers(0, 6))
    if spoil == 1:
        datas[-1] = datas[-1][:-1]
    elif spoil == 2:
        d = bytearray(datas[0])
        d[0] = 0xFE
        datas[0] = bytes(d)
    elif spoil == 3:
        d = bytearray(datas[-1])
        d[-len(frames[0]) + 2] = 1  # incompatibility flags of the last frame
        datas[-1] = bytes(d)
    elif spoil == 4:
        datas.append(b"")
    buf, starts, ends = fb.pack(datas)
    want = _uniform_walk(buf, starts, ends)
    got = ej.uniform_walk(buf, starts, ends)
    assert (got is None) == (want is None)
    assert (want is None) == (spoil in (1, 2, 3, 4))
    if want is not None:
        for name in ("ok", "start", "dg", "plen", "seq", "sysid", "compid", "msgid"):
            assert getattr(got, name).tolist() == getattr(want, name).tolist(), name


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", range(20))
def test_admit_frames_compiled_is_the_numpy_one(seed: int) -> None:
    """Two budgets driven alike, one charging in numpy and one through vehicle_sim.rxjit:
    the same answers and the same buckets, bit for bit, through refusals and refills."""
    rxjit = pytest.importorskip("vehicle_sim.rxjit")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    cfg = RxBudget(
        messages_per_s=float(rng.uniform(5, 500)),
        messages_burst=float(rng.uniform(1, 50)),
        bytes_per_s=float(rng.uniform(100, 30_000)),
        bytes_burst=float(rng.uniform(8192, 20_000)),
        vehicle_factor=float(rng.uniform(1, 3)),
    )
    ref, fast = WorkBudget(n, cfg), WorkBudget(n, cfg)
    fast.jit = rxjit
    now = 0.0
    for _ in range(40):
        now += float(rng.choice([0.0, 1e-3, 0.02, 0.3]))
        ks = np.sort(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False))
        peer = ("10.0.0.1", int(rng.integers(1, 4)))
        for b in (ref, fast):  # each vehicle learns the peer through the scalar path
            for k in ks.tolist():
                b.admit_bytes(k, peer, 0, now)
        slot = ref.known(ks, peer)
        assert slot.tolist() == fast.known(ks, peer).tolist()
        nbytes = rng.integers(12, 9000, ks.size)
        want = ref.admit_frames(ks, slot, nbytes, now)
        got = fast.admit_frames(ks, slot, nbytes, now)
        assert [g.tolist() for g in got] == [w.tolist() for w in want]
        for a, b in zip(ref.bucket_arrays(), fast.bucket_arrays(), strict=True):
            assert a.tobytes() == b.tobytes()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(20))
def test_batch_encoder_compiled_frames_are_the_numpy_ones(seed: int) -> None:
    """BatchEncoder with ``jit`` (encodejit.frame_rows, the service's setpoints) gives the
    numpy path's buffer and lengths, to the byte: random payloads with trailing zeros of
    every length (all-zero ones keep one byte), sequence numbers past 255 (they wrap as
    numpy's column writes wrap them), batch sizes around the kernel's four-frame groups."""
    rng = np.random.default_rng(seed)
    for name in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT", *_TYPES):
        plain, compiled = BatchEncoder(name), BatchEncoder(name, jit=ej)
        n = int(rng.choice([0, 1, 3, 4, 5, 7, 8, 9, int(rng.integers(10, 300))]))
        rec = np.zeros(n, dtype=plain.dtype)
        raw = rec.view(np.uint8).reshape(n, plain.size)
        raw[:] = rng.integers(0, 256, raw.shape)
        cut = rng.integers(0, plain.size + 1, n)
        raw[np.arange(plain.size)[None, :] >= cut[:, None]] = 0
        values = {f: rec[f] for f in plain.dtype.names}
        kw = {
            "system": rng.integers(0, 256, n),
            "component": int(rng.integers(0, 256)),
            "seq": rng.integers(0, 1000, n),
            "n": n,
        }
        want, got = plain.encode(values, **kw), compiled.encode(values, **kw)
        assert got.data.dtype == want.data.dtype and got.length.dtype == want.length.dtype
        np.testing.assert_array_equal(got.data, want.data)
        np.testing.assert_array_equal(got.length, want.length)
