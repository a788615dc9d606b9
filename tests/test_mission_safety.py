"""Semantic safety checks of missions (gcs/mission/safety.py) and the bounds of the YAML
reader: each refusal names file:line: key.path, like the other mission errors."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pytest

from fcbase.errors import MissionError
from fcbase.yamlsource import MAX_ALIASES, MAX_DEPTH, MAX_NODES
from gcs.cli import main
from gcs.mission import FlightConstraints, load_mission, load_mission_text

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
GOOD = (MISSIONS / "paper-section4.yaml").read_text(encoding="utf-8")
SRC = "up.yaml"


def line_of(text: str, needle: str) -> int:
    assert text.count(needle) == 1, needle
    return text[: text.index(needle)].count("\n") + 1


def edited(old: str, new: str) -> str:
    assert GOOD.count(old) == 1, old
    return GOOD.replace(old, new)


def issues(text: str, **kw) -> tuple[str, ...]:
    with pytest.raises(MissionError) as info:
        load_mission_text(text, SRC, **kw)
    return info.value.issues


def with_safety(block: str) -> str:
    return GOOD.replace("simulation:\n", f"safety:\n{block}simulation:\n")


def test_every_shipped_mission_passes_the_safety_checks():
    for path in sorted(MISSIONS.glob("*.yaml")):
        load_mission(path)


def test_reference_altitude_below_the_floor():
    text = edited("altitude: 300", "altitude: -1000")
    assert issues(text) == (
        f"{SRC}:{line_of(text, 'altitude: -1000')}: reference.altitude: reference altitude "
        "-1000 m is below the floor safety.min_altitude = 20 m",
    )


def test_a_formation_offset_below_the_floor_names_the_vehicle():
    text = edited("6: [-40, -40, 0]", "6: [-40, -40, -290]")
    (issue,) = issues(text)
    assert issue.startswith(
        f"{SRC}:{line_of(text, '6: [-40, -40, -290]')}: formations.arrowhead.6:"
    )
    assert "vehicle 6 would fly at 10 m" in issue


def test_the_floor_is_configurable_and_an_event_altitude_is_checked_where_it_is_set():
    text = with_safety("  min_altitude: 1000 ft\n")
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, 'altitude: 300')}: reference.altitude:")
    assert "safety.min_altitude = 304.8 m" in issue
    text = GOOD.replace(
        "simulation:\n", "events:\n  - {at: 10, reference: {altitude: 5}}\nsimulation:\n"
    )
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, '{at: 10')}: events[0].reference.altitude:")


@pytest.mark.parametrize(
    ("old", "new", "key", "message"),
    [
        ("speed: [10, 600]", "speed: [0, inf]", "limits.speed", "must be finite"),
        ("accel: [-5 g, 5 g]", "accel: [-inf, 5 g]", "limits.accel", "must be finite"),
        ("climb_rate: [-30, 30]", "climb_rate: [0, 30]", "limits.climb_rate", "min < 0 < max"),
        ("climb_accel: [-5, 5]", "climb_accel: [5, -5]", "limits.climb_accel", "not below max"),
        ("k1: 0.6", "k1: 1e300", "gains.k1", "must be <= 100"),
        ("k3: 0.66", "k3: 1e-9", "gains.k3", "must be >= 0.001"),
        ("tau_v: 10", "tau_v: 1e9", "autopilot.tau_v", "must be <= 1000"),
    ],
)
def test_limits_gains_and_time_constants_are_finite_and_sane(old, new, key, message):
    text = edited(old, new)
    found = issues(text)
    assert len(found) == 1, found
    prefix = f"{SRC}:{line_of(text, new.split(':')[0] + ': ' + new.split(': ', 1)[1])}: {key}: "
    assert found[0].startswith(prefix), found
    assert message in found[0]


def test_max_speed_bounds_the_reference_the_initial_speeds_and_the_speed_limit():
    text = with_safety("  max_speed: 60\n")
    found = issues(text)
    assert f"{SRC}:{line_of(text, '  speed: 50')}: reference.speed" not in "".join(found)
    veh = [i for i in found if ".speed: initial speed" in i]
    assert [i.split(": ")[1] for i in veh] == [
        "fleet.vehicles[3].speed",
        "fleet.vehicles[4].speed",
        "fleet.vehicles[5].speed",
    ]
    assert any(
        i.startswith(
            f"{SRC}:{line_of(text, 'speed: [10, 600]')}: limits.speed: speed limit max 600"
        )
        for i in found
    ), found
    text = with_safety("  max_speed: 40\n")
    assert any(
        i.startswith(f"{SRC}:{line_of(text, '  speed: 50')}: reference.speed: reference speed 50")
        for i in issues(text)
    )


def test_geofence_radius_and_polygon():
    text = with_safety("  geofence: {radius: 2 km}\n")
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, 'reference:')}: reference: vehicle ")
    assert "leaves the geofence (radius 2000 m about the origin)" in issue
    # a polygon around the whole path is fine; a notch cut into it is not
    box = "[[-1000, -1000], [9000, -1000], [9000, 1000], [-1000, 1000]]"
    load_mission_text(with_safety(f"  geofence: {{polygon: {box}}}\n"), SRC)
    notch = "[[-1000, -1000], [9000, -1000], [9000, 1000], [5000, 1000], [5000, 0], [4000, 0], [4000, 1000], [-1000, 1000]]"  # noqa: E501
    (issue,) = issues(with_safety(f"  geofence: {{polygon: {notch}}}\n"))
    assert "leaves the geofence (polygon about the origin)" in issue
    text = with_safety("  geofence: {radius: 1 km, polygon: " + box + "}\n")
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, '  geofence:')}: safety.geofence:")
    assert "exactly one of 'radius' or 'polygon'" in issue


def test_initial_positions_outside_the_geofence():
    text = edited("{id: 4, position: [90, 56, 330]", "{id: 4, position: [90, 5600, 330]")
    text = text.replace("simulation:\n", "safety:\n  geofence: {radius: 3000}\nsimulation:\n")
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, '{id: 4')}: fleet.vehicles[3].position:")


def test_delays_that_make_the_check_verdict_unstable_are_an_error_unless_allowed():
    # 0.3 s is 149 % of the union's margin, but the periodic-switching view (the verdict
    # `gcs check` prints) finds the switching cycle stable: not an error.
    load_mission_text(edited("bound: 0.08,", "bound: 0.3,"), SRC)
    text = edited("bound: 0.08, frequency: 0.5", "bound: 1.2, frequency: 0.1")
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, 'tau3:')}: delays.links.tau3.bound:")
    assert "make the formation unstable" in issue
    assert "of the uniform-delay margin 0.2013 s" in issue
    load_mission_text(
        text.replace("simulation:\n", "safety: {allow_beyond_margin: true}\nsimulation:\n"), SRC
    )


DISCONNECTED = edited("sequence: [G1, G2, G3]", "sequence: [G1, G2]")


def test_no_spanning_tree_in_a_cycle_union_is_an_error_with_an_escape():
    (issue,) = issues(DISCONNECTED)
    assert issue.startswith(
        f"{SRC}:{line_of(DISCONNECTED, 'sequence: [G1, G2]')}: switching.sequence:"
    )
    assert "G1 -> G2 has no directed spanning tree" in issue
    assert "--allow-disconnected" in issue
    sc = load_mission_text(DISCONNECTED, SRC, allow_disconnected=True)
    assert sc.phases[0].switching.sequence == ("G1", "G2")
    # an event switching to a disconnected cycle is reported at the event
    text = GOOD.replace(
        "simulation:\n", "events:\n  - {at: 10, switching: {sequence: [G3]}}\nsimulation:\n"
    )
    (issue,) = issues(text)
    assert issue.startswith(f"{SRC}:{line_of(text, '{at: 10')}: events[0].switching.sequence:")


def test_check_offline_and_upload_refuse_a_disconnected_mission_without_the_escape(
    tmp_path, capsys
):
    path = tmp_path / "split.yaml"
    path.write_text(DISCONNECTED)
    assert main(["check", str(path)]) == 2
    assert "switching.sequence: the union" in capsys.readouterr().err
    # let through, analysed, and judged: a cycle without a spanning tree cannot converge
    assert main(["check", str(path), "--allow-disconnected"]) == 1
    printed = capsys.readouterr().out
    assert "does NOT have a directed spanning tree" in printed
    assert "verdict (union graph only): unstable" in printed
    out = tmp_path / "off"
    assert (
        main(
            [
                "offline",
                str(path),
                "--out",
                str(out),
                "--duration",
                "1",
                "--no-plots",
                "--no-progress",
            ]
        )
        == 2
    )
    assert main(["upload", str(path), "--mqtt", "mqtt://127.0.0.1:1", "--timeout", "1"]) == 1
    assert "rejected locally" in capsys.readouterr().err
    assert main(
        ["offline", str(path), "--out", str(out), "--duration", "1", "--no-plots", "--no-progress",
         "--allow-disconnected"]
    ) == 0  # fmt: skip


# --- in flight -----------------------------------------------------------------------------
FLYING = FlightConstraints.of(load_mission_text(GOOD, "flying.yaml"))


@pytest.mark.parametrize(
    ("old", "new", "key", "needle"),
    [
        ("profile: fixed-wing", "profile: multicopter", "fleet.profile", "profile multicopter"),
        ("  dt: 0.01", "  dt: 0.02", "simulation.dt", "dt 0.02 s differs"),
        ("tau_z: 0.3", "tau_z: 0.5", "autopilot.tau_z", "tau_z 0.5 s differs"),
        ("climb_rate: [-30, 30]", "climb_rate: [-20, 20]", "limits.climb_rate", "[-30, 30]"),
    ],
)
def test_an_in_flight_upload_may_not_change_the_vehicles_in_the_air(old, new, key, needle):
    text = edited(old, new)
    found = [i for i in issues(text, flying=FLYING) if f": {key}:" in i]
    assert len(found) == 1, issues(text, flying=FLYING)
    assert found[0].startswith(f"{SRC}:{line_of(text, new.strip())}: {key}: ")
    assert needle in found[0]
    load_mission_text(text, SRC, allow_disconnected=True)  # fine on the ground


def test_an_in_flight_upload_may_not_change_the_fleet():
    other = replace(FLYING, vehicle_ids=(1, 2, 3, 4, 5, 7))
    (issue,) = issues(GOOD, flying=other)
    assert issue.startswith(f"{SRC}:{line_of(GOOD, '  vehicles:')}: fleet.vehicles: the fleet")
    load_mission_text(GOOD, SRC, flying=FLYING)


# --- bounded parsing --------------------------------------------------------------------------
def alias_bomb(levels: int = 9, width: int = 9) -> str:
    lines = ["a0: &a0 [" + ", ".join(['"lol"'] * width) + "]"]
    for k in range(1, levels):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (alias_bomb(), f"more than {MAX_NODES} values with aliases expanded"),
        ("[" * 50_000 + "]" * 50_000, "nesting too deep"),
        (
            "a:\n" + "".join(f"{' ' * (2 * k)}b{k}:\n" for k in range(1, 40)),
            f"more than {MAX_DEPTH} levels",
        ),
        ("x: &x 1\ny: [" + ", ".join(["*x"] * (MAX_ALIASES + 1)) + "]\n", "too many aliases"),
        ("x: [" + ",".join(["1"] * 60_000) + "]\n", f"more than {MAX_NODES} values"),
        ("x: !!python/object/apply:os.system ['true']\n", "python/object"),
        ("x: !!python/name:os.system\n", "cannot read value"),
    ],
)
def test_hostile_yaml_is_refused_quickly_with_a_reason(text, needle):
    t0 = time.process_time()
    found = issues(text)
    assert any(needle in i for i in found), found
    assert all(i.startswith(f"{SRC}:") for i in found)
    assert time.process_time() - t0 < 5.0  # CPU time: holds on a loaded machine
