"""tools/compile_kernels.py fills numba's on-disk cache so that a later process loads its
kernels instead of compiling them (``make test`` runs it before pytest).

Checked on one of its jobs, the MQTT bridge's telemetry text (four kernels, a few CPU
seconds cold), in a cache directory of the test's own (``NUMBA_CACHE_DIR``), so that
nothing the rest of the suite compiled hides a kernel the job left out: after the job, a
fresh process that warms the kernels up as the bridge does at start compiles none of them
(numba's per-dispatcher cache misses) and loads every one (its cache hits). No timing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("numba")

_PROBE = """
import json
import numba
from gcs.service import textjit

textjit.warm()
out = {}
for name, f in vars(textjit).items():
    if isinstance(f, numba.core.registry.CPUDispatcher) and f.signatures:
        st = f.stats
        out[name] = [sum(st.cache_hits.values()), sum(st.cache_misses.values())]
print(json.dumps(out))
"""


def _env(cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = str(cache)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


@pytest.mark.timeout(300)
def test_after_its_job_a_fresh_process_loads_the_bridges_kernels_and_compiles_none(tmp_path):
    env = _env(tmp_path / "numba")
    tool = [sys.executable, str(ROOT / "tools" / "compile_kernels.py"), "--job", "text"]
    done = subprocess.run(tool, env=env, capture_output=True, text=True, timeout=200, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert any((tmp_path / "numba").rglob("*.nbi")), "the job saved no index"
    probe = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60,
        check=False,
    )  # fmt: skip
    assert probe.returncode == 0, probe.stderr[-3000:]
    got = json.loads(probe.stdout.strip().splitlines()[-1])
    assert len(got) >= 2, got  # fixed_text's and objects_text's kernels at least
    compiled = {k: v for k, v in got.items() if v[1] != 0}
    assert compiled == {}, f"compiled, not loaded from the job's cache: {compiled}"
    assert all(hits > 0 for hits, _ in got.values()), got
