"""Collection order of the slow tests: the longest time bound first.

pytest-xdist hands tests to its workers in collection order (``--dist loadgroup``,
pyproject.toml), so a long test collected last keeps one worker busy after the other has
run out of work: in `make test-slow` (41 tests on 2 workers) that tail was minutes. A
test's ``@pytest.mark.timeout(N)`` says how long it may take, so the tests that declare
the longest bounds (the network flights, MAVProxy, the MQTT flights) start first and the
short ones fill in at the end. The sort is stable: tests of one bound keep their file
order, so a module's tests (and its module-scoped fixtures) stay together.

A test that runs into its bound is ended by pytest-timeout's ``thread`` method with
``os._exit``; in a pytest-xdist worker the stacks it prints go nowhere (the worker's
terminal is not the run's), so all CI said was "worker crashed". Each test therefore also
arms :func:`faulthandler.dump_traceback_later` a few seconds before its bound, on a copy of
the run's real stderr: the stacks of every thread of a hung test reach the log.
"""

from __future__ import annotations

import faulthandler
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


_DUMP_BEFORE_BOUND_S = 3.0
_STDERR = pytest.StashKey[int]()
"""A copy of the process's stderr taken before any test's capture (pytest's own
faulthandler plugin writes there too)."""


def pytest_configure(config: pytest.Config) -> None:
    try:
        fd = sys.__stderr__.fileno() if sys.__stderr__ is not None else 2
        config.stash[_STDERR] = os.dup(fd)
    except (OSError, ValueError):
        pass  # no dumps before the bound; pytest-timeout still ends the test


def _dump_tasks(nodeid: str, fd: int) -> None:
    """Best effort, from a timer thread: the stack of every task of every running event
    loop (a hung asyncio test's threads show only the loop's ``select``)."""
    import asyncio
    import gc
    import io

    out = io.StringIO()
    out.write(f"\n{nodeid}: near its time bound; its asyncio tasks:\n")
    loops = [o for o in gc.get_objects() if isinstance(o, asyncio.AbstractEventLoop)]
    for loop in loops:
        if not loop.is_running():
            continue
        try:
            tasks = list(asyncio.all_tasks(loop))
        except RuntimeError:  # the set changed under us: another try
            tasks = list(asyncio.all_tasks(loop))
        for task in tasks:
            out.write(f"-- {task!r}\n")
            task.print_stack(limit=12, file=out)
    os.write(fd, out.getvalue().encode(errors="replace"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    bound = _bound(item, float(item.config.getini("timeout") or 0))
    timer = None
    fd = item.config.stash.get(_STDERR, None)
    if fd is not None and bound > 2 * _DUMP_BEFORE_BOUND_S:
        at = bound - _DUMP_BEFORE_BOUND_S
        faulthandler.dump_traceback_later(at, file=fd)
        import threading

        timer = threading.Timer(at, _dump_tasks, (item.nodeid, fd))
        timer.daemon = True
        timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()
            faulthandler.cancel_dump_traceback_later()
