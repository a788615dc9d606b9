"""``python -m protocol.linkemu``: see :mod:`protocol.linkemu.cli`."""

import sys

from protocol.linkemu.cli import main

sys.exit(main())
