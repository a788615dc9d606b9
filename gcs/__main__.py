"""``python -m gcs``: see :mod:`gcs.cli` (one BLAS thread by default: :mod:`gcs.console`)."""

import sys

from gcs.console import main

sys.exit(main())
