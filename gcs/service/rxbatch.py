"""The batched receive path: a drained batch of datagrams in a few numpy passes.

:class:`BatchReceiver` takes what the service's inbox hands over at once and splits it:

* **fast**: a datagram of one known vehicle, from the address its link is locked onto,
  made of whole unsigned MAVLink 2 frames of that vehicle's system id, none of them a
  message the link acts on one by one (HOME_POSITION, TIMESYNC, COMMAND_ACK,
  STATUSTEXT, PARAM_VALUE) and every LOCAL_POSITION_NED from the autopilot component. All fast
  datagrams of a batch are framed (:func:`protocol.framebatch.walk`), CRC-checked
  (a bad frame is counted in ``bad_crc`` and dropped, an unknown message id in
  ``unknown_msgid``), counted for sequence-number loss (:class:`gcs.service.seqloss.SeqLoss`),
  and their LOCAL_POSITION_NED payloads decoded into one structured array, mapped into
  the common frame and judged by the vectorised gate (:class:`gcs.service.gatebatch.GateArray`);
  the accepted samples go to ``on_samples`` in one call per pass. The autopilot's
  HEARTBEATs are decoded in the same pass and handed to their links
  (:meth:`gcs.service.link.VehicleLink.take`): a HEARTBEAT from the locked address
  changes only its vehicle's status (mode, armed, dialect), nothing the other frames
  of the flush depend on, so it needs no per-frame decode of its datagram (1000
  vehicles send 20 a step). One that repeats what its link's last HEARTBEAT left in
  the status (nearly all of them) only sets the time of the last one, in arrays
  (:attr:`gcs.service.rxtable.LinkTable.hb_last`); a repeated HOME_POSITION only clears
  its link's home flags, in arrays too. A datagram of TIMESYNC answers (no position, no other
  message acted on one by one) is counted and decoded here too, and its answers handed
  to the link at the datagram's turn among its vehicle's (below): an answer moves the
  clock of the samples after it.
* **slow**: everything else goes, in arrival order, to the per-frame path
  (:meth:`gcs.service.link.VehicleLink.handle`,
  :meth:`gcs.service.fleet_links.SharedPort.dispatch`),
  which applies every hostile-input rule and counts its faults by kind. A vehicle's
  other datagrams in the same flush stay on the fast path, in rounds (:func:`_rounds`):
  round j takes each vehicle's fast datagrams after its j-th slow one, then its
  (j+1)-th slow one, so each vehicle's datagrams are still taken in their order (a
  HOME_POSITION or a TIMESYNC answer changes how its next sample is placed). A datagram
  from another address goes per frame at once, after the fast ones before it (a
  HEARTBEAT there may move the address lock).

A shared port's **packed** datagram (whole frames of several systems, a fleet that packs
its vehicles' frames into few datagrams: ``vehicle_sim --pack``) is first cut, in numpy,
into one part per system id (:func:`protocol.framebatch.demux`): each part is what
:meth:`gcs.service.fleet_links.SharedPort.dispatch` hands that system's link (its frames,
with the datagram's source and address), and takes the fast or slow path as a datagram
of its own would; the frames of a system not in the fleet are counted in the port's
``foreign`` and dropped. A packed datagram with anything else in it (garbage, a cut
frame, a signature, MAVLink 1) goes whole to the per-frame path, which counts its junk.

The two paths share each link's state (:class:`gcs.service.rxtable.LinkTable`), and give
the same accepted samples and counters (tests/test_rxbatch.py runs both on random and
hostile batches). Links with MAVLink signing, a tlog or a lockstep stamp hook
(``on_stamp``) stay on the per-frame path: signature checks and replay windows are per
frame, the tlog writes per datagram, and a stamp moves the clock between samples.

Vehicles are independent here: only a vehicle's own datagrams are ordered against each
other. The arrival time of a whole flush is one reading of the clock.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import repeat
from types import ModuleType

import numpy as np

from gcs.service.gatebatch import GateArray
from gcs.service.plausibility import REJECT_KINDS
from gcs.service.rxtable import ARMED_FLAG, FAST_COUNTERS, HB_KEY, LinkTable
from gcs.service.seqloss import SeqLoss
from protocol import framebatch as fb
from protocol.codec import BatchEncoder
from protocol.messages import (
    CommandAck,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    ParamValue,
    Statustext,
    Timesync,
)
from protocol.udp import Datagram

log = logging.getLogger("gcs.link")

SLOW_IDS = np.array(
    [m.msg_id for m in (HomePosition, Timesync, CommandAck, Statustext, ParamValue)]
)
"""Messages a link acts on one by one (HEARTBEAT and LOCAL_POSITION_NED are decoded
here, the rest of the fast set it only counts)."""
LPN_ID = LocalPositionNed.msg_id
LPN_DTYPE = BatchEncoder(LocalPositionNed).dtype
HB_ID = Heartbeat.msg_id
HB_DTYPE = BatchEncoder(Heartbeat).dtype
HB_FIELDS = tuple(f for f in HB_DTYPE.names if f in Heartbeat.__dataclass_fields__)
TS_ID = Timesync.msg_id
TS_DTYPE = BatchEncoder(Timesync).dtype
_ACTED_APART = np.r_[SLOW_IDS[SLOW_IDS != TS_ID], LPN_ID]
"""What keeps a slow datagram on the per-frame path even with its TIMESYNC decoded here
(every other message of :data:`SLOW_IDS`, and a position)."""
_NONE = np.zeros(0, dtype=np.int64)
HOME_ID = HomePosition.msg_id
HOME_DTYPE = BatchEncoder(HomePosition).dtype
_APART_FROM_HOME = SLOW_IDS[SLOW_IDS != HOME_ID]
"""What keeps a slow datagram on the per-frame path even with its homes inert (every
other message of :data:`SLOW_IDS`)."""


def _slow_frames(w: fb.FrameWalk, slow: np.ndarray) -> np.ndarray:
    """The frames of walk ``w`` in its ``slow`` datagrams (a few of a flush: what the
    checks of such datagrams need look at)."""
    return np.flatnonzero(slow[w.dg])


def _timesync_only(
    w: fb.FrameWalk, slow: np.ndarray, rows: np.ndarray, sysids, sf: np.ndarray
) -> np.ndarray:
    """(D,) the slow datagrams of walk ``w`` (vehicles ``rows``) that are slow only for
    TIMESYNC frames: whole frames of their vehicle's system, none in ``_ACTED_APART``
    (``sf``: the frames of the slow datagrams, :func:`_slow_frames`)."""
    msgid, dg = w.msgid[sf], w.dg[sf]
    apart_f = (msgid[:, None] == _ACTED_APART).any(axis=1) | (w.sysid[sf] != sysids[rows[dg]])
    apart = ~w.ok
    apart[dg[apart_f]] = True
    ts = np.zeros(slow.size, dtype=bool)
    ts[dg[msgid == TS_ID]] = True
    return slow & ~apart & ts


AUTOPILOT = 1
_PAST, _FUTURE = REJECT_KINDS.index("past") + 1, REJECT_KINDS.index("future") + 1
_COL = {k: i for i, k in enumerate(FAST_COUNTERS)}
_COUNT_COLS = np.array(
    [_COL[k] for k in ("datagrams", "bytes", "messages", "bad_crc", "unknown_msgid")]
)

OnSamples = Callable[[np.ndarray, np.ndarray, np.ndarray, float], None]
"""``on_samples(rows (k,), t (k,), states (k, 6), now)``: accepted samples of distinct
vehicles (service clock s, ENU common frame), arrived at ``now``."""


def _passes(rows: np.ndarray, n: int) -> list[np.ndarray] | None:
    """Index sets of ``rows`` (each in ``0..n-1``) such that set j holds each row's j-th
    occurrence; None where the rows are distinct (one set: all of them)."""
    if rows.size and int(np.bincount(rows, minlength=n).max()) == 1:
        return None  # distinct rows (one sample a vehicle): one pass
    order = np.argsort(rows, kind="stable")
    r = rows[order]
    firsts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
    rank = np.empty(rows.size, dtype=np.int64)
    rank[order] = np.arange(rows.size) - np.repeat(firsts, np.diff(np.r_[firsts, rows.size]))
    return [np.flatnonzero(rank == j) for j in range(int(rank.max()) + 1)] if rows.size else []


def _rounds(rows: np.ndarray, slow: np.ndarray) -> np.ndarray:
    """(k,) the round of each datagram of a flush: how many slow datagrams of its
    vehicle (``rows``) come before it. Round j takes each vehicle's fast datagrams
    after its j-th slow one, then its (j+1)-th slow one, which keeps each vehicle's
    order; vehicles are independent of each other."""
    if not slow.any():  # no slow datagram (the usual flush): all in round 0
        return np.zeros(rows.size, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    r, s = rows[order], slow[order].astype(np.int64)
    before = np.cumsum(s) - s  # slow ones before, over the sorted flush
    firsts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
    lens = np.diff(np.r_[firsts, rows.size])
    out = np.empty(rows.size, dtype=np.int64)
    out[order] = before - np.repeat(before[firsts], lens)
    return out


def compiled_kernels() -> ModuleType | None:
    """:mod:`gcs.service.rxjit` with its kernels compiled (or loaded from numba's cache),
    for :class:`BatchReceiver` ``jit``; None where numba does not import."""
    try:
        from gcs.service import rxjit
    except ImportError:  # numba not installed, or its llvmlite broken
        return None
    rxjit.warm()
    return rxjit


MAX_FRAMES = 128
"""Frames a datagram may hold and still take the batched path (a packed 1400-byte
datagram holds at most 116 frames)."""


@dataclass(frozen=True, slots=True)
class _View:
    """A batch's entries: its datagrams, packed ones cut into per-system parts."""

    batch: Sequence[Datagram]
    addrs: tuple
    """The batch's datagrams' addresses."""
    parent: np.ndarray
    """(E,) each entry's datagram in ``batch``."""
    part: np.ndarray | None
    """(E,) the entry is a part of a packed datagram (None: no datagram was cut)."""
    buf: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    src: np.ndarray
    """(E,) inbox source of each entry."""

    def datagram(self, k: int) -> Datagram:
        """Entry ``k`` as a datagram (a part: its frames, with its datagram's source and
        address; what :meth:`gcs.service.fleet_links.SharedPort.dispatch` hands a link)."""
        dg = self.batch[int(self.parent[k])]
        if self.part is None or not self.part[k]:
            return dg
        return Datagram(dg.source, self.buf[self.starts[k] : self.ends[k]].tobytes(), dg.addr)


class BatchReceiver:
    """The fast path of ``links`` (fleet order; ``links[k].row == k`` in ``table``).

    Args:
        links: the fleet's links.
        table: their shared state.
        handlers: per inbox source, the per-frame handler of that endpoint.
        ports: per inbox source, the :class:`gcs.service.fleet_links.SharedPort` on it,
            or None where the source is one vehicle's own endpoint (``owners``).
        owners: per inbox source, the link of a per-vehicle endpoint (None: shared).
        clock: the service clock.
        on_samples: where accepted samples go (:data:`OnSamples`).
        jit: :mod:`gcs.service.rxjit` (:func:`compiled_kernels`) to run the frame walk,
            the cut of packed datagrams, the sorting and counting of a flush's frames (the
            CRC among it), the sequence count and the positions' placement, gate and
            counts compiled (the same results), or None: numpy.
    """

    def __init__(
        self,
        links: Sequence,
        table: LinkTable,
        handlers: Sequence[Callable[[Datagram], None]],
        ports: Sequence,
        owners: Sequence,
        clock,
        on_samples: OnSamples,
        jit: ModuleType | None = None,
    ) -> None:
        self.links = list(links)
        self.jit = jit
        self._walk = fb.walk if jit is None else jit.walk
        self._seq_count = SeqLoss.count if jit is None else jit.seq_count
        self._demux = fb.demux if jit is None else jit.demux
        self._gate = GateArray.check if jit is None else jit.gate_check
        self._payload_rows = fb.payload_rows if jit is None else jit.payload_rows
        self.table = table
        self.handlers = list(handlers)
        self.ports = list(ports)
        self.owners = list(owners)
        self.clock = clock
        self.on_samples = on_samples
        self.sysids = np.array([lk.expected_sysid for lk in self.links], dtype=np.int64)
        self.fast = [
            lk.decoder.signing is None
            and lk.decoder.verify_signature is None
            and lk.tlog is None
            and lk.on_stamp is None
            for lk in self.links
        ]
        self.fast_datagrams = 0
        self.slow_datagrams = 0
        self.timesync_batched = 0
        """TIMESYNC answers taken in arrays (:meth:`_timesyncs`), not by their link."""
        # the vehicle (row) a datagram is for, by inbox source and first system id: a
        # shared port's by system id, a vehicle's own endpoint only for its own system id;
        # -1: none. Column 256 stands for "not a MAVLink 2 datagram" (always -1).
        rows_of = np.full((len(self.ports), 257), -1, dtype=np.int64)
        for src, (port, owner) in enumerate(zip(self.ports, self.owners, strict=True)):
            if port is not None:
                for sysid, lk in port.by_sysid.items():
                    rows_of[src, sysid] = lk.row
            elif owner is not None:
                rows_of[src, owner.expected_sysid] = owner.row
        self._rows_of = rows_of
        self._fast_row = np.array([*self.fast, False], dtype=bool)  # [-1]: no vehicle
        self._is_port = np.array([p is not None for p in self.ports], dtype=bool)
        self._any_port = bool(self._is_port.any())
        self.packed_datagrams = 0
        """Datagrams of several systems' whole frames cut apart here (packed fleets)."""

    def _view(self, batch: Sequence[Datagram]) -> tuple[_View, fb.FrameWalk | None]:
        """The entries of ``batch``: its datagrams, each packed one of a shared port cut
        into one part per system id (:func:`protocol.framebatch.demux`), and the walk of
        the entries when it is at hand (nothing was cut, or each part was a run of its
        datagram's frames and the cut moved no bytes)."""
        sources, datas, addrs = zip(*batch, strict=True)
        buf, starts, ends = fb.pack(datas)
        d = len(batch)
        src = np.fromiter(sources, dtype=np.int64, count=d)
        view = _View(batch, addrs, np.arange(d), None, buf, starts, ends, src)
        if not self._any_port:
            return view, None
        w = self._walk(buf, starts, ends, MAX_FRAMES)
        # a packed datagram: whole frames of several systems (or of one that is not the
        # first frame's), on a shared port
        first = buf[starts + 5].astype(np.int64)
        packed = np.zeros(d, dtype=bool)
        packed[w.dg[w.sysid != first[w.dg]]] = True
        packed &= w.ok & self._is_port[src]
        if not packed.any():
            return view, w
        self.packed_datagrams += int(packed.sum())
        m = self._demux(buf, starts, ends, w, packed)
        esrc = src[m.parent]
        erow = self._rows_of[esrc, np.where(m.part, m.sysid, 256)]
        foreign = m.part & (erow < 0)
        if foreign.any():  # frames of a system not in the fleet: counted and dropped
            for k in np.flatnonzero(foreign).tolist():
                self.ports[int(esrc[k])]._foreign(int(m.sysid[k]), int(m.frames[k]))
            keep = ~foreign
            m = m.keep(keep)
            esrc = esrc[keep]
        return _View(batch, addrs, m.parent, m.part, m.buf, m.starts, m.ends, esrc), m.walk

    def _classify(self, v: _View, lo: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(rows, fast) of entries ``lo:`` of ``v``: the vehicle each is for (-1: none)
        and whether it is a fast-path candidate (a fast link, from its locked address)."""
        buf, starts, ends = v.buf, v.starts[lo:], v.ends[lo:]
        mav2 = (ends - starts >= 12) & (buf[starts] == 0xFD)
        col = np.where(mav2, buf[starts + 5], 256)
        rows = self._rows_of[v.src[lo:], col]
        tab = self.table
        ids, of_row = tab.peer_ids, tab.peer_id
        aid = np.fromiter(map(ids.get, v.addrs, repeat(-1)), dtype=np.int64, count=len(v.addrs))
        fast = self._fast_row[rows] & (aid[v.parent[lo:]] == of_row[rows])
        return rows, fast

    def receive(self, batch: Sequence[Datagram]) -> None:
        """Process ``batch`` (datagrams in arrival order)."""
        if not batch:
            return
        v, w = self._view(batch)
        rows, fast = self._classify(v)
        n_e = v.starts.size
        if fast.all():  # the usual batch: every datagram a vehicle's own, from its address
            if n_e:
                self._flush(v, np.arange(n_e), rows, w)
            return
        pending: list[int] = []
        mine: set[int] = set()
        handlers = self.handlers
        row_l, fast_l = rows.tolist(), fast.tolist()
        version = self.table.peer_changes
        for k in range(n_e):
            if version != self.table.peer_changes:
                # a per-frame datagram moved an address lock: the rest is looked at anew
                version = self.table.peer_changes
                r2, f2 = self._classify(v, k)
                row_l[k:], fast_l[k:] = r2.tolist(), f2.tolist()
            row = row_l[k]
            if fast_l[k]:
                pending.append(k)
                mine.add(row)
                continue
            if pending and (row < 0 or row in mine):
                sel = np.array(pending)
                self._flush(v, sel, np.array(row_l)[sel])
                pending, mine = [], set()
            self.slow_datagrams += 1
            dg = v.datagram(k)
            handlers[dg.source](dg)
        if pending:
            sel = np.array(pending)
            self._flush(v, sel, np.array(row_l)[sel])

    def _flush(self, v: _View, sel: np.ndarray, rows: np.ndarray, w=None) -> None:
        """Entries ``sel`` of ``v`` (fast-path candidates, vehicles ``rows``); ``w``: their
        walk if already made."""
        tab = self.table
        buf, starts, ends = v.buf, v.starts[sel], v.ends[sel]
        if w is None:
            w = self._walk(buf, starts, ends, MAX_FRAMES)
        jit = self.jit
        if jit is None:
            frow = rows[w.dg]
            other = w.sysid != self.sysids[frow]
            other_dg = np.zeros(sel.size, dtype=bool)
            other_dg[w.dg[other]] = True
        else:
            slow, other_dg = jit.sort_frames(w, rows, self.sysids, SLOW_IDS, LPN_ID, AUTOPILOT)
        # a shared port's datagram that is not whole frames of its first system may carry
        # frames of any vehicle: the datagrams before it go first, then it, then the rest
        mixed = (~w.ok | other_dg) & self._is_port[v.src[sel]]
        if mixed.any():
            k = int(np.argmax(mixed))
            if k:
                self._flush(v, sel[:k], rows[:k])
            self.slow_datagrams += 1
            dg = v.datagram(int(sel[k]))
            self.handlers[dg.source](dg)
            if k + 1 < sel.size:
                self._flush(v, sel[k + 1 :], rows[k + 1 :])
            return
        now = self.clock.now()
        n = tab.n
        if jit is None:
            slow_id = (w.msgid[:, None] == SLOW_IDS).any(axis=1)  # np.isin: ~50 us a call
            odd = other | slow_id | ((w.msgid == LPN_ID) & (w.compid != AUTOPILOT))
            slow = ~w.ok
            slow[w.dg[odd]] = True
        semi = None
        if slow.any():  # a repeated home in a vehicle's datagram: it needs no per-frame turn
            sf = _slow_frames(w, slow)
            inert = self._inert_homes(buf, w, slow, rows, sf)
            if inert.any():
                slow = slow & ~inert
                sf = _slow_frames(w, slow)
            # a datagram slow only for its TIMESYNC answers (whole frames of its vehicle,
            # no other message acted on one by one, no position) is counted and decoded
            # here; its answers go to the link at its turn among the vehicle's datagrams
            # (a round trip every 2 s from each vehicle, all at once: 1000 per-frame
            # datagrams)
            if slow.any():
                semi = _timesync_only(w, slow, rows, self.sysids, sf)
        apart = slow if semi is None else slow & ~semi  # to the per-frame path
        fast_dg = ~apart
        # what depends on the bytes only (framing, CRC, payloads, counters) for the whole
        # flush at once; what depends on a vehicle's state (sequence numbers, positions)
        # in rounds, so that each vehicle's slow datagrams fall between its fast ones
        any_fast = bool(fast_dg.any())
        if jit is not None and any_fast:
            keep, good = jit.count_frames(
                buf, ends - starts, apart, w, rows, tab.counters, _COUNT_COLS, tab.peer_seen, now
            )
        else:
            keep = fast_dg[w.dg]
        if keep.all():  # the usual flush: every datagram fast
            start, dgi, plen = w.start, w.dg, w.plen
            msgid, seq, compid, w_sys = w.msgid, w.seq, w.compid, w.sysid
        else:
            start, dgi, plen = w.start[keep], w.dg[keep], w.plen[keep]
            msgid, seq, compid, w_sys = w.msgid[keep], w.seq[keep], w.compid[keep], w.sysid[keep]
            if jit is not None and any_fast:
                good = good[keep]
        frow = rows[dgi]
        rounds = _rounds(rows, slow)
        if any_fast:
            self.fast_datagrams += int(fast_dg.sum())
            if jit is None:
                extra = fb.crc_extras(msgid)
                known = extra >= 0
                good = known.copy()
                good[known] = fb.crc_ok(buf, start[known], plen[known], extra[known])
                cnt = tab.counters
                cnt[:, _COL["datagrams"]] += np.bincount(rows[fast_dg], minlength=n)
                cnt[:, _COL["bytes"]] += np.bincount(
                    rows[fast_dg], weights=(ends - starts)[fast_dg], minlength=n
                ).astype(np.int64)
                cnt[:, _COL["messages"]] += np.bincount(frow[good], minlength=n)
                cnt[:, _COL["bad_crc"]] += np.bincount(frow[known & ~good], minlength=n)
                cnt[:, _COL["unknown_msgid"]] += np.bincount(frow[~known], minlength=n)
                tab.peer_seen[frow[good]] = now
            ap = good & (compid == AUTOPILOT)
            lpn = good & (msgid == LPN_ID)
            rec = self._payload_rows(buf, start[lpn], plen[lpn], LPN_DTYPE) if lpn.any() else None
            hb = np.flatnonzero(ap & (msgid == HB_ID))
            if hb.size:
                hrec = self._payload_rows(buf, start[hb], plen[hb], HB_DTYPE)
                # what _dispatch would leave in the status (LinkTable.hb_last's columns)
                hkey = np.empty((hb.size, len(HB_KEY)), dtype=np.int64)
                hkey[:, 0] = w_sys[hb]
                hkey[:, 1] = hrec["autopilot"]
                hkey[:, 2] = hrec["type"]
                hkey[:, 3] = hrec["custom_mode"]
                hkey[:, 4] = (hrec["base_mode"] & ARMED_FLAG) != 0
                hrow, hround = frow[hb], rounds[dgi[hb]]
            homes = np.flatnonzero(good & (msgid == HOME_ID))  # inert ones (_inert_homes)
            if homes.size:
                home_row, home_round = frow[homes], rounds[dgi[homes]]
            ts = np.flatnonzero(good & (msgid == TS_ID)) if semi is not None else _NONE
            if ts.size:
                trec = self._payload_rows(buf, start[ts], plen[ts], TS_DTYPE)
                ts_tc1 = trec["tc1"].astype(np.int64)
                ts_ts1 = trec["ts1"].astype(np.int64)
                ts_row, ts_round = frow[ts], rounds[dgi[ts]]
            fround = rounds[dgi]
        last = int(rounds.max())
        for j in range(last + 1):
            if any_fast:
                now_ap = ap & (fround == j) if last else ap
                self._seq_count(tab.seq, frow[now_ap], seq[now_ap])
                # a HEARTBEAT changes only its vehicle's status: in frame order, before or
                # after that vehicle's positions of the round alike
                if hb.size:
                    self._heartbeats(hb, hrec, hkey, hrow, hround == j, w_sys, seq, now)
                if homes.size:  # the home its link has: clears its flags only
                    r = home_row[home_round == j] if last else home_row
                    tab.home_open[r] = False
                    tab.home_wanted[r] = False
                if rec is not None:
                    prow, prec = frow[lpn], rec
                    if last:
                        mine = fround[lpn] == j
                        prow, prec = prow[mine], prec[mine]
                    passes = _passes(prow, n)
                    if passes is None:  # one sample a vehicle: one pass, no copy
                        self._positions(prow, prec, now)
                    for one in passes or ():
                        self._positions(prow[one], prec[one], now)
                if ts.size:  # their datagrams' turn (after the round's fast ones)
                    if last:
                        mine = ts_round == j
                        self._timesyncs(ts_row[mine], ts_tc1[mine], ts_ts1[mine], now)
                    else:
                        self._timesyncs(ts_row, ts_tc1, ts_ts1, now)
            for k in np.flatnonzero(apart & (rounds == j)).tolist():
                self.slow_datagrams += 1
                dg = v.datagram(int(sel[k]))
                self.handlers[dg.source](dg)

    def _timesyncs(self, rows: np.ndarray, tc1: np.ndarray, ts1: np.ndarray, now: float) -> None:
        """TIMESYNC answers (tc1, ts1: ns) from the autopilot systems of vehicles ``rows``
        (frame order), each as :meth:`gcs.service.link.VehicleLink.take_timesync` would.
        The usual answer (to a request its link awaits, in line with the link's estimate:
        the reboot detector's verdict is "ok" whatever the position stream says) feeds the
        table's estimators in one pass (:meth:`gcs.core.timesync.OffsetBank.add_many`);
        the rest (a link's first answer, an outlier, a jump, a non-finite offset, a
        vehicle with several answers here, a link whose estimator is not the table's) by
        the link, in frame order. An answer to no awaited request changes nothing."""
        tab = self.table
        if not rows.size:
            return
        bank = tab.timesync
        answer = tc1 != 0
        many = np.bincount(rows, minlength=tab.n)[rows] > 1
        hit = tab.ts_open[rows] & (tab.ts_key[rows] == ts1[:, None])
        awaited = hit.any(axis=1)
        slot = hit.argmax(axis=1)
        sent = tab.ts_sent[rows, slot]
        remote = tc1 * 1e-9
        offset = remote - 0.5 * (sent + now)
        with np.errstate(invalid="ignore"):
            fast = (
                answer
                & ~many
                & awaited
                & tab.ts_banked[rows]
                & (bank.count[rows] > 0)
                & ~bank.odd[rows]
                & np.isfinite(remote)
                & (now >= sent)
                & np.isfinite(offset)
                & (np.abs(offset - bank.est[rows]) <= tab.reboot_jump[rows])
            )
        self.timesync_batched += int(fast.sum())
        if fast.any():
            r, k = rows[fast], slot[fast]
            tab.ts_open[r, k] = False
            tab.reboot_pending[r] = np.nan  # RebootDetector.exchange's "ok"
            kernel = None if self.jit is None else self.jit.offsets_add
            bank.add_many(r, sent[fast], remote[fast], np.full(r.size, now), kernel)
            tab.offset[r] = bank.est[r]  # publish_placement (the home is unchanged)
        slow = answer & ~fast & (awaited | many)
        if slow.any():
            links = self.links
            for i in np.flatnonzero(slow).tolist():
                links[int(rows[i])].take_timesync(int(tc1[i]), int(ts1[i]), now)

    def _heartbeats(self, hb, hrec, hkey, hrow, now_j, w_sys, seq, now: float) -> None:
        """The HEARTBEATs ``hb`` (frames; their payloads ``hrec``, status fields ``hkey``,
        vehicles ``hrow``) of this round (``now_j``), each as
        :meth:`gcs.service.link.VehicleLink.take` would. One that repeats what its link's
        last HEARTBEAT left in the status (:attr:`LinkTable.hb_last`), of a vehicle with
        only such repeats in the round, changes nothing but the time of the last
        HEARTBEAT: those in arrays; the rest (a new mode, arming, the first one) by the
        link, in frame order."""
        tab = self.table
        same = (hkey == tab.hb_last[hrow]).all(axis=1)
        changed = np.zeros(tab.n, dtype=bool)
        changed[hrow[now_j & ~same]] = True
        quiet = now_j & ~changed[hrow]
        if quiet.any():
            r = hrow[quiet]
            tab.last_heartbeat[r] = now
            links = self.links
            for i in r.tolist():  # the status object's copy of the time
                links[i].status.last_heartbeat = now
        full = now_j & changed[hrow]
        if full.any():
            fs = np.flatnonzero(full)
            vals = hrec[list(HB_FIELDS)][fs].tolist()
            for k, f, v in zip(fs.tolist(), hb[fs].tolist(), vals, strict=True):
                msg = Heartbeat(
                    **dict(zip(HB_FIELDS, v, strict=True)),
                    src_system=int(w_sys[f]),
                    src_component=AUTOPILOT,
                    packet_seq=int(seq[f]),
                )
                self.links[int(hrow[k])].take(msg, now)

    def _inert_homes(
        self, buf: np.ndarray, w: fb.FrameWalk, slow: np.ndarray, rows: np.ndarray, sf
    ) -> np.ndarray:
        """(D,) the slow datagrams of walk ``w`` (vehicles ``rows``) slow only for
        HOME_POSITIONs that repeat the home their link has (from the autopilot; a fleet
        streams it at 1 Hz beside its positions): such a frame changes nothing but the
        link's home flags, wherever it is taken among the vehicle's frames. A vehicle with
        a home in the flush that differs (a new or moved one) keeps them all per frame."""
        out = np.zeros(slow.size, dtype=bool)
        hf = np.flatnonzero(w.msgid == HOME_ID)
        if not hf.size:
            return out
        # what else keeps a slow datagram (frames ``sf``) per frame
        msgid, dg = w.msgid[sf], w.dg[sf]
        apart_f = (
            (msgid[:, None] == _APART_FROM_HOME).any(axis=1)
            | (w.sysid[sf] != self.sysids[rows[dg]])
            | ((msgid == LPN_ID) & (w.compid[sf] != AUTOPILOT))
        )
        apart = ~w.ok
        apart[dg[apart_f]] = True
        rec = self._payload_rows(buf, w.start[hf], w.plen[hf], HOME_DTYPE)
        hrow = rows[w.dg[hf]]
        # the link's status.home_lla, as its table row keeps it (NaN: none yet)
        known = self.table.home_lla[hrow]
        moved_f = (
            (w.compid[hf] != AUTOPILOT)
            | (rec["latitude"] * 1e-7 != known[:, 0])
            | (rec["longitude"] * 1e-7 != known[:, 1])
            | (rec["altitude"] * 1e-3 != known[:, 2])
        )
        moved = np.zeros(self.table.n, dtype=bool)
        moved[hrow[moved_f]] = True
        out[w.dg[hf]] = ~moved[hrow]
        out &= slow & ~apart
        return out

    def _positions(self, rows: np.ndarray, rec: np.ndarray, now: float) -> None:
        """LOCAL_POSITION_NED samples of distinct vehicles: what
        :meth:`gcs.service.link.VehicleLink._position` does, for all at once."""
        tab = self.table
        if self.jit is not None:  # the same in one compiled loop (rxjit.positions)
            rows, t, state, b_rows, b_code, b_boot, b_t = self.jit.positions(
                tab, rows, rec, now, _PAST, _FUTURE
            )
            if b_rows.size:
                self._refused(b_rows, b_code, b_boot, b_t, now)
            if rows.size:
                self.on_samples(rows, t, state, now)
            return
        place = tab.placeable(rows)
        if not place.all():  # not yet placeable in the common frame or on the clock
            rows, rec = rows[place], rec[place]
            if not rows.size:
                return
        boot_ms = rec["time_boot_ms"]
        t = boot_ms.astype(np.float64) * 1e-3 - tab.offset[rows]
        h = tab.home_enu[rows]
        # NED (north, east, down) about the home -> ENU (east, north, up) common frame
        # (float32 fields widened exactly before each operation)
        state = np.empty((rows.size, 6))
        np.add(h[:, 0], rec["y"], out=state[:, 0])
        np.add(h[:, 1], rec["x"], out=state[:, 1])
        np.subtract(h[:, 2], rec["z"], out=state[:, 2])
        state[:, 3] = rec["vy"]
        state[:, 4] = rec["vx"]
        np.negative(rec["vz"], out=state[:, 5])
        code = self._gate(tab.gate, rows, t, state, now)
        ok = code == 0
        if not ok.all():
            bad = np.flatnonzero(~ok)
            clock = bad[(code[bad] == _PAST) | (code[bad] == _FUTURE)]
            rc = rows[clock]
            tab.resync_wanted[rc] = True  # a clock that disagrees: check it at once
            tab.clock_run[rc] += 1
            tab.clock_last_boot[rc] = boot_ms[clock].astype(np.float64) * 1e-3
            tab.clock_last_at[rc] = now
            self._refused(rows[bad], code[bad], boot_ms[bad], t[bad], now)
            rows, t, state = rows[ok], t[ok], state[ok]
        tab.resync_wanted[rows] = False
        tab.clock_run[rows] = 0
        tab.clock_last_boot[rows] = np.nan
        tab.clock_last_at[rows] = np.nan
        tab.last_position_rx[rows] = now
        tab.last_good_t[rows] = np.maximum(tab.last_good_t[rows], t)
        tab.samples[rows] += 1
        if rows.size:
            self.on_samples(rows, t, state, now)

    def _refused(self, rows, code, boot_ms, t, now: float) -> None:
        """The once-per-kind warning of refused samples (vehicles ``rows``, verdict codes
        ``code``): a call only for a link not yet told of that kind (under a stall every
        vehicle's every sample can be refused for its time)."""
        for k in np.flatnonzero(~self.table.told[rows, code - 1]).tolist():
            kind = REJECT_KINDS[int(code[k]) - 1]
            self.links[int(rows[k])].warn_refused(kind, int(boot_ms[k]), float(t[k]), now)
