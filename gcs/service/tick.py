"""The control tick: prediction, the consensus controller and the last setpoint guard.

:class:`ControlTick` turns the telemetry tracks into the fleet's references for one step,
with no socket, task or clock of its own: the service calls it at the tick's step time
``t`` (service clock, s) with the link-health mask, and sends what it returns. In order:

1. :meth:`ControlTick.observe_lag`: every vehicle's newest step (two consecutive samples)
   teaches the uplink-lag estimator (:class:`gcs.core.predict.LagEstimator`; in lockstep
   the lag is known, :class:`KnownLag`);
2. a pending mission switch restarts the controller from the predicted fleet state
   (:meth:`ControlTick.retarget`);
3. the neighbour sets follow link health (:class:`NeighbourWatch`: topology switches,
   lost spanning trees);
4. the network's rows are read from the tracks at ``t − τ_ij`` (the mission's
   inter-vehicle delays, injected), every vehicle's own state is predicted to the step
   the setpoint takes effect (:meth:`ControlTick.predict`: the Eq. 5 model replayed over
   the references sent, :func:`gcs.core.predict.replay_many`: the prediction and the lag
   starts of :meth:`ControlTick.lag_starts` stacked in one replay; neighbour reads past a
   vehicle's newest sample follow the same replay, :func:`gcs.core.predict.read_ahead`),
   and the pure controller
   (:class:`gcs.core.controller.FormationController`, projection and wall-clock
   feasibility included) computes the references;
5. :meth:`ControlTick.guard`: the last check before encoding
   (:class:`gcs.service.plausibility.SetpointGuard`).

References are (n, 3) ENU: vx, vy (m/s) and altitude z (m) in the common frame.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from gcs.core.climbrate import WALL_CLOCK_SLIP, SetpointForm, wall_clock_slip
from gcs.core.controller import MAX_CLIMB_RATE_SLACK, FormationController, Links
from gcs.core.graph import has_spanning_tree
from gcs.core.kernels import Kernels
from gcs.core.predict import (
    FollowLog,
    LagEstimator,
    Predictor,
    RefsHistory,
    predict_path,
    read_ahead,
    replay_many,
    steady_refs,
)
from gcs.core.scenario import Mode, Projection, Scenario
from gcs.core.tracks import TrackStore, is_every_row
from gcs.service.plausibility import SetpointGuard

log = logging.getLogger("gcs.service")

CONTROLLER_OPTIONS = {
    "timing_robust": "auto",
    "timing_slack": WALL_CLOCK_SLIP,
    "climb_rate": True,
    "hold_safe": True,
}
"""How the service builds its controller on the wall clock: hold-safe climb-rate setpoints
and hold-safe horizontal velocity setpoints (every limit kept however long one is held,
|v_c| inside the speed band so the autopilot's and the last guard's clamps never change
it) whose every limit also holds when they take effect up to WALL_CLOCK_SLIP_S (0.2 s)
early or late (``timing_slack`` here is its 20 steps at Δt 0.01; :func:`controller_options`
gives the steps of the mission's Δt) (tangential projection; gcs.core.robust,
gcs.core.climbrate, gcs.core.holdsafe).
``simulate(sc, **CONTROLLER_OPTIONS)`` flies the same law offline. In lockstep a setpoint
takes effect exactly at the step it is for, so the service flies the plain law there
(:func:`controller_options`), the offline simulator's default."""


def controller_options(
    lockstep: bool, timing_robust: bool | None = None, dt: float | None = None
) -> dict:
    """The controller options of a service run: :data:`CONTROLLER_OPTIONS` on the wall
    clock, the plain law in lockstep; ``timing_robust`` True or False says so explicitly
    (lockstep over lossy links: a lost setpoint leaves the previous one in force a second
    step, which is the robust set's held case). ``dt``: the mission's step; the slack is
    then :func:`gcs.core.climbrate.wall_clock_slip` of it (0.2 s in steps; 20 at 0.01 s,
    10 at 0.02 s), else the Δt 0.01 value."""
    robust = (not lockstep) if timing_robust is None else timing_robust
    if not robust:
        return {}
    opts = dict(CONTROLLER_OPTIONS)
    if dt is not None:
        opts["timing_slack"] = wall_clock_slip(dt, MAX_CLIMB_RATE_SLACK)
    return opts


SINCE_EVER = -1e300
"""A follow switch dated before any sample (a vehicle engaged by a direct write)."""

OFFBOARD_LOSS_T = 0.5
"""s: the vehicles' offboard-loss timeout until a vehicle tells its own (PX4 COM_OF_LOSS_T;
0.5 s is the simulated vehicles' default, PX4's own is 1.0 s in current releases): one that
receives no setpoint for longer fails safe to HOLD (:mod:`gcs.service.failsafe_params`
reads every vehicle's value before takeover)."""

GUIDED_TIMEOUT_T = 3.0
"""s: ArduCopter's GUID_TIMEOUT default: a Copter that receives no setpoint for longer
stops (velocity target zero) and stays in GUIDED."""

OTHER_LAG_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
"""Wall clock: uplink lags other than the estimated one that every setpoint is made
feasible for too (:meth:`ControlTick.lag_starts`), as fractions of the slip
(:func:`other_lags`). Under load the lag a vehicle shows flips by up to the estimator's
range (11 steps estimated against 3 seen in the demo at 0.16x real time); the robust set's
own slip keeps the vehicle on the predicted path, but with another lag every earlier
setpoint took effect differently too and the vehicle is off that path: up to 1.5 m/s
slower in a 5 g turn, 9 % over the heading-rate limit."""


def other_lags(slip: int) -> tuple[int, ...]:
    """The lags (steps) of :data:`OTHER_LAG_FRACTIONS` for a slip of ``slip`` steps,
    distinct, ascending: (0, 4, 8, 12, 16, 20) for 20 steps (Δt 0.01), (0, 2, …, 10) for
    10 (Δt 0.02)."""
    return tuple(sorted({round(f * slip) for f in OTHER_LAG_FRACTIONS}))


OTHER_LAGS = other_lags(WALL_CLOCK_SLIP)
""":func:`other_lags` at Δt 0.01 (the paper's step); a tick uses its mission's
(:attr:`ControlTick.other_lags`)."""


SMALL_MEDIAN = 64
"""Up to this many lags :func:`median_lag` sorts them in Python (beyond, it counts)."""


def median_lag(lag: np.ndarray) -> int:
    """``int(np.median(lag))`` of lags (n,) in whole steps, n ≥ 1, without its per-call
    cost (20 µs): the middle one, or the two middle ones' float mean truncated."""
    if lag.shape[0] > SMALL_MEDIAN and lag.dtype.kind == "i" and int(lag.min()) >= 0:
        # whole non-negative steps: the k-th smallest from the counts, no sort
        c = np.cumsum(np.bincount(lag))
        m = lag.shape[0] // 2
        hi = int(np.searchsorted(c, m, side="right"))
        if lag.shape[0] % 2:
            return hi
        return int((int(np.searchsorted(c, m - 1, side="right")) + hi) / 2)
    s = sorted(lag.tolist())
    m = len(s) // 2
    return int(s[m]) if len(s) % 2 else int((s[m - 1] + s[m]) / 2)


class KnownLag:
    """Lockstep's uplink lag: ``lead`` steps for every vehicle, by construction."""

    def __init__(self, n: int, lead: int) -> None:
        self.lag = np.full(n, int(lead), dtype=np.intp)

    def update(self, *args: object) -> None:
        """Nothing to learn (same signature as :meth:`LagEstimator.update`)."""


LOG_EACH_UP_TO = 8
"""Up to this many vehicles lost (or rejoined) at one tick get a log line each; more
(a link's whole fleet, a starved service) get one line that lists the first
:data:`LOG_LISTED` (the run's events keep every one)."""
LOG_LISTED = 20


class NeighbourWatch:
    """Notices link-health changes of the fleet (vehicles lost or rejoined) and warns
    when the union of the live graphs loses its directed spanning tree; each is logged
    and appended to ``events`` with its mission time."""

    def __init__(self, n: int, lost_after: float, rejoin_after: float, events: list) -> None:
        self.n = n
        self.lost_after = lost_after
        self.rejoin_after = rejoin_after
        self.events = events
        self._alive_prev: np.ndarray | None = None

    def update(self, sc: Scenario, tau: float, alive: np.ndarray) -> None:
        """The health mask ``alive`` (n,) at mission time ``tau`` (s) of mission ``sc``."""
        prev = self._alive_prev
        self._alive_prev = alive.copy()
        if prev is None or np.array_equal(prev, alive):
            return
        changed = np.nonzero(prev != alive)[0]
        ids = sc.vehicle_ids
        self.events.extend(
            {"t": tau, "event": "link", "vehicle": ids[i], "alive": bool(alive[i])} for i in changed
        )
        for came in (False, True):
            rows = changed[alive[changed] == came]
            what = (
                f"rejoined (after {self.rejoin_after:g} s of steady telemetry)"
                if came
                else f"lost (no telemetry for {self.lost_after:g} s)"
            )
            if len(rows) <= LOG_EACH_UP_TO:
                for i in rows:
                    log.warning(
                        "topology switch: vehicle %d %s at mission time %.2f s", ids[i], what, tau
                    )
            else:  # a whole link's fleet at once: one line, not hundreds in one tick
                shown = ", ".join(str(ids[i]) for i in rows[:LOG_LISTED])
                more = f" and {len(rows) - LOG_LISTED} more" if len(rows) > LOG_LISTED else ""
                log.warning(
                    "topology switch: %d vehicles %s at mission time %.2f s: %s%s "
                    "(each one in the run's events)",
                    len(rows),
                    what,
                    tau,
                    shown,
                    more,
                )
        seq = sc.phase_at(tau).switching.sequence
        edges = {
            e for name in seq for e in sc.topologies[name].edges if alive[e[0]] and alive[e[1]]
        }
        live = [i for i in range(self.n) if alive[i]]
        idx = {v: k for k, v in enumerate(live)}
        sub = [(idx[a], idx[b]) for a, b in edges]
        if live and not has_spanning_tree(len(live), sub):
            log.warning(
                "the union of the live graphs has no directed spanning tree at mission time %.2f s",
                tau,
            )
            self.events.append({"t": tau, "event": "no-spanning-tree"})


class ControlTick:
    """The formation law over the telemetry tracks, one step at a time (no I/O).

    Owns the controller and the mission timeline (``t0``: service time of mission time
    ``tau0``; ``t_first``: takeover), the predictor and the history of references sent,
    the uplink-lag estimate, the per-vehicle OFFBOARD flags (``engaged``, set by the
    service from the links) and the last guard. ``tracks`` is shared with the links that
    fill it; ``events`` is the recorder's event list.
    """

    def __init__(
        self,
        scenario: Scenario,
        tracks: TrackStore,
        events: list,
        *,
        mode: Mode | None = None,
        projection: Projection | None = None,
        lockstep: bool = False,
        lockstep_lead: int = 0,
        lockstep_horizon: int = 0,
        inject_delays: bool = True,
        guard_speed_band: bool = True,
        lost_after: float = 2.0,
        rejoin_after: float = 1.0,
        timing_robust: bool | None = None,
        offboard_loss: float | np.ndarray = OFFBOARD_LOSS_T,
        kernels: str | Kernels | None = None,
    ) -> None:
        n = scenario.n
        self.n = n
        self.scenario = scenario
        self.tracks = tracks
        self.events = events
        self.mode = mode
        self.projection = projection
        self.lockstep = lockstep
        self.timing_robust = timing_robust
        self.inject_delays = inject_delays
        self.guard_speed_band = guard_speed_band
        dt = scenario.dt
        ap = scenario.autopilot
        # lockstep replays from a sample `horizon` (+ lost ones) steps old to `lead` ahead
        reach = lockstep_lead + lockstep_horizon + 50 if lockstep else 0
        horizon_steps = max(100, reach)
        robust = controller_options(lockstep, timing_robust, dt)
        self.slip = wall_clock_slip(dt, MAX_CLIMB_RATE_SLACK)
        """Steps of wall-clock timing slip covered (0.2 s: WALL_CLOCK_SLIP_S)."""
        self.other_lags = other_lags(self.slip)
        """The lag starts' uplink lags (steps) on the wall clock (:func:`other_lags`)."""
        self.form = SetpointForm(bool(robust.get("climb_rate")), ap.tau_z, ap.tau_zdot, dt, n)
        """How references go on the wire and into the replay history (altitude setpoints,
        or hold-safe climb-rate ones on the wall clock: gcs.core.climbrate)."""
        self.predictor = Predictor(
            ap.tau_v,
            ap.tau_z,
            ap.tau_zdot,
            dt,
            n,
            horizon_steps,
            self.form.climb_rate,
            kernels,
        )
        """The replays' model (``kernels``: their backend, :mod:`gcs.core.kernels`; numba
        from 256 vehicles under ``auto``, the same values either way)."""
        self.kernels = kernels
        """The backend of the replays and of every controller this tick builds."""
        self.sent = RefsHistory(n, depth=max(128, horizon_steps + lockstep_lead + 10))
        """The references sent, per step: what the vehicles fly between samples."""
        # lockstep: a setpoint takes effect exactly at the step it is stamped for, so the
        # uplink lag is known, not estimated (an estimate can flip on float32 telemetry)
        self.lag: KnownLag | LagEstimator = (
            KnownLag(n, lockstep_lead) if lockstep else LagEstimator(n, self.slip)
        )
        self.at = np.full((n, 6), np.nan)
        """The predicted states (n, 6) the newest references were computed at (their
        climb rates on the wire and their replay entries are relative to these)."""
        self._lag_last = np.full(n, -np.inf)
        self.engaged = np.zeros(n, dtype=bool)
        """(n,) vehicles in OFFBOARD (they fly the references; the others keep course).
        Set through :meth:`note_modes`, :meth:`engage_accepted` and
        :meth:`offboard_timeouts`, which also date each switch in :attr:`follow`; a
        direct write is taken as a switch at the next prediction (or since ever, for a
        vehicle never switched before)."""
        self.follow = FollowLog(n)
        """When each vehicle flew the references sent (the replay's step-by-step mask)."""
        self.offboard_loss = np.array(np.broadcast_to(offboard_loss, (n,)), dtype=float)
        """(n,) s: each vehicle's offboard-loss timeout (PX4 COM_OF_LOSS_T, as the vehicle
        told it: :meth:`set_failsafe_timeouts`)."""
        self.guided_timeout = np.full(n, GUIDED_TIMEOUT_T)
        """(n,) s: each vehicle's guided timeout (ArduCopter GUID_TIMEOUT), used by
        :meth:`guided_timeouts` for the vehicles it applies to."""
        self.guided_stops = 0
        """Guided-timeout stops predicted (ArduCopter), so far."""
        self._stopped_for = np.full(n, np.nan)
        self.hold_z = np.full(n, np.nan)
        """(n,) the altitude (m) each vehicle holds where it does not follow (its HOLD's
        z_c: its altitude when it left OFFBOARD); NaN: unknown (keeps its climb rate)."""
        self._hold = np.full((n, 2), np.nan)
        self.last_sent = np.full(n, -np.inf)
        """(n,) step time of the newest tick whose setpoint went out to each vehicle."""
        self.offboard_lost = 0
        """Vehicles found out of OFFBOARD while believed following (failsafes), so far."""
        self.guard = SetpointGuard(scenario, log, speed_band=guard_speed_band)
        if self.predictor.jit is not None:  # numba: the guard's test compiled too
            from gcs.service import guardjit

            self.guard.jit = guardjit
        self._every = np.arange(n)
        self.watch = NeighbourWatch(n, lost_after, rejoin_after, events)
        self.ctl: FormationController | None = None
        self.t0: float | None = None
        self.tau0 = 0.0
        self.t_first: float | None = None
        self.takeover_state: np.ndarray | None = None
        self.takeover_past: np.ndarray | None = None
        """(m, n, 6) the fleet's states as the tracks had them at the m steps before
        takeover, oldest first, m covering the mission's longest delay: the initial
        function of the flight (``simulate(..., past=...)`` starts from it)."""
        self.topology: str | None = None
        self.topology_switches = 0
        self._links_cache: dict[tuple[str, bytes], Links] = {}
        self._pre: tuple | None = None
        """Within :meth:`step`: :meth:`_newest` of the step (its replays' common inputs)."""
        self._lags_of: dict[int, np.ndarray] = {}

    # -- timeline ----------------------------------------------------------------------
    def mission_time(self, t: float) -> float | None:
        """Mission time (s) at service time ``t``, or None before takeover."""
        if self.t0 is None:
            return None
        return t - self.t0 + self.tau0

    def take_over(self, t0: float, tau0: float) -> np.ndarray:
        """Start the mission at step time ``t0``, at mission time ``tau0``, from the fleet's
        predicted state (returned, (n, 6) ENU)."""
        state0 = self.predict(t0)
        self.t0 = self.t_first = t0
        self.tau0 = tau0
        self.takeover_state = state0
        self.ctl = FormationController(
            replace(self.scenario, initial_state=state0),
            self.mode,
            self.projection,
            self.tau0,
            **controller_options(self.lockstep, self.timing_robust, self.scenario.dt),
            kernels=self.kernels,
        )
        dt = self.scenario.dt
        m = int(np.ceil(self.ctl.delays.max_delay / dt - 1e-9)) + 2
        every = np.arange(self.n)
        self.takeover_past = np.stack(
            [self.tracks.read(every, np.full(self.n, t0 - b * dt))[0] for b in range(m, 0, -1)]
        )
        return state0

    def retarget(self, sc: Scenario, t: float) -> None:
        """Fly ``sc`` from step time ``t`` on, from its own mission time 0 and the fleet's
        predicted state (a mission switch; before takeover ``sc`` is simply the mission)."""
        if self.t0 is None or self.t_first is None:
            self.scenario = sc
            return
        state = self.predict(t)
        self.scenario = sc
        self.guard.retarget(sc, speed_band=self.guard_speed_band)
        self.t0 = t
        self.tau0 = 0.0
        self.ctl = FormationController(
            replace(sc, initial_state=state),
            self.mode,
            self.projection,
            0.0,
            **controller_options(self.lockstep, self.timing_robust, sc.dt),
            kernels=self.kernels,
        )
        self._links_cache.clear()
        self.events.append({"t": t - self.t_first, "event": "mission", "mission": sc.name})

    # -- which setpoints the vehicles follow ----------------------------------------------
    def _sync_follow(self, t: float) -> FollowLog:
        """:attr:`follow` after any direct write of :attr:`engaged` (dated ``t``, or since
        ever for a vehicle never switched before)."""
        log = self.follow
        jit = self.predictor.jit
        if jit is not None and not jit.follow_changed(log.on, log.off, self.engaged):
            return log  # (nothing to date: the same log, one pass)
        now = log.now
        up = self.engaged & ~now
        if up.any():
            never = np.isinf(log.on) & np.isneginf(log.off)
            log.engage(up & never, SINCE_EVER)
            log.engage(up & ~never, t)
        down = ~self.engaged & now
        if down.any():
            log.disengage(down, t)
        return log

    def offboard_timeouts(self, t: float, applies: np.ndarray | None = None) -> int:
        """Before the tick at step time ``t``: vehicles that got no setpoint for longer than
        their offboard-loss timeout (:attr:`offboard_loss`; the service stalled, or did not
        send to them) have failed safe, whatever their last HEARTBEAT said: they fly
        their own HOLD from the step the timeout ran out (the last setpoint's arrival,
        ``lag`` steps after it went out, + the timeout). ``applies`` (n,): the vehicles
        that have such a failsafe (PX4's COM_OF_LOSS_T, per vehicle; None: all). ArduPilot
        has none: it stays in GUIDED (ArduCopter stops after GUID_TIMEOUT:
        :meth:`guided_timeouts`; ArduPlane flies on), and a mode change it does make shows
        in its HEARTBEAT (:meth:`note_modes`). Returns how many were found so."""
        self._sync_follow(t)
        sent = np.isfinite(self.last_sent)
        lost = self.follow.now & sent & (t - self.last_sent > self.offboard_loss + 1e-9)
        if applies is not None:
            lost &= applies
        if not lost.any():
            return 0
        dt = self.scenario.dt
        t_f = self.last_sent + self.lag.lag * dt + self.offboard_loss
        t_f = np.ceil(np.where(lost, t_f, 0.0) / dt - 1e-9) * dt
        # where they were when their HOLD began: replayed under what they flew till then
        for tf in np.unique(t_f[lost]).tolist():
            at = lost & (t_f == tf)
            self.hold_z[at] = self.predict(tf)[at, 2]
        self.follow.disengage(lost, t_f)
        self.engaged[lost] = False
        k = int(lost.sum())
        self.offboard_lost += k
        tau = self.mission_time(t)
        if tau is not None:
            ids = [self.scenario.vehicle_ids[i] for i in np.flatnonzero(lost).tolist()]
            self.events.append({"t": tau, "event": "offboard-timeout", "vehicles": ids})
        return k

    def set_failsafe_timeouts(
        self, offboard_loss: np.ndarray | None = None, guided_timeout: np.ndarray | None = None
    ) -> None:
        """The vehicles' own timeouts (n,) s, as they told them
        (:class:`gcs.service.failsafe_params.FailsafeTimeouts`): PX4 COM_OF_LOSS_T
        (:attr:`offboard_loss`), ArduCopter GUID_TIMEOUT (:attr:`guided_timeout`)."""
        if offboard_loss is not None:
            self.offboard_loss[:] = offboard_loss
        if guided_timeout is not None:
            self.guided_timeout[:] = guided_timeout

    def guided_timeouts(self, t: float, applies: np.ndarray) -> int:
        """Before the tick at step time ``t``: the vehicles ``applies`` (n,) names
        (ArduCopter) that got no setpoint for longer than their GUID_TIMEOUT
        (:attr:`guided_timeout`) have stopped, and stay in GUIDED: ArduCopter's velocity
        controller zeroes its velocity target, all three axes, when no update came for
        the timeout (ModeGuided, "set velocity to zero ... if no updates received"), as
        vehicle_sim.ardupilot does. From its first step more than the timeout after the
        last setpoint's arrival (``lag`` steps after it went out) it flies v_c = 0 and a
        zero climb rate until a new setpoint arrives: those references are written into
        the history of references sent, which every replay (prediction, lag starts,
        neighbour reads) reads, from the step they act at on. With altitude references
        (lockstep) a zero climb rate is not one held z_c: the stop is replayed with the
        altitude it would settle at, z + τ_ż·ż of the predicted state when it began.
        Returns how many stops were found (each once per setpoint gap)."""
        self._sync_follow(t)
        sent = np.isfinite(self.last_sent)
        due = sent & applies & self.follow.now & (self._stopped_for != self.last_sent)
        if not due.any():
            return 0
        dt = self.scenario.dt
        # the first step whose age exceeds the timeout (ArduCopter's `>`), in the send times
        # the history is kept in (the vehicle applies each row `lag` steps after it)
        steps = np.floor(self.guided_timeout / dt + 1e-9) + 1.0
        t_g = np.where(due, self.last_sent + steps * dt, np.inf)
        due &= t_g <= t + 1e-9
        if not due.any():
            return 0
        for tg in np.unique(t_g[due]).tolist():
            at = due & (t_g == tg)
            stop = np.zeros((self.n, 3))
            if not self.form.climb_rate:
                x = self.predict(tg)
                stop[:, 2] = x[:, 2] + np.asarray(self.scenario.autopilot.tau_zdot) * x[:, 5]
            self._write_from(tg, at, stop)
        self._stopped_for = np.where(due, self.last_sent, self._stopped_for)
        k = int(due.sum())
        self.guided_stops += k
        tau = self.mission_time(t)
        if tau is not None:
            ids = [self.scenario.vehicle_ids[i] for i in np.flatnonzero(due).tolist()]
            self.events.append({"t": tau, "event": "guided-timeout", "vehicles": ids})
        return k

    def _write_from(self, t: float, who: np.ndarray, refs: np.ndarray) -> None:
        """The vehicles ``who`` (n,) fly ``refs`` (n, 3) (replay form) from the history row
        of send time ``t`` on: a row of its own past the newest one (a gap in the ticks),
        else the rows from ``t`` on (every step has one while the service ticks)."""
        h = self.sent
        if not np.isfinite(h.times[-1]) or h.times[-1] < t - 1e-9:
            row = np.where(who[:, None], refs, h.refs[-1])
            h.push(t, row)
            return
        later = h.times >= t - 1e-9
        h.refs[np.ix_(later, who)] = refs[who]

    def note_modes(self, t: float, offboard: np.ndarray, heard_at: np.ndarray | None = None) -> int:
        """The modes (n,) of the vehicles' last HEARTBEATs, heard at ``heard_at`` (n,)
        service time (None: now, ``t``): a vehicle out of OFFBOARD flies its own guidance
        from then on, one back in it follows from then on. A HEARTBEAT older than the
        last switch the service knows of (a failsafe it inferred, an accepted engage)
        says nothing new. Returns how many vehicles left OFFBOARD while believed
        following (failsafes seen)."""
        log = self._sync_follow(t)
        when = np.full(self.n, t) if heard_at is None else np.asarray(heard_at, dtype=float)
        last = np.maximum(np.where(np.isfinite(log.on), log.on, -np.inf), log.off)
        fresh = when > last + 1e-9 if heard_at is not None else np.ones(self.n, dtype=bool)
        left = fresh & log.now & ~offboard
        # after a failsafe only an accepted engage (:meth:`engage_accepted`) re-engages: a
        # HEARTBEAT processed late (a stall's backlog) may predate the failsafe
        came = fresh & ~log.now & offboard & ~np.isfinite(log.off)
        if left.any():
            z = self.tracks.read(np.arange(self.n), np.where(left, when, t))[0][:, 2]
            self.hold_z[left] = z[left]
            log.disengage(left, when)
        if came.any():  # (disengage and engage change nothing for no vehicle)
            log.engage(came, when)
        self.engaged[:] = log.now
        k = int(left.sum())
        self.offboard_lost += k
        return k

    def engage_accepted(self, i: int, t: float) -> None:
        """Vehicle i accepted OFFBOARD (its ACK arrived at service time ``t``): it flies
        the setpoints it receives from then on."""
        log = self._sync_follow(t)
        who = np.zeros(self.n, dtype=bool)
        who[i] = True
        log.engage(who, t)
        self.engaged[i] = True

    def holding(self) -> np.ndarray:
        """(n, 2) what each vehicle flies where it does not follow the references: the
        altitude it holds (:attr:`hold_z`) and its turn rate (rad/s), the one its two
        newest samples show if both were taken in its HOLD (a loiter turns steadily),
        else 0 (:func:`gcs.core.predict.replay` ``hold``)."""
        out = self._hold
        T, S = self.tracks.times, self.tracks.states
        jit = self.predictor.jit
        log = self.follow
        if jit is not None and not jit.hold_prep(T, self.hold_z, log.on, log.off, out):
            return out  # (no vehicle turns in its HOLD: the same values, one pass)
        out[:, 0] = self.hold_z
        out[:, 1] = 0.0
        t_new, t_prev = T[:, -1], T[:, -2]
        both = np.isfinite(t_new) & np.isfinite(t_prev) & (t_new > t_prev)
        log = self.follow
        inhold = both & np.isfinite(log.off) & ~log.now & (np.where(both, t_prev, 0.0) >= log.off)
        if inhold.any():
            v1, v0 = S[inhold, -1, 3:5], S[inhold, -2, 3:5]
            d = np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0])
            d = (d + np.pi) % (2 * np.pi) - np.pi
            out[inhold, 1] = d / (t_new[inhold] - t_prev[inhold])
        return out

    # -- prediction --------------------------------------------------------------------
    def predict(self, t_cmd: float) -> np.ndarray:
        """Every vehicle's state (n, 6) at step time t_cmd: its newest sample stepped
        forward with the Eq. 5 model under the references it was sent for each step
        since, shifted by its measured uplink lag; over the steps a vehicle was not in
        OFFBOARD (:attr:`follow`: after a failsafe, before re-engaging) it ignored them
        and kept its velocity (its HOLD), and a re-engaged one starts from there."""
        return self.predict_with_starts(t_cmd, None)[0]

    def lag_starts(self, t: float) -> np.ndarray | None:
        """(m, n, 6) where each vehicle is when the setpoint of the tick at ``t`` takes
        effect, if its uplink lag is L for every setpoint (L in :attr:`other_lags`, the
        estimated one aside): its newest sample replayed to t + L·Δt under the
        references sent, each applied L steps late. None in lockstep (the lag is known)."""
        if self.lockstep:
            return None
        return self._replays(None, t)[1]

    def predict_with_starts(self, t_cmd: float, t: float | None) -> tuple:
        """(:meth:`predict` at ``t_cmd``, :meth:`lag_starts` at ``t``) in one pass: the
        replays stacked (:func:`gcs.core.predict.replay_many`), the same numbers as the
        two calls in turn. ``t`` None: no lag starts (None)."""
        fl = self.follow
        on, off = fl.on, fl.off
        self._sync_follow(t_cmd)
        # a step's common inputs hold unless the sync switched someone (their HOLD)
        pre = self._pre if fl.on is on and fl.off is off else None
        return self._replays(t_cmd, None if self.lockstep else t, pre)

    def _newest(self, est: np.ndarray | None = None) -> tuple:
        """What every replay from the newest samples reads, as one step computes it once:
        (estimated lags (n,), newest states (n, 6), their steady references (n, 3), the
        HOLD's altitude and turn rate (n, 2): :meth:`holding`). ``est``: the lags if
        known."""
        newest = self.tracks.latest_state()
        return (
            self.lag.lag if est is None else est,
            newest,
            self.form.steady(newest),
            self.holding(),
        )

    def _replays(self, t_cmd: float | None, t: float | None, pre: tuple | None = None) -> tuple:
        """The prediction to ``t_cmd`` under the estimated lags (None: none) and the lag
        starts of the tick at ``t`` (None: none; also when every vehicle's estimated lag
        is each of :attr:`other_lags`), from one :func:`gcs.core.predict.replay_many`.
        ``pre``: :meth:`_newest` as it is now, if known."""
        est, newest, steady, hold = self._newest() if pre is None else pre
        t_s = self.tracks.latest_time
        targets: list[float] = []
        lags: list[np.ndarray] = []
        if t_cmd is not None:
            targets.append(t_cmd)
            lags.append(est)
        if t is not None:
            dt = self.scenario.dt
            one = int(est[0]) if est.size and (est == est[0]).all() else None
            for L in self.other_lags:
                if one == L:  # (every vehicle's estimated lag is L)
                    continue
                targets.append(t + L * dt)
                lags.append(self._lag_arrays(L))
        if not targets:
            return None, None
        got = replay_many(
            self.predictor,
            newest,
            t_s,
            targets,
            self.sent,
            steady,
            self.follow,
            lags,
            hold,
        )
        k = 1 if t_cmd is not None else 0
        state = got[0] if t_cmd is not None else None
        starts = got[k:] if t is not None and got.shape[0] > k else None
        return state, starts

    def _lag_arrays(self, L: int) -> np.ndarray:
        """(n,) lag L for every vehicle (read-only, kept: the lag starts' lags, every tick)."""
        got = self._lags_of.get(L)
        if got is None:
            got = self._lags_of[L] = np.full(self.n, L, dtype=np.intp)
            got.flags.writeable = False
        return got

    def read_tracks(self, who: np.ndarray, at: np.ndarray, t_cmd: float) -> np.ndarray:
        """States (E, 6) of vehicles ``who`` at times ``at``: the samples, and past each
        vehicle's newest one its model prediction under the references it was sent
        (:func:`gcs.core.predict.read_ahead`), not a constant-velocity extrapolation."""
        t_n = self.tracks.latest_time
        fin = np.isfinite(t_n)
        if not fin.any():
            return self.tracks.read(who, at)[0]
        dt = self.scenario.dt
        reach = int(np.ceil((t_cmd - float(t_n[fin].min())) / dt - 1e-9)) + 1
        steps = min(max(reach, 1), self.predictor.max_steps)
        pre = self._pre
        est, newest, steady, hold = self._newest() if pre is None else pre
        path = predict_path(
            self.predictor,
            newest,
            t_n,
            steps,
            self.sent,
            steady,
            self.follow,
            est,
            hold,
        )
        return read_ahead(self.tracks, path, dt, who, at, self.predictor.jit)

    def observe_lag(self) -> None:
        """Feed every vehicle's newest step (two consecutive samples) to the lag estimator."""
        dt = self.scenario.dt
        T = self.tracks.times
        t_new, t_prev = T[:, -1], T[:, -2]
        jit = self.predictor.jit
        if jit is not None:  # the same masks, two compiled passes (kernels.replay)
            fresh = np.empty(self.n, dtype=bool)
            some, top = jit.lag_fresh(
                T, self._lag_last, self.engaged, float(dt), 1e-8 + 1e-5 * abs(dt), fresh
            )
            log = self._sync_follow(float(top)) if some else self.follow
            if not jit.lag_followed(T, log.on, log.off, fresh, self._lag_last):
                return
            self._update_lag(fresh)
            return
        # a vehicle with fewer than two samples has no step yet (its times are -inf: no
        # arithmetic on them, which would only make NaNs and RuntimeWarnings)
        both = np.isfinite(t_new) & np.isfinite(t_prev)
        step = np.where(both, t_new, 0.0) - np.where(both, t_prev, 0.0)
        # np.isclose(step, dt) for finite steps, without its per-call cost (0.05 ms)
        near = np.abs(step - dt) <= 1e-8 + 1e-5 * abs(dt)
        fresh = both & (t_new > self._lag_last) & near & self.engaged
        # a step the vehicle flew its own HOLD in says nothing about its lag
        if both.any():
            log = self._sync_follow(float(t_new[both].max()))
            fresh &= log.at(np.where(both, t_prev, 0.0))
        self._lag_last = np.where(np.isfinite(t_new), t_new, self._lag_last)
        if not fresh.any():
            return
        self._update_lag(fresh)

    def _update_lag(self, fresh: np.ndarray) -> None:
        """Teach the lag estimator the newest step of the vehicles ``fresh`` (n,)."""
        prev = self.tracks.states[:, -2]
        steady = self.form.steady(prev)
        self.lag.update(
            self.predictor,
            prev,
            self.tracks.times[:, -2],
            self.tracks.states[:, -1],
            self.sent,
            steady,
            fresh,
        )

    def hold(self, t: float) -> np.ndarray:
        """Course-keeping references (n, 3) for step time ``t`` (recorded as sent): every
        vehicle keeps its predicted velocity and altitude (while engaging or stopping)."""
        ap = self.scenario.autopilot
        hold = self.predict(t)
        refs = steady_refs(hold, ap.tau_z, ap.tau_zdot)
        self.sent.push(t, self.form.history(refs, hold))
        self.at = hold
        return refs

    # -- the law -----------------------------------------------------------------------
    def links_now(self, tau: float, alive: np.ndarray) -> Links:
        """The controller's link weights at mission time ``tau`` with the lost vehicles'
        edges cut (cached per topology and health mask)."""
        ctl = self.ctl
        assert ctl is not None
        name = ctl.topology_at(tau)
        key = (name, alive.tobytes())
        got = self._links_cache.get(key)
        if got is None:
            base = ctl.links(tau).weights[:, 0]
            e = ctl.edges
            w = base * alive[e.src] * alive[e.dst]
            got = ctl.links_from_weights(w)
            if len(self._links_cache) > 256:
                self._links_cache.clear()
            self._links_cache[key] = got
        return got

    def step(self, t: float, alive: np.ndarray, switch_to: Scenario | None = None) -> np.ndarray:
        """The references (n, 3) the law commands at step time ``t`` (recorded as sent),
        with the link-health mask ``alive`` (n,); ``switch_to``: fly that mission from
        this tick on. Needs :meth:`take_over` first."""
        assert self.ctl is not None and self.t0 is not None
        self.observe_lag()
        est = self.lag.lag  # (unchanged for the rest of the step)
        # a setpoint sent now takes effect `lead` steps later (the fleet's typical uplink
        # lag): command the state the vehicles will be in then
        lead = median_lag(est) * self.scenario.dt
        if switch_to is not None:
            self.retarget(switch_to, t)
        ctl = self.ctl
        tau = t - self.t0 + self.tau0
        t_cmd = t + lead
        tau_cmd = tau + lead
        self.watch.update(self.scenario, tau, alive)
        topo = ctl.topology_at(tau)
        if topo != self.topology:
            # scheduled switches are frequent (every dwell): logged at debug level and
            # counted; link-health switches are warnings (see NeighbourWatch)
            log.debug("topology switch: %s -> %s at mission time %.2f s", self.topology, topo, tau)
            self.topology = topo
            self.topology_switches += 1
        # the replays' common inputs, once for the neighbour reads and the prediction
        self._pre = self._newest(est)
        try:
            reads, s = self.row_reads(t_cmd, tau_cmd)
            state, starts = self.predict_with_starts(t_cmd, t if ctl.timing_robust else None)
        finally:
            self._pre = None
        # the reads' sample times in mission time, as tau_cmd is: the reference frame and
        # its segment boundaries are functions of mission time (s - t0 alone is tau0 behind)
        cmd = ctl.command(
            tau_cmd, state, reads, s - self.t0 + self.tau0, self.links_now(tau_cmd, alive), starts
        )
        self.sent.push(t, self.form.history(cmd.refs, state))
        self.at = state
        return cmd.refs

    def row_reads(self, t_cmd: float, tau_cmd: float) -> tuple[np.ndarray, np.ndarray]:
        """The network's rows (E, 6) and the times (E,) they describe, for the command
        at step time ``t_cmd`` (mission time ``tau_cmd``): every row read at
        ``t_cmd − τ_ij`` (the mission's delays, injected: the service *is* the network).
        A formation agent reads its neighbours at their measured delays instead
        (gcs.agent.law)."""
        ctl = self.ctl
        assert ctl is not None
        e = ctl.edges
        ages = ctl.row_ages(tau_cmd) if self.inject_delays else np.zeros(e.rows)
        s = t_cmd - ages
        rows = self.read_tracks(e.src, s, t_cmd)
        # np.nan_to_num(rows) (a fresh array), without its per-call cost where all are finite
        return (rows if np.isfinite(rows.sum()) else np.nan_to_num(rows)), s

    def guarded(self, t: float, refs: np.ndarray, home_up: np.ndarray, send: np.ndarray):
        """The last guard: ``refs`` (n, 3) made safe to send to the vehicles ``send`` (n,)
        whose home heights are ``home_up`` (n,, m): (refs, ok), ok (n,) False where a row
        must not go out (:meth:`gcs.service.plausibility.SetpointGuard.check`); the history
        of references sent then holds what went out (:meth:`record_flown`)."""
        now_state = self.read_now(t)
        out, ok = self.guard.check(refs, now_state, home_up, send)
        self.record_flown(t, self.form.history(out, self.at), send & ok)
        return out, ok

    def read_now(self, t: float) -> np.ndarray:
        """Every vehicle's state (n, 6) as the tracks have it at step time ``t``
        (:meth:`gcs.core.tracks.TrackStore.read`; with numba its compiled twin,
        :func:`gcs.core.kernels.replay.track_reads`, the same bits)."""
        tr = self.tracks
        jit = self.predictor.jit
        if jit is None:
            return tr.read(self._every, np.full(self.n, t))[0]
        out = np.empty((self.n, 6))
        every = self._every
        jit.track_reads(
            tr.times, tr.states, tr.count, tr.unordered, tr.TAIL, every, np.full(self.n, t),
            every, out,
        )  # fmt: skip
        return out

    def wire(self, refs: np.ndarray, idx: np.ndarray, home_up: np.ndarray):
        """(setpoint kind, vertical fields) of the rows ``idx`` of ``refs`` on the wire:
        an altitude (``z``) or, on the wall clock, a hold-safe climb rate (``vz``)
        relative to the state they were computed at (:class:`SetpointForm`)."""
        if is_every_row(idx, self.n):  # (no gathers: the same values)
            return self.form.climb_rate, self.form.wire(refs, self.at, home_up)
        return self.form.climb_rate, self.form.wire(refs[idx], self.at[idx], home_up[idx])

    def record_flown(self, t: float, refs: np.ndarray, went: np.ndarray) -> None:
        """Correct the history entry of step time ``t`` to what the vehicles fly from
        then on: ``refs`` where a setpoint went out (``went``, after the last guard), the
        previous references where none did (a vehicle holds its setpoint). The replay
        (prediction, lag estimation, neighbour reads) must use these, not the law's
        output: every speed reference the guard scaled was otherwise a prediction error
        growing over the replay horizon (10x the paper's delays: 80 steps, and
        acceleration exceedances)."""
        every = bool(went.all())  # (every row went: the same values without the selects)
        if every:
            self.last_sent = np.full(self.n, t)
        else:
            self.last_sent = np.where(went, t, self.last_sent)
        h = self.sent
        if h.times[-1] == t:
            if every:
                h.refs[-1] = refs
                return
            prev = h.refs[-2] if np.isfinite(h.times[-2]) else h.refs[-1]
            h.refs[-1] = np.where(went[:, None], refs, prev)
        elif every:
            h.push(t, refs)
        else:
            prev = h.refs[-1] if np.isfinite(h.times[-1]) else refs
            h.push(t, np.where(went[:, None], refs, prev))
