"""The .tlog writer produces files pymavlink reads back message by message."""

import subprocess
import sys

from pymavlink import mavutil

from protocol.codec import Encoder
from protocol.messages import Heartbeat, LocalPositionNed
from protocol.tlog import TlogWriter, split_frames


def test_split_frames_handles_several_frames_and_garbage():
    enc = Encoder(3, 1)
    a = enc.encode(Heartbeat(type=2, autopilot=12))
    b = enc.encode(LocalPositionNed(time_boot_ms=10, x=1.5))
    frames = split_frames(b"\x00\x01" + a + b"zz" + b + a[:5])
    assert frames == [a, b]


def test_tlog_round_trip_with_pymavlink(tmp_path):
    path = tmp_path / "run.tlog"
    enc = Encoder(7, 1)
    with TlogWriter(path) as log:
        for k in range(5):
            dg = enc.encode(Heartbeat(type=2, autopilot=12)) + enc.encode(
                LocalPositionNed(time_boot_ms=10 * k, x=float(k))
            )
            log.write_datagram(dg, 1_700_000_000.0 + k)
    m = mavutil.mavlink_connection(str(path))
    got = []
    while (msg := m.recv_match()) is not None:
        got.append((msg.get_type(), msg.get_srcSystem(), getattr(msg, "x", None)))
    assert got.count(("HEARTBEAT", 7, None)) == 5
    assert [x for t, _, x in got if t == "LOCAL_POSITION_NED"] == [0.0, 1.0, 2.0, 3.0, 4.0]
    # and the stock command-line tool reads it
    dump = subprocess.run(
        [
            sys.executable,
            "-m",
            "pymavlink.tools.mavlogdump",
            "--types",
            "LOCAL_POSITION_NED",
            str(path),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert dump.stdout.count("LOCAL_POSITION_NED") == 5, dump.stderr
