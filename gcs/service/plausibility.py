"""Is a vehicle's telemetry plausible, and is a setpoint safe to send? (pure: no I/O)

The formation service trusts nothing that arrives on a vehicle's port. This module holds
the checks, as small state machines over numbers the link hands in, so that they can be
unit-tested and fuzzed without sockets:

* :class:`TelemetryGate`: one per link. A LOCAL_POSITION_NED sample (already mapped to the
  service clock through the link's TIMESYNC offset and into the common ENU frame) is
  accepted only if it is finite, within ``max_range_m`` of the origin, not from the far
  future or far past of the service clock, its velocity is within the vehicle's limits
  (plus a margin) and its position is reachable from the last accepted sample
  (|Δp| ≤ v_max·|Δt| + margin, separately horizontally and vertically). Every refusal is
  counted by kind (:data:`REJECT_KINDS`).
* :class:`RebootDetector`: one per link. A TIMESYNC exchange whose offset is far from the
  estimate is an outlier (refused, counted) unless two consecutive exchanges agree on an
  offset that moved *backwards* by more than ``reboot_jump_s``: the vehicle's boot clock
  restarted (a reboot), and the link then re-synchronises.
* :class:`StreamWatchdog`: one per link. While heartbeats continue but no position sample
  was accepted for ``timeout`` s, says when to re-request the stream (exponential backoff).
* :func:`guard_setpoints`: the last check before a setpoint is encoded: non-finite rows or
  rows outside the mission's limits (speed band, climb rate, altitude bounds) are replaced
  by the nearest feasible setpoint, or the last feasible one, or not sent at all.

Units: seconds, metres, m/s; positions ENU (x east, y north, z up) in the common frame.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

REJECT_KINDS = (
    "non_finite",  # a NaN or infinite field
    "sysid",  # a frame from another system id on this vehicle's link
    "compid",  # position or home from a component other than the autopilot (1)
    "peer",  # from a UDP address other than the vehicle's
    "range",  # position/velocity/home beyond any physical bound
    "future",  # sample time ahead of the service clock by more than future_s
    "past",  # sample time behind the service clock by more than past_s
    "velocity",  # reported velocity beyond the vehicle's limits + margin
    "teleport",  # position not reachable from the last accepted sample
    "home_change",  # HOME_POSITION changed without a detected reboot
    "timesync",  # a TIMESYNC answer far from the estimate (not a reboot)
)
"""Kinds of refused telemetry, as counted per link."""

GUARD_KINDS = ("non_finite", "speed", "climb", "altitude")
"""Kinds of setpoints the last guard did not send as computed."""

FALLBACK_SPEED = 150.0
"""m/s used for the horizontal bound where the mission's v_max is infinite (no limit)."""
FALLBACK_CLIMB = 50.0
"""m/s used for the vertical bound where the mission's climb rate is unbounded."""


@dataclass(frozen=True)
class GateBounds:
    """The plausibility bounds of one vehicle (see the module docstring).

    ``v_max`` and ``vz_max`` are the vehicle's own limits (horizontal speed, |climb
    rate|); the margins absorb estimator noise and one lost sample's worth of slack.
    """

    v_max: float
    vz_max: float
    speed_margin: float = 5.0
    """m/s allowed above the limits for a reported velocity."""
    position_margin: float = 5.0
    """m allowed beyond v·|Δt| between two samples (GNSS/estimator jumps)."""
    future_s: float = 0.5
    """A sample may be at most this far ahead of the service clock (clock-estimate error
    is at most half a round trip; 0.5 s is far beyond loopback or radio links)."""
    past_s: float = 10.0
    """A sample older than this on arrival is refused (5 × the default link timeout)."""
    max_range_m: float = 100_000.0
    """No position or home farther than this from the common origin."""
    reanchor_after: int = 25
    """Consecutive teleport refusals that agree with each other (and no accepted sample in
    between) after which the gate takes the new track: the vehicle really is there (e.g.
    its estimator reset). An injector can't do this while the honest stream flows."""
    reboot_jump_s: float = 1.0
    """A TIMESYNC offset this far from the estimate is an outlier (or a reboot)."""
    reboot_agree_s: float = 0.1
    """Two backwards-jumped exchanges agreeing within this confirm a reboot."""

    @classmethod
    def from_limits(cls, limits, **kw) -> GateBounds:
        """Bounds from a mission's :class:`gcs.core.scenario.Limits` (the vehicles' limits)."""
        v = float(limits.v_max)
        vz = max(abs(float(limits.zdot_min)), abs(float(limits.zdot_max)))
        return cls(
            v_max=v if math.isfinite(v) else FALLBACK_SPEED,
            vz_max=vz if math.isfinite(vz) else FALLBACK_CLIMB,
            **kw,
        )


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class TelemetryGate:
    """Accepts or refuses one link's position samples; counts refusals by kind."""

    def __init__(self, bounds: GateBounds) -> None:
        self.bounds = bounds
        self.counts: Counter[str] = Counter()
        self.accepted = 0
        self.reanchored = 0
        self._last: tuple[float, np.ndarray] | None = None  # (t, (6,) state), newest
        self._cand: tuple[float, np.ndarray] | None = None  # last teleport refusal
        self._chain = 0

    def refuse(self, kind: str) -> str:
        """Count a refusal of ``kind`` (one of :data:`REJECT_KINDS`) and return it."""
        self.counts[kind] += 1
        return kind

    def reset(self) -> None:
        """Forget the last accepted sample (after a reboot: the next one starts a track)."""
        self._last = None
        self._cand = None
        self._chain = 0

    def _reachable(self, a: tuple[float, np.ndarray], t: float, s: np.ndarray) -> bool:
        b = self.bounds
        dt = abs(t - a[0])
        d = s[:3] - a[1][:3]
        return (
            math.hypot(d[0], d[1]) <= b.v_max * dt + b.position_margin
            and abs(d[2]) <= b.vz_max * dt + b.position_margin
        )

    def _sample_kind(self, t: float, state: np.ndarray, now: float) -> str:
        """The refusal kind of a sample on its own ('' when it is plausible alone)."""
        b = self.bounds
        x, y, z, vx, vy, vz = (float(v) for v in state)
        kind = ""
        if not _finite(t, x, y, z, vx, vy, vz):
            kind = "non_finite"
        elif math.sqrt(x * x + y * y + z * z) > b.max_range_m:
            kind = "range"
        elif now - t < -b.future_s:
            kind = "future"
        elif now - t > b.past_s:
            kind = "past"
        elif math.hypot(vx, vy) > b.v_max + b.speed_margin or abs(vz) > b.vz_max + b.speed_margin:
            kind = "velocity"
        return kind

    def check(self, t: float, state: np.ndarray, now: float) -> str | None:
        """Sample (6,) ENU state ξ, ζ at service time t, arrived at ``now``.

        Returns None when accepted (and remembered), else the refusal kind (counted).
        """
        b = self.bounds
        kind = self._sample_kind(t, state, now)
        if kind:
            return self.refuse(kind)
        last = self._last
        if last is not None and not self._reachable(last, t, state):
            cand = self._cand
            if cand is not None and self._reachable(cand, t, state):
                self._chain += 1
            else:
                self._chain = 1
            self._cand = (t, state.copy())
            if self._chain < b.reanchor_after:
                return self.refuse("teleport")
            self.reanchored += 1  # a consistent new track with nothing else flowing: take it
        self._chain = 0
        self._cand = None
        if last is None or t > last[0]:
            self._last = (t, state.copy())
        self.accepted += 1
        return None


def home_plausible(lat: float, lon: float, alt: float, enu: np.ndarray, max_range: float) -> str:
    """'' when a home (deg, deg, m; and its (3,) ENU position) is plausible, else a kind."""
    if not _finite(lat, lon, alt, *(float(v) for v in enu)):
        return "non_finite"
    if abs(lat) > 90 or abs(lon) > 180 or abs(alt) > 100_000:
        return "range"
    if float(np.linalg.norm(enu)) > max_range:
        return "range"
    return ""


class RebootDetector:
    """Tells TIMESYNC outliers from a vehicle reboot (its boot clock restarting).

    :meth:`exchange` gets each exchange's offset (vehicle − service, s), the current
    estimate (None before the first) and ``evidence``: whether the vehicle's own position
    stream agrees that the estimate is wrong (its last ``evidence_samples`` samples were
    all refused as far past/future and the newest fits the new offset; see
    :meth:`fits`). Returns ``"ok"`` (feed it to the estimator), ``"outlier"`` (refuse it),
    ``"reboot"`` (the boot clock went backwards: re-synchronise, a new home is allowed) or
    ``"resync"`` (the estimate was wrong the other way: re-synchronise, nothing else).
    Two exchanges and the position stream must agree, so neither spoofed TIMESYNC
    answers nor spoofed positions alone can move the clock while the honest stream flows.
    """

    def __init__(self, bounds: GateBounds) -> None:
        self.bounds = bounds
        self._pending: float | None = None  # offset of a backwards jump awaiting a second
        self.reboots = 0

    evidence_samples = 3

    def fits(self, boot_s: float, arrival: float, offset: float) -> bool:
        """Would a sample stamped ``boot_s`` (vehicle clock) that arrived at ``arrival``
        be neither far future nor far past under ``offset``?"""
        age = arrival - (boot_s - offset)
        return -self.bounds.future_s <= age <= self.bounds.past_s

    def exchange(self, offset: float, estimate: float | None, evidence: bool = False) -> str:
        b = self.bounds
        if not math.isfinite(offset):
            return "outlier"
        if estimate is None or abs(offset - estimate) <= b.reboot_jump_s:
            self._pending = None
            return "ok"
        pending = self._pending
        self._pending = offset
        if pending is None or abs(offset - pending) > b.reboot_agree_s or not evidence:
            return "outlier"
        self._pending = None
        if offset > estimate:
            return "resync"  # a boot clock never jumps forward: our estimate was wrong
        self.reboots += 1
        return "reboot"


class StreamWatchdog:
    """When to re-request a position stream that stopped while heartbeats continue.

    Backoff doubles from ``first`` up to ``longest`` s while the stream stays silent and
    resets once samples flow again. ``requests`` counts the re-requests.
    """

    def __init__(self, timeout: float = 0.5, first: float = 0.5, longest: float = 8.0) -> None:
        self.timeout = timeout
        self.first = first
        self.longest = longest
        self._backoff = first
        self._next = -math.inf
        self.requests = 0

    @property
    def idle(self) -> bool:
        """No re-request outstanding: nothing to reset when samples flow (``due`` would
        change nothing while they do)."""
        return self._next == -math.inf and self._backoff == self.first

    def due(self, now: float, last_heartbeat: float, last_sample: float, hb_timeout: float) -> bool:
        """True when a re-request should be sent now (and counts it)."""
        if now - last_sample <= self.timeout:
            self._backoff = self.first
            self._next = -math.inf
            return False
        if now - last_heartbeat > hb_timeout or now < self._next:
            return False  # the vehicle itself is silent, or we asked recently
        self._next = now + self._backoff
        self._backoff = min(2.0 * self._backoff, self.longest)
        self.requests += 1
        return True


@dataclass(frozen=True)
class SetpointBounds:
    """What a velocity + altitude setpoint may ask (the mission's limits, SI units).

    The climb check is on the altitude step the autopilot is asked for: z_c − z must lie
    in [ż_min, ż_max] · ``climb_horizon`` ± ``climb_margin``, i.e. the altitude setpoint is
    reachable within ``climb_horizon`` seconds at the mission's climb-rate limits. (The
    consensus law's own steps stay far inside it: at most 33 m in the paper's section-4
    flight from its initial state, against 65 m allowed; its altitude references are not
    rate limited, so a bound per step would refuse the law itself.) Altitudes are above
    the vehicle's home (AGL), in [alt_min, alt_max].
    """

    v_min: float
    v_max: float
    zdot_min: float
    zdot_max: float
    alt_min: float = 0.0
    alt_max: float = 10_000.0
    tol: float = 1e-6
    """Relative slack on the speed band (the controller's own clamp hits it exactly)."""
    climb_horizon: float = 2.0
    """s of maximum climb rate an altitude setpoint may be away from the vehicle."""
    climb_margin: float = 5.0
    """m added on either side of the climb window."""
    speed_band: bool = True
    """Keep the horizontal speed reference |v_c| in [v_min, v_max] (what PX4 and the SITL
    vehicles do with an out-of-band setpoint anyway). The consensus law itself asks for
    references outside the band in hard turns and accelerations (|v_c| = |v + τ_v u|, the
    realised state stays inside it: docs/paper.md); False sends them unchanged, for a
    simulated plant without a setpoint clamp (SIM_CLAMP_SP=0) that is to reproduce the
    offline simulator exactly."""

    @classmethod
    def from_scenario(cls, sc, **kw) -> SetpointBounds:
        """The bounds of mission ``sc``: its speed and climb-rate limits, and its altitude
        floor (``safety.min_altitude``) as ``alt_min`` unless given."""
        lim = sc.limits
        kw.setdefault("alt_min", max(0.0, sc.min_altitude))
        return cls(
            v_min=float(lim.v_min),
            v_max=float(lim.v_max),
            zdot_min=float(lim.zdot_min),
            zdot_max=float(lim.zdot_max),
            **kw,
        )


def guard_setpoints(
    refs: np.ndarray,
    state: np.ndarray,
    home_up: np.ndarray,
    last_ok: np.ndarray,
    b: SetpointBounds,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The last check on references before they are encoded.

    Args:
        refs: (n, 3) references: horizontal velocity (vE, vN) m/s and altitude z_c m
            (common ENU frame).
        state: (n, 6) the vehicles' predicted states (ξ, ζ), for the climb check and a
            hold where nothing feasible is known.
        home_up: (n,) each vehicle's home height in the common frame (m).
        last_ok: (n, 3) the last references sent to each vehicle (NaN where none).
        b: the bounds.

    Returns:
        (out, sendable, flags): ``out`` (n, 3) the references to send; ``sendable`` (n,)
        False where no finite feasible setpoint exists (send nothing); ``flags`` per kind
        of :data:`GUARD_KINDS` an (n,) bool mask of the rows changed for that reason.
        Rows that pass are returned bit for bit unchanged.
    """
    out, sendable, hit = _guard(refs, state, home_up, last_ok, b)
    n = out.shape[0]
    flags = {k: hit[k] if k in hit else np.zeros(n, dtype=bool) for k in GUARD_KINDS}
    return out, sendable, flags


def _guard(refs, state, home_up, last_ok, b: SetpointBounds):
    """:func:`guard_setpoints` with ``flags`` holding only the kinds some row was changed
    for (the others' masks would be all False)."""
    refs = np.asarray(refs, dtype=float)
    out = refs.copy()
    flags: dict[str, np.ndarray] = {}
    bad = ~np.isfinite(refs).all(axis=1)
    if bad.any():
        flags["non_finite"] = bad
        last_good = np.isfinite(last_ok).all(axis=1)
        hold = np.concatenate([state[:, 3:5], state[:, 2:3]], axis=1)
        out[bad] = np.where(last_good[bad, None], last_ok[bad], hold[bad])
    sendable = np.isfinite(out).all(axis=1) & np.isfinite(home_up)
    # speed band, keeping direction; a zero speed goes along the vehicle's velocity, or east
    sp = np.hypot(out[:, 0], out[:, 1])
    lo = sendable & (sp < b.v_min * (1 - b.tol)) & b.speed_band
    hi = sendable & (sp > b.v_max * (1 + b.tol)) & b.speed_band
    if (lo | hi).any():
        flags["speed"] = lo | hi
        target = np.where(hi, b.v_max, b.v_min)
        along = np.where((sp > 1e-9)[:, None], out[:, :2], state[:, 3:5])
        norm = np.hypot(along[:, 0], along[:, 1])
        along = np.where((np.isfinite(norm) & (norm > 1e-9))[:, None], along, [1.0, 0.0])
        norm = np.hypot(along[:, 0], along[:, 1])
        fix = lo | hi
        out[fix, :2] = along[fix] * (target[fix] / norm[fix])[:, None]
    # altitude bounds (above home), then climb rate relative to the predicted altitude
    agl = out[:, 2] - home_up
    clip = sendable & ((agl < b.alt_min) | (agl > b.alt_max))
    if clip.any():
        flags["altitude"] = clip
        out[clip, 2] = home_up[clip] + np.clip(agl[clip], b.alt_min, b.alt_max)
    z = state[:, 2]
    dz_lo = b.zdot_min * b.climb_horizon - b.climb_margin
    dz_hi = b.zdot_max * b.climb_horizon + b.climb_margin
    dz = out[:, 2] - z
    climb = sendable & np.isfinite(z) & ((dz < dz_lo) | (dz > dz_hi))
    if climb.any():
        flags["climb"] = climb
        zc = z[climb] + np.clip(dz[climb], dz_lo, dz_hi)
        # stay within the altitude bounds after the climb clamp too
        out[climb, 2] = np.clip(zc, home_up[climb] + b.alt_min, home_up[climb] + b.alt_max)
    return out, sendable, flags


class SetpointGuard:
    """:func:`guard_setpoints` with memory: the last feasible references per vehicle,
    counts per vehicle and kind, and one warning per vehicle and kind through ``warn``
    (an injected logger-like object with ``warning``; the counters say the rest)."""

    def __init__(self, scenario, warn=None, **bounds_kw) -> None:
        self.bounds = SetpointBounds.from_scenario(scenario, **bounds_kw)
        n = scenario.n
        self.ids = tuple(scenario.vehicle_ids)
        self.last_ok = np.full((n, 3), np.nan)
        self.counts = np.zeros((n, len(GUARD_KINDS)), dtype=np.int64)
        self.unsent = np.zeros(n, dtype=np.int64)
        self._warn = warn
        self._told: set[tuple[int, str]] = set()
        self.jit = None
        """:mod:`gcs.service.guardjit` (numba kernels): its test first, numpy's guard only
        where a row changes (the same result); None: numpy's always."""

    def retarget(self, scenario, **bounds_kw) -> None:
        """Guard the limits of a new mission (same fleet) from now on."""
        self.bounds = SetpointBounds.from_scenario(scenario, **bounds_kw)

    def check(
        self, refs: np.ndarray, state: np.ndarray, home_up: np.ndarray, send: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """References (n, 3) safe to send and the (n,) mask of rows that may be sent, for
        the rows ``send`` (n,) that were going out."""
        if self.jit is not None:  # no row changes: the bookkeeping in the same pass
            got = self._quiet(refs, state, home_up, send)
            if got is not None:
                return got
        out, ok, flags = _guard(refs, state, home_up, self.last_ok, self.bounds)
        ok = ok & send
        for c, kind in enumerate(GUARD_KINDS):
            if kind not in flags:  # (no row changed for it)
                continue
            hit = flags[kind] & send
            if not hit.any():
                continue
            self.counts[:, c] += hit
            for i in np.nonzero(hit)[0].tolist():
                if (i, kind) not in self._told and self._warn is not None:
                    self._told.add((i, kind))
                    self._warn.warning(
                        "vehicle %d: setpoint %s not sent as computed (%s; %s): counted, "
                        "further ones silently",
                        self.ids[i],
                        np.round(refs[i], 3).tolist(),
                        kind,
                        "replaced by a feasible one" if ok[i] else "nothing sent",
                    )
        self.unsent += send & ~ok
        if ok.all():
            self.last_ok[:] = out
        else:
            self.last_ok[ok] = out[ok]
        return out, ok

    def _quiet(self, refs, state, home_up, send):
        """:meth:`check` by :func:`gcs.service.guardjit.guard_quiet` (:attr:`jit`) when no
        row changes: (the references as they are, the rows that go); None otherwise
        (nothing counted or kept yet: numpy's guard then)."""
        b = self.bounds
        refs = np.asarray(refs, dtype=float)
        ok = np.empty(refs.shape[0], dtype=bool)
        if not self.jit.guard_quiet(
            np.ascontiguousarray(refs), np.ascontiguousarray(state, dtype=float),
            np.ascontiguousarray(home_up, dtype=float), bool(b.speed_band),
            b.v_min * (1 - b.tol), b.v_max * (1 + b.tol), float(b.alt_min),
            float(b.alt_max), b.zdot_min * b.climb_horizon - b.climb_margin,
            b.zdot_max * b.climb_horizon + b.climb_margin,
            np.ascontiguousarray(send, dtype=bool), ok, self.unsent, self.last_ok,
        ):  # fmt: skip
            return None
        return refs.copy(), ok

    def total(self) -> int:
        """Setpoints not sent as computed, all vehicles and kinds."""
        return int(self.counts.sum())

    def as_dict(self, ids) -> dict:
        """Counts for the run record: totals per kind and per vehicle id."""
        return {
            "total": {k: int(self.counts[:, c].sum()) for c, k in enumerate(GUARD_KINDS)},
            "unsent": int(self.unsent.sum()),
            "per_vehicle": {
                str(v): {k: int(self.counts[i, c]) for c, k in enumerate(GUARD_KINDS)}
                for i, v in enumerate(ids)
            },
        }
