"""EndingTaskGroup (gcs.service.taskgroup): a task that swallows the group's one
cancellation (Python 3.11's wait_for, gh-86296, inside aiomqtt's publish) is cancelled
again until it ends, where asyncio.TaskGroup's exit waits for it forever."""

from __future__ import annotations

import asyncio

import pytest

from gcs.service.taskgroup import EndingTaskGroup

pytestmark = pytest.mark.timeout(60)


async def _swallows_one_cancellation(ticks: list[int]) -> None:
    """A publishing loop whose await lost one cancellation, as a 3.11 wait_for can."""
    swallowed = False
    while True:
        try:
            await asyncio.sleep(0.01)
            ticks.append(1)
        except asyncio.CancelledError:
            if swallowed:
                raise
            swallowed = True


async def _body_fails(group_type) -> tuple[asyncio.Task, object]:
    ticks: list[int] = []
    group = group_type()
    loop_task = None
    try:
        async with group as tg:
            loop_task = tg.create_task(_swallows_one_cancellation(ticks), name="announce")
            await asyncio.sleep(0.05)
            raise ConnectionError("the broker went away")
    except* ConnectionError:
        pass
    return loop_task, group


def test_a_task_that_swallows_the_cancellation_is_cancelled_again_and_the_group_ends():
    async def main():
        task, group = await asyncio.wait_for(_body_fails(EndingTaskGroup), 20.0)
        assert task.cancelled()
        assert group.recancels >= 1

    asyncio.run(main())


def test_the_plain_task_group_waits_for_it_forever():
    """The control: the same body with asyncio.TaskGroup has not ended after 1 s (and
    the task still runs), so the test above shows the repair, not a harmless task."""

    async def main():
        outer = asyncio.ensure_future(_body_fails(asyncio.TaskGroup))
        done, _ = await asyncio.wait({outer}, timeout=1.0)
        assert not done, "asyncio.TaskGroup ended: the hazard is gone"
        for t in asyncio.all_tasks():
            if t.get_name() == "announce":
                t.cancel()  # the second cancellation it does not swallow
        await asyncio.wait_for(outer, 20.0)

    asyncio.run(main())


def test_a_failed_task_ends_the_group_with_its_error_and_the_others_end():
    async def failing():
        await asyncio.sleep(0.02)
        raise ValueError("bad payload")

    async def main():
        ticks: list[int] = []
        group = EndingTaskGroup()
        with pytest.raises(ExceptionGroup) as info:
            async with group as tg:
                loop_task = tg.create_task(_swallows_one_cancellation(ticks))
                tg.create_task(failing())
                await asyncio.sleep(30.0)  # the failure cancels the body
        assert [type(e) for e in info.value.exceptions] == [ValueError]
        assert loop_task.cancelled()

    asyncio.run(asyncio.wait_for(main(), 20.0))


def test_a_body_that_ends_normally_waits_for_its_tasks_results_and_cancels_nothing():
    async def value(v: int) -> int:
        await asyncio.sleep(0.01)
        return v

    async def main():
        group = EndingTaskGroup()
        async with group as tg:
            tasks = [tg.create_task(value(v)) for v in range(3)]
        assert [t.result() for t in tasks] == [0, 1, 2]
        assert group.recancels == 0

    asyncio.run(asyncio.wait_for(main(), 20.0))


def test_a_cancelled_body_is_still_cancelled_after_the_group():
    """The group's own exit must not eat the cancellation of the task around it."""

    async def inner(started: asyncio.Event):
        async with EndingTaskGroup() as tg:
            tg.create_task(_swallows_one_cancellation([]))
            started.set()
            await asyncio.sleep(30.0)

    async def main():
        started = asyncio.Event()
        t = asyncio.ensure_future(inner(started))
        await started.wait()
        t.cancel()
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(t, 20.0)
        assert t.cancelled()

    asyncio.run(main())


class _SwallowingClient:
    """An MQTT client whose publish loses the first cancellation it is given."""

    def __init__(self) -> None:
        self.swallowed = False
        self.inside = asyncio.Event()

    async def publish(self, *args, **kwargs) -> None:
        self.inside.set()
        try:
            await asyncio.sleep(0.005)
        except asyncio.CancelledError:
            if self.swallowed:
                raise
            self.swallowed = True


def test_the_attesting_loop_ends_on_a_cancellation_its_publish_swallowed():
    """`python -m gcs.agent.start --supervisor-key` attests until its end time: a Ctrl-C
    (one cancellation) that a publish swallowed must still end it, not 60 s later."""
    import time

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from gcs.agent.in_force import attest
    from protocol.clock import WallClock

    async def main():
        client = _SwallowingClient()
        what = ("ab" * 32, 7, time.time())
        task = asyncio.ensure_future(
            attest(
                client, "f", Ed25519PrivateKey.generate(), what, WallClock(), time.time,
                until=time.time() + 60.0, every=0.5,
            )
        )  # fmt: skip
        await client.inside.wait()  # in its first publish
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(task, 10.0)
        assert client.swallowed  # the publish lost it; the loop saw it was asked

    asyncio.run(main())
