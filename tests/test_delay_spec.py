"""One delay description drives the mission's delay model and the link emulator alike.

The same YAML block, written in a mission's ``delays.links`` and in an emulator's
``default.downlink.delay``, gives the same τ(t) in :class:`gcs.core.delays.DelayBank` (the
offline simulator's and the service's injected delays) and on an emulated link
(:class:`protocol.faults.FaultModel`), and a bad block is reported the same way by both
loaders (``file:line: key.path: message``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fcbase.delays import KNOT_BLOCK, RandomKnots, knots_key
from fcbase.errors import ConfigError
from gcs.core.delays import DelayBank
from gcs.core.scenario import DelayClass
from gcs.demo import DemoOptions, emulator_config
from gcs.mission import MissionError, load_mission_text
from protocol.faults import DOWNLINK, UPLINK, FaultModel
from protocol.linkemu import config_from_mapping, parse_config

MISSION = (Path(__file__).parents[1] / "missions" / "paper-section4.yaml").read_text()
TAU2 = "    tau2: {model: sinusoid, bound: 0.07, frequency: 0.7, phase: 1.0}"
TIMES = np.linspace(0.0, 250.0, 5001)  # 0.05 s apart, across two knot blocks (102.4 s each)

BLOCKS = [
    "{model: constant, value: 40 ms}",
    "{model: sinusoid, bound: 0.07, frequency: 0.7, phase: 1.0}",
    "{model: sinusoid, bound: 70 ms, frequency: 0.7, phase: 57.29577951308232 deg}",
    "{model: random, bound: 80 ms, seed: 11}",
    "{model: random, bound: 0.05, knot_spacing: 0.2, seed: 3}",
]


def mission_with(block: str):
    assert TAU2 in MISSION
    return load_mission_text(MISSION.replace(TAU2, f"    tau2: {block}"), "m.yaml")


def bank_delays(sc, k: int) -> np.ndarray:
    bank = DelayBank(sc.delay_classes)
    return np.array([bank.at(float(t))[k] for t in TIMES])


def link_delays(model: FaultModel) -> np.ndarray:
    return np.array([model.process(float(t), b"")[0][0] - t for t in TIMES])


@pytest.mark.parametrize("block", BLOCKS)
def test_one_yaml_block_gives_one_delay_sequence_in_the_mission_and_on_the_link(block):
    sc = mission_with(block)
    k = next(i for i, c in enumerate(sc.delay_classes) if c.name == "tau2")
    emu = parse_config(f"seed: 5\ndefault:\n  downlink:\n    delay: {block}\n", "emu.yaml")
    faults = emu.link_faults(1).downlink
    mission = bank_delays(sc, k)
    np.testing.assert_allclose(mission, link_delays(FaultModel(faults, seed=5)), atol=1e-12)
    # a process with its own seed is the same on every link and in both directions
    other = FaultModel(faults, seed=9, link=4, direction=UPLINK)
    np.testing.assert_allclose(mission, link_delays(other), atol=1e-12)
    assert mission.min() >= 0 and mission.max() <= sc.delay_classes[k].bound + 1e-15


def test_the_demo_emulates_the_missions_random_delays_exactly():
    """A mission's random class without a seed: the emulator the demo configures from the
    compiled scenario replays the delays the service injects and the offline model uses."""
    sc = mission_with("{model: random, bound: 80 ms}")
    assert sc.delay_classes[1].name == "tau2"  # the demo's downlink class
    emu = config_from_mapping(emulator_config(sc, DemoOptions()))
    for link in range(1, sc.n + 1):
        model = FaultModel(emu.link_faults(link).downlink, seed=emu.seed, link=link)
        np.testing.assert_allclose(bank_delays(sc, 1), link_delays(model), atol=1e-12)


def test_unseeded_random_classes_of_a_mission_are_independent_and_follow_its_seed():
    text = MISSION.replace(
        TAU2, "    tau2: {model: random, bound: 80 ms}\n    tau4: {model: random, bound: 80 ms}"
    )
    sc = load_mission_text(text, "m.yaml")
    two, four = (
        next(i for i, c in enumerate(sc.delay_classes) if c.name == n) for n in ("tau2", "tau4")
    )
    assert not np.array_equal(bank_delays(sc, two), bank_delays(sc, four))
    reseeded = load_mission_text(text.replace("name: ", "seed: 1\nname: ", 1), "m.yaml")
    assert not np.array_equal(bank_delays(sc, two), bank_delays(reseeded, two))
    again = load_mission_text(text, "m.yaml")
    np.testing.assert_array_equal(bank_delays(sc, two), bank_delays(again, two))


def test_unseeded_random_delays_on_emulated_links_differ_per_link_and_direction():
    emu = parse_config("default: {downlink: {delay: {model: random, bound: 0.05}}}\n")
    f = emu.link_faults(1).downlink
    a = link_delays(FaultModel(f, seed=2, link=1))
    assert not np.array_equal(a, link_delays(FaultModel(f, seed=2, link=2)))
    assert not np.array_equal(a, link_delays(FaultModel(f, seed=2, link=1, direction=UPLINK)))
    np.testing.assert_array_equal(a, link_delays(FaultModel(f, seed=2, link=1, direction=DOWNLINK)))


def test_the_generator_reads_the_same_forwards_backwards_and_across_blocks():
    key = knots_key(4)
    forward = RandomKnots(0.08, 0.1, key)
    ts = np.arange(0.0, 3 * KNOT_BLOCK * 0.1 + 5, 0.037)
    va = [forward.at(float(t)) for t in ts]
    backward = RandomKnots(0.08, 0.1, key)
    vb = [backward.at(float(t)) for t in ts[::-1]][::-1]
    assert va == vb
    assert len(backward._blocks) <= 4  # memory stays bounded
    # knot 0 of a block is the previous block's last knot: continuous at block boundaries
    edge = KNOT_BLOCK * 0.1
    assert abs(forward.at(edge - 1e-9) - forward.at(edge)) < 1e-6
    # the mission's DelayClass with the same seed reads the same knots
    bank = DelayBank([DelayClass("r", "random", 0.08, knot_spacing=0.1, seed=4)])
    assert [float(bank.at(float(t))[0]) for t in ts] == va


@pytest.mark.parametrize(
    ("block", "message"),
    [
        ("{model: sine, bound: 0.1}", "model: unknown model 'sine' (expected one of: constant, "),
        ("{model: sinusoid, bound: -1, frequency: 1}", "bound: must be >= 0, got -1"),
        ("{model: random, bound: 0.05, knot_spacing: 0}", "knot_spacing: must be > 0, got 0"),
        ("{model: constant, valu: 0.01}", "valu: unknown key 'valu' (did you mean 'value'?"),
        ("{model: random, bound: 0.05, seed: -1}", "seed: must be >= 0, got -1"),
        (
            "{bound: 0.05}",
            "model: missing required key 'model' (one of: constant, sinusoid, random",
        ),
    ],
)
def test_one_translator_reports_a_bad_block_alike_in_both_loaders(block, message):
    mission_text = MISSION.replace(TAU2, f"    tau2: {block}")
    line = next(i for i, t in enumerate(mission_text.splitlines(), 1) if t.startswith("    tau2:"))
    with pytest.raises(MissionError) as info:
        load_mission_text(mission_text, "m.yaml")
    assert any(
        i.startswith(f"m.yaml:{line}: delays.links.tau2.{message}") for i in info.value.issues
    ), info.value.issues
    with pytest.raises(ConfigError) as err:
        parse_config(f"links: 1\ndefault:\n  downlink:\n    delay: {block}\n", "emu.yaml")
    assert f"emu.yaml:4: default.downlink.delay.{message}" in str(err.value)


def test_a_mission_refuses_the_per_packet_models_of_an_emulated_link():
    for block in ("{model: uniform, lo: 0, hi: 0.01}", "{model: trace, points: [[0, 0.01]]}"):
        with pytest.raises(
            MissionError,
            match=r"tau2.model: unknown model '(uniform|trace)' "
            r"\(expected one of: constant, sinusoid, random\)",
        ):
            mission_with(block)


def _yaml_blocks(path: Path) -> list[str]:
    parts = path.read_text().split("```yaml\n")[1:]
    return [p.split("```")[0] for p in parts]


def _with_delays(delays_text: str) -> str:
    start = MISSION.index("\ndelays:")
    end = MISSION.index("\nsimulation:")
    return MISSION[:start] + "\n" + delays_text.rstrip() + "\n" + MISSION[end:]


def test_the_example_of_the_docs_drives_both():
    root = Path(__file__).parents[1]
    (example,) = _yaml_blocks(root / "docs" / "delays.md")
    mission_part, emulator_part = example.split("\n\n# ... and an emulated link")
    sc = load_mission_text(_with_delays(mission_part), "delays.md")
    emu = parse_config(emulator_part.partition("\n")[2], "delays.md")
    faults = emu.link_faults(1)
    names = [c.name for c in sc.delay_classes]
    np.testing.assert_allclose(
        bank_delays(sc, names.index("tau2")), link_delays(FaultModel(faults.downlink)), atol=1e-12
    )
    np.testing.assert_allclose(
        bank_delays(sc, names.index("self")), link_delays(FaultModel(faults.uplink)), atol=1e-12
    )
    # the mission reference shows the same delays block
    readme = next(b for b in _yaml_blocks(root / "missions" / "README.md") if "tau2" in b)
    assert readme.strip() in mission_part
