"""A real MAVProxy (``mavproxy.py``) routing between the formation service and a fleet, and
pymavlink's log tools (``mavlogdump.py``, ``mavflightmodes.py``) reading the service's
flight.tlog and MAVProxy's own mav.tlog.

Three simulated vehicles (vehicle_sim, PX4 and ArduPlane personalities) send from one
socket to MAVProxy's master port; MAVProxy forwards to the service's one UDP port for the
fleet and the service's setpoints back (tests/mavproxy_helpers.py). Wall clock, 20 Hz:
what is asserted holds on a loaded machine (the fleet engages, its setpoints arrive
through MAVProxy, the formation error falls, every vehicle accepts HOLD/LOITER on stop).
"""

from __future__ import annotations

import csv
import re

import pytest
from mavproxy_helpers import (
    MAVFLIGHTMODES,
    MAVLOGDUMP,
    VEHICLES,
    Flight,
    fly_through_mavproxy,
    log_tool,
    need_mavproxy,
)
from pymavlink import mavutil

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

SYSIDS = set(range(1, VEHICLES + 1))
PLANE_COMMANDS = {43000, 43001, 43002}  # MAV_CMD_GUIDED_CHANGE_SPEED, _ALTITUDE, _HEADING
ENGAGED = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
DIALECT = {"px4": "px4", "ardupilot": "arduplane"}
HOLD = {"px4": (4.0, 3.0), "ardupilot": (12.0, None)}  # DO_SET_MODE param2, param3


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("mavproxy-flights")


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def flight(request, tmp_path_factory) -> Flight:
    need_mavproxy()
    return fly_through_mavproxy(tmp_path_factory.mktemp(request.param), request.param)


def _setpoints_by_vehicle(path, autopilot: str) -> dict[int, int]:
    """Setpoints (PX4 SET_POSITION_TARGET_LOCAL_NED, ArduPlane GUIDED_CHANGE_*) per target."""
    log = mavutil.mavlink_connection(str(path))
    out: dict[int, int] = {}
    kind = "SET_POSITION_TARGET_LOCAL_NED" if autopilot == "px4" else "COMMAND_INT"
    while (m := log.recv_match(type=kind)) is not None:
        if kind == "COMMAND_INT" and m.command not in PLANE_COMMANDS:
            continue
        if m.get_srcSystem() == 255:
            out[m.target_system] = out.get(m.target_system, 0) + 1
    return out


def _holds_accepted(path, autopilot: str) -> set[int]:
    """Vehicles that accepted the HOLD/LOITER DO_SET_MODE after their last engage."""
    p2, p3 = HOLD[autopilot]
    log = mavutil.mavlink_connection(str(path))
    pending: dict[int, bool] = {}
    accepted: set[int] = set()
    while (m := log.recv_match(type=["COMMAND_LONG", "COMMAND_ACK"])) is not None:
        if m.get_type() == "COMMAND_LONG" and m.command == 176 and m.get_srcSystem() == 255:
            hold = m.param2 == p2 and (p3 is None or m.param3 == p3)
            pending[m.target_system] = hold
            if not hold:
                accepted.discard(m.target_system)
        elif m.get_type() == "COMMAND_ACK" and m.command == 176 and m.result == 0:
            accepted |= {m.get_srcSystem()} if pending.get(m.get_srcSystem()) else set()
    return accepted


@SHARED_FIXTURE
def test_mavproxy_routes_the_fleet_and_the_service_flies_it(flight: Flight):
    assert flight.serve_rc == 143, flight.serve_err[-3000:]
    s = flight.summary
    # 6 s flown by progress.json; the summary's clock may read a tick less (5.9996 s seen)
    assert s["vehicles"] == VEHICLES and not s["diverged"] and s["sim_time_s"] >= 6.0 - 0.05
    links = flight.details["links"]
    assert [lk["dialect"] for lk in links] == [DIALECT[flight.autopilot]] * VEHICLES
    assert all(lk["position_samples"] > 60 for lk in links), links  # 20 Hz for >= 6 s
    # every vehicle's setpoints went through MAVProxy (its own log has them)
    through = _setpoints_by_vehicle(flight.mavproxy_tlog, flight.autopilot)
    assert set(through) == SYSIDS and min(through.values()) > 50, through
    # the fleet flies towards the formation (from about 36 m at the start)
    with (flight.run_dir / "timeseries.csv").open() as f:
        rows = list(csv.DictReader(f))
    first, last = (float(rows[k]["formation_error_m"]) for k in (0, -1))
    assert float(rows[-1]["t_s"]) >= 5.5 and last < 0.8 * first, (first, last)
    # HOLD (PX4) / LOITER (ArduPlane) on SIGTERM, accepted by every vehicle
    assert _holds_accepted(flight.tlog, flight.autopilot) == SYSIDS


def _dump(path, types: str) -> list[tuple[str, int, int, str]]:
    """(type, srcSystem, srcComponent, fields) per line of ``mavlogdump.py --show-source``."""
    out = []
    line_re = re.compile(r"^\S+ \S+: (\w+) \{(.*)\} srcSystem=(\d+) srcComponent=(\d+)$")
    for line in log_tool(MAVLOGDUMP, "--types", types, "--show-source", path).splitlines():
        m = line_re.match(line)
        if m:
            out.append((m[1], int(m[3]), int(m[4]), m[2]))
    return out


def _modes(path) -> set[str]:
    text = log_tool(MAVFLIGHTMODES, path)
    table = text.split("Time per mode:")[1]
    return {ln.split()[0] for ln in table.splitlines() if ln.strip()}


@SHARED_FIXTURE
def test_mavproxy_log_tools_read_the_service_tlog(flight: Flight):
    kinds = "HEARTBEAT,LOCAL_POSITION_NED,SET_POSITION_TARGET_LOCAL_NED,COMMAND_INT,COMMAND_ACK"
    rows = _dump(flight.tlog, kinds)
    got = {(t, src, comp) for t, src, comp, _ in rows}
    # received: each vehicle's heartbeat and position stream
    for k in SYSIDS:
        assert ("HEARTBEAT", k, 1) in got and ("LOCAL_POSITION_NED", k, 1) in got, k
    # sent: the service's GCS heartbeat and its setpoints in the vehicles' dialect
    assert ("HEARTBEAT", 255, 190) in got
    sent = [
        f
        for t, src, _, f in rows
        if src == 255 and t in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT")
    ]
    targets = {int(re.search(r"target_system : (\d+)", f)[1]) for f in sent}
    assert targets == SYSIDS
    if flight.autopilot == "px4":
        # velocity + altitude (0xDE3), or velocity + climb rate (0xDC7, gcs.core.climbrate)
        masks = {int(re.search(r"type_mask : (\d+)", f)[1]) for f in sent}
        assert masks and masks <= {0xDE3, 0xDC7}, masks
    else:
        cmds = {int(re.search(r"command : (\d+)", f)[1]) for f in sent}
        assert cmds == PLANE_COMMANDS
    # the same setpoints in MAVProxy's own log: it forwarded what the service sent
    n_service = len(sent)
    n_mavproxy = sum(_setpoints_by_vehicle(flight.mavproxy_tlog, flight.autopilot).values())
    assert 0.5 * n_service <= n_mavproxy <= n_service, (n_service, n_mavproxy)
    # the modes: engaged in the service's log; MAVProxy's log goes on to the loiter
    assert ENGAGED[flight.autopilot] in _modes(flight.tlog)
    assert {ENGAGED[flight.autopilot], "LOITER"} <= _modes(flight.mavproxy_tlog)
