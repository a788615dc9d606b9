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
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from network_helpers import free_port_block
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "paper-section4.yaml"
EXIT_BOUND = 10.0
"""Seconds from the signal to the exit asserted (the 3 s goal holds on a quiet machine)."""
BROKER = ("127.0.0.1", 1883)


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


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_line(proc: subprocess.Popen, text: str, timeout: float = 60.0) -> str:
    """Read stderr until a line containing ``text`` (the process is then past its start-up:
    a signal during the imports would only meet Python's default handlers).

    Reads the raw descriptor: a buffered ``readline`` may pull the wanted line into
    Python's buffer together with the one before it, after which ``select`` on the
    descriptor never fires again for it."""
    import os
    import select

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
        str(MISSION),
        "--target",
        f"127.0.0.1:{base}",
        "--speed",
        "2",
        "--log-level",
        "WARNING",
        *extra,
    )


def serve(base: int, run_dir: Path, *extra: str) -> subprocess.Popen:
    return start(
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
        *extra,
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


@pytest.mark.skipif(not broker_up(), reason="needs the MQTT broker on 127.0.0.1:1883")
def test_serve_with_mqtt_stops_on_sigterm_while_connecting(tmp_path):
    base = free_port_block(6)
    run_dir = tmp_path / "run"
    svc = serve(base, run_dir, "--mqtt", "mqtt://127.0.0.1:1883", "--fleet", uuid.uuid4().hex)
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        time.sleep(2.0)  # connected and publishing
        took, out, err = stop(svc, signal.SIGTERM)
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
    import urllib.request

    base = free_port_block(6)
    run_dir = tmp_path / "run"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    svc = serve(base, run_dir, "--http", f"127.0.0.1:{port}")
    stream = None
    try:
        wait_for((run_dir / "flight.tlog").exists, 30, "started", svc)
        stream = urllib.request.urlopen(f"http://127.0.0.1:{port}/api/stream", timeout=30)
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
        time.sleep(2.0)  # at least one failed connect and a backoff sleep
        took, out, err = stop(svc, signal.SIGINT)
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
