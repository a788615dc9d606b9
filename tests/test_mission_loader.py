"""The mission loader: shipped missions compile to the expected Scenario; every kind of bad
input is reported as ``file:line: key.path: message`` with the right line and key path.

Bad missions are small text edits of ``missions/paper-section4.yaml``; the expected line is
computed from the edited text, so the tests survive edits to the shipped file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fcbase.delays import derive_seed
from fcbase.errors import FormationError
from fcbase.units import G0, Dimension, QuantityError, parse_quantity
from gcs.core.scenario import Scenario
from gcs.mission import MissionError, load_mission, load_mission_text

MISSIONS = Path(__file__).resolve().parent.parent / "missions"
SECTION4 = MISSIONS / "paper-section4.yaml"
RECONFIGURE = MISSIONS / "paper-reconfigure.yaml"
GOOD = SECTION4.read_text(encoding="utf-8")
TOP_KEYS = (
    "name, description, fleet, formations, initial_formation, reference, gains, autopilot, "
    "limits, pinning, topologies, switching, delays, events, simulation, mode, projection, seed, "
    "safety"
)


def line_of(text: str, needle: str) -> int:
    """1-based line on which ``needle`` starts (it must occur exactly once)."""
    assert text.count(needle) == 1, needle
    return text[: text.index(needle)].count("\n") + 1


def edit(tmp_path: Path, old: str, new: str) -> tuple[str, str]:
    """Write GOOD with ``old`` (which must occur once) replaced; returns (path, text)."""
    assert GOOD.count(old) == 1, old
    text = GOOD.replace(old, new)
    path = tmp_path / "bad.yaml"
    path.write_text(text, encoding="utf-8")
    return str(path), text


def issues_of(path: str) -> tuple[str, ...]:
    with pytest.raises(MissionError) as info:
        load_mission(path)
    return info.value.issues


# --- the shipped missions ----------------------------------------------------------------


@pytest.fixture(scope="module")
def section4() -> Scenario:
    return load_mission(SECTION4)


def test_section4_fleet_and_initial_state(section4: Scenario) -> None:
    assert section4.name == "paper-section4"
    assert section4.source == str(SECTION4)
    assert section4.n == 6
    assert section4.vehicle_ids == (1, 2, 3, 4, 5, 6)
    assert section4.profile == "fixed-wing"
    c, s = math.cos(math.radians(36)), math.sin(math.radians(36))
    np.testing.assert_allclose(section4.initial_state[0], [20, 66, 50, 15 * c, 15 * s, 4])
    np.testing.assert_allclose(
        section4.initial_state[3],
        [90, 56, 330, 75 * math.cos(math.radians(-45)), 75 * math.sin(math.radians(-45)), 1],
    )
    assert section4.initial_state.shape == (6, 6)
    assert not section4.initial_state.flags.writeable


def test_section4_limits_gains_reference(section4: Scenario) -> None:
    lim = section4.limits
    assert (lim.v_min, lim.v_max) == (10.0, 600.0)
    assert lim.a_min == pytest.approx(-49.05) and lim.a_max == pytest.approx(49.05)
    assert lim.a_max == 5 * G0
    assert (lim.omega_min, lim.omega_max) == pytest.approx((-math.pi / 2, math.pi / 2))
    assert (lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max) == (-30, 30, -5, 5)
    assert (section4.gains.k1, section4.gains.k2, section4.gains.k3) == (0.6, 1.1, 0.66)
    assert section4.gains.velocity_gain == "2/k2" and section4.gains.alpha == 1.0
    assert (section4.autopilot.tau_v, section4.autopilot.tau_z) == (10.0, 0.3)
    assert section4.pinning == "altitude" and section4.mode == "corrected"
    assert section4.projection is None and section4.seed == 0
    assert (section4.duration, section4.dt) == (150.0, 0.01)
    (phase,) = section4.phases
    assert phase.start == 0.0 and phase.formation == "arrowhead"
    assert phase.reference.velocity == (50.0, 0.0, 0.0) and phase.reference.altitude == 300.0
    assert phase.switching.sequence == ("G1", "G2", "G3") and phase.switching.dwell == 0.5
    assert not phase.switching.union
    np.testing.assert_array_equal(
        section4.formations["arrowhead"],
        [[0, 0, 0], [-40, 40, 0], [-80, 80, 0], [-80, 0, 0], [-80, -80, 0], [-40, -40, 0]],
    )


def test_section4_topologies_and_delays(section4: Scenario) -> None:
    names = [c.name for c in section4.delay_classes]
    assert names == ["self", "tau2", "tau3"]
    assert section4.self_delay == 0
    own = section4.delay_classes[0]
    assert (own.model, own.bound, own.frequency, own.phase) == ("sinusoid", 0.01, 1.0, 0.0)
    assert section4.delay_classes[1].derivative_bound == pytest.approx(math.pi * 0.07 * 0.7)
    assert section4.topologies["G1"].edges == ((1, 0), (0, 1), (4, 3), (3, 4))
    assert section4.topologies["G3"].edges == ((2, 3), (5, 0))
    assert section4.links[1, 0] == 1  # vehicle 2 -> vehicle 1: tau2 (1 hears 2)
    assert section4.links[0, 1] == 2  # vehicle 1 -> vehicle 2: tau3
    assert section4.links[5, 0] == 2  # vehicle 6 -> vehicle 1 (G3): tau3
    assert len(section4.links) == 10


def test_reconfigure_phases() -> None:
    sc = load_mission(RECONFIGURE)
    assert sc.name == "paper-reconfigure" and sc.duration == 200.0
    first, second = sc.phases
    assert (first.start, first.formation) == (0.0, "arrowhead")
    assert first.reference.velocity == (50.0, 0.0, 0.0)
    assert (second.start, second.formation) == (75.0, "line-abreast")
    assert second.reference.velocity == (60.0, 0.0, 0.0) and second.reference.altitude == 300.0
    assert second.switching == first.switching
    assert sc.phase_at(74.99) is first and sc.phase_at(75.0) is second
    line = sc.formations["line-abreast"]
    assert line.shape == (6, 3)
    assert not np.allclose(line, sc.formations["arrowhead"])
    np.testing.assert_array_equal(line[:, 0], 0.0)
    assert sorted(line[:, 2]) == [-20, 0, 0, 0, 0, 20]


def test_load_mission_text_and_events_carry_forward() -> None:
    text = GOOD.replace(
        "simulation:",
        "events:\n"
        "  - {at: 10, reference: {heading_deg: 90}}\n"
        "  - {at: 20, switching: {sequence: [G1, G2, G3], union: true}}\n"
        "  - {at: 30, reference: {altitude: 1000 ft}, switching: {dwell: 1 s}}\n"
        "simulation:",
    )
    sc = load_mission_text(text)
    assert sc.source == "<string>"
    p0, p1, p2, p3 = sc.phases
    assert [p.start for p in sc.phases] == [0.0, 10.0, 20.0, 30.0]
    assert p1.reference.velocity == pytest.approx((0.0, 50.0, 0.0))
    assert p1.switching == p0.switching
    assert p2.switching.sequence == ("G1", "G2", "G3")
    assert (p2.switching.dwell, p2.switching.union) == (0.5, True)
    assert p2.reference == p1.reference
    assert p3.reference.altitude == pytest.approx(304.8)
    assert p3.reference.velocity == p1.reference.velocity
    assert (p3.switching.sequence, p3.switching.dwell, p3.switching.union) == (
        ("G1", "G2", "G3"),
        1.0,
        True,
    )
    assert {p.formation for p in sc.phases} == {"arrowhead"}


def test_defaults_multicopter_partial_limits_and_delay_models() -> None:
    text = (
        GOOD.replace("profile: fixed-wing", "profile: multicopter")
        .replace("  speed: [10, 600]               # m/s\n", "")
        .replace("  accel: [-5 g, 5 g]             # tangential acceleration (Eq. 6 v-dot)\n", "")
        .replace("  heading_rate: [-90 deg/s, 90 deg/s]   # +-pi/2 rad/s\n", "")
        .replace("climb_rate: [-30, 30]", "climb_rate: [-2, 4]")
        .replace(
            "    tau3: {model: sinusoid, bound: 0.08, frequency: 0.5, phase: 2.0}",
            "    tau3: {model: random, bound: 80 ms}\n    tau4: {model: constant, value: 0.05}\n"
            "  default: tau4",
        )
        .replace("[[3, 4, tau3], [6, 1, tau3]]", "[[3, 4], [6, 1, tau3]]")
        .replace("name: paper-section4", "name: multi\nseed: 7\nmode: paper\nprojection: off")
    )
    sc = load_mission_text(text, "multi.yaml")
    lim = sc.limits
    assert (lim.v_min, lim.v_max, lim.a_min, lim.a_max) == (0.0, 15.0, -5.0, 5.0)
    assert (lim.omega_min, lim.omega_max) == (-math.inf, math.inf)
    assert (lim.zdot_min, lim.zdot_max) == (-2.0, 4.0)
    assert (lim.zddot_min, lim.zddot_max) == (-5.0, 5.0)
    rnd, const = sc.delay_classes[2], sc.delay_classes[3]
    # no seed of its own: one derived from the mission's seed and the class's position
    assert (rnd.name, rnd.model, rnd.bound, rnd.knot_spacing, rnd.seed) == (
        "tau3",
        "random",
        0.08,
        0.1,
        derive_seed(7, 2),
    )
    assert rnd.derivative_bound == pytest.approx(0.8)
    assert (const.name, const.model, const.bound, const.derivative_bound) == (
        "tau4",
        "constant",
        0.05,
        0.0,
    )
    assert sc.links[2, 3] == 3  # edge [3, 4] takes delays.default
    assert (sc.seed, sc.mode, sc.projection) == (7, "paper", "off")


def test_mission_error_is_a_value_error() -> None:
    assert issubclass(MissionError, FormationError)
    assert issubclass(MissionError, ValueError)


# --- one test per kind of bad input --------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    path = str(tmp_path / "nope.yaml")
    assert issues_of(path) == (f"{path}:0: (file): cannot read: No such file or directory",)


def test_unknown_top_level_key(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "pinning: altitude", "pinning: altitude\ncolour: red")
    line = line_of(text, "colour:")
    assert issues_of(path) == (
        f"{path}:{line}: colour: unknown key 'colour' (expected one of: {TOP_KEYS})",
    )


def test_unknown_nested_key_suggests_the_right_one(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  dwell: 0.5 ", "  dwel: 0.5 ")
    line = line_of(text, "dwel:")
    assert issues_of(path) == (
        f"{path}:{line}: switching.dwel: unknown key 'dwel' "
        "(did you mean 'dwell'? expected one of: sequence, dwell, union)",
    )


def test_unknown_key_in_a_delay_process(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "frequency: 1.0, phase: 0.0}", "frequency: 1.0, phas: 0.0}")
    line = line_of(text, "phas:")
    assert issues_of(path) == (
        f"{path}:{line}: delays.self.phas: unknown key 'phas' "
        "(did you mean 'phase'? expected one of: model, bound, frequency, phase)",
    )


def test_wrong_type(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "{k1: 0.6,", '{k1: "0.6",')
    assert issues_of(path) == (
        f"{path}:{line_of(text, 'gains:')}: gains.k1: expected a number, got '0.6'",
    )


def test_wrong_type_of_a_section(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "pinning: altitude", "pinning: [altitude]")
    line = line_of(text, "pinning:")
    assert issues_of(path) == (
        f"{path}:{line}: pinning: expected 'altitude', 'all' or 'none', got ['altitude']",
    )


def test_missing_required_key_points_at_the_parent(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  altitude: 300\n", "")
    line = line_of(text, "reference:")
    assert issues_of(path) == (
        f"{path}:{line}: reference.altitude: missing required key 'altitude'",
    )


def test_vehicle_not_in_fleet_in_an_edge(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "[5, 6, tau3]]", "[5, 7, tau3]]")
    line = line_of(text, "[5, 7, tau3]")
    assert issues_of(path) == (
        f"{path}:{line}: topologies.G2.edges[3]: vehicle 7 is not in the fleet",
    )


def test_duplicate_vehicle_id(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "{id: 3,", "{id: 2,")
    line = line_of(text, "{id: 2, position: [10")
    issues = issues_of(path)
    assert issues[0] == (
        f"{path}:{line}: fleet.vehicles[2].id: duplicate vehicle id 2 (also fleet.vehicles[1])"
    )
    # Vehicle 3 is now absent, so its formation offset and edges are reported as well.
    assert (
        f"{path}:{line_of(text, '    3: [')}: formations.arrowhead.3: vehicle 3 is not in the fleet"
        in issues
    )


def test_missing_formation_offset(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "    4: [-80, 0, 0]\n", "")
    line = line_of(text, "  arrowhead:")
    assert issues_of(path) == (f"{path}:{line}: formations.arrowhead: no offset for vehicle(s) 4",)


def test_non_positive_gain(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "k2: 1.1,", "k2: 0,")
    assert issues_of(path) == (
        f"{path}:{line_of(text, 'gains:')}: gains.k2: must be >= 0.001, got 0",
    )


def test_non_positive_time_with_unit(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "tau_z: 0.3,", "tau_z: -300 ms,")
    assert issues_of(path) == (
        f"{path}:{line_of(text, 'autopilot:')}: autopilot.tau_z: must be > 0, got '-300 ms'",
    )


def test_inconsistent_limits(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "speed: [10, 600]", "speed: [600, 10]")
    line = line_of(text, "speed: [600, 10]")
    assert issues_of(path) == (
        f"{path}:{line}: limits.speed: inconsistent limits: min 600 m/s is not below max 10 m/s",
    )


def test_limit_must_contain_zero(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "accel: [-5 g, 5 g]", "accel: [1 g, 5 g]")
    line = line_of(text, "  accel:")
    assert issues_of(path) == (
        f"{path}:{line}: limits.accel: must contain 0 (min < 0 < max), got [9.81, 49.05] m/s^2",
    )


def test_wrong_unit_for_a_speed(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "speed: [10, 600]", "speed: [10 g, 600]")
    line = line_of(text, "speed: [10 g")
    assert issues_of(path) == (
        f"{path}:{line}: limits.speed[0]: '10 g' is an acceleration, but this key expects "
        "a speed (units: m/s, km/h, kn)",
    )


def test_unknown_unit(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "accel: [-5 g, 5 g]", "accel: [-5 g, 5 gees]")
    line = line_of(text, "  accel:")
    assert issues_of(path) == (
        f"{path}:{line}: limits.accel[1]: unknown unit 'gees' in '5 gees'; "
        "for an acceleration use one of m/s^2, m/s2, g",
    )


def test_assumption_1_violation(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "bound: 0.07, frequency: 0.7", "bound: 0.07, frequency: 5.0")
    line = line_of(text, "tau2: {model")
    assert issues_of(path) == (
        f"{path}:{line}: delays.links.tau2: derivative bound d = 1.10 >= 1 "
        "breaks Assumption 1 (tau-dot <= d < 1)",
    )


def test_unknown_topology_in_switching(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "sequence: [G1, G2, G3]", "sequence: [G1, G4, G3]")
    line = line_of(text, "sequence:")
    assert issues_of(path) == (
        f"{path}:{line}: switching.sequence[1]: unknown topology 'G4' (defined: G1, G2, G3)",
    )


def test_unknown_delay_class(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "[6, 1, tau3]", "[6, 1, tau9]")
    line = line_of(text, "[6, 1, tau9]")
    assert issues_of(path) == (
        f"{path}:{line}: topologies.G3.edges[1]: unknown delay class 'tau9' (defined: tau2, tau3)",
    )


def test_edge_without_class_needs_a_default(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "[6, 1, tau3]", "[6, 1]")
    line = line_of(text, "[6, 1]")
    assert issues_of(path) == (
        f"{path}:{line}: topologies.G3.edges[1]: edge 6 -> 1 names no delay class and "
        "delays.default is unset",
    )


def test_one_link_one_delay_class(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "[3, 4, tau3]", "[2, 1, tau3]")
    line = line_of(text, "[2, 1, tau3]")
    assert issues_of(path) == (
        f"{path}:{line}: topologies.G3.edges[0]: link 2 -> 1 has delay class 'tau3' here "
        "but 'tau2' in topologies.G1.edges[0]; a link has one delay process",
    )


def test_self_loop_and_duplicate_edge(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "[[3, 4, tau3], [6, 1, tau3]]", "[[3, 4, tau3], [3, 4], [6, 6]]")
    line = line_of(text, "[[3, 4, tau3]")
    assert issues_of(path) == (
        f"{path}:{line}: topologies.G3.edges[1]: duplicate edge 3 -> 4 (also edges[0])",
        f"{path}:{line}: topologies.G3.edges[2]: self-loop 6 -> 6 "
        "(a vehicle's own delay is delays.self)",
    )


def test_duplicate_yaml_key(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  dwell: 0.5 ", "  dwell: 0.5\n  dwell: 0.7 ")
    first, second = line_of(text, "dwell: 0.5"), line_of(text, "dwell: 0.7")
    assert issues_of(path) == (
        f"{path}:{second}: switching.dwell: duplicate key 'dwell' (first given on line {first})",
    )


def test_yaml_syntax_error(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  dwell: 0.5 ", "  dwell: 0.5: 3 ")
    line = line_of(text, "dwell: 0.5: 3")
    assert issues_of(path) == (
        f"{path}:{line}: (syntax): YAML syntax error: mapping values are not allowed here",
    )


def test_events_out_of_order_and_past_the_end(tmp_path: Path) -> None:
    events = (
        "events:\n"
        "  - {at: 60, formation: arrowhead}\n"
        "  - {at: 50, reference: {speed: 60}}\n"
        "  - {at: 150, formation: vee}\n"
        "simulation:"
    )
    path, text = edit(tmp_path, "simulation:", events)
    second, third = line_of(text, "{at: 50"), line_of(text, "{at: 150")
    assert issues_of(path) == (
        f"{path}:{second}: events[1].at: events must be in increasing time order: "
        "50 s is not after 60 s (events[0].at)",
        f"{path}:{third}: events[2].at: at 150 s is not before the end of the simulation "
        "(simulation.duration = 150 s)",
        f"{path}:{third}: events[2].formation: unknown formation 'vee' (defined: arrowhead)",
    )


def test_empty_event(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "simulation:", "events:\n  - {at: 10}\nsimulation:")
    line = line_of(text, "{at: 10}")
    assert issues_of(path) == (
        f"{path}:{line}: events[0]: an event must change formation, reference or switching",
    )


def test_dwell_shorter_than_dt(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  dwell: 0.5 ", "  dwell: 5 ms ")
    line = line_of(text, "dwell:")
    assert issues_of(path) == (
        f"{path}:{line}: switching.dwell: dwell 0.005 s is shorter than the controller period "
        "simulation.dt = 0.01 s",
    )


def test_several_errors_reported_together_in_line_order(tmp_path: Path) -> None:
    text = (
        GOOD.replace("speed: 35,", "speed: -35,")
        .replace("k1: 0.6,", "k1: 0.6, k4: 1,")
        .replace("speed: [10, 600]", "speed: [10 g, 600]")
        .replace("dt: 0.01 ", "dt: fast ")
        .replace("[5, 6, tau3]]", "[5, 7, tau3]]")  # cross-reference: not reported yet
    )
    path = tmp_path / "many.yaml"
    path.write_text(text, encoding="utf-8")
    assert issues_of(str(path)) == (
        f"{path}:{line_of(text, 'speed: -35')}: fleet.vehicles[1].speed: must be >= 0, got -35",
        f"{path}:{line_of(text, 'gains:')}: gains.k4: unknown key 'k4' "
        "(expected one of: k1, k2, k3, velocity_gain, alpha)",
        f"{path}:{line_of(text, 'speed: [10 g')}: limits.speed[0]: '10 g' is an acceleration, "
        "but this key expects a speed (units: m/s, km/h, kn)",
        f"{path}:{line_of(text, 'dt: fast')}: simulation.dt: expected a time: a number in s "
        "or '<number> <unit>' with unit one of s, ms (got 'fast')",
    )


def test_several_cross_reference_errors_reported_together(tmp_path: Path) -> None:
    text = GOOD.replace("[5, 6, tau3]]", "[5, 7, tau3]]").replace("[G1, G2, G3]", "[G1, G9]")
    path = tmp_path / "many.yaml"
    path.write_text(text, encoding="utf-8")
    assert issues_of(str(path)) == (
        f"{path}:{line_of(text, '[5, 7')}: topologies.G2.edges[3]: vehicle 7 is not in the fleet",
        f"{path}:{line_of(text, '[G1, G9]')}: switching.sequence[1]: unknown topology 'G9' "
        "(defined: G1, G2, G3)",
    )


def test_yaml_1_1_booleans_are_strings(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "  dwell: 0.5 ", "  dwell: 0.5\n  union: yes\n")
    line = line_of(text, "union:")
    assert issues_of(path) == (
        f"{path}:{line}: switching.union: expected true or false, got 'yes'",
    )


def test_not_utf8(tmp_path: Path) -> None:
    raw = GOOD.encode("utf-8").replace(b"description: Six", b"description: S\xe9x")
    path = tmp_path / "latin1.yaml"
    path.write_bytes(raw)
    offset = raw.index(b"\xe9")
    assert issues_of(str(path)) == (
        f"{path}:{line_of(GOOD, 'description:')}: (file): not UTF-8 text "
        f"(byte 0xe9 at offset {offset})",
    )


def test_formation_with_a_stranger_and_unknown_initial_formation(tmp_path: Path) -> None:
    path, text = edit(
        tmp_path, "    6: [-40, -40, 0]\n", "    6: [-40, -40, 0]\n    9: [0, 0, 9]\n"
    )
    text = text.replace("pinning: altitude", "pinning: altitude\ninitial_formation: vee")
    Path(path).write_text(text, encoding="utf-8")
    assert issues_of(path) == (
        f"{path}:{line_of(text, '    9:')}: formations.arrowhead.9: vehicle 9 is not in the fleet",
        f"{path}:{line_of(text, 'initial_formation:')}: initial_formation: unknown formation "
        "'vee' (defined: arrowhead)",
    )


def test_delay_bound_beyond_duration_and_reserved_class_name(tmp_path: Path) -> None:
    path, text = edit(
        tmp_path,
        "    tau3: {model: sinusoid, bound: 0.08, frequency: 0.5, phase: 2.0}",
        "    tau3: {model: constant, value: 200}\n    self: {model: constant, value: 0}",
    )
    assert issues_of(path) == (
        f"{path}:{line_of(text, 'tau3:')}: delays.links.tau3.value: delay bound 200 s exceeds "
        "the simulation duration 150 s",
        f"{path}:{line_of(text, '    self:')}: delays.links.self: the class name 'self' is "
        "reserved for delays.self",
    )


def test_unknown_delay_model(tmp_path: Path) -> None:
    path, text = edit(tmp_path, "tau2: {model: sinusoid", "tau2: {model: sine")
    line = line_of(text, "tau2:")
    assert issues_of(path) == (
        f"{path}:{line}: delays.links.tau2.model: unknown model 'sine' "
        "(expected one of: constant, sinusoid, random)",
    )


def test_empty_and_non_mapping_documents() -> None:
    with pytest.raises(MissionError) as info:
        load_mission_text("# nothing\n", "e.yaml")
    assert info.value.issues == (
        "e.yaml:1: (top level): the mission is empty; expected a mapping of name, fleet, "
        "formations, reference, gains, autopilot, topologies, switching, delays, simulation",
    )
    with pytest.raises(MissionError) as info:
        load_mission_text("- 1\n", "l.yaml")
    assert info.value.issues == ("l.yaml:1: (top level): expected a mapping, got [1]",)


@pytest.mark.parametrize("n", range(GOOD.count("\n")))
def test_any_damaged_file_raises_only_mission_error(n: int) -> None:
    """Dropping a line or cutting the file anywhere gives a MissionError, never a crash."""
    lines = GOOD.splitlines(keepends=True)
    for text in ("".join(lines[:n] + lines[n + 1 :]), "".join(lines[:n]) + lines[n][:7]):
        try:
            load_mission_text(text, "cut.yaml")
        except MissionError as exc:
            assert exc.issues and all(issue.startswith("cut.yaml:") for issue in exc.issues)


# --- quantities ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "dimension", "si"),
    [
        ("5 g", Dimension.ACCELERATION, 5 * 9.81),
        ("-2.5 m/s^2", Dimension.ACCELERATION, -2.5),
        ("3 m/s2", Dimension.ACCELERATION, 3.0),
        ("12 m/s", Dimension.SPEED, 12.0),
        ("36 km/h", Dimension.SPEED, 10.0),
        ("1 kn", Dimension.SPEED, 1852 / 3600),
        ("90 deg/s", Dimension.ANGULAR_RATE, math.pi / 2),
        ("0.5 rad/s", Dimension.ANGULAR_RATE, 0.5),
        ("180 deg", Dimension.ANGLE, math.pi),
        ("1 rad", Dimension.ANGLE, 1.0),
        ("2 s", Dimension.TIME, 2.0),
        ("70 ms", Dimension.TIME, 0.07),
        ("1e3 m", Dimension.LENGTH, 1000.0),
        ("10 ft", Dimension.LENGTH, 3.048),
        (".5 s", Dimension.TIME, 0.5),
        ("+4m", Dimension.LENGTH, 4.0),
    ],
)
def test_quantity_units(text: str, dimension: Dimension, si: float) -> None:
    assert parse_quantity(text, dimension) == pytest.approx(si, rel=1e-12)


def test_quantity_numbers_are_si() -> None:
    assert parse_quantity(7, Dimension.SPEED) == 7.0
    assert isinstance(parse_quantity(7, Dimension.SPEED), float)
    assert parse_quantity(-0.25, Dimension.ACCELERATION) == -0.25


def test_quantity_infinity_only_where_allowed() -> None:
    assert parse_quantity("inf", Dimension.ANGULAR_RATE, allow_inf=True) == math.inf
    assert parse_quantity("-inf", Dimension.SPEED, allow_inf=True) == -math.inf
    assert parse_quantity(math.inf, Dimension.SPEED, allow_inf=True) == math.inf
    with pytest.raises(QuantityError, match=r"^must be finite here \(got 'inf'\)$"):
        parse_quantity("inf", Dimension.TIME)


@pytest.mark.parametrize(
    ("value", "dimension", "message"),
    [
        (
            "5 g",
            Dimension.SPEED,
            "'5 g' is an acceleration, but this key expects a speed (units: m/s, km/h, kn)",
        ),
        (
            "3 furlong",
            Dimension.LENGTH,
            "unknown unit 'furlong' in '3 furlong'; for a length use one of m, ft, km",
        ),
        (
            "fast",
            Dimension.SPEED,
            "expected a speed: a number in m/s or '<number> <unit>' with unit one of "
            "m/s, km/h, kn (got 'fast')",
        ),
        (
            "12",
            Dimension.TIME,
            "expected a time: a number in s or '<number> <unit>' with unit one of s, ms (got '12')",
        ),
        (
            True,
            Dimension.ANGLE,
            "expected an angle: a number in rad or '<number> <unit>' with unit one of "
            "rad, deg (got True)",
        ),
        (
            math.nan,
            Dimension.ANGLE,
            "expected an angle: a number in rad or '<number> <unit>' with unit one of "
            "rad, deg (got NaN)",
        ),
        (
            "10 deg",
            Dimension.ANGULAR_RATE,
            "'10 deg' is an angle, but this key expects an angular rate (units: rad/s, deg/s)",
        ),
    ],
)
def test_quantity_errors(value: object, dimension: Dimension, message: str) -> None:
    with pytest.raises(QuantityError) as info:
        parse_quantity(value, dimension)
    assert str(info.value) == message
