"""What this machine's numpy computes differently from libm, for the tests whose
expected values depend on it.

numpy dispatches its float64 ``arctan2`` to AVX-512 code (SVML's) on CPUs with the x86-64-v4
features (AVX-512 F/CD/BW/DQ/VL; ``numpy._core._multiarray_umath.__cpu_features__
["X86_V4"]``); elsewhere (AVX2 and older x86-64, and ``NPY_DISABLE_CPU_FEATURES=X86_V4``)
it calls libm's ``atan2``. The two differ in the last bit of about 7 % of results. Code
compiled by numba calls libm's, so a compiled reproduction of numpy's arctan2 holds only
where numpy's is libm's (``gcs.core.robust._complex_ops_exact`` probes it), and a digest
of a flight whose physics takes an arctan2 (``tests/test_sitl_step_bytes.py``) has one
value per kind of machine.
"""

from __future__ import annotations

import functools
import math

import numpy as np


@functools.cache
def numpy_atan2_is_libm() -> bool:
    """Whether numpy's float64 arctan2 gives libm's bits, on 10,000 random pairs."""
    rng = np.random.default_rng(7)
    y, x = rng.normal(size=(2, 10_000))
    mine = np.arctan2(y, x)
    libm = np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist(), strict=True)])
    return bool((mine.view(np.uint64) == libm.view(np.uint64)).all())


def platform() -> str:
    """``"libm-atan2"`` or ``"avx512-atan2"``: the kind of machine, for recorded digests."""
    return "libm-atan2" if numpy_atan2_is_libm() else "avx512-atan2"
