"""Bounds on the work one sender can cause a simulated vehicle, and refusal counters.

Pure Python, no I/O, no clock of its own: every call takes the time (s, sim time in the
engine) so a stepped clock makes tests exact.

* :class:`WorkBudget`: token buckets of *work*, not datagrams. Each (vehicle, peer) has
  a bucket of messages handled per second and one of bytes per second, the bytes being
  those received (charged before decoding) plus those of the replies generated (charged
  after encoding; a reply may overdraw the bucket, which then refuses until refilled).
  Every vehicle also has an aggregate bucket (``vehicle_factor`` times the per-peer
  rates), so many source ports cannot multiply the budget. Peers are bounded in number
  per vehicle and forgotten after ``peer_expiry`` s of silence.
* :class:`Rejections`: per-vehicle counts of refused or dropped input by kind
  (:data:`KINDS`), with fleet totals for stats and exit summaries.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Hashable
from dataclasses import dataclass
from types import ModuleType

import numpy as np

__all__ = ["KINDS", "Rejections", "RxBudget", "WorkBudget"]


KINDS = (
    "oversize",
    "budget_bytes",
    "budget_messages",
    "handler_error",
    "encode_error",
    "command_refused",
    "command_unsupported",
    "param_refused",
    "mission_refused",
    "setpoint_refused",
    "lockstep_ahead",
)
"""Kinds of refused/dropped input counted by :class:`Rejections`:

* ``oversize``: a datagram above :attr:`RxBudget.max_datagram` bytes, dropped undecoded;
* ``budget_bytes`` / ``budget_messages``: a datagram or message dropped because its
  sender's (or the vehicle's) work budget was spent;
* ``handler_error`` / ``encode_error``: a handler or a reply's encoding failed (a bug
  or an unforeseen field value); the sender got a refusal, the vehicle went on;
* ``command_refused`` / ``command_unsupported``: COMMAND_ACK other than ACCEPTED;
* ``param_refused``: PARAM_SET/PARAM_REQUEST_READ answered with PARAM_ERROR;
* ``mission_refused``: MISSION_ACK with an error;
* ``lockstep_ahead``: in lockstep, a setpoint naming a step more than
  :data:`vehicle_sim.engine.MAX_HOLD_STEPS` ahead (or one beyond the bound of held
  setpoints): applied at once instead of held, and not counted as the step's setpoint;
* ``setpoint_refused``: an offboard setpoint refused whole.
"""


@dataclass(frozen=True)
class RxBudget:
    """Limits on what one sender may make one vehicle do (rates per second of sim time).

    The defaults admit every legitimate client seen (a 50 Hz setpoint stream, a
    parameter download, a 2000-item mission upload) with a wide margin and bound a
    flood to a few per cent of one core per vehicle.
    """

    messages_per_s: float = 400.0
    messages_burst: float = 200.0
    bytes_per_s: float = 24_000.0
    bytes_burst: float = 16_384.0
    vehicle_factor: float = 2.0
    """The vehicle's aggregate bucket allows this many peers' worth of work."""
    max_datagram: int = 8192
    """Larger datagrams are dropped before decoding (a MAVLink frame is ≤ 280 bytes)."""
    max_peers: int = 8
    """Peers (source addresses) tracked per vehicle; the least recently heard is evicted."""
    peer_expiry: float = 10.0
    """s of silence after which a peer's bucket is forgotten."""

    def __post_init__(self) -> None:
        for name in ("messages_per_s", "messages_burst", "bytes_per_s", "bytes_burst"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RxBudget.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.vehicle_factor) and self.vehicle_factor >= 1):
            raise ValueError("RxBudget.vehicle_factor must be >= 1")
        if self.bytes_burst < self.max_datagram:
            raise ValueError("RxBudget.bytes_burst must be >= max_datagram")
        if not 256 <= self.max_datagram <= 65536:
            raise ValueError("RxBudget.max_datagram must be 256..65536")
        if self.max_peers < 1:
            raise ValueError("RxBudget.max_peers must be >= 1")
        if not (math.isfinite(self.peer_expiry) and self.peer_expiry > 0):
            raise ValueError("RxBudget.peer_expiry must be finite and > 0")


class WorkBudget:
    """Token buckets of work per (vehicle, peer) and per vehicle (see the module docstring).

    The buckets live in arrays (``(n, max_peers)`` peer slots, ``(n,)`` vehicle buckets)
    so that :meth:`admit_frames` can charge one frame to each of many vehicles in one
    numpy pass, with the same arithmetic, in the same order, as the scalar calls.
    A vehicle's peers are kept least recently used first (by a use counter): an unknown
    peer first expires those silent for ``peer_expiry`` s (bucket times only grow, so
    these are a prefix of that order), then evicts the least recently used one if all
    ``max_peers`` slots are taken.

    Args:
        n: number of vehicles.
        config: the limits.
    """

    def __init__(self, n: int, config: RxBudget | None = None) -> None:
        self.config = cfg = config if config is not None else RxBudget()
        self.n = n
        p = cfg.max_peers
        self._slots: list[dict[Hashable, int]] = [{} for _ in range(n)]
        """Per vehicle, each tracked peer's slot (column of the peer arrays)."""
        # the buckets: Python arrays (fast element access for the calls one frame at a
        # time) and numpy views of the same memory (for admit_frames); peer slot (k, j)
        # is element k * max_peers + j
        self._pm, self._pb, self._pt = (array("d", bytes(8 * n * p)) for _ in range(3))
        self._pu = array("q", bytes(8 * n * p))
        self._p_msgs, self._p_bytes, self._p_t = (
            np.frombuffer(a, dtype=np.float64).reshape(n, p) for a in (self._pm, self._pb, self._pt)
        )
        self._p_use = np.frombuffer(self._pu, dtype=np.int64).reshape(n, p)
        self._uses = 0
        self._changes = 0
        """Bumped whenever a vehicle's peers change (the :meth:`known` cache's version)."""
        self._known: dict[Hashable, tuple[int, np.ndarray]] = {}
        f = cfg.vehicle_factor
        self._vm = array("d", [cfg.messages_burst * f] * n)
        self._vb = array("d", [cfg.bytes_burst * f] * n)
        self._vt = array("d", bytes(8 * n))
        self._vs = array("b", bytes(n))
        self._v_msgs, self._v_bytes, self._v_t = (
            np.frombuffer(a, dtype=np.float64) for a in (self._vm, self._vb, self._vt)
        )
        self._started = np.frombuffer(self._vs, dtype=np.int8)
        self.jit: ModuleType | None = None
        """:mod:`vehicle_sim.rxjit` to charge :meth:`admit_frames` in one compiled loop (the
        same arithmetic, the same bits); None: numpy."""

    def bucket_arrays(self) -> tuple[np.ndarray, ...]:
        """The buckets' arrays, written in place: peer slots' messages, bytes and time
        (n, max_peers), whether each vehicle's own bucket started (n,) int8, and its
        messages, bytes and time (n,)."""
        return (
            self._p_msgs,
            self._p_bytes,
            self._p_t,
            self._started,
            self._v_msgs,
            self._v_bytes,
            self._v_t,
        )

    def _slot(self, k: int, peer: Hashable, now: float) -> int:
        """Peer ``peer``'s slot (element) of vehicle k, refilled at ``now`` (a new one if
        unknown), marked most recently used; vehicle k's own bucket refilled too."""
        cfg = self.config
        slots = self._slots[k]
        j = slots.get(peer)
        base = k * cfg.max_peers
        pm, pb, pt = self._pm, self._pb, self._pt
        if j is None:
            cutoff = now - cfg.peer_expiry
            for q, i in list(slots.items()):
                if pt[base + i] < cutoff:
                    del slots[q]
            if len(slots) >= cfg.max_peers:
                oldest = min(slots, key=lambda q: self._pu[base + slots[q]])
                del slots[oldest]
            j = min(set(range(cfg.max_peers)) - set(slots.values()))
            slots[peer] = j
            self._changes += 1
            e = base + j
            pm[e] = cfg.messages_burst
            pb[e] = cfg.bytes_burst
            pt[e] = now
        else:
            e = base + j
            dt = now - pt[e]
            if dt > 0:
                pm[e] = min(cfg.messages_burst, pm[e] + dt * cfg.messages_per_s)
                pb[e] = min(cfg.bytes_burst, pb[e] + dt * cfg.bytes_per_s)
            pt[e] = now
        self._uses += 1
        self._pu[e] = self._uses
        if not self._vs[k]:
            self._vs[k] = 1
            self._vt[k] = now
        f = cfg.vehicle_factor
        dt = now - self._vt[k]
        if dt > 0:
            self._vm[k] = min(cfg.messages_burst * f, self._vm[k] + dt * cfg.messages_per_s * f)
            self._vb[k] = min(cfg.bytes_burst * f, self._vb[k] + dt * cfg.bytes_per_s * f)
        self._vt[k] = now
        return e

    def admit_bytes(self, k: int, peer: Hashable, nbytes: int, now: float) -> bool:
        """Charge ``nbytes`` received from ``peer``; False (nothing charged) if unaffordable."""
        e = self._slot(k, peer, now)
        if self._pb[e] < nbytes or self._vb[k] < nbytes:
            return False
        self._pb[e] -= nbytes
        self._vb[k] -= nbytes
        return True

    def admit_message(self, k: int, peer: Hashable, now: float) -> bool:
        """Charge one message handled; False if the peer's or the vehicle's budget is spent
        (messages or bytes: a reply that overdrew the byte bucket stops further work)."""
        e = self._slot(k, peer, now)
        if self._pm[e] < 1.0 or self._vm[k] < 1.0 or self._pb[e] <= 0 or self._vb[k] <= 0:
            return False
        self._pm[e] -= 1.0
        self._vm[k] -= 1.0
        return True

    def charge_reply(self, k: int, peer: Hashable, nbytes: int, now: float) -> None:
        """Charge the bytes of replies generated for ``peer`` (may overdraw)."""
        e = self._slot(k, peer, now)
        self._pb[e] -= nbytes
        self._vb[k] -= nbytes

    def peers(self, k: int) -> int:
        """Peers of vehicle k currently tracked."""
        return len(self._slots[k])

    def known(self, ks: np.ndarray, peer: Hashable) -> np.ndarray:
        """(m,) slot of ``peer`` for each vehicle ``ks``, -1 where it is not tracked."""
        got = self._known.get(peer)
        if (got is None or got[0] != self._changes) and 8 * ks.size < self.n:
            slots = self._slots  # a few vehicles: look them up
            return np.fromiter(
                (slots[k].get(peer, -1) for k in ks.tolist()), dtype=np.int64, count=ks.size
            )
        if got is None or got[0] != self._changes:
            slots = self._slots
            col = np.fromiter((s.get(peer, -1) for s in slots), dtype=np.int64, count=self.n)
            if len(self._known) >= 4 * self.config.max_peers:
                self._known.clear()  # many senders (a flood): bounded, rebuilt on demand
            got = self._known[peer] = (self._changes, col)
        return got[1][ks]

    def admit_frames(
        self,
        ks: np.ndarray,
        slot: np.ndarray,
        nbytes: np.ndarray,
        now: float,
        order: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One datagram of ``nbytes[i]`` bytes holding one message, from one peer already
        tracked (``slot``, :meth:`known`), for each of the distinct vehicles ``ks``: what
        :meth:`admit_bytes` and then :meth:`admit_message` do for each, in one pass.
        Returns (bytes admitted, message admitted) per vehicle; a message whose bytes
        were refused is not admitted either. ``order`` (m,): the frames are those of
        several calls, frame i of the ``order[i]``-th (any increasing numbering), and the
        peer slots are marked used as those calls one after the other would mark them."""
        cfg = self.config
        f = cfg.vehicle_factor
        # each peer slot of ks now the most recently used of its vehicle
        if order is None:
            self._uses += 1
            self._p_use[ks, slot] = self._uses
        else:
            calls, rank = np.unique(order, return_inverse=True)
            self._p_use[ks, slot] = self._uses + 1 + rank.reshape(-1)
            self._uses += calls.size
        if self.jit is not None:
            return self.jit.admit_frames(self, ks, slot, nbytes, now)
        pm, pb, pt = self._p_msgs[ks, slot], self._p_bytes[ks, slot], self._p_t[ks, slot]
        dt = now - pt
        up = dt > 0
        pm = np.where(up, np.minimum(cfg.messages_burst, pm + dt * cfg.messages_per_s), pm)
        pb = np.where(up, np.minimum(cfg.bytes_burst, pb + dt * cfg.bytes_per_s), pb)
        fresh = self._started[ks] == 0
        self._started[ks] = 1
        vt = np.where(fresh, now, self._v_t[ks])
        vm, vb = self._v_msgs[ks], self._v_bytes[ks]
        dt = now - vt
        up = dt > 0
        vm = np.where(up, np.minimum(cfg.messages_burst * f, vm + dt * cfg.messages_per_s * f), vm)
        vb = np.where(up, np.minimum(cfg.bytes_burst * f, vb + dt * cfg.bytes_per_s * f), vb)
        nb = nbytes.astype(float)
        ok_b = ~((pb < nb) | (vb < nb))
        pb = np.where(ok_b, pb - nb, pb)
        vb = np.where(ok_b, vb - nb, vb)
        ok_m = ok_b & ~((pm < 1.0) | (vm < 1.0) | (pb <= 0) | (vb <= 0))
        pm = np.where(ok_m, pm - 1.0, pm)
        vm = np.where(ok_m, vm - 1.0, vm)
        self._p_msgs[ks, slot], self._p_bytes[ks, slot], self._p_t[ks, slot] = pm, pb, now
        self._v_msgs[ks], self._v_bytes[ks], self._v_t[ks] = vm, vb, now
        return ok_b, ok_m


class Rejections:
    """Per-vehicle counts of refused/dropped input by kind (:data:`KINDS`)."""

    def __init__(self, n: int) -> None:
        self.counts = np.zeros((n, len(KINDS)), dtype=np.int64)
        self._col = {name: i for i, name in enumerate(KINDS)}

    def add(self, k: int, kind: str, count: int = 1) -> None:
        self.counts[k, self._col[kind]] += count

    def add_each(self, ks: np.ndarray, kind: str) -> None:
        """One ``kind`` for each of the distinct vehicles ``ks``."""
        self.counts[ks, self._col[kind]] += 1

    def get(self, kind: str, k: int | None = None) -> int:
        """Count of ``kind`` for vehicle k, or for the fleet when k is None."""
        col = self.counts[:, self._col[kind]]
        return int(col.sum() if k is None else col[k])

    def totals(self) -> dict[str, int]:
        """Fleet totals by kind."""
        return {name: int(v) for name, v in zip(KINDS, self.counts.sum(axis=0), strict=True)}
