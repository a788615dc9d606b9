"""An agent's control tick carried over to another set of in-neighbours (a switch in flight).

A mission switch that changes the vehicles an agent hears changes its local scenario
(:func:`gcs.agent.local.neighbourhood`: local row 0 is the agent's vehicle, rows 1 … its
in-neighbours), so the tick's per-vehicle arrays change size. :func:`regroup_tick` builds
the tick of the new rows and carries over, row by row, everything the old one knew of the
vehicles both have: the references sent (what the own vehicle flies until the new
setpoints reach it), the uplink-lag estimate, the OFFBOARD flags and their log, the held
altitudes, the last guard's last setpoints and counts, the mission timeline. New rows
start as in a new tick (their tracks come from the agent's subscription made before the
switch, :meth:`gcs.agent.neighbours.NeighbourTable.prepare`). The caller then retargets
the new tick at the switch time, as it would the old one: row 0 of the law is then
exactly the row the old tick would have computed over the same rows
(``tests/test_agent_regroup.py`` checks it against a tick that holds both sets of rows
from the start).
"""

from __future__ import annotations

import numpy as np

from gcs.agent.law import AgentTick
from gcs.core.scenario import Scenario
from gcs.core.tracks import TrackStore

_ROWS_AXIS0 = (
    "at",
    "_lag_last",
    "engaged",
    "hold_z",
    "last_sent",
    "offboard_loss",
    "guided_timeout",
    "_stopped_for",
    "follow.on",
    "follow.off",
    "lag.score",
    "lag.seen",
    "lag.lag",
    "guard.last_ok",
    "guard.counts",
    "guard.unsent",
)
"""Per-vehicle arrays of a tick (vehicle on axis 0), by attribute path."""

_SCALARS = (
    "t0",
    "tau0",
    "t_first",
    "topology",
    "topology_switches",
    "offboard_lost",
    "ctl",
)


def _get(obj, path: str):
    for name in path.split("."):
        obj = getattr(obj, name, None)
        if obj is None:
            return None
    return obj


def _rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(new rows, old rows) of the vehicles kept; ``rows[k]`` is the old row of new row
    k, or −1 for a vehicle the old layout did not have."""
    rows = np.asarray(rows, dtype=np.intp)
    new = np.nonzero(rows >= 0)[0]
    return new, rows[new]


def regroup_tick(old: AgentTick, sc: Scenario, tracks: TrackStore, rows) -> AgentTick:
    """The tick of local scenario ``sc`` over ``tracks`` with ``old``'s state of the rows
    kept (``rows[k]``: the old row of new row k, −1 for a new one; ``rows[0]`` must be 0,
    the agent's own vehicle). The controller is the old one until the caller's
    :meth:`AgentTick.retarget` (which a switch does at once)."""
    rows = np.asarray(rows, dtype=np.intp)
    if rows.shape != (sc.n,) or rows[0] != 0:
        raise ValueError(f"rows {rows.tolist()} do not map {sc.n} rows with row 0 kept")
    new = AgentTick(
        sc,
        tracks,
        old.events,
        old.reference,
        mode=old.mode,
        projection=old.projection,
        lockstep=old.lockstep,
        inject_delays=old.inject_delays,
        guard_speed_band=old.guard_speed_band,
        timing_robust=old.timing_robust,
        slip_steps=old.slip_steps,
        kernels=old.kernels,
    )
    dst, src = _rows(rows)
    for path in _ROWS_AXIS0:
        a, b = _get(old, path), _get(new, path)
        if isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.ndim and b.ndim:
            b[dst] = a[src]
    new.sent.times[:] = old.sent.times
    new.sent.refs[:, dst] = old.sent.refs[:, src]
    for name in _SCALARS:
        setattr(new, name, getattr(old, name))
    new._links_cache.clear()
    # the takeover's record, of the rows kept (NaN: the new ones)
    if old.takeover_state is not None:
        new.takeover_state = np.full((sc.n, 6), np.nan)
        new.takeover_state[dst] = old.takeover_state[src]
    if old.takeover_past is not None:
        past = np.full((old.takeover_past.shape[0], sc.n, 6), np.nan)
        past[:, dst] = old.takeover_past[:, src]
        new.takeover_past = past
    return new
