"""A mixed PX4 + ArduPilot fleet flies one formation through the service (real UDP on
loopback, lockstep, no emulator): each vehicle in its own dialect, detected from its
HEARTBEAT, and the result is the offline simulator's.

The mission starts near its formation (``near_formation``): from Table 1's start the law
asks for speed references up to ~1300 m/s in its first seconds, which ArduPlane refuses
above AIRSPEED_MAX (at most 1000 m/s here) where PX4 and the offline plant take them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from network_helpers import near_formation, run, section4

from gcs.core.scenario import with_overrides
from gcs.offline import simulate
from gcs.service.service import controller_options

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

# the plant the offline simulator flies: no setpoint clamp, and an airspeed band wide
# enough for ArduPlane to take every speed the law asks for
EXACT = {"SIM_CLAMP_SP": 0, "SIM_V_MIN": 0.0, "SIM_V_MAX": 1000.0}


@pytest.mark.parametrize("profile", ["fixed-wing", "multicopter"])
def test_a_mixed_fleet_in_lockstep_matches_the_offline_simulator(profile):
    sc = replace(with_overrides(near_formation(section4()), duration=8.0), profile=profile)
    res, _ = run(sc, emulate=False, fleet_params=EXACT, autopilot="mixed")
    assert res.extra["lockstep_waits_expired"] == 0 and res.extra["fleet_lockstep_timeouts"] == 0
    takeover = np.array(res.extra["takeover_state"])
    off = simulate(replace(sc, initial_state=takeover), **controller_options(lockstep=True))
    keep = res.times >= 0
    gap = np.abs(
        res.formation_error[keep] - np.interp(res.times[keep], off.times, off.formation_error)
    )
    assert res.times[keep][-1] > 7.9
    assert gap.max() < 1e-3, gap.max()
    # every ArduPlane reference command was accepted once the vehicle was in GUIDED
    acks = [lk.get("reference_acks") for lk in res.extra["links"]]
    if profile == "fixed-wing":
        planes = acks[1::2]
        assert all(a["accepted"] > 3 * 700 for a in planes), planes
        assert all(set(a["refused"]) <= {4} for a in planes), planes  # FAILED before GUIDED
    assert res.summary()["skipped_ticks"] == 0
