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
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass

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


class _Bucket:
    __slots__ = ("bytes", "msgs", "t")

    def __init__(self, msgs: float, nbytes: float, t: float) -> None:
        self.msgs = msgs
        self.bytes = nbytes
        self.t = t


class WorkBudget:
    """Token buckets of work per (vehicle, peer) and per vehicle (see the module docstring).

    Args:
        n: number of vehicles.
        config: the limits.
    """

    def __init__(self, n: int, config: RxBudget | None = None) -> None:
        self.config = cfg = config if config is not None else RxBudget()
        self.n = n
        self._peers: list[OrderedDict[Hashable, _Bucket]] = [OrderedDict() for _ in range(n)]
        f = cfg.vehicle_factor
        self._vehicle = [
            _Bucket(cfg.messages_burst * f, cfg.bytes_burst * f, 0.0) for _ in range(n)
        ]
        self._started = [False] * n

    def _refill(self, b: _Bucket, now: float, factor: float) -> None:
        cfg = self.config
        dt = now - b.t
        if dt > 0:
            b.msgs = min(cfg.messages_burst * factor, b.msgs + dt * cfg.messages_per_s * factor)
            b.bytes = min(cfg.bytes_burst * factor, b.bytes + dt * cfg.bytes_per_s * factor)
        b.t = now

    def _buckets(self, k: int, peer: Hashable, now: float) -> tuple[_Bucket, _Bucket]:
        cfg = self.config
        peers = self._peers[k]
        b = peers.get(peer)
        if b is None:
            cutoff = now - cfg.peer_expiry
            while peers and next(iter(peers.values())).t < cutoff:
                peers.popitem(last=False)
            if len(peers) >= cfg.max_peers:
                peers.popitem(last=False)
            b = peers[peer] = _Bucket(cfg.messages_burst, cfg.bytes_burst, now)
        else:
            peers.move_to_end(peer)
            self._refill(b, now, 1.0)
        v = self._vehicle[k]
        if not self._started[k]:
            self._started[k] = True
            v.t = now
        self._refill(v, now, cfg.vehicle_factor)
        return b, v

    def admit_bytes(self, k: int, peer: Hashable, nbytes: int, now: float) -> bool:
        """Charge ``nbytes`` received from ``peer``; False (nothing charged) if unaffordable."""
        b, v = self._buckets(k, peer, now)
        if b.bytes < nbytes or v.bytes < nbytes:
            return False
        b.bytes -= nbytes
        v.bytes -= nbytes
        return True

    def admit_message(self, k: int, peer: Hashable, now: float) -> bool:
        """Charge one message handled; False if the peer's or the vehicle's budget is spent
        (messages or bytes: a reply that overdrew the byte bucket stops further work)."""
        b, v = self._buckets(k, peer, now)
        if b.msgs < 1.0 or v.msgs < 1.0 or b.bytes <= 0 or v.bytes <= 0:
            return False
        b.msgs -= 1.0
        v.msgs -= 1.0
        return True

    def charge_reply(self, k: int, peer: Hashable, nbytes: int, now: float) -> None:
        """Charge the bytes of replies generated for ``peer`` (may overdraw)."""
        b, v = self._buckets(k, peer, now)
        b.bytes -= nbytes
        v.bytes -= nbytes

    def peers(self, k: int) -> int:
        """Peers of vehicle k currently tracked."""
        return len(self._peers[k])


class Rejections:
    """Per-vehicle counts of refused/dropped input by kind (:data:`KINDS`)."""

    def __init__(self, n: int) -> None:
        self.counts = np.zeros((n, len(KINDS)), dtype=np.int64)
        self._col = {name: i for i, name in enumerate(KINDS)}

    def add(self, k: int, kind: str, count: int = 1) -> None:
        self.counts[k, self._col[kind]] += count

    def get(self, kind: str, k: int | None = None) -> int:
        """Count of ``kind`` for vehicle k, or for the fleet when k is None."""
        col = self.counts[:, self._col[kind]]
        return int(col.sum() if k is None else col[k])

    def totals(self) -> dict[str, int]:
        """Fleet totals by kind."""
        return {name: int(v) for name, v in zip(KINDS, self.counts.sum(axis=0), strict=True)}
