"""``python -m gcs serve`` as a user runs it: separate processes, wall clock, SIGINT."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from network_helpers import free_port_block
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "paper-section4.yaml"

# long wall-clock flights: bounded above the 120 s default for a loaded machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_sigint_commands_hold_before_the_service_exits(tmp_path):
    base = free_port_block(6)
    fleet = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vehicle_sim",
            "--mission",
            str(MISSION),
            "--target",
            f"127.0.0.1:{base}",
            "--speed",
            "2",
            "--log-level",
            "WARNING",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    run_dir = tmp_path / "run"
    service = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs",
            "serve",
            "--mission",
            str(MISSION),
            "--base-port",
            str(base),
            "--speed",
            "2",
            "--forever",
            "--run-dir",
            str(run_dir),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 40
        progress = run_dir / "progress.json"
        while not progress.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert progress.exists(), "the service never started flying"
        time.sleep(2.0)
        service.send_signal(signal.SIGINT)
        out, err = service.communicate(timeout=30)
    finally:
        service.kill()
        fleet.send_signal(signal.SIGINT)
        fleet.wait(timeout=10)
    assert service.returncode == 130, err[-2000:]
    assert "formation error" in out
    # the tlog shows HOLD (DO_SET_MODE AUTO/LOITER) sent to every vehicle and accepted
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    hold_cmd, acked = set(), set()
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        if kind == "COMMAND_LONG" and m.command == 176 and m.param2 == 4 and m.param3 == 3:
            hold_cmd.add(m.target_system)
        elif kind == "COMMAND_ACK" and m.command == 176 and m.result == 0 and hold_cmd:
            acked.add(m.get_srcSystem())
    assert hold_cmd == set(range(1, 7)), (sorted(hold_cmd), err[-3000:])
    assert acked == set(range(1, 7))
    assert (run_dir / "summary.json").exists()
