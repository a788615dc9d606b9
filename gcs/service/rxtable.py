"""The receive state of a fleet's links as arrays, one row per link (pure: no I/O).

Each :class:`gcs.service.link.VehicleLink` keeps the state its position intake needs
(sequence-number loss, the telemetry gate, its clock-evidence run, the times of its last
accepted sample, its placement in the common frame, its receive counters) in one row of
a :class:`LinkTable` shared by the fleet. The per-frame path reads and writes its row; the
batched path (:mod:`gcs.service.rxbatch`) works on many rows at once; both see one state,
so a vehicle can move between them from one datagram to the next.
"""

from __future__ import annotations

import math

import numpy as np

from gcs.core.timesync import OffsetBank
from gcs.service.gatebatch import GateArray
from gcs.service.plausibility import REJECT_KINDS, GateBounds, RebootDetector
from gcs.service.seqloss import SeqLoss
from protocol.dialect import Dialect

DIALECTS = tuple(Dialect)
"""Dialect codes of :attr:`LinkTable.dialect` (index into this tuple)."""

ARMED_FLAG = 128
"""MAV_MODE_FLAG_SAFETY_ARMED in a HEARTBEAT's ``base_mode``."""

HB_KEY = ("sysid", "autopilot", "type", "custom_mode", "armed")
"""The columns of :attr:`LinkTable.hb_last`."""

PENDING = 33
"""TIMESYNC requests awaited per link at most (one more than kept after a trim: a link
keeps the 16 newest once it awaits more than 32, :meth:`LinkTable.expect_timesync`)."""
_INT64 = (-(2**63), 2**63 - 1)

FAST_COUNTERS = ("datagrams", "bytes", "messages", "bad_crc", "unknown_msgid")
""":class:`protocol.codec.DecodeCounters` fields the batched path counts (per row)."""


class LinkTable:
    """Receive state of ``len(bounds)`` links (row k: the link of vehicle k)."""

    def __init__(self, bounds: list[GateBounds]) -> None:
        n = len(bounds)
        self.n = n
        self.seq = SeqLoss(n)
        self.gate = GateArray(bounds)
        self.resync_wanted = np.zeros(n, dtype=bool)
        self.clock_run = np.zeros(n, dtype=np.int64)
        self.clock_last_boot = np.full(n, np.nan)
        """Newest position refused as far past/future: its boot time (s), NaN if none."""
        self.clock_last_at = np.full(n, np.nan)
        """... and its arrival (service clock, s)."""
        self.last_position_rx = np.full(n, -np.inf)
        self.last_good_t = np.full(n, -np.inf)
        self.samples = np.zeros(n, dtype=np.int64)
        self.peer_seen = np.full(n, -np.inf)
        self.home_enu = np.full((n, 3), np.nan)
        """Each link's home in the common frame (m), NaN until known."""
        self.offset = np.full(n, np.nan)
        """Each link's TIMESYNC offset (vehicle − service clock, s), NaN until known."""
        self.dialect = np.full(n, DIALECTS.index(Dialect.PX4), dtype=np.int64)
        """Each vehicle's dialect as its last autopilot HEARTBEAT says (PX4 before one)."""
        self.engaged = np.zeros(n, dtype=bool)
        """... and whether it reports the mode it follows the service in."""
        self.last_heartbeat = np.full(n, -np.inf)
        """... and when that HEARTBEAT arrived (service clock, s)."""
        self.home_wanted = np.zeros(n, dtype=bool)
        """HOME_POSITION to be requested again (after a reboot)."""
        self.home_open = np.zeros(n, dtype=bool)
        """A new home is accepted (after a reboot)."""
        self.home_lla = np.full((n, 3), np.nan)
        """Each link's home as received (latitude, longitude degrees, altitude m: the
        link's ``status.home_lla``), NaN until known: the batched path tells a repeated
        HOME_POSITION from a new one in one comparison."""
        self.hb_last = np.full((n, len(HB_KEY)), -1, dtype=np.int64)
        """(n, :data:`HB_KEY`) what the link's last HEARTBEAT applied in full left in its
        status (system id, autopilot, type, custom mode, armed); -1 while none was (or
        while one is being applied): a HEARTBEAT that repeats it changes nothing but the
        time of the last one (the batched path's repeated HEARTBEATs)."""
        self.peer_changes = 0
        """Bumped whenever a link's address (:attr:`VehicleLink.peer`) changes: the send
        path's grouping of vehicles by address is cached on it."""
        self.peer_ids: dict = {}
        """Every address a link has been locked onto, as a small integer."""
        self.peer_id = np.full(n + 1, -2, dtype=np.int64)
        """(n + 1,) each link's address as its :attr:`peer_ids` number, -2 while it has
        none; the last entry (row -1: no link) is always -2 (:meth:`note_peer`)."""
        self.told = np.zeros((n, len(REJECT_KINDS)), dtype=bool)
        """(n, kinds) a refusal of that kind (``REJECT_KINDS`` order) was logged for the
        link (its once-per-kind warning): the batched path then skips the link's call."""
        self.counters = np.zeros((n, len(FAST_COUNTERS)), dtype=np.int64)
        """What the batched path decoded, per row and :data:`FAST_COUNTERS` field."""
        self.timesync = OffsetBank(n)
        """Each link's TIMESYNC offset estimator (its :meth:`OffsetBank.row`)."""
        self.ts_key = np.zeros((n, PENDING), dtype=np.int64)
        """(n, :data:`PENDING`) the TIMESYNC requests each link awaits (their ts1, ns)..."""
        self.ts_sent = np.zeros((n, PENDING))
        """... when each went (service clock, s) ..."""
        self.ts_open = np.zeros((n, PENDING), dtype=bool)
        """... and which slots hold one."""
        self.reboot_pending = np.full(n, np.nan)
        """Each link's :class:`RebootDetector` offset of a backwards jump awaiting a
        second exchange (s), NaN if none."""
        self.reboot_jump = np.full(n, np.nan)
        """... its ``reboot_jump_s``."""
        self.ts_banked = np.zeros(n, dtype=bool)
        """The link's estimator and reboot detector are this table's rows (not replaced,
        e.g. by a lockstep fleet's fixed offset): its TIMESYNC answers can be taken in
        arrays (:meth:`gcs.service.link.VehicleLink` says)."""

    def note_peer(self, row: int, addr) -> None:
        """Link ``row``'s address is now ``addr`` (None: none): kept in :attr:`peer_id`
        so that the batched path checks every datagram's sender in one comparison."""
        ids = self.peer_ids
        self.peer_id[row] = -2 if addr is None else ids.setdefault(addr, len(ids))

    def expect_timesync(self, row: int, ts1: int, now: float) -> None:
        """Link ``row`` awaits the answer to request ``ts1`` sent at ``now``; past 32
        awaited, only the 16 newest (largest ts1) are kept. A ts1 beyond int64 (no answer
        can carry it) is not kept."""
        if not _INT64[0] <= ts1 <= _INT64[1]:
            return
        key, op = self.ts_key[row], self.ts_open[row]
        hit = np.flatnonzero(op & (key == ts1))
        j = int(hit[0]) if hit.size else int(np.argmin(op))
        key[j], self.ts_sent[row, j], op[j] = ts1, now, True
        if int(op.sum()) > 32:
            at = np.flatnonzero(op)
            op[at[np.argsort(key[at], kind="stable")[:-16]]] = False

    def expect_timesync_many(self, rows: np.ndarray, ts1: int, now: float) -> None:
        """:meth:`expect_timesync` of one request for each of ``rows`` (distinct)."""
        rows = np.asarray(rows, dtype=np.int64)
        if not rows.size or not _INT64[0] <= ts1 <= _INT64[1]:
            return
        key, op = self.ts_key[rows], self.ts_open[rows]
        hit = op & (key == ts1)
        j = np.where(hit.any(axis=1), hit.argmax(axis=1), op.argmin(axis=1))
        self.ts_key[rows, j] = ts1
        self.ts_sent[rows, j] = now
        self.ts_open[rows, j] = True
        over = self.ts_open[rows].sum(axis=1) > 32
        for r in rows[over].tolist():  # a vehicle that answered none of 33: rare
            op1, key1 = self.ts_open[r], self.ts_key[r]
            at = np.flatnonzero(op1)
            op1[at[np.argsort(key1[at], kind="stable")[:-16]]] = False

    def pop_timesync(self, row: int, ts1: int) -> float | None:
        """When request ``ts1`` went to link ``row`` (s), no longer awaited; None if it
        is not awaited."""
        if not _INT64[0] <= ts1 <= _INT64[1]:
            return None
        hit = np.flatnonzero(self.ts_open[row] & (self.ts_key[row] == ts1))
        if not hit.size:
            return None
        j = int(hit[0])
        self.ts_open[row, j] = False
        return float(self.ts_sent[row, j])

    def pending_timesync(self, row: int) -> dict[int, float]:
        """The requests link ``row`` awaits: {ts1: sent}."""
        at = np.flatnonzero(self.ts_open[row])
        return dict(zip(self.ts_key[row, at].tolist(), self.ts_sent[row, at].tolist(), strict=True))

    def placeable(self, rows: np.ndarray) -> np.ndarray:
        """(k,) rows with a home and a clock offset (their samples can be mapped)."""
        return np.isfinite(self.home_enu[rows, 0]) & np.isfinite(self.offset[rows])


class RowRebootDetector(RebootDetector):
    """A :class:`RebootDetector` whose pending jump is row ``row`` of ``table``'s
    :attr:`LinkTable.reboot_pending` (the batched path clears it for in-line answers)."""

    def __init__(self, bounds: GateBounds, table: LinkTable, row: int) -> None:
        self.table, self.row = table, row
        table.reboot_jump[row] = bounds.reboot_jump_s
        super().__init__(bounds)

    @property
    def _pending(self) -> float | None:  # type: ignore[override]
        v = float(self.table.reboot_pending[self.row])
        return None if math.isnan(v) else v

    @_pending.setter
    def _pending(self, value: float | None) -> None:
        self.table.reboot_pending[self.row] = math.nan if value is None else value
