"""A task group whose tasks end for sure once it cancels them.

:class:`asyncio.TaskGroup` cancels its tasks once, when its body leaves by an exception
(a failed task cancels the body too), and then waits for every task to end, as long as
that takes. On Python 3.11 a task can swallow that one cancellation: ``asyncio.wait_for``
returns its inner result, cancellation lost, when the inner future completes at the same
moment (CPython gh-86296), and aiomqtt's publish and subscribe wait for the broker's
acknowledgement inside one. A task that loops (publish, wait, publish) then runs on, and
the group's exit, the broker session around it and whoever stops the daemon wait forever
with the event loop idle: the supervisor's session was caught so in a test, its
announcing task still publishing every 2 s after the cancellation
(tests/test_agents_auth_broker.py).

:class:`EndingTaskGroup` is that task group, and once its body has left by an exception
it cancels again, every ``every`` seconds, each of its tasks that has not ended, as
:func:`end_tasks` does for a daemon's top-level tasks (the service's, the agents', the
supervisor's) (``tests/test_taskgroup.py``). A publishing loop outside a group calls
:func:`raise_lost_cancellation` at its top instead.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine, Iterable
from typing import Any

__all__ = ["EndingTaskGroup", "end_tasks", "raise_lost_cancellation"]

log = logging.getLogger("gcs.service")


async def end_tasks(tasks: Iterable[asyncio.Task], grace: float | None = None) -> None:
    """Cancel ``tasks`` and wait until every one has ended.

    A task that swallowed one cancellation (above) is cancelled again every 0.1 s, so a
    shutdown never waits on a single lost cancellation: an agent stopped by SIGTERM was
    seen hanging in its task group's exit forever, its event loop idle. With ``grace``,
    the tasks still running after that many seconds are named in the log (once).
    """
    loop = asyncio.get_running_loop()
    pending = {t for t in tasks if not t.done()}
    deadline = None if grace is None else loop.time() + grace
    while pending:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
        if pending and deadline is not None and loop.time() > deadline:
            deadline = None
            names = ", ".join(sorted(t.get_name() for t in pending))
            log.warning("still waiting for task(s) %s to end", names)


def raise_lost_cancellation() -> None:
    """Raise :class:`asyncio.CancelledError` if the current task was asked to cancel and
    still runs: an await swallowed the cancellation (gh-86296). For the top of a loop that
    publishes and is not in a task group (nowhere inside an ``asyncio.timeout`` block or a
    cleanup, where a pending cancellation is expected)."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


class EndingTaskGroup:
    """``async with EndingTaskGroup() as tg: tg.create_task(...)``, as a TaskGroup.

    :attr:`recancels` counts the cancellations it repeated (a task that swallowed one)."""

    def __init__(self, every: float = 0.1) -> None:
        self.every = every
        self.recancels = 0
        self._group = asyncio.TaskGroup()
        self._tasks: list[asyncio.Task] = []

    async def __aenter__(self) -> EndingTaskGroup:
        await self._group.__aenter__()
        return self

    def create_task(self, coro: Coroutine[Any, Any, Any], *, name: str | None = None):
        task = self._group.create_task(coro, name=name)
        self._tasks.append(task)
        return task

    async def __aexit__(self, et, exc, tb):
        again = None
        if et is not None:  # the group cancels its tasks (once): repeat it until they end
            again = asyncio.get_running_loop().create_task(self._cancel_again())
        try:
            return await self._group.__aexit__(et, exc, tb)
        finally:
            if again is not None:
                again.cancel()  # not awaited: a cancellation of this task must not be lost

    async def _cancel_again(self) -> None:
        while True:
            await asyncio.sleep(self.every)
            for task in self._tasks:
                if not task.done():
                    task.cancel()
                    self.recancels += 1
