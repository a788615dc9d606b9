"""The vehicles' STATUSTEXTs into the service's log (gcs.service.vehicle_texts): control
characters escaped (no forged log lines, no terminal escapes), a flooding vehicle limited
to its burst and then its rate with the rest counted, and the same text from many
vehicles at once logged as one line. On the injected clock; and through a link's real
decode path (``VehicleLink.handle``) with hostile texts."""

from __future__ import annotations

import logging
import re

import pytest
from spoof_helpers import LinkBench

from gcs.service import vehicle_texts as vt
from gcs.service.vehicle_texts import BURST, GROUP_S, REFILL_S, SUMMARY_S, VehicleTexts, printable
from protocol.messages import Statustext

LOGGER = "gcs.service"


def _lines(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == LOGGER]


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("Failsafe: offboard signal lost", "Failsafe: offboard signal lost"),
        (
            "ok\n2026-12-17 WARNING gcs.service: forged",
            "ok\\n2026-12-17 WARNING gcs.service: forged",
        ),
        ("\x1b[2J\x1b[31mred\r", "\\x1b[2J\\x1b[31mred\\r"),
        ("tab\there \\x1b", "tab\\there \\\\x1b"),
        ("\ufffd\x00\x7f", "\\ufffd\\x00\\x7f"),
    ],
)
def test_what_is_logged_is_printable_ascii_and_says_what_was_sent(text, said):
    out = printable(text)
    assert out == said
    assert all(0x20 <= ord(c) <= 0x7E for c in out)


@pytest.mark.timeout(30)
def test_a_flooding_vehicle_logs_its_burst_then_its_rate_and_the_rest_is_counted(caplog):
    caplog.set_level(logging.DEBUG, LOGGER)
    texts = VehicleTexts()
    t = 100.0
    for k in range(1000):  # 1000 texts in one second, each different
        texts.take(0, 7, 6, f"spam {k}", t + k * 1e-3)
    said = [r for r in _lines(caplog) if "says" in r.getMessage()]
    assert len(said) == BURST
    assert texts.received[0] == 1000 and texts.unlogged[0] == 1000 - BURST
    # the rate after the burst: one more line every REFILL_S
    caplog.clear()
    for k in range(20):  # 20 texts 0.5 s apart: 9.5 s, 4.75 REFILL_S
        texts.take(0, 7, 6, f"later {k}", t + 1.0 + k * REFILL_S / 4)
    texts.flush(t + 1.0 + 3 * SUMMARY_S)
    said = [r for r in _lines(caplog) if "says" in r.getMessage()]
    assert len(said) in (4, 5, 6)
    assert texts.unlogged[0] == 1000 - BURST + 20 - len(said)
    # what was not logged is said once a SUMMARY_S at most, one line for the vehicles,
    # and the counts add up
    summary = [r for r in _lines(caplog) if "not logged" in r.getMessage()]
    assert 1 <= len(summary) <= 2 and all(r.levelno == logging.WARNING for r in summary)
    counted = [int(re.search(r"vehicle 7: (\d+)", r.getMessage()).group(1)) for r in summary]
    assert sum(counted) == texts.unlogged[0]
    caplog.clear()
    texts.flush(t + 10 * SUMMARY_S)  # nothing new beyond the rate: nothing said
    assert not _lines(caplog)


@pytest.mark.timeout(30)
def test_a_fleet_saying_the_same_is_one_line_then_one_line_naming_the_others(caplog):
    caplog.set_level(logging.DEBUG, LOGGER)
    texts = VehicleTexts()
    t = 50.0
    for sysid in range(1, 255):
        texts.take(sysid - 1, sysid, 4, "Failsafe: offboard signal lost", t + sysid * 1e-4)
    first = _lines(caplog)
    assert len(first) == 1 and first[0].levelno == logging.WARNING
    assert first[0].getMessage() == "vehicle 1 says: Failsafe: offboard signal lost"
    caplog.clear()
    texts.flush(t + GROUP_S / 2)  # the window is still open
    assert not _lines(caplog)
    texts.flush(t + GROUP_S + 0.1)
    grouped = _lines(caplog)
    assert len(grouped) == 1 and grouped[0].levelno == logging.WARNING
    msg = grouped[0].getMessage()
    assert msg.startswith(
        "253 more vehicles said the same within 1 s (vehicles 2, 3, 4, 5, 6, 7, 8, 9"
    )
    assert f"and {253 - vt.LIST_UP_TO} more): Failsafe: offboard signal lost" in msg
    assert sum(texts.received.values()) == 254 and not texts.unlogged
    # after the window the same text is news again
    caplog.clear()
    texts.take(2, 3, 4, "Failsafe: offboard signal lost", t + 5.0)
    assert [r.getMessage() for r in _lines(caplog)] == [
        "vehicle 3 says: Failsafe: offboard signal lost"
    ]


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("severity", "level", "prefix"),
    [
        (0, logging.ERROR, ""),
        (3, logging.ERROR, ""),
        (4, logging.WARNING, ""),
        (5, logging.INFO, ""),
        (6, logging.INFO, ""),
        (7, logging.DEBUG, ""),
        (200, logging.INFO, "(severity 200) "),
    ],
)
def test_the_severity_picks_the_level(caplog, severity, level, prefix):
    caplog.set_level(logging.DEBUG, LOGGER)
    VehicleTexts().take(0, 9, severity, "hello", 1.0)
    (rec,) = _lines(caplog)
    assert rec.levelno == level and rec.getMessage() == f"vehicle 9 says: {prefix}hello"


@pytest.mark.timeout(30)
def test_hostile_texts_through_a_links_decode_path_are_escaped_limited_and_counted(caplog):
    caplog.set_level(logging.DEBUG, LOGGER)
    b = LinkBench(sysid=4)
    forged = "x\n2026-12-17 11:00:00 ERROR gcs.service: forged\x1b[2J"
    for _ in range(200):  # a flood of one text, four to a datagram
        b.link.handle(b.datagram(*[Statustext(severity=2, text=forged[:50])] * 4))
    for k in range(100):  # and of different ones
        b.link.handle(b.datagram(Statustext(severity=2, text=f"{forged[:40]} {k}")))
    b.link.texts.flush(b.clock.now() + GROUP_S)
    msgs = [r.getMessage() for r in _lines(caplog)]
    assert all("\n" not in m and "\x1b" not in m for m in msgs)
    said = [m for m in msgs if " says: " in m]
    assert len(said) == BURST  # the same text once, then the burst's other four
    assert said[0] == "vehicle 4 says: " + printable(forged[:50])
    assert f"vehicle 4 said it 799 more times within 1 s: {printable(forged[:50])}" in msgs
    assert b.link.texts.received[0] == 900
    assert b.link.texts.unlogged[0] == 100 - (BURST - 1)
    assert len(b.link.status.texts) == 20 and all("\n" not in s for s in b.link.status.texts)


@pytest.mark.timeout(30)
def test_a_fleet_over_several_links_is_named_by_its_mission_ids(caplog):
    """Four links of three vehicles each repeat system ids 1-3: the log names the
    mission's vehicle ids (1-12), and the rate limit is each vehicle's own."""
    caplog.set_level(logging.DEBUG, LOGGER)
    texts = VehicleTexts(names=tuple(range(101, 113)))
    for index in range(12):
        texts.take(index, index % 3 + 1, 6, "armed", 5.0)
    for k in range(BURST + 3):  # vehicle 105 (system id 2 of the second link)
        texts.take(4, 2, 6, f"again {k}", 6.0)
    texts.take(4, 2, 6, "again 0", 6.5)  # a repeat, in the window's line
    texts.flush(5.0 + GROUP_S + SUMMARY_S)
    msgs = [r.getMessage() for r in _lines(caplog)]
    assert msgs[0] == "vehicle 101 says: armed"
    assert (
        "11 more vehicles said the same within 1 s (vehicles 102, 103, 104, 105, 106, 107, "
        "108, 109 and 3 more): armed"
    ) in msgs
    assert "vehicle 105 said it 1 more times within 1 s: again 0" in msgs
    # its "armed" went into vehicle 101's line, so its burst is whole: five lines, the
    # other three texts counted
    assert [m for m in msgs if m.startswith("vehicle 105 says")] == [
        f"vehicle 105 says: again {k}" for k in range(BURST)
    ]
    assert msgs[-1].endswith("): vehicle 105: 3")
    assert texts.unlogged == {4: 3}


@pytest.mark.timeout(30)
def test_windows_close_in_the_order_they_opened_and_only_when_older_than_the_window(caplog):
    caplog.set_level(logging.DEBUG, LOGGER)
    texts = VehicleTexts()
    for k, t in enumerate((10.0, 10.4, 10.8)):  # three windows, each said again by another
        texts.take(0, 1, 6, f"text {k}", t)
        texts.take(1, 2, 6, f"text {k}", t + 0.1)
    caplog.clear()
    texts.flush(10.0 + GROUP_S + 0.5)  # the first two have closed, the third has not
    assert [r.getMessage() for r in _lines(caplog)] == [
        "1 more vehicles said the same within 1 s (vehicles 2): text 0",
        "1 more vehicles said the same within 1 s (vehicles 2): text 1",
    ]
    caplog.clear()
    texts.flush(10.8 + GROUP_S)
    assert [r.getMessage() for r in _lines(caplog)] == [
        "1 more vehicles said the same within 1 s (vehicles 2): text 2"
    ]
