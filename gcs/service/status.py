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
from dataclasses import dataclass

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


@dataclass(frozen=True)
class EdgeDelay:
    """A live link of the network: ``dst``'s law reads ``src`` (sysids) ``delay_s`` old
    (the mission's τ_ij injected now; the telemetry's own age comes on top)."""

    src: int
    dst: int
    delay_s: float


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
    vehicles: tuple[VehicleHealth, ...]
    metrics: MetricSample | None
    """The newest point of the formation/velocity/altitude error series."""
    edges: tuple[EdgeDelay, ...]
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

    @property
    def overruns(self) -> int:
        """The former name of :attr:`skipped_ticks`."""
        return self.skipped_ticks

    @property
    def vehicles_online(self) -> list[int]:
        """Sysids of the vehicles in their neighbours' sets."""
        return [v.sysid for v in self.vehicles if v.alive]
