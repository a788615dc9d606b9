"""The offline control step's delayed reads and consensus sums, per delay class (numba).

In the offline simulator every read row r is vehicle ``src[r]`` as of the delay of its
class ``k = delay_class[r]``, and its row value
y = k1·(ξ − r_src − F(s)) + c·ζ (:func:`gcs.core.consensus.row_values_t`) depends on r only
through (k, src[r]): the sample time s = t − τ_k, the interpolation weights and the
frame F(s) are the class's, the offset the sender's. So :func:`class_values` computes y
once per (class, vehicle), as contiguous loops over the fleet that the compiler
vectorises, from the component-major history (6, rows + 1, n), and
:func:`class_consensus` sums each receiver's rows from that table
(:func:`gcs.core.consensus.consensus_command_t`). On a random topology of 10 000
vehicles, 46 665 rows but 30 000 (class, vehicle) pairs, the scalar per-row pass
(gather 12 values, interpolate, weight, sum) was the largest part of the control step.

The same IEEE operations in the same order as the numpy references
(:meth:`gcs.core.history.History.read_classes` and :func:`gcs.core.history._hermite_apply`,
:func:`gcs.core.consensus.row_values_t`, :func:`gcs.core.consensus.consensus_command_t`):
vectorising an element-wise loop does not change any element's rounding, and numba does
not contract multiply-adds without ``fastmath``. The results are equal to the bit
(``tests/test_kernels.py``).
"""

from __future__ import annotations

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}


@numba.njit(**_JIT)
def class_values(buf, ring, wcls, used, offsets_t, frame_mode, fshift, k1, c, Y):
    """y per delay class and vehicle: Y (3, C, n); returns whether all of it is finite.

    ``buf`` (6, R, n) the history (x, y, z, v_x, v_y, v_z per ring row and vehicle);
    ``ring`` (C,) each class's grid row k0 (its samples are rows k0 and k0 + 1);
    ``wcls`` (4, C) θ, h01, h10, h11 per class (:meth:`History.class_grid`); ``used``
    (C,) the classes some row reads (the others' Y is left as it was); ``offsets_t``
    (3, n) the formation offsets r_i; ``fshift`` (C, 3) the frame F(t − τ_k) added to
    the offsets when ``frame_mode`` is 1 (0: no frame, the offsets alone).
    """
    n = buf.shape[2]
    finite = True
    for k in range(ring.shape[0]):
        if not used[k]:
            continue
        k0 = ring[k]
        th = wcls[0, k]
        h01 = wcls[1, k]
        h10 = wcls[2, k]
        h11 = wcls[3, k]
        for j in range(3):
            p0s = buf[j, k0]
            p1s = buf[j, k0 + 1]
            v0s = buf[j + 3, k0]
            v1s = buf[j + 3, k0 + 1]
            offs = offsets_t[j]
            out = Y[j, k]
            fr = fshift[k, j]
            ok = True
            if frame_mode == 0:
                for v in range(n):
                    p0 = p0s[v]
                    v0 = v0s[v]
                    v1 = v1s[v]
                    pos = (p1s[v] - p0) * h01 + p0
                    tan = h10 * v0
                    tan += h11 * v1
                    y = k1 * (pos + tan)
                    y += c * ((v1 - v0) * th + v0)
                    y -= offs[v] * k1
                    out[v] = y
                    ok &= abs(y) < np.inf
            else:
                for v in range(n):
                    p0 = p0s[v]
                    v0 = v0s[v]
                    v1 = v1s[v]
                    pos = (p1s[v] - p0) * h01 + p0
                    tan = h10 * v0
                    tan += h11 * v1
                    y = k1 * (pos + tan)
                    y += c * ((v1 - v0) * th + v0)
                    y -= (offs[v] + fr) * k1
                    out[v] = y
                    ok &= abs(y) < np.inf
            finite &= ok
    return finite


@numba.njit(**_JIT)
def class_consensus(Y, index, weights, bounds, self_index, coupling_d, vnow, k3, bias, u):
    """:func:`gcs.core.kernels.jit.consensus` with the row values looked up in the table
    ``Y`` (3, M) (:func:`class_values`'s (3, C, n), flattened): u (n, 3).

    Receiver i sums the rows p in ``bounds[i] … bounds[i + 1] − 1``: value
    ``Y[:, index[p]]`` times ``weights[p]``, in order from 0.0; ``self_index`` (n,) its
    self read's entry (the D_i term). The rows may be every row of the edge set or only
    those with a nonzero weight: from 0.0, a sum never becomes −0.0, so adding y·0 = ±0
    for a finite y leaves it unchanged, bit for bit. ``coupling_d`` (n, 3), ``vnow``
    (n, 3), ``bias`` (1 or n, 3).
    """
    n = self_index.shape[0]
    one_bias = bias.shape[0] == 1
    y0 = Y[0]
    y1 = Y[1]
    y2 = Y[2]
    for i in range(n):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for p in range(bounds[i], bounds[i + 1]):
            q = index[p]
            w = weights[p]
            a0 += y0[q] * w
            a1 += y1[q] * w
            a2 += y2[q] * w
        s = self_index[i]
        bi = 0 if one_bias else i
        val = a0 - y0[s] * coupling_d[i, 0]
        val -= k3 * vnow[i, 0]
        u[i, 0] = val + bias[bi, 0]
        val = a1 - y1[s] * coupling_d[i, 1]
        val -= k3 * vnow[i, 1]
        u[i, 1] = val + bias[bi, 1]
        val = a2 - y2[s] * coupling_d[i, 2]
        val -= k3 * vnow[i, 2]
        u[i, 2] = val + bias[bi, 2]
