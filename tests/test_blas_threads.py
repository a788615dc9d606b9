"""``python -m gcs`` and ``python -m vehicle_sim`` default OpenBLAS to one thread before numpy
loads, and keep a value the user set (docs/benchmarks.md, "Mission check")."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import os, runpy, sys
sys.argv = [{module!r}, '--help']
try:
    runpy.run_module({module!r}, run_name='__main__')
except SystemExit:
    pass
print('BLAS', os.environ.get('OPENBLAS_NUM_THREADS'))
"""


def probe(module: str, env_value: str | None, template: str = PROBE) -> list[str]:
    """What OPENBLAS_NUM_THREADS reads after ``template`` ran ``module``'s entry point in a
    fresh interpreter whose environment sets it to ``env_value`` (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    env["PYTHONPATH"] = str(ROOT)
    if env_value is not None:
        env["OPENBLAS_NUM_THREADS"] = env_value
    out = subprocess.run(
        [sys.executable, "-c", template.format(module=module)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    (line,) = [ln for ln in out.splitlines() if ln.startswith("BLAS ")]
    return line.split()[1:]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("module", ["gcs", "vehicle_sim"])
def test_main_defaults_blas_to_one_thread_and_keeps_the_users_choice(module: str) -> None:
    assert probe(module, None) == ["1"]
    assert probe(module, "3") == ["3"]


CONSOLE_PROBE = """
import os, sys
from {module}.console import main
try:
    main(['--help'])
except SystemExit:
    pass
print('BLAS', os.environ.get('OPENBLAS_NUM_THREADS'))
"""


@pytest.mark.timeout(120)
@pytest.mark.parametrize("module", ["gcs", "vehicle_sim"])
def test_the_installed_scripts_default_blas_to_one_thread(module: str) -> None:
    # formation-gcs / vehicle-sim (pyproject's [project.scripts]) call <module>.console:main,
    # which sets the default before anything has imported numpy
    assert probe(module, None, CONSOLE_PROBE) == ["1"]
    assert probe(module, "3", CONSOLE_PROBE) == ["3"]
    scripts = (ROOT / "pyproject.toml").read_text()
    assert f'"{module}.console:main"' in scripts
