"""``python -m gcs``: see :mod:`gcs.cli`."""

import os
import sys

# One BLAS thread unless the user chose otherwise, set before numpy loads OpenBLAS: the
# matrices here are small and the process is one event loop, and on a busy machine
# OpenBLAS's threads spinning for the cores made the mission check 5-25x slower
# (docs/benchmarks.md, "Mission check").
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from gcs.cli import main

sys.exit(main())
