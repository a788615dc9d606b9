"""The fleet's STATUSTEXT messages into the service's log: made safe, rate-limited, grouped.

A vehicle's text is whatever bytes it sent, and every one used to become a log line as is:

* **log forging**: ASCII control characters passed the decoder (it replaces only bytes
  above 0x7F), so a text with a newline wrote a second, fake log line ("... WARNING
  gcs.service: ...") and an escape sequence reached the operator's terminal. Every
  character outside printable ASCII is now written as an escape (``\\x1b``, ``\\n``);
* **floods**: one vehicle sending texts as fast as it can filled the log at the rate of
  its datagrams. Each vehicle may log a burst of :data:`BURST` lines, then one every
  :data:`REFILL_S` seconds; the texts it sent beyond that are counted and said in one line
  per vehicle every :data:`SUMMARY_S` seconds;
* **a fleet saying the same**: at 1000 vehicles an event of the whole fleet (every vehicle
  reporting "offboard signal lost" at an engage) was 1000 lines logged one frame at a time
  on the receive path. The first vehicle's text is logged at once; the same text (and
  severity) from other vehicles, or again from the same one, within :data:`GROUP_S`
  seconds is logged as one line naming them and counting the repeats, at the next
  :meth:`VehicleTexts.flush` (the GCS heartbeat loop's, once a second). So the log takes
  at most two lines per line a vehicle's rate allows.

A text's MAV_SEVERITY picks the log level (0-3 error, 4 warning, 5-6 info, 7 debug; out of
range: info, with the number said). Each vehicle's last texts are kept (sanitised) in its
link status, and the counts of texts received and not logged are in the run's
``details.json`` per link. Pure bookkeeping on the service clock; no I/O but the log.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

__all__ = ["BURST", "GROUP_S", "REFILL_S", "SUMMARY_S", "VehicleTexts", "printable"]

log = logging.getLogger("gcs.service")

BURST = 5
"""Lines a vehicle may log at once before its rate limit applies."""
REFILL_S = 2.0
"""s: after the burst, one line per vehicle every REFILL_S (PX4 sends a few texts at an
arming or a mode change, then rarely)."""
GROUP_S = 1.0
"""s: the same text from several vehicles within this window is logged once, naming them."""
SUMMARY_S = 10.0
"""s: how often the texts a vehicle sent beyond its rate are said (one line per vehicle)."""
LIST_UP_TO = 8
"""Vehicles named in a grouped line (the rest counted)."""

_LEVELS = {0: logging.ERROR, 1: logging.ERROR, 2: logging.ERROR, 3: logging.ERROR}
_LEVELS.update({4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG})


def printable(text: str) -> str:
    """``text`` with every character outside printable ASCII (0x20-0x7E) escaped, and the
    backslash too, so that what is logged cannot be taken for anything but the text."""
    if text.isascii() and text.isprintable() and "\\" not in text:
        return text
    out = []
    for c in text:
        o = ord(c)
        if c == "\\":
            out.append("\\\\")
        elif 0x20 <= o <= 0x7E:
            out.append(c)
        elif c == "\n":
            out.append("\\n")
        elif c == "\r":
            out.append("\\r")
        elif c == "\t":
            out.append("\\t")
        elif o <= 0xFF:
            out.append(f"\\x{o:02x}")
        else:
            out.append(f"\\u{o:04x}")
    return "".join(out)


@dataclass
class _Budget:
    tokens: float = float(BURST)
    at: float = -math.inf
    unlogged: int = 0
    """Texts beyond the rate since the last summary line."""
    name: int = 0
    """How the log names the vehicle."""


@dataclass
class _Group:
    """A text logged at ``opened`` by vehicle ``first``; what the window added to it."""

    opened: float
    level: int
    line: str
    first: int
    others: set[int] = field(default_factory=set)
    """The other vehicles that said it."""
    texts: int = 0
    """Times it was said after the first (the first vehicle's repeats included)."""


class VehicleTexts:
    """Where a fleet's links hand their STATUSTEXT messages (one per fleet: the grouping
    spans the vehicles). ``names``: the vehicles' ids in the mission, by link index (a
    fleet over several links repeats system ids: 1-250 on each of four links at 1000
    vehicles); None: a vehicle is named by the system id its link gives. ``received``
    and ``unlogged``: totals per link index."""

    def __init__(self, names: tuple[int, ...] | None = None) -> None:
        self.names = names
        self._budget: dict[int, _Budget] = {}
        self._groups: dict[tuple[int, str], _Group] = {}
        self._summary_at = -math.inf
        self.received: dict[int, int] = {}
        self.unlogged: dict[int, int] = {}

    def name(self, index: int, sysid: int) -> int:
        """How the log names link ``index``'s vehicle (system id ``sysid``)."""
        return sysid if self.names is None else self.names[index]

    def take(self, index: int, sysid: int, severity: int, text: str, now: float) -> str:
        """Link ``index``'s vehicle's (system id ``sysid``) text at ``now`` (service
        clock, s): logged, grouped or counted; returns it sanitised (what the link status
        keeps)."""
        self.flush(now)
        clean = printable(text)
        self.received[index] = self.received.get(index, 0) + 1
        vid = self.name(index, sysid)
        level = _LEVELS.get(int(severity), logging.INFO)
        said = clean if int(severity) in _LEVELS else f"(severity {int(severity)}) {clean}"
        key = (level, said)
        group = self._groups.get(key)
        if group is not None:  # said within the window: in the window's line
            group.texts += 1
            if vid != group.first:
                group.others.add(vid)
            return clean
        b = self._budget.get(index)  # a line now: within the vehicle's rate
        if b is None:
            b = self._budget[index] = _Budget(at=now, name=vid)
        b.tokens = min(float(BURST), b.tokens + max(0.0, now - b.at) / REFILL_S)
        b.at = now
        if b.tokens < 1.0:
            b.unlogged += 1
            self.unlogged[index] = self.unlogged.get(index, 0) + 1
            return clean
        b.tokens -= 1.0
        self._groups[key] = _Group(now, level, said, vid)
        log.log(level, "vehicle %d says: %s", vid, said)
        return clean

    def flush(self, now: float) -> None:
        """The grouped lines of windows older than GROUP_S, and every SUMMARY_S the counts
        of texts not logged (a call at any rate: the GCS heartbeat's once a second)."""
        # windows in the order they opened (a key leaves the dict when its window closes,
        # so insertion order is opening order on the monotonic service clock): only the
        # closed ones at the front are visited, not every open window on every text
        groups = self._groups
        while groups:
            key = next(iter(groups))
            if now - groups[key].opened < GROUP_S:
                break
            g = groups.pop(key)
            if g.others:
                times = f", {g.texts} times in all" if g.texts > len(g.others) else ""
                log.log(
                    g.level,
                    "%d more vehicles said the same within %.0f s (%s%s): %s",
                    len(g.others),
                    GROUP_S,
                    _listed(g.others),
                    times,
                    g.line,
                )
            elif g.texts:
                log.log(
                    g.level,
                    "vehicle %d said it %d more times within %.0f s: %s",
                    g.first,
                    g.texts,
                    GROUP_S,
                    g.line,
                )
        if now - self._summary_at >= SUMMARY_S:
            over = {i: b.unlogged for i, b in self._budget.items() if b.unlogged}
            if over:
                named = [(self._budget[i].name, k) for i, k in over.items()]
                most = sorted(named, key=lambda sk: (-sk[1], sk[0]))
                said = ", ".join(f"vehicle {s}: {k}" for s, k in most[:LIST_UP_TO])
                if len(most) > LIST_UP_TO:
                    rest = most[LIST_UP_TO:]
                    said += f", {len(rest)} more vehicles: {sum(k for _, k in rest)}"
                log.warning(
                    "vehicle texts not logged (each vehicle logs %d at once, then one every "
                    "%.0f s): %s",
                    BURST,
                    REFILL_S,
                    said,
                )
                for i in over:
                    self._budget[i].unlogged = 0
            self._summary_at = now


def _listed(vids: set[int]) -> str:
    ids = sorted(vids)
    head = ", ".join(str(s) for s in ids[:LIST_UP_TO])
    more = len(ids) - LIST_UP_TO
    return f"vehicles {head}" + (f" and {more} more" if more > 0 else "")
