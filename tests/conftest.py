"""Collection order of the slow tests: the longest first.

pytest-xdist hands tests to its workers in collection order (``--dist loadgroup``,
pyproject.toml), so a long test collected last keeps one worker busy after the others have
run out of work: in `make test-slow` (41 tests on 2 workers) that tail was minutes. The
slow tests are therefore sorted by how long they take, longest first, and the short ones
fill in at the end. How long a test takes is its wall time measured quiet on this
project's 2-core machine (``slow_durations.json``, next to this file: test id -> seconds;
re-measure with ``--durations=0``); a test not listed there sorts by its
``@pytest.mark.timeout(N)`` bound, as all did before. The bound alone was a poor guess: the
network-lockstep tests of ``test_service_network.py`` declare 600 s and take 4-34 s, so
they started first and the agents' 92 s flight over the broker started a third of the way
in, where on 4 workers it set the run's end. The sort is stable: tests of one duration keep
their file order, so a module's tests (and its module-scoped fixtures) stay together.

A test that runs into its bound is ended by pytest-timeout's ``thread`` method with
``os._exit``; in a pytest-xdist worker the stacks it prints go nowhere (the worker's
terminal is not the run's), so all CI said was "worker crashed". Each test therefore also
arms :func:`faulthandler.dump_traceback_later` a few seconds before its bound, on a copy of
the run's real stderr: the stacks of every thread of a hung test reach the log.
"""

from __future__ import annotations

import faulthandler
import json
import os
import sys
from pathlib import Path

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


SLOW_DURATIONS = Path(__file__).with_name("slow_durations.json")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Only the slow tests are sorted (`make test-slow`: 45 tests of 1 s to 1.5 min). The
    2,000 short tests of `make test` balance over the workers on their own, and sorted they
    put the cross-process wall-clock flight (240 s bound) beside the heaviest CPU tests at
    the start: it failed so once at load 5-9 (exceedances), where it passes in file order."""
    default = float(config.getini("timeout") or 0)
    measured = json.loads(SLOW_DURATIONS.read_text()) if SLOW_DURATIONS.exists() else {}

    def key(item: pytest.Item) -> float:
        if not item.get_closest_marker("slow"):
            return 0.0
        return -float(measured.get(item.nodeid, _bound(item, default)))

    items.sort(key=key)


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
