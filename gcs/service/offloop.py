"""Blocking start-up work off the event loop, so that a stop request is still answered.

A daemon's kernel warm-up is one synchronous call: about a second from numba's cache, but
about 2 minutes of CPU on the first run after an install, when numba compiles every
kernel. Called on the event loop, it held the loop all that time: SIGINT and SIGTERM
(``loop.add_signal_handler``) were only handled once it returned, so an operator's Ctrl-C
on a first run did nothing for minutes, and a daemon's MQTT session missed its keepalives.

:func:`run_unless_stopped` runs such a call in a daemon thread and waits for whichever comes
first, the call's end or the stop event. On a stop it returns at once and leaves the thread
to finish on its own: a compile cannot be interrupted, and a daemon thread does not hold up
the interpreter's exit (numba writes each cache file to a temporary name and renames it, so
a process ending mid-compile leaves no torn cache entry, only a missing one). The call must
not touch what the loop's code uses meanwhile: the daemons' warm-ups work on throwaway
copies and run before any link opens.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable

__all__ = ["run_unless_stopped"]


async def run_unless_stopped(fn: Callable[[], None], stop: asyncio.Event, name: str) -> bool:
    """Run ``fn()`` in a daemon thread named ``name``; True once it has returned, False if
    ``stop`` was set first (``fn`` then runs on, its result and errors ignored). An
    exception of ``fn`` is raised here. A cancellation of the caller leaves ``fn`` running
    likewise and propagates."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()

    def settle(err: BaseException | None) -> None:
        if done.done():  # the caller has gone (stopped or cancelled)
            return
        if err is None:
            done.set_result(None)
        else:
            done.set_exception(err)

    def work() -> None:
        err: BaseException | None = None
        try:
            fn()
        except BaseException as exc:  # handed to the loop, raised in the caller
            err = exc
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody waits
            loop.call_soon_threadsafe(settle, err)

    if stop.is_set():
        return False
    threading.Thread(target=work, name=name, daemon=True).start()
    stopped = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait((done, stopped), return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopped.cancel()
        if not done.done():
            done.cancel()
    if done.cancelled():
        return False
    done.result()  # fn's exception, if it raised
    return True
