"""The receive state of a fleet's links as arrays, one row per link (pure: no I/O).

Each :class:`gcs.service.link.VehicleLink` keeps the state its position intake needs
(sequence-number loss, the telemetry gate, its clock-evidence run, the times of its last
accepted sample, its placement in the common frame, its receive counters) in one row of
a :class:`LinkTable` shared by the fleet. The per-frame path reads and writes its row; the
batched path (:mod:`gcs.service.rxbatch`) works on many rows at once; both see one state,
so a vehicle can move between them from one datagram to the next.
"""

from __future__ import annotations

import numpy as np

from gcs.service.gatebatch import GateArray
from gcs.service.plausibility import REJECT_KINDS, GateBounds
from gcs.service.seqloss import SeqLoss
from protocol.dialect import Dialect

DIALECTS = tuple(Dialect)
"""Dialect codes of :attr:`LinkTable.dialect` (index into this tuple)."""

ARMED_FLAG = 128
"""MAV_MODE_FLAG_SAFETY_ARMED in a HEARTBEAT's ``base_mode``."""

HB_KEY = ("sysid", "autopilot", "type", "custom_mode", "armed")
"""The columns of :attr:`LinkTable.hb_last`."""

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

    def note_peer(self, row: int, addr) -> None:
        """Link ``row``'s address is now ``addr`` (None: none): kept in :attr:`peer_id`
        so that the batched path checks every datagram's sender in one comparison."""
        ids = self.peer_ids
        self.peer_id[row] = -2 if addr is None else ids.setdefault(addr, len(ids))

    def placeable(self, rows: np.ndarray) -> np.ndarray:
        """(k,) rows with a home and a clock offset (their samples can be mapped)."""
        return np.isfinite(self.home_enu[rows, 0]) & np.isfinite(self.offset[rows])
