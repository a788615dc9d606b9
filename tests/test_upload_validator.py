"""The upload validation worker (gcs/service/validator.py): a real child process, a time
bound that kills and replaces it, and a dead worker that refuses instead of crashing."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from fcbase.errors import MissionError
from gcs.mission import FlightConstraints, load_mission
from gcs.service.validator import UploadValidator

MISSION = Path(__file__).resolve().parents[1] / "missions" / "paper-section4.yaml"
GOOD = MISSION.read_text()


def slow_mission() -> str:
    """Schema-checking 250 vehicles of 40 lines each is real work (about a second)."""
    rows = "".join(
        f"    - {{id: {i}, position: [{i}, 0, 300], speed: 50, heading_deg: 0}}\n"
        for i in range(1, 251)
    )
    head, _, rest = GOOD.partition("  vehicles:")
    return head + "  vehicles:\n" + rows + rest[rest.index("\nformations:") :] * 40


@pytest.mark.slow
def test_valid_invalid_timeout_and_a_dead_worker():
    flying = FlightConstraints.of(load_mission(MISSION))
    out = {}

    async def main():
        v = UploadValidator(timeout=20.0)
        try:
            sc = await v.validate(GOOD, "up", flying=flying)
            out["name"] = sc.name
            with pytest.raises(MissionError) as bad:
                await v.validate(GOOD.replace("k1: 0.6", "k1: 1e300"), "up", flying=flying)
            out["bad"] = bad.value.issues
            v.timeout = 0.01  # too short for anything but a trivial document
            with pytest.raises(MissionError) as slow:
                await v.validate(slow_mission(), "up", flying=flying)
            out["slow"] = slow.value.issues
            out["restarts"] = v.restarts
            v.timeout = 20.0
            out["after"] = (await v.validate(GOOD, "up", flying=flying)).name
            # a worker killed from outside (OOM killer, a bug) in the middle of a validation
            task = asyncio.create_task(v.validate(slow_mission(), "up", flying=flying))
            async with asyncio.timeout(20.0):  # until the worker has it in hand
                while not v.started:  # noqa: ASYNC110 - a flag set by the exchange thread
                    await asyncio.sleep(0.005)
            v._proc.kill()
            with pytest.raises(MissionError) as dead:
                await task
            out["dead"] = dead.value.issues
            out["again"] = (await v.validate(GOOD, "up", flying=flying)).name
            # and between two: the next validation starts a new one
            v._proc.kill()
            v._proc.join(5)
            out["restarted"] = (await v.validate(GOOD, "up", flying=flying)).name
            # killed and at once asked again, before its death is seen: a fresh worker
            # serves it (the old pipe is never reused)
            v._proc.kill()
            out["unreaped"] = (await v.validate(GOOD, "up", flying=flying)).name
        finally:
            v.close()

    asyncio.run(main())
    assert out["name"] == "paper-section4"
    assert any("gains.k1: must be <= 100" in i for i in out["bad"]), out["bad"]
    assert out["slow"] == ("up:0: (file): validation took longer than 0.01 s; refused",)
    assert out["restarts"] == 1
    assert out["after"] == "paper-section4"
    assert "the validation worker died" in out["dead"][0]
    assert out["again"] == out["restarted"] == out["unreaped"] == "paper-section4"
