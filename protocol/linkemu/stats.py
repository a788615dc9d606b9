"""Snapshots of the emulator's counters, and the table printed when it stops."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from protocol.faults import DelaySummary

__all__ = ["DirectionStats", "EmulatorStats", "format_stats"]


@dataclass(frozen=True, slots=True)
class DirectionStats:
    """Counters of one direction of one link at one moment.

    ``received`` counts datagrams the fault model saw. Before it, ``rx_dropped`` were
    dropped because the socket's receive queue was full, and ``rx_kernel`` by the kernel
    because the socket buffer was (Linux only). Of the ``forwarded`` copies,
    ``sent`` left through a socket, ``unroutable`` had nowhere to go (an uplink datagram
    before the vehicle was heard from) and ``in_flight`` are still delayed.
    """

    link: int
    direction: str
    received: int
    forwarded: int
    dropped_loss: int
    dropped_outage: int
    dropped_queue: int
    duplicated: int
    reordered: int
    in_flight: int
    sent: int
    unroutable: int
    rx_dropped: int
    rx_kernel: int
    tx_errors: int
    delay: DelaySummary
    """Delays given to forwarded copies, seconds of sim time."""

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_outage + self.dropped_queue


@dataclass(frozen=True, slots=True)
class EmulatorStats:
    """Every direction of every link, ordered (link 1 downlink, link 1 uplink, ...)."""

    directions: tuple[DirectionStats, ...]
    sim_time: float
    """Sim seconds since the emulator's epoch when the snapshot was taken."""

    def get(self, link: int, direction: str) -> DirectionStats:
        """The stats of ``link`` (1..N), ``direction`` ``"downlink"`` or ``"uplink"``."""
        for d in self.directions:
            if d.link == link and d.direction == direction:
                return d
        raise KeyError((link, direction))

    def as_dict(self) -> dict[str, object]:
        """Plain values (for JSON); NaN delays become None."""

        def clean(v: object) -> object:
            if isinstance(v, float) and math.isnan(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return v

        return {
            "sim_time_s": self.sim_time,
            "directions": [clean(asdict(d)) for d in self.directions],
        }


_COLUMNS = (
    ("link", 4),
    ("dir", 4),
    ("recv", 8),
    ("fwd", 8),
    ("loss", 7),
    ("outage", 7),
    ("queue", 6),
    ("kernel", 6),
    ("dup", 6),
    ("reord", 6),
    ("sent", 8),
    ("noroute", 7),
    ("p50 ms", 8),
    ("p99 ms", 8),
    ("max ms", 8),
)


def _ms(v: float) -> str:
    return "-" if math.isnan(v) else f"{v * 1e3:.2f}"


def format_stats(stats: EmulatorStats) -> str:
    """A per-link, per-direction table of the counters and delays."""
    head = " ".join(name.rjust(w) for name, w in _COLUMNS)
    lines = [head]
    for d in stats.directions:
        cells = (
            d.link,
            "down" if d.direction == "downlink" else "up",
            d.received,
            d.forwarded,
            d.dropped_loss,
            d.dropped_outage,
            d.dropped_queue + d.rx_dropped,
            d.rx_kernel,
            d.duplicated,
            d.reordered,
            d.sent,
            d.unroutable,
            _ms(d.delay.p50),
            _ms(d.delay.p99),
            _ms(d.delay.max),
        )
        lines.append(" ".join(str(c).rjust(w) for c, (_, w) in zip(cells, _COLUMNS, strict=True)))
    lines.append(
        f"({stats.sim_time:.2f} s of sim time; queue: in-flight and receive-queue drops; "
        "kernel: socket-buffer drops)"
    )
    return "\n".join(lines)
