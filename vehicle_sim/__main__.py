"""``python -m vehicle_sim``: see :mod:`vehicle_sim.cli`."""

import os
import sys

# One BLAS thread unless the user chose otherwise, before numpy loads OpenBLAS (as in
# gcs/__main__.py: small matrices, one event loop; docs/benchmarks.md, "Mission check").
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from vehicle_sim.cli import main

sys.exit(main())
