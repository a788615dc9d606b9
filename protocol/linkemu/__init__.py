"""Link emulator: a UDP proxy per vehicle link with per-direction faults, in sim time.

In-process::

    async with LinkEmulator(config, clock=clock) as emu:
        ...                      # vehicles send to emu.vehicle_address(k)
        emu.stats()

As a daemon: ``python -m protocol.linkemu --config FILE`` (or :func:`run`). The faults
themselves are pure models in :mod:`protocol.faults`; the format is in ``docs/linkemu.md``.
"""

from protocol.linkemu.config import (
    DirectionSpec,
    EmulatorConfig,
    LinkFaults,
    LinkSpec,
    config_from_mapping,
    load_config,
    parse_config,
    read_trace_csv,
)
from protocol.linkemu.emulator import LinkEmulator, run
from protocol.linkemu.stats import DirectionStats, EmulatorStats, format_stats

__all__ = [
    "DirectionSpec",
    "DirectionStats",
    "EmulatorConfig",
    "EmulatorStats",
    "LinkEmulator",
    "LinkFaults",
    "LinkSpec",
    "config_from_mapping",
    "format_stats",
    "load_config",
    "parse_config",
    "read_trace_csv",
    "run",
]
