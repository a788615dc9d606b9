"""check_scenario(critical_scale=False), the safety check's verdict-only analysis, gives the
verdicts of the full analysis ``gcs check`` prints, without the switching margin's search."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.core.analysis import check_scenario, format_report, verdict_of
from gcs.mission import load_mission, load_mission_text

SECTION4 = Path(__file__).resolve().parents[1] / "missions" / "paper-section4.yaml"


def fixed_cycle_text() -> str:
    """The paper mission with one fixed topology switched with itself (the union graph)."""
    text = SECTION4.read_text().replace("sequence: [G1, G2, G3]", "sequence: [U, U]")
    return text.replace(
        "  G3:\n",
        "  U:\n    edges: [[2, 1, tau2], [1, 2, tau3], [5, 4, tau2], [4, 5, tau3],"
        " [3, 2, tau2], [2, 3, tau3], [6, 5, tau2], [5, 6, tau3], [3, 4, tau3],"
        " [6, 1, tau3]]\n  G3:\n",
    )


@pytest.mark.slow  # three full switching analyses of a 6-vehicle cycle: ~40 s each loaded
@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    ("uniform", "verdict"),
    # the fixed graph's vertical margin is 0.2013 s: marginal from 0.161 s
    [(0.15, "stable"), (0.18, "marginal"), (0.25, "unstable")],
)
def test_verdict_only_matches_the_full_check(
    uniform: float, verdict: str, tmp_path, capsys, monkeypatch
) -> None:
    """The full analysis is the one ``gcs check`` runs and prints (captured from the CLI):
    so this test also proves that a switching mission's unstable verdict makes ``gcs check``
    exit 1 and the stable one exit 0. It absorbed the fast
    test_check_exits_non_zero_when_unstable_also_for_a_switching_mission
    (tests/test_offline_missions.py), which ran the same two full analyses of the same
    mission a second time (about a minute of `make test` on a loaded machine)."""
    from gcs.cli import main
    from gcs.core import analysis

    mission = tmp_path / "same.yaml"
    mission.write_text(fixed_cycle_text())
    full_check = analysis.check_scenario
    seen: list = []

    def recording(sc, *args, **kwargs):
        rep = full_check(sc, *args, **kwargs)
        if not args and not kwargs:  # the CLI's call (the loader's is verdict-only)
            seen.append((sc, rep))
        return rep

    monkeypatch.setattr(analysis, "check_scenario", recording)
    code = main(["check", str(mission), "--uniform-delay", str(uniform)])
    out = capsys.readouterr().out
    assert code == (1 if verdict == "unstable" else 0)
    assert f"verdict (periodic switching): {verdict}" in out
    assert out.strip().splitlines()[-1] == f"verdict: {verdict}"
    ((sc, full),) = seen
    assert {(d.model, d.bound) for d in sc.delay_classes} == {("constant", uniform)}
    quick = full_check(sc, critical_scale=False)
    assert full.verdict == quick.verdict == verdict
    (pq,), (pf,) = quick.phases, full.phases
    assert pq.switching_verdict == pf.switching_verdict == verdict
    for cq, cf in zip(pq.cycle, pf.cycle, strict=True):
        assert cq.critical_scale is None and cq.ratio is None
        assert cq.radius == cf.radius and cq.radius_marginal == cf.radius_marginal
        assert cq.verdict == cf.verdict == verdict_of(cf.ratio)
    printed = format_report(sc, quick)
    assert "switching margin not searched" in printed
    assert printed.strip().splitlines()[-1] == f"verdict: {verdict}"


def test_the_paper_mission_is_stable_in_both_and_only_the_full_check_has_a_margin() -> None:
    sc = load_mission(SECTION4)
    quick = check_scenario(sc, critical_scale=False)
    full = check_scenario(sc)
    assert quick.verdict == full.verdict == "stable"
    for cq, cf in zip(quick.phases[0].cycle, full.phases[0].cycle, strict=True):
        assert cq.radius == cf.radius < 1.0
        assert cq.critical_scale is None
        assert cf.critical_scale is not None and cf.critical_scale > 1.0 / 0.8
    assert "can grow more than x2" in format_report(sc, full)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_loading_refuses_a_switching_cycle_unstable_at_its_delays() -> None:
    """The safety check (verdict only) refuses what `gcs check` calls unstable in the
    periodic-switching view, and lets the marginal one through."""
    from gcs.mission import MissionError

    def with_delays(value: float) -> str:
        text = fixed_cycle_text()
        for name, bound in (("self", "0.01"), ("tau2", "0.07"), ("tau3", "0.08")):
            old = text[text.index(f"  {name}: {{model: sinusoid, bound: {bound}") :]
            old = old[: old.index("}") + 1]
            text = text.replace(old, f"  {name}: {{model: constant, value: {value}}}")
        return text

    load_mission_text(with_delays(0.18), "<fixed>")
    with pytest.raises(MissionError) as err:
        load_mission_text(with_delays(0.25), "<fixed>")
    assert "make the formation unstable" in str(err.value)
    sc = load_mission_text(
        with_delays(0.25).replace(
            "simulation:\n", "safety: {allow_beyond_margin: true}\nsimulation:\n"
        ),
        "<fixed>",
    )
    assert check_scenario(sc).phases[0].switching_verdict == "unstable"
