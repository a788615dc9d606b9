"""Telemetry as columns, and its JSON text built in numpy (issue 12: 1000 vehicles).

No I/O: :func:`telemetry_columns` turns the service's vehicle columns into the rounded
telemetry columns, :meth:`TelemetryColumns.rows` into the per-vehicle message objects and
:meth:`TelemetryColumns.fleet_json` into the text of the fleet message
(``docs/mqtt.md``). Both carry the same numbers, bit for bit.

Two things of the Python path are kept exactly while no Python runs per vehicle:

* **Rounding.** ``round(x, n)`` is Python's correctly rounded decimal rounding; numpy's
  ``rint(x * 10**n) / 10**n`` differs from it where ``x * 10**n`` (rounded to a double)
  falls on the other side of a half than the exact product, or lands on one.
  :func:`round_like_python` takes numpy's result where the product is further from a half
  than its rounding error can reach (then both give the same integer ``R`` and the same
  double ``R / 10**n``) and Python's ``round`` for the rest (about 1 in 10**8 positions;
  up to ~1 % of the ``t_s`` after months of a monotonic clock, whose microseconds then
  near a double's resolution). A value computed by numpy that may differ from Python's own
  by a few ulp (``arctan2``, ``hypot``) is doubted with that slack, and its doubted
  elements are recomputed the Python way (``exact``).
* **Text.** ``repr`` of a double ``R / 10**n`` whose ``|R| < 10**15`` is that decimal with
  its trailing zeros cut (a decimal of at most 15 significant digits survives the round
  trip through a double, so no shorter one maps to the same double), written in fixed
  notation from 1e-4 up: :func:`json_lists` writes those digits from the integers, in
  numpy (:func:`numpy_text`) or in its compiled twin (:mod:`gcs.service.textjit`). A
  column with a value outside that range (rare: a position beyond 10**12 m, a time under
  0.1 ms) is written by ``json.dumps`` instead; a value JSON cannot hold (NaN, infinity)
  raises ``ValueError`` as ``json.dumps(..., allow_nan=False)`` does.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

T_DIGITS = 6
"""``t_s`` to the microsecond (far below what the clock offset estimate resolves)."""
POSITION_DIGITS = 3
VELOCITY_DIGITS = 3
HEADING_DIGITS = 2
SPEED_DIGITS = 3
AGE_DIGITS = 4

SLACK_ULPS = 64
"""Ulps (of the scaled value) by which numpy's ``arctan2``/``hypot`` may differ from
Python's ``math`` and still be rounded by numpy; ``tests/test_telemetry_json.py`` checks
that the two differ by at most a quarter of it."""

_FIXED_MAX = 10**15


def round_like_python(
    v: np.ndarray,
    ndigits: int,
    exact: Callable[[np.ndarray], list[float]] | None = None,
    slack_ulps: float = 2.0,
) -> np.ndarray:
    """``round(x, ndigits)`` of Python for every element, bit for bit (float64, any shape).

    ``v`` holds the values to round; where they may differ from the Python path's own by
    up to ``slack_ulps`` ulp, ``exact(flat_indices)`` gives the Python path's values of
    those (flat) elements, which are then rounded by ``round``. The default slack covers
    the multiplication's own rounding (half an ulp).
    """
    v = np.asarray(v, dtype=np.float64)
    out, idx = _round_flat(v.ravel(), 10.0**ndigits, slack_ulps)
    if idx.size:
        src = v.ravel()[idx].tolist() if exact is None else exact(idx)
        for i, x in zip(idx.tolist(), src, strict=True):
            out[i] = round(x, ndigits)
    return out.reshape(v.shape)


def _round_flat(v: np.ndarray, s, slack_ulps) -> tuple[np.ndarray, np.ndarray]:
    """numpy's ``rint(v * s) / s`` of a flat ``v`` (``s`` = 10**ndigits and the slack,
    each a scalar or one per element) and the indices where it may not be Python's
    ``round``: where ``v * s`` is within ``slack_ulps`` ulp (of at least 1) of a half, or
    not below 2**50."""
    with np.errstate(invalid="ignore", over="ignore"):
        y = v * s
        r = np.rint(y)
        ay = np.abs(y)
        # |y - r| is exact (the two are within a factor of 2, or r is 0), and so is
        # 0.5 minus it where it is near 0.5; (ay + 1) * 2**-52 bounds an ulp of max(ay, 1)
        doubt = 0.5 - np.abs(y - r) <= (ay + 1.0) * (slack_ulps * 2.0**-52)
        doubt |= ~(ay < 2.0**50)  # (NaN and infinity too)
        out = r / s
    return out, np.flatnonzero(doubt)


Writer = Callable[[np.ndarray, int, int, bool], "str | None"]
"""What writes a column's values (:func:`numpy_text`, or its compiled twin
:func:`gcs.service.textjit.fixed_text`)."""


def json_lists(
    columns: Sequence[tuple[np.ndarray, int | None]], writer: Writer | None = None
) -> list[str]:
    """The JSON text of each ``(array, ndigits)``: a list (shape (n,)) or a list of lists
    (shape (n, k)), every value written as ``json.dumps`` writes it, ``,`` between values.

    A float array holds doubles already rounded to ``ndigits`` (:func:`round_like_python`):
    each is ``R / 10**ndigits`` for an integer ``R``; ``ndigits`` None: an integer array.
    A column with a value outside the fixed-notation range is written by ``json.dumps``;
    ``ValueError`` for a NaN or an infinity. (Each column is written on its own: in one
    pass of all of them the arrays outgrow the caches and it costs twice as much.)
    ``writer``: :func:`gcs.service.textjit.fixed_text` where numba is loaded (the same
    text), else :func:`numpy_text`.
    """
    w = numpy_text if writer is None else writer
    out = []
    for arr, nd in columns:
        arr = np.asarray(arr)  # noqa: PLW2901
        text = None
        if arr.size:
            # (a float has a decimal: "3.0"; an integer is exact as a double below 2**53)
            d = 0 if nd is None else max(nd, 1)
            text = w(
                arr.astype(np.float64).ravel(), arr.shape[1] if arr.ndim == 2 else 0, d, nd is None
            )
        if text is None:
            text = json.dumps(arr.tolist(), separators=(",", ":"), allow_nan=False)
        out.append(text)
    return out


def numpy_text(v: np.ndarray, k: int, d: int, integer: bool) -> str | None:
    """The JSON list of the values ``v`` (m,), ``k`` a row (0: a flat list), each
    ``R / 10**d`` (or, ``integer``, an integer as a double); None if one is outside
    fixed notation (below 1e-4 or 15 significant digits: ``json.dumps`` writes it
    then); ``ValueError`` for a NaN or an infinity."""
    if integer:
        a = np.abs(v)
        ok = bool((a < _FIXED_MAX).all())
    else:
        if not np.isfinite(v).all():
            raise ValueError("Out of range float values are not JSON compliant")
        # R itself: |v| * 10**d is within an ulp of the integer R (|R| < 2**51)
        with np.errstate(over="ignore"):
            a = np.rint(np.abs(v) * 10.0**d)
        # fixed notation as repr writes it: from 1e-4 up, at most 15 significant digits
        ok = bool(((a < _FIXED_MAX) & ((a == 0) | (a >= 10.0 ** max(0, d - 4)))).all())
    if not ok:
        return None
    rows = np.zeros((v.size // max(k, 1), max(k, 1), 2), dtype=bool)
    if k:
        rows[:, 0, 0] = rows[:, -1, 1] = True
    body = _fixed_fields(a, np.signbit(v), rows[:, :, 0].ravel(), rows[:, :, 1].ravel(), d)
    # (the last value's ',' left out)
    return "[" + body[:-1] + "]"


def _fixed_fields(
    a: np.ndarray, neg: np.ndarray, first: np.ndarray, last: np.ndarray, d: int
) -> str:
    """The text of values ``|v| * 10**d = a`` (m,), integers below 10**15 (as floats), with
    their signs ``neg``, each followed by ``,``: ``[`` before a ``first`` of its row, ``]``
    after a ``last``; with ``d`` 0, integers (no ``.``).

    The digits are worked out one row per place, so that every numpy operation runs
    along all the values at once (along a row of a few elements, numpy costs ~10 times
    as much), then written into a field per value whose unused characters are dropped.
    """
    m = a.size
    af = a.reshape(1, m)
    int_w = max(1, len(str(int(af.max()) // 10**d)))
    places = d + int_w
    # q[p] = floor(a / 10**p), p = 0..places: a correctly rounded quotient of an integer
    # below 10**15 by 10**p never reaches the next integer (the gap, at least 10**-p,
    # exceeds half its ulp), so floor gives it exactly
    pw = 10.0 ** np.arange(places + 1).reshape(-1, 1)
    q = np.floor(af / pw)
    digits = q[:-1] - 10.0 * q[1:]  # (places, m): the digit at each place, 10**-d first
    # one field per value, a row of (m, w): '[' '-' int digits ['.' decimals] ']' ','
    w = 2 + int_w + (1 + d if d else 0) + 2
    chars = np.empty((m, w), dtype=np.uint8)
    keep = np.empty((m, w), dtype=bool)
    chars[:, 0] = ord("[")
    keep[:, 0] = first
    chars[:, 1] = ord("-")
    keep[:, 1] = neg
    # integer digits, most significant first: the units digit always, the others where
    # the value reaches them
    ints = slice(places - 1, d - 1 if d else None, -1)
    chars[:, 2 : 2 + int_w] = (digits[ints] + ord("0")).T
    keep[:, 2 : 2 + int_w] = (q[ints] > 0).T
    keep[:, 1 + int_w] = True
    j = 2 + int_w
    if d:
        chars[:, j] = ord(".")
        keep[:, j] = True
        chars[:, j + 1 : j + 1 + d] = (digits[d - 1 :: -1] + ord("0")).T
        # a decimal where it or one after it is not 0; the first always
        keep[:, j + 1 : j + 1 + d] = ((q[d:0:-1] * pw[d:0:-1]) != af).T
        keep[:, j + 1] = True
        j += 1 + d
    chars[:, j] = ord("]")
    keep[:, j] = last
    chars[:, j + 1] = ord(",")
    keep[:, j + 1] = True
    return chars[keep].tobytes().decode("ascii")


@dataclass(frozen=True)
class TelemetryColumns:
    """The telemetry of the heard vehicles with finite states, fleet order, rounded as
    the messages carry it. Shapes: ``sysid`` (n,) int; ``t_s``, ``heading_deg``,
    ``speed_mps``, ``link_age_s`` (n,); ``position_m``, ``velocity_mps`` (n, 3) ENU."""

    sysid: np.ndarray
    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    heading_deg: np.ndarray
    speed_mps: np.ndarray
    link_age_s: np.ndarray

    def __len__(self) -> int:
        return int(self.sysid.shape[0])

    def rows(self) -> list[tuple[int, dict]]:
        """``(sysid, the P/telemetry/<sysid> object)`` per vehicle."""
        return [
            (
                sysid,
                {
                    "t_s": t,
                    "sysid": sysid,
                    "position_m": p,
                    "velocity_mps": vel,
                    "heading_deg": h,
                    "speed_mps": sp,
                    "link_age_s": age,
                },
            )
            for sysid, t, p, vel, h, sp, age in zip(
                self.sysid.tolist(),
                self.t_s.tolist(),
                self.position_m.tolist(),
                self.velocity_mps.tolist(),
                self.heading_deg.tolist(),
                self.speed_mps.tolist(),
                self.link_age_s.tolist(),
                strict=True,
            )
        ]

    def fleet(self) -> dict:
        """The fleet message as an object (what ``json.loads`` of :meth:`fleet_json` gives)."""
        return {
            "t_s": self.t_s.tolist(),
            "sysid": self.sysid.tolist(),
            "position_m": self.position_m.tolist(),
            "velocity_mps": self.velocity_mps.tolist(),
            "heading_deg": self.heading_deg.tolist(),
            "speed_mps": self.speed_mps.tolist(),
            "link_age_s": self.link_age_s.tolist(),
        }

    def fleet_json(self, writer: Writer | None = None) -> str:
        """The text of the fleet message ``P/telemetry``: an object of columns, row ``i``
        of every column the ``i``-th vehicle's (docs/mqtt.md). ``ValueError`` if a value
        is not finite. ``writer``: as :func:`json_lists`'s."""
        keys = ("t_s", "sysid", "position_m", "velocity_mps", "heading_deg", "speed_mps")
        texts = json_lists(
            [
                (self.t_s, T_DIGITS),
                (self.sysid, None),
                (self.position_m, POSITION_DIGITS),
                (self.velocity_mps, VELOCITY_DIGITS),
                (self.heading_deg, HEADING_DIGITS),
                (self.speed_mps, SPEED_DIGITS),
                (self.link_age_s, AGE_DIGITS),
            ],
            writer,
        )
        parts = zip((*keys, "link_age_s"), texts, strict=True)
        return "{" + ",".join(f'"{key}":{text}' for key, text in parts) + "}"


def telemetry_columns(
    sysid: np.ndarray,
    sample_time_s: np.ndarray,
    position_m: np.ndarray,
    velocity_mps: np.ndarray,
    link_age_s: np.ndarray,
) -> TelemetryColumns:
    """The telemetry of a fleet's vehicles (shapes (n,), (n,), (n, 3), (n, 3), (n,); ENU,
    metres, m/s, service seconds): the heard ones whose numbers are all finite (JSON has
    no NaN; a vehicle whose state is not known is left out, as one never heard)."""
    known = np.isfinite(sample_time_s) & np.isfinite(position_m).all(axis=1)
    known &= np.isfinite(velocity_mps).all(axis=1)
    k = np.flatnonzero(known)
    vel = np.asarray(velocity_mps, dtype=np.float64)[k]
    vx, vy = vel[:, 0], vel[:, 1]
    age = np.asarray(link_age_s, dtype=np.float64)[k]

    def heading_exact(i: np.ndarray) -> list[float]:
        return [
            math.degrees(math.atan2(y, x))
            for x, y in zip(vx[i].tolist(), vy[i].tolist(), strict=True)
        ]

    def speed_exact(i: np.ndarray) -> list[float]:
        return [math.hypot(x, y) for x, y in zip(vx[i].tolist(), vy[i].tolist(), strict=True)]

    with np.errstate(over="ignore"):  # (an infinite speed is refused by the JSON)
        heading = np.degrees(np.arctan2(vy, vx))
        speed = np.hypot(vx, vy)
    # every column rounded in one pass (numpy's cost per call is most of the cost at a
    # thousand values), the doubted few by Python with their column's digits and values
    n = k.size
    parts = (
        (np.asarray(sample_time_s, dtype=np.float64)[k], T_DIGITS, None),
        (np.asarray(position_m, dtype=np.float64)[k].ravel(), POSITION_DIGITS, None),
        (vel.ravel(), VELOCITY_DIGITS, None),
        (heading, HEADING_DIGITS, heading_exact),
        (speed, SPEED_DIGITS, speed_exact),
        # never negative (docs/service.md, "Clocks"); max(0.0, age) of Python, -0.0 and
        # NaN giving 0.0 too
        (np.where(age > 0.0, age, 0.0), AGE_DIGITS, None),
    )
    v = np.concatenate([p[0] for p in parts])
    sizes = [p[0].size for p in parts]
    scale = np.repeat([10.0 ** p[1] for p in parts], sizes)
    # the default slack for values that are Python's own, SLACK_ULPS for numpy's
    slack = np.repeat([2.0 if p[2] is None else SLACK_ULPS for p in parts], sizes)
    out, doubt = _round_flat(v, scale, slack)
    cols = []
    start = 0
    for values, nd, exact in parts:
        col = out[start : start + values.size]
        mine = doubt[(doubt >= start) & (doubt < start + values.size)] - start
        if mine.size:
            src = values[mine].tolist() if exact is None else exact(mine)
            for i, x in zip(mine.tolist(), src, strict=True):
                col[i] = round(x, nd)
        cols.append(col)
        start += values.size
    t, pos, vel_r, head, sp, age_r = cols
    return TelemetryColumns(
        sysid=np.asarray(sysid)[k],
        t_s=t,
        position_m=pos.reshape(n, 3),
        velocity_mps=vel_r.reshape(n, 3),
        heading_deg=head,
        speed_mps=sp,
        link_age_s=age_r,
    )
