"""Port blocks for the tests' endpoints, with no race between pytest-xdist workers.

A port found free by binding port 0 comes from the kernel's ephemeral range (32768–60999
on Linux by default), which also serves every other socket bound to port 0: another
worker's test, a child process, a client. Between the probe and the bind of the process
the port was meant for (seconds on a loaded machine: the child imports first) another
socket can take it, and the daemon exits with "Address already in use" (seen under
``busy 2``). So blocks come from below that range, 20000–32767, from a slice that is this
worker's own (``PYTEST_XDIST_WORKER`` gwK of ``PYTEST_XDIST_WORKER_COUNT``), handed out in
turn (a port comes back only once the slice wraps, thousands of ports later), each probed
free before it is handed out.
"""

from __future__ import annotations

import contextlib
import os
import random
import socket

LOW, HIGH = 20000, 32768
"""The ports blocks come from: below the kernel's ephemeral range."""

_next: dict[tuple[int, int], int] = {}


def worker_slice() -> tuple[int, int]:
    """[lo, hi) of this pytest worker's ports (all of them outside xdist)."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    k = int(name[2:]) if name.startswith("gw") and name[2:].isdigit() else 0
    n = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1))
    k = min(k, n - 1)
    size = (HIGH - LOW) // n
    return LOW + k * size, LOW + (k + 1) * size


def _free(base: int, count: int, tcp: bool) -> bool:
    kinds = (socket.SOCK_DGRAM, socket.SOCK_STREAM) if tcp else (socket.SOCK_DGRAM,)
    try:
        with contextlib.ExitStack() as stack:
            for k in range(count):
                for kind in kinds:
                    s = stack.enter_context(socket.socket(socket.AF_INET, kind))
                    s.bind(("0.0.0.0", base + k))
    except OSError:
        return False
    return True


def free_port_block(count: int = 1, *, tcp: bool = False) -> int:
    """A base port P such that P … P + count − 1 are free (UDP, and TCP with ``tcp``) on
    every interface now, from this worker's slice, not handed out before in this
    process."""
    lo, hi = worker_slice()
    if not 0 < count <= hi - lo:
        raise ValueError(f"a block of {count} ports does not fit in {lo}..{hi - 1}")
    pos = _next.get((lo, hi))
    if pos is None:  # a new process starts anywhere in the slice (an earlier run's children)
        pos = lo + random.Random().randrange(hi - lo - count + 1)
    for _ in range((hi - lo) // count + 2):
        if pos + count > hi:
            pos = lo
        base, pos = pos, pos + count
        if _free(base, count, tcp):
            _next[(lo, hi)] = pos
            return base
    raise RuntimeError(f"no free block of {count} ports in {lo}..{hi - 1}")
