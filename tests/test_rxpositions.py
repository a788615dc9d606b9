"""gcs.service.rxjit.positions (a batch's LOCAL_POSITION_NED samples placed, gated and
counted in one compiled loop) against the numpy lines of BatchReceiver._positions it
replaces: the same accepted samples, the same refusals and warnings, the same link table
and gate state, bit for bit, on hostile payloads (non-finite, out of range, far future
and past, too fast, teleports, vehicles not yet placeable)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from test_rxbatch import _Clock, _Fleet
from test_rxjit import _GATE_STATE as _GATE

from gcs.service import rxjit
from gcs.service.rxbatch import LPN_DTYPE

_TABLE = [
    "resync_wanted",
    "clock_run",
    "clock_last_boot",
    "clock_last_at",
    "last_position_rx",
    "last_good_t",
    "samples",
    "told",
]


def _state(f: _Fleet) -> list:
    tab, g = f.table, f.table.gate
    return [getattr(tab, k).copy() for k in _TABLE] + [getattr(g, k).copy() for k in _GATE]


def _rec(rng, rows, boot, pos) -> np.ndarray:
    """Payloads of vehicles ``rows``, one in three hostile."""
    rec = np.zeros(rows.size, dtype=LPN_DTYPE)
    for k, r in enumerate(rows.tolist()):
        boot[r] += 20
        pos[r] += rng.normal(0, 0.2, 3)
        x, y, z = pos[r]
        v = rng.normal(0, 2, 3)
        b = boot[r]
        fault = int(rng.integers(12))
        if fault == 0:
            x = rng.choice([np.nan, np.inf, -np.inf])
        elif fault == 1:
            v[int(rng.integers(3))] = np.nan
        elif fault == 2:
            y += 5000.0  # a teleport (re-anchored after a few)
        elif fault == 3:
            b += 60_000  # far future
        elif fault == 4:
            b = max(0, b - 30_000)  # far past
        elif fault == 5:
            v[0] = 900.0
        elif fault == 6:
            z = 3.0e38  # out of range
        elif fault == 7:
            b = int(rng.integers(0, 2**32))  # any time at all
        rec[k] = (b, x, y, z, v[0], v[1], v[2])
    return rec


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_compiled_positions_are_the_numpy_lines(seed):
    n = 7
    rng = np.random.default_rng(seed)
    ca, cb = _Clock(), _Clock()
    a = _Fleet(n, ca, batched=True)  # numpy
    b = _Fleet(n, cb, batched=True, jit=rxjit)  # the compiled loop
    assert b.rx.jit is rxjit and a.rx.jit is None
    for f in (a, b):  # vehicles not yet placeable: no home, no clock offset
        f.table.home_enu[1] = np.nan
        f.table.offset[4] = np.nan
    boot = np.full(n, 107_000)
    pos = rng.normal(0, 50, (n, 3))
    logging.disable(logging.WARNING)
    try:
        for step in range(40):
            now = ca.t = cb.t = 100.0 + 0.02 * step
            rows = rng.choice(n, int(rng.integers(0, n + 1)), replace=False).astype(np.int64)
            rec = _rec(rng, rows, boot, pos)
            a.rx._positions(rows, rec.copy(), now)
            b.rx._positions(rows, rec.copy(), now)
            assert a.got == b.got  # the accepted samples, in order, bit for bit
            for x, y in zip(_state(a), _state(b), strict=True):
                assert x.dtype == y.dtype
                assert np.array_equal(x, y, equal_nan=True)
            if step == 20:  # placed later on
                for f in (a, b):
                    f.table.home_enu[1] = 0.5
                    f.table.offset[4] = 7.0
    finally:
        logging.disable(logging.NOTSET)
    assert b.table.samples.sum() > 0
    assert (b.table.gate.counts[:, 1:] > 0).sum() >= 3  # several kinds refused
    assert [lk._told for lk in a.links] == [lk._told for lk in b.links]
