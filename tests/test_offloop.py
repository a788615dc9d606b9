"""gcs.service.offloop: blocking start-up work in a thread, raced against a stop request;
and the service's run stopped during its kernel warm-up (a first run's compile) without
waiting for it."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from gcs.service.offloop import run_unless_stopped


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


@pytest.mark.timeout(60)
def test_the_call_ends_first_and_its_thread_was_not_the_loops():
    seen = []

    async def main():
        stop = asyncio.Event()
        ok = await run_unless_stopped(lambda: seen.append(threading.current_thread()), stop, "w")
        return ok, threading.current_thread()

    ok, loop_thread = _run(main())
    assert ok is True
    assert seen and seen[0] is not loop_thread and seen[0].name == "w" and seen[0].daemon


@pytest.mark.timeout(60)
def test_a_stop_during_the_call_returns_at_once_and_the_loop_ran_meanwhile():
    release = threading.Event()
    finished = threading.Event()
    ticks = []

    def blocking():
        release.wait(20)
        finished.set()

    async def main():
        stop = asyncio.Event()

        async def beat():
            while True:
                ticks.append(time.monotonic())
                await asyncio.sleep(0.02)

        hb = asyncio.create_task(beat())
        asyncio.get_running_loop().call_later(0.3, stop.set)
        t0 = time.monotonic()
        ok = await run_unless_stopped(blocking, stop, "w")
        took = time.monotonic() - t0
        hb.cancel()
        return ok, took

    ok, took = _run(main())
    assert ok is False
    assert not finished.is_set()  # returned while the call still ran
    assert took < 10.0
    assert len(ticks) >= 3  # the loop kept running during the call
    release.set()
    assert finished.wait(10)  # the call ran on to its end, after the loop had closed


@pytest.mark.timeout(60)
def test_an_exception_of_the_call_is_raised_in_the_caller():
    def boom():
        raise ValueError("compile failed")

    async def main():
        return await run_unless_stopped(boom, asyncio.Event(), "w")

    with pytest.raises(ValueError, match="compile failed"):
        _run(main())


@pytest.mark.timeout(60)
def test_a_stop_set_before_the_call_does_not_start_it():
    ran = []

    async def main():
        stop = asyncio.Event()
        stop.set()
        return await run_unless_stopped(lambda: ran.append(1), stop, "w")

    assert _run(main()) is False
    time.sleep(0.2)
    assert ran == []


@pytest.mark.timeout(60)
def test_a_cancelled_caller_propagates_and_leaves_the_call_running():
    release = threading.Event()

    async def main():
        task = asyncio.create_task(
            run_unless_stopped(lambda: release.wait(20), asyncio.Event(), "w")
        )
        await asyncio.sleep(0.2)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return True

    assert _run(main())
    release.set()
