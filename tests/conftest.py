"""Suite-wide collection order: the tests with the longest time bound first.

pytest-xdist hands tests to its workers in collection order (``--dist loadgroup``,
pyproject.toml), so a long test collected last keeps one worker busy after the other has
run out of work: in `make test-slow` (41 tests on 2 workers) that tail was minutes. A
test's ``@pytest.mark.timeout(N)`` says how long it may take, so the tests that declare
the longest bounds (the network flights, MAVProxy, the MQTT flights) start first and the
short ones fill in at the end. The sort is stable: tests of one bound keep their file
order, so a module's tests (and its module-scoped fixtures) stay together.
"""

from __future__ import annotations

import pytest


def _bound(item: pytest.Item, default: float) -> float:
    marker = item.get_closest_marker("timeout")
    if marker is None:
        return default
    value = marker.args[0] if marker.args else marker.kwargs.get("timeout", default)
    return float(value)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    default = float(config.getini("timeout") or 0)
    items.sort(key=lambda item: -_bound(item, default))
