"""Which implementation runs the control step's hot loops: numpy, or numba kernels.

Two backends compute the same numbers (bit for bit, ``tests/test_kernels.py``):

* ``numpy``: the whole-array code of :mod:`gcs.core.history`, :mod:`gcs.core.consensus`,
  :mod:`gcs.core.projection` and :mod:`gcs.core.inversion`, the reference; always there.
* ``numba``: :mod:`gcs.core.kernels.jit`, the same operations compiled into one loop per
  stage (row values and consensus sums, and in the offline simulator the delayed reads
  with them, per delay class and vehicle, :mod:`gcs.core.kernels.fused`; tangential and
  vertical projection; inversion; the timing-robust projection's pre-test,
  :mod:`gcs.core.robust`, and its hold-safe search, :mod:`gcs.core.kernels.held`), and
  :mod:`gcs.core.kernels.replay`
  (the service tick's replays of :mod:`gcs.core.predict`, which a
  :class:`gcs.core.predict.Predictor` imports when its backend is numba) and
  :mod:`gcs.core.kernels.pairs` (the proof that a metrics point's sample pairs keep every
  limit, :class:`gcs.service.recorder.Recorder`). Needs the
  optional ``fast`` extra (``pip install '.[fast]'``).

The choice: ``select(name, n)`` with ``name`` one of :data:`NAMES`; ``None`` reads the
environment variable :data:`ENV` (``GCS_KERNELS``). ``auto`` (also when it is unset) uses
numba for fleets of at least :data:`AUTO_MIN_VEHICLES` when it imports, numpy otherwise.
Asking for ``numba`` explicitly when it does not import is an error.

Why a size threshold: numba costs every process that uses it about a second before the
first step, even with its compiled code cached (importing numba and llvmlite, and the
first dispatch initialising its compiler context: 0.5–1 s each, measured on this project's
2-core machine under load 6; docs/benchmarks.md). A small fleet's step gains some tens of
µs, so a 6-vehicle mission would need over 10 000 steps to win that back; the test suite,
the paper's missions and ``make demo`` fly 6 vehicles and should not start slower. From a
few hundred vehicles on, a step gains hundreds of µs and a service tick every 20 ms, so
the second pays within the first minute.

The choice changes speed, never results, which is why it may be process-wide
configuration: the one place the pure core reads the environment (the ``pure-core``
contract allows ``gcs.core.kernels -> os`` and nothing else; docs/architecture.md).

numba is imported only here, lazily, when the first controller or history is built, so
importing the package (``gcs --help``, ``gcs check``) does not pay its start-up.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import ModuleType

ENV = "GCS_KERNELS"
NAMES = ("auto", "numpy", "numba")
AUTO_MIN_VEHICLES = 256
"""Smallest fleet for which ``auto`` picks numba (see the module doc)."""
SERVICE_MIN_VEHICLES = 64
"""The formation service's threshold (``select(..., auto_min=)``): a daemon pays numba's
start-up once, before it engages (it warms the kernels up then), and its wall-clock tick
gains from far fewer vehicles than an offline run (bench_tick at 200 vehicles: 5.0 ms CPU a
tick with numba against 7.7 with numpy, p99 9.4 against 19.7; docs/benchmarks.md)."""
AGENT_MIN_VEHICLES = 1
"""A formation agent's threshold (:mod:`gcs.agent.agent`): numba for every neighbourhood.
An agent is a daemon too, which loads its kernels before it engages, and it ticks at the
mission's rate with a handful of rows, where the tick is Python's per-call overhead: at
the paper's Δt 0.01 s its tick is 1.9 ms of CPU with numba against 3.4 with numpy
(``benchmarks/bench_agent_tick.py``), 0.15 of a core saved per agent, for 0.6 s of CPU at
start (numba's import and its cached code; 9 s the first time on an install, which
compiles the cache; docs/benchmarks.md)."""


@dataclass(frozen=True)
class Kernels:
    """A resolved backend: ``name`` (``numpy`` | ``numba``), ``jit`` (the compiled kernels
    module, or None for numpy) and ``why`` (how it was chosen, for logs and summaries)."""

    name: str
    jit: ModuleType | None
    why: str

    def describe(self) -> dict:
        """``{"backend": ..., "why": ...}`` for details.json and logs."""
        return {"backend": self.name, "why": self.why}


_resolved: dict[str, Kernels] = {}


def select(
    name: str | None = None, n: int | None = None, auto_min: int = AUTO_MIN_VEHICLES
) -> Kernels:
    """The backend for ``name`` and a fleet of ``n`` vehicles (None: any size; see the
    module doc; ``auto`` picks numba from ``auto_min`` vehicles); resolved once per name
    and process."""
    source = "argument"
    if name is None:
        name = os.environ.get(ENV, "").strip().lower() or "auto"
        source = ENV
    if name not in NAMES:
        raise ValueError(f"{source}: kernels must be one of {', '.join(NAMES)}, got {name!r}")
    if name == "auto" and n is not None and n < auto_min:
        return Kernels("numpy", None, f"auto: {n} < {auto_min} vehicles")
    got = _resolved.get(name)
    if got is None:
        got = _resolved[name] = _resolve(name, source)
    return got


def _resolve(name: str, source: str) -> Kernels:
    if name == "numpy":
        return Kernels("numpy", None, f"{source}=numpy")
    try:
        from gcs.core.kernels import jit
    except ImportError as exc:  # numba not installed, or its llvmlite broken
        if name == "numba":
            raise ValueError(
                f"{source}=numba but numba does not import ({exc}); install the 'fast' extra"
            ) from exc
        return Kernels("numpy", None, f"auto: numba not importable ({exc.__class__.__name__})")
    return Kernels("numba", jit, f"{source}=numba" if name == "numba" else "auto: numba found")
