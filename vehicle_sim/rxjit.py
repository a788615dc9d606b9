"""The work budget's batched charge compiled with numba (optional).

:func:`admit_frames` is :meth:`vehicle_sim.budget.WorkBudget.admit_frames`'s arithmetic
in one loop over the frames instead of ~40 numpy passes: the same operations on each
frame's buckets in the same order (additions, multiplications and comparisons of
float64, which numba compiles without fast-math or fused multiply-adds, so the same
bits; ``tests/test_encodejit.py`` compares the two on random buckets and
``tests/test_sitl_step_bytes.py`` pins a budget-limited fleet's refusals). The engine
hands it to its :class:`~vehicle_sim.budget.WorkBudget` when its kernels are numba
(:class:`vehicle_sim.engine.SitlEngine` ``kernels``).

Importing this module imports numba; ``cache=True`` keeps the compiled code next to this
file, as :mod:`protocol.encodejit`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

__all__ = ["admit_frames", "warm"]

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}


@numba.njit(**_JIT)
def _min(a, b):  # pragma: no cover - compiled
    """``np.minimum`` of two floats (NaN if either is)."""
    return a if (a < b or math.isnan(a)) else b


@numba.njit(**_JIT)
def _admit(  # pragma: no cover - compiled
    ks, slot, nbytes, now, p_msgs, p_bytes, p_t, started, v_msgs, v_bytes, v_t, rates
):
    mr, mbur, br, bbur, f = rates[0], rates[1], rates[2], rates[3], rates[4]
    m = ks.shape[0]
    ok_b = np.empty(m, dtype=np.bool_)
    ok_m = np.empty(m, dtype=np.bool_)
    for i in range(m):
        k, j = ks[i], slot[i]
        pm, pb, pt = p_msgs[k, j], p_bytes[k, j], p_t[k, j]
        dt = now - pt
        if dt > 0:
            pm = _min(mbur, pm + dt * mr)
            pb = _min(bbur, pb + dt * br)
        vt = now if started[k] == 0 else v_t[k]
        started[k] = 1
        vm, vb = v_msgs[k], v_bytes[k]
        dt = now - vt
        if dt > 0:
            vm = _min(mbur * f, vm + dt * mr * f)
            vb = _min(bbur * f, vb + dt * br * f)
        nb = np.float64(nbytes[i])
        b = not ((pb < nb) or (vb < nb))
        if b:
            pb = pb - nb
            vb = vb - nb
        g = b and not ((pm < 1.0) or (vm < 1.0) or (pb <= 0) or (vb <= 0))
        if g:
            pm = pm - 1.0
            vm = vm - 1.0
        ok_b[i], ok_m[i] = b, g
        p_msgs[k, j], p_bytes[k, j], p_t[k, j] = pm, pb, now
        v_msgs[k], v_bytes[k], v_t[k] = vm, vb, now
    return ok_b, ok_m


def admit_frames(
    budget, ks: np.ndarray, slot: np.ndarray, nbytes: np.ndarray, now: float
) -> tuple[np.ndarray, np.ndarray]:
    """The bucket arithmetic of :meth:`WorkBudget.admit_frames` (after it has marked the
    slots used) for the distinct vehicles ``ks``: (bytes admitted, message admitted)."""
    cfg = budget.config
    rates = np.array(
        [
            cfg.messages_per_s,
            cfg.messages_burst,
            cfg.bytes_per_s,
            cfg.bytes_burst,
            cfg.vehicle_factor,
        ]
    )
    return _admit(
        np.asarray(ks, dtype=np.int64),
        np.asarray(slot, dtype=np.int64),
        np.asarray(nbytes, dtype=np.int64),
        float(now),
        *budget.bucket_arrays(),
        rates,
    )


def warm() -> None:
    """Compile (or load from numba's cache) the kernel for the arrays the budget holds."""
    from vehicle_sim.budget import WorkBudget

    b = WorkBudget(1)
    k = np.zeros(1, dtype=np.int64)
    admit_frames(b, k, k, np.ones(1, dtype=np.int64), 0.0)
