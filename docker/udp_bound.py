#!/usr/bin/env python3
"""Container healthcheck: exit 0 when UDP ports PORT..PORT+COUNT-1 are all bound.

    python /opt/formation/udp_bound.py PORT [COUNT]

Reads /proc/net/udp and /proc/net/udp6 of the container's network namespace, so it only
looks: it never binds or sends, and cannot steal a port from the process it checks.
The link emulator is healthy once it has bound the vehicle-side ports, the formation
service once it listens on every vehicle link. Linux only (that is what containers run).
"""

from __future__ import annotations

import sys
from pathlib import Path

TABLES = ("/proc/net/udp", "/proc/net/udp6")


def bound_ports(tables: tuple[str, ...] = TABLES) -> set[int]:
    """Local ports of every UDP socket in the tables (any address, any state)."""
    ports: set[int] = set()
    for table in tables:
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 1 and ":" in fields[1]:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def main(argv: list[str]) -> int:
    if not 1 <= len(argv) <= 2 or not all(a.isdigit() for a in argv):
        print("usage: udp_bound.py PORT [COUNT]", file=sys.stderr)
        return 2
    first = int(argv[0])
    count = int(argv[1]) if len(argv) == 2 else 1
    missing = sorted(set(range(first, first + count)) - bound_ports())
    if missing:
        print(f"UDP ports not bound yet: {missing}")
        return 1
    print(f"UDP {first}..{first + count - 1} bound")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
