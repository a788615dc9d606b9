"""A real MAVProxy between the formation service and a simulated fleet, for tests/test_mavproxy.py.

The wiring is the one a user has with a telemetry radio or a SITL behind MAVProxy:

    vehicle_sim --target udpout://127.0.0.1:M      (the whole fleet from one socket)
    mavproxy.py --master udpin:127.0.0.1:M --out udpout:127.0.0.1:S
    gcs serve   --vehicles udpin://127.0.0.1:S     (one port, demultiplexed by system id)

MAVProxy runs headless (``--daemon --non-interactive``), loads no modules
(``--default-modules=``: routing is in its core), asks for no stream rates
(``--streamrate=-1``: the service asks for what it needs) and keeps its state (its own
``mav.tlog``) in the test's directory (``--state-basedir``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from network_helpers import free_port_block, near_formation, section4
from process_helpers import ROOT, kill, start, stop, wait_for

from gcs.mission.synthetic import to_mission_yaml

BIN = Path(sys.executable).parent
MAVPROXY = BIN / "mavproxy.py"
MAVLOGDUMP = BIN / "mavlogdump.py"
MAVFLIGHTMODES = BIN / "mavflightmodes.py"

VEHICLES = 3
DT = 0.05
"""20 Hz control (and position stream): 3 vehicles x 20 Hz each way is well inside what
a Python MAVProxy forwards on a loaded machine without dropping datagrams (at the paper's
100 Hz x 6 vehicles it loses about 30 % of them, which stalls a lockstep fleet)."""


def need_mavproxy() -> None:
    if not MAVPROXY.exists():
        pytest.skip("MAVProxy is not installed (make .venv/.installed-test installs it)")


def small_mission(path: Path) -> Path:
    """The paper's mission, its first three vehicles started near the arrowhead, at 20 Hz."""
    doc = yaml.safe_load(to_mission_yaml(near_formation(section4()), rows=range(VEHICLES)))
    doc["simulation"]["dt"] = DT
    # G3's edges all leave the first three vehicles: give it one of G2's
    doc["topologies"]["G3"]["edges"] = [[2, 3, "tau3"]]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@dataclass
class Flight:
    autopilot: str
    run_dir: Path
    state_dir: Path
    serve_rc: int
    serve_err: str
    summary: dict
    details: dict

    @property
    def tlog(self) -> Path:
        return self.run_dir / "flight.tlog"

    @property
    def mavproxy_tlog(self) -> Path:
        return self.state_dir / "mav.tlog"


def mavproxy(master: int, out: int, state_dir: Path) -> subprocess.Popen:
    state_dir.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [
            sys.executable,
            str(MAVPROXY),
            f"--master=udpin:127.0.0.1:{master}",
            f"--out=udpout:127.0.0.1:{out}",
            "--daemon",
            "--non-interactive",
            "--default-modules=",
            "--streamrate=-1",
            f"--state-basedir={state_dir}",
        ],
        cwd=state_dir,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def progress_time(run_dir: Path) -> float:
    try:
        return float(json.loads((run_dir / "progress.json").read_text())["mission_time_s"])
    except (OSError, ValueError, KeyError):
        return -1.0


def fly_through_mavproxy(tmp: Path, autopilot: str, mission_time: float = 6.0) -> Flight:
    """Service, MAVProxy and fleet as three processes; SIGTERM to the service once the
    fleet has flown ``mission_time`` mission seconds on the wall clock (real time: lockstep
    does not survive a router that drops a datagram now and then, each loss stalls it for
    the lockstep timeout); the service commands HOLD/LOITER."""
    mission = small_mission(tmp / "mission.yaml")
    run_dir, state_dir = tmp / "run", tmp / "mavproxy"
    ports = free_port_block(2)
    svc_port, mp_port = ports, ports + 1
    svc = mp = fleet = None
    try:
        svc = start(
            "-m", "gcs", "serve", "--mission", str(mission),
            "--vehicles", f"udpin://127.0.0.1:{svc_port}",
            "--forever", "--connect-timeout", "240",
            "--run-dir", str(run_dir),
        )  # fmt: skip
        wait_for((run_dir / "flight.tlog").exists, 90, "started", svc)
        mp = mavproxy(mp_port, svc_port, state_dir)
        time.sleep(1.0)
        fleet = start(
            "-m", "vehicle_sim", "--mission", str(mission), "--autopilot", autopilot,
            "--target", f"udpout://127.0.0.1:{mp_port}", "--log-level", "WARNING",
        )  # fmt: skip
        wait_for(lambda: progress_time(run_dir) >= mission_time, 400, "flown", svc)
        _, _, err = stop(svc, signal.SIGTERM)
        rc = svc.returncode
        summary = json.loads((run_dir / "summary.json").read_text())
        details = json.loads((run_dir / "details.json").read_text())
        time.sleep(2.5)  # MAVProxy logs the vehicles' HOLD/LOITER heartbeats (1 Hz)
    finally:
        kill(svc)
        for p in (fleet, mp):  # MAVProxy and the fleet stop on SIGTERM; kill if they don't
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.communicate(timeout=20)
                except subprocess.TimeoutExpired:
                    kill(p)
    return Flight(autopilot, run_dir, state_dir, rc, err, summary, details)


def log_tool(tool: Path, *args: str | Path, timeout: float = 180) -> str:
    """Run one of pymavlink's log tools as a user does; its stdout."""
    out = subprocess.run(
        [sys.executable, str(tool), *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout
