"""``python -m vehicle_sim``: see :mod:`vehicle_sim.cli` (one BLAS thread by default:
:mod:`vehicle_sim.console`)."""

import sys

from vehicle_sim.console import main

sys.exit(main())
