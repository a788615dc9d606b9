"""``python -m gcs serve`` as a user runs it: separate processes, wall clock, SIGINT."""

import signal

import pytest
from network_helpers import free_port_block
from process_helpers import fleet_after, holds_in_tlog, kill, serve, stop, wait_flying

# long wall-clock flights: bounded above the 120 s default for a loaded machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_sigint_commands_hold_before_the_service_exits(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    service = serve(base, run_dir)
    vehicles = None
    try:
        vehicles = fleet_after(service, base, run_dir)
        wait_flying(run_dir, service)
        _, out, err = stop(service, signal.SIGINT)
    finally:
        kill(service)
        if vehicles is not None:
            stop(vehicles, signal.SIGINT)
            kill(vehicles)
    assert service.returncode == 130, err[-2000:]
    assert "formation error" in out
    # the tlog shows HOLD (DO_SET_MODE AUTO/LOITER) sent to every vehicle and accepted
    assert holds_in_tlog(run_dir) == set(range(1, 7)), err[-3000:]
    assert (run_dir / "summary.json").exists()
