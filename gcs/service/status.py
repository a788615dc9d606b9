"""A read-only snapshot of the formation service, for the MQTT bridge and the demo.

:meth:`gcs.service.service.FormationService.status` returns a :class:`ServiceStatus`:
frozen, plain numbers and tuples, taken at one instant of the service clock. Whoever
reports on the service (the MQTT bridge's state, telemetry and metrics topics, the demo's
live progress line) reads this and nothing else of it.

Times in seconds on the service clock; positions (m) and velocities (m/s) ENU in the
common frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gcs.service.recorder import MetricSample

EVENTS_KEPT = 64
"""Events a snapshot carries (:attr:`ServiceStatus.events`)."""


@dataclass(frozen=True)
class VehicleHealth:
    """One vehicle as the service sees it."""

    sysid: int
    alive: bool
    """In its neighbours' sets (link health with hysteresis)."""
    sample_time_s: float
    """Time of its newest sample (NaN or -inf: none yet)."""
    position_m: tuple[float, float, float] | None
    velocity_mps: tuple[float, float, float] | None
    link_age_s: float
    """Now − the newest sample's time (not clipped: a negative age is a clock error)."""
    loss_fraction: float
    rejected: int
    """Telemetry refused by the plausibility gate, all kinds."""
    reboots: int
    mode: str | None = None
    """The flight mode its newest HEARTBEAT reports (``OFFBOARD``, ``HOLD``, ...), or None."""

    @property
    def heard(self) -> bool:
        """A sample of it is in hand."""
        return math.isfinite(self.sample_time_s)


class _BuiltOnRead(Sequence):
    """A tuple of frozen objects held as columns, each object built when first read
    (``_item``; ``_built`` keeps it): indexing, iteration, equality and hashing are a
    tuple's. ``_ROW`` and ``_ROWS`` name an element and the elements (errors, repr)."""

    __slots__ = ("_built", "_lists")
    _ROW = "row"
    _ROWS = "rows"

    def __len__(self) -> int:
        return len(self._built)

    def _item(self, i: int):
        raise NotImplementedError

    def __getitem__(self, i):
        if isinstance(i, slice):
            return tuple(self._item(k) for k in range(*i.indices(len(self))))
        n = len(self)
        k = i.__index__()
        if not -n <= k < n:
            raise IndexError(f"{self._ROW} index out of range")
        return self._item(k % n if k < 0 else k)

    def __iter__(self):
        return (self._item(k) for k in range(len(self)))

    def __eq__(self, other) -> bool:
        if isinstance(other, (type(self), tuple)):
            return tuple(self) == tuple(other)
        return NotImplemented

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)} {self._ROWS})"


class FleetHealth(_BuiltOnRead):
    """Every vehicle's :class:`VehicleHealth`, fleet order, kept as (n,) columns: an
    object is built only for the vehicles someone reads one by one (issue 12: building
    all 1000 cost 3-4 ms a snapshot, several snapshots a second for the live view and
    MQTT, which mostly want counts and columns). Indexing, iteration and equality are a
    tuple's; the columns are read-only copies taken at the snapshot's instant.

    Columns: ``sysid`` (n,) int, ``alive`` (n,) bool, ``sample_time_s`` (n,) s,
    ``has_state`` (n,) bool, ``position_m`` and ``velocity_mps`` (n, 3) ENU (NaN where the
    object's field is None: the service's objects have both where ``has_state``, neither
    elsewhere), ``link_age_s`` (n,) s, ``loss_fraction`` (n,), ``rejected`` and
    ``reboots`` (n,) int, ``mode`` (n,) tuple of str or None.
    """

    __slots__ = (
        "_reads",
        "alive",
        "has_state",
        "link_age_s",
        "loss_fraction",
        "mode",
        "position_m",
        "reboots",
        "rejected",
        "sample_time_s",
        "sysid",
        "velocity_mps",
    )
    _ROW = "vehicle"
    _ROWS = "vehicles"

    def __init__(
        self,
        sysid,
        alive,
        sample_time_s,
        has_state,
        position_m,
        velocity_mps,
        link_age_s,
        loss_fraction,
        rejected,
        reboots,
        mode,
    ) -> None:
        def col(x, dtype, shape) -> np.ndarray:
            a = np.array(x, dtype=dtype).reshape(shape)  # a copy: the snapshot's own
            a.flags.writeable = False
            return a

        n = len(sysid)
        self.sysid = col(sysid, np.int64, (n,))
        self.alive = col(alive, bool, (n,))
        self.sample_time_s = col(sample_time_s, float, (n,))
        self.has_state = col(has_state, bool, (n,))
        self.position_m = col(position_m, float, (n, 3))
        self.velocity_mps = col(velocity_mps, float, (n, 3))
        self.link_age_s = col(link_age_s, float, (n,))
        self.loss_fraction = col(loss_fraction, float, (n,))
        self.rejected = col(rejected, np.int64, (n,))
        self.reboots = col(reboots, np.int64, (n,))
        self.mode = tuple(mode)
        if len(self.mode) != n:
            raise ValueError(f"{len(self.mode)} modes for {n} vehicles")
        self._built: list[VehicleHealth | None] = [None] * n
        self._lists: tuple | None = None
        self._reads = 0

    @classmethod
    def of(cls, vehicles: Sequence[VehicleHealth]) -> FleetHealth:
        """The columns of given objects (which it then hands out as they are)."""
        if isinstance(vehicles, FleetHealth):
            return vehicles
        vs = tuple(vehicles)
        nan3 = (math.nan, math.nan, math.nan)
        out = cls(
            [v.sysid for v in vs],
            [v.alive for v in vs],
            [v.sample_time_s for v in vs],
            [v.position_m is not None for v in vs],
            [v.position_m or nan3 for v in vs],
            [v.velocity_mps or nan3 for v in vs],
            [v.link_age_s for v in vs],
            [v.loss_fraction for v in vs],
            [v.rejected for v in vs],
            [v.reboots for v in vs],
            [v.mode for v in vs],
        )
        out._built = list(vs)
        return out

    def _item(self, i: int) -> VehicleHealth:
        v = self._built[i]
        if v is None:
            v = self._from_lists(i) if self._lists is not None else self._from_row(i)
            self._built[i] = v
        return v

    BULK_AFTER = 64
    """Objects built from single rows before every column is converted to Python numbers
    at once (what a full iteration wants; a few rows want only their own)."""

    def _from_row(self, i: int) -> VehicleHealth:
        self._reads = reads = self._reads + 1
        if reads > self.BULK_AFTER:
            return self._from_lists(i)
        has = self.has_state.item(i)
        return VehicleHealth(
            self.sysid.item(i),
            self.alive.item(i),
            self.sample_time_s.item(i),
            tuple(self.position_m[i].tolist()) if has else None,
            tuple(self.velocity_mps[i].tolist()) if has else None,
            self.link_age_s.item(i),
            self.loss_fraction.item(i),
            self.rejected.item(i),
            self.reboots.item(i),
            self.mode[i],
        )

    def _from_lists(self, i: int) -> VehicleHealth:
        if self._lists is None:  # one conversion of every column to Python numbers
            self._lists = (
                self.sysid.tolist(),
                self.alive.tolist(),
                self.sample_time_s.tolist(),
                self.has_state.tolist(),
                self.position_m.tolist(),
                self.velocity_mps.tolist(),
                self.link_age_s.tolist(),
                self.loss_fraction.tolist(),
                self.rejected.tolist(),
                self.reboots.tolist(),
            )
        sy, al, ts, hs, pos, vel, age, loss, rej, reb = self._lists
        has = hs[i]
        return VehicleHealth(
            sy[i],
            al[i],
            ts[i],
            tuple(pos[i]) if has else None,
            tuple(vel[i]) if has else None,
            age[i],
            loss[i],
            rej[i],
            reb[i],
            self.mode[i],
        )


@dataclass(frozen=True)
class EdgeDelay:
    """A live link of the network: ``dst``'s law reads ``src`` (sysids) ``delay_s`` old
    (the mission's τ_ij injected now; the telemetry's own age comes on top)."""

    src: int
    dst: int
    delay_s: float


class EdgeDelays(_BuiltOnRead):
    """The live links as columns ``src``, ``dst`` (sysids, (E,) int) and ``delay_s``
    ((E,) s), read-only copies; an :class:`EdgeDelay` is built only where one is read
    (a dense topology at 1000 vehicles has thousands). Indexing, iteration and equality
    are a tuple's."""

    __slots__ = ("delay_s", "dst", "src")
    _ROW = "edge"
    _ROWS = "links"

    def __init__(self, src, dst, delay_s) -> None:
        def col(x, dtype) -> np.ndarray:
            a = np.array(x, dtype=dtype).reshape(-1)
            a.flags.writeable = False
            return a

        self.src = col(src, np.int64)
        self.dst = col(dst, np.int64)
        self.delay_s = col(delay_s, float)
        if not self.src.size == self.dst.size == self.delay_s.size:
            raise ValueError("edge columns of different lengths")
        self._built: list[EdgeDelay | None] = [None] * self.src.size
        self._lists: tuple | None = None

    @classmethod
    def of(cls, edges: Sequence[EdgeDelay]) -> EdgeDelays:
        """The columns of given objects (which it then hands out as they are)."""
        if isinstance(edges, EdgeDelays):
            return edges
        es = tuple(edges)
        out = cls([e.src for e in es], [e.dst for e in es], [e.delay_s for e in es])
        out._built = list(es)
        return out

    def _item(self, i: int) -> EdgeDelay:
        e = self._built[i]
        if e is None:
            if self._lists is None:
                self._lists = (self.src.tolist(), self.dst.tolist(), self.delay_s.tolist())
            s, d, t = self._lists
            e = self._built[i] = EdgeDelay(s[i], d[i], t[i])
        return e


@dataclass(frozen=True)
class FleetKinematics:
    """Every vehicle's newest tracked state, fleet order: what the telemetry reads, five
    columns of :class:`FleetHealth` without the rest of a :class:`ServiceStatus` (which
    costs ~1 ms at 1000 vehicles: links, edges, targets). ``sysid`` (n,) int;
    ``sample_time_s`` (n,) s, not finite for a vehicle never heard; ``position_m`` and
    ``velocity_mps`` (n, 3) ENU, NaN where never heard; ``link_age_s`` (n,) s."""

    sysid: np.ndarray
    sample_time_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    link_age_s: np.ndarray

    @staticmethod
    def of(
        now: float, ids: Sequence[int], times: np.ndarray, states: np.ndarray
    ) -> FleetKinematics:
        """From a track store's newest times (n,) and states (n, 6) at service time ``now``,
        as :meth:`FormationService.status` reads them."""
        times = np.asarray(times, dtype=float)
        heard = np.isfinite(times)[:, None]
        return FleetKinematics(
            np.asarray(ids, dtype=int),
            times,
            np.where(heard, states[:, :3], np.nan),
            np.where(heard, states[:, 3:], np.nan),
            now - times,
        )


@dataclass(frozen=True)
class LinkReport:
    """What the metrics message reads (``P/metrics``): the columns of
    :class:`ServiceStatus` it needs, without the rest (its per-link modes, the targets,
    the events; issue 12). ``sysid``, ``link_age_s`` (s), ``loss_fraction``,
    ``rejected``, ``reboots``: (n,) as :class:`FleetHealth`'s, fleet order."""

    metrics: MetricSample | None
    topology: str | None
    sysid: np.ndarray
    link_age_s: np.ndarray
    loss_fraction: np.ndarray
    rejected: np.ndarray
    reboots: np.ndarray
    edges: EdgeDelays
    telemetry_rejected: tuple[tuple[str, int], ...]
    setpoints_guarded: int


@dataclass(frozen=True)
class FlightState:
    """What the retained state message reads (``P/state``): :class:`ServiceStatus`'s
    fields of it, ``sysid`` and ``alive`` (n,) fleet order."""

    mission: str
    flying: bool
    mission_time_s: float | None
    phase_index: int | None
    topology: str | None
    sysid: np.ndarray
    alive: np.ndarray

    @property
    def vehicles_online(self) -> list[int]:
        """Sysids of the vehicles in their neighbours' sets."""
        return self.sysid[self.alive].tolist()


@dataclass(frozen=True)
class ServiceStatus:
    """The service at service time ``now_s``."""

    now_s: float
    mission: str
    flying: bool
    """Taken over (flying the mission), not still connecting or engaging."""
    mission_time_s: float | None
    phase_index: int | None
    topology: str | None
    vehicles: FleetHealth
    """Every vehicle, fleet order (given a tuple of :class:`VehicleHealth`, its columns
    are taken from them)."""
    metrics: MetricSample | None
    """The newest point of the formation/velocity/altitude error series."""
    edges: EdgeDelays
    """The live links (given a tuple of :class:`EdgeDelay`, its columns are taken)."""
    telemetry_rejected: tuple[tuple[str, int], ...]
    """Refused telemetry by kind, all links."""
    setpoints_guarded: int
    control_ticks: int
    skipped_ticks: int
    """Step slots with no control tick (the vehicles held the previous setpoint)."""
    stopped_by: str | None
    operator_hold: bool = False
    """An operator's HOLD is in force (:meth:`FormationService.operator_hold`)."""
    leader_m: tuple[float, float, float] | None = None
    """The virtual leader ξ_0 at mission time (None before takeover)."""
    targets_m: tuple[tuple[float, float, float], ...] = ()
    """Every vehicle's target ξ_0 + r_i in the formation in force, fleet order (empty
    before takeover)."""
    events: tuple[dict, ...] = ()
    """The newest :data:`EVENTS_KEPT` events of the flight (link lost or rejoined, no
    spanning tree, reboot, operator HOLD/resume), oldest first; ``t`` in mission time."""
    events_total: int = 0
    """Events so far (the index of ``events[-1]`` is ``events_total - 1``)."""
    offboard_losses: int = 0
    """Vehicles that left OFFBOARD during the mission without an operator's HOLD."""

    def __post_init__(self) -> None:
        if not isinstance(self.vehicles, FleetHealth):
            object.__setattr__(self, "vehicles", FleetHealth.of(self.vehicles))
        if not isinstance(self.edges, EdgeDelays):
            object.__setattr__(self, "edges", EdgeDelays.of(self.edges))

    @property
    def overruns(self) -> int:
        """The former name of :attr:`skipped_ticks`."""
        return self.skipped_ticks

    @property
    def vehicles_online(self) -> list[int]:
        """Sysids of the vehicles in their neighbours' sets."""
        vs = self.vehicles
        return vs.sysid[vs.alive].tolist()

    def link_report(self) -> LinkReport:
        """Its :class:`LinkReport` (what a service's own ``link_report()`` gives)."""
        vs = self.vehicles
        return LinkReport(
            self.metrics,
            self.topology,
            vs.sysid,
            vs.link_age_s,
            vs.loss_fraction,
            vs.rejected,
            vs.reboots,
            self.edges,
            self.telemetry_rejected,
            self.setpoints_guarded,
        )

    def flight_state(self) -> FlightState:
        """Its :class:`FlightState` (what a service's own ``flight_state()`` gives)."""
        vs = self.vehicles
        return FlightState(
            self.mission,
            self.flying,
            self.mission_time_s,
            self.phase_index,
            self.topology,
            vs.sysid,
            vs.alive,
        )
