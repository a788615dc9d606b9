"""figure3: the panels a user reads (axes, aspect, labels, titles), not pixels."""

from pathlib import Path

import numpy as np
import pytest

from gcs.core.scenario import with_overrides
from gcs.mission import load_mission
from gcs.offline import simulate
from gcs.offline.plots import draw_figure3, figure3, run_kind

ROOT = Path(__file__).resolve().parents[1]


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("plots-result")


@pytest.fixture(scope="module")
def result():
    sc = with_overrides(load_mission(ROOT / "missions" / "paper-section4.yaml"), duration=20.0)
    return simulate(sc)


def _by_title(fig, prefix):
    (ax,) = [a for a in fig.axes if a.get_title().startswith(prefix)]
    return ax


@SHARED_FIXTURE
def test_figure3_has_every_panel_labelled(result, tmp_path):
    fig = draw_figure3(result, tmp_path, kind="offline")
    titled = [a.get_title() for a in fig.axes if a.get_title()]
    for letter in "abcdefghi":
        assert any(t.startswith(f"({letter})") for t in titled), letter
    assert len(fig.axes) == 10  # nine panels and the caption
    caption = next(a for a in fig.axes if not a.get_title())
    legend = caption.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == [f"UAV{i}" for i in range(1, 7)]
    three_d = _by_title(fig, "(c)")
    assert three_d.name == "3d"
    assert (three_d.get_xlabel(), three_d.get_ylabel(), three_d.get_zlabel()) == (
        "x / m",
        "y / m",
        "z / m",
    )
    for ax in fig.axes:
        if ax.get_title() and ax.name != "3d":
            assert (ax.get_xlabel() and ax.get_ylabel()) or ax.get_title().startswith("(f)")


@SHARED_FIXTURE
def test_formation_panels_have_equal_aspect_and_show_the_shape(result, tmp_path):
    fig = draw_figure3(result, tmp_path, kind="offline")
    for prefix in ("(g)", "(h)", "(i)"):
        ax = _by_title(fig, prefix)
        assert ax.get_aspect() == 1.0, prefix
        assert "centroid" in ax.get_xlabel()
    # (h): the vehicles (filled) and the places asked for (hollow), in the centroid frame.
    final = _by_title(fig, "(h)")
    wanted, flown = (c.get_offsets() for c in final.collections)
    r = result.scenario.formations["arrowhead"][:, :2]
    np.testing.assert_allclose(wanted, r - r.mean(axis=0))
    assert np.allclose(np.mean(flown, axis=0), 0.0, atol=1e-6)
    # The track keeps the paper's panel (a) and says how much y is magnified.
    track = _by_title(fig, "(a)")
    assert "magnified" in track.get_title()
    x0, x1 = track.get_xlim()
    assert x1 - x0 > 500  # 20 s at 50 m/s: the real distance, not a normalised one


@SHARED_FIXTURE
def test_titles_say_offline_or_network_mission_mode_and_run_directory(result, tmp_path):
    for kind in ("offline", "network"):
        fig = draw_figure3(result, tmp_path / "run", kind=kind)
        title = fig._suptitle.get_text()
        assert f"— {kind}," in title
        assert "paper-section4" in title and "mode corrected" in title
        assert str(tmp_path / "run") in title


@SHARED_FIXTURE
def test_figure3_writes_a_png_and_infers_network_runs(result, tmp_path):
    assert run_kind(result, tmp_path / "figure3.png") == "offline"
    (tmp_path / "flight.tlog").write_bytes(b"")
    assert run_kind(result, tmp_path / "figure3.png") == "network"
    out = figure3(result, tmp_path / "figure3.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
