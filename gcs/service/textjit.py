"""The fleet telemetry's JSON numbers written by numba (optional).

:func:`fixed_text` is :func:`gcs.service.telemetry_json._fixed_fields` as one loop over
the values: the same integer digits of the same ``R``, so the same bytes
(``tests/test_telemetry_json.py`` compares the two, and both with ``json.dumps``). Why:
numpy's passes over a value's characters (a place per row, the field's characters laid
out and the unused ones dropped) cost ~2/3 of a 1000-vehicle round; the loop writes each
character once. :class:`gcs.service.mqtt.MqttBridge` loads it with :func:`warm` before
publishing, where numba imports.

Importing this module imports numba; ``cache=True`` keeps the compiled code next to this
file, as :mod:`gcs.service.rxjit`.
"""

from __future__ import annotations

import json

import numba
import numpy as np

from fcbase.numba_cache import lock_index_files

lock_index_files()  # before the first compile: numba's cache is unlocked (fcbase.numba_cache)
_JIT = {"cache": True, "nogil": True}


_TEN = np.uint64(10)
_ZERO = np.uint64(0)
_FIXED_MAX = 1e15
OUT_OF_RANGE = -1
NOT_FINITE = -2


@numba.njit(**_JIT)
def _put(x, integer, d, scale, low, tmp, out, pos):  # pragma: no cover - compiled
    """Write the value ``x`` at ``out[pos:]`` as :func:`_fixed` does (``scale`` = 10**d,
    ``low`` = 10**(d - 4)): the position after it, or OUT_OF_RANGE or NOT_FINITE."""
    if integer:
        f = abs(x)
        if not f < _FIXED_MAX:
            return OUT_OF_RANGE
    else:
        if not np.isfinite(x):
            return NOT_FINITE
        f = np.rint(abs(x) * scale)
        if not (f < _FIXED_MAX and (f == 0.0 or f >= low)):
            return OUT_OF_RANGE
    if np.signbit(x):
        out[pos] = 45  # -
        pos += 1
    # the digits of R, the last first, d + 1 at least (no division but by 10: a
    # multiplication, where a variable divisor is a division of ~40 cycles)
    t = np.uint64(f)
    nd = 0
    while True:
        q = t // _TEN
        tmp[nd] = t - q * _TEN
        nd += 1
        t = q
        if t == _ZERO and nd > d:
            break
    for j in range(nd - 1, d - 1, -1):
        out[pos] = 48 + tmp[j]
        pos += 1
    if d > 0:
        out[pos] = 46  # .
        pos += 1
        z = 0
        while z < d - 1 and tmp[z] == 0:  # trailing zeros: one decimal at least
            z += 1
        for j in range(d - 1, z - 1, -1):
            out[pos] = 48 + tmp[j]
            pos += 1
    return pos


@numba.njit(**_JIT)
def _powers(d):  # pragma: no cover - compiled
    scale = 1.0
    for _ in range(d):
        scale *= 10.0
    low = 1.0
    for _ in range(d - 4):
        low *= 10.0
    return scale, low


@numba.njit(**_JIT)
def _fixed(v, k, d, integer, out):  # pragma: no cover - compiled
    """Write the JSON list of ``v`` (m,) float64 into ``out`` (bytes enough: 24 a value
    and 2), as :func:`gcs.service.telemetry_json.numpy_text`: the number of bytes, or
    OUT_OF_RANGE or NOT_FINITE."""
    m = v.shape[0]
    scale, low = _powers(d)
    tmp = np.empty(24, dtype=np.uint8)
    out[0] = 91  # [
    pos = 1
    col = 0 if k else -2  # the value's place in its row (-2: not in rows)
    for i in range(m):
        x = v[i]
        if col == 0:
            out[pos] = 91  # [
            pos += 1
        pos = _put(x, integer, d, scale, low, tmp, out, pos)
        if pos < 0:
            return pos
        if col == k - 1:
            out[pos] = 93  # ]
            pos += 1
        out[pos] = 44  # ,
        pos += 1
        if k:
            col = 0 if col == k - 1 else col + 1
    out[pos - 1] = 93  # ] for the last ','
    return pos


@numba.njit(**_JIT)
def _objects(v, d, integer, as_int, keys, key_at, out):  # pragma: no cover - compiled
    """Write ``json.dumps`` of a list of objects into ``out``: object ``i`` has the keys
    ``keys[key_at[j]:key_at[j + 1]]`` (each ``"name": ``, encoded) and the values
    ``v[j, i]`` (float64 (K, m)), written as :func:`_fixed` writes them with ``d[j]``
    and ``integer[j]``, or as integers where ``as_int[j, i]``. The number of bytes, or
    OUT_OF_RANGE or NOT_FINITE."""
    kk, m = v.shape
    tmp = np.empty(24, dtype=np.uint8)
    out[0] = 91  # [
    pos = 1
    for i in range(m):
        if i:
            out[pos] = 44  # ,
            out[pos + 1] = 32
            pos += 2
        out[pos] = 123  # {
        pos += 1
        for j in range(kk):
            if j:
                out[pos] = 44  # ,
                out[pos + 1] = 32
                pos += 2
            for c in range(key_at[j], key_at[j + 1]):
                out[pos] = keys[c]
                pos += 1
            dj = d[j]
            scale, low = _powers(dj)
            if as_int[j, i]:
                pos = _put(v[j, i], True, 0, 1.0, 1.0, tmp, out, pos)
            else:
                pos = _put(v[j, i], integer[j], dj, scale, low, tmp, out, pos)
            if pos < 0:
                return pos
        out[pos] = 125  # }
        pos += 1
    out[pos] = 93  # ]
    return pos + 1


def fixed_text(v: np.ndarray, k: int, d: int, integer: bool) -> str | None:
    """:func:`gcs.service.telemetry_json.numpy_text`, compiled (the same text)."""
    out = np.empty(v.size * 24 + 2, dtype=np.uint8)
    n = _fixed(np.ascontiguousarray(v, dtype=np.float64), k, d, integer, out)
    if n == NOT_FINITE:
        raise ValueError("Out of range float values are not JSON compliant")
    if n == OUT_OF_RANGE:
        return None
    return out[:n].tobytes().decode("ascii")


def objects_text(
    keys: tuple[str, ...],
    columns: list[tuple[np.ndarray, int | None]],
    as_int: np.ndarray | None = None,
) -> str | None:
    """``json.dumps`` of a list of objects (default separators), object ``i`` of the
    ``keys`` and the ``i``-th values of ``columns`` (``(array (m,), ndigits)`` as
    :func:`gcs.service.telemetry_json.json_lists` takes them: rounded floats, or
    integers for ``ndigits`` None); ``as_int`` (K, m): values written as integers. None
    if a value is outside fixed notation; ``ValueError`` for a NaN or an infinity."""
    m = columns[0][0].shape[0] if columns else 0
    v = np.empty((len(columns), m), dtype=np.float64)
    for j, (arr, _) in enumerate(columns):
        v[j] = arr
    d = np.array([0 if nd is None else max(nd, 1) for _, nd in columns], dtype=np.int64)
    integer = np.array([nd is None for _, nd in columns], dtype=np.bool_)
    enc = [json.dumps(k).encode() + b": " for k in keys]
    at = np.cumsum([0] + [len(e) for e in enc]).astype(np.int64)
    flat = np.frombuffer(b"".join(enc), dtype=np.uint8)
    ai = np.zeros(v.shape, dtype=np.bool_) if as_int is None else as_int
    out = np.empty(m * (int(at[-1]) + 26 * len(columns) + 4) + 2, dtype=np.uint8)
    n = _objects(v, d, integer, ai, flat, at, out)
    if n == NOT_FINITE:
        raise ValueError("Out of range float values are not JSON compliant")
    if n == OUT_OF_RANGE:
        return None
    return out[:n].tobytes().decode("ascii")


def warm() -> None:
    """Compile (or load from numba's cache) the kernels for the arguments the bridge
    passes."""
    fixed_text(np.ones(3), 3, 3, False)
    objects_text(("a", "b"), [(np.ones(2), None), (np.ones(2), 4)])
