"""numba's cache index locked across processes (fcbase.numba_cache): a save of one
signature is never interleaved with another save or a load of the same function's index,
so an index can never name a data file another process wrote for other argument types."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

pytest.importorskip("numba")
from numba.core.caching import IndexDataCacheFile

from fcbase.numba_cache import lock_index_files

ROOT = Path(__file__).resolve().parents[1]


def _pair(tmp_path):
    """Two cache-file objects on one index, as two processes compiling one function."""
    assert lock_index_files()
    return (IndexDataCacheFile(str(tmp_path), "kernel-1.py", ("stamp", 1)) for _ in range(2))


def _paused_save(a, key, data):
    """``a.save(key, data)`` in a thread, stopped after its index is written and before
    its data file is (the window of the race); (thread, paused, resume)."""
    paused, resume = threading.Event(), threading.Event()
    write_data = a._save_data

    def slow(name, payload):
        paused.set()
        assert resume.wait(30.0)
        write_data(name, payload)

    a._save_data = slow
    t = threading.Thread(target=a.save, args=(key, data), daemon=True)
    t.start()
    assert paused.wait(30.0)
    return t, resume


def _watch_reads(b):
    """An event set when ``b`` reads the index."""
    read = threading.Event()
    load_index = b._load_index

    def watched():
        read.set()
        return load_index()

    b._load_index = watched
    return read


@pytest.mark.timeout(60)
def test_a_save_of_another_signature_waits_for_the_save_in_progress(tmp_path):
    a, b = _pair(tmp_path)
    t, resume = _paused_save(a, ("f8",), "code for float64")
    read = _watch_reads(b)
    u = threading.Thread(target=b.save, args=(("i8",), "code for int64"), daemon=True)
    u.start()
    # unlocked, b reads the index at once, and may take a's data file number
    assert not read.wait(0.5), "the second save read the index during the first"
    resume.set()
    t.join(30.0)
    u.join(30.0)
    assert not t.is_alive() and not u.is_alive()
    c = IndexDataCacheFile(str(tmp_path), "kernel-1.py", ("stamp", 1))
    index = c._load_index()
    assert len(set(index.values())) == 2, index
    assert c.load(("f8",)) == "code for float64"
    assert c.load(("i8",)) == "code for int64"


@pytest.mark.timeout(60)
def test_a_load_waits_for_the_save_in_progress_and_gets_its_data(tmp_path):
    a, b = _pair(tmp_path)
    t, resume = _paused_save(a, ("f8",), "code for float64")
    read = _watch_reads(b)
    got: list[object] = []
    u = threading.Thread(target=lambda: got.append(b.load(("f8",))), daemon=True)
    u.start()
    assert not read.wait(0.5), "the load read the index while the data file was missing"
    resume.set()
    t.join(30.0)
    u.join(30.0)
    assert got == ["code for float64"]


@pytest.mark.timeout(60)
def test_loads_share_the_lock(tmp_path):
    a, b = _pair(tmp_path)
    a.save(("f8",), "code for float64")
    with open(a._index_path + ".lock", "ab") as held:
        import fcntl

        fcntl.flock(held.fileno(), fcntl.LOCK_SH)  # another process loading
        got: list[object] = []
        u = threading.Thread(target=lambda: got.append(b.load(("f8",))), daemon=True)
        u.start()
        u.join(30.0)
        assert got == ["code for float64"]


def _compiling_modules() -> list[Path]:
    found = []
    for pkg in ("fcbase", "protocol", "gcs", "vehicle_sim"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            text = path.read_text()
            if "numba.njit" in text or "numba.jit" in text:
                found.append(path)
    return found


def test_every_module_that_compiles_locks_the_cache_before_its_first_kernel():
    modules = _compiling_modules()
    assert len(modules) >= 5, modules
    for path in modules:
        tree = ast.parse(path.read_text())
        first_kernel = first_lock = None
        for node in tree.body:  # module level, in order
            if (
                isinstance(node, ast.FunctionDef)
                and first_kernel is None
                and any("njit" in ast.unparse(d) for d in node.decorator_list)
            ):
                first_kernel = node.lineno
            if (
                isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Call)
                and ast.unparse(node.value.func) == "lock_index_files"
                and first_lock is None
            ):
                first_lock = node.lineno
        rel = path.relative_to(ROOT)
        assert first_kernel is not None, rel
        assert first_lock is not None and first_lock < first_kernel, rel


@pytest.mark.timeout(120)
def test_a_kernel_compiled_by_a_fresh_process_leaves_its_lock_next_to_its_index(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    code = "from gcs.core.kernels import jit; assert jit._max(1.0, 2.0) == 2.0"
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=100)
    indexes = list(tmp_path.rglob("*.nbi"))
    assert indexes, list(tmp_path.rglob("*"))
    for index in indexes:
        assert Path(str(index) + ".lock").exists(), index
