"""The ``formation-gcs`` script and ``python -m gcs``: one BLAS thread, then :mod:`gcs.cli`.

:func:`fcbase.blas.default_one_thread` must run before numpy loads, so :mod:`gcs.cli` (which
imports numpy) is imported only inside :func:`main`.
"""

from __future__ import annotations

from collections.abc import Sequence

from fcbase.blas import default_one_thread


def main(argv: Sequence[str] | None = None) -> int:
    default_one_thread()
    from gcs.cli import main as cli_main

    return cli_main(argv)
