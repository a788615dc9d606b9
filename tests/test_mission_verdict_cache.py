"""The margin verdict (``check_scenario``, O(n³)) of a mission text is computed once per
process and reused for the same bytes only: a text that differs by one byte is checked
again, an unstable one is refused every time, and agents of one process validating the
same switch at once compute it once."""

from __future__ import annotations

import threading

import pytest
from network_helpers import MISSIONS

from fcbase.errors import MissionError
from gcs.mission import load_mission_text, safety

TEXT = (MISSIONS / "paper-section4.yaml").read_text()
UNSTABLE = TEXT.replace("bound: 0.08, frequency: 0.5", "bound: 1.2, frequency: 0.1")


@pytest.fixture
def counted(monkeypatch):
    """check_scenario counted (and the process's verdicts forgotten before and after)."""
    calls = []
    real = safety.check_scenario

    def check(sc, **kw):
        calls.append(sc.name)
        return real(sc, **kw)

    monkeypatch.setattr(safety, "check_scenario", check)
    safety.verdicts.clear()
    yield calls
    safety.verdicts.clear()


def test_the_same_text_is_checked_once_and_another_text_again(counted):
    assert UNSTABLE != TEXT
    a = load_mission_text(TEXT, "a.yaml")
    b = load_mission_text(TEXT, "b.yaml")  # the same bytes, another name
    assert a.name == b.name and len(counted) == 1
    assert safety.verdicts.hits == 1 and safety.verdicts.misses == 1
    load_mission_text(TEXT + "\n", "c.yaml")  # one byte more: checked again
    assert len(counted) == 2


def test_an_unstable_text_is_refused_every_time_from_its_cached_verdict(counted):
    for _ in range(3):
        with pytest.raises(MissionError) as err:
            load_mission_text(UNSTABLE, "up.yaml")
        (issue,) = err.value.issues
        assert "make the formation unstable" in issue
        assert "of the uniform-delay margin 0.2013 s" in issue
    assert len(counted) == 1
    # the stable text is not given the unstable one's verdict, nor the reverse
    load_mission_text(TEXT, "a.yaml")
    assert len(counted) == 2
    with pytest.raises(MissionError):
        load_mission_text(UNSTABLE, "up.yaml")
    assert len(counted) == 2


def test_threads_validating_one_text_at_once_compute_it_once(counted):
    go = threading.Barrier(6)
    errors = []

    def load():
        go.wait(timeout=30)
        try:
            load_mission_text(TEXT, "switch")
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=load) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and not any(t.is_alive() for t in threads)
    assert len(counted) == 1 and safety.verdicts.hits == 5


def test_a_check_that_fails_is_not_kept_and_the_cache_is_bounded(monkeypatch, counted):
    def broken(sc, **kw):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(safety, "check_scenario", broken)
    with pytest.raises(RuntimeError):
        load_mission_text(TEXT, "a.yaml")
    assert safety.verdicts._busy == {} and safety.verdicts.misses == 1
    cache = safety.VerdictCache(size=2)
    seen = []
    for key in ("a", "b", "c", "a"):
        cache.get(key, lambda k=key: seen.append(k) or safety.MarginVerdict(False, 0, 0, 1))
    assert seen == ["a", "b", "c", "a"]  # "a" was the oldest of three: dropped
