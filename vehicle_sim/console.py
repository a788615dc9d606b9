"""The ``vehicle-sim`` script and ``python -m vehicle_sim``: one BLAS thread, then
:mod:`vehicle_sim.cli` (imported only inside :func:`main`, after the variable is set)."""

from __future__ import annotations

from collections.abc import Sequence

from fcbase.blas import default_one_thread


def main(argv: Sequence[str] | None = None) -> int:
    default_one_thread()
    from vehicle_sim.cli import main as cli_main

    return cli_main(argv)
