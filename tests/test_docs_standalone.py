"""The repository's docs and comments stand alone: no pointer outside it, figures match files."""

import re
import subprocess
from pathlib import Path

import pytest

from gcs.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]


def tracked_text_files():
    try:
        names = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True, timeout=30
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    keep = (".py", ".md", ".yaml", ".yml", ".toml", ".cfg", ".txt", "Makefile", "Dockerfile")
    return [ROOT / n for n in names if n.endswith(keep) and n != "tests/test_docs_standalone.py"]


def test_nothing_points_outside_the_repository():
    offenders = []
    for path in tracked_text_files():
        text = path.read_text(errors="replace")
        for lineno, line in enumerate(text.splitlines(), 1):
            if re.search(r"NOTES\b|\.\./shared/|/work/", line):
                offenders.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_every_section_that_code_cites_exists_in_docs_paper():
    paper = (ROOT / "docs" / "paper.md").read_text()
    sections = set(re.findall(r"^### (S\d+b?)\.", paper, flags=re.M))
    assert {f"S{k}" for k in range(1, 13)} | {"S3b"} <= sections
    cited = set()
    for path in tracked_text_files():
        for ref in re.findall(r"paper\.md\)? ((?:S\d+b?(?:, )?)+)", path.read_text()):
            cited.update(re.findall(r"S\d+b?", ref))
    assert cited, "no citation found: the pattern is wrong"
    assert cited <= sections, cited - sections


def test_missions_readme_gives_the_reconfiguration_time_of_the_file():
    sc = load_mission(ROOT / "missions" / "paper-reconfigure.yaml")
    at = sc.phases[1].start
    readme = (ROOT / "missions" / "README.md").read_text()
    line = next(x for x in readme.splitlines() if "paper-reconfigure.yaml" in x)
    line += readme.split(line, 1)[1].splitlines()[0]
    times = [float(t) for t in re.findall(r"at (\d+(?:\.\d+)?) s", line)]
    assert times == [at], (line, at)
    assert f"at {at:g} s" in sc.description
