"""numba's on-disk cache made safe for processes that compile at the same time.

numba (0.68.1 here; numba/numba#4807 and #10128 are open) saves a newly compiled signature
of a ``cache=True`` function in four unlocked steps: read the function's index file, take
the first data-file number the index does not use, write the index, write the data file.
Two processes compiling *different* signatures of one function at once (two pytest
workers, six ``gcs agent`` processes started together on a fresh install) both read the
old index and both take ``.1.nbc``; the index of one and the data file of the other can
survive. Every later process then loads, for that signature, machine code compiled for
other argument types (another dtype, layout or dimension): wrong numbers, or a
segmentation fault. That is what crashed a pytest worker in CI on a fresh clone.

:func:`lock_index_files` makes each index's save (read, pick, write both files) hold an
exclusive ``flock`` on ``<index>.lock`` next to it, and each load (read both files) a
shared one, so a save is never interleaved with another save or a load. Loads still run
side by side, and a process that only loads (the cache warm) waits for nothing but a save
in progress. Without ``fcntl`` (Windows), or where the lock file cannot be opened (a
cache directory numba only reads), numba's own unlocked code runs, as before.

It patches numba's :class:`numba.core.caching.IndexDataCacheFile` once per process; every
module of ours that compiles with ``cache=True`` calls it before its first compile
(``tests/test_numba_cache.py``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

_MARK = "_formation_locked"


def lock_index_files() -> bool:
    """Lock numba's cache index files for the rest of the process (idempotent); whether
    the lock is in place."""
    if fcntl is None:  # pragma: no cover - Windows
        return False
    from numba.core import caching

    cls = caching.IndexDataCacheFile
    if getattr(cls, _MARK, False):
        return True
    cls.save = _holding(cls.save, fcntl.LOCK_EX)
    cls.load = _holding(cls.load, fcntl.LOCK_SH)
    cls.flush = _holding(cls.flush, fcntl.LOCK_EX)
    setattr(cls, _MARK, True)
    return True


def _holding(method: Callable[..., Any], how: int) -> Callable[..., Any]:
    def locked(self, *args: Any) -> Any:
        with _flock(self._index_path + ".lock", how):
            return method(self, *args)

    locked.__name__ = method.__name__
    locked.__doc__ = method.__doc__
    return locked


@contextlib.contextmanager
def _flock(path: str, how: int) -> Iterator[None]:
    """``flock(how)`` on ``path`` (created if need be) for the block; nothing if it cannot
    be opened. Closing the file releases the lock, also if the block raises."""
    try:
        f = open(path, "ab")  # noqa: SIM115 - closed below, after the block
    except OSError:
        yield
        return
    with f:
        fcntl.flock(f.fileno(), how)
        yield
