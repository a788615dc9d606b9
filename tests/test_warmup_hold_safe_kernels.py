"""The kernels session 18 added to the hold-safe projection's path (the rounds as a
generator, the discs of every vehicle at once, the band's seed and the rounds' candidates
compiled) are loaded by ``robust.warm_rare_paths``, so that a flight's first switch
loads no machine code for them (checked in a fresh process, as
``tests/test_kernel_warmup.py`` does)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.timeout(240)
def test_the_rare_paths_warm_up_loads_the_hold_safe_paths_kernels():
    try:
        from gcs.core import kernels

        kernels.select("numba")
    except ValueError:
        pytest.skip("numba does not import")
    from test_kernel_warmup import _fresh

    got = json.loads(_fresh("import test_kernel_warmup as t; t._rare_paths_load()"))
    from gcs.core import robust

    one_call = robust._complex_ops_exact(kernels.select("numba").jit)
    names = ["held.group_discs", "jit.band_seed", "jit.held_points"]
    names.append("jit.rounds_run" if one_call else "jit.rounds_steps")
    for name in names:
        assert f"gcs.core.kernels.{name}" in got, (name, got)
