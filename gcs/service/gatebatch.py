"""The telemetry gate of every link of a fleet as arrays (pure: no I/O).

:class:`GateArray` applies :class:`gcs.service.plausibility.TelemetryGate`'s rules (finite,
in range, not far future or past, velocity within limits, reachable from the last
accepted sample, re-anchoring after ``reanchor_after`` consistent teleports) to many
links' samples at once, with the same verdicts and the same counters (a property test
runs both on random and hostile sample streams). Its state is one row per link; a
:class:`GateRow` is one link's view with the interface of a ``TelemetryGate`` (the
per-frame path of :class:`gcs.service.link.VehicleLink` uses it), so both paths share
one state.

One difference in principle: horizontal norms are ``numpy.hypot`` in :meth:`GateArray.check`
and ``math.hypot`` in ``TelemetryGate`` and :meth:`GateArray.check_one`; the two may differ
in the last bit, which decides a verdict only for a sample exactly on a bound (to 1e-16
relative).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from gcs.service.plausibility import REJECT_KINDS, GateBounds

KIND_INDEX = {k: i + 1 for i, k in enumerate(REJECT_KINDS)}
"""Verdict code of each refusal kind (0: accepted)."""
_NON_FINITE = KIND_INDEX["non_finite"]
_RANGE = KIND_INDEX["range"]
_FUTURE = KIND_INDEX["future"]
_PAST = KIND_INDEX["past"]
_VELOCITY = KIND_INDEX["velocity"]
_TELEPORT = KIND_INDEX["teleport"]


class GateArray:
    """Gate state of ``len(bounds)`` links (one :class:`GateBounds` per row)."""

    def __init__(self, bounds: list[GateBounds]) -> None:
        n = len(bounds)
        self.n = n
        self.bounds = list(bounds)
        f = np.array
        self.v_max = f([b.v_max for b in bounds], dtype=float)
        self.vz_max = f([b.vz_max for b in bounds], dtype=float)
        self.speed_margin = f([b.speed_margin for b in bounds], dtype=float)
        self.position_margin = f([b.position_margin for b in bounds], dtype=float)
        self.future_s = f([b.future_s for b in bounds], dtype=float)
        self.past_s = f([b.past_s for b in bounds], dtype=float)
        self.max_range = f([b.max_range_m for b in bounds], dtype=float)
        self.reanchor_after = f([b.reanchor_after for b in bounds], dtype=np.int64)
        self.counts = np.zeros((n, len(REJECT_KINDS) + 1), dtype=np.int64)
        """Refusals per row and verdict code (column 0 unused)."""
        self.accepted = np.zeros(n, dtype=np.int64)
        self.reanchored = np.zeros(n, dtype=np.int64)
        self.has_last = np.zeros(n, dtype=bool)
        self.last_t = np.full(n, -np.inf)
        self.last_s = np.zeros((n, 6))
        self.has_cand = np.zeros(n, dtype=bool)
        self.cand_t = np.zeros(n)
        self.cand_s = np.zeros((n, 6))
        self.chain = np.zeros(n, dtype=np.int64)

    def reset(self, row: int) -> None:
        """Forget row's last accepted sample (after a reboot)."""
        self.has_last[row] = False
        self.has_cand[row] = False
        self.chain[row] = 0

    def _reachable(self, rows, t0, s0, t, s) -> np.ndarray:
        dt = np.abs(t - t0)
        d = s[:, :3] - s0[:, :3]
        pm = self.position_margin[rows]
        return (np.hypot(d[:, 0], d[:, 1]) <= self.v_max[rows] * dt + pm) & (
            np.abs(d[:, 2]) <= self.vz_max[rows] * dt + pm
        )

    def check(self, rows: np.ndarray, t: np.ndarray, s: np.ndarray, now: float) -> np.ndarray:
        """Samples (k, 6) ENU states ``s`` at service times ``t`` (k,) of the distinct
        links ``rows`` (k,), arrived at ``now``. Returns (k,) verdict codes (0: accepted
        and remembered; else :data:`KIND_INDEX` of the refusal, counted)."""
        rows = np.asarray(rows, dtype=np.int64)
        k = rows.size
        code = np.zeros(k, dtype=np.int64)
        with np.errstate(over="ignore", invalid="ignore"):
            x, y, z, vx, vy, vz = (s[:, j] for j in range(6))
            finite = np.isfinite(t) & np.isfinite(s).all(axis=1)
            age = now - t
            m = self.speed_margin[rows]
            rules = (
                (~finite, _NON_FINITE),
                (np.sqrt(x * x + y * y + z * z) > self.max_range[rows], _RANGE),
                (age < -self.future_s[rows], _FUTURE),
                (age > self.past_s[rows], _PAST),
                (
                    (np.hypot(vx, vy) > self.v_max[rows] + m)
                    | (np.abs(vz) > self.vz_max[rows] + m),
                    _VELOCITY,
                ),
            )
            for hit, c in rules:
                code[(code == 0) & hit] = c
            alone = code == 0
            far = np.zeros(k, dtype=bool)
            last = alone & self.has_last[rows]
            if last.any():
                r = rows[last]
                far[last] = ~self._reachable(r, self.last_t[r], self.last_s[r], t[last], s[last])
            if far.any():
                r = rows[far]
                cand = self.has_cand[r].copy()
                near = np.zeros(r.size, dtype=bool)
                if cand.any():
                    rc = r[cand]
                    near[cand] = self._reachable(
                        rc, self.cand_t[rc], self.cand_s[rc], t[far][cand], s[far][cand]
                    )
                self.chain[r] = np.where(near, self.chain[r] + 1, 1)
                self.has_cand[r] = True
                self.cand_t[r] = t[far]
                self.cand_s[r] = s[far]
                refuse = self.chain[r] < self.reanchor_after[r]
                code[np.flatnonzero(far)[refuse]] = _TELEPORT
                self.reanchored[r[~refuse]] += 1
        ok = code == 0
        r = rows[ok]
        self.chain[r] = 0
        self.has_cand[r] = False
        newer = ~self.has_last[r] | (t[ok] > self.last_t[r])
        rn = r[newer]
        self.has_last[rn] = True
        self.last_t[rn] = t[ok][newer]
        self.last_s[rn] = s[ok][newer]
        self.accepted[r] += 1
        bad = ~ok
        np.add.at(self.counts, (rows[bad], code[bad]), 1)
        return code

    def check_one(self, row: int, t: float, state, now: float) -> int:
        """:meth:`check` for one sample, in Python floats (the per-frame path: no numpy
        call per sample; ``math.hypot`` as :class:`TelemetryGate`)."""
        b = self.bounds[row]
        x, y, z, vx, vy, vz = (float(v) for v in state)
        code = 0
        if not all(math.isfinite(v) for v in (t, x, y, z, vx, vy, vz)):
            code = _NON_FINITE
        elif math.sqrt(x * x + y * y + z * z) > b.max_range_m:
            code = _RANGE
        elif now - t < -b.future_s:
            code = _FUTURE
        elif now - t > b.past_s:
            code = _PAST
        elif math.hypot(vx, vy) > b.v_max + b.speed_margin or abs(vz) > b.vz_max + b.speed_margin:
            code = _VELOCITY
        if code:
            self.counts[row, code] += 1
            return code
        s = np.array((x, y, z, vx, vy, vz))

        def reach(t0: float, s0: np.ndarray) -> bool:
            dt = abs(t - t0)
            return (
                math.hypot(x - s0[0], y - s0[1]) <= b.v_max * dt + b.position_margin
                and abs(z - s0[2]) <= b.vz_max * dt + b.position_margin
            )

        last_t = float(self.last_t[row])
        if self.has_last[row] and not reach(last_t, self.last_s[row]):
            if self.has_cand[row] and reach(float(self.cand_t[row]), self.cand_s[row]):
                self.chain[row] += 1
            else:
                self.chain[row] = 1
            self.has_cand[row] = True
            self.cand_t[row] = t
            self.cand_s[row] = s
            if self.chain[row] < b.reanchor_after:
                self.counts[row, _TELEPORT] += 1
                return _TELEPORT
            self.reanchored[row] += 1
        self.chain[row] = 0
        self.has_cand[row] = False
        if not self.has_last[row] or t > last_t:
            self.has_last[row] = True
            self.last_t[row] = t
            self.last_s[row] = s
        self.accepted[row] += 1
        return 0


class GateRow:
    """Row ``row`` of a :class:`GateArray` with :class:`TelemetryGate`'s interface."""

    def __init__(self, gates: GateArray, row: int) -> None:
        self.gates = gates
        self.row = row
        self.bounds: GateBounds = gates.bounds[row]

    @property
    def counts(self) -> Counter[str]:
        c = self.gates.counts[self.row]
        return Counter({k: int(c[i]) for k, i in KIND_INDEX.items() if c[i]})

    @property
    def accepted(self) -> int:
        return int(self.gates.accepted[self.row])

    @property
    def reanchored(self) -> int:
        return int(self.gates.reanchored[self.row])

    def refuse(self, kind: str) -> str:
        self.gates.counts[self.row, KIND_INDEX[kind]] += 1
        return kind

    def reset(self) -> None:
        self.gates.reset(self.row)

    def check(self, t: float, state: np.ndarray, now: float) -> str | None:
        c = self.gates.check_one(self.row, float(t), state, now)
        return None if c == 0 else REJECT_KINDS[c - 1]
