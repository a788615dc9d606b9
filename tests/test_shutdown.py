"""Every process stops on the first SIGINT/SIGTERM, in every state, and honours --duration.

Real processes, real signals. The goal is an exit within 3 s of the signal (measured on a
quiet machine: docs/service.md, "Stopping"); the tests assert EXIT_BOUND = 10 s instead,
because on a loaded 2-core machine a Python process can need seconds just to be
scheduled, import and write its run directory, and a hang (the failure these tests exist
for) is minutes, not seconds. Every process a test starts is killed in its ``finally``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
import uuid

import ports
import pytest
from agent_helpers import agent_cmd
from network_helpers import free_port_block
from process_helpers import (
    assert_run_written,
    broker_up,
    closed_tcp_port,
    fleet,
    fleet_after,
    holds_in_tlog,
    kill,
    serve,
    start,
    stop,
    unchecked_mission,
    wait_flying,
    wait_for,
    wait_line,
)

EXIT_BOUND = 10.0
"""Seconds from the signal to the exit asserted (the 3 s goal holds on a quiet machine)."""


# -- gcs serve ---------------------------------------------------------------------------
def test_serve_stops_on_sigterm_while_connecting_and_writes_its_run(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir)
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        time.sleep(1.0)
        took, out, err = stop(svc, signal.SIGTERM)
    finally:
        kill(svc)
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 143, err[-3000:]
    assert "stopped by SIGTERM before takeover" in out
    assert_run_written(run_dir, "SIGTERM")


def test_serve_stops_on_sigterm_while_a_first_run_compiles_its_kernels(tmp_path):
    """A first run after an install compiles numba's kernels for minutes before any link
    opens (an empty cache here, the numba kernels asked for): the signal is answered
    during the compile, not after it (gcs.service.offloop)."""
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache"), "GCS_KERNELS": "numba"}
    svc = serve(base, run_dir, env=env)
    try:
        seen = wait_line(svc, "loading the compiled control kernels", 120)
        time.sleep(1.0)  # into the compile: a cold warm-up takes a minute or more
        took, out, err = stop(svc, signal.SIGTERM, seen)
    finally:
        kill(svc)
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 143, err[-3000:]
    # stopped during the warm-up, which had not ended (else this proves nothing)
    assert "stopping (SIGTERM) during the kernel warm-up: no link opened" in err, err[-3000:]
    assert "control kernels loaded in" not in err, err[-3000:]
    assert "stopped by SIGTERM before takeover" in out
    details = json.loads((run_dir / "details.json").read_text())
    assert details["stopped_by"] == "SIGTERM" and details["links"] == []  # none opened
    assert not (run_dir / "flight.tlog").exists()


@pytest.mark.skipif(not broker_up(), reason="needs the MQTT broker on 127.0.0.1:1883")
def test_an_agent_stops_on_sigterm_while_a_first_run_compiles_its_kernels(tmp_path):
    """The formation agent likewise (its warm-up runs before its link opens)."""
    port = free_port_block(1)
    cmd = agent_cmd(unchecked_mission(), 1, port, uuid.uuid4().hex)  # [python, -m, gcs, ...]
    agent = start(*cmd[1:], env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")})
    try:
        seen = wait_line(agent, "loading the compiled control kernels", 120)
        time.sleep(1.0)
        took, _, err = stop(agent, signal.SIGTERM, seen)
    finally:
        kill(agent)
    assert took < EXIT_BOUND, err[-3000:]
    assert "agent 1: stopped during the kernel warm-up" in err, err[-3000:]
    assert "control kernels (numba) loaded in" not in err, err[-3000:]


@pytest.mark.skipif(not broker_up(), reason="needs the MQTT broker on 127.0.0.1:1883")
def test_serve_with_mqtt_stops_on_sigterm_while_connecting(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir, "--mqtt", "mqtt://127.0.0.1:1883", "--fleet", uuid.uuid4().hex)
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        # the bridge connects after it has loaded its compiled text writers (seconds
        # under load, more on a cold numba cache): wait for it, not for a fixed time
        seen = wait_line(svc, "MQTT connected", 60)
        time.sleep(1.0)  # publishing
        took, out, err = stop(svc, signal.SIGTERM, seen)
    finally:
        kill(svc)
    assert "MQTT connected" in err
    assert "stopped by SIGTERM before takeover" in out
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 143, err[-3000:]
    assert_run_written(run_dir, "SIGTERM")


def test_serve_with_the_live_view_and_a_page_open_stops_on_sigterm(tmp_path):
    """--http: the view is a task of the service; an open event stream does not hold the
    exit up (the server closes within its own bound)."""
    import urllib.error
    import urllib.request

    base = free_port_block(6)
    run_dir = tmp_path / "run"
    port = ports.free_port_block(1, tcp=True)  # (tests/ports.py: no race with port 0)
    svc = serve(base, run_dir, "--http", f"127.0.0.1:{port}")
    stream = None
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        # the view binds its port a moment after the run directory is made (seconds, loaded)
        deadline = time.monotonic() + 60
        while stream is None:
            try:
                stream = urllib.request.urlopen(f"http://127.0.0.1:{port}/api/stream", timeout=30)
            except urllib.error.URLError:
                if time.monotonic() > deadline or svc.poll() is not None:
                    raise
                time.sleep(0.2)
        assert stream.readline() == b"event: hello\n"
        took, out, err = stop(svc, signal.SIGTERM)
    finally:
        kill(svc)
        if stream is not None:
            stream.close()
    assert f"live view: http://127.0.0.1:{port}/ (operator token in {run_dir}/http-token)" in out
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 143, err[-3000:]
    assert "stopped by SIGTERM before takeover" in out
    assert_run_written(run_dir, "SIGTERM")


def test_serve_with_the_broker_gone_stops_on_sigint(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    url = f"mqtt://127.0.0.1:{closed_tcp_port()}"
    svc = serve(base, run_dir, "--mqtt", url, "--fleet", uuid.uuid4().hex)
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        # one failed connect, logged as the backoff sleep begins (0.25-0.75 s): the
        # signal comes in that sleep or the next attempt
        seen = wait_line(svc, "MQTT link down", 60)
        took, out, err = stop(svc, signal.SIGINT, seen)
    finally:
        kill(svc)
    assert "MQTT link down" in err
    assert "stopped by SIGINT before takeover" in out
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 130, err[-3000:]
    assert_run_written(run_dir, "SIGINT")


@pytest.mark.slow
@pytest.mark.skipif(not broker_up(), reason="needs the MQTT broker on 127.0.0.1:1883")
def test_serve_with_mqtt_stops_on_sigterm_while_flying_and_holds_the_fleet(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir, "--mqtt", "mqtt://127.0.0.1:1883", "--fleet", uuid.uuid4().hex)
    vehicles = None
    try:
        vehicles = fleet_after(svc, base, run_dir)
        wait_flying(run_dir, svc)
        took, out, err = stop(svc, signal.SIGTERM)
    finally:
        kill(svc, vehicles)
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 143, err[-3000:]
    assert "stopped by SIGTERM at mission time" in out
    summary = assert_run_written(run_dir, "SIGTERM")
    assert summary["steps"] > 0
    assert holds_in_tlog(run_dir) == set(range(1, 7))


@pytest.mark.slow
def test_serve_stops_on_sigint_with_the_vehicles_gone(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir)
    vehicles = None
    try:
        vehicles = fleet_after(svc, base, run_dir)
        wait_flying(run_dir, svc)
        vehicles.kill()  # the fleet vanishes mid-flight (no HOLD can be acknowledged)
        vehicles.communicate()
        time.sleep(3.0)  # the links time out
        took, out, err = stop(svc, signal.SIGINT)
    finally:
        kill(svc, vehicles)
    assert took < EXIT_BOUND, err[-3000:]
    assert svc.returncode == 130, err[-3000:]
    assert "lost (no telemetry" in err
    assert "stopped by SIGINT at mission time" in out
    assert_run_written(run_dir, "SIGINT")


# -- gcs demo ----------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_stops_on_sigint_mid_flight_and_writes_its_run(tmp_path):
    vport, gport = free_port_block(6), free_port_block(6)
    out_dir = tmp_path / "demo"
    demo = start(
        "-m",
        "gcs",
        "demo",
        "--out",
        str(out_dir),
        "--vehicle-port",
        str(vport),
        "--gcs-port",
        str(gport),
        "--speed",
        "2",
        "--no-progress",
    )
    try:
        wait_flying(out_dir, demo)
        took, out, err = stop(demo, signal.SIGINT)
    finally:
        kill(demo)
    assert took < EXIT_BOUND, err[-3000:]
    assert demo.returncode == 130, err[-3000:]
    assert "stopped by SIGINT at mission time" in out
    assert_run_written(out_dir, "SIGINT")
    assert holds_in_tlog(out_dir) == set(range(1, 7))


# -- vehicle_sim -------------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_vehicle_sim_stops_on_the_first_signal_even_with_a_duration(sig):
    base = free_port_block(6)
    # --duration used to leave a sim-time wait behind that the stopped physics never
    # reached, so the fleet ignored every signal (issue 16)
    vehicles = fleet(base, "--duration", "600", "--log-level", "INFO")
    try:
        seen = wait_line(vehicles, "6 vehicles, target")
        time.sleep(1.0)
        took, _, err = stop(vehicles, sig, seen)
    finally:
        kill(vehicles)
    assert took < EXIT_BOUND, err[-3000:]
    assert vehicles.returncode == 0, err[-3000:]
    assert "stopped at sim t=" in err


def test_vehicle_sim_stops_on_sigint_after_a_service_has_gone(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir)
    vehicles = None
    try:
        vehicles = fleet_after(svc, base, run_dir, "--log-level", "INFO")
        wait_flying(run_dir, svc)
        stop(svc, signal.SIGINT)
        time.sleep(3.0)  # the fleet now sends into a closed port (ICMP errors)
        took, _, err = stop(vehicles, signal.SIGINT)
    finally:
        kill(svc, vehicles)
    assert took < EXIT_BOUND, err[-3000:]
    assert "stopped at sim t=" in err


def test_vehicle_sim_honours_duration():
    base = free_port_block(6)
    t0 = time.monotonic()
    vehicles = fleet(base, "--duration", "4", "--speed", "4", "--log-level", "INFO")
    try:
        _, err = vehicles.communicate(timeout=60)
    finally:
        kill(vehicles)
    assert vehicles.returncode == 0, err[-3000:]
    assert "reached --duration 4 s of sim time" in err
    assert time.monotonic() - t0 < 30


# -- the link emulator -------------------------------------------------------------------
def linkemu(*extra: str) -> subprocess.Popen:
    return start(
        "-m",
        "protocol.linkemu",
        "--links",
        "2",
        "--vehicle-port",
        "0",
        "--gcs-port",
        str(free_port_block(2)),
        "--delay-ms",
        "20",
        *extra,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_linkemu_stops_on_the_first_signal(sig):
    emu = linkemu("--duration", "600")
    try:
        seen = wait_line(emu, "linkemu ready")
        time.sleep(1.0)
        took, out, err = stop(emu, sig, seen)
    finally:
        kill(emu)
    assert took < EXIT_BOUND, err[-3000:]
    assert emu.returncode == 0, err[-3000:]
    assert "linkemu ready" in err
    assert "of sim time" in out  # the final statistics are printed on the way out


def test_linkemu_honours_duration():
    emu = linkemu("--duration", "2", "--speed", "2")
    try:
        out, err = emu.communicate(timeout=60)
    finally:
        kill(emu)
    assert emu.returncode == 0, err[-3000:]
    assert "of sim time" in out
