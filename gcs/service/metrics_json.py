"""The metrics message ``P/metrics`` from columns, its JSON text built in numpy (issue 12).

No I/O. :func:`metrics_message` takes the service's link and edge columns and rounds them
as the per-object path did (:func:`gcs.service.telemetry_json.round_like_python`, bit
for bit Python's ``round``); :meth:`MetricsMessage.json` writes the text that
``json.dumps(metrics.as_dict(), allow_nan=False)`` would: the same schema and the same
bytes (default separators ``", "`` and ``": "``, an object per link and per edge), without
a Python object per link: in one compiled pass where numba is loaded
(:func:`gcs.service.textjit.objects_text`), else the numbers of each column written once
by the fleet telemetry's writer (:func:`gcs.service.telemetry_json.json_lists`), split
into their texts and laid into the objects' fixed text by list slices.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.service.telemetry_json import AGE_DIGITS, Writer, json_lists, round_like_python

LINK_KEYS = ("sysid", "age_s", "loss_fraction", "rejected", "reboots")
EDGE_KEYS = ("from", "to", "delay_s")
ObjectsWriter = Callable[
    [tuple[str, ...], list[tuple[np.ndarray, "int | None"]], "np.ndarray | None"], "str | None"
]
"""What writes a list of objects in one pass (:func:`gcs.service.textjit.objects_text`)."""
LOSS_DIGITS = 4
DELAY_DIGITS = 4


def _tokens(texts: list[str]) -> list[list[str]]:
    """The value texts of JSON lists of numbers (a number's text has no ``,``)."""
    return [t[1:-1].split(",") if len(t) > 2 else [] for t in texts]


def objects_json(keys: tuple[str, ...], values: list[list[str]]) -> str:
    """``json.dumps`` of a list of objects with ``keys`` in that order, ``values[j][i]``
    the text of object ``i``'s value of ``keys[j]``."""
    n = len(values[0])
    if n == 0:
        return "[]"
    k = len(keys)
    parts: list[str | None] = [None] * (2 * k * n)
    for j, (key, vals) in enumerate(zip(keys, values, strict=True)):
        # (the first key's text opens an object and closes the one before)
        parts[2 * j :: 2 * k] = [("}, {" if j == 0 else ", ") + json.dumps(key) + ": "] * n
        parts[2 * j + 1 :: 2 * k] = vals
    parts[0] = "{" + parts[0][4:]
    return "[" + "".join(parts) + "}]"  # type: ignore[arg-type]


@dataclass(frozen=True)
class MetricsMessage:
    """``P/metrics`` (docs/mqtt.md): ``head`` the scalars before ``links`` (``t_s``, the
    errors, ``topology``), ``tail`` those after ``edges``; the links of the vehicles with
    a finite link age (fleet order) and the live edges as (L,) and (E,) columns, rounded
    as the message carries them. ``delay_int`` marks the edges whose ``delay_s`` is the
    integer 0 (``max(delay, 0)`` of a source with no link age and a negative delay)."""

    head: dict
    sysid: np.ndarray
    age_s: np.ndarray
    loss_fraction: np.ndarray
    rejected: np.ndarray
    reboots: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    delay_s: np.ndarray
    delay_int: np.ndarray
    tail: dict

    def as_dict(self) -> dict:
        """The message as an object (what ``json.loads`` of :meth:`json` gives)."""
        links = [
            dict(zip(LINK_KEYS, row, strict=True))
            for row in zip(
                self.sysid.tolist(),
                self.age_s.tolist(),
                self.loss_fraction.tolist(),
                self.rejected.tolist(),
                self.reboots.tolist(),
                strict=True,
            )
        ]
        delay: list = self.delay_s.tolist()
        for i in np.flatnonzero(self.delay_int).tolist():
            delay[i] = 0
        edges = [
            dict(zip(EDGE_KEYS, row, strict=True))
            for row in zip(self.src.tolist(), self.dst.tolist(), delay, strict=True)
        ]
        return {**self.head, "links": links, "edges": edges, **self.tail}

    def json(self, writer: Writer | None = None, objects: ObjectsWriter | None = None) -> str:
        """``json.dumps(self.as_dict(), allow_nan=False)``, the same bytes; ``ValueError``
        if a value is not finite. ``writer``: as :func:`json_lists`'s; ``objects``:
        :func:`gcs.service.textjit.objects_text` where numba is loaded (the lists of
        objects in one compiled pass; the same text), else the numbers of each column are
        written by ``writer`` and laid into the objects' text (:func:`objects_json`)."""
        head = json.dumps(self.head, allow_nan=False)
        tail = json.dumps(self.tail, allow_nan=False)
        link_cols = [
            (self.sysid, None),
            (self.age_s, AGE_DIGITS),
            (self.loss_fraction, LOSS_DIGITS),
            (self.rejected, None),
            (self.reboots, None),
        ]
        # the integer 0's places written as 0.0, then as an integer
        delay = np.where(self.delay_int, 0.0, self.delay_s)
        edge_cols = [(self.src, None), (self.dst, None), (delay, DELAY_DIGITS)]
        links = edges = None
        if objects is not None:
            links = objects(LINK_KEYS, link_cols, None)
            as_int = np.zeros((3, delay.size), dtype=bool)
            as_int[2] = self.delay_int
            edges = objects(EDGE_KEYS, edge_cols, as_int)
        if links is None:
            links = objects_json(LINK_KEYS, _tokens(json_lists(link_cols, writer)))
        if edges is None:
            values = _tokens(json_lists(edge_cols, writer))
            for i in np.flatnonzero(self.delay_int).tolist():
                values[2][i] = "0"
            edges = objects_json(EDGE_KEYS, values)
        return head[:-1] + ', "links": ' + links + ', "edges": ' + edges + ", " + tail[1:]


def metrics_message(
    head: dict,
    sysid: np.ndarray,
    link_age_s: np.ndarray,
    loss_fraction: np.ndarray,
    rejected: np.ndarray,
    reboots: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    delay_s: np.ndarray,
    tail: dict,
) -> MetricsMessage:
    """The message of the fleet's link columns (n,) (``sysid``, ``link_age_s`` s,
    ``loss_fraction``, ``rejected`` and ``reboots`` counts) and the live edges' (E,)
    (``src``, ``dst`` sysids, ``delay_s`` s), as the per-object path built it: a link per
    vehicle with a finite age, ``age_s`` = ``round(max(0.0, age), 4)``; ``delay_s`` =
    ``round(max(delay, age of src's link or 0), 4)`` (what the receiver's law sees: the
    emulated τ_ij, or older telemetry), the last link of a sysid heard twice."""
    age = np.asarray(link_age_s, dtype=np.float64)
    k = np.flatnonzero(np.isfinite(age))
    sy = np.asarray(sysid, dtype=np.int64)[k]
    a = age[k]
    age_r = round_like_python(np.where(a > 0.0, a, 0.0), AGE_DIGITS)
    loss_r = round_like_python(np.asarray(loss_fraction, dtype=np.float64)[k], LOSS_DIGITS)
    src = np.asarray(src, dtype=np.int64).reshape(-1)
    delay = np.asarray(delay_s, dtype=np.float64).reshape(-1)
    # src's link age: the last of its sysid among the links (a dict of them keeps the last)
    order = np.argsort(sy, kind="stable")
    s_sorted = sy[order]
    pos = np.searchsorted(s_sorted, src, side="right") - 1
    found = pos >= 0
    found[found] = s_sorted[pos[found]] == src[found]
    src_age = np.zeros(src.size)
    src_age[found] = age_r[order[pos[found]]]
    # Python's max(delay, x): delay unless x > delay (so a NaN delay stays NaN)
    with np.errstate(invalid="ignore"):
        bigger = src_age > delay
    v = np.where(bigger, src_age, delay)
    return MetricsMessage(
        head=head,
        sysid=sy,
        age_s=age_r,
        loss_fraction=loss_r,
        rejected=np.asarray(rejected, dtype=np.int64)[k],
        reboots=np.asarray(reboots, dtype=np.int64)[k],
        src=src,
        dst=np.asarray(dst, dtype=np.int64).reshape(-1),
        delay_s=round_like_python(v, DELAY_DIGITS),
        delay_int=bigger & ~found,
        tail=tail,
    )
