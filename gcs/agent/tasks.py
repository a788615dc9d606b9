"""Ending a daemon's tasks for sure (the agents' and the supervisor's task groups)."""

from __future__ import annotations

import asyncio


async def end_tasks(tasks) -> None:
    """Cancel ``tasks`` and wait until every one has ended.

    A task that swallowed one cancellation (Python 3.11's ``asyncio.wait_for`` can, when
    its inner future completes at the same moment, CPython gh-86296; aiomqtt's publish
    runs in one) is cancelled again every 0.1 s, as the service does
    (``FormationService._end_tasks``). Without it an agent stopped by SIGTERM was seen
    hanging in its task group's exit forever, its event loop idle.
    """
    pending = {t for t in tasks if not t.done()}
    while pending:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
