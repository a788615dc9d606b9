"""The offline model of the MAVLink path (gcs.core.wire) against the real codec, and the
offline simulator's wire and past options."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gcs.core.history import History
from gcs.core.scenario import with_overrides
from gcs.core.wire import MavlinkWire
from gcs.mission import load_mission
from gcs.offline import simulate
from protocol.codec import Decoder, encode
from protocol.enums import MavFrame
from protocol.messages import LocalPositionNed, SetPositionTargetLocalNed

MISSIONS = __import__("pathlib").Path(__file__).resolve().parents[1] / "missions"

finite = st.floats(-5000.0, 5000.0, allow_nan=False, width=64)


def _roundtrip(msg):
    (out,) = Decoder().decode(encode(msg, system=1, component=1))
    return out


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (2, 6), elements=finite), arrays(np.float64, (2, 3), elements=finite))
def test_observe_is_what_local_position_ned_carries(state, home):
    """The vehicle sends p − home and v as float32 NED; the service adds its home back."""
    wire = MavlinkWire(home)
    seen = wire.observe(state)
    for k in range(2):
        d = state[k, :3] - home[k]
        m = _roundtrip(
            LocalPositionNed(0, d[1], d[0], -d[2], state[k, 4], state[k, 3], -state[k, 5])
        )
        got = np.array([home[k, 0] + m.y, home[k, 1] + m.x, home[k, 2] - m.z, m.vy, m.vx, -m.vz])
        np.testing.assert_array_equal(seen[k], got)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (2, 3), elements=finite), arrays(np.float64, (2, 3), elements=finite))
def test_command_is_what_a_velocity_altitude_setpoint_carries(refs, home):
    """vx, vy float32; z = f32(home_up − z_c), flown as home_up − z."""
    wire = MavlinkWire(home)
    flown = wire.command(refs)
    for k in range(2):
        sp = SetPositionTargetLocalNed(
            0, 1, 1, MavFrame.LOCAL_NED, 0xDE3, z=home[k, 2] - refs[k, 2]
        )
        m = _roundtrip(replace(sp, vx=refs[k, 1], vy=refs[k, 0]))
        np.testing.assert_array_equal(flown[k], [m.vy, m.vx, home[k, 2] - m.z])


def test_a_wire_needs_finite_homes_for_every_vehicle():
    with pytest.raises(ValueError):
        MavlinkWire(np.full((2, 3), np.nan))
    sc = with_overrides(load_mission(MISSIONS / "paper-section4.yaml"), duration=0.1)
    with pytest.raises(ValueError):
        simulate(sc, wire=MavlinkWire(np.zeros((2, 3))))
    with pytest.raises(ValueError):
        simulate(sc, wire=MavlinkWire(np.zeros((sc.n, 3))), climb_rate=True)


def test_history_reads_the_given_past_then_straight_lines_back_from_its_oldest():
    init = np.array([[0.0, 0, 0, 1, 0, 0]])
    past = np.array([[[-0.5, 0, 0, 2, 0, 0]], [[-0.2, 0, 0, 1.5, 0, 0]]])  # steps -2, -1
    h = History(init, 0.1, 1.0, past)
    np.testing.assert_array_equal(h.read(np.array([0.1]), np.array([0]))[0], past[1, 0])
    np.testing.assert_array_equal(h.read(np.array([0.2]), np.array([0]))[0], past[0, 0])
    # older: straight from step -2 at its own velocity
    np.testing.assert_allclose(h.read(np.array([0.5]), np.array([0]))[0], [-1.1, 0, 0, 2, 0, 0])
    # without a past: the initial function of docs/paper.md S7, as before
    plain = History(init, 0.1, 1.0)
    np.testing.assert_allclose(plain.read(np.array([0.5]), np.array([0]))[0], [-0.5, 0, 0, 1, 0, 0])
    with pytest.raises(ValueError):
        History(init, 0.1, 1.0, np.full((1, 1, 6), np.nan))


def test_the_wire_changes_the_offline_flight_by_the_float32_resolution_only():
    """The quantised run stays within a few float32 steps of the exact one (the law is
    stable), is not the exact one, and reports telemetry: its recorded states are
    what LOCAL_POSITION_NED carries."""
    sc = with_overrides(load_mission(MISSIONS / "paper-section4.yaml"), duration=5.0)
    homes = np.array(sc.initial_state)[:, :3] * [1, 1, 0] + 0.003
    exact = simulate(sc)
    wired = simulate(sc, wire=MavlinkWire(homes))
    gap = np.abs(exact.formation_error - wired.formation_error).max()
    reach = float(np.abs(exact.record_states[:, :, :3]).max()) + 200.0
    assert 0 < gap < 8 * np.finfo(np.float32).eps * reach
    wire = MavlinkWire(homes)
    for seen in wired.record_states:  # telemetry: observing it again changes nothing
        np.testing.assert_array_equal(wire.observe(seen), seen)
    assert not np.array_equal(wired.record_states, exact.record_states)
    plant = np.array(wired.extra["plant_final_state"])
    assert np.abs(plant - wired.final_state).max() < 4 * np.finfo(np.float32).eps * reach
    assert wired.violations.counts == exact.violations.counts
    # a past equal to the straight line changes nothing
    s0 = np.array(sc.initial_state)
    line = np.stack([np.c_[s0[:, :3] - b * sc.dt * s0[:, 3:], s0[:, 3:]] for b in (3, 2, 1)])
    same = simulate(replace(sc, initial_state=s0), past=line)
    np.testing.assert_allclose(same.formation_error, exact.formation_error, atol=1e-9)
