"""One BLAS thread unless the user chose otherwise, for the command-line entry points.

The matrices of this project are small and each process is one event loop; on a busy
machine OpenBLAS's threads spinning for the cores made the mission check 5-25x slower
(docs/benchmarks.md, "Mission check"). OpenBLAS reads the variable once, when numpy first
loads it, so this runs before anything imports numpy: in ``python -m gcs`` /
``python -m vehicle_sim`` and in the installed ``formation-gcs`` / ``vehicle-sim`` scripts.
"""

from __future__ import annotations

import os


def default_one_thread() -> None:
    """Set ``OPENBLAS_NUM_THREADS=1`` unless the environment already sets it."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
