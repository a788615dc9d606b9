"""Wall-clock flight across processes (issue 9.2): vehicle_sim and gcs serve as two
processes on loopback UDP, no lockstep, at real time. What must hold whatever the load
(the suite runs on a shared 2-core machine; this passes beside `busy 2`): no limit
exceeded by more than 1 % and no vehicle leaving OFFBOARD (an offboard-loss failsafe).
The formation is not compared with the offline simulator here: on the wall clock the
result depends on the load (docs/benchmarks.md has the measured figures)."""

import json
import os
import subprocess
import sys

import pytest
from network_helpers import free_port_block


@pytest.mark.timeout(240)
def test_a_cross_process_wall_clock_flight_keeps_every_limit_and_never_fails_safe(tmp_path):
    from process_helpers import unchecked_mission

    mission = unchecked_mission()  # the paper's mission; both start without its stability check
    base = free_port_block(6)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    fleet_cmd = [sys.executable, "-m", "vehicle_sim", "--mission", str(mission), "--speed", "1"]
    fleet_cmd += ["--target", f"127.0.0.1:{base}", "--log-level", "WARNING"]
    # the first 12 s of the paper's mission: climbs at the 30 m/s limit, 5 g turns
    serve_cmd = [sys.executable, "-m", "gcs", "serve", "--mission", str(mission)]
    serve_cmd += ["--base-port", str(base), "--duration", "12", "--run-dir", str(tmp_path)]
    serve_cmd += ["--speed", "1"]
    fleet = subprocess.Popen(fleet_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        serve = subprocess.run(
            serve_cmd, check=False, env=env, capture_output=True, text=True, timeout=200
        )
    finally:
        fleet.terminate()
        try:
            _, fleet_err = fleet.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            fleet.kill()
            _, fleet_err = fleet.communicate()
    assert serve.returncode == 0, serve.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    details = json.loads((tmp_path / "details.json").read_text())
    assert summary["lockstep"] is False
    assert summary["violations"] == dict.fromkeys(summary["violations"], 0), details[
        "worst_relative_exceedance"
    ]
    assert details["offboard_losses"] == 0
    assert b"Failsafe" not in fleet_err
    assert summary["sim_time_s"] > 11.0
