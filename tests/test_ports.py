"""tests/ports.py: port blocks from each xdist worker's own slice below the ephemeral
range, never handed out twice in a process, a taken port skipped."""

from __future__ import annotations

import itertools
import socket

import ports
import pytest


def test_the_workers_slices_are_disjoint_and_below_the_ephemeral_range(monkeypatch):
    for n in (1, 2, 3, 8):
        monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(n))
        spans = []
        for k in range(n):
            monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{k}")
            spans.append(ports.worker_slice())
        for (a, b), (c, _) in itertools.pairwise(spans):
            assert a < b <= c
        assert spans[0][0] >= ports.LOW and spans[-1][1] <= ports.HIGH <= 32768
    monkeypatch.delenv("PYTEST_XDIST_WORKER")
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT")
    assert ports.worker_slice() == (ports.LOW, ports.HIGH)  # outside xdist: all of them


def test_blocks_are_free_distinct_and_skip_a_taken_port(monkeypatch):
    monkeypatch.setattr(ports, "_next", {})
    lo, hi = ports.worker_slice()
    seen: set[int] = set()
    for _ in range(20):
        base = ports.free_port_block(6)
        block = set(range(base, base + 6))
        assert lo <= base and base + 6 <= hi and not block & seen
        seen |= block
    # the next block's first port taken: it is skipped, not handed out
    nxt = ports._next[(lo, hi)]
    if nxt + 3 > hi:
        nxt = lo
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", nxt))
        base = ports.free_port_block(3)
        assert nxt not in range(base, base + 3)
    with pytest.raises(ValueError):
        ports.free_port_block(hi - lo + 1)
