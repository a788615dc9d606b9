"""The shipped missions flown offline: the issue's acceptance figures, and the CLI outputs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from gcs.mission import load_mission
from gcs.offline import simulate

ROOT = Path(__file__).resolve().parents[1]
SECTION4 = ROOT / "missions" / "paper-section4.yaml"
RECONFIGURE = ROOT / "missions" / "paper-reconfigure.yaml"
TIGHT = ROOT / "missions" / "tight-limits.yaml"
SUMMARY_KEYS = {
    "formation_error_m",
    "velocity_error_mps",
    "altitude_error_m",
    "convergence_time_s",
    "violations",
    "diverged",
    "sim_time_s",
    "wall_time_s",
    "steps",
    "vehicles",
    "mode",
    "projection",
}
LIMITS = {"speed", "accel", "heading_rate", "climb_rate", "climb_accel"}


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("offline-section4")


@pytest.fixture(scope="module")
def section4():
    return load_mission(SECTION4)


@pytest.fixture(scope="module")
def corrected(section4):
    return simulate(section4, "corrected")


@pytest.fixture(scope="module")
def paper(section4):
    return simulate(section4, "paper")


@SHARED_FIXTURE
def test_corrected_mode_reaches_the_formation_within_every_limit(corrected):
    s = corrected.summary()
    assert s["formation_error_m"] < 1e-3
    assert s["velocity_error_mps"] < 1e-3
    assert s["altitude_error_m"] < 1e-2
    assert s["violations"] == dict.fromkeys(LIMITS, 0)
    assert s["convergence_time_s"] is not None and s["convergence_time_s"] < 100
    assert (s["mode"], s["projection"], s["steps"], s["vehicles"]) == (
        "corrected",
        "tangential",
        15000,
        6,
    )


@SHARED_FIXTURE
def test_the_final_formation_is_the_arrowhead(corrected, section4):
    pos = corrected.final_state[:, :3]
    r = section4.formations["arrowhead"]
    d = (pos - pos[0]) - (r - r[0])
    assert np.abs(d).max() < 1e-3
    assert np.allclose(pos[:, 2], 300.0, atol=1e-2)
    np.testing.assert_allclose(corrected.final_state[:, 3:], [[50.0, 0, 0]] * 6, atol=1e-3)


@SHARED_FIXTURE
def test_paper_mode_shows_the_printed_protocols_delay_bias(paper):
    s = paper.summary()
    assert 0.5 < s["formation_error_m"] < 2.0
    assert 0.5 < s["velocity_error_mps"] < 2.0
    assert s["convergence_time_s"] is None
    # the printed one-step climb prediction overshoots the climb-acceleration limit (S6)
    assert s["violations"]["climb_accel"] > 0
    assert paper.violations.worst["climb_accel"] == pytest.approx(0.082, abs=0.005)
    for k in ("speed", "accel", "heading_rate", "climb_rate"):
        assert s["violations"][k] == 0


@pytest.mark.slow  # two formations flown to convergence offline: ~15-30 s
def test_reconfiguration_converges_to_the_second_formation():
    sc = load_mission(RECONFIGURE)
    event = sc.phases[1]
    r = simulate(sc)
    k_event = round(event.start / sc.dt)
    assert r.formation_error[k_event - 1] < 0.1  # flying the first formation at the change
    assert r.formation_error[k_event + 1] > 10  # the new offsets are far away
    assert r.formation_error[-1] < 1e-2
    second = sc.formations[event.formation]
    pos = r.final_state[:, :3]
    assert np.abs((pos - pos[0]) - (second - second[0])).max() < 1e-2
    speed = np.hypot(r.final_state[:, 3], r.final_state[:, 4])
    np.testing.assert_allclose(speed, np.hypot(*event.reference.velocity[:2]), atol=1e-2)
    assert sum(r.violations.counts.values()) == 0


@pytest.fixture(scope="module")
def tight():
    return load_mission(TIGHT)


def test_tight_limits_corrected_mode_keeps_every_limit_and_converges(tight):
    r = simulate(tight, "corrected", record_states=False)
    s = r.summary()
    assert s["violations"] == dict.fromkeys(LIMITS, 0)
    assert max(r.violations.worst.values()) < 1e-9  # on the realised states, to rounding
    assert s["formation_error_m"] < 1e-4  # measured 4.4e-6 m at 200 s
    assert s["velocity_error_mps"] < 1e-5
    assert 80 < s["convergence_time_s"] < 110  # measured 93.0 s
    assert s["diverged"] is False
    # the speed references leave [v_min, v_max] while turning: nothing clamps them
    assert r.extra["reference_speed_outside_band"] > 0


def test_tight_limits_without_projection_is_the_unconstrained_law(tight):
    free = simulate(tight, "corrected", "off", record_states=False)
    s = free.summary()
    assert s["formation_error_m"] < 1e-5  # the unconstrained law converges (4.7e-8 m) ...
    v = s["violations"]
    assert min(v.values()) > 100  # ... through every limit (measured 440/5388/571/270/832)
    assert v["accel"] > 5000


def test_tight_limits_paper_projection_reports_what_it_cannot_enforce(tight):
    r = simulate(tight, "paper", record_states=False)
    s = r.summary()
    # |u| ≤ a_max stops the printed projection from turning the fleet: no formation
    assert s["formation_error_m"] > 100
    assert s["violations"]["climb_accel"] > 0  # the printed one-step climb prediction
    cannot = r.details()["projection_cannot_enforce"]
    assert any(c.startswith("speed below v_min") for c in cannot)
    assert any(c.startswith("climb_accel") for c in cannot)


def test_offline_cli_writes_the_documented_files(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["offline", str(SECTION4), "--out", str(out), "--duration", "5", "--no-progress"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == SUMMARY_KEYS
    assert set(summary["violations"]) == LIMITS
    assert summary["steps"] == 500 and summary["sim_time_s"] == pytest.approx(5.0)
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == [
        "t_s",
        "formation_error_m",
        "velocity_error_mps",
        "altitude_error_m",
        "topology",
    ]
    assert "vz_6" in header
    assert len((out / "timeseries.csv").read_text().splitlines()) == 1 + 51  # 10 Hz + t=0
    png = (out / "figure3.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000
    assert "formation error" in capsys.readouterr().out


def test_report_redraws_the_figure_from_a_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "offline",
                str(SECTION4),
                "--out",
                str(out),
                "--duration",
                "3",
                "--no-progress",
                "--no-plots",
            ]
        )
        == 0
    )
    assert not (out / "figure3.png").exists()
    assert main(["report", str(out)]) == 0
    assert (out / "figure3.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["report", str(tmp_path)]) == 2  # not a run directory: a clear error
    assert "not a run directory" in capsys.readouterr().err


def test_compare_prints_both_modes_side_by_side(tmp_path, capsys):
    code = main(
        [
            "compare",
            str(SECTION4),
            "--out",
            str(tmp_path),
            "--duration",
            "3",
            "--no-progress",
            "--no-plots",
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if "corrected/tangential" in line)
    assert "paper/paper" in header
    both = json.loads((tmp_path / "comparison.json").read_text())
    assert set(both) == {"corrected", "paper"}


def test_check_reports_tree_eigenvalues_and_margin(capsys):
    assert main(["check", str(SECTION4)]) == 0
    out = capsys.readouterr().out
    assert "union over a cycle has a directed spanning tree" in out
    assert "0.5858" in out and "3.414" in out
    assert "uniform-delay margin: 0.2013 s" in out
    assert "horizontal (floating): margin 0.2627 s, largest delay 0.08 s = 30.5 % of it" in out
    assert "vertical (pinned to z*): margin 0.2013 s, largest delay 0.08 s = 39.7 % of it" in out
    assert "39.7 % of the margin" in out
    assert "verdict (union graph only): stable" in out
    assert "G1: no directed spanning tree: does not converge alone" in out
    assert "verdict (periodic switching): stable" in out
    assert out.strip().splitlines()[-1] == "verdict: stable"


@pytest.mark.parametrize(
    ("args", "verdict", "code"),
    [
        # fixed union graph: 0.181 s is 89.9 % of the vertical (binding) margin 0.2013 s
        (["--no-switch", "--uniform-delay", "0.181"], "marginal", 0),
        (["--no-switch", "--uniform-delay", "0.25"], "unstable", 1),
        (["--no-switch", "--delay-scale", "2"], "stable", 0),  # 0.16 s: 79.5 %
        (["--no-switch", "--delay-scale", "2.1"], "marginal", 0),  # 0.168 s: 83.5 %
    ],
)
def test_check_verdicts_follow_the_margin(capsys, args, verdict, code):
    assert main(["check", str(SECTION4), *args]) == code
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1] == f"verdict: {verdict}"
    assert "periodic switching" not in out


def test_check_judges_a_switching_mission_by_its_switching_not_its_union(capsys):
    # 0.181 s everywhere: marginal on the union graph, but the switching loop (each
    # topology a few links, a third of the time) tolerates more than twice the delay
    assert main(["check", str(SECTION4), "--uniform-delay", "0.181"]) == 0
    out = capsys.readouterr().out
    assert "verdict (union graph only): marginal" in out
    assert "verdict (periodic switching): stable" in out
    assert out.strip().splitlines()[-1] == "verdict: stable"


# `gcs check` on a fixed topology switched with itself (sequence [U, U]): exit 1 above the
# margin and "verdict (periodic switching): unstable", exit 0 below it. Asserted by
# tests/test_check_verdict_only.py::test_verdict_only_matches_the_full_check (slow), which
# runs the same CLI on the same mission at 0.15/0.18/0.25 s; this file ran the two full
# analyses again, a minute of `make test` on a loaded machine.


def test_a_bad_mission_is_an_error_naming_file_line_and_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SECTION4.read_text().replace("k2: 1.1", "k2: -1.1"))
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "check", str(bad)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 2
    line = next(i for i, t in enumerate(bad.read_text().splitlines(), 1) if "k2: -1.1" in t)
    assert f"{bad}:{line}: gains.k2" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_pure_core_imports_only_numpy_and_the_standard_library():
    import ast

    allowed_roots = {"numpy", "gcs", "fcbase"} | set(sys.stdlib_module_names)
    pure = sorted((ROOT / "gcs" / "core").rglob("*.py"))
    # the optional compiled kernels import numba, and the backend choice reads GCS_KERNELS
    # (docs/architecture.md, "The pure core and its optional kernels")
    # (jit.py, held.py, ...: every kernel module; __init__.py, the choice, never numba)
    for path in pure:
        rel = path.relative_to(ROOT / "gcs" / "core")
        also = set()
        if rel.parts[0] == "kernels":
            also = {"os"} if path.name == "__init__.py" else {"numba"}
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                root = name.split(".")[0]
                assert root in allowed_roots | also, f"{path.name} imports {name}"
                if root == "gcs":
                    assert name.startswith("gcs.core"), f"{path.name}: {name}"
                if root == "fcbase":  # the seeded delay generator shared with the emulator
                    # (and, in a compiling kernel module, the lock of numba's cache)
                    ok = {"fcbase.delays"} | ({"fcbase.numba_cache"} if "numba" in also else set())
                    assert name in ok, f"{path.name}: {name}"
                banned = {"asyncio", "socket", "time", "io", "os", "pathlib"} - also
                assert root not in banned, name
