"""Real processes for the tests that run the CLIs as a user does: start, wait, signal, read.

Shared by tests/test_shutdown.py and tests/test_serve_cli.py. Every process started here
has its stdout and stderr piped (text); a test kills what it started in its ``finally``
(:func:`kill`).
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "paper-section4.yaml"
BROKER = ("127.0.0.1", 1883)


@functools.cache
def unchecked_mission() -> Path:
    """MISSION with ``safety: {allow_beyond_margin: true}``: the same flight, minus the
    stability verdict at load (the switching cycle's eigenvalues, about 1 s of start-up on
    a quiet machine and several on a loaded one, in every ``gcs serve`` and
    ``vehicle_sim`` these tests start). No test here is about that check: it has its own
    (tests/test_mission_safety.py, tests/test_check_verdict_only.py), and the paper's
    mission passes it (test_every_shipped_mission_passes_the_safety_checks). One file per
    test process, removed at its exit."""
    text = MISSION.read_text()
    assert "\nsimulation:\n" in text and "allow_beyond_margin" not in text
    where = Path(tempfile.mkdtemp(prefix="gcs-tests-"))
    atexit.register(shutil.rmtree, where, ignore_errors=True)
    path = where / MISSION.name
    path.write_text(
        text.replace("\nsimulation:\n", "\nsafety: {allow_beyond_margin: true}\nsimulation:\n")
    )
    return path


def broker_up() -> bool:
    try:
        with socket.create_connection(BROKER, timeout=1.0):
            return True
    except OSError:
        return False


def closed_tcp_port() -> int:
    """A TCP port nobody listens on (a broker that is gone)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``python *args`` from the checkout; ``env``: variables set on top of this one's."""
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=None if env is None else {**os.environ, **env},
    )


def wait_line(proc: subprocess.Popen, text: str, timeout: float = 60.0) -> str:
    """Read stderr until a line containing ``text`` (the process is then past its start-up:
    a signal during the imports would only meet Python's default handlers).

    Reads the raw descriptor: a buffered ``readline`` may pull the wanted line into
    Python's buffer together with the one before it, after which ``select`` on the
    descriptor never fires again for it."""
    fd = proc.stderr.fileno()
    seen = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            seen += chunk
            if text.encode() in seen:
                return seen.decode(errors="replace")
    pytest.fail(
        f"no {text!r} on stderr within {timeout} s:\n{seen.decode(errors='replace')[-3000:]}"
    )


def stop(
    proc: subprocess.Popen, sig: int = signal.SIGTERM, seen: str = ""
) -> tuple[float, str, str]:
    """Send one signal; the seconds until the process exited, its stdout and stderr."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=60)
        err = seen + err
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"still running 60 s after {signal.Signals(sig).name}:\n{err[-3000:]}")
    took = time.monotonic() - t0
    print(f"[{proc.args[2]}] exited {took:.2f} s after {signal.Signals(sig).name}")
    return took, out, err


def kill(*procs: subprocess.Popen | None) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.communicate()


def fleet(base: int, *extra: str) -> subprocess.Popen:
    return start(
        "-m",
        "vehicle_sim",
        "--mission",
        str(unchecked_mission()),
        "--target",
        f"127.0.0.1:{base}",
        "--speed",
        "2",
        "--log-level",
        "WARNING",
        *extra,
    )


def serve(
    base: int, run_dir: Path, *extra: str, env: dict[str, str] | None = None
) -> subprocess.Popen:
    return start(
        "-m",
        "gcs",
        "serve",
        "--mission",
        str(unchecked_mission()),
        "--base-port",
        str(base),
        "--speed",
        "2",
        "--forever",
        "--run-dir",
        str(run_dir),
        *extra,
        env=env,
    )


def wait_for(pred, timeout: float, what: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            pytest.fail(f"exited ({proc.returncode}) before {what}:\n{proc.stderr.read()[-3000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"not {what} within {timeout} s")
        time.sleep(0.1)


def fleet_after(svc: subprocess.Popen, base: int, run_dir: Path, *extra: str) -> subprocess.Popen:
    """Start the fleet once the service has bound its ports: in target mode the fleet binds
    ephemeral ports, which could otherwise take one of the service's."""
    wait_for((run_dir / "flight.tlog").exists, 60, "started", svc)
    time.sleep(0.5)
    return fleet(base, *extra)


def wait_flying(run_dir: Path, proc: subprocess.Popen) -> None:
    # progress.json is written once a second from the first control tick on
    wait_for((run_dir / "progress.json").exists, 90, "flying", proc)
    time.sleep(1.5)


def assert_run_written(run_dir: Path, stopped_by: str) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    details = json.loads((run_dir / "details.json").read_text())
    assert details["stopped_by"] == stopped_by
    assert len(details["links"]) == 6
    return summary


def holds_in_tlog(run_dir: Path) -> set[int]:
    """Vehicles that accepted a HOLD (DO_SET_MODE AUTO/LOITER) according to the tlog."""
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    sent, acked = set(), set()
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        if kind == "COMMAND_LONG" and m.command == 176 and m.param2 == 4 and m.param3 == 3:
            sent.add(m.target_system)
        elif kind == "COMMAND_ACK" and m.command == 176 and m.result == 0 and sent:
            acked.add(m.get_srcSystem())
    return acked
