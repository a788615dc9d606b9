"""The top-down search's probe starts (session 18): ``held_search_top`` given a hint
array of 3n (``group_discs``' ends of each vehicle's spread of starts after the hints)
tries them alone after the hint's start. Which starts are tried first must not change
what it decides: on every held_search_top call captured from ``robust_horizontal_held``
on topology-switch-like ticks, the same stops and statuses as without probes (an n
hint), also with the margins raised so that many points are undecided; with the probes
the per-start passes run for fewer points; and the service's search makes them."""

from __future__ import annotations

import numpy as np
import pytest
from test_held_prune import _switch_tick
from test_hold_safe_equivalence import DT

from gcs.core import robust
from gcs.core.kernels import select

pytest.importorskip("numba")
from gcs.core.kernels import held, jit


def _top_calls(seed, monkeypatch):
    """Every held_search_top call of one robust_horizontal_held: its arguments before
    the call (a 3n hint with the probes)."""
    starts, w_des, lim, disc = _switch_tick(seed)
    calls = []
    real = jit.held_search_top

    def spy(*a):
        calls.append([x.copy() if isinstance(x, np.ndarray) else x for x in a])
        real(*a)

    monkeypatch.setattr(jit, "held_search_top", spy)
    robust.robust_horizontal_held(starts, w_des, lim, disc, DT, select("numba"))
    monkeypatch.undo()
    return calls


def _run(a, hint):
    b = [x.copy() if isinstance(x, np.ndarray) else x for x in a]
    b[20] = hint.copy()
    n = b[0].shape[0]
    stats = np.zeros(2, dtype=np.int64)
    held.held_search_top(*b[:23], np.full(n, -1, np.int64), np.empty(n), stats)
    return b[21], b[22], b[20], stats


@pytest.mark.parametrize("seed", range(8))
def test_the_probes_change_no_answer_and_save_passes(seed, monkeypatch):
    calls = _top_calls(seed, monkeypatch)
    assert calls
    n = calls[0][0].shape[0]
    assert all(a[20].shape == (3 * n,) for a in calls)  # the service's search gives them
    fewer = 0
    for tol in (None, 1e-3):  # 1e-3: many points undecided (status 2, resolved by numpy)
        for call in calls:
            a = call if tol is None else [*call[:15], tol, *call[16:]]
            rows = a[18]
            stop, status, hint, stats = _run(a, a[20])
            stop0, status0, _, stats0 = _run(a, a[20][:n])
            assert np.array_equal(stop[rows], stop0[rows])
            assert np.array_equal(status[rows], status0[rows])
            assert np.array_equal(hint[n:], a[20][n:])  # the probes stay as given
            fewer += int(stats[1] < stats0[1])
            assert stats[1] <= stats0[1] + 26 * rows.size
    assert fewer > 0


def test_the_probes_are_the_ends_of_each_vehicles_spread(monkeypatch):
    """The probes the search gives: for each vehicle two of its starts, at the largest
    distance from its disc's centre and from each other than any other start is from
    the first."""
    calls = _top_calls(1, monkeypatch)
    a = calls[0]
    q_re, q_im = a[0], a[1]
    n = q_re.shape[0]
    e1, e2 = a[20][n : 2 * n], a[20][2 * n :]
    cols = np.arange(n)
    d = (q_re - q_re[cols, e1][:, None]) ** 2 + (q_im - q_im[cols, e1][:, None]) ** 2
    assert np.array_equal(d.max(axis=1), d[cols, e2])
    assert (e1 != e2).all()
