"""Collection order of the slow tests: the longest time bound first.

pytest-xdist hands tests to its workers in collection order (``--dist loadgroup``,
pyproject.toml), so a long test collected last keeps one worker busy after the other has
run out of work: in `make test-slow` (41 tests on 2 workers) that tail was minutes. A
test's ``@pytest.mark.timeout(N)`` says how long it may take, so the tests that declare
the longest bounds (the network flights, MAVProxy, the MQTT flights) start first and the
short ones fill in at the end. The sort is stable: tests of one bound keep their file
order, so a module's tests (and its module-scoped fixtures) stay together.
"""

from __future__ import annotations

import os
import sys

import pytest

if "numpy" not in sys.modules:
    # one OpenBLAS thread per test process, as `python -m gcs` and `python -m vehicle_sim`
    # set for themselves (gcs/__main__.py): xdist runs a process per core already, and
    # OpenBLAS's spinning helper threads on a loaded 2-core machine made the in-process
    # stability analyses (eigenvalues) tens of times slower. A value the caller set wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _bound(item: pytest.Item, default: float) -> float:
    marker = item.get_closest_marker("timeout")
    if marker is None:
        return default
    value = marker.args[0] if marker.args else marker.kwargs.get("timeout", default)
    return float(value)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Only the slow tests are sorted (`make test-slow`: 41 tests of 20 s to 10 min). The
    800 short tests of `make test` balance over the workers on their own, and sorted they
    put the cross-process wall-clock flight (240 s bound) beside the heaviest CPU tests at
    the start: it failed so once at load 5-9 (exceedances), where it passes in file order."""
    default = float(config.getini("timeout") or 0)
    items.sort(key=lambda item: -_bound(item, default) if item.get_closest_marker("slow") else 0)
